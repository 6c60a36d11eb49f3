"""Datasets for the reader's unit tests, in the layout focus-dataset writes (the end-to-end
test in tests/e2e/tests/dataset.rs reads what the real writer wrote)."""

import hashlib
import io
import json
import os
import tarfile

import numpy as np

SKIP_WITHOUT_TORCH = "torch is not installed (FOCUSD_REQUIRE_TORCH=1 makes this a failure)"


def optional_torch():
    """torch, or None where it is not installed (FOCUSD_REQUIRE_TORCH=1 makes that an error)."""
    try:
        import torch
    except ImportError:
        if os.environ.get("FOCUSD_REQUIRE_TORCH"):
            raise
        return None
    return torch


def meta(capture, seq, n, width=320, height=240, crop=(40, 0, 240, 240), fx=300.0, distortion=(0.0,) * 5):
    return {
        "schema_version": 1,
        "sequence": seq,
        "capture": capture,
        "focus_controls": list(range(n)),
        "focus_distances_m": [0.5 + i for i in range(n)],
        "lens": None,
        "intrinsics": {"width": width, "height": height, "fx": fx, "fy": fx,
                       "cx": (width - 1) / 2, "cy": (height - 1) / 2, "distortion": list(distortion)},
        "crop": list(crop),
        "valid_outputs": 0,
        "sweep_start_nanos": 0,
        "sweep_end_nanos": 1,
        "stack_sent_nanos": 2,
        "sample_sent_nanos": 3,
    }


def npy(a):
    b = io.BytesIO()
    np.save(b, a, allow_pickle=False)
    return b.getvalue()


def random_sample(rng, capture, seq, n=3, size=(24, 32), out=(6, 8)):
    stack = rng.integers(0, 256, size=(n, *size, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 4.0, size=out).astype(np.float32)
    mask = (rng.uniform(size=out) > 0.2).astype(np.uint8)
    depth[mask == 0] = 0
    support = rng.integers(0, 50, size=out, dtype=np.uint16)
    return {"stack": stack, "depth": depth, "mask": mask, "support": support, "meta": meta(capture, seq, n)}


def write(directory, shards, split_test=()):
    """`shards`: a list of lists of samples (dicts as random_sample makes)."""
    os.makedirs(directory, exist_ok=True)
    entries, captures = [], []
    for i, samples in enumerate(shards):
        name = f"focusd-{i:06d}.tar"
        buf = io.BytesIO()
        caps = []
        with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as t:
            for s in samples:
                key = f"{s['meta']['capture']}-{s['meta']['sequence']:08d}"
                members = [("stack.npy", npy(s["stack"])), ("depth.npy", npy(s["depth"])),
                           ("mask.npy", npy(s["mask"])), ("support.npy", npy(s["support"])),
                           ("json", json.dumps(s["meta"]).encode())]
                members += [(f"{suffix}", npy(a)) for suffix, a in s.get("raw", {}).items()]
                for suffix, data in members:
                    info = tarfile.TarInfo(f"{key}.{suffix}")
                    info.size = len(data)
                    t.addfile(info, io.BytesIO(data))
                if s["meta"]["capture"] not in caps:
                    caps.append(s["meta"]["capture"])
        data = buf.getvalue()
        with open(os.path.join(directory, name), "wb") as f:
            f.write(data)
        entries.append({"name": name, "samples": len(samples), "bytes": len(data),
                        "sha256": hashlib.sha256(data).hexdigest(), "captures": caps})
        captures += [c for c in caps if c not in captures]
    manifest = {
        "schema_version": 1,
        "members": {},
        "calibration": None,
        "shards": entries,
        "split": {"test_fraction": 0.15, "seed": 0,
                  "train": [c for c in captures if c not in split_test],
                  "test": [c for c in captures if c in split_test]},
        "gaps": [],
        "raw_stacks_missing": 0,
    }
    with open(os.path.join(directory, "manifest.json"), "w") as f:
        json.dump(manifest, f)
    return manifest
