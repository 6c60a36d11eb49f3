"""The shard reader returns what was written and refuses damaged datasets with clear errors."""

import json
import os
import tempfile
import unittest

import numpy as np

import fixtures
from focusd_training import Dataset, DatasetError


class Reader(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.dir = self.tmp.name
        rng = np.random.default_rng(1)
        self.samples = [fixtures.random_sample(rng, c, q) for c in ("a-000", "b-000") for q in range(3)]
        fixtures.write(self.dir, [self.samples[:4], self.samples[4:]], split_test=("b-000",))

    def tearDown(self):
        self.tmp.cleanup()

    def test_reads_back_every_array_and_the_split(self):
        got = list(Dataset(self.dir))
        self.assertEqual(len(got), 6)
        for s, want in zip(got, self.samples):
            for field in ("stack", "depth", "mask", "support"):
                np.testing.assert_array_equal(getattr(s, field), want[field])
                self.assertEqual(getattr(s, field).dtype, want[field].dtype)
            self.assertEqual(s.meta, want["meta"])
        self.assertEqual([s.capture for s in Dataset(self.dir, split="test")], ["b-000"] * 3)
        self.assertEqual(len(Dataset(self.dir, split="train")), 3)
        # The test split reads the shards holding its captures, and skips a-000's samples there.
        self.assertEqual([s["name"] for s in Dataset(self.dir, split="test").shards], ["focusd-000000.tar", "focusd-000001.tar"])

    def test_raw_members_land_in_sample_raw(self):
        rng = np.random.default_rng(3)
        s = fixtures.random_sample(rng, "r-000", 0)
        s["raw"] = {"raw.npy": rng.integers(0, 256, (3, 24, 32, 2), dtype=np.uint8),
                    "raw_depth.npy": rng.uniform(0.5, 4, (4, 5)).astype(np.float32)}
        with tempfile.TemporaryDirectory() as d:
            fixtures.write(d, [[s, fixtures.random_sample(rng, "r-000", 1)]])
            got = list(Dataset(d))
        np.testing.assert_array_equal(got[0].raw["slices"], s["raw"]["raw.npy"])
        np.testing.assert_array_equal(got[0].raw["depth"], s["raw"]["raw_depth.npy"])
        self.assertNotIn("ground_truth", got[0].raw)
        self.assertEqual(got[1].raw, {})
        with tempfile.TemporaryDirectory() as d:
            fixtures.write(d, [[s]])
            lean = list(Dataset(d, raw=False))
        self.assertEqual(lean[0].raw, {})
        np.testing.assert_array_equal(lean[0].stack, s["stack"])

    def test_a_slice_focused_at_infinity_reads_as_inf(self):
        rng = np.random.default_rng(4)
        s = fixtures.random_sample(rng, "i-000", 0)
        # null is what the writer writes for infinity; 0 is what writers before wrote for it.
        s["meta"]["focus_distances_m"] = [None, 0.0, 1.5]
        with tempfile.TemporaryDirectory() as d:
            fixtures.write(d, [[s]])
            got = list(Dataset(d))[0]
        np.testing.assert_array_equal(got.focus_distances_m, np.array([np.inf, np.inf, 1.5], np.float32))

    def test_random_access_matches_the_stream(self):
        d = Dataset(self.dir)
        idx = d.index()
        s = d.load(idx[4])
        np.testing.assert_array_equal(s.stack, self.samples[4]["stack"])

    def edit_manifest(self, change):
        p = os.path.join(self.dir, "manifest.json")
        with open(p) as f:
            m = json.load(f)
        change(m)
        with open(p, "w") as f:
            json.dump(m, f)

    def flip(self, name, at):
        p = os.path.join(self.dir, name)
        with open(p, "r+b") as f:
            f.seek(at)
            b = f.read(1)
            f.seek(at)
            f.write(bytes([b[0] ^ 0xFF]))

    def test_a_corrupt_shard_is_named_with_its_checksums(self):
        self.flip("focusd-000001.tar", 700)
        with self.assertRaisesRegex(DatasetError, r"focusd-000001\.tar is corrupt: its SHA-256 is [0-9a-f]{64}, manifest.json lists"):
            list(Dataset(self.dir))
        # Without verification a corrupt header is still caught where it is read.
        self.flip("focusd-000001.tar", 700)
        self.flip("focusd-000001.tar", 0)
        with self.assertRaisesRegex(DatasetError, r"focusd-000001\.tar"):
            list(Dataset(self.dir, verify=False))

    def test_a_truncated_shard_says_so(self):
        p = os.path.join(self.dir, "focusd-000000.tar")
        size = os.path.getsize(p)
        os.truncate(p, size // 2)
        with self.assertRaisesRegex(DatasetError, rf"focusd-000000\.tar is truncated: {size // 2} bytes, manifest.json lists {size}"):
            Dataset(self.dir).index()
        with self.assertRaisesRegex(DatasetError, r"focusd-000000\.tar"):
            list(Dataset(self.dir, verify=False))

    def test_a_missing_shard_says_restore_it(self):
        os.remove(os.path.join(self.dir, "focusd-000000.tar"))
        with self.assertRaisesRegex(DatasetError, r"focusd-000000\.tar is listed in manifest.json but cannot be read"):
            list(Dataset(self.dir))

    def test_a_wrong_schema_version_names_both(self):
        self.edit_manifest(lambda m: m.update(schema_version=99))
        with self.assertRaisesRegex(DatasetError, r"schema version 99; this reader reads version 1"):
            Dataset(self.dir)

    def test_no_manifest_points_at_the_writer(self):
        with self.assertRaisesRegex(DatasetError, r"manifest.json does not exist: point at a directory focus-dataset wrote"):
            Dataset(os.path.join(self.dir, "nothing"))

    def test_a_shard_short_of_its_count_is_refused(self):
        self.edit_manifest(lambda m: m["shards"][0].update(samples=5))
        with self.assertRaisesRegex(DatasetError, r"holds 4 samples, manifest.json lists 5"):
            list(Dataset(self.dir))


if __name__ == "__main__":
    unittest.main()
