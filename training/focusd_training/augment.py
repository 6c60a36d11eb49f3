"""The report's augmentation: random 3D perspective perturbations of a sample.

Each perturbation is a rotation of the camera about its optical centre. A pure rotation has no
parallax, so the warped sample is exactly what the same camera would have seen turned by that
rotation, for any scene: every slice and the depth map move by the same warp, and each depth
value is re-expressed along the new optical axis (z' = z / r_z, with r the source ray of the
output pixel in the rotated frame, normalised to r'_z = 1). Lens distortion is undone and
redone with the sample's own intrinsics, so the warp is exact for a distorted webcam too.

Depth is resampled without inventing values: bilinear only where all four neighbours are valid
and agree within `depth-edge-ratio` (a surface, not an occlusion edge), otherwise the nearest
pixel's value and validity; invalid stays invalid and what falls outside the source image is
invalid. Slices are resampled bilinearly and are black outside the source image.

Perturbations are drawn per capture and copy index from `seed`: every sample of a capture gets
the same K warps, and a capture's copies stay on its side of the train/test split.
"""

from __future__ import annotations

import dataclasses
import zlib
from typing import Iterator

import numpy as np

from .shards import Sample


def _distort(d, x, y):
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    )


def _undistort(d, xd, yd):
    if not any(d):
        return xd, yd
    x, y = xd.copy(), yd.copy()
    for _ in range(30):
        fx, fy = _distort(d, x, y)
        x, y = x - (fx - xd), y - (fy - yd)
    return x, y


@dataclasses.dataclass(frozen=True)
class Grid:
    """The pinhole (plus the webcam's distortion) of a sample grid: the webcam image cropped to
    `crop` and resized to `width` x `height`. Pixel centres at integer coordinates (OpenCV)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple

    @staticmethod
    def of(meta: dict, width: int, height: int) -> "Grid":
        k = meta["intrinsics"]
        x0, y0, cw, ch = meta["crop"]
        sx, sy = width / cw, height / ch
        return Grid(
            width,
            height,
            k["fx"] * sx,
            k["fy"] * sy,
            (k["cx"] + 0.5 - x0) * sx - 0.5,
            (k["cy"] + 0.5 - y0) * sy - 0.5,
            tuple(k.get("distortion", (0.0,) * 5)),
        )

    def rays(self):
        """Normalised rays (x, y) of every pixel, each [height, width]."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return _undistort(self.distortion, (u - self.cx) / self.fx, (v - self.cy) / self.fy)

    def project(self, x, y, z):
        """Pixel coordinates of camera-frame directions (x, y, z), z > 0."""
        xd, yd = _distort(self.distortion, x / z, y / z)
        return self.fx * xd + self.cx, self.fy * yd + self.cy


def source_positions(grid: Grid, rotation: np.ndarray):
    """For each pixel of the rotated camera: where it looks in the source grid (u, v) and r_z,
    the source ray's z when the rotated ray has z = 1 (z' = z / r_z)."""
    x, y = grid.rays()
    r = np.tensordot(rotation.T, np.stack([x, y, np.ones_like(x)]), axes=1)
    rz = r[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = grid.project(r[0], r[1], np.where(rz > 1e-9, rz, np.nan))
    return u, v, rz


def warp_slices(stack: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear resampling of every slice [N, H, W, 3] at (u, v); black outside the image."""
    n, h, w, c = stack.shape
    inside = (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    uc = np.clip(np.nan_to_num(u, nan=-1.0), 0, w - 1)
    vc = np.clip(np.nan_to_num(v, nan=-1.0), 0, h - 1)
    x0 = np.minimum(np.floor(uc).astype(np.intp), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(vc).astype(np.intp), h - 2 if h > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax = (uc - x0)[None, :, :, None]
    ay = (vc - y0)[None, :, :, None]
    s = stack.astype(np.float32)
    top = s[:, y0, x0] * (1 - ax) + s[:, y0, x1] * ax
    bottom = s[:, y1, x0] * (1 - ax) + s[:, y1, x1] * ax
    out = top * (1 - ay) + bottom * ay
    out[:, ~inside] = 0
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def warp_depth(depth, mask, support, u, v, rz, edge_ratio: float):
    """Depth, mask and support of the rotated camera; see the module's rules."""
    h, w = depth.shape
    valid = mask.astype(bool) & (depth > 0) & np.isfinite(depth)
    finite = np.isfinite(u) & np.isfinite(v)
    uf, vf = np.where(finite, u, -10.0), np.where(finite, v, -10.0)
    x0, y0 = np.floor(uf).astype(np.intp), np.floor(vf).astype(np.intp)
    in4 = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    xa, ya = np.clip(x0, 0, w - 1), np.clip(y0, 0, h - 1)
    xb, yb = np.clip(x0 + 1, 0, w - 1), np.clip(y0 + 1, 0, h - 1)
    corners = [(ya, xa), (ya, xb), (yb, xa), (yb, xb)]
    cv = np.stack([valid[c] for c in corners])
    cd = np.stack([depth[c] for c in corners]).astype(np.float64)
    all_valid = in4 & cv.all(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        smooth = all_valid & (cd.max(axis=0) <= edge_ratio * cd.min(axis=0))
    ax, ay = uf - x0, vf - y0
    bil = (cd[0] * (1 - ax) + cd[1] * ax) * (1 - ay) + (cd[2] * (1 - ax) + cd[3] * ax) * ay
    xn, yn = np.rint(uf).astype(np.intp), np.rint(vf).astype(np.intp)
    inn = (xn >= 0) & (yn >= 0) & (xn < w) & (yn < h)
    xn, yn = np.clip(xn, 0, w - 1), np.clip(yn, 0, h - 1)
    near_ok = inn & valid[yn, xn]
    z = np.where(smooth, bil, np.where(near_ok, depth[yn, xn], 0.0))
    ok = (smooth | near_ok) & (rz > 1e-9)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(ok, z / rz, 0.0).astype(np.float32)
    sup = np.where(ok, support[yn, xn], 0).astype(support.dtype)
    return out, ok.astype(np.uint8), sup


def rotation_matrix(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R = Rz(roll) Rx(pitch) Ry(yaw): maps source-camera coordinates to the rotated camera's."""
    a, b, c = np.radians([yaw_deg, pitch_deg, roll_deg])
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ rx @ ry


def apply(sample: Sample, rotation: np.ndarray, copy: int = 0, edge_ratio: float = 1.05) -> Sample:
    """`sample` as the camera turned by `rotation` would have recorded it."""
    n, ih, iw, _ = sample.stack.shape
    oh, ow = sample.depth.shape
    u, v, _ = source_positions(Grid.of(sample.meta, iw, ih), rotation)
    stack = warp_slices(sample.stack, u, v)
    du, dv, drz = source_positions(Grid.of(sample.meta, ow, oh), rotation)
    depth, mask, support = warp_depth(sample.depth, sample.mask, sample.support, du, dv, drz, edge_ratio)
    meta = dict(sample.meta)
    meta["augmentation"] = {"copy": copy, "rotation": rotation.tolist()}
    meta["valid_outputs"] = int(mask.sum())
    # The raw source stack is the camera's own view: it is not turned with the copy.
    return Sample(sample.key, sample.capture, stack, depth, mask, support, meta, copy)


@dataclasses.dataclass(frozen=True)
class Augment:
    """K seeded perspective perturbations per capture (the report used K = 10).

    `copies` yields the sample itself (copy 0, when `keep_original`) and then its K perturbed
    copies (1..K). Rotations are uniform in +-`max_turn_deg` about the vertical and horizontal
    axes and +-`max_roll_deg` about the optical axis.
    """

    k: int = 10
    seed: int = 0
    max_turn_deg: float = 5.0
    max_roll_deg: float = 5.0
    keep_original: bool = True
    depth_edge_ratio: float = 1.05

    def __post_init__(self):
        if self.k < 0:
            raise ValueError(f"Augment.k is {self.k}; use 0 or more copies")
        if not (0 <= self.max_turn_deg < 45 and 0 <= self.max_roll_deg < 45):
            raise ValueError("Augment angles must be between 0 and 45 degrees")
        if self.depth_edge_ratio < 1:
            raise ValueError("Augment.depth_edge_ratio must be at least 1")

    @property
    def per_sample(self) -> int:
        """Samples out per sample in."""
        return self.k + (1 if self.keep_original else 0)

    def rotation(self, capture: str, copy: int) -> np.ndarray:
        """The rotation of copy `copy` (1..K) of every sample of `capture`."""
        rng = np.random.default_rng([self.seed, zlib.crc32(capture.encode()), copy])
        t, r = self.max_turn_deg, self.max_roll_deg
        return rotation_matrix(rng.uniform(-t, t), rng.uniform(-t, t), rng.uniform(-r, r))

    def copy(self, sample: Sample, index: int) -> Sample:
        """Output `index` (0 .. per_sample - 1) of `sample`."""
        c = index if self.keep_original else index + 1
        if c == 0:
            return sample
        return apply(sample, self.rotation(sample.capture, c), c, self.depth_edge_ratio)

    def copies(self, sample: Sample) -> Iterator[Sample]:
        for i in range(self.per_sample):
            yield self.copy(sample, i)
