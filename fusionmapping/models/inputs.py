"""F_est's image input: the one resize and scaling that training and inference share."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import Tensor


def resize_image(image: np.ndarray, height: int, width: int) -> Tensor:
    """(H0, W0, 3) uint8 RGB -> (3, height, width) uint8 tensor, area-resized.

    The one resize used by training and inference, so both see the same pixels.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got {image.shape}")
    if image.shape[:2] != (height, width):
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).contiguous()


def image_to_tensor(image: np.ndarray, height: int, width: int) -> Tensor:
    """(H0, W0, 3) uint8 RGB -> (3, height, width) float32 in [0, 1] (see :func:`resize_image`)."""
    return to_unit_float(resize_image(image, height, width))


def to_unit_float(image_u8: Tensor) -> Tensor:
    """uint8 image tensor -> float32 in [0, 1] (a new tensor)."""
    return image_u8.float().div_(255.0)
