"""Evaluation metrics: Eigen 2D depth metrics, EMD and EFS between point clouds.

2D (Eigen et al. 2014, KITTI protocol as in Monodepth2)
    Ground truth is LiDAR depth projected into image 2 (:func:`project_lidar_depth`; nearest
    return per pixel) or, on synthetic sequences, the dense ground-truth depth. Pixels count when
    ``min_depth_m < gt < max_depth_m`` (1e-3, 80 m) and, optionally, inside a caller's mask
    (e.g. "outside the 3D-Mask"). Predictions are clipped to ``[min_depth_m, max_depth_m]``.
    *Metric* results use the prediction as it is (primary: the network has metric scale from the
    laser); *median-scaled* results first multiply it by ``median(gt) / median(pred)`` over the
    counted pixels (secondary, comparable with Monodepth2-style numbers). Metrics: AbsRel, SqRel,
    RMSE (m), RMSE log, and the fractions with ``max(pred/gt, gt/pred) < 1.25, 1.25^2, 1.25^3``.

3D: protocol of :class:`CloudEvalConfig`
    * Crop: both clouds are cut to the same box in the Velodyne frame (``x`` in
      ``[x_min_m, x_max_m]``, ``|y| <= y_abs_max_m``, ``z`` in ``[z_min_m, z_max_m]``) and, when
      the calibration is given, to the camera frustum (points that project inside image 2 with
      positive depth): Map_t covers 360 degrees, the pseudo-LiDAR only what the camera sees.
      The pseudo-LiDAR is also cut at the top of the LiDAR's vertical field of view
      (``lidar_fov``): what the camera sees above it has no counterpart in Map_t.
    * EMD: exact earth mover's distance (Wasserstein-1) on a fixed seeded subsample. Both
      cropped clouds are first voxel-downsampled (``emd_voxel_m``, default 0.2 m; one centroid
      per voxel) so that both sample their surfaces uniformly: pseudo-LiDAR (one point per
      pixel) and LiDAR (rings) have very different densities, and uniform-weight EMD would
      otherwise measure density instead of geometry. Then ``n = min(num_points, |A|, |B|)``
      points are drawn without replacement from each (``numpy.random.default_rng(seed)`` and
      ``seed + 1``; default 1024), the cost matrix is the Euclidean distance, and the optimal
      one-to-one matching comes from :func:`scipy.optimize.linear_sum_assignment` (Hungarian:
      exact, no blur or entropic bias). Reported value: the **mean matched distance in metres**.
      Size: the Hungarian solve grows cubically with ``num_points`` (GeomLoss's tensorized
      Sinkhorn without KeOps is slower still), hence 1024 (``fusionmapping bench`` times it).
      Two independent samples of the *same*
      cloud are not at distance 0: the value has a sampling floor of a few decimetres (it
      shrinks as ``num_points`` grows), so compare variants under the same protocol only.
    * EFS: PCL's ``Registration::getFitnessScore``: for every source point (the pseudo-LiDAR) the
      squared distance to its nearest target point (Map_t); points with NN distance above
      ``efs_max_dist_m`` are skipped (PCL compares the *squared* distance with its
      ``max_range`` argument, so ours equals PCL's with ``max_range = efs_max_dist_m**2``; the
      default ``inf`` is PCL's default ``DBL_MAX``); the score is the mean over the kept points,
      in m^2 (lower is better).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from ..data.types import Calibration
from ..defaults import MAX_DEPTH_M
from ..geometry import project, transform_points
from ..knn import KnnIndex

MIN_DEPTH_M = 1e-3


@dataclass
class DepthMetrics:
    """Eigen metrics over one set of pixels (or a pixel-weighted mean over frames)."""

    abs_rel: float
    sq_rel: float
    rmse: float
    rmse_log: float
    delta1: float
    delta2: float
    delta3: float
    num_pixels: int
    """Pixels that entered the metrics."""
    scale: float = 1.0
    """Factor applied to the prediction (1 for metric, median ratio for median-scaled)."""

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3")


def project_lidar_depth(points_velo: np.ndarray, calib: Calibration, *,
                        min_depth_m: float = MIN_DEPTH_M) -> np.ndarray:
    """Sparse z-depth image of image 2 from LiDAR points (KITTI ground-truth depth).

    Points are rounded to the nearest pixel; where several land on one pixel the nearest wins.

    Returns:
        (H, W) float32 depth in metres, 0 where no point projects.
    """
    W, H = calib.width, calib.height
    out = np.zeros((H, W), np.float32)
    if len(points_velo) == 0:
        return out
    cam = transform_points(calib.T_cam2_velo, np.asarray(points_velo, dtype=np.float32)[:, :3])
    uv, z, valid = project(calib.K, cam, min_depth_m=min_depth_m)
    u = np.round(uv[:, 0])
    v = np.round(uv[:, 1])
    ok = valid & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    if not ok.any():
        return out
    lin = v[ok].astype(np.int64) * W + u[ok].astype(np.int64)
    zz = z[ok]
    order = np.lexsort((zz, lin))                # by pixel, then nearest first
    lin_s = lin[order]
    first = np.r_[True, lin_s[1:] != lin_s[:-1]]
    out.flat[lin_s[first]] = zz[order][first]
    return out


GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)
"""Garg et al.'s crop (ECCV 2016) as fractions of (top, bottom, left, right), the one Monodepth2's
``eigen`` evaluation applies; its ``eigen_benchmark`` split (KITTI's annotated depth) has none."""


def garg_crop_mask(height: int, width: int) -> np.ndarray:
    """(H, W) bool, True inside the Garg crop (bounds truncated to integers, as Monodepth2 does)."""
    t, b, lft, r = GARG_CROP
    m = np.zeros((height, width), bool)
    m[int(t * height):int(b * height), int(lft * width):int(r * width)] = True
    return m


def depth_metrics(pred_m: np.ndarray, gt_m: np.ndarray, mask: np.ndarray | None = None, *,
                  median_scaling: bool = False, min_depth_m: float = MIN_DEPTH_M,
                  max_depth_m: float = MAX_DEPTH_M) -> DepthMetrics | None:
    """Eigen metrics of ``pred_m`` against ``gt_m`` (same (H, W) shape, metres).

    ``mask`` (H, W) bool restricts the pixels further. Returns None when no pixel qualifies.
    """
    pred = np.asarray(pred_m, dtype=np.float64)
    gt = np.asarray(gt_m, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    valid = (gt > min_depth_m) & (gt < max_depth_m) & np.isfinite(pred)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    if not valid.any():
        return None
    p, g = pred[valid], gt[valid]
    scale = 1.0
    if median_scaling:
        med_p = float(np.median(p))
        scale = float(np.median(g) / med_p) if med_p > 0 else 1.0
        p = p * scale
    p = np.clip(p, min_depth_m, max_depth_m)
    thresh = np.maximum(g / p, p / g)
    return DepthMetrics(
        abs_rel=float(np.mean(np.abs(g - p) / g)),
        sq_rel=float(np.mean((g - p) ** 2 / g)),
        rmse=float(np.sqrt(np.mean((g - p) ** 2))),
        rmse_log=float(np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2))),
        delta1=float(np.mean(thresh < 1.25)),
        delta2=float(np.mean(thresh < 1.25**2)),
        delta3=float(np.mean(thresh < 1.25**3)),
        num_pixels=int(valid.sum()),
        scale=scale,
    )


def mean_depth_metrics(items: list[DepthMetrics | None]) -> DepthMetrics | None:
    """Frame-averaged metrics (each frame weighs the same, as in Monodepth2's evaluation).

    RMSE and RMSE log are averaged per frame too (Monodepth2 does the same)."""
    items = [m for m in items if m is not None]
    if not items:
        return None
    vals = {k: float(np.mean([getattr(m, k) for m in items])) for k in METRIC_NAMES}
    return DepthMetrics(**vals, num_pixels=int(sum(m.num_pixels for m in items)),
                        scale=float(np.mean([m.scale for m in items])))


@dataclass(frozen=True)
class CloudEvalConfig:
    """Protocol of the 3D metrics (crop, EMD subsample, EFS range); see the module docstring."""

    x_min_m: float = 0.0
    """Crop box, Velodyne frame: nearest forward distance kept."""
    x_max_m: float = 40.0
    """Farthest forward distance kept (Map_t is built within ~40-50 m)."""
    y_abs_max_m: float = 20.0
    """Half-width of the crop box (left/right)."""
    z_min_m: float = -3.0
    """Lowest z kept (the ground is at about -1.73 m on KITTI)."""
    z_max_m: float = 3.0
    """Highest z kept."""
    frustum: bool = True
    """Also keep only points inside the camera-2 frustum (needs the calibration)."""
    lidar_fov: bool = True
    """Also drop points above the LiDAR's vertical field of view, taken from the target (Map_t):
    elevation from the sensor above the target's 99.5th-percentile elevation + 0.5 degrees
    (upper facades and tree tops the camera sees and the LiDAR never does)."""
    emd_voxel_m: float | None = 0.2
    """Voxel size both clouds are downsampled to before the EMD sample (None = raw points)."""
    num_points: int = 1024
    """EMD subsample size per cloud."""
    seed: int = 0
    """Seed of the EMD subsample (fixed: the same frame always gets the same sample)."""
    emd_draws: int = 1
    """EMD is averaged over this many independent subsamples (seeds ``seed + 2 d``): the value of
    one 1024-point draw varies by a few decimetres from draw to draw."""
    efs_max_dist_m: float = float("inf")
    """EFS skips source points whose NN distance exceeds this (PCL max_range = this^2)."""
    min_points: int = 16
    """Fewer points than this in either cropped cloud -> the metric is None."""


def crop_cloud(points_velo: np.ndarray, config: CloudEvalConfig = CloudEvalConfig(),
               calib: Calibration | None = None) -> np.ndarray:
    """The rows of ``points_velo`` (N, >=3) inside the evaluation crop, as (M, 3) float64."""
    p = _xyz64(points_velo)
    return p[crop_mask(p, config, calib)]


def _xyz64(points: np.ndarray) -> np.ndarray:
    a = np.asarray(points, dtype=np.float64)
    return a.reshape(-1, a.shape[-1])[:, :3] if a.size else np.zeros((0, 3))


def crop_mask(points_velo: np.ndarray, config: CloudEvalConfig = CloudEvalConfig(),
              calib: Calibration | None = None) -> np.ndarray:
    """(N,) bool: which rows of ``points_velo`` (N, >=3) lie inside the evaluation crop (box, and
    camera 2's image when ``config.frustum`` and ``calib`` are given)."""
    p = _xyz64(points_velo)
    keep = ((p[:, 0] >= config.x_min_m) & (p[:, 0] <= config.x_max_m) & (np.abs(p[:, 1]) <= config.y_abs_max_m)
            & (p[:, 2] >= config.z_min_m) & (p[:, 2] <= config.z_max_m))
    if config.frustum and calib is not None and keep.any():
        cam = transform_points(calib.T_cam2_velo, p[keep])
        uv, _, valid = project(calib.K, cam)
        inside = valid & (uv[:, 0] >= -0.5) & (uv[:, 0] < calib.width - 0.5) & (uv[:, 1] >= -0.5) & (
            uv[:, 1] < calib.height - 0.5)
        idx = np.flatnonzero(keep)
        keep[idx[~inside]] = False
    return keep


def elevation_deg(points: np.ndarray) -> np.ndarray:
    """(N,) elevation angle of points seen from the Velodyne origin (degrees)."""
    p = np.asarray(points, dtype=np.float64)
    return np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))


def fov_top_deg(map_points: np.ndarray, margin_deg: float = 0.5) -> float:
    """Top of the LiDAR's vertical field of view as seen in a map: 99.5th-percentile elevation
    of its points + ``margin_deg`` (robust to a few points from other poses)."""
    return float(np.percentile(elevation_deg(map_points), 99.5)) + margin_deg


def subsample(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` rows drawn without replacement with a fixed seed (all rows when n >= len)."""
    if len(points) <= n:
        return points
    rng = np.random.default_rng(seed)
    return points[rng.choice(len(points), size=n, replace=False)]


def emd_m(a: np.ndarray, b: np.ndarray, *, num_points: int = 1024, seed: int = 0,
          min_points: int = 16) -> float | None:
    """Exact EMD (mean matched Euclidean distance, metres) of two clouds on a seeded subsample.

    Both clouds are subsampled to ``n = min(num_points, |a|, |b|)`` points (different seeds
    derived from ``seed`` so the two samples are independent); None when ``n < min_points``.
    """
    a = np.asarray(a, dtype=np.float64)[:, :3]
    b = np.asarray(b, dtype=np.float64)[:, :3]
    n = min(num_points, len(a), len(b))
    if n < min_points:
        return None
    sa = subsample(a, n, seed)
    sb = subsample(b, n, seed + 1)
    cost = cdist(sa, sb)                         # (n, n) Euclidean
    r, c = linear_sum_assignment(cost)
    return float(cost[r, c].mean())


def efs_m2(source: np.ndarray, target: np.ndarray, *, max_dist_m: float = float("inf"),
           target_index: KnnIndex | None = None) -> float | None:
    """PCL fitness score: mean squared NN distance (m^2) of source points to ``target``, over
    source points whose NN distance is <= ``max_dist_m``; None when nothing is kept."""
    source = np.asarray(source, dtype=np.float64)[:, :3]
    if len(source) == 0 or (target_index is None and len(target) == 0):
        return None
    index = target_index if target_index is not None else KnnIndex(np.asarray(target)[:, :3])
    d, _ = index.query(source, 1)
    d2 = d[:, 0].astype(np.float64) ** 2
    keep = d2 <= max_dist_m**2
    if not keep.any():
        return None
    return float(d2[keep].mean())


@dataclass
class CloudMetrics:
    emd_m: float | None
    efs_m2: float | None
    num_source: int
    num_target: int


def cloud_metrics(pl_velo: np.ndarray, map_velo: np.ndarray, config: CloudEvalConfig = CloudEvalConfig(),
                  calib: Calibration | None = None, *, compute_emd: bool = True) -> CloudMetrics:
    """EMD and EFS of a pseudo-LiDAR cloud against Map_t under the protocol of ``config``."""
    src = crop_cloud(pl_velo, config, calib)
    tgt = crop_cloud(map_velo, config, calib)
    if config.lidar_fov and len(tgt):
        src = src[elevation_deg(src) <= fov_top_deg(tgt)]
    if len(src) < config.min_points or len(tgt) < config.min_points:
        return CloudMetrics(None, None, len(src), len(tgt))
    emd = None
    if compute_emd:
        a, b = src, tgt
        if config.emd_voxel_m is not None:
            from ..data.localmap import voxel_downsample

            a, b = voxel_downsample(src, config.emd_voxel_m), voxel_downsample(tgt, config.emd_voxel_m)
        draws = [emd_m(a, b, num_points=config.num_points, seed=config.seed + 2 * d, min_points=config.min_points)
                 for d in range(max(1, config.emd_draws))]
        emd = None if any(v is None for v in draws) else float(np.mean(draws))
    efs = efs_m2(src, tgt, max_dist_m=config.efs_max_dist_m)
    return CloudMetrics(emd, efs, len(src), len(tgt))
