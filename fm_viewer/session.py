"""A session folder: the rerun recording and its ``run.json``, ``metrics.json`` and bookmarks.

``<sessions-dir>/<YYYYmmdd-HHMMSS>_<name>/`` holds

* ``session.rrd``  the rerun recording (layout: :mod:`fm_viewer.rr_log`), flushed after every
  frame, so a recording killed mid-way still opens up to the last flushed frame;
* ``run.json``     what produced it: resolved config, sequence, checkpoints, git commit,
  versions of fusionmapping, torch, rerun-sdk, viser; status ``recording`` / ``complete`` /
  ``interrupted`` / ``failed``; size in MB and MB per frame;
* ``metrics.json`` per-frame metrics, notes and timings plus a summary (mean / median / min /
  max per metric), rewritten atomically after every frame;
* ``bookmarks.json`` the bookmarks (frame, note) when there are any (the viewer's Record control);

and, once it is complete, ``<sessions-dir>/latest`` points at it (a relative symlink replaced
atomically): a recording killed mid-way keeps ``run.json`` at ``recording`` and ``latest`` on the
previous complete session. :func:`record_session` writes one from pipeline results; the
``fm-viewer record`` command (:mod:`fm_viewer.record`) and the viewer's Record control call it.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import importlib.metadata
import logging
import math
import os
import platform
import re
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Literal

import numpy as np

import fusionmapping as fm

from . import rr_log

if TYPE_CHECKING:
    from fusionmapping import FrameSkips, FusionResult

logger = logging.getLogger(__name__)

RRD_NAME = "session.rrd"
RUN_NAME = "run.json"
METRICS_NAME = "metrics.json"
BOOKMARKS_NAME = "bookmarks.json"
LATEST_NAME = "latest"

_METRIC_KEYS = (
    "abs_rel", "sq_rel", "rmse", "rmse_log", "delta1", "delta2", "delta3",
    "emd_hat", "emd_tilde", "efs_hat", "efs_tilde", "num_long_tail", "num_misaligned",
)


# -- session folders ---------------------------------------------------------------------
def _safe_name(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._+-]+", "-", name).strip("-.")
    return s or "session"


def new_session_dir(sessions_dir: str | Path, name: str, *, now: _dt.datetime | None = None) -> Path:
    """Create and return ``sessions_dir/<YYYYmmdd-HHMMSS>_<name>`` (``-2``, ``-3``... if taken)."""
    sessions_dir = Path(sessions_dir)
    fm.check_output_dir(sessions_dir, what="sessions folder")
    stamp = (now or _dt.datetime.now()).strftime("%Y%m%d-%H%M%S")
    base = f"{stamp}_{_safe_name(name)}"
    for k in range(1, 1000):
        path = sessions_dir / (base if k == 1 else f"{base}-{k}")
        try:
            path.mkdir(parents=True)
            return path
        except FileExistsError:
            continue
        except OSError as e:
            raise fm.OutputError(path, f"cannot create the session folder: {e.strerror or e}") from None
    raise fm.DataError(sessions_dir, f"cannot create a new session folder named {base!r}")


def update_latest(session_dir: str | Path) -> Path:
    """Point ``<parent>/latest`` at ``session_dir`` (relative symlink, atomic replace)."""
    session_dir = Path(session_dir)
    link = session_dir.parent / LATEST_NAME
    if link.exists() and not link.is_symlink():
        raise fm.DataError(link, "exists and is not a symlink; not replacing it with the 'latest' link")
    tmp = session_dir.parent / f".{LATEST_NAME}.{os.getpid()}.tmp"
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    os.symlink(session_dir.name, tmp)
    os.replace(tmp, link)
    return link


# -- provenance ----------------------------------------------------------------------------
def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def versions() -> dict[str, str | None]:
    """Installed versions of the packages a recording depends on (without importing them)."""
    out = {
        "fusionmapping": _version("fusionmapping-studio"),
        "torch": _version("torch"),
        "rerun-sdk": _version("rerun-sdk"),
        "viser": _version("viser"),
        "numpy": _version("numpy"),
    }
    out["python"] = platform.python_version()
    return out


def git_info(path: str | Path | None = None) -> dict[str, Any]:
    """``{"commit": sha | None, "dirty": bool | None}`` of the checkout holding ``path``."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    info: dict[str, Any] = {"commit": None, "dirty": None}
    try:
        sha = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5)
        if sha.returncode == 0:
            info["commit"] = sha.stdout.strip()
            st = subprocess.run(["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=5)
            info["dirty"] = bool(st.stdout.strip()) if st.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    return info


# -- metrics -------------------------------------------------------------------------------
def frame_record(result: "FusionResult") -> dict[str, Any]:
    """The metrics.json row of one FusionResult."""
    f = result.frame
    row: dict[str, Any] = {"index": int(f.index), "name": f.name, "timestamp_s": float(f.timestamp_s),
                           "variant": result.variant}
    row.update({k: (None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v)
                for k, v in result.metrics.as_dict().items()})
    row["num_points_hat"] = int(len(result.pl_hat_velo))
    row["mask_coverage"] = float(result.mask.coverage)
    row["laser_hits"] = int(result.laser.num_hits)
    row["has_local_map"] = result.local_map is not None
    row["notes"] = [str(n) for n in result.notes]
    row["timings_ms"] = {str(k): float(v) for k, v in result.timings_ms.items()}
    return row


def summarize(rows: list[dict[str, Any]]) -> dict[str, dict[str, float | int]]:
    """Mean / median / min / max / count per metric over the frames that have it."""
    out: dict[str, dict[str, float | int]] = {}
    keys = list(_METRIC_KEYS) + sorted({f"timing_ms/{k}" for r in rows for k in r.get("timings_ms", {})})
    for key in keys:
        if key.startswith("timing_ms/"):
            vals = [r["timings_ms"][key[10:]] for r in rows if key[10:] in r.get("timings_ms", {})]
        else:
            vals = [r.get(key) for r in rows]
        vals = [float(v) for v in vals if v is not None and math.isfinite(float(v))]
        if not vals:
            continue
        a = np.asarray(vals)
        out[key] = {"mean": float(a.mean()), "median": float(np.median(a)), "min": float(a.min()),
                    "max": float(a.max()), "count": int(len(a))}
    return out


# -- the recorder --------------------------------------------------------------------------
@dataclass
class SessionSummary:
    """What :func:`record_session` wrote."""

    session_dir: Path
    rrd_path: Path
    num_frames: int
    rrd_bytes: int
    status: Literal["complete", "interrupted", "failed", "empty"]
    """``interrupted`` also when the run ended holding fewer frames than were asked for."""
    seconds: float
    frame_indices: list[int] = field(default_factory=list)

    @property
    def mb_per_frame(self) -> float:
        return self.rrd_bytes / 1e6 / max(self.num_frames, 1)


@dataclass
class PriorRecording:
    """What a cut-off session already holds, for :func:`record_session` to carry over on resume."""

    rrd_path: Path
    """The session's old ``session.rrd`` (possibly without rerun's footer)."""
    rows: list[dict[str, Any]]
    """Its ``metrics.json`` rows: the frames known to be completely in the file."""

    @property
    def indices(self) -> list[int]:
        return [int(r["index"]) for r in self.rows]


def prior_chunks(prior: PriorRecording):
    """The old recording's chunks, static ones and those rows whose ``frame`` is one of
    ``prior.rows`` (a frame half-logged when the process died is dropped, and logged again)."""
    import warnings

    import pyarrow.compute as pc
    from rerun.chunk import Chunk, RrdReader

    keep = set(prior.indices)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # "no footer": that is why we are here
        reader = RrdReader(str(prior.rrd_path))
    for ch in reader.stream():
        if ch.is_static:
            yield ch
            continue
        rb = ch.to_record_batch()
        if rr_log.FRAME_TIMELINE not in rb.schema.names:
            continue
        mask = pc.is_in(rb.column(rr_log.FRAME_TIMELINE), value_set=_int_array(keep))
        n = pc.sum(mask).as_py() or 0
        if n == len(rb):
            yield ch
        elif n:
            yield Chunk.from_record_batch(rb.filter(mask))


def _int_array(values: Iterable[int]):
    import pyarrow as pa

    return pa.array(sorted(values), type=pa.int64())


def record_session(
    results: Iterable["FusionResult"],
    out_dir: str | Path,
    *,
    run_info: dict[str, Any] | None = None,
    bookmarks: Iterable[tuple[int, str]] | dict[int, str] = (),
    poses_world_velo: np.ndarray | None = None,
    options: rr_log.LogOptions = rr_log.LogOptions(),
    total: int | None = None,
    progress: bool = False,
    link_latest: bool = True,
    recording_name: str | None = None,
    skips: "FrameSkips | None" = None,
    requested: list[int] | None = None,
    prior: PriorRecording | None = None,
) -> SessionSummary:
    """Write the FusionResults of ``results`` (any iterable, consumed lazily) into ``out_dir``.

    Args:
        results: FusionResults in the order to record them (e.g. a generator over the pipeline).
        out_dir: the session folder (made if missing; see :func:`new_session_dir`). Existing
            files of a previous recording there are replaced.
        run_info: provenance stored in ``run.json`` (config, sequence, checkpoints, command);
            versions and the git commit are added here.
        bookmarks: ``{frame: note}`` or ``(frame, note)`` pairs; stored in run.json and logged
            as TextLog on the ``bookmarks`` entity.
        poses_world_velo: (N, 4, 4) poses indexed by frame index, used instead of each frame's
            own ``T_world_velo`` (e.g. odometry poses on sequences without ground truth).
        options: what to log and how densely.
        total: number of frames expected (for the progress bar).
        progress: show a tqdm progress bar on stderr.
        link_latest: point ``<parent>/latest`` at this session when it completes.
        recording_name: human-readable name shown by the rerun viewer.
        skips: a :class:`fusionmapping.data.FrameSkips` the producer of ``results`` records
            unreadable frames in; stored in run.json and metrics.json (``skipped_frames``).
        requested: the frame indices asked for; a run that ends holding fewer of them than that
            (all but the skipped ones) is ``interrupted``, not ``complete``.
        prior: resume a cut-off session: its frames are carried over into a new file (written
            beside the old one, which is replaced only once the new one is closed).

    The rerun file is flushed after every frame and ``metrics.json`` rewritten atomically, so
    a process killed mid-way leaves a session that opens up to the last finished frame;
    ``run.json`` then says ``recording`` and ``latest`` still points at the previous complete
    session. An exception from ``results`` stops the recording (status ``failed``) and is
    re-raised after the files are closed; KeyboardInterrupt ends it as ``interrupted``.
    """
    import rerun as rr
    from tqdm.auto import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rrd_path = out_dir / RRD_NAME
    sink_path = rrd_path if prior is None else out_dir / f".{RRD_NAME}.resume.tmp"
    marks = sorted(dict(bookmarks).items())
    run: dict[str, Any] = dict(run_info or {})
    run.setdefault("created", _dt.datetime.now().astimezone().isoformat(timespec="seconds"))
    run["versions"] = versions()
    run["git"] = git_info()
    run["bookmarks"] = [{"frame": int(i), "note": str(n)} for i, n in marks]
    run["log_options"] = asdict(options)
    run["rerun"] = {"file": RRD_NAME, "application_id": rr_log.APPLICATION_ID,
                    "recording_id": out_dir.name, "timelines": [rr_log.FRAME_TIMELINE, rr_log.TIME_TIMELINE]}
    run["status"] = "recording"
    fm.atomic_write_json(out_dir / RUN_NAME, run)
    if marks:
        fm.atomic_write_json(out_dir / BOOKMARKS_NAME, {"bookmarks": run["bookmarks"]})

    rec = rr.RecordingStream(rr_log.APPLICATION_ID, recording_id=out_dir.name)
    rec.set_sinks(rr.FileSink(str(sink_path)), default_blueprint=rr_log.default_blueprint())
    rec.send_recording_name(recording_name or out_dir.name)
    logger_ = rr_log.FrameLogger(rec, options)
    rows: list[dict[str, Any]] = []
    if prior is not None:
        rows = list(prior.rows)
        rec.send_chunks(prior_chunks(prior))
        if poses_world_velo is not None:   # the trajectory strip continues the recorded one
            logger_.trajectory_world = [np.asarray(poses_world_velo[i][:3, 3], dtype=np.float64).copy()
                                        for i in prior.indices if 0 <= i < len(poses_world_velo)]
    layer_points: dict[str, int] = {}
    status: str = "empty"
    error: BaseException | None = None
    t0 = time.perf_counter()
    bar = tqdm(total=total, desc=f"recording {out_dir.name}", unit="frame", disable=not progress,
               file=sys.stderr, dynamic_ncols=True)
    try:
        for result in results:
            idx = int(result.frame.index)
            pose = None
            if poses_world_velo is not None and 0 <= idx < len(poses_world_velo):
                pose = poses_world_velo[idx]
            counts = logger_.log(result, T_world_velo=pose)
            for k, v in counts.items():
                layer_points[k] = layer_points.get(k, 0) + v
            rec.flush()
            rows.append(frame_record(result))
            if prior is None:          # on resume the old metrics.json must keep matching the old file
                _write_metrics(out_dir, rows, skips)
            bar.update(1)
            bar.set_postfix_str(f"{sink_path.stat().st_size / 1e6 / len(rows):.2f} MB/frame")
        status = _final_status(rows, requested, skips)
    except KeyboardInterrupt as e:
        status, error = "interrupted", e
    except BaseException as e:  # noqa: BLE001 - recorded in run.json, then re-raised
        status, error = "failed", e
    finally:
        bar.close()
        with contextlib.suppress(Exception):
            rr_log.log_bookmarks(rec, marks)
        rec.flush()
        rec.disconnect()  # closes the file sink and writes rerun's footer

    if prior is not None:
        os.replace(sink_path, rrd_path)   # the new file is closed: it replaces the cut-off one
    seconds = time.perf_counter() - t0
    size = rrd_path.stat().st_size if rrd_path.exists() else 0
    n = len(rows)
    _write_metrics(out_dir, rows, skips)
    run.update({
        "status": status,
        "num_frames": n,
        "frame_indices": [r["index"] for r in rows],
        "seconds": round(seconds, 3),
        "rrd_bytes": size,
        "rrd_mb": round(size / 1e6, 3),
        "mb_per_frame": round(size / 1e6 / n, 3) if n else None,
        "mean_points_per_frame": {k: round(v / n, 1) for k, v in layer_points.items()} if n else {},
        "num_skipped": skips.count if skips is not None else 0,
        "skipped_frames": skips.as_json() if skips is not None else [],
    })
    if error is not None:
        run["error"] = f"{type(error).__name__}: {error}"
    else:
        run.pop("error", None)
    fm.atomic_write_json(out_dir / RUN_NAME, run)
    if link_latest and status == "complete":
        update_latest(out_dir)
    summary = SessionSummary(session_dir=out_dir, rrd_path=rrd_path, num_frames=n, rrd_bytes=size,
                             status=status, seconds=seconds, frame_indices=[r["index"] for r in rows])
    if error is not None:
        raise error
    return summary


def _final_status(rows: list[dict[str, Any]], requested: list[int] | None, skips: "FrameSkips | None") -> str:
    """``complete`` when every requested frame that was not skipped as unreadable is recorded,
    ``interrupted`` when some are missing, ``empty`` when nothing was recorded."""
    if not rows:
        return "empty"
    if requested is None:
        return "complete"
    have = {int(r["index"]) for r in rows} | set(skips.indices if skips is not None else ())
    return "complete" if set(requested) <= have else "interrupted"


def _write_metrics(out_dir: Path, rows: list[dict[str, Any]], skips: "FrameSkips | None" = None) -> None:
    fm.atomic_write_json(out_dir / METRICS_NAME, {
        "frames": rows, "num_frames": len(rows), "summary": summarize(rows),
        "skipped_frames": skips.as_json() if skips is not None else []})
