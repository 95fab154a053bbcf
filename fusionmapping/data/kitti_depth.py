"""KITTI's annotated depth (depth completion's ``data_depth_annotated``): evaluation ground truth.

```
<root>/train/<drive>/proj_depth/groundtruth/image_02/0000000005.png    (or val/ instead of train/)
```

One 16-bit single-channel PNG per frame of image 2, the image's size: depth in metres = value / 256,
0 = no ground truth (Uhrig et al., "Sparsity Invariant CNNs", 3DV 2017: 11 scans accumulated,
outliers removed by stereo consistency; about 19 % of the pixels have a value). A file is named by
its frame number (10 digits, as KITTI raw's frames); KITTI leaves the first and last 5 frames of a
drive without one. ``fusionmapping eval --depth-gt-root`` scores against it
(:mod:`fusionmapping.evaluation.evaluate`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DataError
from .kitti import read_png_uint16

ANNOTATED_DEPTH_SCALE = 256.0
"""PNG value per metre."""
GROUNDTRUTH_SUBDIR = Path("proj_depth") / "groundtruth" / "image_02"
"""Where a drive's annotated depth lies inside its folder."""


def annotated_depth_dir(root: Path, drive: str) -> Path:
    """The folder holding drive ``drive``'s annotated-depth PNGs.

    ``root`` is a ``data_depth_annotated`` root (holding ``train/`` or ``val/``), one of those two
    folders (holding ``<drive>/``) or the drive's folder itself (holding ``proj_depth/``). Raises
    :class:`DataError` naming ``root`` when none of them holds the drive, or when ``root`` is
    another drive's folder.
    """
    root = Path(root)
    if not root.exists():
        raise DataError(root, "--depth-gt-root not found")
    if not root.is_dir():
        raise DataError(root, "--depth-gt-root is not a folder")
    if (root / GROUNDTRUTH_SUBDIR).is_dir():
        if root.name != drive:
            raise DataError(root, f"holds the annotated depth of {root.name}, not of {drive}")
        return root / GROUNDTRUTH_SUBDIR
    for d in (root / drive, root / "train" / drive, root / "val" / drive):
        if (d / GROUNDTRUTH_SUBDIR).is_dir():
            return d / GROUNDTRUTH_SUBDIR
    raise DataError(root, f"no annotated depth of {drive}: expected {{train,val}}/{drive}/{GROUNDTRUTH_SUBDIR.as_posix()}/ "
                          "below it (KITTI data_depth_annotated layout), or the drive's folder itself")


def annotated_depth_file(gt_dir: Path, frame_name: str) -> Path | None:
    """The annotated-depth PNG of the frame whose file stem is ``frame_name``, or None when the
    folder has none: ``<number as 10 digits>.png`` (KITTI's naming), else ``<frame_name>.png``."""
    names = [f"{frame_name}.png"]
    if frame_name.isdigit():
        names.insert(0, f"{int(frame_name):010d}.png")
    for n in names:
        if (gt_dir / n).is_file():
            return gt_dir / n
    return None


def read_annotated_depth(path: Path, image_size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 depth in metres (0 = no ground truth) of the PNG at ``path``.

    ``image_size`` is the frame's (width, height). Raises :class:`DataError` naming the file when it
    is not a single-channel 16-bit PNG or is not the image's size.
    """
    raw = read_png_uint16(path)
    W, H = image_size
    if raw.shape != (H, W):
        raise DataError(path, f"annotated depth is {raw.shape[1]}x{raw.shape[0]} pixels but the image is {W}x{H}")
    return depth_from_png_values(raw)


def depth_from_png_values(raw: np.ndarray) -> np.ndarray:
    """(H, W) uint16 KITTI depth PNG values -> float32 metres (value / 256; 0 = none)."""
    return raw.astype(np.float32) / np.float32(ANNOTATED_DEPTH_SCALE)


def depth_to_png_values(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) metres (0 or non-finite = none) -> the uint16 values KITTI stores: ``round(depth * 256)``,
    clipped to the PNG's range (256 m)."""
    d = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(d * ANNOTATED_DEPTH_SCALE), 0, np.iinfo(np.uint16).max).astype(np.uint16)


def write_annotated_depth(path: Path, depth_m: np.ndarray) -> None:
    """Write ``depth_m`` (H, W metres, 0 or non-finite = none) as KITTI does
    (:func:`depth_to_png_values`). For tests and converters."""
    import cv2

    v = depth_to_png_values(depth_m)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), v):
        raise DataError(path, "could not write the annotated-depth PNG")
