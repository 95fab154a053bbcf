"""Per-stage timings: ``fusionmapping bench`` (markdown table, or ``--json``).

A benchmark is a list of named stages. Each stage is a *setup* function that receives the shared
:class:`BenchContext` (the sequence, a frame, lazily computed inputs) and returns a zero-argument
callable: the work that is timed. The callable runs ``repeats`` times after one untimed warm-up
call; the table reports the median (and min / p90) per call.

Other modules add rows by listing themselves in :data:`STAGE_MODULES`; ``fusionmapping bench``
imports each and registers what its ``bench_stages()`` returns (a list of keyword-argument dicts
for :func:`register_stage`), or the module calls :func:`register_stage` (or the :func:`stage`
decorator) itself at import time::

    from fusionmapping.evaluation.bench import register_stage

    def _depth_setup(ctx):
        net, image = ..., ctx.frame().image
        return lambda: net(image)

    register_stage("depth_net", _depth_setup, unit="frame", description="F_est forward, CPU")

The training data path (samples/s from raw files and packs, the training step in float32 and bf16)
is ``fusionmapping bench-data`` (:mod:`fusionmapping.train.bench_data`): it times training's own
dataset and step, which nothing under ``evaluation/`` imports (``tests/test_architecture.py``).
"""

from __future__ import annotations

import importlib
import json
import logging
import statistics
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np
import tyro

from ..data import open_sequence
from ..data.selection import SequenceArgs, resolve_sequence
from ..data.types import Frame, LaserScan, Sequence
from ..errors import ConfigError, frame_out_of_range

logger = logging.getLogger(__name__)

Timed = Callable[[], Any]
StageSetup = Callable[["BenchContext"], Timed]


@dataclass(frozen=True)
class Stage:
    """One row of the benchmark."""

    name: str
    setup: StageSetup
    """``setup(ctx) -> callable``; only the returned callable is timed."""
    unit: str = "frame"
    """What one timed call processes (``frame``, ``scan``, ...)."""
    description: str = ""
    whole_sequence: bool = False
    """Time one call per remaining frame of the sequence (``len - 1`` calls, no warm-up) instead
    of ``repeats`` calls: for stateful stages such as odometry that step through the scans."""
    max_repeats: int | None = None
    """Cap on the timed calls of this stage (for stages that take seconds per call)."""


STAGES: list[Stage] = []
"""The registered stages, in table order."""

STAGE_MODULES: list[str] = ["fusionmapping.evaluation.bench_pipeline", "fusionmapping.evaluation.bench_bag"]
"""Modules imported by ``fusionmapping bench`` before it runs; each adds rows through a
``bench_stages() -> list[dict]`` function or its own :func:`register_stage` calls."""


def register_stage(name: str, setup: StageSetup, *, unit: str = "frame", description: str = "",
                   whole_sequence: bool = False, max_repeats: int | None = None, replace: bool = True) -> Stage:
    """Add (or, with ``replace``, overwrite) the stage ``name``. Returns the :class:`Stage`."""
    st = Stage(name=name, setup=setup, unit=unit, description=description, whole_sequence=whole_sequence,
               max_repeats=max_repeats)
    for i, old in enumerate(STAGES):
        if old.name == name:
            if not replace:
                raise ValueError(f"bench stage {name!r} is already registered")
            STAGES[i] = st
            return st
    STAGES.append(st)
    return st


def stage(name: str, *, unit: str = "frame", description: str = "",
          whole_sequence: bool = False) -> Callable[[StageSetup], StageSetup]:
    """Decorator form of :func:`register_stage`."""
    def deco(fn: StageSetup) -> StageSetup:
        register_stage(name, fn, unit=unit, description=description, whole_sequence=whole_sequence)
        return fn
    return deco


class BenchContext:
    """Shared inputs for stage setups; every ``ctx.x()`` is computed once and reused."""

    def __init__(self, sequence: Sequence, frame_index: int, repeats: int):
        self.sequence = sequence
        self.frame_index = frame_index
        self.repeats = repeats
        self._memo: dict[str, Any] = {}

    def memo(self, key: str, make: Callable[[], Any]) -> Any:
        if key not in self._memo:
            self._memo[key] = make()
        return self._memo[key]

    def frame(self) -> Frame:
        return self.memo("frame", lambda: self.sequence[self.frame_index])

    def laser_config(self):
        from ..data.laser import laser_config_for

        return self.memo("laser_config", lambda: laser_config_for(self.sequence))

    def laser_scan(self) -> LaserScan:
        from ..data.laser import extract_laser_scan

        return self.memo("laser_scan", lambda: extract_laser_scan(self.frame().points_velo, self.laser_config()))

    def scans(self) -> list[np.ndarray]:
        """Every scan of the sequence as kiss-icp gets it: (N, 3) float64, in memory."""
        from ..odometry.kiss import odometry_config_for, prepare_scan

        cfg = odometry_config_for(self.sequence)
        return self.memo("scans", lambda: [prepare_scan(self.sequence, i, cfg) for i in range(len(self.sequence))])

    def odometry(self):
        from ..odometry.kiss import load_or_run_odometry

        return self.memo("odometry", lambda: load_or_run_odometry(self.sequence))


@dataclass
class StageTiming:
    """Timings of one stage (milliseconds per call)."""

    name: str
    unit: str
    repeats: int
    median_ms: float
    min_ms: float
    p90_ms: float
    per_s: float
    """Calls per second at the median."""
    description: str = ""
    error: str | None = None
    """Set when the stage could not run (its setup or call raised); timings are then NaN."""
    breakdown_ms: dict[str, float] | None = None
    """Median ms per sub-stage, for stages whose call returns an object with a ``timings_ms``
    dict (a :class:`~fusionmapping.result.FusionResult`): where the stage's time goes."""


def time_stage(st: Stage, ctx: BenchContext, repeats: int, warmup: int = 1) -> StageTiming:
    """Time one stage: setup (untimed), ``warmup`` untimed calls, ``repeats`` timed calls."""
    parts: dict[str, list[float]] = {}
    try:
        fn = st.setup(ctx)
        for _ in range(warmup):
            fn()
        samples = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = fn()
            samples.append(time.perf_counter() - t0)
            for k, v in (getattr(out, "timings_ms", None) or {}).items():
                parts.setdefault(k, []).append(float(v))
    except Exception as e:  # a broken stage must not hide the others' numbers
        logger.warning("bench stage %s failed: %s: %s", st.name, type(e).__name__, e)
        nan = float("nan")
        return StageTiming(st.name, st.unit, 0, nan, nan, nan, nan, st.description, f"{type(e).__name__}: {e}")
    ms = np.array(samples) * 1e3
    med = float(statistics.median(ms))
    return StageTiming(st.name, st.unit, repeats, med, float(ms.min()), float(np.percentile(ms, 90)),
                       1e3 / med if med > 0 else float("inf"), st.description,
                       breakdown_ms={k: float(statistics.median(v)) for k, v in parts.items()} or None)


def run_benchmarks(ctx: BenchContext, names: tuple[str, ...] | list[str] = (), *, repeats: int | None = None,
                   warmup: int = 1) -> list[StageTiming]:
    """Time the registered stages (all, or those in ``names``, in registry order)."""
    known = [s.name for s in STAGES]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ConfigError(f"unknown bench stage(s) {', '.join(unknown)}; known: {', '.join(known)}")
    chosen = [s for s in STAGES if not names or s.name in names]
    n = ctx.repeats if repeats is None else repeats
    return [time_stage(s, ctx, len(ctx.sequence) - 1, 0) if s.whole_sequence
            else time_stage(s, ctx, min(n, s.max_repeats or n), warmup) for s in chosen]


def format_table(rows: list[StageTiming]) -> str:
    """Markdown table of the timings."""
    lines = ["| stage | unit | median ms | min ms | p90 ms | per s | repeats |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        if r.error:
            lines.append(f"| {r.name} | {r.unit} | failed: {r.error} | | | | 0 |")
        else:
            lines.append(f"| {r.name} | {r.unit} | {r.median_ms:.2f} | {r.min_ms:.2f} | {r.p90_ms:.2f} | "
                         f"{r.per_s:.1f} | {r.repeats} |")
    split = [r for r in rows if r.breakdown_ms and not r.error]
    if split:
        keys = list(dict.fromkeys(k for r in split for k in r.breakdown_ms))
        lines += ["", "Where the time goes (median ms per sub-stage; they need not add up to the median total):", "",
                  "| stage | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
        for r in split:
            lines.append(f"| {r.name} | " + " | ".join(f"{r.breakdown_ms[k]:.1f}" if k in r.breakdown_ms else ""
                                                       for k in keys) + " |")
    return "\n".join(lines)


# ---- built-in stages: sensor preprocessing (issue 3) -------------------------------------------

@stage("load_scan", unit="scan", description="read one Velodyne .bin")
def _load_scan(ctx: BenchContext) -> Timed:
    return lambda: ctx.sequence.load_points(ctx.frame_index)


@stage("laser_extraction", unit="frame", description="2D laser scan from the 3D scan (plane from the platform)")
def _laser(ctx: BenchContext) -> Timed:
    from ..data.laser import extract_laser_scan

    pts, cfg = ctx.frame().points_velo, ctx.laser_config()
    return lambda: extract_laser_scan(pts, cfg)


@stage("laser_extraction_ground_fit", unit="frame", description="same, ground plane fitted (RANSAC)")
def _laser_fit(ctx: BenchContext) -> Timed:
    from dataclasses import replace

    from ..data.laser import extract_laser_scan

    pts, cfg = ctx.frame().points_velo, replace(ctx.laser_config(), ground_z_velo_m=None)
    return lambda: extract_laser_scan(pts, cfg)


@stage("mask_3d", unit="frame", description="3D-Mask at full image resolution")
def _mask(ctx: BenchContext) -> Timed:
    from ..data.mask import build_mask

    scan, calib = ctx.laser_scan(), ctx.sequence.calib
    return lambda: build_mask(scan, calib)


@stage("odometry_per_scan", unit="scan", description="kiss-icp register_frame (platform preset), every scan once, in memory",
       whole_sequence=True)
def _odometry(ctx: BenchContext) -> Timed:
    from kiss_icp.kiss_icp import KissICP

    from ..odometry.kiss import odometry_config_for

    scans = ctx.scans()
    if len(scans) < 2:
        raise ConfigError("odometry needs at least 2 scans")
    cfg = odometry_config_for(ctx.sequence).kiss_config()
    state = {"odo": KissICP(cfg), "i": 0}
    state["odo"].register_frame(scans[0], np.array([]))
    empty = np.array([])

    def step() -> None:
        state["i"] += 1
        if state["i"] >= len(scans):  # restart the trajectory (this sample also pays scan 0)
            state["odo"], state["i"] = KissICP(cfg), 1
            state["odo"].register_frame(scans[0], empty)
        state["odo"].register_frame(scans[state["i"]], empty)

    return step


@stage("local_map", unit="frame", description="Map_t: 5 scans read, moved, cropped (kiss-icp poses)")
def _local_map(ctx: BenchContext) -> Timed:
    from ..data.localmap import build_local_map

    poses = ctx.odometry().poses_world_velo
    return lambda: build_local_map(ctx.sequence, ctx.frame_index, poses)


@stage("local_map_voxel", unit="frame", description="Map_t from scans in memory, 0.1 m voxel downsample")
def _local_map_voxel(ctx: BenchContext) -> Timed:
    from ..data.localmap import LocalMapConfig, map_frame_indices, merge_scans

    poses = ctx.odometry().poses_world_velo
    cfg = LocalMapConfig(voxel_m=0.1)
    frames = map_frame_indices(ctx.frame_index, cfg.num_scans, ctx.sequence.frame_ids)
    scans = [ctx.sequence.load_points(k) for k in frames]
    return lambda: merge_scans(scans, [poses[k] for k in frames], poses[ctx.frame_index], cfg)


# ---- CLI ----------------------------------------------------------------------------------------

@dataclass
class BenchCommand(SequenceArgs):
    """Per-stage timings on a sequence (default: the embedded synthetic one), median over repeats.

    Example: fusionmapping bench --json
    """

    frame: int | None = None
    """Frame the per-frame stages run on (default: the middle frame)."""
    repeats: int = 20
    """Timed calls per stage (after one untimed warm-up call)."""
    stages: tuple[str, ...] = ()
    """Only these stages (default: all). ``--list`` shows the names."""
    list: bool = False
    """List the stages and exit."""
    json: bool = False
    """Print one JSON object instead of a markdown table."""
    depth_variants: bool = True
    """Also time F_est's variants none/ef1/ef2/ef3 side by side in one run (ms/frame, ratio to
    ``none``, GFLOPs), at ``--depth-size`` and ``--depth-width-mult``."""
    depth_size: tuple[int, int] = (192, 640)
    """Height and width of the F_est variant benchmark (Monodepth2's 192 x 640)."""
    depth_width_mult: tuple[float, ...] = (1.0, 0.5)
    """Channel multipliers of the ResNet-18 F_est rows (1.0: the paper's width)."""


def _finite(d: dict) -> dict:
    """NaN/inf -> None (JSON has no NaN)."""
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


def import_stage_modules() -> None:
    """Import :data:`STAGE_MODULES` and register their ``bench_stages()`` rows."""
    for mod in STAGE_MODULES:
        module = importlib.import_module(mod)
        rows = getattr(module, "bench_stages", None)
        if callable(rows):
            for kw in rows():
                register_stage(**kw)


def main(argv: list[str], prog: str = "fusionmapping bench") -> int:
    cmd = tyro.cli(BenchCommand, args=argv, prog=prog)
    import_stage_modules()
    if cmd.list:
        for s in STAGES:
            print(f"{s.name:<30} per {s.unit:<6} {s.description}")
        return 0
    if cmd.repeats < 1:
        raise ConfigError(f"--repeats must be >= 1, got {cmd.repeats}")
    root, seq_id = resolve_sequence(cmd)
    seq = open_sequence(root, seq_id, bag=cmd.bag_options())
    index = len(seq) // 2 if cmd.frame is None else cmd.frame
    if not 0 <= index < len(seq):
        raise frame_out_of_range("--frame", index, len(seq))
    ctx = BenchContext(seq, index, cmd.repeats)
    rows = run_benchmarks(ctx, cmd.stages)
    frame = ctx.frame()
    depth_rows = []
    if cmd.depth_variants and not cmd.stages:
        from .bench_depth import benchmark_depth_variants

        h, w = cmd.depth_size
        for wm in cmd.depth_width_mult:
            depth_rows.append((wm, benchmark_depth_variants(height=h, width=w, width_mult=wm,
                                                            repeats=max(3, min(cmd.repeats, 10)))))
    if cmd.json:
        print(json.dumps({
            "sequence": seq.name, "layout": seq.layout, "data_root": str(root), "frame": index,
            "num_frames": len(seq), "num_points": int(len(frame.points_velo)),
            "image_size": list(seq.calib.image_size), "repeats": cmd.repeats,
            "stages": [_finite(asdict(r)) for r in rows],
            "depth_variants": [{"width_mult": wm, "rows": [_finite(r.as_dict()) for r in rs]}
                               for wm, rs in depth_rows],
        }, indent=2))
    else:
        print(f"{seq.name} ({seq.layout}), frame {index} of {len(seq)}, {len(frame.points_velo)} points, "
              f"image {seq.calib.width}x{seq.calib.height}; median of {cmd.repeats} runs\n")
        print(format_table(rows))
        if depth_rows:
            from .bench_depth import format_rows

            for wm, rs in depth_rows:
                print(f"\nF_est variants at {cmd.depth_size[0]}x{cmd.depth_size[1]}, width_mult {wm} "
                      "(timed round-robin in one run; ratio = ms / ms of none)\n")
                print(format_rows(rs))
    return 0
