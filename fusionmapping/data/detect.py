"""Layout detection: ``open_sequence(data_root, sequence)`` picks the reader from what is on disk.

Order of the checks (the first that matches wins):

1. KITTI odometry: ``<root>/sequences/<id>/``, or ``<root>/<id>/`` with ``calib.txt`` or
   ``velodyne/`` (``<root>`` is then the ``sequences`` folder itself).
2. KITTI object: id ``object`` / ``training`` / ``testing`` and ``<root>/training/`` (etc.).
3. KITTI raw: ``<root>/<date>/<id>/`` or ``<root>/<id>/`` with ``velodyne_points/``, where
   ``<id>`` is the drive folder name (``2011_09_26_drive_0001_sync``).

Before all of them: a data root that is a bag (a ROS 1 ``.bag``, an ``.mcap`` or ``.db3`` file,
a ROS 2 bag folder with ``metadata.yaml``) is that one sequence, named by its stem
(:mod:`fusionmapping.data.bag`; its topics and calibration come from ``bag=BagOptions(...)``).

The id is validated first and every folder and file is checked, by its name, to lie inside the
resolved data root: ``../../etc`` and absolute paths are refused, while symlinks the user put
in the data root (``sequences/05 -> /mnt/disk2/05``, frames linked to another disk) are followed.
A truncated scan or a corrupt image costs only its own frame (see
:mod:`fusionmapping.data.readable`); a sequence with no readable scan or image is refused.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import DataError
from .bag_index import BagOptions, bag_name, is_bag_path
from .kitti import KittiSequence, validate_sequence_id
from .kitti_object import KittiObjectSequence, find_object_dir, object_ids
from .kitti_odometry import KittiOdometrySequence, find_odometry_dir, odometry_ids
from .kitti_raw import KittiRawSequence, find_raw_dirs, raw_ids
from .types import Sequence, describe_gaps


def resolve_data_root(data_root: str | Path) -> Path:
    root = Path(data_root).expanduser()
    if not root.exists():
        raise DataError(root, "data root not found")
    if not root.is_dir():
        raise DataError(root, "data root is not a folder")
    return root.resolve()


def available_sequences(data_root: str | Path) -> list[str]:
    """Every sequence id that :func:`open_sequence` could be asked for under ``data_root``."""
    if is_bag_path(Path(data_root).expanduser()):
        return [bag_name(Path(data_root).expanduser())]
    root = resolve_data_root(data_root)
    return sorted(set(odometry_ids(root)) | set(object_ids(root)) | set(raw_ids(root)))


def open_sequence(data_root: str | Path, sequence: str | None = None, *,
                  bag: BagOptions | None = None) -> Sequence:
    """Open sequence ``sequence`` under ``data_root``, detecting the KITTI layout; a data root
    that is a bag opens that bag (``sequence`` is then its name or None; ``bag`` its options).

    Raises :class:`~fusionmapping.errors.DataError` (naming the file) for a missing root, an
    invalid or unknown id, and any missing, truncated or inconsistent file found while listing.
    Only file listings, calibration, timestamps and poses are read here; images and scans are
    read per frame.
    """
    path = Path(data_root).expanduser()
    if is_bag_path(path):
        from .bag import open_bag

        if sequence not in (None, bag_name(path)):
            raise DataError(path, f"is a bag: its one sequence is {bag_name(path)!r}, not {sequence!r}")
        return open_bag(path, bag)
    if path.is_file():
        raise DataError(path, "data root is not a folder, nor a bag (.bag, .mcap, .db3, or a ROS 2 bag folder)")
    root = resolve_data_root(data_root)
    sequence = validate_sequence_id(str(sequence))

    odo = find_odometry_dir(root, sequence)
    if odo is not None:
        data_dir, poses = odo
        return KittiOdometrySequence(root, data_dir, sequence, poses)
    obj = find_object_dir(root, sequence)
    if obj is not None:
        return KittiObjectSequence(root, obj, sequence)
    raw = find_raw_dirs(root, sequence)
    if raw is not None:
        date_dir, drive_dir = raw
        return KittiRawSequence(root, date_dir, drive_dir)

    looked = [root / "sequences" / sequence, root / sequence]
    if sequence in ("object", "training", "testing"):
        looked.append(root / ("training" if sequence == "object" else sequence))
    m = re.match(r"^(\d{4}_\d{2}_\d{2})_drive_", sequence)
    if m:
        looked.append(root / m.group(1) / sequence)
    ids = available_sequences(root)
    found = ", ".join(ids[:30]) + (f", ... ({len(ids)} in all)" if len(ids) > 30 else "") if ids else "none"
    raise DataError(
        root,
        f"no sequence {sequence!r}: looked for " + ", ".join(str(p) for p in looked)
        + f". Available here: {found}",
    )


def describe(seq: KittiSequence) -> dict:
    """A JSON-ready summary of a sequence (what ``fusionmapping info --json`` prints)."""
    c = seq.calib
    t = seq.timestamps_s
    ids = seq.frame_ids
    runs = seq.consecutive_runs()
    poses = seq.poses_world_velo
    out = {
        "layout": seq.layout,
        "sequence": seq.name,
        "data_root": str(seq.root),
        "data_dir": str(seq.data_dir),
        "num_frames": len(seq),
        "first_frame": seq.frame_name(0),
        "last_frame": seq.frame_name(len(seq) - 1),
        "image_size": [c.width, c.height],
        "fx": float(c.K[0, 0]),
        "fy": float(c.K[1, 1]),
        "cx": float(c.K[0, 2]),
        "cy": float(c.K[1, 2]),
        "K": c.K.tolist(),
        "T_cam2_velo": c.T_cam2_velo.tolist(),
        "T_cam0_velo": None if c.T_cam0_velo is None else c.T_cam0_velo.tolist(),
        "per_frame_calibration": seq.layout == "kitti_object",
        "is_continuous": bool(seq.is_continuous),
        "has_poses": poses is not None,
        "poses_source": None if seq.poses_source is None else str(seq.poses_source),
        "timestamps_source": seq.timestamps_source,
        "duration_s": float(t[-1] - t[0]) if len(t) else 0.0,
        "hz": float((ids[-1] - ids[0]) / (t[-1] - t[0])) if seq.is_continuous and len(t) > 1 and t[-1] > t[0] else None,
        "first_frame_number": int(ids[0]),
        "last_frame_number": int(ids[-1]),
        "consecutive_runs": len(runs),
        "gaps": describe_gaps(ids) if seq.is_continuous else "",
        "is_synthetic": bool(seq.is_synthetic),
    }
    if poses is not None:
        steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        out["path_length_m"] = float(steps.sum())
    if seq.layout == "ros_bag":   # topics, frames, ground, synchronisation
        out.update(seq.describe(), has_lidar=seq.has_lidar, has_laser=seq.has_laser)
    if seq.is_synthetic:
        out["synth"] = seq.synth_meta
        out["ground_truth"] = list(getattr(seq, "ground_truth", ()))
    return out
