#!/usr/bin/env python3
"""numpy/OpenCV reference of focus-dff's pipeline, for the speed comparison in benches/dff.rs.

Same maths as the Rust crate: BT.601 luma in float32, the focus measure with replicated
borders and a normalised box window, argmax over slices, Gaussian peak fit (parabolic
fallback), confidence 1 - mean/peak, thin-lens control -> depth. Times the whole pipeline
from the RGB bytes to depth (file reading excluded) and prints one JSON line.

Usage: dff_reference.py STACK.u8 WIDTH HEIGHT CONTROLS(comma list) MEASURE WINDOW
       MIN_ENERGY MIN_CONFIDENCE FOCAL_MM V_MIN_MM V_MAX_MM C_MIN C_MAX REPS OUT_CONTROL.f32
"""
import json
import sys
import time

import cv2
import numpy as np

REPL = cv2.BORDER_REPLICATE


def measure(gray, name, window, step):
    box = lambda img: cv2.boxFilter(img, cv2.CV_32F, (window, window), normalize=True, borderType=REPL)
    if name == "LAPM":
        # Taps at -step, 0, +step (Nayar's modified Laplacian with a step).
        kx = np.zeros((1, 2 * step + 1), np.float32)
        kx[0, 0], kx[0, step], kx[0, -1] = -1.0, 2.0, -1.0
        ex = np.abs(cv2.filter2D(gray, cv2.CV_32F, kx, borderType=REPL))
        ey = np.abs(cv2.filter2D(gray, cv2.CV_32F, kx.T, borderType=REPL))
        return box(ex + ey)
    if name == "TENG":
        gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3, borderType=REPL)
        gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3, borderType=REPL)
        return box(gx * gx + gy * gy)
    if name == "LAPV":
        lap = cv2.Laplacian(gray, cv2.CV_32F, ksize=1, borderType=REPL)
        m = box(lap)
        return np.maximum(box(lap * lap) - m * m, 0.0)
    if name == "GLVA":
        g = gray - 128.0
        m = box(g)
        return np.maximum(box(g * g) - m * m, 0.0)
    raise SystemExit(f"unknown measure {name}")


def dff(stack, controls, name, window, min_energy, min_conf, lens, step):
    n = stack.shape[0]
    focus = np.empty(stack.shape[:3], np.float32)
    for s in range(n):
        gray = cv2.cvtColor(stack[s].astype(np.float32), cv2.COLOR_RGB2GRAY)
        focus[s] = measure(gray, name, window, step)
    idx = focus.argmax(axis=0)
    peak = np.take_along_axis(focus, idx[None], 0)[0]
    left = np.take_along_axis(focus, np.clip(idx - 1, 0, n - 1)[None], 0)[0]
    right = np.take_along_axis(focus, np.clip(idx + 1, 0, n - 1)[None], 0)[0]
    conf = np.clip(1.0 - focus.mean(axis=0) / np.maximum(peak, 1e-30), 0.0, 1.0)
    # Gaussian fit, parabolic fallback.
    with np.errstate(divide="ignore", invalid="ignore"):
        la, lb, lc = np.log(left), np.log(peak), np.log(right)
        den_g = la - 2 * lb + lc
        d_g = 0.5 * (la - lc) / den_g
        den_p = left - 2 * peak + right
        d_p = np.where(den_p < 0, 0.5 * (left - right) / den_p, 0.0)
        ok_g = (left > 0) & (peak > 0) & (right > 0) & (den_g < 0)
        delta = np.clip(np.where(ok_g, d_g, d_p), -0.5, 0.5)
    pos = np.clip(idx + delta, 0, n - 1)
    i0 = np.minimum(np.floor(pos).astype(np.int64), n - 2)
    t = pos - i0
    c = controls[i0] + t * (controls[i0 + 1] - controls[i0])
    f, v0, v1, c0, c1 = lens
    v = v0 + (c - c0) / (c1 - c0) * (v1 - v0)
    depth = np.where(v > f, f * v / (v - f) / 1000.0, 0.0)
    valid = (peak > min_energy) & (conf >= min_conf) & (idx > 0) & (idx < n - 1) & (depth > 0)
    return np.where(valid, depth, 0.0).astype(np.float32), np.where(valid, c, np.nan).astype(np.float32)


def main():
    a = sys.argv[1:]
    path, w, h = a[0], int(a[1]), int(a[2])
    controls = np.array([float(x) for x in a[3].split(",")], np.float64)
    name, window = a[4], int(a[5])
    min_energy, min_conf = float(a[6]), float(a[7])
    lens = (float(a[8]), float(a[9]), float(a[10]), float(a[11]), float(a[12]))
    reps, out = int(a[13]), a[14]
    step = int(a[15]) if len(a) > 15 else 1
    stack = np.fromfile(path, np.uint8).reshape(len(controls), h, w, 3)
    dff(stack, controls, name, window, min_energy, min_conf, lens, step)  # warm-up
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        depth, ctrl = dff(stack, controls, name, window, min_energy, min_conf, lens, step)
        times.append(time.perf_counter() - t0)
    ctrl.tofile(out)
    print(json.dumps({
        "median_ms": 1000.0 * float(np.median(times)),
        "min_ms": 1000.0 * float(np.min(times)),
        "cv2_threads": cv2.getNumThreads(),
        "coverage": float((depth > 0).mean()),
    }))


if __name__ == "__main__":
    main()
