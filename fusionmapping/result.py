"""FusionResult: everything one frame's pass through the pipeline produced.

This is the one object the viewer, the recorder, the figures and the evaluation consume
(``fusionmapping.pipeline.Pipeline`` makes it). Point clouds are in the current Velodyne frame
(x forward, y left, z up), float32; per-point arrays of a cloud share its row order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .data.types import Frame, LaserScan, LocalMap, Mask3D


@dataclass
class PointErrors:
    """Per-point error of a pseudo-LiDAR cloud against Map_t (nearest-neighbour based)."""

    error_m: np.ndarray
    """(N,) float32 3D distance to the nearest Map_t point (NaN when there is no map)."""
    bev_m: np.ndarray
    """(N,) float32 horizontal (x, y) part of the offset to that nearest point."""
    height_m: np.ndarray
    """(N,) float32 signed vertical part (point z minus map z)."""


@dataclass
class FrameMetrics:
    """Per-frame metrics; None where the frame has no reference to compute it against. The 2D ones
    compare F_est's metric depth with the projected LiDAR (all pixels;
    :func:`fusionmapping.evaluation.metrics.depth_metrics`)."""

    abs_rel: float | None = None
    """Mean |d - d*| / d* (unitless)."""
    sq_rel: float | None = None
    """Mean (d - d*)^2 / d* (metres)."""
    rmse: float | None = None
    """Root mean squared depth error (metres)."""
    rmse_log: float | None = None
    """Root mean squared error of log depth (unitless)."""
    delta1: float | None = None
    """Fraction of pixels with max(d / d*, d* / d) < 1.25."""
    delta2: float | None = None
    """The same below 1.25^2."""
    delta3: float | None = None
    """The same below 1.25^3."""
    emd_hat: float | None = None
    """EMD between hat PL_t and Map_t (metres; protocol in fusionmapping.evaluation.metrics)."""
    emd_tilde: float | None = None
    """EMD between tilde PL_t and Map_t (metres); None without F_refine."""
    efs_hat: float | None = None
    """Euclidean fitness score of hat PL_t against Map_t (m^2)."""
    efs_tilde: float | None = None
    """The same for tilde PL_t (m^2); None without F_refine."""
    num_long_tail: int = 0
    """hat PL_t points labelled long-tail (:func:`fusionmapping.evaluation.diagnostics.label_points`)."""
    num_misaligned: int = 0
    """hat PL_t points labelled misaligned (the same labels)."""

    def as_dict(self) -> dict[str, float | int | None]:
        return dict(self.__dict__)


@dataclass
class FusionResult:
    """One frame through laser extraction, 3D-Mask, F_est, back-projection, F_refine, diagnostics."""

    frame: Frame
    laser: LaserScan
    mask: Mask3D
    depth_m: np.ndarray
    """(H, W) float32 predicted depth at the image's own resolution."""
    pl_hat_velo: np.ndarray
    """(N, 3) float32 preliminary pseudo-LiDAR hat PL_t."""
    pl_uv: np.ndarray
    """(N, 2) int32 pixel (u, v) each pseudo-LiDAR point came from (shared by hat and tilde)."""
    pl_tilde_velo: np.ndarray | None
    """(N, 3) float32 refined pseudo-LiDAR tilde PL_t, or None when refinement is off."""
    local_map: LocalMap | None
    """Map_t, or None where there is none (no poses, unreadable or empty map)."""
    errors_hat: PointErrors | None
    """Errors of hat PL_t against Map_t; NaN for points beyond Map_t's crop radius (no reference)."""
    errors_tilde: PointErrors | None
    long_tail: np.ndarray
    """(N,) bool long-tail label of hat PL_t points (definition: fusionmapping.evaluation.diagnostics)."""
    misaligned: np.ndarray
    """(N,) bool misaligned label of hat PL_t points."""
    metrics: FrameMetrics
    variant: str
    """Fusion variant of F_est: ``none``, ``ef1``, ``ef2``, ``ef3`` or ``laser-only``."""
    band_score: np.ndarray
    """(H, W) float32 depth-discontinuity score of the prediction, at image resolution (computed
    on F_est's network-resolution output and resized); the band the labels use is
    ``band_score > DiagnosticsConfig.band_rel_residual`` (:func:`fusionmapping.evaluation.diagnostics.band_score`)."""
    notes: list[str] = field(default_factory=list)
    """Fallbacks used and other diagnostics, in words (shown by the viewer)."""
    timings_ms: dict[str, float] = field(default_factory=dict)
    """Wall time per stage."""
