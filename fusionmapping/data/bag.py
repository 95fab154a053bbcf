"""ROS 1 bags, ROS 2 bags (sqlite3 or MCAP storage) and MCAP files as a :class:`Sequence`.

>>> seq = open_bag(Path("run1.mcap"))                                   # topics auto-detected
>>> seq = open_bag(Path("run1.bag"), BagOptions(laser_topic="/scan", lidar_topic="none"))

Frames are the camera topic's messages, in order (frame number = position, so every frame has
its neighbours); ``timestamp_s`` is the header stamp since the first frame. For each frame the
reader takes the LaserScan and the PointCloud2 whose header stamps are nearest the camera's,
within ``BagOptions.sync_tolerance_s``; a frame without one (missing, or too far in time) is an
unreadable frame, skipped by the commands with one warning line
(:mod:`fusionmapping.data.readable`).

What a frame holds (:meth:`BagSequence.load_frame`):

- ``image``: the camera message decoded to RGB; ``calib``: camera_info's K and image size,
  ``T_cam2_velo`` from tf (:mod:`fusionmapping.data.bag_platform`);
- ``points_velo``: the PointCloud2 in its own frame, the sequence's Velodyne frame; (0, 4) when
  the bag has no LiDAR (:attr:`BagSequence.has_lidar` False: Map_t, LiDAR metrics and kiss-icp
  then say so in one line);
- ``gt_laser``: the LaserScan, moved into the Velodyne frame where tf mounts the scanner, with
  ``source="scanner"``: L_t of the pipeline and of training, instead of a slice of the 3D scan
  (:func:`fusionmapping.data.laser.frame_laser_scan`);
- ``T_world_velo``: tf's pose (``map`` or ``odom`` -> base) where the bag has one.

The bag is indexed once (:mod:`fusionmapping.data.bag_index`, cached in the user cache) and
frames are read lazily: each read seeks the bag by the message's log time.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import numpy as np

from ..errors import DataError
from .bag_calib import BagCalibration, read_bag_calibration
from .bag_index import BagIndex, BagOptions, TopicStamps, bag_files, bag_name, index_bag, open_reader
from .bag_msgs import decode_cloud, decode_image, decode_scan, image_size_of
from .bag_platform import Platform, resolve_platform
from .kitti import warn_once
from .types import Calibration, Frame, LaserScan, Sequence

log = logging.getLogger(__name__)


def match_nearest(targets_ns: np.ndarray, stamps_ns: np.ndarray, tolerance_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """For each target stamp, the index of the nearest of ``stamps_ns`` (any order) and its
    distance (ns): ``(index (N,) int64, -1 where none is within tolerance_ns; |dt| (N,) int64,
    -1 where the topic has no message at all)``."""
    if len(stamps_ns) == 0:
        return np.full(len(targets_ns), -1, np.int64), np.full(len(targets_ns), -1, np.int64)
    order = np.argsort(stamps_ns, kind="stable")
    s = stamps_ns[order]
    j = np.clip(np.searchsorted(s, targets_ns), 1, len(s) - 1) if len(s) > 1 else np.zeros(len(targets_ns), np.int64)
    left = np.maximum(j - 1, 0)
    pick = np.where(np.abs(targets_ns - s[left]) <= np.abs(s[j] - targets_ns), left, j)
    dt = np.abs(s[pick] - targets_ns)
    return np.where(dt <= tolerance_ns, order[pick], -1).astype(np.int64), dt.astype(np.int64)


class BagSequence(Sequence):
    """A bag as a sequence (module docstring). Attributes beyond :class:`Sequence`, as the KITTI
    readers have them: ``data_dir`` (the bag), ``timestamps_source``, ``poses_source``,
    ``poses_problem``, ``is_continuous``, ``synth_meta`` (None); and ``index``, ``platform``,
    ``options``, ``has_lidar``, ``has_laser``."""

    layout = "ros_bag"
    is_continuous = True
    synth_meta = None

    def __init__(self, path: Path, options: BagOptions = BagOptions()):
        path = Path(path).expanduser()
        if not path.exists():
            raise DataError(path, "bag not found")
        self.root = path.resolve()
        self.data_dir = self.root
        self.name = bag_name(path)
        self.options = options
        if not options.sync_tolerance_s > 0:
            raise DataError(path, f"--sync-tolerance-s must be positive, got {options.sync_tolerance_s}")
        calib_file = read_bag_calibration(options.calib_file) if options.calib_file else BagCalibration()
        reader, self.index = index_bag(self.root, options)
        self._reader = reader
        self._lock = threading.Lock()
        idx = self.index
        self.calib = self._calibration(idx, calib_file)
        self.platform: Platform = resolve_platform(idx, calib_file, base_frame=options.base_frame,
                                                   tolerance_s=options.sync_tolerance_s)
        self.calib = Calibration(K=self.calib.K, T_cam2_velo=self.platform.T_cam2_velo,
                                 image_size=self.calib.image_size, P2=self.calib.P2)
        stamps = idx.image.stamp_ns
        self._stamps_ns = stamps
        self._timestamps = (stamps - stamps[0]).astype(np.float64) * 1e-9
        self.timestamps_source = f"header stamps of {idx.image.topic}"
        tol = int(round(options.sync_tolerance_s * 1e9))
        self._matches: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for role in ("laser", "lidar"):
            ts: TopicStamps | None = getattr(idx, role)
            if ts is not None:
                self._matches[role] = match_nearest(stamps, ts.stamp_ns, tol)
        self._poses = self.platform.poses_world_velo
        self.poses_source = self.platform.poses_source
        self.poses_problem = self.platform.poses_problem

    # ---- opening: calibration -----------------------------------------------------------------

    def _calibration(self, idx: BagIndex, given: BagCalibration) -> Calibration:
        if given.K is not None:
            return Calibration(K=given.K, T_cam2_velo=np.eye(4), image_size=given.image_size)
        cam = idx.camera
        if cam is None:
            why = (f"topic {idx.camera_info_topic} has no message" if idx.camera_info_topic
                   else f"no CameraInfo topic for {idx.image.topic}")
            raise DataError(self.root, f"{why}: the intrinsics are unknown; record camera_info, name it with "
                                       "--camera-info-topic, or give K in --bag-calib FILE")
        if np.abs(cam.D).max(initial=0.0) > 0:
            warn_once(f"{self.root}:D", f"{self.root}: {idx.camera_info_topic} has distortion coefficients; the images "
                                        f"of {idx.image.topic} are used as they are (a rectified topic is expected)")
        size = cam.image_size
        if min(size) <= 0:   # camera_info without a size: the first image's
            msg, msgtype = self._message(idx.image, 0)
            size = image_size_of(msg, msgtype)
        return Calibration(K=cam.K.copy(), T_cam2_velo=np.eye(4), image_size=(int(size[0]), int(size[1])),
                           P2=cam.P.copy())

    # ---- the Sequence contract ------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._stamps_ns)

    def __repr__(self) -> str:
        return f"BagSequence({str(self.root)!r}, frames={len(self)})"

    def __getstate__(self) -> dict:   # DataLoader workers reopen the bag themselves
        state = self.__dict__.copy()
        state["_reader"] = None
        state["_lock"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    @property
    def timestamps_s(self) -> np.ndarray:
        return self._timestamps.copy()

    @property
    def poses_world_velo(self) -> np.ndarray | None:
        return None if self._poses is None else self._poses.copy()

    @property
    def recorded_poses_world_velo(self) -> np.ndarray | None:
        """tf's poses, which Map_t and training take instead of kiss-icp's where the bag has them
        (:func:`fusionmapping.odometry.kiss.odometry_poses`)."""
        return self.poses_world_velo

    @property
    def has_lidar(self) -> bool:
        """Whether the bag has a 3D LiDAR (PointCloud2) topic: Map_t, LiDAR metrics and kiss-icp need one."""
        return self.index.lidar is not None

    @property
    def has_laser(self) -> bool:
        """Whether the bag has a planar laser (LaserScan) topic; without one L_t is sliced from the 3D scan."""
        return self.index.laser is not None

    @property
    def kitti_lidar(self) -> bool:
        """The LiDAR's scans need KITTI's vertical-angle correction (``BagOptions.kitti_lidar``)."""
        return bool(self.options.kitti_lidar)

    @property
    def platform_laser(self) -> dict:
        """:class:`~fusionmapping.data.laser.LaserConfig` fields of this platform: its ground plane."""
        return {"ground_z_velo_m": self.platform.ground_z_velo_m, "ground_slope_velo": self.platform.ground_slope_velo}

    @property
    def cache_identity(self) -> dict:
        """What a run's cache (kiss-icp) is keyed by: the bag's files, topics and tolerance."""
        return {"bag": str(self.root), "index": self.index.key, "tolerance_s": self.options.sync_tolerance_s,
                "kitti_lidar": self.kitti_lidar,
                "files": [f"{f.name}:{f.stat().st_size}:{f.stat().st_mtime_ns}" for f in bag_files(self.root)]}

    def frame_name(self, index: int) -> str:
        return f"{index:06d}"

    # ---- reading ----------------------------------------------------------------------------

    def _message(self, ts: TopicStamps, k: int):
        """(message, type) of message ``k`` of a topic, read by seeking to its log time."""
        t = int(ts.log_ns[k])
        ordinal = k - int(np.searchsorted(ts.log_ns, t, side="left"))
        with self._lock:
            if self._reader is None:
                self._reader = open_reader(self.root)
            reader = self._reader
            conns = [c for c in reader.connections if c.topic == ts.topic]
            try:
                for j, (conn, _, raw) in enumerate(reader.messages(connections=conns, start=t, stop=t + 1)):
                    if j == ordinal:
                        return reader.deserialize(raw, conn.msgtype), conn.msgtype
            except Exception as e:  # noqa: BLE001 - a damaged bag fails inside rosbags in many ways
                raise DataError(self.root, f"topic {ts.topic}: message {k} cannot be read "
                                           f"({type(e).__name__}: {e})") from None
        raise DataError(self.root, f"topic {ts.topic}: message {k} (log time {t} ns) is no longer in the bag; "
                                   "it changed since it was indexed")

    def _matched(self, role: str, index: int) -> int:
        """Message index of the ``role`` topic synchronised to frame ``index``, or a DataError."""
        ts: TopicStamps = getattr(self.index, role)
        k, dt = self._matches[role]
        if k[index] >= 0:
            return int(k[index])
        what = "LaserScan" if role == "laser" else "PointCloud2"
        tol = self.options.sync_tolerance_s
        near = "the topic has no messages" if dt[index] < 0 else f"the nearest is {dt[index] * 1e-9:.3f} s away"
        raise DataError(self.root, f"topic {ts.topic}: no {what} within {tol:g} s of camera frame {index} "
                                   f"(stamp {self._timestamps[index]:.3f} s; {near}): frame {index} is unreadable")

    def check_frame(self, index: int) -> None:
        """A DataError when frame ``index`` has no synchronised scan (no decoding)."""
        for role in self._matches:
            self._matched(role, index)

    def load_image(self, index: int) -> np.ndarray:
        msg, msgtype = self._message(self.index.image, index)
        try:
            img = decode_image(msg, msgtype)
        except ValueError as e:
            raise DataError(self.root, f"topic {self.index.image.topic}: frame {index}: {e}") from None
        if (img.shape[1], img.shape[0]) != self.calib.image_size:
            raise DataError(self.root, f"topic {self.index.image.topic}: frame {index} is {img.shape[1]}x{img.shape[0]} "
                                       f"but camera_info says {self.calib.width}x{self.calib.height}")
        return img

    def load_points(self, index: int) -> np.ndarray:
        """(N, 4) float32 PointCloud2 of frame ``index`` in the LiDAR frame; (0, 4) without a LiDAR."""
        if self.index.lidar is None:
            return np.zeros((0, 4), np.float32)
        k = self._matched("lidar", index)
        msg, _ = self._message(self.index.lidar, k)
        try:
            return decode_cloud(msg)
        except ValueError as e:
            raise DataError(self.root, f"topic {self.index.lidar.topic}: message {k}: {e}") from None

    def load_laser(self, index: int) -> LaserScan | None:
        """The LaserScan of frame ``index`` in the Velodyne frame (``source="scanner"``), None without one.

        Each valid beam's hit ``r (cos a, sin a, 0)`` in the laser frame is moved by
        ``T_velo_laser``; ``angles_rad`` / ``ranges_m`` are then the hits' azimuths and horizontal
        ranges about the Velodyne z-axis (beams without a return keep their direction and
        ``inf``), and ``plane_z_velo_m`` is the scanner's height there."""
        if self.index.laser is None:
            return None
        k = self._matched("laser", index)
        msg, _ = self._message(self.index.laser, k)
        try:
            scan = decode_scan(msg)
        except ValueError as e:
            raise DataError(self.root, f"topic {self.index.laser.topic}: message {k}: {e}") from None
        T = self.platform.T_velo_laser
        r = np.where(np.isfinite(scan.ranges_m), scan.ranges_m, 1.0).astype(np.float64)
        local = np.stack([r * np.cos(scan.angles_rad), r * np.sin(scan.angles_rad), np.zeros_like(r)], axis=1)
        p = local @ T[:3, :3].T + T[:3, 3]
        d = p[:, :2] - T[:2, 3]
        valid = np.isfinite(scan.ranges_m)
        angles = np.where(valid, np.arctan2(p[:, 1], p[:, 0]), np.arctan2(d[:, 1], d[:, 0]))
        ranges = np.where(valid, np.hypot(p[:, 0], p[:, 1]), np.inf)
        return LaserScan(angles_rad=angles.astype(np.float32), ranges_m=ranges.astype(np.float32),
                         points_velo=p[valid].astype(np.float32), plane_z_velo_m=float(T[2, 3]), source="scanner")

    def load_frame(self, index: int) -> Frame:
        n = len(self)
        if not 0 <= index < n:
            raise IndexError(f"frame {index} out of range for sequence {self.name!r} with {n} frames")
        self.check_frame(index)
        extras = {"stamp_ns": int(self._stamps_ns[index])}
        for role, (k, dt) in self._matches.items():
            extras[f"{role}_dt_s"] = float(dt[index]) * 1e-9
        return Frame(sequence=self.name, index=index, name=self.frame_name(index), image=self.load_image(index),
                     points_velo=self.load_points(index), calib=self.calib, timestamp_s=float(self._timestamps[index]),
                     T_world_velo=None if self._poses is None else self._poses[index].copy(),
                     gt_laser=self.load_laser(index), extras=extras)

    def describe(self) -> dict:
        """Bag-specific lines of ``fusionmapping info`` (topics, frames, where things came from)."""
        idx, p = self.index, self.platform
        return {
            "bag_topics": {"image": idx.image.topic, "camera_info": idx.camera_info_topic,
                           "laser": None if idx.laser is None else idx.laser.topic,
                           "lidar": None if idx.lidar is None else idx.lidar.topic},
            "bag_frames": {"base": p.base_frame, "velo": p.velo_frame, "camera": p.camera_frame},
            "ground": {"z_velo_m": p.ground_z_velo_m, "slope_velo": list(p.ground_slope_velo), "source": p.ground_source},
            "sync_tolerance_s": self.options.sync_tolerance_s,
            "unsynchronised_frames": {role: int((k < 0).sum()) for role, (k, _) in self._matches.items()},
        }


def open_bag(path: Path, options: BagOptions | None = None) -> BagSequence:
    """Open a bag as a :class:`BagSequence` (one-line DataErrors naming the bag and the topic)."""
    return BagSequence(Path(path), options or BagOptions())
