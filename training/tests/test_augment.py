"""The perspective augmentation moves slices and depth together, as a turned camera sees them."""

import unittest

import numpy as np

import fixtures
from focusd_training import Augment, Grid, Sample, apply, rotation_matrix
from focusd_training.augment import source_positions


def texture(X):
    """A smooth pattern painted on the scene, by 3D point (so any camera sees the same paint)."""
    return 128 + 90 * np.sin(X[0] * 2 * np.pi / 0.45) * np.cos(X[1] * 2 * np.pi / 0.5)


def render_plane(grid, normal, d, rotation=np.eye(3)):
    """Depth and image of the plane n.X = d (source frame) seen by the camera turned by
    `rotation` (X' = R X), analytically at every pixel of `grid`."""
    x, y = grid.rays()
    r = np.stack([x, y, np.ones_like(x)])
    n_rot = rotation @ normal
    z = d / np.tensordot(n_rot, r, axes=1)
    X_rot = r * z
    X = np.tensordot(rotation.T, X_rot, axes=1)
    return z, texture(X)


def plane_sample(distortion=(0.0,) * 5, n=3, size=(96, 96), out=(24, 24)):
    m = fixtures.meta("cap-000", 0, n, distortion=distortion)
    normal = np.array([0.25, -0.15, 1.0])
    normal /= np.linalg.norm(normal)
    gi = Grid.of(m, size[1], size[0])
    go = Grid.of(m, out[1], out[0])
    _, img = render_plane(gi, normal, 1.5)
    z, _ = render_plane(go, normal, 1.5)
    stack = np.stack([np.stack([img, img * 0.8, 255 - img], axis=-1) * (1 - 0.1 * i) for i in range(n)])
    stack = np.clip(np.rint(stack), 0, 255).astype(np.uint8)
    s = Sample("cap-000-00000000", "cap-000", stack, z.astype(np.float32),
               np.ones(out, np.uint8), np.full(out, 9, np.uint16), m)
    return s, normal, gi, go


class Plane(unittest.TestCase):
    def check(self, distortion):
        s, normal, gi, go = plane_sample(distortion)
        R = rotation_matrix(4.0, -3.0, 5.0)
        a = apply(s, R, copy=1)
        want_z, _ = render_plane(go, normal, 1.5, R)
        _, want_img = render_plane(gi, normal, 1.5, R)
        ok = a.mask.astype(bool)
        self.assertGreater(ok.mean(), 0.75)
        rel = np.abs(a.depth - want_z) / want_z
        # The plane's depth is where the plane is in the turned camera: interpolated inside the
        # source grid, the nearest pixel's (half a pixel away at most) at its border.
        du, dv, _ = source_positions(go, R)
        interior = ok & (du >= 0) & (du <= go.width - 1) & (dv >= 0) & (dv <= go.height - 1)
        self.assertLess(rel[interior].max(), 0.003, rel[interior].max())
        self.assertLess(rel[ok].max(), 0.01, rel[ok].max())
        self.assertTrue(np.all(a.depth[~ok] == 0))
        # ... and so is its paint, in every slice (slice 0's first channel is the texture).
        u, v, _ = source_positions(gi, R)
        inside = (u >= 0) & (u <= gi.width - 1) & (v >= 0) & (v <= gi.height - 1)
        err = np.abs(a.stack[0, :, :, 0].astype(float) - np.clip(want_img, 0, 255))[inside]
        self.assertLess(err.mean(), 1.5, err.mean())
        self.assertLess(np.percentile(err, 99), 6)
        self.assertTrue(np.all(a.stack[:, ~inside & ~((u > -0.5) & (u < gi.width - 0.5) & (v > -0.5) & (v < gi.height - 0.5))] == 0))
        # Without the depth correction (z' = z) the error would be far larger: the test can fail.
        self.assertGreater(np.abs(a.depth[ok] - s.depth[ok]).max() / 1.5, 0.01)

    def test_a_plane_stays_where_it_is(self):
        self.check((0.0,) * 5)

    def test_a_plane_stays_where_it_is_through_lens_distortion(self):
        self.check((-0.12, 0.03, 0.001, -0.0015, 0.0))


class DepthRules(unittest.TestCase):
    def sample(self, depth, mask):
        n = 2
        m = fixtures.meta("c-000", 0, n)
        stack = np.full((n, 32, 32, 3), 100, np.uint8)
        return Sample("c-000-00000000", "c-000", stack, depth.astype(np.float32), mask.astype(np.uint8),
                      np.ones(depth.shape, np.uint16), m)

    def test_no_depth_is_invented_across_an_occlusion_edge(self):
        depth = np.where(np.arange(24)[None, :] < 12, 1.0, 3.0) * np.ones((24, 1))
        s = self.sample(depth, np.ones((24, 24)))
        R = rotation_matrix(3.0, 2.0, 7.0)
        a = apply(s, R)
        _, _, rz = source_positions(Grid.of(s.meta, 24, 24), R)
        ok = a.mask.astype(bool)
        # Every valid output is one of the two surfaces, re-expressed along the new axis.
        along_source_axis = np.round(a.depth * rz, 5)[ok]
        self.assertTrue(set(np.unique(along_source_axis)) <= {1.0, 3.0}, np.unique(along_source_axis))
        self.assertIn(1.0, along_source_axis)
        self.assertIn(3.0, along_source_axis)

    def test_invalid_stays_invalid(self):
        depth = np.full((24, 24), 2.0)
        mask = np.ones((24, 24))
        mask[8:16, 6:14] = 0
        depth[mask == 0] = 0
        s = self.sample(depth, mask)
        R = rotation_matrix(-2.0, 4.0, -6.0)
        a = apply(s, R)
        u, v, _ = source_positions(Grid.of(s.meta, 24, 24), R)
        xn, yn = np.rint(u).astype(int), np.rint(v).astype(int)
        in_hole = (xn >= 6) & (xn < 14) & (yn >= 8) & (yn < 16)
        self.assertGreater(in_hole.sum(), 30)
        self.assertTrue(np.all(a.mask[in_hole] == 0))
        self.assertTrue(np.all(a.depth[in_hole] == 0))
        self.assertTrue(np.all(a.support[in_hole] == 0))
        # Outside the source image is invalid as well.
        out = (u < 0) | (v < 0) | (u > 23) | (v > 23)
        self.assertTrue(out.any())
        self.assertTrue(np.all(a.mask[np.rint(u).astype(int) < 0] == 0))


class Seeding(unittest.TestCase):
    def test_one_warp_per_capture_and_copy_drawn_from_the_seed(self):
        aug = Augment(k=10, seed=3)
        r = aug.rotation("scene-000", 1)
        np.testing.assert_array_equal(r, Augment(k=10, seed=3).rotation("scene-000", 1))
        self.assertFalse(np.allclose(r, aug.rotation("scene-000", 2)))
        self.assertFalse(np.allclose(r, aug.rotation("scene-001", 1)))
        self.assertFalse(np.allclose(r, Augment(k=10, seed=4).rotation("scene-000", 1)))
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        self.assertAlmostEqual(np.linalg.det(r), 1.0)
        # The optical axis turns by at most the configured angles.
        angles = [np.degrees(np.arccos(np.clip(aug.rotation("s", c)[2, 2], -1, 1))) for c in range(1, 200)]
        self.assertLess(max(angles), 5.0 * np.sqrt(2) + 1e-9)
        self.assertGreater(max(angles), 3.0)

    def test_copies_are_the_original_then_k_warps(self):
        s, *_ = plane_sample()
        copies = list(Augment(k=3, seed=0).copies(s))
        self.assertEqual([c.copy for c in copies], [0, 1, 2, 3])
        self.assertIs(copies[0], s)
        self.assertEqual(len(list(Augment(k=3, keep_original=False).copies(s))), 3)
        np.testing.assert_array_equal(apply(s, np.eye(3)).stack, s.stack)
        np.testing.assert_allclose(apply(s, np.eye(3)).depth, s.depth, rtol=1e-6)
        with self.assertRaises(ValueError):
            Augment(k=-1)


if __name__ == "__main__":
    unittest.main()
