"""Self-supervised depth losses (Monodepth2's formulation, paper Sec. III-B) and the warp behind them.

The target frame t is explained by its neighbours f in {t-1, t+1}: every target pixel is lifted
to 3D with the predicted depth, moved into frame f with the known relative pose
``T_f_t = inv(P_f) @ P_t`` (camera-to-world poses P from LiDAR odometry, no pose network),
projected with K and used to sample frame f. The photometric error between the target and each
warped source (0.85 SSIM + 0.15 L1) is reduced by a per-pixel minimum over sources (occlusions
are usually visible in one of them); pixels where an *unwarped* source already matches better
(static camera, objects moving with it) are auto-masked out. An edge-aware smoothness term on
the mean-normalised disparity regularises textureless areas. Every decoder scale is upsampled
to the input resolution before the photometric loss (Monodepth2's fix for texture-copy
artefacts at coarse scales).

All functions are batch-agnostic: nothing depends on the batch size or is precomputed for it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from ..models.depth import DepthOutput


@dataclass(frozen=True)
class DepthLossConfig:
    """Weights and switches of the self-supervised depth loss."""

    ssim_weight: float = 0.85
    """alpha in alpha * (1 - SSIM) / 2 + (1 - alpha) * L1."""
    smoothness_weight: float = 1e-3
    """Edge-aware disparity smoothness weight (Monodepth2's ``disparity_smoothness``)."""
    min_reprojection: bool = True
    """Per-pixel minimum over source frames (else their average)."""
    automask: bool = True
    """Drop pixels whose identity (unwarped) reprojection error is lower than the warped one."""
    photometric_weight: float = 1.0
    """Weight of the photometric term (1: the paper's self-supervision; 0 leaves the smoothness,
    LiDAR and 3D-Mask terms)."""
    lidar_weight: float = 0.0
    """Weight of the optional sparse-LiDAR depth term (0 = purely self-supervised, the paper). The
    training platform carries the LiDAR, so this departs from the paper's self-supervision but not
    from what the platform has."""
    lidar_error: Literal["abs", "log"] = "abs"
    """LiDAR term per pixel: ``abs`` = |d - r| in metres (far points weigh most), ``log`` =
    |log d - log r| (a relative error, as AbsRel measures)."""
    mask_weight: float = 0.0
    """Weight of an optional 3D-Mask consistency term: mean relative error ``|d - m| / m`` of the
    prediction on the pixels where the 3D-Mask gives F_est the laser's depth m (0 = off, the
    paper). It uses nothing beyond F_est's own input; fused variants only."""
    prior_weight: float = 0.0
    """Weight of an L1 penalty on the correction a network with the laser prior adds to it (mean
    |head output| in logit units over scales and pixels; 0 = off): the network departs from the
    laser-only depth only where the other terms pay for it."""
    confidence_weight: float = 0.0
    """Weight of a supervised term on a confidence-prior network's two outputs, over the pixels with
    a LiDAR return (0 = off): the LiDAR term (``lidar_error``) on its own depth, so that it keeps
    learning where the blend trusts the laser, plus a binary cross-entropy pulling the confidence
    w towards 1 where the laser-only depth is nearer the LiDAR than the own depth (in log depth)
    and towards 0 where it is farther. Without it w learns only through the blend's gradient."""

    def __post_init__(self) -> None:
        from ..errors import ConfigError

        if not 0.0 <= self.ssim_weight <= 1.0:
            raise ConfigError(f"ssim_weight must be in [0, 1], got {self.ssim_weight}")
        if min(self.smoothness_weight, self.lidar_weight, self.mask_weight, self.photometric_weight,
               self.prior_weight, self.confidence_weight) < 0:
            raise ConfigError("loss weights must be non-negative")


@dataclass
class LossTerms:
    """The loss and its parts (scalars); ``total`` is what is back-propagated."""

    total: Tensor
    photometric: Tensor
    smoothness: Tensor
    lidar: Tensor
    mask: Tensor
    """The 3D-Mask consistency term (0 when ``mask_weight`` is 0)."""
    prior: Tensor
    """The laser-prior correction penalty (0 when ``prior_weight`` is 0)."""
    confidence: Tensor
    """The confidence prior's supervised term (0 when ``confidence_weight`` is 0)."""
    automask_fraction: Tensor
    """Share of pixels kept by auto-masking (1.0 when auto-masking is off)."""

    def as_floats(self) -> dict[str, float]:
        return {k: float(getattr(self, k).detach()) for k in
                ("total", "photometric", "smoothness", "lidar", "mask", "prior", "confidence",
                 "automask_fraction")}


# -- geometry -------------------------------------------------------------------------------


def backproject(depth_m: Tensor, inv_K: Tensor) -> Tensor:
    """Lift a depth image to camera-frame points.

    Args:
        depth_m: (B, 1, H, W) z-depth.
        inv_K: (B, 3, 3) inverse intrinsics at this resolution.

    Returns:
        (B, 3, H*W) points; pixel (u, v) is the centre of column u, row v (as geometry.py).
    """
    B, _, H, W = depth_m.shape
    v, u = torch.meshgrid(torch.arange(H, device=depth_m.device, dtype=depth_m.dtype),
                          torch.arange(W, device=depth_m.device, dtype=depth_m.dtype), indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])  # (3, HW)
    rays = inv_K @ pix  # (B, 3, HW)
    return rays * depth_m.reshape(B, 1, H * W)


def project_to_grid(points: Tensor, K: Tensor, T: Tensor, height: int, width: int,
                    eps: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Transform points with ``T`` and project with ``K`` to a ``grid_sample`` grid.

    Args:
        points: (B, 3, N) points in the source camera of ``T`` (N = height * width).
        K: (B, 3, 3) intrinsics.
        T: (B, 4, 4) rigid transform into the camera that is sampled.

    Returns:
        grid: (B, H, W, 2) sampling locations normalised to [-1, 1] (align_corners=False units).
        in_front: (B, 1, H, W) bool, the transformed point lies in front of the camera.
    """
    B = points.shape[0]
    cam = T[:, :3, :3] @ points + T[:, :3, 3:]  # (B, 3, N)
    z = cam[:, 2:3]
    pix = K @ (cam / z.clamp(min=eps))  # (B, 3, N)
    u = pix[:, 0] * (2.0 / width) + (1.0 / width - 1.0)  # pixel centre u -> (2u + 1) / W - 1
    v = pix[:, 1] * (2.0 / height) + (1.0 / height - 1.0)
    grid = torch.stack([u, v], dim=-1).reshape(B, height, width, 2)
    return grid, (z > eps).reshape(B, 1, height, width)


def warp(source: Tensor, depth_m: Tensor, K: Tensor, T_source_target: Tensor) -> tuple[Tensor, Tensor]:
    """Resample ``source`` into the target view using the target's depth and the relative pose.

    Args:
        source: (B, C, H, W) source image.
        depth_m: (B, 1, H, W) target depth.
        K: (B, 3, 3) intrinsics of both views at this resolution.
        T_source_target: (B, 4, 4) target camera -> source camera (``inv(P_source) @ P_target``).

    Returns:
        warped: (B, C, H, W) source seen from the target (border padding outside the image).
        valid: (B, 1, H, W) bool, the point is in front of the source camera and inside its image.
    """
    B, _, H, W = depth_m.shape
    points = backproject(depth_m, torch.linalg.inv(K))  # (B, 3, HW)
    grid, in_front = project_to_grid(points, K, T_source_target, H, W)
    warped = F.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=False)
    inside = (grid.abs() <= 1.0).all(dim=-1).unsqueeze(1)  # (B, 1, H, W)
    return warped, in_front & inside


# -- photometric terms ----------------------------------------------------------------------


_SSIM_C1, _SSIM_C2 = 0.01 ** 2, 0.03 ** 2


def _box3(x: Tensor) -> Tensor:
    """3x3 mean with reflection padding, (B, C, H, W) -> (B, C, H, W). A depthwise convolution:
    its forward + backward is cheaper than ``avg_pool2d``'s on the CPU."""
    C = x.shape[1]
    kernel = x.new_full((C, 1, 3, 3), 1.0 / 9.0)
    return F.conv2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), kernel, groups=C)


class PhotometricTarget:
    """A target image prepared for many comparisons: its SSIM statistics are computed once.

    ``error(pred)`` is ``ssim_weight * (1 - SSIM) / 2 + (1 - ssim_weight) * L1``, averaged over
    channels, per pixel: (B, 1, H, W). SSIM uses 3x3 windows with reflection padding.
    """

    def __init__(self, target: Tensor, ssim_weight: float = 0.85):
        self.target = target
        self.ssim_weight = ssim_weight
        if ssim_weight > 0:
            mu_y, yy = _box3(torch.cat([target, target * target], 1)).chunk(2, dim=1)
            self.mu_y, self.sigma_y = mu_y, yy - mu_y ** 2

    def ssim_dissimilarity(self, pred: Tensor) -> Tensor:
        """(1 - SSIM(pred, target)) / 2 per pixel and channel, in [0, 1]."""
        mu_x, xx, xy = _box3(torch.cat([pred, pred * pred, pred * self.target], 1)).chunk(3, dim=1)
        sigma_x, sigma_xy = xx - mu_x ** 2, xy - mu_x * self.mu_y
        num = (2 * mu_x * self.mu_y + _SSIM_C1) * (2 * sigma_xy + _SSIM_C2)
        den = (mu_x ** 2 + self.mu_y ** 2 + _SSIM_C1) * (sigma_x + self.sigma_y + _SSIM_C2)
        return ((1 - num / den) / 2).clamp(0, 1)

    def error(self, pred: Tensor) -> Tensor:
        l1 = (pred - self.target).abs().mean(1, keepdim=True)
        if self.ssim_weight == 0:
            return l1
        ssim = self.ssim_dissimilarity(pred).mean(1, keepdim=True)
        return self.ssim_weight * ssim + (1 - self.ssim_weight) * l1


def ssim_dissimilarity(x: Tensor, y: Tensor) -> Tensor:
    """(1 - SSIM) / 2 per pixel and channel over 3x3 windows (reflection padded), in [0, 1]."""
    return PhotometricTarget(y).ssim_dissimilarity(x)


def photometric_error(pred: Tensor, target: Tensor, ssim_weight: float = 0.85) -> Tensor:
    """(B, 1, H, W) per-pixel error: ssim_weight * (1-SSIM)/2 + (1 - ssim_weight) * L1, channel mean."""
    return PhotometricTarget(target, ssim_weight).error(pred)


def edge_aware_smoothness(disp: Tensor, image: Tensor) -> Tensor:
    """Mean |d disp| weighted by exp(-|d image|), on disparity divided by its per-image mean
    (so the term cannot be lowered by shrinking the disparity)."""
    disp = disp / (disp.mean(dim=(2, 3), keepdim=True) + 1e-7)
    dx = (disp[..., :, 1:] - disp[..., :, :-1]).abs()
    dy = (disp[..., 1:, :] - disp[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


# -- the loss -------------------------------------------------------------------------------


def _sparse_depth_error(depth_m: Tensor, reference_m: Tensor, *, error: str = "abs") -> Tensor:
    """Mean per-pixel error over the pixels where the reference depth ``reference_m`` (B, 1, H, W)
    is > 0 (0 where it has none): ``abs`` |d - r|, ``relative`` |d - r| / r, ``log`` |log d - log r|."""
    valid = reference_m > 0
    if not bool(valid.any()):
        return depth_m.new_zeros(())
    r, d = reference_m[valid], depth_m[valid]
    if error == "log":
        return (torch.log(d) - torch.log(r)).abs().mean()
    err = (d - r).abs()
    return (err / r if error == "relative" else err).mean()


def _masked_mean(per_pixel: Tensor, samples: Tensor | None) -> Tensor:
    """Mean of (B, ...) ``per_pixel`` over the samples flagged in ``samples`` (B,) bool (None: all)."""
    if samples is None or bool(samples.all()):
        return per_pixel.mean()
    per_sample = per_pixel.reshape(per_pixel.shape[0], -1).mean(1)
    w = samples.to(per_sample.dtype)
    return (per_sample * w).sum() / w.sum().clamp(min=1.0)


def confidence_term(output: DepthOutput, prior_depth_m: Tensor, lidar_depth_m: Tensor, *,
                    error: str = "log") -> Tensor:
    """The confidence prior's supervised term (``DepthLossConfig.confidence_weight``) at scale 0.

    ``prior_depth_m`` (B, 1, H, W) the laser-only depth the network blended, ``lidar_depth_m``
    (B, 1, H, W) the sparse LiDAR depth (0 = no return). Over the LiDAR pixels: the own depth's
    LiDAR error plus BCE(w, [laser-only error < own error]), the errors in log depth."""
    valid = lidar_depth_m > 0
    if not bool(valid.any()):
        return lidar_depth_m.new_zeros(())
    own, r = output.own_depth_m[0][valid], lidar_depth_m[valid]
    laser_err = (torch.log(prior_depth_m[valid]) - torch.log(r)).abs()
    own_err = (torch.log(own) - torch.log(r)).abs()
    trust_laser = (laser_err < own_err).to(own.dtype)                  # the better of the two, per pixel
    w = output.confidence[0][valid].clamp(1e-6, 1 - 1e-6)
    return _sparse_depth_error(output.own_depth_m[0], lidar_depth_m, error=error) + \
        F.binary_cross_entropy(w, trust_laser)


def self_supervised_loss(output: DepthOutput, *, target: Tensor, sources: Tensor, K: Tensor,
                         T_source_target: Tensor, config: DepthLossConfig,
                         lidar_depth_m: Tensor | None = None, mask_depth_m: Tensor | None = None,
                         prior_depth_m: Tensor | None = None,
                         photometric_samples: Tensor | None = None) -> LossTerms:
    """Monodepth2's loss with external poses.

    Args:
        output: the network's prediction for the target frame.
        target: (B, 3, H, W) target image in [0, 1].
        sources: (B, S, 3, H, W) source images (t-1, t+1).
        K: (B, 3, 3) intrinsics at H x W.
        T_source_target: (B, S, 4, 4) target camera -> source camera.
        config: weights.
        lidar_depth_m: (B, 1, H, W) sparse LiDAR depth (0 = no point); used if lidar_weight > 0.
        mask_depth_m: (B, 1, H, W) 3D-Mask depth (0 = unmasked); used if mask_weight > 0.
        prior_depth_m: (B, 1, H, W) the laser-only depth the network was given; used if
            confidence_weight > 0.
        photometric_samples: (B,) bool, the samples the photometric term covers (the others stood
            still); None: all.
    """
    S = sources.shape[1]
    H, W = target.shape[-2:]
    # identity reprojection: how well each unwarped source already explains the target
    photo = PhotometricTarget(target, config.ssim_weight)
    identity = torch.cat([photo.error(sources[:, s]) for s in range(S)], 1)
    identity = identity + 1e-5  # ties go to the warped source (deterministic tie-break)
    photometric, smooth = target.new_zeros(()), target.new_zeros(())
    kept = target.new_ones(())
    for scale, (disp, depth_s) in enumerate(zip(output.disp, output.depth_m)):
        # upsample in inverse depth (as Monodepth2 upsamples the disparity), then warp at full size
        depth = depth_s if depth_s.shape[-2:] == (H, W) else 1.0 / F.interpolate(
            1.0 / depth_s, size=(H, W), mode="bilinear", align_corners=False)  # (B, 1, H, W)
        reproj = torch.cat([photo.error(warp(sources[:, s], depth, K, T_source_target[:, s])[0])
                            for s in range(S)], 1)  # (B, S, H, W)
        if not config.min_reprojection:
            reproj = reproj.mean(1, keepdim=True)
            ident = identity.mean(1, keepdim=True)
        else:
            ident = identity
        if config.automask:
            both = torch.cat([ident, reproj], 1)  # (B, S' + S, H, W)
            best, idx = both.min(1)
            use = idx >= ident.shape[1]  # the warped source won
            # masked pixels contribute their (constant) identity error
            photometric = photometric + _masked_mean(best, photometric_samples)
            if scale == 0:
                kept = use.float().mean()
        else:
            photometric = photometric + _masked_mean(reproj.min(1).values, photometric_samples)
        image_s = target if disp.shape[-2:] == (H, W) else F.interpolate(
            target, size=disp.shape[-2:], mode="bilinear", align_corners=False)
        smooth = smooth + edge_aware_smoothness(disp, image_s) / (2 ** scale)
    n = len(output.disp)
    photometric, smooth = photometric / n, smooth / n
    total = config.photometric_weight * photometric + config.smoothness_weight * smooth
    lidar = mask = target.new_zeros(())
    if config.lidar_weight > 0:
        if lidar_depth_m is None:
            raise ValueError("lidar_weight > 0 needs lidar_depth_m in the batch")
        lidar = _sparse_depth_error(output.depth_full_m, lidar_depth_m, error=config.lidar_error)
        total = total + config.lidar_weight * lidar
    if config.mask_weight > 0:
        if mask_depth_m is None:
            raise ValueError("mask_weight > 0 needs the 3D-Mask in the batch (a fused variant)")
        mask = _sparse_depth_error(output.depth_full_m, mask_depth_m, error="relative")
        total = total + config.mask_weight * mask
    prior = target.new_zeros(())
    if config.prior_weight > 0:
        if output.correction is None:
            raise ValueError("prior_weight > 0 needs a network with the laser prior (--prior laser)")
        prior = sum(c.abs().mean() for c in output.correction) / len(output.correction)
        total = total + config.prior_weight * prior
    confidence = target.new_zeros(())
    if config.confidence_weight > 0:
        if output.confidence is None or prior_depth_m is None or lidar_depth_m is None:
            raise ValueError("confidence_weight > 0 needs a confidence-prior network, its laser-only depth and "
                             "the LiDAR depth in the batch")
        confidence = confidence_term(output, prior_depth_m, lidar_depth_m, error=config.lidar_error)
        total = total + config.confidence_weight * confidence
    return LossTerms(total=total, photometric=photometric, smoothness=smooth, lidar=lidar, mask=mask,
                     prior=prior, confidence=confidence, automask_fraction=kept)
