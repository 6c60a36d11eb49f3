"""The networks' shapes, and focus-volume's independence of the number of slices."""

import os
import unittest

import numpy as np

import fixtures

torch = fixtures.optional_torch()
if torch is not None:
    from focusd_training import models
    from focusd_training.metrics import Accumulator


@unittest.skipIf(torch is None, fixtures.SKIP_WITHOUT_TORCH)
class Models(unittest.TestCase):
    def test_paper_is_the_reports_network(self):
        net = models.build("paper", 10)
        convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
        pools = [m for m in net.modules() if isinstance(m, torch.nn.MaxPool2d)]
        fcs = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
        self.assertEqual((len(convs), len(pools), len(fcs)), (6, 4, 2))
        self.assertTrue(all(c.kernel_size == (3, 3) for c in convs))
        self.assertEqual(convs[0].in_channels, 30)
        self.assertEqual(fcs[-1].out_features, 576)
        size_mb = sum(p.numel() for p in net.parameters()) * 4 / 1e6
        self.assertLess(size_mb, 20)
        out = net(torch.rand(2, 10, 3, 224, 224), torch.ones(2, 10))
        self.assertEqual(out.shape, (2, 24, 24))
        single = models.build("paper-single", 10)
        x, d = models.select("paper-single", torch.rand(2, 10, 3, 224, 224), torch.ones(2, 10))
        self.assertEqual(x.shape, (2, 1, 3, 224, 224))
        self.assertEqual(single(x, d).shape, (2, 24, 24))

    def test_focus_volume_takes_any_stack_and_stays_inside_its_focus_range(self):
        torch.manual_seed(0)
        net = models.build("focus-volume", 0).eval()
        for n in (3, 10, 16):
            dist = torch.linspace(0.4, 4.0, n).repeat(2, 1)
            depth, conf = net(torch.rand(2, n, 3, 224, 224), dist)
            self.assertEqual(depth.shape, (2, 24, 24))
            self.assertEqual(conf.shape, (2, 24, 24))
            # A softmax-weighted mean of the slices' inverse distances: inside the sweep.
            self.assertGreaterEqual(float(depth.min()), 0.4 - 1e-4)
            self.assertLessEqual(float(depth.max()), 4.0 + 1e-3)
            self.assertTrue(bool(((conf >= 1 / n - 1e-6) & (conf <= 1)).all()))
        # The slices' order does not matter when their distances move with them.
        x, dist = torch.rand(1, 5, 3, 224, 224), torch.tensor([[0.5, 1.0, 1.5, 2.0, 3.0]])
        perm = torch.tensor([3, 0, 4, 1, 2])
        a, _ = net(x, dist)
        b, _ = net(x[:, perm], dist[:, perm])
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)

    def test_slice_subsets_keep_the_sweep_order_and_pair_each_slice_with_its_distance(self):
        from focusd_training.train import slice_subset

        n = 16
        stack = torch.arange(n, dtype=torch.float32).reshape(1, n, 1, 1, 1).expand(2, n, 3, 4, 4).contiguous()
        dist = torch.linspace(0.3, 5.0, n).expand(2, n).contiguous()
        rng = np.random.default_rng(0)
        sizes = set()
        for _ in range(200):
            s, d = slice_subset(stack, dist, 4, rng)
            k = s.shape[1]
            sizes.add(k)
            self.assertTrue(4 <= k <= n)
            kept = s[0, :, 0, 0, 0].long()
            self.assertTrue(bool((kept[1:] > kept[:-1]).all()), kept)
            torch.testing.assert_close(d[0], dist[0, kept])
            torch.testing.assert_close(s[1], s[0])
        self.assertEqual(sizes, set(range(4, n + 1)))
        # Fewer slices than the minimum: all of them.
        s, _ = slice_subset(stack[:, :3], dist[:, :3], 4, rng)
        self.assertEqual(s.shape[1], 3)

    def test_cosine_decay_ends_the_run_near_zero_and_resumes_from_its_checkpoint(self):
        import contextlib
        import io
        import tempfile

        from focusd_training.train import main

        rng = np.random.default_rng(5)
        samples = [fixtures.random_sample(rng, c, q, n=4, size=(32, 32), out=(4, 4))
                   for c in ("a-000", "b-000") for q in range(4)]
        with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stderr(io.StringIO()):
            data, out = os.path.join(tmp, "data"), os.path.join(tmp, "run")
            fixtures.write(data, [samples[:4], samples[4:]], split_test=("b-000",))
            args = ["train", "--data", data, "--model", "focus-volume", "--out", out, "--batch", "2",
                    "--device", "cpu", "--lr-decay", "cosine", "--slice-subsets", "2"]
            self.assertEqual(main(args + ["--epochs", "1"]), 0)
            ckpt = torch.load(os.path.join(out, "checkpoint.pt"), weights_only=False)
            self.assertEqual(ckpt["config"]["lr_decay"], "cosine")
            self.assertEqual(ckpt["config"]["slice_subsets"], 2)
            # The decay runs over the first invocation's --epochs: one epoch ends at zero.
            self.assertLess(ckpt["optim"]["param_groups"][0]["lr"], 1e-9)
            self.assertEqual(ckpt["sched"]["last_epoch"], 2)
            self.assertEqual(main(args + ["--epochs", "2", "--resume"]), 0)
            ckpt = torch.load(os.path.join(out, "checkpoint.pt"), weights_only=False)
            self.assertEqual((ckpt["epoch"], ckpt["sched"]["last_epoch"]), (1, 4))

    def test_slice_subsets_are_refused_for_a_network_of_fixed_slices(self):
        import contextlib
        import io

        from focusd_training.train import main

        err = io.StringIO()
        with self.assertRaises(SystemExit) as e, contextlib.redirect_stderr(err):
            main(["train", "--data", "unused", "--model", "paper", "--out", "unused", "--slice-subsets", "4"])
        self.assertEqual(e.exception.code, 2)
        self.assertIn("focus-volume", err.getvalue())

    def test_metrics_match_their_definitions(self):
        acc = Accumulator()
        truth = np.array([[1.0, 2.0], [4.0, 0.0]])
        pred = np.array([[1.5, 2.0], [2.0, 9.0]])
        acc.add(pred, truth, truth > 0)
        r = acc.result()
        self.assertAlmostEqual(r["mae_m"], (0.5 + 0 + 2) / 3)
        self.assertAlmostEqual(r["mse_m2"], (0.25 + 4) / 3)
        self.assertAlmostEqual(r["abs_rel"], (0.5 + 0 + 0.5) / 3)
        self.assertAlmostEqual(r["delta_1_25"], 1 / 3)
        self.assertEqual(r["coverage"], 1.0)
        holes = Accumulator()
        holes.add(pred, truth, truth > 0, pred_valid=np.array([[1, 0], [1, 1]]))
        self.assertAlmostEqual(holes.result()["coverage"], 2 / 3)


if __name__ == "__main__":
    unittest.main()
