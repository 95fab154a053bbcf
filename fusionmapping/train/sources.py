"""Training sources: which sequences, frames and sampling weights a training run draws from.

A source is written ``ROOT:SEQ[:A:B][@W]``: a data root (KITTI odometry, KITTI raw or synthetic;
``$VARS`` and ``~`` are expanded), a sequence id, an optional frame range ``A:B`` (B exclusive)
and a sampling weight ``W`` (default 1: every sample of every source is equally likely; 2 makes
each sample of that source twice as likely). ``train-depth`` and ``train-refine`` take any number
of them (``--source``, repeatable) or a source-list file (``--sources-file``, one per line, ``#``
comments), e.g. the paper's KITTI odometry setup::

    $KITTI_ROOT:00
    $KITTI_ROOT:01
    ...
    $KITTI_ROOT:10

A source that is one file or folder rather than a sequence under a data root is written with its
kind first: ``KIND:PATH[:A:B][@W]``, KIND one of :data:`PATH_KINDS` (``bag:run1.mcap:0:500``).
``pack:DIR`` is a packed sample store (``fusionmapping pack``, :mod:`fusionmapping.train.pack`): its
frame range counts frames of the sequence it was packed from, as that source's range would.

Frames that are for evaluation only (:mod:`fusionmapping.data.splits`) never reach training: a
source whose explicit range covers one is refused, a source without a range leaves them out.
Unreadable frames (:mod:`fusionmapping.data.readable`) are left out with one warning line each: those a
``stat`` shows (a missing, empty or truncated scan, a missing or empty image) when the source opens,
an image damaged inside when a sample reads it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from ..errors import ConfigError, DataError

if TYPE_CHECKING:
    from ..data.types import Sequence

SOURCE_SYNTAX = "ROOT:SEQ[:A:B][@W]"
PATH_KINDS = ("bag", "pack")
"""Source kinds written ``KIND:PATH[:A:B][@W]``: a recording (ROS 1/2 bag, MCAP) or a packed sample store."""
SourceKind = Literal["kitti", "bag", "pack"]


@dataclass(frozen=True)
class SourceSpec:
    """One training source as written on the command line."""

    root: Path
    """Data root."""
    sequence: str
    """Sequence id under the root."""
    frames: str | None = None
    """Frame range ``A:B`` (B exclusive); None: every frame."""
    weight: float = 1.0
    """Sampling weight of each of this source's samples."""
    kind: SourceKind = "kitti"
    """``kitti``: ``sequence`` under the data root ``root`` (KITTI odometry, raw, object or synthetic);
    otherwise ``root`` is the bag or pack itself and ``sequence`` its name (the file or folder stem)."""

    def __str__(self) -> str:
        s = f"{self.kind}:{self.root}" if self.kind != "kitti" else f"{self.root}:{self.sequence}"
        return s + (f":{self.frames}" if self.frames else "") + (f"@{self.weight:g}" if self.weight != 1 else "")


def parse_source(text: str, *, where: str = "--source") -> SourceSpec:
    """``ROOT:SEQ[:A:B][@W]`` -> :class:`SourceSpec`; :class:`ConfigError` naming ``where`` otherwise."""
    raw = text
    text = os.path.expanduser(os.path.expandvars(text.strip()))
    weight = 1.0
    if "@" in text:
        text, w = text.rsplit("@", 1)
        try:
            weight = float(w)
        except ValueError:
            weight = float("nan")
        if not weight > 0 or not np.isfinite(weight):
            raise ConfigError(f"{where} {raw!r}: the weight after '@' must be a positive number, got {w!r}")
    parts = text.split(":")
    if parts[0] in PATH_KINDS:
        if len(parts) not in (2, 4) or not parts[1]:
            raise ConfigError(f"{where} {raw!r}: expected {parts[0]}:PATH[:A:B][@W], e.g. {parts[0]}:/data/run1:0:500")
        if "$" in parts[1]:
            raise ConfigError(f"{where} {raw!r}: {parts[1]!r} names an environment variable that is not set")
        path = Path(parts[1])
        frames = f"{parts[2]}:{parts[3]}" if len(parts) == 4 else None
        return SourceSpec(root=path, sequence=path.stem if path.suffix else path.name, frames=frames,
                          weight=weight, kind=parts[0])
    if len(parts) not in (2, 4) or not parts[0] or not parts[1]:
        raise ConfigError(f"{where} {raw!r}: expected {SOURCE_SYNTAX}, e.g. $KITTI_ROOT:05:0:500@2")
    if "$" in parts[0]:
        raise ConfigError(f"{where} {raw!r}: {parts[0]!r} names an environment variable that is not set")
    frames = f"{parts[2]}:{parts[3]}" if len(parts) == 4 else None
    return SourceSpec(root=Path(parts[0]), sequence=parts[1], frames=frames, weight=weight)


def read_sources_file(path: Path) -> list[SourceSpec]:
    """The sources listed in a text file, one ``ROOT:SEQ[:A:B][@W]`` per line (``#`` comments)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: sources file not found")
    specs = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if line:
            specs.append(parse_source(line, where=f"{path}:{n}:"))
    if not specs:
        raise ConfigError(f"{path}: lists no source")
    return specs


@dataclass
class TrainingSource:
    """An opened source: its sequence, camera poses and the frames training may use."""

    spec: SourceSpec
    sequence: Sequence
    poses_world_cam2: np.ndarray
    """(N, 4, 4) camera-2-to-world poses of every frame of the sequence."""
    frames: np.ndarray
    """(F,) int64 indices of the frames training may use (range, evaluation-only rule applied)."""
    left_out: dict[str, int] = field(default_factory=dict)
    """Why frames of the range were left out, and how many."""


def open_spec_sequence(spec: SourceSpec) -> Sequence:
    """The sequence a source names, by its kind."""
    from ..data import open_sequence

    if spec.kind == "kitti":
        return open_sequence(spec.root, spec.sequence)
    if spec.kind == "pack":   # a packed sample store (fusionmapping pack): train-depth reads its samples
        from .pack import open_pack

        return open_pack(spec.root)
    if spec.kind == "bag":    # a ROS 1 / ROS 2 bag or MCAP file, topics auto-detected (fusionmapping.data.bag)
        from ..data.bag_index import is_bag_path

        if not is_bag_path(spec.root):
            raise DataError(spec.root, f"source {spec}: not a bag (a ROS 1 .bag, an .mcap or .db3 file, or a ROS 2 "
                                       "bag folder with metadata.yaml)" + ("" if spec.root.exists() else ": not found"))
        return open_sequence(spec.root)
    raise ConfigError(f"source {spec}: {spec.kind} sources are not readable by this version")


def development_frames(spec: SourceSpec, *, files_only: bool = False) -> tuple[Sequence, np.ndarray, dict[str, int]]:
    """Open a source's sequence and choose the frames training (or a study of development frames)
    may use: ``(sequence, (n,) int64 frame indices, why frames of the range were left out -> how
    many)``. Evaluation-only frames refuse an explicit range and are left out of an open one;
    unreadable frames are left out with one warning line each. ``files_only``: judge readability
    from one ``stat`` per file, opening none (:meth:`Sequence.check_frame_files`; training opens its
    sources so, so that a list of 20k frames opens without reading 20k images: a damaged image
    then costs its sample when it is read, :class:`~fusionmapping.train.datasets.DepthDataset`)."""
    from ..data.readable import FrameSkips, readable_frames
    from ..data.selection import parse_frames
    from ..data.splits import evaluation_only

    sequence = open_spec_sequence(spec)
    n = len(sequence)
    try:
        frames = np.asarray(parse_frames(spec.frames, n, option="--source"), dtype=np.int64)
    except ConfigError as e:
        raise ConfigError(f"source {spec}: {e}") from None
    if spec.kind == "pack":   # the frames the packing source's range covered
        frames = sequence.restrict(frames, explicit=spec.frames is not None)
    eval_only, why = evaluation_only(sequence)
    left_out: dict[str, int] = {}
    if eval_only[frames].any():
        hit = frames[eval_only[frames]]
        if spec.frames is not None:
            raise ConfigError(f"source {spec}: frames {hit[0]}-{hit[-1]} of {sequence.name!r} are evaluation only "
                              f"({why}); choose a range of development frames")
        left_out[why] = int(len(hit))
        frames = frames[~eval_only[frames]]
    ok, unreadable = readable_frames(sequence, frames, files_only=files_only)
    if unreadable:
        FrameSkips("train", sequence.name).extend(unreadable)  # one warning line each
        left_out["unreadable"] = len(unreadable)
        frames = np.asarray(ok, dtype=np.int64)
    if len(frames) == 0:
        raise DataError(getattr(sequence, "root", None), f"source {spec}: no frame left to train on")
    return sequence, frames, left_out


def open_source(spec: SourceSpec, poses: Literal["odometry", "gt"]) -> TrainingSource:
    """Open a source's sequence, get its poses, and choose the frames training may use
    (:func:`development_frames`)."""
    from .common import camera_poses

    sequence, frames, left_out = development_frames(spec, files_only=True)
    # a pack stores the poses of its source (kiss-icp's and the ground truth), computed when packing
    poses_world_cam2 = sequence.camera_poses(poses) if spec.kind == "pack" else camera_poses(sequence, poses)
    return TrainingSource(spec=spec, sequence=sequence, poses_world_cam2=poses_world_cam2,
                          frames=frames, left_out=left_out)


def sample_probabilities(weights: list[float], counts: list[int]) -> np.ndarray | None:
    """(sum(counts),) probability of each sample, sample j of source s weighing ``weights[s]``;
    None when every weight is 1 (plain concatenation: the sampler walks permutations instead)."""
    if all(w == 1.0 for w in weights):
        return None
    p = np.concatenate([np.full(c, w, dtype=np.float64) for w, c in zip(weights, counts)])
    return p / p.sum()
