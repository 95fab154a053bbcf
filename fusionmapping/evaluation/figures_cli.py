"""``fusionmapping figures``: run the pipeline over frames and variants and write the paper's
kinds of figures (:mod:`fusionmapping.evaluation.figures`) as PNG and PDF, with ``figures.json`` listing them.
"""

from __future__ import annotations

import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal
from typing import Sequence as Seq

import numpy as np

from ..checkpoint_paths import VARIANTS
from ..data.readable import FrameSkips
from ..data.selection import SequenceFramesArgs, open_selected, parse_frames
from ..errors import ConfigError, DataError
from ..io import atomic_write_json, check_output_dir

if TYPE_CHECKING:

    from ..data.types import Sequence
    from ..result import FusionResult

from .figures import (
    FIGURE_KINDS,
    PALETTE,
    Style,
    figure_grid,
    figure_gt_vs_prediction,
    figure_mask,
    figure_problem,
    figure_refinement,
    metrics_text,
    save_figure,
)


@dataclass
class FiguresConfig(SequenceFramesArgs):
    """Write the paper's kinds of figures (PNG + PDF) for chosen frames and variants.

    Example: fusionmapping figures --frames 12,40 --out figures/ --variants none ef2+refine laser-only
    """

    frames: str | None = "12,40"
    """Frames to draw: A:B (end exclusive; A or B may be left out), A:B:S (every S-th) or single
    indices, separated by commas, e.g. 12,40, 10:14 or 0:60:10."""
    out: Path = Path("figures")
    """Output folder (created; checked to be writable, with room for the figures, before any work)."""
    variants: tuple[str, ...] = ("none", "ef2+refine")
    """Variants, each ``VARIANT`` or ``VARIANT+refine`` with VARIANT one of none, ef1, ef2, ef3,
    laser-only. The first is the "monocular" column of figure 1, the last the "fused" one."""
    checkpoints_dir: Path | None = None
    """Folder with depth_<variant>.pt and refine_<variant>.pt (default: the shipped weights)."""
    figures: tuple[str, ...] = FIGURE_KINDS
    """Which figures: problem, mask, refinement, gt-vs-pred, grid."""
    formats: tuple[str, ...] = ("png", "pdf")
    """File formats to write."""
    forward_m: float = 40.0
    """Extent of the bird's-eye and side views ahead of the sensor (metres)."""
    max_points: int = 25_000
    """Points per cloud per panel (decimated beyond)."""
    dpi: int = 150
    """PNG resolution."""
    stride: int = 2
    """Pseudo-LiDAR back-projection stride of the pipeline (pixels)."""
    pose_source: Literal["odometry", "ground-truth"] = "odometry"
    """Poses for Map_t: ``odometry`` (kiss-icp) or ``ground-truth``."""
    compute_emd: bool = True
    """Compute EMD for the captions (the slow metric)."""
    sensor_config: Path | None = None
    """A sensor config file (fm-viewer's What-if tab saves one: laser height, 3D-Mask extents, Map_t
    scans, stride; see fusionmapping.sensor_config): its fields replace the defaults and --stride."""


def parse_variant(spec: str) -> tuple[str, bool]:
    """``"ef2+refine"`` -> ("ef2", True); ``"none"`` -> ("none", False)."""
    base, _, suffix = spec.partition("+")
    if suffix not in ("", "refine"):
        raise ConfigError(f"variant {spec!r}: the only suffix is '+refine'")
    if base not in VARIANTS:
        raise ConfigError(f"unknown variant {base!r}; choose none, ef1, ef2, ef3 or laser-only (+refine)")
    return base, bool(suffix)


def build_pipeline(spec: str, *, checkpoints_dir: Path | None = None, config=None):
    """The Pipeline of a variant spec, with checkpoints from ``checkpoints_dir`` (or shipped)."""
    from ..checkpoint_paths import checkpoint_path
    from ..pipeline import LASER_ONLY, Pipeline, PipelineConfig

    base, refine = parse_variant(spec)
    config = config or PipelineConfig()
    depth = None if base == LASER_ONLY else checkpoint_path("depth", base, checkpoints_dir)
    ref = None
    if refine:
        ref = checkpoint_path("refine", base, checkpoints_dir)
        if not ref.is_file() and base != "ef2" and checkpoint_path("refine", "ef2", checkpoints_dir).is_file():
            raise ConfigError(f"{ref}: no F_refine checkpoint for variant {base!r} (there is one for ef2)")
        if not ref.is_file():
            raise ConfigError(f"{ref}: no F_refine checkpoint for variant {base!r}")
    if depth is not None and not depth.is_file():
        raise ConfigError(f"{depth}: no depth checkpoint for variant {base!r} "
                          f"(train one with `fusionmapping train-depth` or pass --checkpoints-dir)")
    return Pipeline.from_checkpoints(depth_ckpt=depth, refine_ckpt=ref, config=config)


def _stem(kind: str, what: str, seq: str, frame: int | None = None, variant: str | None = None) -> str:
    parts = [kind, what, re.sub(r"[^A-Za-z0-9._-]+", "-", seq)]
    if frame is not None:
        parts.append(f"f{frame:06d}")
    if variant is not None:
        parts.append(variant.replace("+", "-"))
    return "_".join(parts)


def write_figures(results: dict[tuple[int, str], "FusionResult"], frames: Seq[int], variants: Seq[str],
                  out_dir: str | Path, *, kinds: Seq[str] = FIGURE_KINDS, style: Style = Style(),
                  formats: Seq[str] = ("png", "pdf")) -> list[dict[str, Any]]:
    """Render the chosen figure kinds for ``results[(frame, variant)]``; returns manifest entries."""
    unknown = set(kinds) - set(FIGURE_KINDS)
    if unknown:
        raise ConfigError(f"unknown figure kind(s) {sorted(unknown)}; choose from {list(FIGURE_KINDS)}")
    out_dir = Path(out_dir)
    seq = results[(frames[0], variants[0])].frame.sequence
    entries: list[dict[str, Any]] = []

    def emit(fig, stem, kind, shows, frame=None, variant=None):
        t0 = time.perf_counter()
        paths = save_figure(fig, out_dir, stem, formats=formats, dpi=style.dpi)
        entries.append({"kind": kind, "files": [p.name for p in paths], "shows": shows, "frame": frame,
                        "variant": variant, "seconds": round(time.perf_counter() - t0, 2)})

    mono_v = "none" if "none" in variants else variants[0]
    fused_v = next((v for v in reversed(variants) if v != mono_v), variants[-1])
    for fi in frames:
        if "problem" in kinds:
            emit(figure_problem(results[(fi, mono_v)], results[(fi, fused_v)], style=style),
                 _stem("fig1", "problem_lidar-vs-monocular-vs-fused", seq, fi), "problem",
                 f"LiDAR Map_t vs monocular pseudo-LiDAR [{mono_v}] vs fused [{fused_v}], bird's-eye view, "
                 "long-tail and misaligned points highlighted", fi, f"{mono_v},{fused_v}")
        if "mask" in kinds:
            emit(figure_mask(results[(fi, variants[0])], style=style),
                 _stem("fig2", "3d-mask_laser-bev-side-and-image-boundaries", seq, fi), "mask",
                 "2D laser scan from above, its lower/upper boundaries from the side, the image with the "
                 "projected boundaries and the masked area, and the 3D-Mask depth", fi)
        for v in variants:
            res = results[(fi, v)]
            if "refinement" in kinds and res.pl_tilde_velo is not None:
                emit(figure_refinement(res, style=style),
                     _stem("fig3", "refinement_before-after_long-tails-circled", seq, fi, v), "refinement",
                     f"hat PL_t before and tilde PL_t after F_refine [{v}], bird's-eye and side view, "
                     "long-tail clusters circled", fi, v)
            same_as = next((u for u in variants[:variants.index(v)]
                            if np.array_equal(results[(fi, u)].pl_hat_velo, res.pl_hat_velo)), None)
            if "gt-vs-pred" in kinds and same_as is None:  # e.g. "ef2" and "ef2+refine" share hat PL_t
                emit(figure_gt_vs_prediction(res, style=style),
                     _stem("fig4", "gt-red-vs-prediction-blue_bev-and-side", seq, fi, v), "gt-vs-pred",
                     f"Map_t (red) vs hat PL_t (blue) [{v}], bird's-eye and side view", fi, v)
    if "grid" in kinds:
        emit(figure_grid(results, frames, variants, style=style),
             _stem("fig5", f"qualitative-grid_{len(frames)}frames-x-{len(variants)}variants", seq), "grid",
             f"rows: frames {list(frames)}; columns: image + 3D-Mask, then variants {list(variants)} "
             "(bird's-eye view, prediction vs Map_t)", None, ",".join(variants))
    return entries


def main(argv: list[str] | None = None, prog: str = "fusionmapping figures") -> int:
    import tyro

    cfg = tyro.cli(FiguresConfig, args=argv, prog=prog)
    from ..pipeline import PipelineConfig
    from ..sensor_config import load_sensor_config, with_sensor_config

    for v in cfg.variants:
        parse_variant(v)
    sensor = load_sensor_config(cfg.sensor_config) if cfg.sensor_config is not None else None
    seq = open_selected(cfg)
    if not getattr(seq, "has_lidar", True):   # a bag with a camera and a planar laser only
        print(f"note: {seq.name} has no 3D LiDAR (PointCloud2) topic: the figures' LiDAR and Map_t layers are empty",
              file=sys.stderr)
    frames = parse_frames(cfg.frames, len(seq))
    check_output_dir(cfg.out, need_bytes=_estimated_bytes(len(frames), len(cfg.variants), cfg.formats),
                     what="figures folder")
    frames, loaded, skips = _load_frames(seq, frames)
    pcfg = PipelineConfig(stride=cfg.stride, pose_source=cfg.pose_source, compute_emd=cfg.compute_emd)
    pcfg, sensor_notes = with_sensor_config(sensor, pcfg, seq, source=str(cfg.sensor_config))
    for note in sensor_notes:
        print(f"note: {note}", file=sys.stderr)
    results: dict[tuple[int, str], Any] = {}
    t0 = time.perf_counter()
    for v in cfg.variants:
        pipe = build_pipeline(v, checkpoints_dir=cfg.checkpoints_dir, config=pcfg)
        for fi in frames:
            results[(fi, v)] = pipe.process(seq, fi, frame=loaded[fi])
            print(f"pipeline {v} frame {fi}: {metrics_text(results[(fi, v)])}", file=sys.stderr)
    t_pipe = time.perf_counter() - t0
    style = Style(forward_m=cfg.forward_m, max_points=cfg.max_points, dpi=cfg.dpi)
    entries = write_figures(results, frames, cfg.variants, cfg.out, kinds=cfg.figures, style=style,
                            formats=cfg.formats)
    manifest = {"sequence": seq.name, "root": str(seq.root), "frames": frames, "variants": list(cfg.variants),
                "pipeline_seconds": round(t_pipe, 2), "figures": entries, "palette": PALETTE,
                "sensor_config": None if sensor is None else {"path": str(cfg.sensor_config), **sensor.as_json()},
                "num_skipped": skips.count, "skipped_frames": skips.as_json(),
                "metrics": {f"{fi}/{v}": results[(fi, v)].metrics.as_dict() for fi in frames for v in cfg.variants}}
    atomic_write_json(Path(cfg.out) / "figures.json", manifest)
    for e in entries:
        for name in e["files"]:
            print(Path(cfg.out) / name)
    if skips.count:
        print(f"figures: {skips.summary()}", file=sys.stderr)
    return 0


BYTES_PER_FIGURE_FILE = 4_000_000
"""Room asked for per written file (PNG at 150 dpi or PDF with up to 25k points per panel: 0.3-3 MB)."""


def _estimated_bytes(num_frames: int, num_variants: int, formats: Seq[str]) -> int:
    """An upper estimate of what ``figures`` writes: per frame two figures plus two per
    variant, one grid, in every format."""
    files = (num_frames * (2 + 2 * num_variants) + 1) * max(1, len(formats))
    return files * BYTES_PER_FIGURE_FILE


def _load_frames(seq: "Sequence", frames: list[int]) -> tuple[list[int], dict[int, Any], FrameSkips]:
    """Read the chosen frames once: (readable frames, index -> Frame, the skipped ones).
    An unreadable frame is skipped with one warning line; none readable is an error."""
    skips = FrameSkips("figures", seq.name)
    loaded: dict[int, Any] = {}
    for fi in frames:
        try:
            loaded[fi] = seq[fi]
        except DataError as e:
            skips.add(fi, e)
    skips.require_some(len(loaded), getattr(seq, "data_dir", seq.root))
    return [fi for fi in frames if fi in loaded], loaded, skips


__all__ = ["FiguresConfig", "build_pipeline", "main", "parse_variant", "write_figures"]
