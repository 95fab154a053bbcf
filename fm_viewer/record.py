"""``fm-viewer record``: run the pipeline over frames of a sequence and write a session folder
(:mod:`fm_viewer.session`).

``fm-viewer record --sequence ID [--data-root ROOT] [--frames A:B] [--every N] [--variant V]``;
``fm-viewer record --resume SESSION`` records the frames a cut-off session lacks and closes it
(see :func:`resume`). Unreadable frames are skipped with a warning and listed in ``run.json`` /
``metrics.json`` (``skipped_frames``). The sessions folder is checked (writable, room for about
3 MB per frame) before anything is computed.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Literal

import numpy as np

import fusionmapping as fm

from . import rr_log

if TYPE_CHECKING:
    from fusionmapping import FrameSkips, FusionResult, Pipeline, Sequence

from .session import METRICS_NAME, RRD_NAME, RUN_NAME, PriorRecording, SessionSummary, new_session_dir, record_session

logger = logging.getLogger(__name__)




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
    sensor_config: Path | None = None
    """A sensor config file (the viewer's What-if tab saves one: laser height, 3D-Mask extents, Map_t
    scans, stride; see fusionmapping.sensor_config): its fields replace the defaults and --stride.
    Its values are kept in run.json (a resumed session uses those, not the file as it is then)."""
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


def build_pipeline(cfg: RecordConfig, seq: "Sequence | None" = None, sensor: "fm.SensorConfig | None" = None):
    """(Pipeline, depth checkpoint or None, refine checkpoint or None) for a record config, under
    the what-if ``sensor`` setting on ``seq`` when given (``--sensor-config``).

    Checkpoints: ``--depth-checkpoint`` / ``--refine-checkpoint`` if given, else
    ``depth_<variant>.pt`` / ``refine_<variant>.pt`` in ``--checkpoints-dir`` (default: the shipped
    weights; next to ``--depth-checkpoint`` for the refine one). F_refine runs when its
    checkpoint exists unless ``--no-refine``; ``--refine`` makes a missing one an error.
    """
    variant = cfg.variant if cfg.variant is not None else default_variant(cfg)
    if cfg.variant is None and variant == "laser-only":
        print("note: no ef2 depth checkpoint found; recording the laser-only variant", file=sys.stderr)
    if variant is not None and variant not in fm.VARIANTS:
        raise fm.ConfigError(f"unknown --variant {variant!r}; choose one of {', '.join(fm.VARIANTS)}")
    depth: Path | None = None
    if variant != "laser-only":
        depth = Path(cfg.depth_checkpoint) if cfg.depth_checkpoint else fm.checkpoint_path("depth", variant, cfg.checkpoints_dir)
        if not depth.is_file():
            raise fm.ConfigError(f"{depth}: no depth checkpoint for variant {variant or '?'!r} "
                                   "(pass --depth-checkpoint / --checkpoints-dir, or --variant laser-only)")
    pcfg = fm.PipelineConfig(laser_source=cfg.laser_source, pose_source=cfg.pose_source, stride=cfg.stride,
                               compute_emd=cfg.compute_emd,
                               expected_variant=None if variant in (None, "laser-only") else variant)
    if sensor is not None and seq is not None:
        pcfg, notes = fm.with_sensor_config(sensor, pcfg, seq, source=str(cfg.sensor_config or "the session's sensor config"))
        for note in notes:
            print(f"note: {note}", file=sys.stderr)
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


def _results(pipe: "Pipeline", seq: "Sequence", indices: list[int], skips: "FrameSkips") -> Iterable["FusionResult"]:
    """The pipeline's results over ``indices``; an unreadable frame is skipped (one warning
    line, counted in ``skips``) and the recording goes on."""
    for i in indices:
        try:
            frame = seq[i]
        except fm.DataError as e:
            skips.add(i, e)
            continue
        yield pipe.process(seq, i, frame=frame)


def _readable(seq: "Sequence", indices: list[int], skips: "FrameSkips") -> list[int]:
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
    sensor = fm.load_sensor_config(cfg.sensor_config) if cfg.sensor_config is not None else None
    seq = fm.open_selected(cfg)
    indices = parse_range(cfg.frames, len(seq), cfg.every)
    fm.check_output_dir(cfg.sessions_dir, need_bytes=len(indices) * BYTES_PER_FRAME_ESTIMATE,
                          what="sessions folder")
    skips = fm.FrameSkips("record", seq.name)
    todo = _readable(seq, indices, skips)
    pipe, depth_ckpt, refine_ckpt = build_pipeline(cfg, seq, sensor)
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
        "sensor_config": None if sensor is None else {"path": str(cfg.sensor_config), **sensor.as_json()},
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


def _report(summary: SessionSummary, skips: "FrameSkips") -> None:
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
    stored = run.get("sensor_config")
    sensor = (fm.SensorConfig.from_json({k: v for k, v in stored.items() if k != "path"}, session_dir / RUN_NAME)
              if stored else None)
    pipe, depth_ckpt, refine_ckpt = build_pipeline(cfg, seq, sensor)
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
