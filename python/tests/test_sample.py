"""The ctypes mirror of a registered sample reads what the layout puts where, and refuses
what does not fit."""

import ctypes
import unittest

from focusd import shm


def sample(full=False):
    h = shm.SampleHeader()
    h.magic = shm.SAMPLE_MAGIC
    h.layout_version = shm.LAYOUT_VERSION
    h.slice_count, h.input_width, h.input_height = 1, 2, 2
    h.output_width, h.output_height = 1, 1
    h.slices.offset, h.slices.length = 0, 12
    h.depth.offset, h.depth.length = 64, 4
    h.mask.offset, h.mask.length = 128, 1
    h.support.offset, h.support.length = 192, 2
    size = 194
    if full:
        h.flags = shm.SAMPLE_FLAG_FULL_DEPTH
        h.crop_width, h.crop_height = 2, 1
        h.full_depth.offset, h.full_depth.length = 256, 8
        size = 264
    buf = (ctypes.c_uint32 * ((size + 3) // 4))()
    payload = memoryview(buf).cast("B")[:size]
    return h, payload


class SampleMirror(unittest.TestCase):
    def test_views_land_on_the_blocks(self):
        import numpy as np

        h, payload = sample(full=True)
        payload[5] = 7
        payload[64:68] = np.float32(1.5).tobytes()
        payload[128] = 1
        payload[192:194] = np.uint16(9).tobytes()
        payload[260:264] = np.float32(2.5).tobytes()
        slices, depth, mask, support, full = shm.sample_arrays(h, payload)
        self.assertEqual(slices.shape, (1, 2, 2, 3))
        self.assertEqual(slices[0, 0, 1, 2], 7)
        self.assertEqual(depth[0, 0], 1.5)
        self.assertEqual((mask[0, 0], support[0, 0]), (1, 9))
        self.assertEqual(full.shape, (1, 2))
        self.assertEqual(full[0, 1], 2.5)

    def test_malformed_samples_are_refused_with_the_block_named(self):
        h, payload = sample()
        h.depth.length = 8
        with self.assertRaisesRegex(shm.SampleError, "`depth`"):
            shm.sample_arrays(h, payload)
        h, payload = sample()
        h.mask.offset = 64
        with self.assertRaisesRegex(shm.SampleError, "overlap"):
            shm.sample_arrays(h, payload)
        h, payload = sample()
        h.magic = 1
        with self.assertRaisesRegex(shm.SampleError, "FDSA"):
            shm.sample_arrays(h, payload)


if __name__ == "__main__":
    unittest.main()
