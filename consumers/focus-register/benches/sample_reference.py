"""The registration consumer's per-stack work in numpy/OpenCV, step for step: dense
registration (centre and corner rays undistorted once, every depth pixel's footprint splatted
with a z-buffer), flying-pixel removal, the opening of the valid region, the edge-preserving
Gaussian blur, the slices' area resize and the valid-only downsampling to the output size.
Run by `cargo bench -p focus-register --bench sample`, which passes the inputs and compares
the outputs.

usage: sample_reference.py DIR REPS   (DIR holds slices.u8, kinect.f32, params.json;
writes depth.f32 and prints {"median_ms": ..., "min_ms": ...})
"""

import json
import sys
import time

import cv2
import numpy as np

d = sys.argv[1]
reps = int(sys.argv[2])
p = json.load(open(f"{d}/params.json"))
W, H, N = p["width"], p["height"], p["slices"]
slices = np.fromfile(f"{d}/slices.u8", dtype=np.uint8).reshape(N, H, W, 3)
sk = p["sensor"]
SW, SH = sk["width"], sk["height"]
kinect = np.fromfile(f"{d}/kinect.f32", dtype=np.float32).reshape(SH, SW)
R = np.array(p["rotation"], dtype=np.float64)
t = np.array(p["translation_m"], dtype=np.float64)
wk = p["webcam"]
Kw = np.array([[wk["fx"], 0, wk["cx"]], [0, wk["fy"], wk["cy"]], [0, 0, 1]], dtype=np.float64)
dw = np.array(wk["distortion"], dtype=np.float64)
Ks = np.array([[sk["fx"], 0, sk["cx"]], [0, sk["fy"], sk["cy"]], [0, 0, 1]], dtype=np.float64)
ds = np.array(sk["distortion"], dtype=np.float64)
x0, y0, cw, ch = p["crop"]
iw, ih, ow, oh = p["shape"]
edge, radius, sigma, min_support = p["edge_rel"], p["open_radius_px"], p["blur_sigma_px"], p["min_support"]
crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)


def rays(us, vs):
    pts = np.stack([us.ravel(), vs.ravel()], axis=1).astype(np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(pts, Ks, ds, None, None, None, crit).reshape(-1, 2)


# Cached once, as the Rust side caches its rays.
uu, vv = np.meshgrid(np.arange(SW), np.arange(SH))
centre_rays = rays(uu, vv)
cu, cv_ = np.meshgrid(np.arange(SW + 1) - 0.5, np.arange(SH + 1) - 0.5)
corner_rays = rays(cu, cv_).reshape(SH + 1, SW + 1, 2)
rvec, _ = cv2.Rodrigues(R)


def project(P):
    return cv2.projectPoints(P.reshape(-1, 1, 3), rvec, t, Kw, dw)[0].reshape(-1, 2)


def register():
    z = kinect.ravel().astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    zi = z[ok]
    vi, ui = np.nonzero(ok.reshape(SH, SW))
    centre = centre_rays[ok] * zi[:, None]
    Pc = np.column_stack([centre, zi])
    zw = (Pc @ R.T + t)[:, 2].astype(np.float32)
    c = project(Pc)
    corners = []
    for dv, du in ((0, 0), (0, 1), (1, 0), (1, 1)):
        r = corner_rays[vi + dv, ui + du] * zi[:, None]
        corners.append(project(np.column_stack([r, zi])))
    cs = np.stack(corners)
    lo, hi = cs.min(axis=0), cs.max(axis=0)
    a, b = np.ceil(lo), np.floor(hi)
    small = (a > b) | (hi - lo > 6.0)
    cr = np.round(c)
    a = np.where(small, cr, a)
    b = np.where(small, cr, b)
    a = np.maximum(a, 0)
    b[:, 0] = np.minimum(b[:, 0], W - 1)
    b[:, 1] = np.minimum(b[:, 1], H - 1)
    zbuf = np.full(H * W, np.inf, dtype=np.float32)
    span = (b - a).astype(np.int64)
    a = a.astype(np.int64)
    for dy in range(7):
        for dx in range(7):
            m = (span[:, 0] >= dx) & (span[:, 1] >= dy)
            if not m.any():
                continue
            idx = (a[m, 1] + dy) * W + a[m, 0] + dx
            np.minimum.at(zbuf, idx, zw[m])
    zbuf[~np.isfinite(zbuf)] = 0
    return zbuf.reshape(H, W)


def shifted(img, dx, dy, fill=0.0):
    out = np.full_like(img, fill)
    ys = slice(max(dy, 0), H + min(dy, 0))
    yd = slice(max(-dy, 0), H + min(-dy, 0))
    xs = slice(max(dx, 0), W + min(dx, 0))
    xd = slice(max(-dx, 0), W + min(-dx, 0))
    out[yd, xd] = img[ys, xs]
    return out


def clean(depth):
    valid = depth > 0
    tol = edge * depth
    nearer = np.zeros_like(valid)
    farther = np.zeros_like(valid)
    same = np.zeros_like(valid)
    anyv = np.zeros_like(valid)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dx == 0 and dy == 0:
                continue
            n = shifted(depth, dx, dy)
            nv = n > 0
            anyv |= nv
            nearer |= nv & (n < depth - tol)
            farther |= nv & (n > depth + tol)
            same |= nv & (np.abs(n - depth) <= tol)
    depth = np.where(valid & ((nearer & farther) | (anyv & ~same)), 0, depth).astype(np.float32)
    if radius > 0:
        k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
        m = (depth > 0).astype(np.uint8)
        opened = cv2.dilate(cv2.erode(m, k, borderValue=1), k, borderValue=0)
        depth = np.where(opened.astype(bool), depth, 0).astype(np.float32)
    if sigma > 0:
        r = int(np.ceil(3 * sigma))
        g = np.exp(-(np.arange(r + 1) ** 2) / (2 * sigma * sigma)).astype(np.float32)
        valid = depth > 0
        tol = edge * depth
        num = np.zeros_like(depth)
        den = np.zeros_like(depth)
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                n = shifted(depth, dx, dy)
                w = g[abs(dy)] * g[abs(dx)] * ((n > 0) & (np.abs(n - depth) <= tol))
                num += w * n
                den += w
        depth = np.where(valid, num / np.maximum(den, 1e-30), 0).astype(np.float32)
    return depth


def downsample(depth):
    c = depth[y0 : y0 + ch, x0 : x0 + cw]
    by, bx = ch // oh, cw // ow
    blocks = c.reshape(oh, by, ow, bx).transpose(0, 2, 1, 3).reshape(oh, ow, by * bx)
    vals = np.where(blocks > 0, blocks, np.nan)
    n_valid = (blocks > 0).sum(axis=2)
    # The lower middle value, as the Rust side takes it.
    srt = np.sort(vals, axis=2)
    mid = np.maximum(n_valid - 1, 0) // 2
    med = np.take_along_axis(srt, mid[..., None], axis=2)[..., 0]
    keep = (blocks > 0) & (np.abs(blocks - med[..., None]) <= edge * med[..., None])
    support = keep.sum(axis=2)
    mean = np.where(support > 0, (blocks * keep).sum(axis=2) / np.maximum(support, 1), 0)
    out = np.where((support >= min_support * by * bx) & (n_valid > 0), mean, 0).astype(np.float32)
    return out, support


def run():
    depth = clean(register())
    small = [cv2.resize(slices[i, y0 : y0 + ch, x0 : x0 + cw], (iw, ih), interpolation=cv2.INTER_AREA) for i in range(N)]
    out, support = downsample(depth)
    return out, support, small


times = []
for _ in range(reps):
    t0 = time.perf_counter()
    out, support, small = run()
    times.append((time.perf_counter() - t0) * 1e3)
times.sort()
out.astype(np.float32).tofile(f"{d}/depth.f32")
print(json.dumps({"median_ms": times[len(times) // 2], "min_ms": times[0]}))
