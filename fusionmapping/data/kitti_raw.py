"""KITTI raw layout: one synchronised drive, calibrated per recording day.

```
<date>/calib_cam_to_cam.txt     P_rect_02 (3x4), R_rect_00 (3x3), S_rect_02, ...
<date>/calib_velo_to_cam.txt    R (3x3), T (3): Velodyne -> unrectified cam0
<date>/calib_imu_to_velo.txt    R, T: IMU -> Velodyne (only needed for oxts poses)
<date>/<date>_drive_<n>_sync/image_02/data/%010d.png
<date>/<date>_drive_<n>_sync/velodyne_points/data/%010d.bin
<date>/<date>_drive_<n>_sync/{velodyne_points,image_02}/timestamps.txt   (optional)
<date>/<date>_drive_<n>_sync/oxts/data/%010d.txt                         (optional)
```

A drive folder may hold only some of the drive's frames: frame numbers come from the file names,
the timestamps files are the drive's whole ones (line i is frame i), and the oxts packets are
matched to frames by name. Ground-truth poses come from ``oxts/`` (pykitti's convention, see
:func:`oxts_to_imu_poses`); when they cannot be made, the drive still opens and
``poses_problem`` says why.

The sequence id is the drive folder's name; ``--data-root`` is the folder above ``<date>`` or
``<date>`` itself.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..geometry import invert_T, make_T
from .kitti import (
    KittiSequence,
    calib_matrix,
    ensure_inside,
    first_readable_image,
    homogeneous,
    image_size,
    list_files,
    list_frames,
    read_datetime_timestamps,
    read_key_values,
    split_projection,
    warn_once,
)
from .types import Calibration

DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_.+_sync$")
EARTH_RADIUS_M = 6378137.0


def raw_calibration(cam_to_cam: Path, velo_to_cam: Path, image_path: Path) -> Calibration:
    """Camera-2 calibration of a raw drive.

    ``[R|T]`` maps Velodyne to unrectified cam0, ``R_rect_00`` rectifies cam0 and
    ``P_rect_02 = K [I | t]`` projects rectified cam0 coordinates into camera 2, so
    ``T_cam2_velo = T_cam2_rect0 @ R_rect_00 @ [R|T]`` (the devkit's
    ``P_rect_02 @ R_rect_00 @ [R|T]`` is ``K`` times its top three rows).
    """
    cc = read_key_values(cam_to_cam)
    vc = read_key_values(velo_to_cam)
    P2 = calib_matrix(cc, "P_rect_02", (3, 4), cam_to_cam, " (rectified projection of camera 2)")
    R_rect = calib_matrix(cc, "R_rect_00", (3, 3), cam_to_cam, " (rectifying rotation of camera 0)")
    R = calib_matrix(vc, "R", (3, 3), velo_to_cam, " (rotation Velodyne -> camera 0)")
    T = calib_matrix(vc, "T", (3,), velo_to_cam, " (translation Velodyne -> camera 0)")
    K, T_cam2_rect0 = split_projection(P2)
    T_rect0_velo = homogeneous(R_rect) @ make_T(R, T)
    return Calibration(
        K=K,
        T_cam2_velo=T_cam2_rect0 @ T_rect0_velo,
        image_size=image_size(image_path),
        P2=P2.copy(),
        T_cam0_velo=T_rect0_velo,
    )


def _rot(axis: int, a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    sign = -1.0 if axis == 1 else 1.0  # rotation about y has the sine signs swapped
    R[..., i, j] = -s * sign
    R[..., j, i] = s * sign
    return R


def oxts_to_imu_poses(lat_lon_alt_rpy: np.ndarray) -> np.ndarray:
    """(N, 4, 4) IMU poses ``T_w_imu`` from oxts packets (N, 6+: lat, lon deg, alt m, roll, pitch,
    yaw rad, as the packet files start).

    pykitti's ``load_oxts_packets_and_poses`` exactly, written with its expressions: a Mercator
    projection scaled at the *first* packet's latitude (``scale = cos(lat0)``, ``tx = scale * lon
    * pi * er / 180``, ``ty = scale * er * log(tan((90 + lat) * pi / 360))``, ``tz = alt``, ``er =
    6378137 m``), ``R = Rz(yaw) Ry(pitch) Rx(roll)``, translations relative to the first packet
    (the rotation is not: the world is East-North-Up at the first GPS position).
    """
    p = np.asarray(lat_lon_alt_rpy, dtype=np.float64)
    lat, lon, alt, roll, pitch, yaw = p[:, :6].T
    er = EARTH_RADIUS_M
    scale = np.cos(lat[0] * np.pi / 180.0)
    tx = scale * lon * np.pi * er / 180.0
    ty = scale * er * np.log(np.tan((90.0 + lat) * np.pi / 360.0))
    t = np.stack([tx, ty, alt], axis=-1)
    R = _rot(2, yaw) @ (_rot(1, pitch) @ _rot(0, roll))
    return make_T(R, t - t[0])


def read_oxts_packet(path: Path) -> np.ndarray:
    """(6,) lat, lon, alt, roll, pitch, yaw of one oxts packet file (30 numbers on one line), or a
    :class:`DataError` naming the file."""
    try:
        vals = [float(x) for x in path.read_text(encoding="utf-8", errors="replace").split()]
    except ValueError:
        raise DataError(path, "oxts packet is not numbers") from None
    except OSError as e:
        raise DataError(path, f"cannot read: {e.strerror or e}") from None
    if len(vals) < 6 or not np.all(np.isfinite(vals[:6])):
        raise DataError(path, f"oxts packet needs lat, lon, alt, roll, pitch, yaw; found {len(vals)} numbers")
    return np.asarray(vals[:6], dtype=np.float64)


class KittiRawSequence(KittiSequence):
    """One KITTI raw ``*_sync`` drive (rectified images, synchronised scans)."""

    layout = "kitti_raw"

    def __init__(self, root: Path, date_dir: Path, drive_dir: Path):
        self.root = root
        self.data_dir = drive_dir
        self.date_dir = date_dir
        self.name = drive_dir.name
        self.image_files, self.scan_files = list_frames(
            drive_dir, drive_dir / "image_02" / "data", drive_dir / "velodyne_points" / "data"
        )
        n = len(self.scan_files)
        self.size_image = first_readable_image(self.image_files, drive_dir / "image_02" / "data")
        self.calib = raw_calibration(
            self._open(date_dir / "calib_cam_to_cam.txt"),
            self._open(date_dir / "calib_velo_to_cam.txt"),
            self._open(self.size_image),
        )

        self.timestamps_source = "assumed 10 Hz"
        self._timestamps = np.arange(n, dtype=np.float64) * 0.1
        for sub in ("velodyne_points", "image_02"):
            ts = drive_dir / sub / "timestamps.txt"
            if ts.is_file():
                self._timestamps = read_datetime_timestamps(self._open(ts), n, self.frame_ids)
                self.timestamps_source = f"{sub}/timestamps.txt"
                break
        else:
            warn_once(str(drive_dir), f"{drive_dir}: no velodyne_points/timestamps.txt or image_02/timestamps.txt; "
                                      "assuming frames at 10 Hz")

        self._poses = None
        self.poses_source = None
        self.poses_problem = None
        oxts_dir = drive_dir / "oxts" / "data"
        if oxts_dir.is_dir():
            try:
                self._poses = self._read_oxts_poses(oxts_dir)
                self.poses_source = oxts_dir
            except DataError as e:   # the drive still opens; what needs ground truth says why it has none
                self.poses_problem = str(e)
                warn_once(f"{oxts_dir}:poses", f"{e}; the drive has no ground-truth poses")
        else:
            self.poses_problem = f"{drive_dir}: no oxts/data folder (KITTI raw's GPS/IMU packets)"

    def _read_oxts_poses(self, oxts_dir: Path) -> np.ndarray:
        """(N, 4, 4) LiDAR poses (world = the first frame's LiDAR pose) from the oxts packets of
        the frames present (by file name: a folder holding frames 5, 25, 45 uses packets 5, 25,
        45, the first of them fixing the Mercator scale, as pykitti does with ``frames=``).

        ``T_world_velo_i = T_velo_imu @ inv(T_w_imu_0) @ T_w_imu_i @ inv(T_velo_imu)`` with
        ``T_velo_imu`` from the date's ``calib_imu_to_velo.txt``: pykitti's IMU poses moved to the
        LiDAR (pykitti's camera poses are ``T_w_imu @ inv(T_cam_imu)``, ``T_cam_imu = T_cam_velo @
        T_velo_imu``, so camera poses follow with this reader's ``T_cam2_velo``). Raises
        :class:`DataError` (one line) for a missing calibration, frames without a packet, or a
        packet that is not numbers.
        """
        imu_calib = self.date_dir / "calib_imu_to_velo.txt"
        if not imu_calib.is_file():
            raise DataError(imu_calib, "not found: oxts/ packets need the IMU -> Velodyne calibration")
        c = read_key_values(self._open(imu_calib))
        T_velo_imu = make_T(calib_matrix(c, "R", (3, 3), imu_calib), calib_matrix(c, "T", (3,), imu_calib))
        files = {p.stem: p for p in list_files(self._open(oxts_dir), (".txt",))}
        missing = [p.stem for p in self.scan_files if p.stem not in files]
        if missing:
            ids = ", ".join(str(int(m)) if m.isdigit() else m for m in missing[:8])
            more = f" and {len(missing) - 8} more" if len(missing) > 8 else ""
            raise DataError(oxts_dir, f"no oxts packet for {len(missing)} of the {len(self.scan_files)} frames "
                                      f"(frames {ids}{more})")
        packets = np.stack([read_oxts_packet(self._open(files[p.stem])) for p in self.scan_files])
        T_w_imu = oxts_to_imu_poses(packets)
        T_imu_velo = np.linalg.inv(T_velo_imu)  # exact: the file's R is orthonormal to ~1e-7 only
        return T_velo_imu @ invert_T(T_w_imu[0]) @ T_w_imu @ T_imu_velo


def find_raw_dirs(root: Path, sequence: str) -> tuple[Path, Path] | None:
    """(date folder, drive folder) for drive ``sequence`` under ``root`` or ``root/<date>``."""
    m = DRIVE_RE.match(sequence)
    parents = ([root / m.group(1)] if m else []) + [root]
    for parent in parents:
        d = parent / sequence
        if d.is_dir() and ((d / "velodyne_points").is_dir() or (d / "image_02").is_dir()):
            return ensure_inside(root, parent), ensure_inside(root, d)
    return None


def raw_ids(root: Path) -> list[str]:
    out = []
    for base in [root] + [p for p in root.iterdir() if p.is_dir()]:
        if base.is_dir():
            out += [p.name for p in base.iterdir() if p.is_dir() and (p / "velodyne_points").is_dir()]
    return sorted(set(out))
