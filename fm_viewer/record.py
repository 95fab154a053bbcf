"""Session recording: run the pipeline over frames and write a replayable session folder.

``fm-viewer record --sequence ID [--data-root ROOT] [--frames A:B] [--every N] [--variant V]``
writes ``<sessions-dir>/<YYYYmmdd-HHMMSS>_<name>/`` with

* ``session.rrd``  the rerun recording (layout: :mod:`fm_viewer.rr_log`), flushed after every
  frame, so a recording killed mid-way still opens up to the last flushed frame;
* ``run.json``     what produced it: resolved config, sequence, checkpoints, git commit,
  versions of fusionmapping, torch, rerun-sdk, viser; status ``recording`` / ``complete`` /
  ``interrupted`` / ``failed``; size in MB and MB per frame;
* ``metrics.json`` per-frame metrics, notes and timings plus a summary (mean / median / min /
  max per metric), rewritten atomically after every frame;
* ``bookmarks.json`` the bookmarks (frame, note) when there are any (the viewer's Record control);

and, once it is complete, points ``<sessions-dir>/latest`` at it (a relative symlink replaced
atomically): a recording killed mid-way keeps ``run.json`` at ``recording`` and ``latest`` on the
previous complete session. ``fm-viewer record --resume SESSION`` records the frames such a session
lacks and closes it (see :func:`resume`). Unreadable frames are skipped with a warning and listed
in ``run.json`` / ``metrics.json`` (``skipped_frames``). The sessions folder is checked (writable,
room for about 3 MB per frame) before anything is computed.

The viewer's Record control calls :func:`record_session` with the results it already has.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import importlib.metadata
import json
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
from typing import Any, Iterable, Literal

import numpy as np

import fusionmapping as fm

from . import rr_log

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
def frame_record(result: Any) -> dict[str, Any]:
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
    results: Iterable[Any],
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
    skips: Any = None,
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


def _final_status(rows: list[dict[str, Any]], requested: list[int] | None, skips: Any) -> str:
    """``complete`` when every requested frame that was not skipped as unreadable is recorded,
    ``interrupted`` when some are missing, ``empty`` when nothing was recorded."""
    if not rows:
        return "empty"
    if requested is None:
        return "complete"
    have = {int(r["index"]) for r in rows} | set(skips.indices if skips is not None else ())
    return "complete" if set(requested) <= have else "interrupted"


def _write_metrics(out_dir: Path, rows: list[dict[str, Any]], skips: Any = None) -> None:
    fm.atomic_write_json(out_dir / METRICS_NAME, {
        "frames": rows, "num_frames": len(rows), "summary": summarize(rows),
        "skipped_frames": skips.as_json() if skips is not None else []})


# -- command line --------------------------------------------------------------------------
VARIANTS = ("none", "ef1", "ef2", "ef3", "laser-only")


@dataclass
class RecordConfig(fm.SequenceFramesArgs):
    """Run the pipeline over frames of a sequence and record a rerun session.

    Example: fm-viewer record --sequence 05 --data-root ~/kitti --frames 0:200 --every 5
    """

    frames: str | None = ":"
    """Frames: A:B (end exclusive; A or B may be left out), A:B:S (every S-th) or single indices,
    separated by commas, e.g. 0:200, 0:200:5 or 12,40."""
    every: int = 1
    """Record every N-th frame of the range."""
    variant: str | None = None
    """Fusion variant of F_est: none, ef1, ef2, ef3 or laser-only (no network). Default: ef2 when
    its checkpoint is there (shipped weights or --checkpoints-dir), else laser-only."""
    refine: bool | None = None
    """Run F_refine: default when a refine checkpoint for the variant exists."""
    depth_checkpoint: Path | None = None
    """Depth checkpoint (default: depth_<variant>.pt in --checkpoints-dir or the shipped weights)."""
    refine_checkpoint: Path | None = None
    """F_refine checkpoint (default: refine_<variant>.pt next to the depth checkpoint)."""
    checkpoints_dir: Path | None = None
    """Folder with depth_<variant>.pt / refine_<variant>.pt (default: the shipped weights)."""
    laser_source: Literal["extracted", "native"] = "extracted"
    """2D laser: sliced out of the Velodyne scan, or the synthetic planar scanner's own scan."""
    pose_source: Literal["odometry", "ground-truth"] = "odometry"
    """Poses for Map_t and the trajectory: kiss-icp LiDAR odometry or the sequence's ground truth."""
    stride: int = fm.PSEUDO_LIDAR_STRIDE
    """Back-project every stride-th pixel into pseudo-LiDAR (default: the pipeline's, the
    stride F_refine is trained at)."""
    compute_emd: bool = True
    """Compute EMD per frame (the slowest metric)."""
    sessions_dir: Path = Path("sessions")
    """Where session folders and the `latest` link go."""
    name: str | None = None
    """Session name (default: <sequence>_<variant>[+refine])."""
    jpeg_quality: int = 85
    """JPEG quality of the logged camera image."""
    pl_max_points: int = 60_000
    """hat / tilde PL_t points logged per frame (uniform decimation beyond)."""
    map_max_points: int = 40_000
    """Map_t points logged per frame (voxel + uniform decimation beyond)."""
    lidar_max_points: int = 20_000
    """Velodyne points logged per frame (0: none)."""
    progress: bool = True
    """Show a progress bar."""
    resume: Path | None = None
    """A session folder left by a killed or failed recording: record the frames it lacks (the
    session's own run.json says what to run; the other options are ignored) and close it, so
    it replays in full and ``latest`` points at it."""


def parse_range(spec: str | None, n: int, every: int = 1) -> list[int]:
    """Frame indices of an ``n``-frame sequence that ``--frames spec --every every`` select:
    ``fusionmapping.parse_frames``, then every ``every``-th of them."""
    if every < 1:
        raise fm.ConfigError(f"--every must be >= 1, got {every}")
    return fm.parse_frames(spec, n)[::every]


def _file_info(path: Path | None) -> dict[str, Any] | None:
    if path is None:
        return None
    import hashlib

    p = Path(path)
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"path": str(p.resolve()), "bytes": p.stat().st_size, "sha256": h.hexdigest()}


def default_variant(cfg: RecordConfig) -> str | None:
    """ef2 when its depth checkpoint can be found, else the network-free laser-only; None when
    --depth-checkpoint is given (its own variant is used)."""
    if cfg.depth_checkpoint is not None:
        return None
    return "ef2" if fm.checkpoint_path("depth", "ef2", cfg.checkpoints_dir).is_file() else "laser-only"


def build_pipeline(cfg: RecordConfig):
    """(Pipeline, depth checkpoint or None, refine checkpoint or None) for a record config.

    Checkpoints: ``--depth-checkpoint`` / ``--refine-checkpoint`` if given, else
    ``depth_<variant>.pt`` / ``refine_<variant>.pt`` in ``--checkpoints-dir`` (default: the shipped
    weights; next to ``--depth-checkpoint`` for the refine one). F_refine runs when its
    checkpoint exists unless ``--no-refine``; ``--refine`` makes a missing one an error.
    """
    variant = cfg.variant if cfg.variant is not None else default_variant(cfg)
    if cfg.variant is None and variant == "laser-only":
        print("note: no ef2 depth checkpoint found; recording the laser-only variant", file=sys.stderr)
    if variant is not None and variant not in VARIANTS:
        raise fm.ConfigError(f"unknown --variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    depth: Path | None = None
    if variant != "laser-only":
        depth = Path(cfg.depth_checkpoint) if cfg.depth_checkpoint else fm.checkpoint_path("depth", variant, cfg.checkpoints_dir)
        if not depth.is_file():
            raise fm.ConfigError(f"{depth}: no depth checkpoint for variant {variant or '?'!r} "
                                   "(pass --depth-checkpoint / --checkpoints-dir, or --variant laser-only)")
    pcfg = fm.PipelineConfig(laser_source=cfg.laser_source, pose_source=cfg.pose_source, stride=cfg.stride,
                               compute_emd=cfg.compute_emd,
                               expected_variant=None if variant in (None, "laser-only") else variant)
    refine: Path | None = Path(cfg.refine_checkpoint) if cfg.refine_checkpoint else None
    if refine is None and cfg.refine is not False and variant is not None:
        refine = fm.checkpoint_path("refine", variant, depth.parent if cfg.depth_checkpoint else cfg.checkpoints_dir)
        if not refine.is_file():
            if cfg.refine:
                raise fm.ConfigError(f"{refine}: no F_refine checkpoint for variant {variant!r} "
                                       "(pass --refine-checkpoint, or --no-refine)")
            refine = None
    if cfg.refine is False:
        refine = None
    pipe = fm.Pipeline.from_checkpoints(depth_ckpt=depth, refine_ckpt=refine, config=pcfg)
    return pipe, depth, refine


def _jsonable_config(obj: Any) -> Any:
    import dataclasses

    if dataclasses.is_dataclass(obj):
        return {f.name: _jsonable_config(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [_jsonable_config(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): _jsonable_config(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (np.generic,)):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return repr(obj)


BYTES_PER_FRAME_ESTIMATE = 3_000_000
"""Room asked for per recorded frame before a recording starts (KITTI-sized frames with the
default point caps take 1-2.5 MB in session.rrd)."""


def _results(pipe: Any, seq: Any, indices: list[int], skips: Any) -> Iterable[Any]:
    """The pipeline's results over ``indices``; an unreadable frame is skipped (one warning
    line, counted in ``skips``) and the recording goes on."""
    for i in indices:
        try:
            frame = seq[i]
        except fm.DataError as e:
            skips.add(i, e)
            continue
        yield pipe.process(seq, i, frame=frame)


def _readable(seq: Any, indices: list[int], skips: Any) -> list[int]:
    """``indices`` without the frames a cheap check (no decoding) finds unreadable; none left
    is an error, raised before a session folder is made."""
    ok, bad = fm.readable_frames(seq, indices)
    skips.extend(bad)
    skips.require_some(len(ok), getattr(seq, "data_dir", seq.root))
    return ok


def main(argv: list[str] | None = None, prog: str = "fm-viewer record") -> int:
    import tyro

    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = tyro.cli(RecordConfig, args=argv, prog=prog)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s", stream=sys.stderr)
    if cfg.resume is not None:
        return resume(cfg.resume, progress=cfg.progress)
    seq = fm.open_selected(cfg)
    indices = parse_range(cfg.frames, len(seq), cfg.every)
    fm.check_output_dir(cfg.sessions_dir, need_bytes=len(indices) * BYTES_PER_FRAME_ESTIMATE,
                          what="sessions folder")
    skips = fm.FrameSkips("record", seq.name)
    todo = _readable(seq, indices, skips)
    pipe, depth_ckpt, refine_ckpt = build_pipeline(cfg)
    variant = pipe.variant + ("+refine" if refine_ckpt is not None else "")
    name = cfg.name or f"{seq.name}_{variant}"
    poses, pose_source, pose_note = pipe.poses_world_velo(seq)
    if pose_note:
        print(f"note: {pose_note}", file=sys.stderr)
    session = new_session_dir(cfg.sessions_dir, name)
    run_info = {
        "command": ["fm-viewer", "record", *argv],
        "config": _jsonable_config(cfg),
        "sequence": {"name": seq.name, "root": str(seq.root), "layout": seq.layout, "num_frames": len(seq),
                     "synthetic": bool(seq.is_synthetic)},
        "frames_requested": indices,
        "pipeline": {"variant": variant, "config": _jsonable_config(pipe.config),
                     "depth_checkpoint": _file_info(depth_ckpt), "refine_checkpoint": _file_info(refine_ckpt),
                     "pose_source": pose_source},
    }
    print(f"recording {len(todo)} frame(s) of {seq.name} [{variant}] into {session}", file=sys.stderr)
    summary = record_session(_results(pipe, seq, todo, skips), session, run_info=run_info, poses_world_velo=poses,
                             options=_log_options(cfg), total=len(todo), progress=cfg.progress, recording_name=name,
                             skips=skips, requested=indices)
    _report(summary, skips)
    return 0


def _log_options(cfg: RecordConfig) -> rr_log.LogOptions:
    return rr_log.LogOptions(jpeg_quality=cfg.jpeg_quality, pl_max_points=cfg.pl_max_points,
                             map_max_points=cfg.map_max_points, lidar_max_points=cfg.lidar_max_points)


def _report(summary: SessionSummary, skips: Any) -> None:
    print(f"wrote {summary.rrd_path} ({summary.num_frames} frames, {summary.rrd_bytes / 1e6:.1f} MB, "
          f"{summary.mb_per_frame:.2f} MB/frame, {summary.seconds:.1f} s)"
          + (f"; {skips.summary()}" if skips.count else ""), file=sys.stderr)
    print(summary.session_dir)


# -- resuming a cut-off recording ----------------------------------------------------------------
def read_run(session_dir: Path) -> dict[str, Any]:
    """``run.json`` of a session folder, or a DataError saying why it is not one."""
    path = Path(session_dir) / RUN_NAME
    try:
        run = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise fm.DataError(session_dir, f"is not a session folder: it has no {RUN_NAME}") from None
    except (OSError, ValueError) as e:
        raise fm.DataError(path, f"cannot be read as JSON ({e})") from None
    if not isinstance(run, dict):
        raise fm.DataError(path, "is not a JSON object")
    return run


def recorded_rows(session_dir: Path) -> list[dict[str, Any]]:
    """The ``metrics.json`` rows of a session: the frames completely in its file (written after
    each frame's flush). A missing or unreadable metrics.json counts as none."""
    try:
        rows = json.loads((Path(session_dir) / METRICS_NAME).read_text(encoding="utf-8")).get("frames", [])
    except (OSError, ValueError, AttributeError):
        return []
    return [r for r in rows if isinstance(r, dict) and isinstance(r.get("index"), int)]


def config_from_run(run: dict[str, Any]) -> RecordConfig:
    """The RecordConfig a CLI recording stored in run.json (paths back to Path)."""
    import dataclasses

    saved = run["config"]
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(RecordConfig):
        if f.name not in saved:
            continue
        v = saved[f.name]
        kwargs[f.name] = Path(v) if v is not None and "Path" in str(f.type) else v
    kwargs["resume"] = None
    return RecordConfig(**kwargs)


def _check_same_checkpoint(stored: dict[str, Any] | None, now: Path | None) -> None:
    """A resumed recording must run the checkpoint it started with (same sha256)."""
    if stored is None and now is None:
        return
    info = _file_info(now) if now is not None else None
    if stored is None or info is None or info["sha256"] != stored.get("sha256"):
        raise fm.ConfigError(f"{now or stored.get('path')}: the checkpoint differs from the one this session was "
                               "recorded with; cannot resume it (record a new session)")


def resume(session_dir: Path, *, progress: bool = True) -> int:
    """``fm-viewer record --resume SESSION``: record the frames a cut-off session lacks and close it.

    The session's own run.json says what to run (sequence, frames, variant, checkpoints; the
    checkpoints must be unchanged). Frames already in the file are kept, not recomputed. A
    session recorded from the viewer (no command line to rerun) is closed as it is: its file
    gets rerun's footer and its run.json its real frame count. ``latest`` moves to the session
    once it is complete.
    """
    session_dir = Path(session_dir)
    run = read_run(session_dir)
    if run.get("status") == "complete":
        print(f"{session_dir}: already complete ({run.get('num_frames')} frames); nothing to do", file=sys.stderr)
        print(session_dir)
        return 0
    rrd = session_dir / RRD_NAME
    if not rrd.is_file():
        raise fm.DataError(session_dir, f"has no {RRD_NAME} to resume")
    prior = PriorRecording(rrd_path=rrd, rows=recorded_rows(session_dir))
    run_info = {k: v for k, v in run.items() if k not in ("status", "error")}
    run_info["resumed"] = list(run.get("resumed", [])) + [
        _dt.datetime.now().astimezone().isoformat(timespec="seconds")]
    if "config" not in run:   # the viewer's Record control: nothing to rerun, close it as it is
        print(f"closing {session_dir} with its {len(prior.rows)} frame(s) (recorded from the viewer: "
              "no command to rerun)", file=sys.stderr)
        summary = record_session(iter(()), session_dir, run_info=run_info, prior=prior,
                                 requested=run.get("frames"), progress=False)
        _report(summary, fm.FrameSkips("record"))
        return 0
    cfg = config_from_run(run)
    seq = fm.open_selected(cfg)
    requested = [int(i) for i in run.get("frames_requested") or parse_range(cfg.frames, len(seq), cfg.every)]
    done = set(prior.indices)
    missing = [i for i in requested if i not in done]
    fm.check_output_dir(session_dir, need_bytes=(len(missing) + 1) * BYTES_PER_FRAME_ESTIMATE + rrd.stat().st_size,
                          what="session folder")
    skips = fm.FrameSkips("record --resume", seq.name)
    todo = _readable(seq, missing, skips) if missing else []
    pipe, depth_ckpt, refine_ckpt = build_pipeline(cfg)
    _check_same_checkpoint((run.get("pipeline") or {}).get("depth_checkpoint"), depth_ckpt)
    _check_same_checkpoint((run.get("pipeline") or {}).get("refine_checkpoint"), refine_ckpt)
    poses, _, pose_note = pipe.poses_world_velo(seq)
    if pose_note:
        print(f"note: {pose_note}", file=sys.stderr)
    print(f"resuming {session_dir}: {len(done)} frame(s) recorded, {len(todo)} to go", file=sys.stderr)
    summary = record_session(_results(pipe, seq, todo, skips), session_dir, run_info=run_info, poses_world_velo=poses,
                             options=_log_options(cfg), total=len(todo), progress=progress,
                             recording_name=session_dir.name, skips=skips, requested=requested, prior=prior)
    _report(summary, skips)
    return 0
