"""Long tails and misalignment: operational definitions of the paper's two problems.

Per-point error (:func:`point_errors`)
    For every pseudo-LiDAR point p, ``error = |p - m|`` with m the nearest Map_t point (3D,
    cKDTree), split into ``bev = |(p - m).xy|`` and signed ``height = p.z - m.z``.

Erroneous point
    ``error > max(error_abs_m, error_rel * range(p))`` with ``range`` the distance from the
    Velodyne origin: depth error of a camera grows with distance, and Map_t is sparser far away.

Depth-discontinuity band (:func:`discontinuity_band`, computed on the *predicted* depth image)
    A pixel is in the band when the inverse depth around it is not explained by a plane: every
    planar surface has an inverse depth that is exactly affine in (u, v), so the RMS residual of
    a least-squares plane fit to 1/d in a square window, divided by the window's mean 1/d, is ~0
    on roads, walls and car sides at any distance or slant, and large where the window straddles
    an occlusion boundary or the smear a convolutional network paints across it. Two window
    sizes are used (``windows_px``, the larger one catches smears so wide that they look planar
    in the small one) and the larger residual counts. Band: ``residual > band_rel_residual``,
    dilated by ``band_dilate_px``. Window sizes and dilation are given for a depth image
    ``reference_width_px`` wide and scale with the actual width (a KITTI image, 1242 px, uses
    about twice the pixels of a 640-px one: the smear of an upsampled prediction is twice as
    wide there too). Pixels with no depth (0) count as inverse depth 0 (infinitely far), so the
    edge against the sky is a discontinuity too.

Labels (:func:`label_points`)
    * **long tail**: erroneous point whose source pixel lies in the discontinuity band (it was
      interpolated between a foreground boundary and what lies behind it, and hangs in free
      space between them);
    * **misaligned**: erroneous point whose pixel is on a smooth part of the prediction (a
      coherent surface, offset from where the LiDAR sees that surface).
    The two are disjoint; neither is set where there is no Map_t (errors NaN).

The detector is validated on synthetic frames with known truth (tests/test_diagnostics.py):
object edges of the ground-truth depth are smeared (foreground/background blended over a
few pixels) and a surface is shifted by a known offset; precision and recall of both labels
are above 0.9.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .result import PointErrors


@dataclass(frozen=True)
class DiagnosticsConfig:
    """Thresholds of the long-tail / misalignment definitions (see the module docstring)."""

    error_abs_m: float = 0.5
    """A point is erroneous when its Map_t distance exceeds this (metres) ..."""
    error_rel: float = 0.03
    """... and this fraction of its range (whichever is larger)."""
    windows_px: tuple[int, ...] = (9, 13)
    """Sides of the square windows of the plane fit (pixels at ``reference_width_px``)."""
    band_rel_residual: float = 0.02
    """Relative RMS residual of the inverse-depth plane fit above which a pixel is in the band."""
    band_dilate_px: int = 2
    """Grow the band by this many pixels (at ``reference_width_px``)."""
    reference_width_px: int = 640
    """Image width the two sizes above are given for; they scale with the depth image width."""

    def __post_init__(self) -> None:
        if not self.windows_px or min(self.windows_px) < 3:
            raise ValueError(f"windows_px must be sizes >= 3, got {self.windows_px}")

    def scaled(self, width_px: int) -> tuple[list[int], int]:
        """(odd window sizes, dilation) for a depth image ``width_px`` wide."""
        f = width_px / self.reference_width_px
        wins = [max(3, int(round(w * f)) // 2 * 2 + 1) for w in self.windows_px]
        return wins, int(round(self.band_dilate_px * f))


def point_errors(points_velo: np.ndarray, map_velo: np.ndarray | None,
                 map_tree: cKDTree | None = None) -> PointErrors:
    """Nearest-Map_t error of each point; NaN everywhere when there is no map."""
    p = np.asarray(points_velo, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    if map_velo is None or len(map_velo) == 0 or n == 0:
        nan = np.full(n, np.nan, np.float32)
        return PointErrors(error_m=nan, bev_m=nan.copy(), height_m=nan.copy())
    m = np.asarray(map_velo, dtype=np.float64)[:, :3]
    tree = map_tree if map_tree is not None else cKDTree(m, balanced_tree=False, compact_nodes=False)
    d, j = tree.query(p, k=1, workers=-1)
    off = p - m[j]
    return PointErrors(error_m=d.astype(np.float32),
                       bev_m=np.hypot(off[:, 0], off[:, 1]).astype(np.float32),
                       height_m=off[:, 2].astype(np.float32))


def plane_residual(depth_m: np.ndarray, window_px: int) -> np.ndarray:
    """(H, W) float32 relative RMS residual of a plane fit to inverse depth in each window.

    Closed form with box filters: for a centred square window the offsets du, dv are orthogonal,
    so the LS plane is ``a + b du + c dv`` with ``a = mean(I)``, ``b = mean(I du) / mean(du^2)``,
    ``c = mean(I dv) / mean(dv^2)`` and residual variance ``mean(I^2) - a^2 - (b^2 + c^2)
    mean(du^2)``. Borders use reflected padding.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    inv = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
    r = window_px // 2
    offs = np.arange(-r, r + 1, dtype=np.float64)
    m2 = float(np.mean(offs**2))
    mean = ndimage.uniform_filter(inv, size=window_px, mode="reflect")
    mean_sq = ndimage.uniform_filter(inv * inv, size=window_px, mode="reflect")
    # mean(I * du) and mean(I * dv): separable (offsets along one axis, box mean along the other)
    w = offs / window_px
    su = ndimage.uniform_filter1d(ndimage.correlate1d(inv, w, axis=1, mode="reflect"), window_px, axis=0,
                                  mode="reflect")
    sv = ndimage.uniform_filter1d(ndimage.correlate1d(inv, w, axis=0, mode="reflect"), window_px, axis=1,
                                  mode="reflect")
    var = mean_sq - mean**2 - (su**2 + sv**2) / m2
    rms = np.sqrt(np.maximum(var, 0.0))
    # Relative to the mean inverse depth; where the window is all sky (mean 0) there is no edge.
    rel = np.where(mean > 1e-9, rms / np.maximum(mean, 1e-9), 0.0)
    return rel.astype(np.float32)


def band_score(depth_m: np.ndarray, config: DiagnosticsConfig = DiagnosticsConfig()) -> np.ndarray:
    """(H, W) float32 score whose ``> band_rel_residual`` is the discontinuity band.

    The larger plane-fit residual of the two windows, grey-dilated ``band_dilate_px`` times with
    a cross: thresholding commutes with both, so one score image serves any threshold (the
    viewer's live slider) and ``band_score(d, c) > c.band_rel_residual == discontinuity_band(d, c)``.
    """
    wins, dilate = config.scaled(np.shape(depth_m)[1])
    score = np.maximum.reduce([plane_residual(depth_m, w) for w in wins])
    cross = ndimage.generate_binary_structure(2, 1)
    for _ in range(max(0, dilate)):
        score = ndimage.grey_dilation(score, footprint=cross, mode="nearest")
    return score.astype(np.float32)


def discontinuity_band(depth_m: np.ndarray, config: DiagnosticsConfig = DiagnosticsConfig()) -> np.ndarray:
    """(H, W) bool depth-discontinuity band of a depth image (definition in the module docstring)."""
    wins, dilate = config.scaled(np.shape(depth_m)[1])
    band = np.maximum.reduce([plane_residual(depth_m, w) for w in wins]) > config.band_rel_residual
    if dilate > 0:
        band = ndimage.binary_dilation(band, iterations=dilate)
    return band


def erroneous(errors: PointErrors, points_velo: np.ndarray,
              config: DiagnosticsConfig = DiagnosticsConfig()) -> np.ndarray:
    """(N,) bool: error above ``max(error_abs_m, error_rel * range)`` (False where NaN)."""
    p = np.asarray(points_velo, dtype=np.float64).reshape(-1, 3)
    thresh = np.maximum(config.error_abs_m, config.error_rel * np.linalg.norm(p, axis=1))
    e = errors.error_m
    return np.isfinite(e) & (e > thresh)


def label_points(errors: PointErrors, points_velo: np.ndarray, pl_uv: np.ndarray, band: np.ndarray,
                 config: DiagnosticsConfig = DiagnosticsConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(long_tail, misaligned), each (N,) bool, for points from pixels ``pl_uv`` (N, 2) (u, v)."""
    bad = erroneous(errors, points_velo, config)
    uv = np.asarray(pl_uv, dtype=np.int64).reshape(-1, 2)
    in_band = band[uv[:, 1], uv[:, 0]] if len(uv) else np.zeros(0, bool)
    return bad & in_band, bad & ~in_band


@dataclass
class Diagnosis:
    """Everything :func:`diagnose` works out for one cloud."""

    errors: PointErrors
    band: np.ndarray
    """(H, W) bool discontinuity band of the depth image."""
    erroneous: np.ndarray
    """(N,) bool."""
    long_tail: np.ndarray
    """(N,) bool."""
    misaligned: np.ndarray
    """(N,) bool."""


def diagnose(points_velo: np.ndarray, pl_uv: np.ndarray, depth_m: np.ndarray, map_velo: np.ndarray | None,
             config: DiagnosticsConfig = DiagnosticsConfig(), map_tree: cKDTree | None = None) -> Diagnosis:
    """Errors, band and labels of a pseudo-LiDAR cloud made from ``depth_m`` at pixels ``pl_uv``."""
    errs = point_errors(points_velo, map_velo, map_tree)
    band = discontinuity_band(depth_m, config)
    lt, mis = label_points(errs, points_velo, pl_uv, band, config)
    return Diagnosis(errs, band, lt | mis, lt, mis)
