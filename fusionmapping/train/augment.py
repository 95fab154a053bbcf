"""Training-time augmentation of :class:`~fusionmapping.train.datasets.DepthBatch` (Monodepth2's).

* **Colour jitter** (probability 0.5 per sample): brightness, contrast and saturation factors in
  [0.8, 1.2] and a hue rotation of up to +-0.1 turn, the same for the target and its sources. Only
  the network's input changes (``DepthBatch.network_image``); the photometric loss compares the
  original colours, as in Monodepth2.
* **Horizontal flip** (probability 0.5 per sample): target, sources, 3D-Mask, prior and LiDAR depth are
  mirrored together, so is the geometry: with ``S = diag(-1, 1, 1, 1)`` the relative pose becomes
  ``S T S`` and the principal point ``cx -> W - 1 - cx`` (pixel centres at integer u), which keeps
  the warp exact (a flipped pixel ``u' = W - 1 - u`` of the point ``(-x, y, z)``).

Randomness comes from a generator the caller seeds from (seed, step, rank), so a resumed run
augments exactly as an uninterrupted one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from .datasets import DepthBatch


@dataclass(frozen=True)
class AugmentConfig:
    """Which augmentations training applies."""

    color_jitter: bool = False
    """Monodepth2's colour jitter on the network input (see the module docstring)."""
    flip: bool = False
    """Horizontal flip of the whole sample, poses and intrinsics included."""

    @property
    def enabled(self) -> bool:
        return self.color_jitter or self.flip


_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])


def _gray(x: Tensor) -> Tensor:
    """(..., 3, H, W) -> (..., 1, H, W) luma."""
    w = x.new_tensor([0.299, 0.587, 0.114]).reshape(3, 1, 1)
    return (x * w).sum(-3, keepdim=True)


def jitter_colors(images: Tensor, brightness: Tensor, contrast: Tensor, saturation: Tensor, hue: Tensor) -> Tensor:
    """(B, ..., 3, H, W) images in [0, 1], per-sample factors (B,) -> jittered images in [0, 1].

    Brightness scales, contrast moves away from the image's mean luma, saturation from each
    pixel's luma, hue rotates the chroma plane of YIQ by ``2 pi hue``."""
    shape = (-1,) + (1,) * (images.ndim - 1)
    x = images * brightness.reshape(shape)
    mean = _gray(x).mean(dim=(-2, -1), keepdim=True)
    x = (x - mean) * contrast.reshape(shape) + mean
    g = _gray(x)
    x = (x - g) * saturation.reshape(shape) + g
    yiq = torch.einsum("ij,...jhw->...ihw", _YIQ.to(x), x)
    a = (2 * math.pi * hue).reshape(shape[:-3] + (1, 1))
    i, q = yiq[..., 1, :, :], yiq[..., 2, :, :]
    yiq = torch.stack([yiq[..., 0, :, :], i * torch.cos(a) - q * torch.sin(a), i * torch.sin(a) + q * torch.cos(a)], -3)
    return torch.einsum("ij,...jhw->...ihw", torch.linalg.inv(_YIQ).to(x), yiq).clamp(0.0, 1.0)


def flip_batch(batch: DepthBatch, which: Tensor) -> DepthBatch:
    """Mirror the samples ``which`` (B,) bool of ``batch`` left-right, images and geometry."""
    if not bool(which.any()):
        return batch

    def flip(t: Tensor | None) -> Tensor | None:
        if t is None:
            return None
        sel = which.reshape((-1,) + (1,) * (t.ndim - 1))
        return torch.where(sel, t.flip(-1), t)

    W = batch.image.shape[-1]
    K = batch.K.clone()
    K[which, 0, 2] = (W - 1) - K[which, 0, 2]
    S = torch.diag(batch.T_source_target.new_tensor([-1.0, 1.0, 1.0, 1.0]))
    T = batch.T_source_target.clone()
    T[which] = S @ T[which] @ S
    return replace(batch, image=flip(batch.image), sources=flip(batch.sources), K=K, T_source_target=T,
                   mask_depth_m=flip(batch.mask_depth_m), lidar_depth_m=flip(batch.lidar_depth_m),
                   prior_depth_m=flip(batch.prior_depth_m),
                   network_image=flip(batch.network_image))


def augment_batch(batch: DepthBatch, config: AugmentConfig, generator: torch.Generator) -> DepthBatch:
    """The augmented batch (a new object; ``batch`` is unchanged). CPU tensors."""
    B = batch.batch_size
    if config.color_jitter:
        u = torch.rand(5, B, generator=generator)
        on = u[0] < 0.5
        f = lambda r: torch.where(on, 0.8 + 0.4 * r, torch.ones_like(r))  # noqa: E731
        hue = torch.where(on, 0.2 * u[4] - 0.1, torch.zeros_like(u[4]))
        batch = replace(batch, network_image=jitter_colors(batch.image, f(u[1]), f(u[2]), f(u[3]), hue))
    if config.flip:
        batch = flip_batch(batch, torch.rand(B, generator=generator) < 0.5)
    return batch
