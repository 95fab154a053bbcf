"""Frames that are for evaluation only: training must never see them.

A rule names a sequence (its layout and name, and for KITTI raw its date folder) and the frame
files it covers (by their numeric file stem, so a rule holds however the folder is cut). The
rules are those of the real KITTI frames this project is evaluated on (the ``kitti-real`` set's
README): the raw drive's frames 50-77, every frame of drive 0001 (the five with KITTI's annotated
depth) and every KITTI object-benchmark frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .types import Sequence


@dataclass(frozen=True)
class EvaluationOnly:
    """Frames ``first``..``last`` (file stems, inclusive) of the sequences this rule matches."""

    layout: str
    """``kitti_raw``, ``kitti_odometry``, ``kitti_object`` (a sequence's ``layout``)."""
    name: str | None
    """The sequence's name (KITTI raw: the drive folder); None matches every sequence of the layout."""
    first: int = 0
    last: int | None = None
    """Last frame stem covered (None: every frame from ``first`` on)."""
    why: str = ""

    def matches(self, sequence: Sequence) -> bool:
        return getattr(sequence, "layout", None) == self.layout and self.name in (None, sequence.name)


EVALUATION_ONLY: tuple[EvaluationOnly, ...] = (
    EvaluationOnly("kitti_raw", "2011_09_26_drive_unknown_sync", 50, 77,
                   "the kitti-real raw drive's frames 50-77 are evaluation only"),
    EvaluationOnly("kitti_raw", "2011_09_26_drive_0001_sync", 0, None,
                   "drive 0001 (the frames with KITTI's annotated depth) is evaluation only"),
    EvaluationOnly("kitti_object", None, 0, None, "KITTI object-benchmark frames are evaluation only"),
)


def frame_stems(sequence: Sequence) -> np.ndarray:
    """(N,) int64 frame number of each frame (:attr:`Sequence.frame_ids`: its numeric file stem,
    its index where the names are not numbers)."""
    ids = getattr(sequence, "frame_ids", None)
    if ids is None or len(ids) != len(sequence):
        return np.arange(len(sequence))
    return np.asarray(ids, dtype=np.int64)


def evaluation_only(sequence: Sequence) -> tuple[np.ndarray, str]:
    """``(flags, why)``: (N,) bool, True for the frames of ``sequence`` no training may use, and
    the reason of the first rule that matched ("" when none did)."""
    stems = frame_stems(sequence)
    flags = np.zeros(len(stems), dtype=bool)
    why = ""
    for rule in EVALUATION_ONLY:
        if rule.matches(sequence):
            hit = (stems >= rule.first) & (stems <= (rule.last if rule.last is not None else np.iinfo(np.int64).max))
            if hit.any() and not why:
                why = rule.why
            flags |= hit
    return flags, why
