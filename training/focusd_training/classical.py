"""Classical depth from focus on a dataset's test stacks, for `evaluate`'s baseline: this runs
the project's own `focus-dff offline` (the live consumer's code and `[dff]` settings) on the
source stacks a dataset keeps with `[dataset] raw-stacks`, and reads back what it wrote. No
depth from focus is computed in Python.

`focus-dff` is looked for as given (`--focus-dff`), then `$FOCUSD_DFF`, then on `PATH`, then
in the clone's `target/release/` (this package run from a checkout).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from typing import Optional

import numpy as np


class ClassicalError(Exception):
    """The classical baseline cannot run: the message says why and what to do."""


def find_focus_dff(given: Optional[str] = None) -> str:
    """The `focus-dff` binary to run."""
    for cand in (given, os.environ.get("FOCUSD_DFF")):
        if cand:
            if not (os.path.isfile(cand) and os.access(cand, os.X_OK)):
                raise ClassicalError(f"{cand} is not an executable focus-dff")
            return cand
    on_path = shutil.which("focus-dff")
    if on_path:
        return on_path
    here = os.path.dirname(os.path.abspath(__file__))
    clone = os.path.join(here, "..", "..", "target", "release", "focus-dff")
    if os.access(clone, os.X_OK):
        return os.path.normpath(clone)
    raise ClassicalError(
        "no focus-dff found (--focus-dff, $FOCUSD_DFF, PATH, target/release): build it with "
        "`cargo build --release -p focus-dff` or install the focusd package"
    )


@dataclass
class Classical:
    """focus-dff's results on one split: per sample key, depth at the output grid (0 = none)
    and, at full resolution, depth and confidence (loaded on demand)."""

    directory: str
    summary: dict
    out: dict = field(default_factory=dict)
    #: wall-clock seconds of the whole `focus-dff offline` run
    seconds: float = 0.0
    #: the temporary directory `run` made (removed by `cleanup`), None when given one
    made: Optional[str] = None

    def cleanup(self) -> None:
        """Removes the temporary directory `run` made (full-resolution results are large)."""
        if self.made:
            shutil.rmtree(self.made, ignore_errors=True)
            self.made = None

    def full(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """(depth_m, confidence) of one sample at full resolution."""
        d = np.load(os.path.join(self.directory, f"{key}.depth.npy"))
        c = np.load(os.path.join(self.directory, f"{key}.confidence.npy"))
        return d, c

    def mean_compute_millis(self) -> float:
        ms = [s["compute_millis"] for s in self.summary["samples"]]
        return float(np.mean(ms)) if ms else float("nan")


def has_raw_stacks(dataset) -> bool:
    """Whether the dataset kept its source stacks (`[dataset] raw-stacks`)."""
    # Any sample: one whose stack was gone before it came is written without (and counted).
    return any("raw.npy" in e.members for e in dataset.index())


def run(data: str, split: str, binary: str, config: Optional[str] = None, work: Optional[str] = None) -> Classical:
    """Runs `focus-dff offline DATA --split SPLIT` into `work` (a private temporary directory
    when not given) and loads its output-grid depth."""
    import time

    made = None if work else tempfile.mkdtemp(prefix="focusd-classical-")
    work = work or made
    cmd = [binary]
    if config:
        cmd += ["--config", config]
    cmd += ["offline", data, "--split", split, "--out", work]
    started = time.monotonic()
    p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seconds = time.monotonic() - started
    if p.returncode != 0:
        if made:
            shutil.rmtree(made, ignore_errors=True)
        tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
        raise ClassicalError(f"{' '.join(cmd)} exited {p.returncode}: " + " | ".join(tail))
    directory = os.path.join(work, os.path.basename(os.path.normpath(data)))
    with open(os.path.join(directory, "offline.json")) as f:
        summary = json.load(f)
    out = {s["key"]: np.load(os.path.join(directory, f"{s['key']}.depth_out.npy")) for s in summary["samples"]}
    return Classical(directory, summary, out, seconds, made)
