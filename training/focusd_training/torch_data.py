"""PyTorch datasets over `focus-dataset` shards (torch is imported here only).

Each item is a dict of tensors:

* `stack`: uint8 [N, 3, H, W], the slices (normalise in the model or a transform);
* `depth`: float32 [h, w], metres, 0 where invalid;
* `mask`: bool [h, w];
* `focus_distances_m`: float32 [N];
* `key`, `capture`: strings; `copy`: the augmented copy (0 = as written).
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from torch.utils.data import Dataset, IterableDataset, get_worker_info

from .augment import Augment
from .shards import Dataset as Shards
from .shards import Sample


def to_tensors(s: Sample) -> dict:
    """One sample as the dict of tensors both datasets yield."""
    return {
        "stack": torch.from_numpy(np.ascontiguousarray(s.stack.transpose(0, 3, 1, 2))),
        "depth": torch.from_numpy(np.ascontiguousarray(s.depth, dtype=np.float32)),
        "mask": torch.from_numpy(s.mask.astype(bool)),
        "focus_distances_m": torch.from_numpy(s.focus_distances_m),
        "key": s.key,
        "capture": s.capture,
        "copy": s.copy,
    }


class FocusDataset(Dataset):
    """Random access to one split; with `augment`, `len` counts every augmented copy."""

    def __init__(self, directory, split: Optional[str] = "train", augment: Optional[Augment] = None, verify: bool = True):
        # The source stacks stay on disk: no model reads them.
        self.shards = Shards(directory, split=split, verify=verify, raw=False)
        self.augment = augment
        self.index = self.shards.index()

    def __len__(self) -> int:
        return len(self.index) * (self.augment.per_sample if self.augment else 1)

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(f"index {i} of a dataset of {len(self)}")
        per = self.augment.per_sample if self.augment else 1
        s = self.shards.load(self.index[i // per])
        if self.augment:
            s = self.augment.copy(s, i % per)
        return to_tensors(s)


class FocusIterableDataset(IterableDataset):
    """Streams one split shard by shard (sequential reads); DataLoader workers take every
    `num_workers`-th shard. With `shuffle_seed`, shards come in a seeded order per epoch
    (`set_epoch`)."""

    def __init__(self, directory, split: Optional[str] = "train", augment: Optional[Augment] = None, verify: bool = True, shuffle_seed: Optional[int] = None):
        self.directory, self.split, self.augment, self.verify = directory, split, augment, verify
        self.shuffle_seed = shuffle_seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self):
        shards = Shards(self.directory, split=self.split, verify=self.verify, raw=False)
        entries = shards.shards
        if self.shuffle_seed is not None:
            order = np.random.default_rng([self.shuffle_seed, self.epoch]).permutation(len(entries))
            entries = [entries[i] for i in order]
        info = get_worker_info()
        if info is not None:
            entries = entries[info.id :: info.num_workers]
        for entry in entries:
            for e in shards._entries(entry):
                if shards._capture_of(e) not in shards._wanted:
                    continue
                s = shards.load(e)
                for c in self.augment.copies(s) if self.augment else (s,):
                    yield to_tensors(c)
