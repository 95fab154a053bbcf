"""Typed data contracts shared by every layer (readers, preprocessing, models, viewer).

Shapes and units are in the field docstrings; transforms are ``T_<to>_<from>`` (4x4, float64).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Literal

import numpy as np

from ..errors import DataError

Layout = Literal["kitti_odometry", "kitti_raw", "kitti_object", "ros_bag"]


def ground_truth_poses(sequence: "Sequence", hint: str = "") -> np.ndarray:
    """(N, 4, 4) ground-truth LiDAR poses of ``sequence`` (``poses_world_velo``), or a one-line
    :class:`DataError` saying why it has none (its ``poses_problem``, e.g. oxts packets missing
    for some frames); ``hint`` (what to use instead) is appended."""
    poses = sequence.poses_world_velo
    if poses is not None:
        return poses
    why = getattr(sequence, "poses_problem", None)
    where = getattr(sequence, "data_dir", None) or getattr(sequence, "root", None)
    msg = f"sequence {sequence.name!r} has no ground-truth poses" + (f" ({why})" if why else "")
    raise DataError(where, msg + (f"; {hint}" if hint else ""))


# ---- frame numbers: the one rule for which frames are neighbours ---------------------------------

def neighbour_indices(frame_ids: np.ndarray, offset: int) -> np.ndarray:
    """(N,) int64: for each frame, the index of the frame numbered ``frame_ids[i] + offset``, or -1
    where that frame is not in the sequence.

    This is the one rule for neighbours (photometric sources, Map_t's earlier scans, odometry's
    consecutive scans): frames are neighbours only when their *frame numbers* (file names) are, so
    a folder holding frames 5, 25, 45 has none, and frames 9 and 20 of a folder with a gap between
    them are not chained. ``frame_ids`` is ascending (:attr:`Sequence.frame_ids`).
    """
    ids = np.asarray(frame_ids, dtype=np.int64)
    if len(ids) == 0:
        return np.zeros(0, dtype=np.int64)
    want = ids + int(offset)
    pos = np.searchsorted(ids, want)
    ok = (pos < len(ids)) & (ids[np.minimum(pos, len(ids) - 1)] == want)
    return np.where(ok, pos, -1).astype(np.int64)


def sequence_neighbours(sequence, offset: int) -> np.ndarray:
    """:func:`neighbour_indices` of a sequence (:meth:`Sequence.neighbours`), for anything with a
    length: frame numbers from its ``frame_ids`` (else its indices), none at all for independent
    snapshots (``is_continuous`` False)."""
    n = len(sequence)
    if not getattr(sequence, "is_continuous", True):
        return np.full(n, -1, dtype=np.int64)
    ids = getattr(sequence, "frame_ids", None)
    return neighbour_indices(np.arange(n, dtype=np.int64) if ids is None else ids, offset)


def consecutive_runs(frame_ids: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]``: index ranges (stop exclusive) of frames with consecutive frame
    numbers, in order; one run for a folder without gaps."""
    ids = np.asarray(frame_ids, dtype=np.int64)
    if len(ids) == 0:
        return []
    cuts = (np.flatnonzero(np.diff(ids) != 1) + 1).tolist()
    bounds = [0, *cuts, len(ids)]
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


def describe_gaps(frame_ids: np.ndarray, limit: int = 4) -> str:
    """``"frame 9 is followed by 20, 29 by 40"``: the gaps in ``frame_ids``, for one-line notes and
    errors ("" when there is none)."""
    ids = np.asarray(frame_ids, dtype=np.int64)
    at = np.flatnonzero(np.diff(ids) != 1)
    if len(at) == 0:
        return ""
    parts = [f"{ids[k]} {'is followed ' if j == 0 else ''}by {ids[k + 1]}" for j, k in enumerate(at[:limit])]
    more = f" ({len(at) - limit} more gaps)" if len(at) > limit else ""
    return "frame " + ", ".join(parts) + more


@dataclass(frozen=True)
class Calibration:
    """Camera 2 (left colour) intrinsics and the LiDAR-to-camera extrinsics of one sequence."""

    K: np.ndarray
    """(3, 3) float64 intrinsics of the rectified colour camera 2 (pixels)."""
    T_cam2_velo: np.ndarray
    """(4, 4) float64: Velodyne frame -> rectified camera-2 frame."""
    image_size: tuple[int, int]
    """(width, height) of image_2 in pixels."""
    P2: np.ndarray | None = None
    """(3, 4) float64 rectified projection matrix of camera 2, as stored by KITTI (optional)."""
    T_cam0_velo: np.ndarray | None = None
    """(4, 4) Velodyne -> rectified camera 0 (KITTI's ``Tr``; odometry poses are cam0 poses)."""

    @property
    def T_velo_cam2(self) -> np.ndarray:
        """(4, 4) camera 2 -> Velodyne: the exact inverse of ``T_cam2_velo`` (not ``R^T``: KITTI's
        calibration rotations are orthonormal only to ~1e-7, and camera poses ``T_world_velo @
        T_velo_cam2`` then agree with pykitti's ``T_w_imu @ inv(T_cam2_imu)`` to 1e-9 m)."""
        return np.linalg.inv(self.T_cam2_velo)

    @property
    def width(self) -> int:
        return int(self.image_size[0])

    @property
    def height(self) -> int:
        return int(self.image_size[1])

    def scaled(self, width: int, height: int) -> "Calibration":
        """The same camera resampled to ``width`` x ``height`` (used at network resolution)."""
        sx = width / self.width
        sy = height / self.height
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return Calibration(K=K, T_cam2_velo=self.T_cam2_velo, image_size=(width, height),
                           P2=None, T_cam0_velo=self.T_cam0_velo)


@dataclass
class LaserScan:
    """A planar 2D laser scan L_t, in the Velodyne frame.

    Bins with no return have ``ranges_m = inf`` and are excluded from ``points_velo``.
    """

    angles_rad: np.ndarray
    """(B,) float32 bin-centre azimuths, counter-clockwise from +x (forward), in [-pi, pi)."""
    ranges_m: np.ndarray
    """(B,) float32 horizontal range per bin; ``inf`` where the bin has no return."""
    points_velo: np.ndarray
    """(M, 3) float32 hit points (only valid bins) in the Velodyne frame; z = laser plane."""
    plane_z_velo_m: float
    """Height of the laser plane in the Velodyne frame (metres; negative: below the sensor)."""
    source: Literal["extracted", "native", "scanner"] = "extracted"
    """``extracted`` from the 3D scan, ``native`` from the synthetic planar scanner (ground truth),
    or ``scanner`` from a real planar laser (a bag's LaserScan topic)."""

    @property
    def valid(self) -> np.ndarray:
        """(B,) bool: bins with a return."""
        return np.isfinite(self.ranges_m)

    @property
    def num_hits(self) -> int:
        return int(self.valid.sum())


@dataclass
class Frame:
    """One time step of a sequence. Arrays are loaded when the frame is read, not before."""

    sequence: str
    """Sequence id (``05``, ``2011_09_26_drive_0001_sync``, ``object``)."""
    index: int
    """Position in the sequence (0-based)."""
    name: str
    """File stem on disk (``000042``, ``0000000042``)."""
    image: np.ndarray
    """(H, W, 3) uint8 RGB image of camera 2."""
    points_velo: np.ndarray
    """(N, 4) float32 Velodyne points x, y, z (m) and reflectance; non-finite rows removed."""
    calib: Calibration
    timestamp_s: float
    """Seconds since the start of the sequence."""
    T_world_velo: np.ndarray | None = None
    """(4, 4) ground-truth LiDAR pose, world = first LiDAR pose of the sequence (None if unknown)."""
    gt_depth_m: np.ndarray | None = None
    """(H, W) float32 dense ground-truth z-depth for image_2 (synthetic only; 0 = no surface)."""
    gt_laser: LaserScan | None = None
    """The frame's own planar 2D laser scan: the synthetic scanner's (``source="native"``) or a
    bag's LaserScan (``source="scanner"``, always L_t: :func:`~fusionmapping.data.laser.own_laser_scan`)."""
    gt_surface_id: np.ndarray | None = None
    """(H, W) int32 id of the surface each pixel sees (synthetic only; -1 = sky)."""
    extras: dict = field(default_factory=dict)

    @property
    def T_world_cam2(self) -> np.ndarray | None:
        if self.T_world_velo is None:
            return None
        return self.T_world_velo @ self.calib.T_velo_cam2


class Sequence(abc.ABC):
    """A lazily loaded sequence: ``len(seq)``, ``seq[i] -> Frame``, iteration.

    Readers open nothing heavier than file listings and calibration in ``__init__``; a
    4,500-frame sequence costs a directory listing until frames are asked for.
    """

    layout: Layout
    name: str
    root: Path
    calib: Calibration

    @abc.abstractmethod
    def __len__(self) -> int: ...

    @abc.abstractmethod
    def load_frame(self, index: int) -> Frame: ...

    @property
    def timestamps_s(self) -> np.ndarray:
        """(N,) float64 seconds since the first frame."""
        return np.arange(len(self), dtype=np.float64) * 0.1

    @property
    def poses_world_velo(self) -> np.ndarray | None:
        """(N, 4, 4) ground-truth LiDAR poses (world = first LiDAR pose), or None."""
        return None

    @property
    def is_synthetic(self) -> bool:
        return False

    @property
    def frame_ids(self) -> np.ndarray:
        """(N,) int64 frame numbers, ascending: the number in each frame's file name (a KITTI raw
        folder holding frames 5, 25, 45 of a drive has ``[5, 25, 45]``), else the index. Frame
        ``index`` is the position in the sequence; its neighbours are found by number
        (:meth:`neighbours`)."""
        return np.arange(len(self), dtype=np.int64)

    def neighbours(self, offset: int) -> np.ndarray:
        """(N,) int64 index of each frame's neighbour ``offset`` frame numbers away, -1 where it is
        not in the folder (:func:`neighbour_indices`); all -1 for independent snapshots
        (``is_continuous`` False, the object benchmark)."""
        return sequence_neighbours(self, offset)

    def neighbour(self, index: int, offset: int) -> int | None:
        """Index of frame ``index``'s neighbour ``offset`` frame numbers away, or None."""
        n = len(self)
        if not 0 <= index < n:
            raise IndexError(f"frame {index} out of range for sequence {self.name!r} with {n} frames")
        j = int(self.neighbours(offset)[index])
        return None if j < 0 else j

    def consecutive_runs(self) -> list[tuple[int, int]]:
        """Index ranges ``(start, stop)`` of frames with consecutive numbers (one per frame for
        independent snapshots)."""
        if not getattr(self, "is_continuous", True):
            return [(i, i + 1) for i in range(len(self))]
        return consecutive_runs(self.frame_ids)

    def load_points(self, index: int) -> np.ndarray:
        """(N, 4) float32 scan of frame ``index`` without reading the image (odometry, maps)."""
        return self.load_frame(index).points_velo

    def check_frame(self, index: int) -> None:
        """Raise :class:`~fusionmapping.errors.DataError` if frame ``index`` cannot be read.

        Readers with files on disk override this with a check that decodes nothing; this
        fallback reads the frame."""
        self.load_frame(index)

    def check_frame_files(self, index: int) -> None:
        """The part of :meth:`check_frame` that opens no file (what a training source of tens of
        thousands of frames checks when it opens; what only reading can show is found when the
        frame is read). Readers with files on disk override this; this fallback is
        :meth:`check_frame`."""
        self.check_frame(index)

    def __getitem__(self, index: int) -> Frame:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"frame {index} out of range for sequence {self.name!r} with {n} frames")
        return self.load_frame(index % n)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.load_frame(i)


@dataclass
class Mask3D:
    """The 3D-Mask of paper Eq. 4-7 and the boundaries it was drawn between.

    Boundary points are stored per laser point (row i of ``lower_*`` and ``upper_*`` belong to
    the same laser point); ``segment_id`` says which laser points were joined into one surface
    (consecutive rows with the same id form one polyline).
    """

    depth_m: np.ndarray
    """(H, W) float32: camera-frame depth ``s`` of the laser point for masked pixels, else 0."""
    lower_velo: np.ndarray
    """(M, 3) float32 lower boundary L_l (laser points shifted down), Velodyne frame."""
    upper_velo: np.ndarray
    """(M, 3) float32 upper boundary L_u (laser points shifted up), Velodyne frame."""
    lower_uv: np.ndarray
    """(M, 2) float32 projected lower boundary (pixels); NaN where behind the camera."""
    upper_uv: np.ndarray
    """(M, 2) float32 projected upper boundary (pixels); NaN where behind the camera."""
    segment_id: np.ndarray
    """(M,) int32 surface segment of each boundary point (-1: not in front of the camera)."""
    see_through: np.ndarray | None = None
    """(M,) bool: laser points seen through a near object, drawn (and bounded) at the range of
    the returns beside them (``MaskConfig.see_through_m``); None in a mask made elsewhere."""
    diagnostics: list[str] = field(default_factory=list)
    """Human-readable notes, e.g. ``"no laser points in front of the camera"``."""

    @property
    def coverage(self) -> float:
        """Fraction of image pixels that are masked."""
        return float((self.depth_m > 0).mean())


@dataclass
class LocalMap:
    """Map_t of paper Eq. 3: recent scans merged into the current LiDAR frame and cropped."""

    points_velo: np.ndarray
    """(N, 3) float32 points in the *current* Velodyne frame."""
    frame_indices: list[int]
    """Sequence indices of the scans it was built from, newest first."""
    crop_radius_m: float
    """Points farther than this from the sensor were dropped."""
    pose_source: str = "kiss-icp"
    """Where the relative poses came from (``kiss-icp``, ``ground-truth``)."""
    skipped: list[tuple[int, str]] = field(default_factory=list)
    """Scans that should have been merged but could not be read: (frame index, one-line reason).
    Map_t is built without them (a gap), not refused."""
