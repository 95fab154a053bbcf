"""KITTI odometry layout (also the layout of fusionmapping's synthetic sequences).

```
<root>/sequences/<id>/calib.txt         P0..P3 (3x4 rectified projections), Tr (velo -> cam0)
<root>/sequences/<id>/times.txt         seconds, one line per frame (optional)
<root>/sequences/<id>/image_2/%06d.png  left colour camera
<root>/sequences/<id>/velodyne/%06d.bin float32 x, y, z, reflectance
<root>/poses/<id>.txt                   cam0 poses, 12 numbers per line (optional)
```

Synthetic sequences add ground truth in their own folders (``depth_2/``, ``surface_2/``,
``laser_2d/``) and ``synth.json``; see :class:`KittiOdometrySequence`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import DataError
from .kitti import (
    KittiSequence,
    calib_matrix,
    check_bin_size,
    ensure_inside,
    first_readable_image,
    homogeneous,
    image_size,
    list_files,
    list_frames,
    read_key_values,
    read_png_uint16,
    read_poses_txt,
    read_times_txt,
    split_projection,
    warn_once,
)
from .types import Calibration, LaserScan

NO_TR_HINT = (
    " (velodyne -> camera 0 transform). This is probably the calib.txt shipped inside KITTI's "
    "data_odometry_color.zip / data_odometry_gray.zip, which lacks Tr: extract "
    "data_odometry_calib.zip over the dataset folder to replace it with the full calib.txt"
)

SYNTH_FOLDERS = ("depth_2", "surface_2", "laser_2d")


def odometry_calibration(calib_path: Path, image_path: Path) -> Calibration:
    """Camera-2 calibration from an odometry ``calib.txt`` and the size of one ``image_2`` image.

    ``P2 = K [I | t]`` in rectified cam0 coordinates, so ``T_cam2_cam0 = [I | K^-1 P2[:, 3]]``;
    ``Tr`` maps Velodyne to (rectified) cam0, hence ``T_cam2_velo = T_cam2_cam0 @ Tr``.
    """
    c = read_key_values(calib_path)
    P2 = calib_matrix(c, "P2", (3, 4), calib_path, " (the projection matrix of the left colour camera)")
    Tr = calib_matrix(c, "Tr", (3, 4), calib_path, NO_TR_HINT)
    K, T_cam2_cam0 = split_projection(P2)
    T_cam0_velo = homogeneous(Tr)
    return Calibration(
        K=K,
        T_cam2_velo=T_cam2_cam0 @ T_cam0_velo,
        image_size=image_size(image_path),
        P2=P2.copy(),
        T_cam0_velo=T_cam0_velo,
    )


def cam0_poses_to_velo(poses_cam0: np.ndarray, T_cam0_velo: np.ndarray) -> np.ndarray:
    """KITTI cam0 poses ``P_i = T_w_cam0_i`` -> LiDAR poses with world = the first LiDAR pose.

    ``T_velo0_velo_i = inv(Tr) @ inv(P_0) @ P_i @ Tr`` (``P_0`` is the identity in KITTI's
    files, but nothing here relies on that). General inverses, not ``R^T``: KITTI's ``Tr`` and
    poses are orthonormal only to about 1e-7, and the exact inverse makes frame 0 the identity.
    """
    Tr = T_cam0_velo
    T_velo0_w = np.linalg.inv(Tr) @ np.linalg.inv(poses_cam0[0])
    return T_velo0_w[None] @ poses_cam0 @ Tr[None]


class KittiOdometrySequence(KittiSequence):
    """A KITTI odometry sequence, or a synthetic sequence in the same layout.

    Synthetic ground truth, loaded into each :class:`Frame` when its folder exists:

    - ``depth_2/%06d.png`` (uint16, z-depth * 256, 0 = none) -> ``Frame.gt_depth_m`` (H, W) float32;
    - ``surface_2/%06d.png`` (uint16, id + 1, 0 = sky) -> ``Frame.gt_surface_id`` (H, W) int32, -1 = sky;
    - ``laser_2d/%06d.bin`` (float32 (B, 3): angle_rad, range_m, surface id) -> ``Frame.gt_laser``
      (``source="native"``, hit points at ``z = synth.json["laser_plane_z_velo_m"]``) and
      ``Frame.extras["gt_laser_surface_id"]`` (B,) int32;
    - ``synth.json`` (in the sequence folder, or in the data root) -> ``seq.synth_meta``, and
      ``seq.is_synthetic`` is then True.
    """

    layout = "kitti_odometry"

    def __init__(self, root: Path, data_dir: Path, sequence: str, poses_path: Path | None):
        self.root = root
        self.data_dir = data_dir
        self.name = sequence
        self.image_files, self.scan_files = list_frames(data_dir, data_dir / "image_2", data_dir / "velodyne")
        n = len(self.scan_files)
        self.size_image = first_readable_image(self.image_files, data_dir / "image_2")
        self.calib = odometry_calibration(self._open(data_dir / "calib.txt"), self._open(self.size_image))

        times = data_dir / "times.txt"
        if times.is_file():
            self._timestamps = read_times_txt(self._open(times), n, self.frame_ids)
            self.timestamps_source = "times.txt"
        else:
            self._timestamps = np.arange(n, dtype=np.float64) * 0.1
            self.timestamps_source = "assumed 10 Hz"
            warn_once(str(times), f"{times} not found: assuming frames at 10 Hz")

        self._poses = None
        self.poses_source = None
        if poses_path is None or not poses_path.is_file():
            self.poses_problem = f"no poses file {poses_path or root / 'poses' / f'{sequence}.txt'}"
        else:
            poses_cam0 = read_poses_txt(self._open(poses_path), expected=n, frame_ids=self.frame_ids)
            self._poses = cam0_poses_to_velo(poses_cam0, self.calib.T_cam0_velo)
            self.poses_source = poses_path

        self.synth_meta = None
        for meta_path in (data_dir / "synth.json", root / "synth.json"):
            if meta_path.is_file():
                try:
                    self.synth_meta = json.loads(self._open(meta_path).read_text(encoding="utf-8"))
                except (json.JSONDecodeError, UnicodeDecodeError) as e:
                    raise DataError(meta_path, f"not valid JSON: {e}") from None
                if not isinstance(self.synth_meta, dict):
                    raise DataError(meta_path, "expected a JSON object")
                self.synth_meta_path = meta_path
                break

        self._gt_dirs: dict[str, Path] = {}
        for folder in SYNTH_FOLDERS:
            d = data_dir / folder
            if d.is_dir():
                self._open(d)
                suffix = ".bin" if folder == "laser_2d" else ".png"
                stems = [p.stem for p in list_files(d, (suffix,))]
                if stems != [p.stem for p in self.scan_files]:
                    raise DataError(d, f"{len(stems)} files but the sequence has {n} frames "
                                       "(or their names differ from velodyne/)")
                self._gt_dirs[folder] = d
        if "laser_2d" in self._gt_dirs:
            meta = self.synth_meta or {}
            if "laser_plane_z_velo_m" not in meta:
                raise DataError(data_dir / "synth.json", "laser_2d/ exists but synth.json with 'laser_plane_z_velo_m' is missing")
            self.laser_plane_z_velo_m = float(meta["laser_plane_z_velo_m"])

    # ---- synthetic ground truth -------------------------------------------------------------

    def _gt_path(self, folder: str, index: int, suffix: str) -> Path:
        return self._open(self._gt_dirs[folder] / f"{self.frame_name(index)}{suffix}")

    def _check_size(self, path: Path, arr: np.ndarray) -> None:
        if (arr.shape[1], arr.shape[0]) != self.calib.image_size:
            raise DataError(path, f"is {arr.shape[1]}x{arr.shape[0]} but image_2 is {self.calib.width}x{self.calib.height}")

    def load_gt_depth(self, index: int) -> np.ndarray:
        """(H, W) float32 ground-truth z-depth in metres (0 = no surface)."""
        path = self._gt_path("depth_2", index, ".png")
        raw = read_png_uint16(path)
        self._check_size(path, raw)
        return raw.astype(np.float32) / np.float32(256.0)

    def load_gt_surface_id(self, index: int) -> np.ndarray:
        """(H, W) int32 id of the surface each pixel sees (-1 = sky)."""
        path = self._gt_path("surface_2", index, ".png")
        raw = read_png_uint16(path)
        self._check_size(path, raw)
        return raw.astype(np.int32) - 1

    def load_gt_laser(self, index: int) -> tuple[LaserScan, np.ndarray]:
        """The native planar scan and its per-bin surface ids ((B,) int32, -1 = no return)."""
        path = self._gt_path("laser_2d", index, ".bin")
        check_bin_size(path, path.stat().st_size, row_bytes=12, what="float32 angle_rad, range_m, surface id")
        data = np.fromfile(path, dtype="<f4").reshape(-1, 3)
        angles = np.ascontiguousarray(data[:, 0], dtype=np.float32)
        ranges = np.ascontiguousarray(data[:, 1], dtype=np.float32)
        if np.isnan(angles).any() or np.isnan(ranges).any():
            raise DataError(path, "contains NaN angles or ranges (no return must be +inf)")
        ranges = np.where(ranges > 0, ranges, np.float32(np.inf)).astype(np.float32)
        valid = np.isfinite(ranges)
        z = self.laser_plane_z_velo_m
        pts = np.stack(
            [ranges[valid] * np.cos(angles[valid]), ranges[valid] * np.sin(angles[valid]),
             np.full(int(valid.sum()), z, dtype=np.float32)],
            axis=1,
        ).astype(np.float32)
        scan = LaserScan(angles_rad=angles, ranges_m=ranges, points_velo=pts, plane_z_velo_m=z, source="native")
        return scan, data[:, 2].astype(np.int32)

    def _frame_extras(self, index: int) -> dict:
        out: dict = {}
        if "depth_2" in self._gt_dirs:
            out["gt_depth_m"] = self.load_gt_depth(index)
        if "surface_2" in self._gt_dirs:
            out["gt_surface_id"] = self.load_gt_surface_id(index)
        if "laser_2d" in self._gt_dirs:
            scan, ids = self.load_gt_laser(index)
            out["gt_laser"] = scan
            out["extras"] = {"gt_laser_surface_id": ids}
        return out

    @property
    def ground_truth(self) -> tuple[str, ...]:
        """Which synthetic ground-truth folders this sequence has."""
        return tuple(self._gt_dirs)


def _looks_like_odometry(d: Path) -> bool:
    """A sequence folder (``calib.txt`` or ``velodyne/``), not a raw drive or object split."""
    if not d.is_dir() or (d / "velodyne_points").exists() or (d / "calib").is_dir():
        return False
    return (d / "calib.txt").is_file() or (d / "velodyne").is_dir()


def find_odometry_dir(root: Path, sequence: str) -> tuple[Path, Path | None] | None:
    """The sequence folder and poses file for ``sequence`` if ``root`` is an odometry dataset.

    ``root`` may be the dataset folder (``root/sequences/<id>``, poses in ``root/poses``) or the
    ``sequences`` folder itself (``root/<id>`` with ``calib.txt``); poses are then not searched,
    since they would lie outside the data root.
    """
    d = root / "sequences" / sequence
    if d.is_dir():
        return ensure_inside(root, d), root / "poses" / f"{sequence}.txt"
    d = root / sequence
    if _looks_like_odometry(d):
        return ensure_inside(root, d), None
    return None


def odometry_ids(root: Path) -> list[str]:
    out = []
    for base in (root / "sequences", root):
        if base.is_dir():
            out += [p.name for p in base.iterdir() if _looks_like_odometry(p)]
    return sorted(set(out))
