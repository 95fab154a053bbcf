"""The 2D laser scan L_t: a planar scanner simulated by slicing the 3D LiDAR scan.

The paper's platform carries a planar laser ``laser_height_m = 1.2`` above the ground. Where only
a 3D scan exists (KITTI), we keep the points in a thin horizontal band around that plane and bin
them by azimuth like a planar scanner would, keeping the nearest return per bin: a planar beam
stops at the first surface it meets, so the nearest return is the one it would have measured.

Ground height comes from the platform (KITTI's Velodyne sits 1.73 m above the road, so the
plane is at ``z_velo = -0.53 m``) or, when unknown, from a ground-plane fit of the scan.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from .types import LaserScan

logger = logging.getLogger(__name__)

KITTI_GROUND_Z_VELO_M = -1.73
"""Ground height in KITTI's Velodyne frame (metres): the HDL-64E sits 1.73 m above the road."""

KITTI_GROUND_SLOPE_VELO = (0.0095, 0.0036)
"""(dz/dx, dz/dy) of the road in the camera's view, in KITTI's Velodyne frame: the sensor is not
mounted quite level, so the road rises ahead and a flat plane puts the far road too far. The mean
of the per-drive fits of ``python scripts/fit_ground_plane.py`` on the training frames of both
development drives (the fits: fusionmapping/weights/README.md, "The laser-only prior")."""


@dataclass(frozen=True)
class GroundPlane:
    """The road as a plane in the LiDAR frame: ``z = z_m + slope_x * x + slope_y * y`` (metres)."""

    z_m: float
    """Height of the road under the sensor (at x = y = 0)."""
    slope_x: float = 0.0
    """dz/dx: rise per metre forward."""
    slope_y: float = 0.0
    """dz/dy: rise per metre to the left."""

    def z_at(self, points_velo: np.ndarray) -> np.ndarray:
        """(N,) height of the plane under each of (N, 2+) LiDAR-frame points (metres)."""
        p = np.asarray(points_velo)
        return self.z_m + self.slope_x * p[:, 0] + self.slope_y * p[:, 1]


@dataclass(frozen=True)
class LaserConfig:
    """How a planar laser scan is cut out of a 3D scan."""

    laser_height_m: float = 1.2
    """Height of the laser plane above the ground (paper: 1.2 m)."""
    ground_z_velo_m: float | None = KITTI_GROUND_Z_VELO_M
    """Ground height in the LiDAR frame (KITTI HDL-64: 1.73 m below the sensor); ``None`` fits
    a ground plane to each scan instead."""
    ground_slope_velo: tuple[float, float] = KITTI_GROUND_SLOPE_VELO
    """(dz/dx, dz/dy) of the ground plane in the LiDAR frame (:class:`GroundPlane`), which the
    laser-only depth uses; the laser plane itself stays horizontal at ``ground_z_velo_m +
    laser_height_m``. Synthetic sequences: (0, 0), their ground is flat."""
    band_m: float = 0.1
    """Half-thickness of the slice: points with ``|z - plane_z| <= band_m`` are laser returns."""
    core_m: float | None = 0.05
    """A bin with returns within ``core_m`` of the plane keeps the nearest of those; only bins
    without one fall back to the whole band. A thin beam sees what is at its own height, so window
    sills and openings just off the plane do not replace the surface at it. ``None``: nearest
    return in the whole band."""
    resolution_deg: float = 0.25
    """Angular bin width of the simulated scanner."""
    fov_deg: float = 360.0
    """Field of view, centred on +x (forward): 360 for a full scanner, e.g. 270 for a front one."""
    min_range_m: float = 0.5
    """Returns closer than this (horizontal range) are ignored (the platform itself)."""
    max_range_m: float = 100.0
    """Returns farther than this are ignored."""

    def __post_init__(self) -> None:
        if not 0.0 < self.resolution_deg <= 10.0:
            raise ConfigError(f"laser resolution_deg must be in (0, 10], got {self.resolution_deg}")
        if not 0.0 < self.fov_deg <= 360.0:
            raise ConfigError(f"laser fov_deg must be in (0, 360], got {self.fov_deg}")
        if self.band_m <= 0.0:
            raise ConfigError(f"laser band_m must be positive, got {self.band_m}")
        if self.core_m is not None and not 0.0 < self.core_m <= self.band_m:
            raise ConfigError(f"laser core_m must be in (0, band_m={self.band_m}], got {self.core_m}")
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise ConfigError(
                f"laser ranges must satisfy 0 <= min_range_m < max_range_m, got "
                f"{self.min_range_m}, {self.max_range_m}")

    @property
    def num_bins(self) -> int:
        return int(round(self.fov_deg / self.resolution_deg))


def bin_angles_rad(config: LaserConfig) -> np.ndarray:
    """(B,) float32 bin-centre azimuths of the simulated scanner, ascending, CCW from +x.

    Bins tile ``[-fov/2, fov/2)``; for a 360-degree scanner that is ``[-pi, pi)``.
    """
    res = math.radians(config.fov_deg) / config.num_bins
    start = -math.radians(config.fov_deg) / 2.0
    return (start + (np.arange(config.num_bins) + 0.5) * res).astype(np.float32)


def empty_scan(config: LaserConfig, plane_z_velo_m: float, source: str = "extracted") -> LaserScan:
    """A scan with every bin empty (``ranges_m = inf``, no points)."""
    angles = bin_angles_rad(config)
    return LaserScan(
        angles_rad=angles,
        ranges_m=np.full(angles.shape, np.inf, dtype=np.float32),
        points_velo=np.zeros((0, 3), dtype=np.float32),
        plane_z_velo_m=float(plane_z_velo_m),
        source=source,  # type: ignore[arg-type]
    )


def laser_scan_from_polar(angles_rad: np.ndarray, ranges_m: np.ndarray, plane_z_velo_m: float,
                          *, source: str = "native") -> LaserScan:
    """Build a :class:`LaserScan` from per-bin azimuths and horizontal ranges (inf = no return).

    This is how a native planar scan (e.g. the synthetic ``laser_2d`` files) becomes the same type
    as an extracted one: hit points are ``range * (cos a, sin a)`` at the plane height.
    """
    angles = np.asarray(angles_rad, dtype=np.float32).reshape(-1)
    ranges = np.asarray(ranges_m, dtype=np.float32).reshape(-1)
    if angles.shape != ranges.shape:
        raise ValueError(f"angles {angles.shape} and ranges {ranges.shape} differ in length")
    ranges = np.where(np.isfinite(ranges) & (ranges > 0), ranges, np.float32(np.inf)).astype(np.float32)
    valid = np.isfinite(ranges)
    a, r = angles[valid].astype(np.float64), ranges[valid].astype(np.float64)
    pts = np.stack([r * np.cos(a), r * np.sin(a), np.full_like(r, plane_z_velo_m)], axis=1)
    return LaserScan(angles_rad=angles, ranges_m=ranges, points_velo=pts.astype(np.float32),
                     plane_z_velo_m=float(plane_z_velo_m), source=source)  # type: ignore[arg-type]


def fit_ground_z_velo(points_velo: np.ndarray, **kwargs) -> float | None:
    """Height of the ground under the sensor (:func:`fit_ground_plane_velo`'s ``z_m``), or None."""
    plane = fit_ground_plane_velo(points_velo, **kwargs)
    return None if plane is None else plane.z_m


def fit_ground_plane_velo(points_velo: np.ndarray, *, max_range_m: float = 40.0,
                          distance_threshold_m: float = 0.08, max_tilt_deg: float = 15.0,
                          num_planes: int = 4, max_points: int = 4000, iterations: int = 200,
                          min_inlier_frac: float = 0.1, seed: int = 0) -> GroundPlane | None:
    """The ground under the sensor as a plane, from RANSAC plane fits (Open3D ``segment_plane``).

    Peels off up to ``num_planes`` planes from (a deterministic subsample of at most
    ``max_points``) points below the sensor in the lowest 40% of heights (+0.3 m), keeps those
    that are near-horizontal (normal within ``max_tilt_deg`` of +z) and below the sensor, and
    takes the one with the most inliers (a car roof or a kerb is a smaller horizontal plane than
    the road) if it holds at least
    ``min_inlier_frac`` of the candidates. That plane is refined by least squares (``z = a x +
    b y + c``) on all points within the threshold of it. Returns ``None`` when no such plane
    exists.
    """
    import open3d as o3d

    p_all = np.asarray(points_velo, dtype=np.float64)[:, :3]
    p_all = p_all[np.isfinite(p_all).all(axis=1)]
    r = np.hypot(p_all[:, 0], p_all[:, 1])
    p_all = p_all[(r > 1.0) & (r < max_range_m) & (p_all[:, 2] < 0.0)]
    if len(p_all):   # the ground is the lowest layer: sample planes from the lower part only
        p_all = p_all[p_all[:, 2] <= np.percentile(p_all[:, 2], 40.0) + 0.3]
    step = max(1, len(p_all) // max_points)
    p = p_all[::step]
    min_inliers = max(50, int(min_inlier_frac * len(p)))
    o3d.utility.random.seed(seed)
    cos_tilt = math.cos(math.radians(max_tilt_deg))
    best: tuple[int, np.ndarray] | None = None
    for _ in range(num_planes):
        if len(p) < 50:
            break
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        plane, inliers = pcd.segment_plane(distance_threshold_m, 3, iterations)
        plane = np.asarray(plane)
        inliers = np.asarray(inliers)
        n = plane[:3] / np.linalg.norm(plane[:3])
        if (abs(n[2]) >= cos_tilt and -plane[3] / plane[2] < 0.0 and len(inliers) >= min_inliers
                and (best is None or len(inliers) > best[0])):
            best = (len(inliers), plane)
        p = np.delete(p, inliers, axis=0)
    if best is None:
        return None
    a, b, c, d = best[1]
    near = np.abs(p_all @ np.array([a, b, c]) + d) / np.linalg.norm([a, b, c]) <= distance_threshold_m
    q = p_all[near]
    A = np.c_[q[:, 0], q[:, 1], np.ones(len(q))]   # least squares z = ax + by + c
    (a, b, c), *_ = np.linalg.lstsq(A, q[:, 2], rcond=None)
    return GroundPlane(z_m=float(c), slope_x=float(a), slope_y=float(b))


def extract_laser_scan(points_velo: np.ndarray, config: LaserConfig = LaserConfig()) -> LaserScan:
    """Simulate a planar laser from a 3D scan: slice at the laser plane, keep the nearest return
    per azimuth bin.

    Args:
        points_velo: (N, 3+) LiDAR points (x, y, z, ...) in the Velodyne frame; non-finite rows are
            dropped.
        config: plane height, band, bins.

    Returns:
        A :class:`LaserScan` with ``source="extracted"``. ``angles_rad`` are the bin centres;
        ``ranges_m`` is the horizontal range of the nearest return in each bin (within the
        band's core where the bin has one, see ``LaserConfig.core_m``); ``points_velo`` are
        those returns' measured ``(x, y)`` (not snapped to the bin centre) at the plane height,
        in bin order. A scan with no point in the band comes back empty (all bins ``inf``) and a
        warning is logged.
    """
    pts = np.asarray(points_velo)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points_velo must be (N, 3+), got shape {pts.shape}")
    xyz = pts[:, :3]

    ground_z = config.ground_z_velo_m
    if ground_z is None:
        ground_z = fit_ground_z_velo(xyz)
        if ground_z is None:
            logger.warning("laser extraction: no ground plane found in a scan of %d points; "
                           "empty laser scan", len(xyz))
            return empty_scan(config, math.nan)
    plane_z = float(ground_z) + config.laser_height_m

    # NaN/inf z fails the band test; NaN/inf x or y fail the range test (NaN compares False).
    in_band = np.abs(xyz[:, 2] - np.float32(plane_z)) <= config.band_m
    band = xyz[np.flatnonzero(in_band)].astype(np.float64)
    r = np.hypot(band[:, 0], band[:, 1])
    keep = (r >= config.min_range_m) & (r <= config.max_range_m)
    band, r = band[keep], r[keep]
    outer = (np.abs(band[:, 2] - plane_z) > config.core_m) if config.core_m is not None else np.zeros(len(r), bool)

    nbins = config.num_bins
    fov = math.radians(config.fov_deg)
    az = np.arctan2(band[:, 1], band[:, 0])
    idx = np.floor((az + fov / 2.0) / (fov / nbins)).astype(np.int64)
    if config.fov_deg >= 360.0:
        idx %= nbins  # azimuth pi lands in bin 0 (= -pi)
    inside = (idx >= 0) & (idx < nbins)
    band, r, idx, outer = band[inside], r[inside], idx[inside], outer[inside]

    scan = empty_scan(config, plane_z)
    if len(r) == 0:
        logger.warning("laser extraction: no points within %.2f m of the laser plane z=%.2f m "
                       "(scan of %d points); empty laser scan", config.band_m, plane_z, len(xyz))
        return scan

    order = np.lexsort((r, outer, idx))          # by bin, core before the rest, then nearest
    first = np.ones(len(order), dtype=bool)
    first[1:] = idx[order][1:] != idx[order][:-1]
    chosen = order[first]                        # nearest return per occupied bin, bins ascending
    scan.ranges_m[idx[chosen]] = r[chosen].astype(np.float32)
    hits = band[chosen]
    hits[:, 2] = plane_z
    scan.points_velo = hits.astype(np.float32)
    return scan


def laser_config_for(sequence, **overrides) -> LaserConfig:
    """The :class:`LaserConfig` that matches a sequence's platform.

    Synthetic sequences state their LiDAR height, laser height, resolution and field of view in
    ``synth.json``; the extracted scan then uses the same plane and bins as the simulated planar
    laser, and their flat ground has no slope. Real KITTI uses the defaults (HDL-64 1.73 m above
    the road, the road's slope ahead, laser 1.2 m up).
    A bag (:class:`~fusionmapping.data.bag.BagSequence`) states its ground plane from tf
    (``platform_laser``). ``overrides`` replace single fields.
    """
    from dataclasses import replace

    cfg = LaserConfig()
    platform = getattr(sequence, "platform_laser", None)
    if platform:
        cfg = replace(cfg, **platform)
    meta = getattr(sequence, "synth_meta", None) or {}
    if meta:
        fields = {}
        if "lidar_height_m" in meta:
            fields["ground_z_velo_m"] = -float(meta["lidar_height_m"])
            fields["ground_slope_velo"] = (0.0, 0.0)
        if "laser_height_m" in meta:
            fields["laser_height_m"] = float(meta["laser_height_m"])
        if "laser_resolution_deg" in meta:
            fields["resolution_deg"] = float(meta["laser_resolution_deg"])
        if "laser_fov_deg" in meta:
            fields["fov_deg"] = float(meta["laser_fov_deg"])
        cfg = replace(cfg, **fields)
    return replace(cfg, **overrides) if overrides else cfg


def own_laser_scan(frame, source: str) -> LaserScan | None:
    """The frame's own planar scan when it is L_t, else None (slice the 3D scan instead).

    The one rule: a real planar laser's scan (``source="scanner"``, a bag's LaserScan topic) is
    always L_t; the synthetic scanner's (``"native"``) only when ``source`` (``laser_source``)
    asks for ``native``, since F_est is trained on scans sliced from the 3D scan."""
    own = getattr(frame, "gt_laser", None)
    if own is not None and (own.source == "scanner" or source == "native"):
        return own
    return None


def ground_plane_velo(config: LaserConfig, scan: LaserScan | None = None) -> GroundPlane:
    """The platform's ground plane in the LiDAR frame: :func:`ground_z_velo` under the sensor,
    ``config.ground_slope_velo`` for its slopes."""
    return GroundPlane(ground_z_velo(config, scan), *map(float, config.ground_slope_velo))


def ground_z_velo(config: LaserConfig, scan: LaserScan | None = None) -> float:
    """Ground height in the LiDAR frame (metres) for a platform: ``config.ground_z_velo_m`` where
    the platform states it, else the scan's laser plane minus ``laser_height_m`` (the plane was
    fitted to the ground), else KITTI's."""
    if config.ground_z_velo_m is not None:
        return float(config.ground_z_velo_m)
    if scan is not None and np.isfinite(scan.plane_z_velo_m):
        return float(scan.plane_z_velo_m - config.laser_height_m)
    return KITTI_GROUND_Z_VELO_M
