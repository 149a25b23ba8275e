"""Training samples of stages 2-4: a window of ``WindowDataset`` (its conditions, targets and, online, its
clip) plus, from a latent cache, the arrays the cache holds for that window."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset as TorchDataset

from dawn_data.latent_cache import LatentCache
from dawn_data.window_dataset import WindowDataset, collate


class CachedWindows(TorchDataset):
    """Item i -> window i of ``windows`` + the cached arrays ``names`` of that window. Batches are read in
    one call per shard (``__getitems__``, which the DataLoader prefers over per-item reads)."""

    def __init__(self, cache: LatentCache, windows: WindowDataset, names: tuple[str, ...]) -> None:
        self.cache, self.windows, self.names = cache, windows, names
        self.positions = cache.positions_of(windows.window_ids)

    def __len__(self) -> int:
        return len(self.windows)

    def __getitems__(self, indices: list[int]) -> dict[str, Any]:
        batch = collate([self.windows[int(i)] for i in indices])
        rows = self.positions[np.asarray(indices, dtype=np.int64)]
        for name in self.names:
            batch[name] = torch.from_numpy(np.ascontiguousarray(self.cache.read(name, rows)))
        return batch

    def __getitem__(self, i: int) -> dict[str, Any]:
        return {k: v[0] for k, v in self.__getitems__([i]).items()}


def collate_windows(batch: dict[str, Any] | list[dict[str, Any]]) -> dict[str, Any]:
    """A batch that ``__getitems__`` made already, or a list of items -> the batch."""
    return batch if isinstance(batch, dict) else collate(batch)


def to_device(batch: dict[str, Tensor], device: torch.device, keys: tuple[str, ...]) -> dict[str, Any]:
    return {k: batch[k].to(device, non_blocking=True) for k in keys if k in batch}
