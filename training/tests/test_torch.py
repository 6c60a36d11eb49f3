"""The PyTorch datasets yield every sample of the split once per copy, as tensors."""

import tempfile
import unittest

import numpy as np

import fixtures

torch = fixtures.optional_torch()
if torch is not None:
    from torch.utils.data import DataLoader

    from focusd_training.torch_data import FocusDataset, FocusIterableDataset

from focusd_training import Augment


@unittest.skipIf(torch is None, fixtures.SKIP_WITHOUT_TORCH)
class TorchDatasets(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        rng = np.random.default_rng(2)
        self.samples = [fixtures.random_sample(rng, c, q) for c in ("a-000", "b-000", "c-000") for q in range(3)]
        fixtures.write(self.tmp.name, [self.samples[:3], self.samples[3:5], self.samples[5:]], split_test=("b-000",))

    def tearDown(self):
        self.tmp.cleanup()

    def test_random_access_with_augmentation(self):
        ds = FocusDataset(self.tmp.name, split="train", augment=Augment(k=2, seed=1))
        self.assertEqual(len(ds), 6 * 3)
        item = ds[0]
        want = self.samples[0]
        self.assertEqual(item["stack"].shape, (3, 3, 24, 32))
        self.assertEqual(item["stack"].dtype, torch.uint8)
        np.testing.assert_array_equal(item["stack"].numpy(), want["stack"].transpose(0, 3, 1, 2))
        np.testing.assert_array_equal(item["depth"].numpy(), want["depth"])
        self.assertEqual(item["mask"].dtype, torch.bool)
        self.assertEqual(item["copy"], 0)
        self.assertEqual([ds[i]["copy"] for i in range(3)], [0, 1, 2])
        self.assertFalse(torch.equal(ds[1]["stack"], item["stack"]))
        with self.assertRaises(IndexError):
            ds[len(ds)]
        batch = next(iter(DataLoader(ds, batch_size=4)))
        self.assertEqual(batch["stack"].shape, (4, 3, 3, 24, 32))
        self.assertEqual(batch["focus_distances_m"].shape, (4, 3))

    def test_streaming_with_two_workers_yields_each_sample_once(self):
        ds = FocusIterableDataset(self.tmp.name, split=None, shuffle_seed=5)
        keys = [k for b in DataLoader(ds, batch_size=2, num_workers=2) for k in b["key"]]
        want = sorted(f"{s['meta']['capture']}-{s['meta']['sequence']:08d}" for s in self.samples)
        self.assertEqual(sorted(keys), want)
        test = [k for b in DataLoader(FocusIterableDataset(self.tmp.name, split="test"), batch_size=1) for k in b["key"]]
        self.assertEqual(test, ["b-000-00000000", "b-000-00000001", "b-000-00000002"])


if __name__ == "__main__":
    unittest.main()
