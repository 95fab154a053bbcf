"""Where a bag's sensors sit: extrinsics, ground plane and poses from tf (or a calibration file).

The sequence's "Velodyne" frame (the README's LiDAR / vehicle frame, x forward, y left, z up) is
the 3D LiDAR's frame when the bag has a PointCloud2 topic, as on KITTI; without one it is the base
frame (REP-103: x forward, y left, z up). Everything is expressed in it:

- ``T_cam2_velo``: the camera's optical frame (camera_info's ``frame_id``) from tf;
- ``T_velo_laser``: the LaserScan's frame, so L_t sits where the scanner is mounted;
- the ground: the xy-plane of ``base_footprint`` where tf has it (REP-120: the robot's footprint
  on the ground; a tilted one gives the plane's slopes), else the calibration file's
  ``ground_z_base_m``, else the base frame's z = 0 plane;
- poses ``T_world_velo`` at each camera stamp from the tf chain ``map`` (else ``odom``) -> base,
  re-anchored so that world is the first frame's pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DataError
from .bag_calib import BagCalibration
from .bag_index import BagIndex
from .bag_tf import WORLD_FRAMES

BASE_FRAMES = ("base_link", "base_footprint", "base")
"""Base frames looked for in tf, in this order, when ``--base-frame`` is not given."""
FOOTPRINT_FRAME = "base_footprint"


@dataclass(frozen=True)
class Platform:
    """The geometry a bag sequence needs, all in its Velodyne frame (metres)."""

    base_frame: str
    velo_frame: str
    """The LiDAR's frame, or the base frame without a LiDAR."""
    camera_frame: str
    T_cam2_velo: np.ndarray
    """(4, 4) float64."""
    T_velo_laser: np.ndarray | None
    """(4, 4) float64 LaserScan frame -> Velodyne frame; None without a LaserScan topic."""
    ground_z_velo_m: float
    ground_slope_velo: tuple[float, float]
    ground_source: str
    poses_world_velo: np.ndarray | None
    """(N, 4, 4) float64 per camera frame, world = the first; None when tf has no world frame."""
    poses_source: str | None
    poses_problem: str | None


def _base_frame(index: BagIndex, calib: BagCalibration, wanted: str | None) -> str | None:
    frames = index.tf.frames
    want = wanted or calib.base_frame
    if want is not None:
        if frames and want not in frames and calib.T_base_camera is None:
            raise DataError(index.path, f"--base-frame {want}: tf has no such frame (its frames: {', '.join(sorted(frames))})")
        return want
    found = next((f for f in BASE_FRAMES if f in frames), None)
    if found is None and calib.T_base_camera is not None:   # the calibration file's base frame, not in tf
        return BASE_FRAMES[0]
    return found


def _extrinsic(index: BagIndex, base: str | None, frame: str, what: str, topic: str,
               given: np.ndarray | None) -> np.ndarray:
    """``T_base_frame`` from the calibration file, else tf (static edges; dynamic ones at the first frame)."""
    if given is not None:
        return given
    if base is None or not frame:
        raise DataError(index.path, f"topic {topic}: no tf from the {what} frame {frame or '(none: empty frame_id)'} "
                                    "to a base frame (base_link / base_footprint): record /tf_static or give "
                                    "--bag-calib FILE")
    T = index.tf.lookup(base, frame)
    if T is None:
        T = index.tf.lookup(base, frame, int(index.image.stamp_ns[0]), max_extrapolation_ns=2**62)
    if T is None:
        raise DataError(index.path, f"topic {topic}: tf does not connect the {what} frame {frame} to the base frame "
                                    f"{base} (tf frames: {', '.join(sorted(index.tf.frames)) or 'none'}); record "
                                    "/tf_static or give --bag-calib FILE")
    return T


def _ground(index: BagIndex, base: str | None, calib: BagCalibration,
            T_base_velo: np.ndarray) -> tuple[float, tuple[float, float], str]:
    """(z under the sensor, (dz/dx, dz/dy), where it came from) of the ground in the Velodyne frame."""
    T_velo_base = np.linalg.inv(T_base_velo)
    T_velo_ground = None
    source = ""
    if base is not None and calib.ground_z_base_m is None and FOOTPRINT_FRAME in index.tf.frames:
        T_base_fp = index.tf.lookup(base, FOOTPRINT_FRAME)
        if T_base_fp is not None:
            T_velo_ground, source = T_velo_base @ T_base_fp, f"tf {FOOTPRINT_FRAME}"
    if T_velo_ground is None:
        z = calib.ground_z_base_m if calib.ground_z_base_m is not None else 0.0
        T_base_ground = np.eye(4)
        T_base_ground[2, 3] = z
        T_velo_ground = T_velo_base @ T_base_ground
        source = ("calibration file ground_z_base_m" if calib.ground_z_base_m is not None
                  else f"z = 0 of the base frame {base}")
    n = T_velo_ground[:3, 2]          # the ground's normal, its point: the footprint origin
    p = T_velo_ground[:3, 3]
    if abs(n[2]) < 0.5:
        raise DataError(index.path, f"the ground ({source}) is tilted {np.degrees(np.arccos(abs(n[2]))):.0f} deg "
                                    "from the LiDAR's xy-plane: not a ground plane")
    sx, sy = -n[0] / n[2], -n[1] / n[2]   # z = z0 + sx x + sy y through p
    return float(p[2] - sx * p[0] - sy * p[1]), (float(sx), float(sy)), source


def _poses(index: BagIndex, base: str | None, T_base_velo: np.ndarray,
           tolerance_ns: int) -> tuple[np.ndarray | None, str | None, str | None]:
    if base is None:
        return None, None, "no base frame in tf"
    stamps = index.image.stamp_ns
    for world in WORLD_FRAMES:
        if world not in index.tf.frames or index.tf.is_static_path(world, base):
            continue
        T, ok = index.tf.lookup_many(world, base, stamps, max_extrapolation_ns=tolerance_ns)
        if not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            return None, None, (f"tf {world} -> {base} has no transform within {tolerance_ns * 1e-9:g} s of "
                                f"camera frame {i} ({int((~ok).sum())} frames without one)")
        out = T @ T_base_velo
        return np.linalg.inv(out[0])[None] @ out, f"tf {world} -> {base}", None
    return None, None, f"tf has no {' or '.join(WORLD_FRAMES)} frame above {base}"


def resolve_platform(index: BagIndex, calib: BagCalibration, *, base_frame: str | None,
                     tolerance_s: float) -> Platform:
    """The :class:`Platform` of an indexed bag (one-line DataErrors naming the bag and topic)."""
    cam_topic = index.image.topic
    cam_frame = (index.camera.frame_id if index.camera is not None else "") or index.image.frame_id
    base = _base_frame(index, calib, base_frame)
    T_base_cam = _extrinsic(index, base, cam_frame, "camera", cam_topic, calib.T_base_camera)
    if index.lidar is not None:
        velo = index.lidar.frame_id
        T_base_velo = _extrinsic(index, base, velo, "LiDAR", index.lidar.topic, calib.T_base_lidar)
    else:
        velo = base or cam_frame
        T_base_velo = np.eye(4) if base is not None else T_base_cam
    T_velo_laser = None
    if index.laser is not None:
        T_base_laser = _extrinsic(index, base, index.laser.frame_id, "laser", index.laser.topic, calib.T_base_laser)
        T_velo_laser = np.linalg.solve(T_base_velo, T_base_laser)
    z, slope, ground_source = _ground(index, base, calib, T_base_velo)
    poses, source, problem = _poses(index, base, T_base_velo, int(round(tolerance_s * 1e9)))
    return Platform(base_frame=base or velo, velo_frame=velo, camera_frame=cam_frame,
                    T_cam2_velo=np.linalg.solve(T_base_cam, T_base_velo), T_velo_laser=T_velo_laser,
                    ground_z_velo_m=z, ground_slope_velo=slope, ground_source=ground_source,
                    poses_world_velo=poses, poses_source=source, poses_problem=problem)
