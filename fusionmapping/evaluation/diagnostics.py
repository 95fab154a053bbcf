"""Long tails and misalignment: operational definitions of the paper's two problems.

Per-point error (:func:`point_errors`)
    For every pseudo-LiDAR point p, ``error = |p - m|`` with m the nearest Map_t point (3D,
    kd-tree), split into ``bev = |(p - m).xy|`` and signed ``height = p.z - m.z``. The pipeline
    searches the part of Map_t in the camera's view (:func:`crop_map_to_view`, margin
    ``map_margin_px``), and only for points within Map_t's crop radius of the sensor: farther
    points have no reference (error NaN, never labelled), as Map_t holds no point out there.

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
    edge against the sky is a discontinuity too. The pipeline computes the score on F_est's own
    output, at network resolution, and resizes it (bilinear) to the image: the image-size depth is
    that output upsampled and holds nothing more, and the plane fits are much cheaper there.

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

import cv2
import numpy as np

from ..defaults import MAP_MARGIN_PX, MAX_DEPTH_M
from ..knn import KnnIndex
from ..result import PointErrors

_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
"""3 x 3 cross: one dilation step grows the band by one pixel in u or v."""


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
    map_margin_px: float = MAP_MARGIN_PX
    """The pipeline measures errors against the part of Map_t *in view*: inside camera 2's
    frustum widened by this many pixels on every side
    (:data:`fusionmapping.defaults.MAP_MARGIN_PX`). Map_t covers 360 degrees, pseudo-LiDAR only
    what the camera sees; a map point the camera cannot see explains no pseudo-LiDAR point (the
    3D metrics crop Map_t to the frustum for the same reason), and the cut makes the search
    cheaper."""

    def __post_init__(self) -> None:
        if not self.windows_px or min(self.windows_px) < 3:
            raise ValueError(f"windows_px must be sizes >= 3, got {self.windows_px}")

    def scaled(self, width_px: int) -> tuple[list[int], int]:
        """(odd window sizes, dilation) for a depth image ``width_px`` wide."""
        f = width_px / self.reference_width_px
        wins = [max(3, int(round(w * f)) // 2 * 2 + 1) for w in self.windows_px]
        return wins, int(round(self.band_dilate_px * f))


def point_errors(points_velo: np.ndarray, map_velo: np.ndarray | None,
                 map_index: KnnIndex | None = None, *, max_range_m: float | None = None) -> PointErrors:
    """Nearest-Map_t error of each point; NaN everywhere when there is no map.

    ``map_index``: a :class:`~fusionmapping.knn.KnnIndex` over ``map_velo`` to reuse (the
    pipeline builds one per frame for both hat and tilde PL_t).
    ``max_range_m``: points farther than this from the Velodyne origin get NaN (no reference):
    the pipeline passes Map_t's crop radius, since beyond it the map has no points and the
    distance to its edge says nothing about the point.
    """
    p = np.asarray(points_velo, dtype=np.float32).reshape(-1, 3)
    n = len(p)
    nan = np.full(n, np.nan, np.float32)
    if map_velo is None or len(map_velo) == 0 or n == 0:
        return PointErrors(error_m=nan, bev_m=nan.copy(), height_m=nan.copy())
    index = map_index if map_index is not None else KnnIndex(np.asarray(map_velo)[:, :3])
    rows = slice(None)
    if max_range_m is not None:
        rows = np.flatnonzero(np.einsum("ij,ij->i", p, p) <= np.float32(max_range_m) ** 2)
    q = p[rows]
    d, j = index.query(q, 1)
    off = q - index.points[j[:, 0]]
    err, bev, height = nan, nan.copy(), nan.copy()
    err[rows] = d[:, 0]
    bev[rows] = np.hypot(off[:, 0], off[:, 1])
    height[rows] = off[:, 2]
    return PointErrors(error_m=err, bev_m=bev, height_m=height)


def crop_map_to_view(map_velo: np.ndarray, calib, *, margin_px: float = MAP_MARGIN_PX,
                     max_depth_m: float = MAX_DEPTH_M) -> np.ndarray:
    """(M', 3) float32 rows of Map_t ``map_velo`` (M, >=3) inside camera 2's frustum widened by
    ``margin_px`` pixels, with camera depth in (0, ``max_depth_m`` + the same margin in metres]."""
    import torch  # multi-threaded element-wise work, faster than numpy on large clouds

    m = torch.from_numpy(np.ascontiguousarray(np.asarray(map_velo, dtype=np.float32)[:, :3]))
    T = np.asarray(calib.T_cam2_velo, dtype=np.float64)
    X, Y, Z = m[:, 0], m[:, 1], m[:, 2]

    def cam(r: int) -> torch.Tensor:
        # camera coordinate r, as three multiply-adds per point: on (M, 3) points this is
        # cheaper than the (M, 3) @ (3, 3) matmul, whose inner dimension is too small for BLAS
        return X * float(T[r, 0]) + Y * float(T[r, 1]) + Z * float(T[r, 2]) + float(T[r, 3])

    K = calib.K
    # u = fx x / z + cx in [-margin, W + margin]  <=>  x in z * [lo, hi] for z > 0 (no division)
    u_lo, u_hi = (-margin_px - K[0, 2]) / K[0, 0], (calib.width + margin_px - K[0, 2]) / K[0, 0]
    v_lo, v_hi = (-margin_px - K[1, 2]) / K[1, 1], (calib.height + margin_px - K[1, 2]) / K[1, 1]
    far = max_depth_m * (1.0 + margin_px / K[0, 0])
    z = cam(2)
    keep = (z > 0) & (z <= far)
    x = cam(0)
    keep &= (x >= u_lo * z) & (x <= u_hi * z)
    y = cam(1)
    keep &= (y >= v_lo * z) & (y <= v_hi * z)
    return m[keep].numpy()


def plane_residual(depth_m: np.ndarray, window_px: int) -> np.ndarray:
    """(H, W) float32 relative RMS residual of a plane fit to inverse depth in each window.

    Closed form with box filters: for a centred square window the offsets du, dv are orthogonal,
    so the LS plane is ``a + b du + c dv`` with ``a = mean(I)``, ``b = mean(I du) / mean(du^2)``,
    ``c = mean(I dv) / mean(dv^2)`` and residual variance ``mean(I^2) - a^2 - (b^2 + c^2)
    mean(du^2)``. Borders use reflected padding.
    """
    d = np.asarray(depth_m, dtype=np.float32)
    inv = np.zeros(d.shape, np.float32)
    np.divide(np.float32(1.0), d, out=inv, where=d > 0)
    r = window_px // 2
    offs = np.arange(-r, r + 1, dtype=np.float64)
    m2 = np.float32(np.mean(offs**2))
    # Box filters and separable correlations through OpenCV in float32 (SIMD, much faster than
    # scipy.ndimage in float64; the residual's rounding error is ~1e-4 of the mean, far below
    # any useful threshold), with scipy's "reflect" border (d c b a | a b c d) = BORDER_REFLECT.
    box = np.full(window_px, 1.0 / window_px, np.float32)
    w = (offs / window_px).astype(np.float32)
    border = cv2.BORDER_REFLECT
    mean = cv2.boxFilter(inv, cv2.CV_32F, (window_px, window_px), borderType=border)
    var = cv2.boxFilter(inv * inv, cv2.CV_32F, (window_px, window_px), borderType=border)   # mean(I^2)
    su = cv2.sepFilter2D(inv, cv2.CV_32F, w, box, borderType=border)    # mean(I du): du along u
    sv = cv2.sepFilter2D(inv, cv2.CV_32F, box, w, borderType=border)    # mean(I dv)
    var -= mean * mean
    su *= su
    sv *= sv
    su += sv
    su /= m2
    var -= su
    np.maximum(var, 0.0, out=var)
    np.sqrt(var, out=var)                                               # RMS residual
    # Relative to the mean inverse depth; where the window is all sky (mean 0) there is no edge.
    rel = np.zeros(d.shape, np.float32)
    np.divide(var, mean, out=rel, where=mean > 1e-9)
    return rel


def band_score(depth_m: np.ndarray, config: DiagnosticsConfig = DiagnosticsConfig(), *,
               image_size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) float32 score whose ``> band_rel_residual`` is the discontinuity band.

    ``image_size`` (height, width): compute on ``depth_m`` as it is and resize the score
    (bilinear) to this size; the pipeline passes F_est's network-resolution depth and the image size.

    The larger plane-fit residual of the two windows, grey-dilated ``band_dilate_px`` times with
    a cross: thresholding commutes with both, so one score image serves any threshold (the
    viewer's live slider) and ``band_score(d, c) > c.band_rel_residual == discontinuity_band(d, c)``.
    The pipeline computes it once per frame (``FusionResult.band_score``) for the labels, the
    viewer and the evaluation.
    """
    wins, dilate = config.scaled(np.shape(depth_m)[1])
    score = np.maximum.reduce([plane_residual(depth_m, w) for w in wins])
    if dilate > 0:
        score = cv2.dilate(score, _CROSS, iterations=dilate, borderType=cv2.BORDER_REPLICATE)
    if image_size is not None and tuple(image_size) != score.shape:
        score = cv2.resize(score, (int(image_size[1]), int(image_size[0])), interpolation=cv2.INTER_LINEAR)
    return score.astype(np.float32, copy=False)


def discontinuity_band(depth_m: np.ndarray, config: DiagnosticsConfig = DiagnosticsConfig()) -> np.ndarray:
    """(H, W) bool depth-discontinuity band of a depth image (definition in the module docstring)."""
    wins, dilate = config.scaled(np.shape(depth_m)[1])
    band = np.maximum.reduce([plane_residual(depth_m, w) for w in wins]) > config.band_rel_residual
    if dilate > 0:
        band = cv2.dilate(band.view(np.uint8), _CROSS, iterations=dilate, borderType=cv2.BORDER_REPLICATE) > 0
    return band


def erroneous_errors(error_m: np.ndarray, range_m: np.ndarray, config) -> np.ndarray:
    """(N,) bool: ``error_m > max(error_abs_m, error_rel * range_m)``, False where the error is NaN.

    ``error_m``, ``range_m``: (N,) metres (range from the Velodyne origin). ``config``: a
    :class:`DiagnosticsConfig`, or anything with its ``error_abs_m`` and ``error_rel`` (the
    viewer's live thresholds). The one definition of an erroneous point.
    """
    thresh = np.maximum(config.error_abs_m, config.error_rel * np.asarray(range_m, dtype=np.float64))
    e = np.asarray(error_m)
    with np.errstate(invalid="ignore"):
        return np.isfinite(e) & (e > thresh)


def label_errors(error_m: np.ndarray, range_m: np.ndarray, in_band: np.ndarray,
                 config) -> tuple[np.ndarray, np.ndarray]:
    """(long_tail, misaligned), each (N,) bool, from per-point errors and band membership.

    ``error_m``, ``range_m``: (N,) metres; ``in_band``: (N,) bool, the point's source pixel is in
    the discontinuity band. ``config`` as for :func:`erroneous_errors`. The two labels are disjoint.
    """
    bad = erroneous_errors(error_m, range_m, config)
    in_band = np.asarray(in_band, dtype=bool)
    return bad & in_band, bad & ~in_band


def erroneous(errors: PointErrors, points_velo: np.ndarray,
              config: DiagnosticsConfig = DiagnosticsConfig()) -> np.ndarray:
    """(N,) bool: error above ``max(error_abs_m, error_rel * range)`` (False where NaN)."""
    p = np.asarray(points_velo, dtype=np.float64).reshape(-1, 3)
    return erroneous_errors(errors.error_m, np.linalg.norm(p, axis=1), config)


def label_points(errors: PointErrors, points_velo: np.ndarray, pl_uv: np.ndarray, band: np.ndarray,
                 config: DiagnosticsConfig = DiagnosticsConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(long_tail, misaligned), each (N,) bool, for points ``points_velo`` (N, 3) from pixels
    ``pl_uv`` (N, 2) (u, v) of the (H, W) bool ``band``."""
    p = np.asarray(points_velo, dtype=np.float64).reshape(-1, 3)
    uv = np.asarray(pl_uv, dtype=np.int64).reshape(-1, 2)
    in_band = band[uv[:, 1], uv[:, 0]] if len(uv) else np.zeros(0, bool)
    return label_errors(errors.error_m, np.linalg.norm(p, axis=1), in_band, config)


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
             config: DiagnosticsConfig = DiagnosticsConfig(), map_index: KnnIndex | None = None) -> Diagnosis:
    """Errors, band and labels of a pseudo-LiDAR cloud made from ``depth_m`` at pixels ``pl_uv``."""
    errs = point_errors(points_velo, map_velo, map_index)
    band = discontinuity_band(depth_m, config)
    lt, mis = label_points(errs, points_velo, pl_uv, band, config)
    return Diagnosis(errs, band, lt | mis, lt, mis)
