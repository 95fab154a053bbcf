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
    """(N, 4, 4) IMU poses from oxts packets (N, 6: lat, lon deg, alt m, roll, pitch, yaw rad).

    KITTI devkit convention: Mercator projection with the scale of the first latitude,
    ``R = Rz(yaw) Ry(pitch) Rx(roll)``, translations relative to the first packet.
    """
    lat, lon, alt, roll, pitch, yaw = lat_lon_alt_rpy.T
    scale = np.cos(np.deg2rad(lat[0]))
    tx = scale * np.deg2rad(lon) * EARTH_RADIUS_M
    ty = scale * EARTH_RADIUS_M * np.log(np.tan(np.deg2rad(90.0 + lat) / 2.0))
    t = np.stack([tx, ty, alt], axis=-1)
    R = _rot(2, yaw) @ _rot(1, pitch) @ _rot(0, roll)
    return make_T(R, t - t[0])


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
        oxts_dir = drive_dir / "oxts" / "data"
        if oxts_dir.is_dir():
            self._poses = self._read_oxts_poses(oxts_dir, n)

    def _read_oxts_poses(self, oxts_dir: Path, n: int) -> np.ndarray | None:
        imu_calib = self.date_dir / "calib_imu_to_velo.txt"
        if not imu_calib.is_file():
            warn_once(str(imu_calib), f"{imu_calib} not found: oxts/ is ignored, the drive has no ground-truth poses")
            return None
        c = read_key_values(self._open(imu_calib))
        T_velo_imu = make_T(calib_matrix(c, "R", (3, 3), imu_calib), calib_matrix(c, "T", (3,), imu_calib))
        files = list_files(self._open(oxts_dir), (".txt",))
        if [p.stem for p in files] != [p.stem for p in self.scan_files]:
            raise DataError(oxts_dir, f"{len(files)} oxts packets but the drive has {n} scans (or their names differ)")
        packets = np.zeros((n, 6))
        for i, p in enumerate(files):
            try:
                vals = [float(x) for x in self._open(p).read_text().split()]
            except ValueError:
                raise DataError(p, "oxts packet is not numbers") from None
            if len(vals) < 6 or not np.all(np.isfinite(vals[:6])):
                raise DataError(p, f"oxts packet needs lat, lon, alt, roll, pitch, yaw; found {len(vals)} numbers")
            packets[i] = vals[:6]
        T_w_imu = oxts_to_imu_poses(packets)
        T_imu_velo = np.linalg.inv(T_velo_imu)  # exact: the file's R is orthonormal to ~1e-7 only
        self.poses_source = oxts_dir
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
