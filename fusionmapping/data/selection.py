"""What a command runs on: one sequence (data root + id) and, where asked for, some of its frames.

Every command nests :class:`SequenceArgs` (or :class:`SequenceFramesArgs`) in its config, with
``tyro.conf.OmitArgPrefixes`` so the flags stay ``--data-root``, ``--sequence`` and ``--frames``,
and resolves it with :func:`resolve_sequence` / :func:`open_selected`:

* neither flag: the bundled synthetic sequence (generated once into the cache);
* ``--sequence ID`` alone: under ``$KITTI_ROOT``;
* ``--data-root ROOT`` alone: the one sequence under ROOT (an error lists them when there are several);
* both: that sequence.

Frames (:func:`parse_frames`) are written ``A:B`` (end exclusive; A or B may be left out, negative
values count from the end), ``A:B:S`` (every S-th) or single indices, and any of these separated by
commas (``12,40``, ``0:10,50:60``). Errors use :mod:`fusionmapping.errors`' frame-range wording.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import ConfigError, DataError, bad_frame_spec, frame_out_of_range, no_frame_selected

if TYPE_CHECKING:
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
    check_data_root(root, args.sequence, hint)
    if args.sequence is not None:
        return root, args.sequence
    ids = available_sequences(root)
    if len(ids) != 1:
        raise ConfigError(f"--sequence is needed for {root} (sequences: {', '.join(ids) or 'none found'}){tail}")
    return root, ids[0]


def open_selected(args: SequenceArgs, *, hint: str = "") -> "Sequence":
    """The sequence ``args`` name, opened (:func:`resolve_sequence`, then ``open_sequence``)."""
    from .detect import open_sequence

    return open_sequence(*resolve_sequence(args, hint=hint))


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
