"""Reading the shards `focus-dataset` writes, with numpy and the standard library only.

A dataset directory holds `manifest.json` and `focusd-NNNNNN.tar` WebDataset shards. Each
sample is five tar members sharing a key (`<capture>-<source sequence>`):

* `<key>.stack.npy`   uint8 [N, H, W, 3], the slices at the model input;
* `<key>.depth.npy`   float32 [h, w], registered depth in metres, 0 where invalid;
* `<key>.mask.npy`    uint8 [h, w], 1 where depth is valid;
* `<key>.support.npy` uint16 [h, w], webcam pixels each depth value averages;
* `<key>.json`        sequence, capture, focus controls and distances, lens, intrinsics, crop,
  timestamps.

With `[dataset] raw-stacks`, also the source stack as the daemon published it (in
`Sample.raw`): `raw.npy` (uint8 [N, H, W, bytes per pixel], the slices at full resolution in
their wire format, `meta["raw"]["format"]`), `raw_depth.npy` (the depth sensor's depth, its
own frame) and `raw_ground_truth.npy` (the simulator's exact depth, webcam frame).

`Dataset` checks the manifest's schema version, each shard's size and SHA-256 against the
manifest, and that each shard holds the samples it lists, and raises `DatasetError` naming the
file and the fix otherwise. The train/test split is the manifest's, by capture.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import tarfile
from typing import Iterator, Optional

import numpy as np

#: The manifest and member layout this reader understands (`focus-dataset`'s SCHEMA_VERSION).
SCHEMA_VERSION = 1

#: The members of every sample, by suffix.
MEMBERS = ("stack.npy", "depth.npy", "mask.npy", "support.npy", "json")

#: The members a sample may have besides (`[dataset] raw-stacks`), by suffix, and their names
#: in `Sample.raw`.
RAW_MEMBERS = {"raw.npy": "slices", "raw_depth.npy": "depth", "raw_ground_truth.npy": "ground_truth"}


class DatasetError(Exception):
    """A dataset that cannot be read as written: the message names the file and the fix."""


@dataclasses.dataclass
class Sample:
    """One registered sample as `focus-register` published it."""

    key: str
    capture: str
    #: uint8 [N, H, W, 3]
    stack: np.ndarray
    #: float32 [h, w], metres, 0 where invalid
    depth: np.ndarray
    #: uint8 [h, w], 1 where depth is valid
    mask: np.ndarray
    #: uint16 [h, w]
    support: np.ndarray
    #: the sample's JSON member
    meta: dict
    #: which augmented copy this is (0 = the sample as written)
    copy: int = 0
    #: the source stack with `[dataset] raw-stacks`: "slices", "depth", "ground_truth"
    raw: dict = dataclasses.field(default_factory=dict)

    @property
    def focus_distances_m(self) -> np.ndarray:
        """The in-focus distance of each slice, metres (float32 [N]; inf = focused at infinity)."""
        # JSON has no infinity: the writer's null is a slice focused at infinity. Writers before
        # that was fixed wrote 0 for it (no slice is ever in focus at 0 m).
        d = self.meta["focus_distances_m"]
        return np.asarray([np.inf if x is None or x <= 0 else x for x in d], dtype=np.float32)


@dataclasses.dataclass(frozen=True)
class _Entry:
    """Where one sample's members are inside its shard: (offset, size) by suffix."""

    shard: str
    key: str
    members: dict


def _split_name(name: str) -> tuple[str, str]:
    base = name.rsplit("/", 1)[-1]
    key, _, suffix = base.partition(".")
    return key, suffix


def _decode(suffix: str, data: bytes, where: str):
    try:
        if suffix == "json":
            return json.loads(data)
        return np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - any decoding failure is a corrupt member
        raise DatasetError(f"{where}: cannot decode ({e}); the shard is corrupt, re-copy it") from e


class Dataset:
    """A dataset directory written by `focus-dataset`.

    `split` is "train", "test" or None (every capture). `verify` checks each shard's size and
    SHA-256 against the manifest before it is read (once per shard and `Dataset`). `raw=False`
    leaves the source stacks (`[dataset] raw-stacks`, ~10 MB a sample) unread: training does
    not need them.
    """

    def __init__(self, directory: str | os.PathLike, split: Optional[str] = None, verify: bool = True, raw: bool = True):
        self.dir = os.fspath(directory)
        self.verify = verify
        self.raw = raw
        path = os.path.join(self.dir, "manifest.json")
        try:
            with open(path, "rb") as f:
                self.manifest = json.load(f)
        except FileNotFoundError as e:
            raise DatasetError(
                f"{path} does not exist: point at a directory focus-dataset wrote "
                "(its [dataset] dir)"
            ) from e
        except (OSError, ValueError) as e:
            raise DatasetError(f"{path} is not readable JSON ({e}); the dataset is damaged") from e
        version = self.manifest.get("schema_version") if isinstance(self.manifest, dict) else None
        if version != SCHEMA_VERSION:
            raise DatasetError(
                f"{path} has schema version {version!r}; this reader reads version "
                f"{SCHEMA_VERSION}: use the focusd_training that came with the focus-dataset "
                "that wrote it"
            )
        for field in ("shards", "split"):
            if field not in self.manifest:
                raise DatasetError(f"{path} has no {field!r}; the manifest is damaged")
        if split not in (None, "train", "test"):
            raise ValueError(f"split is {split!r}; use 'train', 'test' or None")
        self.split = split
        sp = self.manifest["split"]
        self.captures = list(sp["train"] + sp["test"]) if split is None else list(sp[split])
        self._wanted = set(self.captures)
        self._verified: set[str] = set()
        self._index: Optional[list[_Entry]] = None

    @property
    def shards(self) -> list[dict]:
        """The manifest's shard entries (name, samples, bytes, sha256, captures) this split reads."""
        return [s for s in self.manifest["shards"] if self._wanted.intersection(s["captures"])]

    @property
    def gaps(self) -> list[dict]:
        """Samples lost before they reached the writer, as the manifest records them."""
        return list(self.manifest.get("gaps", []))

    def _check(self, entry: dict) -> str:
        path = os.path.join(self.dir, entry["name"])
        if not self.verify or entry["name"] in self._verified:
            return path
        try:
            size = os.path.getsize(path)
        except OSError as e:
            raise DatasetError(
                f"shard {path} is listed in manifest.json but cannot be read ({e.strerror}); "
                "restore it from where the dataset was copied"
            ) from e
        if size < entry["bytes"]:
            raise DatasetError(
                f"shard {path} is truncated: {size} bytes, manifest.json lists {entry['bytes']}; "
                "re-copy it (an interrupted copy?)"
            )
        if size > entry["bytes"]:
            raise DatasetError(
                f"shard {path} is {size} bytes, manifest.json lists {entry['bytes']}: it is not the "
                "file focus-dataset wrote; re-copy it"
            )
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        if h.hexdigest() != entry["sha256"]:
            raise DatasetError(
                f"shard {path} is corrupt: its SHA-256 is {h.hexdigest()}, manifest.json lists "
                f"{entry['sha256']}; re-copy it"
            )
        self._verified.add(entry["name"])
        return path

    def _entries(self, entry: dict) -> list[_Entry]:
        """The samples of one shard, with their members' positions, checked for completeness."""
        path = self._check(entry)
        groups: dict[str, dict] = {}
        order: list[str] = []
        try:
            with tarfile.open(path, mode="r:") as t:
                for m in t:
                    if not m.isfile():
                        continue
                    key, suffix = _split_name(m.name)
                    if key not in groups:
                        groups[key] = {}
                        order.append(key)
                    groups[key][suffix] = (m.offset_data, m.size)
        except (tarfile.TarError, OSError, EOFError) as e:
            raise DatasetError(f"shard {path} is not a readable tar ({e}); re-copy it") from e
        if len(order) != entry["samples"]:
            raise DatasetError(
                f"shard {path} holds {len(order)} samples, manifest.json lists {entry['samples']}; "
                "the shard is damaged: re-copy it"
            )
        out = []
        for key in order:
            missing = [s for s in MEMBERS if s not in groups[key]]
            if missing:
                raise DatasetError(
                    f"shard {path}: sample {key} has no {', '.join(missing)}; the shard is damaged"
                )
            out.append(_Entry(entry["name"], key, groups[key]))
        return out

    def index(self) -> list[_Entry]:
        """Every sample of the split, in shard order (built once, reading the tar headers only)."""
        if self._index is None:
            idx = []
            for s in self.shards:
                idx.extend(e for e in self._entries(s) if self._capture_of(e) in self._wanted)
            self._index = idx
        return self._index

    def _capture_of(self, e: _Entry) -> str:
        # Keys are `<capture>-<8-digit sequence>`.
        return e.key.rsplit("-", 1)[0]

    def __len__(self) -> int:
        return len(self.index())

    def load(self, e: _Entry) -> Sample:
        """Reads one indexed sample."""
        path = self._check(self._shard_entry(e.shard))
        parts = {}
        with open(path, "rb") as f:
            for suffix in MEMBERS + tuple(m for m in RAW_MEMBERS if self.raw and m in e.members):
                offset, size = e.members[suffix]
                f.seek(offset)
                data = f.read(size)
                if len(data) != size:
                    raise DatasetError(f"shard {path} is truncated inside {e.key}.{suffix}; re-copy it")
                parts[suffix] = _decode(suffix, data, f"shard {path}, member {e.key}.{suffix}")
        meta = parts["json"]
        version = meta.get("schema_version")
        if version != SCHEMA_VERSION:
            raise DatasetError(
                f"shard {path}, sample {e.key}: schema version {version!r}, this reader reads "
                f"{SCHEMA_VERSION}"
            )
        stack, depth, mask = parts["stack.npy"], parts["depth.npy"], parts["mask.npy"]
        if stack.ndim != 4 or stack.shape[3] != 3 or depth.shape != mask.shape:
            raise DatasetError(
                f"shard {path}, sample {e.key}: shapes stack {stack.shape}, depth {depth.shape}, "
                f"mask {mask.shape} do not fit together; the shard is damaged"
            )
        raw = {name: parts[m] for m, name in RAW_MEMBERS.items() if m in parts}
        return Sample(e.key, meta["capture"], stack, depth, mask, parts["support.npy"], meta, raw=raw)

    def _shard_entry(self, name: str) -> dict:
        for s in self.manifest["shards"]:
            if s["name"] == name:
                return s
        raise DatasetError(f"{name} is not in manifest.json")

    def __iter__(self) -> Iterator[Sample]:
        """The split's samples in order, read shard by shard (sequential I/O)."""
        for s in self.shards:
            for e in self._entries(s):
                if self._capture_of(e) in self._wanted:
                    yield self.load(e)

    def samples(self, augment=None) -> Iterator[Sample]:
        """The split's samples; with an `Augment`, each followed by its augmented copies."""
        for s in self:
            if augment is None:
                yield s
            else:
                yield from augment.copies(s)
