"""A small calibration file for a bag that lacks (or has wrong) camera_info or tf (``--bag-calib``).

YAML (or JSON, which is YAML); every key is optional, and what it gives replaces what the bag says::

    base_frame: base_link                 # the platform's base frame (x forward, y left, z up)
    camera:                               # replaces camera_info
      K: [721.5, 0, 609.6, 0, 721.5, 172.9, 0, 0, 1]   # 3x3 row-major, pixels
      image_size: [1242, 375]             # width, height
    T_base_camera: [16 numbers]           # 4x4 row-major: camera optical frame -> base frame
    T_base_laser: [16 numbers]            # LaserScan frame -> base frame
    T_base_lidar: [16 numbers]            # PointCloud2 frame -> base frame
    ground_z_base_m: 0.0                  # height of the (level) ground in the base frame

Transforms follow the README's convention (``T_<to>_<from>``, ``p_base = T_base_camera @ p_camera``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import DataError

KEYS = ("base_frame", "camera", "T_base_camera", "T_base_laser", "T_base_lidar", "ground_z_base_m")


@dataclass(frozen=True)
class BagCalibration:
    """What a calibration file states (None: not stated, the bag's camera_info / tf decide)."""

    base_frame: str | None = None
    K: np.ndarray | None = None
    """(3, 3) float64 intrinsics."""
    image_size: tuple[int, int] | None = None
    T_base_camera: np.ndarray | None = None
    """(4, 4) float64 camera optical frame -> base."""
    T_base_laser: np.ndarray | None = None
    T_base_lidar: np.ndarray | None = None
    ground_z_base_m: float | None = None


def _matrix(path: Path, data: dict, key: str, n: int) -> np.ndarray | None:
    if key not in data or data[key] is None:
        return None
    try:
        a = np.asarray(data[key], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise DataError(path, f"{key!r} is not a list of numbers") from None
    if a.size != n * n or not np.isfinite(a).all():
        raise DataError(path, f"{key!r} needs {n * n} finite numbers ({n}x{n} row-major), found {a.size}")
    a = a.reshape(n, n)
    if n == 4:
        R = a[:3, :3]
        if not np.allclose(a[3], [0, 0, 0, 1]) or np.abs(R.T @ R - np.eye(3)).max() > 1e-3:
            raise DataError(path, f"{key!r} is not a rigid transform (last row 0 0 0 1, orthonormal rotation)")
    return a


def read_bag_calibration(path: Path) -> BagCalibration:
    """Parse a calibration file; a one-line DataError naming it for anything malformed."""
    from ruamel.yaml import YAML, YAMLError

    path = Path(path).expanduser()
    if not path.is_file():
        raise DataError(path, "calibration file not found")
    try:
        data = YAML(typ="safe").load(path.read_text(encoding="utf-8"))
    except (YAMLError, UnicodeDecodeError) as e:
        raise DataError(path, f"not valid YAML/JSON: {str(e).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise DataError(path, "expected a mapping of keys (" + ", ".join(KEYS) + ")")
    unknown = sorted(set(data) - set(KEYS))
    if unknown:
        raise DataError(path, f"unknown key(s) {', '.join(unknown)} (known: {', '.join(KEYS)})")
    cam = data.get("camera") or {}
    if not isinstance(cam, dict):
        raise DataError(path, "'camera' must hold K and image_size")
    K = _matrix(path, cam, "K", 3)
    size = cam.get("image_size")
    if (K is None) != (size is None):
        raise DataError(path, "'camera' needs both K and image_size")
    if size is not None and (len(size) != 2 or min(int(v) for v in size) <= 0):
        raise DataError(path, f"camera image_size must be [width, height], got {size}")
    ground = data.get("ground_z_base_m")
    return BagCalibration(
        base_frame=None if data.get("base_frame") is None else str(data["base_frame"]),
        K=K, image_size=None if size is None else (int(size[0]), int(size[1])),
        T_base_camera=_matrix(path, data, "T_base_camera", 4), T_base_laser=_matrix(path, data, "T_base_laser", 4),
        T_base_lidar=_matrix(path, data, "T_base_lidar", 4),
        ground_z_base_m=None if ground is None else float(ground))
