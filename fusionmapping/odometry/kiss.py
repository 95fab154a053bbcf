"""LiDAR odometry O_t with kiss-icp: LiDAR poses, camera-2 poses, cached per sequence and config.

The paper replaces Monodepth2's pose network with LiDAR odometry (Section III-A). kiss-icp
registers each scan against its local voxel map and returns ``T_odom_velo_t``; we re-anchor the
trajectory so that world = the first LiDAR pose (the README's frame conventions) and derive camera
poses with the calibration::

    T_world_cam2_t = T_world_velo_t @ inv(T_cam2_velo)

Runs are cached in ``cache_dir()/odometry/`` (:mod:`fusionmapping.odometry.cache`, never inside
the data root). Drift and ATE against ground truth are in :mod:`fusionmapping.odometry.metrics`,
the ``fusionmapping odometry`` command in :mod:`fusionmapping.odometry.cli`.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ..data.kitti import warn_once
from ..data.readable import FrameSkips
from ..data.types import Sequence, describe_gaps
from ..errors import ConfigError, DataError
from ..geometry import invert_T
from .cache import cache_key, cache_path_for, read_cache, write_cache

logger = logging.getLogger(__name__)



DEFAULT_MAX_RANGE_M = 100.0
"""kiss-icp's default range (``data.max_range``)."""


@dataclass(frozen=True)
class OdometryConfig:
    """kiss-icp settings (the fields of ``kiss_icp.config.KISSConfig`` we set).

    Fields left at ``None`` come from the sequence's platform preset when ``preset`` is on (see
    :func:`odometry_config_for`); :meth:`resolved` fills them in. ``OdometryConfig()`` is thus
    the right choice for real KITTI and for the synthetic sequences alike.
    """

    max_range_m: float | None = None
    """Points farther than this from the sensor are ignored (kiss-icp ``data.max_range``).
    ``None``: 100 m (kiss-icp's default); 30 m for indoor synthetic sequences."""
    min_range_m: float = 0.0
    """Points closer than this are ignored (kiss-icp ``data.min_range``)."""
    deskew: bool = False
    """Motion-compensate scans. Off: KITTI and the synthetic scans are already compensated and
    carry no per-point timestamps."""
    voxel_size_m: float | None = None
    """Voxel size of the local map. ``None``: ``max_range_m / 100`` (kiss-icp's rule); 0.2 m for
    indoor synthetic sequences."""
    max_points_per_voxel: int = 20
    """kiss-icp ``mapping.max_points_per_voxel``."""
    initial_threshold_m: float = 2.0
    """kiss-icp ``adaptive_threshold.initial_threshold``."""
    min_motion_m: float = 0.1
    """kiss-icp ``adaptive_threshold.min_motion_th``."""
    kitti_correction: Literal["auto", "on", "off"] = "auto"
    """KITTI HDL-64 vertical-angle correction (``_correct_kitti_scan``, as kiss-icp's KITTI
    loaders do); ``auto`` = on for real KITTI layouts and bags opened with ``--kitti-lidar``, off
    for synthetic sequences and other bags."""
    z_min_m: float | None = None
    """Drop points below this height (LiDAR frame) before registration. ``None``: the preset's
    (synthetic: 0.25 m above the ground plane), else keep everything (``-inf`` keeps all)."""
    z_max_m: float | None = None
    """Drop points above this height (LiDAR frame). ``None``: the preset's (indoor synthetic:
    as far above the sensor as ``z_min_m`` is below it, and at least 0.25 m below the
    ceiling), else keep everything."""
    preset: bool = True
    """Fill the ``None`` fields from the sequence's platform preset; off: kiss-icp's defaults."""

    def __post_init__(self) -> None:
        if self.z_min_m is not None and self.z_max_m is not None and self.z_min_m >= self.z_max_m:
            raise ConfigError(f"odometry needs z_min_m < z_max_m, got {self.z_min_m}, {self.z_max_m}")
        if self.max_range_m is not None and not 0.0 <= self.min_range_m < self.max_range_m:
            raise ConfigError(f"odometry needs 0 <= min_range_m < max_range_m, got "
                              f"{self.min_range_m}, {self.max_range_m}")
        if self.min_range_m < 0:
            raise ConfigError(f"odometry min_range_m must be >= 0, got {self.min_range_m}")
        if self.voxel_size_m is not None and self.voxel_size_m <= 0:
            raise ConfigError(f"odometry voxel_size_m must be positive, got {self.voxel_size_m}")

    def resolved(self, sequence: Sequence | None = None) -> "OdometryConfig":
        """A copy with every ``None`` field set: from the platform preset of ``sequence`` (when
        ``preset`` is on), then kiss-icp's defaults. What is run, cached and reported."""
        from dataclasses import replace

        fields: dict = {}
        if self.preset and sequence is not None:
            for k, v in _preset_fields(sequence).items():
                if getattr(self, k) is None:
                    fields[k] = v
        cfg = replace(self, **fields)
        max_range = cfg.max_range_m if cfg.max_range_m is not None else DEFAULT_MAX_RANGE_M
        voxel = cfg.voxel_size_m if cfg.voxel_size_m is not None else max_range / 100.0
        return replace(cfg, max_range_m=float(max_range), voxel_size_m=float(voxel))

    def kiss_config(self):
        """The ``KISSConfig`` built through ``load_config(None)`` (a bare KISSConfig leaves the
        voxel size unset and crashes kiss-icp's constructor)."""
        from kiss_icp.config import load_config

        r = self.resolved()
        cfg = load_config(None)
        cfg.data.max_range = float(r.max_range_m)
        cfg.data.min_range = float(r.min_range_m)
        cfg.data.deskew = bool(r.deskew)
        cfg.mapping.voxel_size = float(r.voxel_size_m)
        cfg.mapping.max_points_per_voxel = int(r.max_points_per_voxel)
        cfg.adaptive_threshold.initial_threshold = float(r.initial_threshold_m)
        cfg.adaptive_threshold.min_motion_th = float(r.min_motion_m)
        return cfg


@dataclass
class OdometryResult:
    """LiDAR odometry of one sequence."""

    poses_world_velo: np.ndarray
    """(N, 4, 4) float64 LiDAR poses; world = the first LiDAR pose (so ``[0]`` is the identity).
    Where the frame numbers have gaps, each run of consecutive frames has its own world, its
    first pose (``runs``); poses of different runs are not related."""
    poses_world_cam2: np.ndarray
    """(N, 4, 4) float64 camera-2 poses ``T_world_velo @ inv(T_cam2_velo)`` (camera-to-world)."""
    frame_time_s: np.ndarray
    """(N,) float64 seconds kiss-icp spent registering each scan (loading excluded)."""
    cached: bool
    """True when the poses were read from the cache instead of computed."""
    key: str
    """Cache key (hex sha256) of the sequence files and config; empty if not cacheable."""
    config: OdometryConfig
    cache_path: Path | None = None
    """Where the poses are cached (None when the sequence cannot be cached)."""
    skipped: list[tuple[int, str]] = field(default_factory=list)
    """Scans that could not be read: (frame index, one-line reason). Their poses are gaps,
    predicted with kiss-icp's constant-velocity model."""

    runs: list[tuple[int, int]] = field(default_factory=list)
    """Index ranges (start, stop) of the runs of consecutive frame numbers registered separately
    (one run, the whole sequence, for a folder without gaps; empty when not known)."""

    @property
    def num_frames(self) -> int:
        return int(len(self.poses_world_velo))

    @property
    def hz(self) -> float:
        """Registration rate: scans per second of kiss-icp time (the first scan excluded: it
        only initialises the map)."""
        t = self.frame_time_s[1:] if len(self.frame_time_s) > 1 else self.frame_time_s
        total = float(np.sum(t))
        return float(len(t) / total) if total > 0 else math.inf

    @property
    def hz_median(self) -> float:
        t = self.frame_time_s[1:] if len(self.frame_time_s) > 1 else self.frame_time_s
        med = float(np.median(t)) if len(t) else 0.0
        return 1.0 / med if med > 0 else math.inf

    def relative_pose(self, target: int, source: int) -> np.ndarray:
        """``T_target_source``: LiDAR frame ``source`` expressed in LiDAR frame ``target``."""
        return invert_T(self.poses_world_velo[target]) @ self.poses_world_velo[source]


# ---- running kiss-icp ---------------------------------------------------------------------------

def _check_runnable(sequence: Sequence) -> list[tuple[int, int]]:
    """The runs of consecutive frame numbers kiss-icp registers (:meth:`Sequence.consecutive_runs`),
    or a one-line DataError when there is no pair of consecutive scans to register."""
    n = len(sequence)
    where = getattr(sequence, "data_dir", None) or sequence.root
    if not getattr(sequence, "has_lidar", True):   # a bag with a camera and a planar laser only
        tf = getattr(sequence, "poses_source", None)
        raise DataError(where, f"sequence {sequence.name!r} has no 3D LiDAR (PointCloud2) topic: kiss-icp needs "
                               "one" + (f"; its poses come from {tf} (--pose-source ground-truth / --poses gt)"
                                        if tf else ", and tf has no map/odom poses either"))
    if n < 2:
        raise DataError(where, f"sequence {sequence.name!r} has {n} frame(s): LiDAR odometry needs "
                               "at least 2 consecutive scans")
    if not getattr(sequence, "is_continuous", True):
        raise DataError(where, f"sequence {sequence.name!r} ({sequence.layout}) holds independent "
                               "snapshots, not a drive: LiDAR odometry cannot chain them")
    runs = sequence.consecutive_runs()
    if all(b - a < 2 for a, b in runs):
        ids = sequence.frame_ids
        shown = ", ".join(str(i) for i in ids[:10]) + (", ..." if n > 10 else "")
        raise DataError(where, f"sequence {sequence.name!r}: no two frames are consecutive (frame numbers "
                               f"{shown}): LiDAR odometry needs consecutive scans")
    if len(runs) > 1:
        warn_once(f"odometry-runs:{where}", f"odometry: sequence {sequence.name} has gaps in its frame numbers "
                  f"({describe_gaps(sequence.frame_ids)}): kiss-icp runs on each of its {len(runs)} runs of "
                  "consecutive frames, each with its own world (its first LiDAR pose)")
    return runs


def _use_kitti_correction(sequence: Sequence, config: OdometryConfig) -> bool:
    if config.kitti_correction == "auto":   # KITTI folders, and bags that say their LiDAR is KITTI's (--kitti-lidar)
        return ((sequence.layout in ("kitti_odometry", "kitti_raw") and not sequence.is_synthetic)
                or bool(getattr(sequence, "kitti_lidar", False)))
    return config.kitti_correction == "on"


def prepare_scan(sequence: Sequence, index: int, config: OdometryConfig) -> np.ndarray:
    """Scan ``index`` as kiss-icp gets it: (N, 3) float64, finite, KITTI-corrected and cut to
    ``[z_min_m, z_max_m]`` as ``config`` (resolved for the sequence) says."""
    config = config.resolved(sequence)
    pts = np.asarray(sequence.load_points(index)[:, :3], dtype=np.float64)
    pts = np.ascontiguousarray(pts[np.isfinite(pts).all(axis=1)])
    if len(pts) and _use_kitti_correction(sequence, config):
        from kiss_icp.pybind import kiss_icp_pybind

        pts = np.asarray(kiss_icp_pybind._correct_kitti_scan(kiss_icp_pybind._Vector3dVector(pts)))
    if config.z_min_m is not None:
        pts = pts[pts[:, 2] >= config.z_min_m]
    if config.z_max_m is not None:
        pts = pts[pts[:, 2] <= config.z_max_m]
    return np.ascontiguousarray(pts)


HORIZONTAL_PLANE_MARGIN_M = 0.25
"""How far above the floor (below the ceiling) :func:`odometry_config_for` cuts synthetic scans."""


def _preset_fields(sequence: Sequence) -> dict:
    """Platform-specific kiss-icp settings (see :func:`odometry_config_for`)."""
    meta = getattr(sequence, "synth_meta", None) or {}
    fields: dict = {}
    if meta and "lidar_height_m" in meta:
        ground_z = -float(meta["lidar_height_m"])
        fields["z_min_m"] = round(ground_z + HORIZONTAL_PLANE_MARGIN_M, 6)
        ceiling = (meta.get("scene_info") or {}).get("ceiling_m")
        if ceiling is not None:
            # Indoors the crop is also kept symmetric about the sensor (see odometry_config_for).
            below = -fields["z_min_m"]
            above = ground_z + float(ceiling) - HORIZONTAL_PLANE_MARGIN_M
            if above > below:
                fields["z_max_m"] = round(below, 6)
            else:
                fields["z_min_m"], fields["z_max_m"] = round(-above, 6), round(above, 6)
            fields["max_range_m"] = 30.0
            fields["voxel_size_m"] = 0.2
    return fields


def odometry_config_for(sequence: Sequence, **overrides) -> OdometryConfig:
    """The resolved kiss-icp settings for a sequence's platform (kiss-icp, too, ships one config
    per dataset); ``overrides`` replace single fields first.

    - Real KITTI (and anything unknown): kiss-icp's defaults, the configuration it is validated
      with on KITTI (100 m range, 1 m voxels, ground kept).
    - Synthetic sequences: the ground (and an indoor ceiling) is dropped before registration,
      ``HORIZONTAL_PLANE_MARGIN_M`` inside the planes that ``synth.json`` states. A level sensor
      over an exactly flat, featureless plane sees the same ring pattern on it in every scan, and
      point-to-point ICP locks onto that sensor-fixed pattern: where the ground dominates the
      voxelised scan, as on the synthetic street, kiss-icp follows the rings instead of the scene
      and drifts. Indoor sequences also get a room-scale range (30 m) and 0.2 m voxels (1 m voxels
      leave too few points of a corridor scan).
    - Indoors the vertical crop is also symmetric about the sensor, ``z_max_m = -z_min_m`` (the
      nearer of the two cuts decides; the VLP-16 at 0.85 m keeps 0.25-1.45 m above the floor).
      Point-to-point ICP on the rings a multi-beam LiDAR draws on smooth walls is biased in
      pitch, in opposite directions for the upward and the downward beams; with an asymmetric
      cut one side wins and kiss-icp drifts in pitch, and so in height. The symmetric crop
      cancels the two biases.
    """
    return OdometryConfig(**overrides).resolved(sequence)


def run_odometry(sequence: Sequence, config: OdometryConfig | None = None, *,
                 progress: bool = False, skips: FrameSkips | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run kiss-icp over every scan of ``sequence`` (``config`` is resolved for it first).

    Returns ``(poses_world_velo (N, 4, 4), frame_time_s (N,))``; world = the first LiDAR pose.
    Frames are chained only where their frame numbers are consecutive (a folder holding frames
    0-9 and 20-29 has two runs): each run is registered by its own kiss-icp, in its own world
    (the run's first LiDAR pose), so poses of different runs are not related; a frame alone in
    its run gets the identity. A sequence without two consecutive frames is refused (one line).
    A scan with fewer than 10 usable points is not registered: its pose is predicted with
    kiss-icp's constant-velocity model and a warning is logged. A scan that cannot be read is a
    gap treated the same way, and recorded in ``skips`` (one warning line each); a sequence
    with no readable scan is refused.
    """
    from kiss_icp.kiss_icp import KissICP

    runs = _check_runnable(sequence)
    config = (config or OdometryConfig()).resolved(sequence)
    starts = {a for a, _ in runs}
    odo = None
    n = len(sequence)
    poses = np.zeros((n, 4, 4))
    times = np.zeros(n)
    empty_ts = np.array([])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=f"kiss-icp {sequence.name}", unit="scan", file=sys.stderr, leave=False)
    skips = skips if skips is not None else FrameSkips("odometry", sequence.name)
    try:
        for i in range(n):
            if i in starts:                # a new run of consecutive frames: a fresh kiss-icp
                odo = KissICP(config.kiss_config())
            gap = False
            try:
                pts = prepare_scan(sequence, i, config)
            except DataError as e:
                skips.add(i, e)
                pts, gap = np.zeros((0, 3)), True
            r = np.linalg.norm(pts, axis=1)
            usable = int(((r >= config.min_range_m) & (r <= config.max_range_m)).sum())
            t0 = time.perf_counter()
            if gap:
                odo.last_pose = odo.last_pose @ odo.last_delta   # unreadable scan: constant velocity
            elif usable < 10:
                logger.warning("odometry: scan %d of %s has %d usable points; pose predicted "
                               "with constant velocity", i, sequence.name, usable)
                odo.last_pose = odo.last_pose @ odo.last_delta
            else:
                odo.register_frame(pts, empty_ts)
            times[i] = time.perf_counter() - t0
            poses[i] = odo.last_pose
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    skips.require_some(n - skips.count, getattr(sequence, "data_dir", None) or sequence.root)
    for a, b in runs:
        poses[a:b] = invert_T(poses[a])[None] @ poses[a:b]
    return poses, times


def load_or_run_odometry(sequence: Sequence, config: OdometryConfig | None = None, *,
                         use_cache: bool = True, progress: bool = False) -> OdometryResult:
    """kiss-icp poses for ``sequence``: from the cache when a valid entry exists, else computed
    (and cached). ``config`` (default ``OdometryConfig()``) is resolved for the sequence's
    platform first (:meth:`OdometryConfig.resolved`); the result carries the resolved one.
    Raises :class:`~fusionmapping.errors.DataError` for a sequence that cannot be run (fewer
    than 2 frames, independent snapshots, no two consecutive frame numbers)."""
    runs = _check_runnable(sequence)
    config = (config or OdometryConfig()).resolved(sequence)
    n = len(sequence)
    key = cache_key(sequence, config)
    path = cache_path_for(sequence, key) if key else None
    T_velo_cam2 = sequence.calib.T_velo_cam2
    if key is None:
        logger.info("odometry: sequence %s has no scan files on disk; not cached", sequence.name)
    if path is not None and use_cache:
        hit = read_cache(path, key, n)
        if hit is not None:
            poses, times, skipped = hit
            FrameSkips("odometry (cached)", sequence.name).extend(skipped)   # one warning line each
            return OdometryResult(poses, poses @ T_velo_cam2[None], times, cached=True, key=key,
                                  config=config, cache_path=path, skipped=skipped, runs=runs)
    skips = FrameSkips("odometry", sequence.name)
    poses, times = run_odometry(sequence, config, progress=progress, skips=skips)
    if path is not None:
        try:
            write_cache(path, key, poses, times, config, skips.skipped)
        except OSError as e:
            logger.warning("odometry: could not write the cache %s (%s)", path, e)
    return OdometryResult(poses, poses @ T_velo_cam2[None], times, cached=False, key=key or "",
                          config=config, cache_path=path, skipped=list(skips.skipped), runs=runs)


def recorded_poses(sequence: Sequence) -> tuple[np.ndarray, str] | None:
    """``(poses_world_velo (N, 4, 4), source)`` of the platform's own recorded odometry (a bag's tf
    ``map``/``odom`` -> base, :attr:`~fusionmapping.data.bag.BagSequence.recorded_poses_world_velo`),
    or None. The one rule of :func:`odometry_poses`: these come before kiss-icp."""
    own = getattr(sequence, "recorded_poses_world_velo", None)
    if own is None:
        return None
    return np.asarray(own, dtype=np.float64), str(getattr(sequence, "poses_source", None) or "recorded")


def odometry_poses(sequence: Sequence, config: OdometryConfig | None = None) -> tuple[np.ndarray, str]:
    """The LiDAR-frame poses O_t that Map_t and training use: ``(poses_world_velo (N, 4, 4), source)``:
    the platform's recorded odometry where the sequence has one (:func:`recorded_poses`), else
    kiss-icp on its LiDAR (:func:`load_or_run_odometry`; a one-line DataError without one)."""
    own = recorded_poses(sequence)
    if own is not None:
        return own
    return load_or_run_odometry(sequence, config).poses_world_velo, "kiss-icp"
