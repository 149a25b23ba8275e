"""Clips as model input: uint8 frames (as ``WindowDataset`` and the reader pool deliver them) -> the
normalised float video the encoder reads. Frames stay uint8 until they reach the device: a quarter of the
bytes through the DataLoader's worker queues."""

from __future__ import annotations

import torch
from torch import Tensor

# V-JEPA 2 normalises frames with the ImageNet statistics
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


def clip_tensor(frames: Tensor, device: torch.device | str | None = None) -> Tensor:
    """uint8 clips (B, T, H, W, 3) -> normalised float32 video (B, 3, T, H, W) on ``device``."""
    if frames.ndim != 5 or frames.shape[-1] != 3:
        raise ValueError(f"expected uint8 clips (B, T, H, W, 3), got {tuple(frames.shape)}")
    x = frames.to(device, non_blocking=True).permute(0, 4, 1, 2, 3).float().div_(255.0)
    mean = torch.tensor(IMAGE_MEAN, device=x.device).view(1, 3, 1, 1, 1)
    std = torch.tensor(IMAGE_STD, device=x.device).view(1, 3, 1, 1, 1)
    return (x - mean) / std
