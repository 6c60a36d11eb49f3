"""Stack records on disk: the one file form of a focal stack, written by `focusctl dump`,
`focus-sim render` and `focus-dff offline`, read here into numpy arrays.

A record is a directory: `stack.json` (the header's facts: per-slice focus controls and
in-focus distances, lens, intrinsics, timestamps), `slice_000.png` … (lossless 8-bit RGB),
and float32 metre arrays (0 = invalid) `ground_truth.npy`, `depth_sensor.npy`, `depth.npy` with
`confidence.npy` where present. A depth result's confidence is -1 (`FARTHER_THAN_BOUND`) for a
pixel known only to be farther than `depth_far_bound_m`.

    python -m focusd.record DIR [--json]     # prints what a record holds
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

FORMAT = "focusd-stack-record"
VERSION = 1
FARTHER_THAN_BOUND = -1.0


class RecordError(Exception):
    """A record that cannot be read: the message names the file and what is wrong."""


@dataclass
class StackRecord:
    path: Path
    meta: dict
    slices: np.ndarray  # (N, H, W, 3) uint8
    ground_truth_m: np.ndarray | None = None  # (H, W) float32
    depth_sensor_m: np.ndarray | None = None  # (h, w) float32, the sensor's own grid
    depth_m: np.ndarray | None = None  # (H, W) float32
    confidence: np.ndarray | None = None  # (H, W) float32
    focus_controls: list = field(default_factory=list)
    in_focus_m: list = field(default_factory=list)  # None where the focus is at infinity

    @property
    def far_bound_m(self) -> float | None:
        return self.meta.get("depth_far_bound_m")


def _array(path: Path, shape: tuple[int, int]) -> np.ndarray:
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise RecordError(f"{path}: cannot be read as .npy ({e})") from e
    if a.dtype != np.float32 or a.shape != shape:
        raise RecordError(
            f"{path}: is {a.dtype} {a.shape}, stack.json says float32 {shape}")
    return a


def read_record(path: str | Path) -> StackRecord:
    """Reads the record in directory `path`; raises RecordError naming what is wrong."""
    d = Path(path)
    meta_path = d / "stack.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as e:
        raise RecordError(f"{meta_path}: not a focusd stack record ({e})") from e
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise RecordError(
            f"{meta_path}: format {meta.get('format')!r} version {meta.get('version')}, "
            f"this reader reads {FORMAT!r} version {VERSION}")
    w, h = int(meta["width"]), int(meta["height"])
    slices = np.empty((len(meta["slices"]), h, w, 3), dtype=np.uint8)
    for i, s in enumerate(meta["slices"]):
        p = d / s["file"]
        try:
            with Image.open(p) as img:
                a = np.asarray(img.convert("RGB"))
        except OSError as e:
            raise RecordError(f"{p}: cannot be read as PNG ({e})") from e
        if a.shape != (h, w, 3):
            raise RecordError(f"{p}: is {a.shape[1]}x{a.shape[0]}, stack.json says {w}x{h}")
        slices[i] = a
    rec = StackRecord(
        path=d,
        meta=meta,
        slices=slices,
        focus_controls=[s["focus_control"] for s in meta["slices"]],
        in_focus_m=[s.get("in_focus_distance_m") for s in meta["slices"]],
    )
    if meta.get("ground_truth"):
        rec.ground_truth_m = _array(d / "ground_truth.npy", (h, w))
    sensor = meta.get("depth_sensor")
    if sensor:
        rec.depth_sensor_m = _array(d / "depth_sensor.npy", (sensor["height"], sensor["width"]))
    if meta.get("depth_method"):
        rec.depth_m = _array(d / "depth.npy", (h, w))
        rec.confidence = _array(d / "confidence.npy", (h, w))
    return rec


def summary(rec: StackRecord) -> dict:
    """What the CLI prints: shapes, focus, and sums a caller can compare."""
    def arr(a):
        if a is None:
            return None
        valid = a > 0
        return {"shape": list(a.shape), "valid": int(valid.sum()),
                "sum": float(a[valid].astype(np.float64).sum())}
    out = {
        "slices_shape": list(rec.slices.shape),
        "slices_sum": int(rec.slices.astype(np.uint64).sum()),
        "focus_controls": rec.focus_controls,
        "in_focus_m": rec.in_focus_m,
        "ground_truth": arr(rec.ground_truth_m),
        "depth_sensor": arr(rec.depth_sensor_m),
        "depth": arr(rec.depth_m),
        "far_bound_m": rec.far_bound_m,
    }
    if rec.confidence is not None:
        out["farther_pixels"] = int((rec.confidence == FARTHER_THAN_BOUND).sum())
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Read a focusd stack record.")
    p.add_argument("record", help="the record's directory")
    p.add_argument("--json", action="store_true", help="print JSON")
    args = p.parse_args(argv)
    try:
        rec = read_record(args.record)
    except RecordError as e:
        print(f"focusd.record: {e}", file=sys.stderr)
        return 2
    s = summary(rec)
    if args.json:
        print(json.dumps(s))
    else:
        n, h, w, _ = s["slices_shape"]
        print(f"{args.record}: {n} slices of {w}x{h} at focus {s['focus_controls']}")
        for k in ("ground_truth", "depth_sensor", "depth"):
            if s[k]:
                print(f"  {k}: {s[k]['shape']}, {s[k]['valid']} valid pixels")
    return 0


if __name__ == "__main__":
    sys.exit(main())
