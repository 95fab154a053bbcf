"""KITTI object-benchmark layout: independent single frames, each with its own calibration.

```
<root>/training/image_2/%06d.png
<root>/training/velodyne/%06d.bin
<root>/training/calib/%06d.txt     P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo
```

Frames come from different recording days, so intrinsics and even image size change from
frame to frame: ``Frame.calib`` (and :meth:`KittiObjectSequence.calib_for`) is the frame's own
calibration, while ``Sequence.calib`` is that of frame 0 only. The frames are not a trajectory
(``is_continuous`` is False): there are no poses and the timestamps are only a 10 Hz index.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import DataError
from .kitti import (
    KittiSequence,
    calib_matrix,
    ensure_inside,
    homogeneous,
    image_size,
    list_files,
    list_frames,
    read_key_values,
    split_projection,
)
from .types import Calibration

OBJECT_IDS = {"object": "training", "training": "training", "testing": "testing"}


def object_calibration(calib_path: Path, image_path: Path) -> Calibration:
    """``T_cam2_velo = T_cam2_rect0 @ R0_rect @ Tr_velo_to_cam`` from one object-benchmark calib file."""
    c = read_key_values(calib_path)
    P2 = calib_matrix(c, "P2", (3, 4), calib_path, " (projection matrix of the left colour camera)")
    R0 = calib_matrix(c, "R0_rect", (3, 3), calib_path, " (rectifying rotation of camera 0)")
    Tr = calib_matrix(c, "Tr_velo_to_cam", (3, 4), calib_path, " (Velodyne -> camera 0 transform)")
    K, T_cam2_rect0 = split_projection(P2)
    T_rect0_velo = homogeneous(R0) @ homogeneous(Tr)
    return Calibration(
        K=K,
        T_cam2_velo=T_cam2_rect0 @ T_rect0_velo,
        image_size=image_size(image_path),
        P2=P2.copy(),
        T_cam0_velo=T_rect0_velo,
    )


class KittiObjectSequence(KittiSequence):
    """The frames of ``training/`` (or ``testing/``) as a sequence of independent snapshots."""

    layout = "kitti_object"
    is_continuous = False

    def __init__(self, root: Path, split_dir: Path, sequence: str):
        self.root = root
        self.data_dir = split_dir
        self.name = sequence
        self.image_files, self.scan_files = list_frames(split_dir, split_dir / "image_2", split_dir / "velodyne")
        calib_dir = split_dir / "calib"
        if not calib_dir.is_dir():
            raise DataError(calib_dir, "calibration folder not found (one calib/<frame>.txt per frame)")
        calibs = {p.stem for p in list_files(self._open(calib_dir), (".txt",))}
        missing = [p.stem for p in self.scan_files if p.stem not in calibs]
        if missing:
            raise DataError(calib_dir, f"no calibration for {len(missing)} frames (first: {missing[0]}.txt)")
        self.calib_files = [calib_dir / f"{p.stem}.txt" for p in self.scan_files]
        self._timestamps = np.arange(len(self.scan_files), dtype=np.float64) * 0.1
        self.timestamps_source = "none (independent frames; 0.1 s per index)"
        self._poses = None
        self._calib_cache = lru_cache(maxsize=256)(self._read_calib)
        self.calib = self._first_calibration()

    def _first_calibration(self) -> Calibration:
        """The calibration of the first frame whose calibration file and image header read (a
        bad frame costs only itself); a DataError for the first frame when none does."""
        first_error = None
        for i in range(len(self)):
            try:
                return self.calib_for(i)
            except DataError as e:
                first_error = first_error or e
        raise first_error

    def _read_calib(self, index: int) -> Calibration:
        return object_calibration(self._open(self.calib_files[index]), self._open(self.image_files[index]))

    def calib_for(self, index: int) -> Calibration:
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range for sequence {self.name!r} with {len(self)} frames")
        return self._calib_cache(index)


def find_object_dir(root: Path, sequence: str) -> Path | None:
    split = OBJECT_IDS.get(sequence)
    if split is None:
        return None
    d = root / split
    if d.is_dir() and ((d / "velodyne").is_dir() or (d / "calib").is_dir()):
        return ensure_inside(root, d)
    return None


def object_ids(root: Path) -> list[str]:
    return ["object"] if find_object_dir(root, "object") else []
