"""What a command runs on: one sequence (data root + id) and, where asked for, some of its frames.

Every command nests :class:`SequenceArgs` (or :class:`SequenceFramesArgs`) in its config, with
``tyro.conf.OmitArgPrefixes`` so the flags stay ``--data-root``, ``--sequence`` and ``--frames``,
and resolves it with :func:`resolve_sequence` / :func:`open_selected`:

* neither flag: the bundled synthetic sequence (generated once into the cache);
* ``--sequence ID`` alone: under ``$KITTI_ROOT``;
* ``--data-root ROOT`` alone: the one sequence under ROOT (an error lists them when there are several);
* both: that sequence;
* a bag (``--bag FILE``, ``--source bag:FILE[:A:B]`` or ``--data-root FILE``): that bag, read
  with the topic / calibration flags (:meth:`SequenceArgs.bag_options`); ``:A:B`` sets
  ``--frames`` where the command has it and it is not given.

Frames (:func:`parse_frames`) are written ``A:B`` (end exclusive; A or B may be left out, negative
values count from the end), ``A:B:S`` (every S-th) or single indices, and any of these separated by
commas (``12,40``, ``0:10,50:60``). Errors use :mod:`fusionmapping.errors`' frame-range wording.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import ConfigError, DataError, bad_frame_spec, frame_out_of_range, no_frame_selected

if TYPE_CHECKING:
    from .bag_index import BagOptions
    from .types import Sequence

FRAME_SYNTAX = ("A:B (end exclusive; A or B may be left out), A:B:S (every S-th) or single indices, "
                "separated by commas, e.g. 10:40, 0:100:5 or 12,40")
"""How frames are written, as error messages and ``--help`` say it."""


@dataclass
class SequenceArgs:
    """Which sequence a command runs on (``--data-root``, ``--sequence``)."""

    data_root: Path | None = None
    """Folder holding the sequence: a KITTI odometry folder (with sequences/), a KITTI raw folder
    (above or at the date) or the object benchmark folder above training/. Default: $KITTI_ROOT
    when --sequence is given, else the bundled synthetic sequence (generated once into the cache)."""
    sequence: str | None = None
    """Sequence id: 05, 2011_09_26_drive_0001_sync, object. May be left out when the data root holds
    exactly one sequence."""
    bag: Path | None = None
    """A ROS 1 .bag, a ROS 2 bag folder or an .mcap file to open (the same as --data-root FILE)."""
    source: str | None = None
    """bag:FILE[:A:B]: a bag and optionally frames A:B of it (the training sources' syntax)."""
    image_topic: str | None = None
    """Bags: the camera topic (sensor_msgs/Image or CompressedImage); default: the only one."""
    camera_info_topic: str | None = None
    """Bags: the camera's CameraInfo topic; default: <image ns>/camera_info, else the only one."""
    laser_topic: str | None = None
    """Bags: the planar laser (LaserScan), L_t; default: the only one; none: slice the 3D scan."""
    lidar_topic: str | None = None
    """Bags: the 3D LiDAR (PointCloud2) for Map_t, LiDAR metrics, kiss-icp; default: the only one; none: leave it out."""
    base_frame: str | None = None
    """Bags: the base frame in tf; default: base_link, else base_footprint, else base."""
    bag_calib: Path | None = None
    """Bags: a YAML calibration file (K, image size, T_base_camera/laser/lidar, ground) replacing camera_info / tf."""
    sync_tolerance_s: float = 0.05
    """Bags: a LaserScan / PointCloud2 belongs to a camera frame within this many seconds of its stamp."""
    kitti_lidar: bool = False
    """Bags: the LiDAR is KITTI's HDL-64 as KITTI ships it (kiss-icp applies KITTI's correction)."""

    def __post_init__(self) -> None:
        """``--source bag:FILE[:A:B]`` and ``--bag FILE`` become ``--data-root FILE`` (and ``--frames A:B``)."""
        if self.source is not None:
            parts = str(self.source).split(":")
            if parts[0] == "pack":
                raise ConfigError(f"--source {self.source!r}: a pack holds training samples (network-resolution images, "
                                  "3D-Mask, sparse depth), not frames; train-depth reads it, this command reads the "
                                  "source it was packed from (its pack.json names it)")
            if parts[0] != "bag" or len(parts) not in (2, 4) or not parts[1]:
                raise ConfigError(f"--source {self.source!r}: expected bag:FILE[:A:B] (a ROS 1 .bag, a ROS 2 bag "
                                  "folder or an .mcap file, optionally frames A:B)")
            if self.bag is not None and Path(parts[1]) != Path(self.bag):
                raise ConfigError(f"--source {self.source} and --bag {self.bag} name different bags")
            self.bag = Path(os.path.expandvars(parts[1])).expanduser()
            if len(parts) == 4:
                frames = {f.name: f for f in dataclasses.fields(self)}.get("frames")
                if frames is None:
                    raise ConfigError(f"--source {self.source}: this command runs on a whole sequence; "
                                      f"drop :{parts[2]}:{parts[3]}")
                wanted = f"{parts[2]}:{parts[3]}"
                if self.frames == frames.default:        # --frames not given (its default: None or ":")
                    self.frames = wanted
                elif self.frames != wanted:
                    raise ConfigError(f"--source {self.source} and --frames {self.frames}: give the frames once")
        if self.bag is not None:
            if self.data_root is not None and Path(self.data_root) != Path(self.bag):
                raise ConfigError(f"--bag {self.bag} and --data-root {self.data_root}: give one of them")
            self.data_root = Path(self.bag)

    def bag_options(self) -> "BagOptions":
        """The bag flags as :class:`~fusionmapping.data.bag_index.BagOptions` (unused for KITTI folders)."""
        from .bag_index import BagOptions

        return BagOptions(image_topic=self.image_topic, camera_info_topic=self.camera_info_topic,
                          laser_topic=self.laser_topic, lidar_topic=self.lidar_topic, base_frame=self.base_frame,
                          calib_file=self.bag_calib, sync_tolerance_s=self.sync_tolerance_s,
                          kitti_lidar=self.kitti_lidar)


@dataclass
class SequenceFramesArgs(SequenceArgs):
    """A sequence and some of its frames (``--data-root``, ``--sequence``, ``--frames``)."""

    frames: str | None = None
    """Frames: A:B (end exclusive; A or B may be left out), A:B:S (every S-th) or single indices,
    separated by commas, e.g. 10:40, 0:100:5 or 12,40. Default: every frame."""


def check_data_root(root: Path, sequence: str | None, hint: str = "") -> None:
    """DataError naming ``root`` when it is missing or not a folder (``hint`` is appended)."""
    looked = f" (looked for sequence {sequence!r} there)" if sequence else ""
    tail = f". {hint}" if hint else ""
    if not root.exists():
        raise DataError(root, f"data root not found{looked}{tail}")
    if not root.is_dir():
        raise DataError(root, f"data root is not a folder{looked}: point --data-root at the folder holding "
                              f"the sequences{tail}")


def resolve_sequence(args: SequenceArgs, *, hint: str = "") -> tuple[Path, str]:
    """(data root, sequence id) that ``args`` name (the rules in the module docstring).

    The synthetic default is generated on first use. Raises ConfigError / DataError naming what
    is missing; ``hint`` (how to point the command at KITTI) is appended to those messages.
    """
    from .detect import available_sequences

    tail = f". {hint}" if hint else ""
    root = args.data_root
    if root is None and args.sequence is not None:
        env = os.environ.get("KITTI_ROOT")
        if not env:
            raise ConfigError(f"--sequence {args.sequence}: no --data-root given and $KITTI_ROOT is not set{tail}")
        root = Path(env)
    if root is None:
        from .synth import default_sequence

        default_root, default_id = default_sequence()
        return Path(default_root), str(default_id)
    root = Path(root).expanduser()
    from .bag_index import bag_name, is_bag_path

    if is_bag_path(root):   # a bag is one sequence, named by its stem
        return root, args.sequence or bag_name(root)
    bags = "a ROS 1 .bag, an .mcap or .db3 file, or a ROS 2 bag folder (with metadata.yaml)"
    if args.bag is not None and (root.is_file() or not root.exists()):
        raise DataError(root, f"not a bag: expected {bags}" + ("" if root.exists() else " (not found)"))
    if root.is_file():
        raise DataError(root, f"data root is not a folder, nor a bag: expected a KITTI or synthetic data folder, {bags}")
    check_data_root(root, args.sequence, hint)
    if args.sequence is not None:
        return root, args.sequence
    ids = available_sequences(root)
    if len(ids) != 1:
        raise ConfigError(f"--sequence is needed for {root} (sequences: {', '.join(ids) or 'none found'}){tail}")
    return root, ids[0]


def open_selected(args: SequenceArgs, *, hint: str = "") -> "Sequence":
    """The sequence ``args`` name, opened (:func:`resolve_sequence`, then ``open_sequence``; a bag
    with the bag flags)."""
    from .detect import open_sequence

    return open_sequence(*resolve_sequence(args, hint=hint), bag=args.bag_options())


def _index(text: str, default: int) -> int:
    text = text.strip()
    return int(text) if text else default


def parse_frames(spec: str | None, num_frames: int, *, option: str = "--frames") -> list[int]:
    """Frame indices of an ``num_frames``-frame sequence that ``spec`` selects, ascending and unique.

    ``None`` (or ``":"``) selects every frame. A range's start must be a frame and its end at most
    ``num_frames``; a single index must be a frame (ConfigError otherwise, in the shared wording).
    """
    n = int(num_frames)
    if spec is None:
        return list(range(n))
    parts = [p.strip() for p in str(spec).split(",")]
    if not any(parts):
        raise bad_frame_spec(option, spec, FRAME_SYNTAX)
    out: set[int] = set()
    for part in filter(None, parts):
        fields = part.split(":")
        try:
            if len(fields) == 1:
                i = int(part)
                if not -n <= i < n:
                    raise frame_out_of_range(option, i, n)
                out.add(i % n)
                continue
            if len(fields) > 3:
                raise ValueError(part)
            a, b = _index(fields[0], 0), _index(fields[1], n)
            step = _index(fields[2], 1) if len(fields) == 3 else 1
        except ValueError:
            raise bad_frame_spec(option, spec, FRAME_SYNTAX) from None
        if step < 1:
            raise bad_frame_spec(option, spec, FRAME_SYNTAX)
        start, stop = a + n if a < 0 else a, b + n if b < 0 else b
        if not 0 <= start < n:
            raise frame_out_of_range(option, a, n)
        if not 0 <= stop <= n:
            raise frame_out_of_range(option, b, n)
        if start >= stop:
            raise no_frame_selected(option, spec, n)
        out.update(range(start, stop, step))
    return sorted(out)
