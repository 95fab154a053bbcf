"""The local dense map Map_t of paper Eq. 3: recent scans merged into the current LiDAR frame.

``Map_t = {p | dist(p, c) <= thresh, p in [D_t, D_{t-1}, ..., D_{t-4}]}``: the five most recent
scans (configurable) are moved into the current LiDAR frame with the odometry poses
(``T_t_k = inv(P_t) @ P_k``), cropped by their distance to the sensor centre ``c`` (the origin
of the current frame) and, optionally, voxel-downsampled. It supervises F_refine and is what the
diagnostics compare pseudo-LiDAR against.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import ConfigError, DataError
from ..geometry import invert_T, transform_points
from .types import LocalMap, Sequence, neighbour_indices

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LocalMapConfig:
    """Which scans Map_t merges and how it is cropped."""

    num_scans: int = 5
    """Scans merged: the current one and the ``num_scans - 1`` before it (paper: 5)."""
    crop_radius_m: float = 40.0
    """Points farther than this from the sensor centre (3D distance) are dropped (Eq. 3's
    ``thresh``)."""
    voxel_m: float | None = None
    """Voxel-downsample the merged map to this size (Open3D); ``None`` keeps every point."""

    def __post_init__(self) -> None:
        if self.num_scans < 1:
            raise ConfigError(f"local map num_scans must be >= 1, got {self.num_scans}")
        if self.crop_radius_m <= 0:
            raise ConfigError(f"local map crop_radius_m must be positive, got {self.crop_radius_m}")
        if self.voxel_m is not None and self.voxel_m <= 0:
            raise ConfigError(f"local map voxel_m must be positive, got {self.voxel_m}")


def map_frame_indices(index: int, num_scans: int, frame_ids: np.ndarray | None = None) -> list[int]:
    """Frames Map_t is built from, newest first: frame t and the frames numbered t-1, t-2, ...
    that are in the sequence (``frame_ids``, :attr:`Sequence.frame_ids`; None: numbered by index),
    stopping at the first frame number that is missing. Fewer at the start of a sequence and after
    a gap in the frame numbers; never a scan from across a gap."""
    if frame_ids is None:
        return list(range(index, max(index - num_scans, -1), -1))
    previous = neighbour_indices(frame_ids, -1)
    out = [index]
    while len(out) < num_scans and previous[out[-1]] >= 0:
        out.append(int(previous[out[-1]]))
    return out


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N, 3) float32 -> (M, 3) float32: one point (the centroid) per occupied voxel (Open3D)."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(pcd.voxel_down_sample(float(voxel_m)).points, dtype=np.float32)


def rigid_f32(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``T @ p`` for (N, 3) float32 points (4x4 ``T``), written out per axis: nine vectorised
    multiply-adds avoid a BLAS call, which is slow to start on a busy machine."""
    R = T[:3, :3].astype(np.float32)
    t = T[:3, 3].astype(np.float32)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    out = np.empty((len(p), 3), dtype=np.float32)
    for k in range(3):
        out[:, k] = x * R[k, 0] + y * R[k, 1] + z * R[k, 2] + t[k]
    return out


def merge_scans(scans: list[np.ndarray], poses_world_velo: list[np.ndarray], T_world_velo_t: np.ndarray,
                config: LocalMapConfig) -> np.ndarray:
    """Move ``scans`` (each (N_k, 3+), own LiDAR frame) into the frame with pose
    ``T_world_velo_t``, crop and optionally downsample. Returns (N, 3) float32.

    The relative poses ``T_t_k`` are composed in float64; applying them in float32 is exact to
    micrometres within a local map's radius.
    """
    T_t_w = invert_T(T_world_velo_t)
    parts = []
    r2 = np.float32(config.crop_radius_m ** 2)
    for pts, P in zip(scans, poses_world_velo):
        p = np.asarray(pts, dtype=np.float32)[:, :3]
        q = rigid_f32(T_t_w @ np.asarray(P, dtype=np.float64), p)
        keep = np.einsum("ij,ij->i", q, q) <= r2          # NaN rows compare False: dropped too
        parts.append(np.compress(keep, q, axis=0))
    out = np.concatenate(parts, axis=0) if parts else np.zeros((0, 3), dtype=np.float32)
    if config.voxel_m is not None:
        out = voxel_downsample(out, config.voxel_m)
    return out


def build_local_map(sequence: Sequence, index: int, poses_world_velo: np.ndarray,
                    config: LocalMapConfig = LocalMapConfig(), *, pose_source: str = "kiss-icp",
                    load_points: Callable[[int], np.ndarray] | None = None) -> LocalMap:
    """Map_t for frame ``index`` of ``sequence``.

    Args:
        sequence: where the scans are read from (``sequence.load_points``).
        index: the current frame t.
        poses_world_velo: (N, 4, 4) LiDAR poses of the whole sequence (kiss-icp's
            ``OdometryResult.poses_world_velo``, or ground truth).
        config: number of scans, crop radius, voxel size.
        pose_source: recorded in the result (``kiss-icp``, ``ground-truth``).
        load_points: reads scan k (default ``sequence.load_points``); the pipeline passes a
            cached reader, since consecutive frames share ``num_scans - 1`` of their scans.

    Returns:
        :class:`LocalMap` with the merged points in the current Velodyne frame and the frame
        indices used, newest first. Near the start of a sequence, and after a gap in the frame
        numbers (:func:`map_frame_indices`), fewer scans are available and fewer are merged
        (logged at debug level). A scan that cannot be read (DataError) is left
        out as a gap and listed in ``LocalMap.skipped``.
    """
    n = len(sequence)
    if not 0 <= index < n:
        raise IndexError(f"frame {index} out of range for sequence {sequence.name!r} with {n} frames")
    poses = np.asarray(poses_world_velo, dtype=np.float64)
    if poses.shape != (n, 4, 4):
        raise ValueError(f"poses_world_velo must be ({n}, 4, 4) for sequence {sequence.name!r}, got {poses.shape}")
    continuous = getattr(sequence, "is_continuous", True)
    frames = map_frame_indices(index, config.num_scans if continuous else 1, sequence.frame_ids)
    if len(frames) < config.num_scans:
        logger.debug("local map of frame %d: only %d of %d scans available", index, len(frames), config.num_scans)
    load = load_points if load_points is not None else sequence.load_points
    scans, used, skipped = [], [], []
    for k in frames:
        try:
            scans.append(load(k))
            used.append(k)
        except DataError as e:
            skipped.append((k, str(e)))
    pts = merge_scans(scans, [poses[k] for k in used], poses[index], config)
    return LocalMap(points_velo=pts, frame_indices=used, crop_radius_m=float(config.crop_radius_m),
                    pose_source=pose_source, skipped=skipped)


def consecutive_scan_distance(prev_scan: np.ndarray, scan: np.ndarray, T_cur_prev: np.ndarray, *,
                              crop_radius_m: float = 40.0, overlap_m: float = 0.5,
                              min_z_m: float | None = None) -> tuple[float, int]:
    """Consistency of two consecutive scans under a relative pose: the mean distance from each
    point of ``prev_scan`` (moved into the current frame with ``T_cur_prev``) to its nearest
    neighbour in ``scan``, over the overlap (points within ``crop_radius_m`` of the sensor whose
    nearest neighbour is closer than ``overlap_m``; farther points saw something the other scan
    did not). Returns ``(mean distance m, overlap point count)``.

    With perfect poses the mean is the sampling-density floor (two scans never hit exactly the
    same spots); pose error adds to it. ``min_z_m`` drops points below that height (current
    frame) from both scans: ground rings sit at the same place relative to a slowly moving
    sensor, so with ground points a wrong (zero) motion can look as consistent as the right one.
    """
    import open3d as o3d

    a = transform_points(T_cur_prev, np.asarray(prev_scan, dtype=np.float64)[:, :3])
    b = np.asarray(scan, dtype=np.float64)[:, :3]
    a = a[np.einsum("ij,ij->i", a, a) <= crop_radius_m ** 2]
    b = b[np.einsum("ij,ij->i", b, b) <= (crop_radius_m + overlap_m) ** 2]
    if min_z_m is not None:
        a, b = a[a[:, 2] >= min_z_m], b[b[:, 2] >= min_z_m]
    if len(a) == 0 or len(b) == 0:
        return float("nan"), 0
    pa = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    pb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
    d = np.asarray(pa.compute_point_cloud_distance(pb))
    d = d[d < overlap_m]
    return (float(d.mean()) if len(d) else float("nan")), int(len(d))
