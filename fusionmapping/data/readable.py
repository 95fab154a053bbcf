"""Which frames of a sequence can be read, and the one rule for skipping those that cannot.

A truncated scan or a garbage image costs its own frame only. Readers report the problem when
the frame is read (a :class:`~fusionmapping.errors.DataError` naming the file); commands that
sweep a sequence (``eval``, ``figures``, ``odometry``, ``fm-viewer record``, training) skip such a
frame with one warning line and count it in their output, through :class:`FrameSkips`. A run
left with no readable frame at all is refused (:meth:`FrameSkips.require_some`).

>>> ok, skipped = readable_frames(seq)              # cheap: stat + image headers, no decoding
>>> ok, skipped = readable_frames(seq, decode=True)  # reads every frame (catches damaged pixels)
>>> ok, skipped = readable_frames(seq, files_only=True)  # a stat per file: a training source opening

Training opens its sources with ``files_only`` (a list of 20k frames must not read 20k images to
open); an image found damaged when a sample reads it costs that sample, with one warning line
(:class:`~fusionmapping.train.datasets.DepthDataset`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from ..errors import DataError
from .types import Sequence

log = logging.getLogger(__name__)


def frame_problem(sequence: Sequence, index: int, *, decode: bool = False, files_only: bool = False) -> str | None:
    """One line saying why frame ``index`` cannot be read (the DataError's message, which names
    the file), or None when it can.

    ``decode=False`` checks without decoding (:meth:`Sequence.check_frame`: scan size, image
    signature / header / IEND chunk / size); ``decode=True`` reads the whole frame;
    ``files_only=True`` opens no file (:meth:`Sequence.check_frame_files`: a ``stat`` per file).
    """
    try:
        if decode:
            sequence.load_frame(index)
        elif files_only:
            sequence.check_frame_files(index)
        else:
            sequence.check_frame(index)
    except DataError as e:
        return str(e)
    return None


def readable_frames(sequence: Sequence, indices: Iterable[int] | None = None, *,
                    decode: bool = False, files_only: bool = False) -> tuple[list[int], list[tuple[int, str]]]:
    """Split ``indices`` (default: every frame) into the readable ones and the skipped ones
    (judged as :func:`frame_problem` does for ``decode`` / ``files_only``).

    Returns ``(ok, skipped)``: ``ok`` the readable frame indices in the given order; ``skipped``
    ``(index, reason)`` pairs, the reason one line naming the file and what is wrong with it.
    Nothing is logged; a caller that skips frames reports them (:class:`FrameSkips` does).
    """
    ok: list[int] = []
    skipped: list[tuple[int, str]] = []
    for i in (range(len(sequence)) if indices is None else indices):
        problem = frame_problem(sequence, int(i), decode=decode, files_only=files_only)
        if problem is None:
            ok.append(int(i))
        else:
            skipped.append((int(i), problem))
    return ok, skipped


@dataclass
class FrameSkips:
    """The frames a command skipped because they could not be read, and its one warning line each.

    ``command`` prefixes the warnings (``eval: skipping frame 4 of 2011_..._sync: <reason>``).
    """

    command: str
    sequence: str = ""
    skipped: list[tuple[int, str]] = field(default_factory=list)

    def add(self, index: int, reason: str | BaseException) -> None:
        """Record frame ``index`` as skipped and log one warning line."""
        text = str(reason).strip().splitlines()[0] if str(reason).strip() else type(reason).__name__
        if any(i == index for i, _ in self.skipped):
            return
        self.skipped.append((int(index), text))
        of = f" of {self.sequence}" if self.sequence else ""
        log.warning("%s: skipping frame %d%s: %s", self.command, index, of, text)

    def extend(self, pairs: Iterable[tuple[int, str]]) -> None:
        for i, reason in pairs:
            self.add(i, reason)

    @property
    def count(self) -> int:
        return len(self.skipped)

    @property
    def indices(self) -> list[int]:
        return [i for i, _ in self.skipped]

    def as_json(self) -> list[dict]:
        """``[{"index": i, "reason": "..."}]``, what commands put in their JSON output."""
        return [{"index": i, "reason": r} for i, r in self.skipped]

    def summary(self) -> str:
        """``"skipped 2 unreadable frame(s): 4, 9"`` (empty when nothing was skipped)."""
        if not self.skipped:
            return ""
        shown = ", ".join(str(i) for i in self.indices[:20]) + (", ..." if self.count > 20 else "")
        return f"skipped {self.count} unreadable frame(s): {shown}"

    def require_some(self, done: int, where: str | Path | None) -> None:
        """Refuse a run that read no frame at all (every frame it was given was skipped)."""
        if done == 0 and self.skipped:
            first = self.skipped[0][1]
            raise DataError(where, f"no readable frame among the {self.count} frame(s) asked for "
                                   f"(first: frame {self.skipped[0][0]}: {first})")
