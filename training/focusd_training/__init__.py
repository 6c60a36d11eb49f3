"""focusd's training package: datasets over `focus-dataset` shards, the report's perspective
augmentation, and (with torch) PyTorch datasets.

    from focusd_training import Dataset, Augment
    for s in Dataset("data", split="train").samples(augment=Augment(k=10, seed=0)):
        s.stack, s.depth, s.mask, s.focus_distances_m

`focusd_training.torch_data` has `FocusDataset` (random access) and `FocusIterableDataset`
(streaming); it is the only module that imports torch.
"""

from .augment import Augment, Grid, apply, rotation_matrix
from .shards import SCHEMA_VERSION, Dataset, DatasetError, Sample

__all__ = ["Augment", "Dataset", "DatasetError", "Grid", "SCHEMA_VERSION", "Sample", "apply", "rotation_matrix"]
