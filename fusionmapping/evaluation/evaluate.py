"""``fusionmapping eval``: the ablation table of the paper's Table I over a sequence.

Rows (each names its checkpoint): ``laser-only`` (no network: 3D-Mask + ground plane),
``none`` (Monodepth2 baseline), ``ef1``, ``ef2``, ``ef3`` and ``ef2+refine`` (ef2 + F_refine).

Per frame, every row sees the same frame, laser scan, 3D-Mask and Map_t (built once with the
pipeline's odometry poses). Columns:

* 2D (:func:`fusionmapping.evaluation.metrics.depth_metrics`): Eigen metrics of the predicted depth at
  image resolution against the frame's projected LiDAR (KITTI protocol, 80 m cap), metric
  (primary) and median-scaled; over all ground-truth pixels, the pixels outside the 3D-Mask
  and those inside it; on synthetic sequences also against the dense ground-truth depth; with
  ``--depth-gt-root``, also against KITTI's annotated depth (:mod:`fusionmapping.data.kitti_depth`,
  ``data_depth_annotated``: 11 scans accumulated, about 4x the pixels of one projected scan). Ground-truth
  pixels count within Monodepth2's range (1e-3 < d < 80 m), predictions are clipped to it; no crop,
  except the annotated depth's ``--depth-gt-crop garg`` (Monodepth2's ``eigen`` crop; its
  ``eigen_benchmark`` split, scored on this ground truth, has none). The refinement
  row moves 3D points, not the depth image: its 2D cells are NA, as in the paper.
* 3D (:mod:`fusionmapping.evaluation.metrics` protocol): EMD and EFS of hat PL_t (tilde PL_t for the
  refinement row) against Map_t; and the share of points labelled long tail / misaligned
  (:mod:`fusionmapping.evaluation.diagnostics`).

Numbers are means over frames (each frame weighs the same). Markdown to stdout, or one JSON
object with ``--json``.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from ..data.kitti_depth import annotated_depth_dir, annotated_depth_file, read_annotated_depth
from ..data.readable import FrameSkips
from ..data.selection import SequenceFramesArgs, parse_frames, resolve_sequence
from ..defaults import MAX_DEPTH_M, PSEUDO_LIDAR_STRIDE
from ..errors import ConfigError, DataError
from ..io import atomic_write_json, check_output_file
from .metrics import (
    METRIC_NAMES,
    MIN_DEPTH_M,
    CloudEvalConfig,
    cloud_metrics,
    depth_metrics,
    garg_crop_mask,
    mean_depth_metrics,
    project_lidar_depth,
)

logger = logging.getLogger(__name__)

ROWS: tuple[str, ...] = ("laser-only", "none", "ef1", "ef2", "ef3", "ef2+refine")
PROTOCOLS_2D: tuple[tuple[str, str, str], ...] = tuple(
    (gt, region, scaling) for gt in ("lidar", "dense", "annotated")
    for region in ("all", "outside_mask", "inside_mask") for scaling in ("metric", "median"))
"""(ground truth, pixel set, scaling) combinations, keyed ``gt/region/scaling``. Ground truths: ``lidar``
the frame's projected scan, ``dense`` the synthetic depth, ``annotated`` KITTI's annotated depth
(``--depth-gt-root``). ``inside_mask``: the
pixels where the 3D-Mask gives F_est the laser's depth (laser-only copies it there), which shows how
much of that input a network keeps."""


@dataclass
class EvalConfig(SequenceFramesArgs):
    """Evaluate the variants over a sequence and print the ablation table (paper Table I).

    Example: fusionmapping eval --data-root ROOT --sequence 00 --frames 10:40 --json
    """

    json: bool = False
    """Print one JSON object instead of Markdown tables."""
    rows: tuple[str, ...] = ROWS
    """Rows to evaluate, among laser-only, none, ef1, ef2, ef3, ef2+refine."""
    weights_dir: Path | None = None
    """Where default checkpoints are looked up (depth_<variant>.pt, refine_ef2.pt);
    default: the package's shipped weights."""
    ckpt_none: Path | None = None
    """Depth checkpoint of the ``none`` row (default: weights_dir/depth_none.pt)."""
    ckpt_ef1: Path | None = None
    """Depth checkpoint of the ``ef1`` row."""
    ckpt_ef2: Path | None = None
    """Depth checkpoint of the ``ef2`` and ``ef2+refine`` rows."""
    ckpt_ef3: Path | None = None
    """Depth checkpoint of the ``ef3`` row."""
    ckpt_refine: Path | None = None
    """F_refine checkpoint of the ``ef2+refine`` row (default: weights_dir/refine_ef2.pt)."""
    laser_source: Literal["extracted", "native"] = "extracted"
    """Laser scan: sliced from the Velodyne scan, or the native planar scan (synthetic)."""
    pose_source: Literal["odometry", "ground-truth"] = "odometry"
    """Poses of Map_t: kiss-icp odometry or the sequence's ground truth."""
    stride: int = PSEUDO_LIDAR_STRIDE
    """Pseudo-LiDAR pixel stride (default: the pipeline's and train-refine's)."""
    sensor_config: Path | None = None
    """A sensor config file (fm-viewer's What-if tab saves one: laser height, 3D-Mask extents, Map_t
    scans, stride; see fusionmapping.sensor_config): its fields replace the defaults and --stride."""
    prior_resolution: Literal["image", "network"] = "image"
    """Where a laser-prior network's correction is applied: to the laser-only depth at the image's
    resolution (the pipeline's default) or at the network's (see PipelineConfig.prior_resolution)."""
    keep_laser_depth: bool = False
    """Fused rows: ``--keep-laser-depth`` pastes the mask's depth over the 3D-Mask's pixels (see
    PipelineConfig.keep_laser_depth); default: F_est's own depth everywhere, as the pipeline."""
    emd_points: int = 1024
    """EMD subsample size per cloud (see fusionmapping.evaluation.metrics)."""
    emd_draws: int = 3
    """EMD is averaged over this many subsamples per frame and cloud."""
    no_emd: bool = False
    """Skip EMD (the slowest metric)."""
    depth_gt_root: Path | None = None
    """Also score against KITTI's annotated depth (depth completion's data_depth_annotated: uint16 PNG,
    metres = value / 256, 0 = none), in a table of its own: the folder holding train/ or val/, one of
    them, or the drive's folder (holding proj_depth/). Frames without a file are left out of that table."""
    depth_gt_crop: Literal["none", "garg"] = "none"
    """Crop of the annotated-depth tables: none (as Monodepth2's eigen_benchmark) or garg (as its eigen split)."""
    output: Path | None = None
    """Also write the JSON result to this file (atomically). Checked before any work; the table
    is printed even when writing it fails."""
    threads: int | None = None
    """torch CPU threads (default: torch's choice)."""
    progress: bool = True
    """Show a progress bar on stderr."""


@dataclass
class RowSpec:
    name: str
    depth_ckpt: Path | None
    refine_ckpt: Path | None
    skipped: str | None = None


def row_specs(cfg: EvalConfig) -> list[RowSpec]:
    """Checkpoint paths per row; a row whose *default* checkpoint is missing is skipped (with a
    reason), an explicitly given path that is missing is an error at load time."""
    from ..checkpoint_paths import checkpoint_path

    explicit = {"none": cfg.ckpt_none, "ef1": cfg.ckpt_ef1, "ef2": cfg.ckpt_ef2, "ef3": cfg.ckpt_ef3}
    specs = []
    for name in cfg.rows:
        if name not in ROWS:
            raise ConfigError(f"unknown row {name!r}; choose among {list(ROWS)}")
        if name == "laser-only":
            specs.append(RowSpec(name, None, None))
            continue
        variant = "ef2" if name == "ef2+refine" else name
        depth = explicit[variant] or checkpoint_path("depth", variant, cfg.weights_dir)
        refine = (cfg.ckpt_refine or checkpoint_path("refine", "ef2", cfg.weights_dir)) if name == "ef2+refine" else None
        spec = RowSpec(name, depth, refine)
        if explicit[variant] is None and not depth.is_file():
            spec.skipped = f"no checkpoint at {depth} (pass --ckpt-{variant})"
        elif refine is not None and cfg.ckpt_refine is None and not refine.is_file():
            spec.skipped = f"no checkpoint at {refine} (pass --ckpt-refine)"
        specs.append(spec)
    return specs


@dataclass
class RowResult:
    """One row of the evaluation table: a variant's metrics, each the mean over the frames that have it."""

    name: str
    """Row name (:data:`ROWS`)."""
    checkpoint: str | None
    """F_est checkpoint (None for laser-only)."""
    refine_checkpoint: str | None
    """F_refine checkpoint (the ef2+refine row only)."""
    variant: str | None = None
    """Fusion variant of the checkpoint."""
    skipped: str | None = None
    """Why the row was not evaluated (None: it was)."""
    metrics_2d: dict[str, dict | None] = field(default_factory=dict)
    """``"<gt>/<region>/<scaling>"`` (:data:`PROTOCOLS_2D`) -> the mean
    :class:`~fusionmapping.evaluation.metrics.DepthMetrics` as a dict."""
    emd_m: float | None = None
    """EMD (m) of the row's output cloud against Map_t: tilde PL_t on ef2+refine, hat PL_t elsewhere."""
    efs_m2: float | None = None
    """EFS (m^2) of the same cloud."""
    emd_hat_m: float | None = None
    """ef2+refine only: EMD (m) of hat PL_t, before F_refine."""
    efs_hat_m2: float | None = None
    """ef2+refine only: EFS (m^2) of hat PL_t."""
    frames_3d: int = 0
    """Frames with a Map_t to score the 3D metrics against."""
    long_tail_frac: float | None = None
    """Fraction of the output cloud's points labelled long-tail."""
    misaligned_frac: float | None = None
    """Fraction labelled misaligned."""
    ms_per_frame: float | None = None
    """Pipeline time per frame (ms)."""
    notes: list[str] = field(default_factory=list)
    """The pipeline's notes, each once."""


def _mean(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None and np.isfinite(x)]
    return float(np.mean(v)) if v else None


@dataclass
class _RowScores:
    """One row's per-frame scores, gathered over the frames and averaged into its :class:`RowResult`."""

    depth: dict[str, list] = field(default_factory=lambda: {"/".join(p): [] for p in PROTOCOLS_2D})
    """``"<gt>/<region>/<scaling>"`` -> per-frame DepthMetrics (None where no pixel qualified)."""
    emd: list = field(default_factory=list)
    efs: list = field(default_factory=list)
    emd_hat: list = field(default_factory=list)
    efs_hat: list = field(default_factory=list)
    long_tail: list = field(default_factory=list)
    misaligned: list = field(default_factory=list)
    ms: list = field(default_factory=list)

    def add_depth(self, depth_m: np.ndarray, gts: dict[str, np.ndarray | None], outside_mask: np.ndarray,
                  crops: dict[str, np.ndarray] | None = None) -> None:
        """Every 2D protocol of one frame's (H, W) depth against its ground truths ``gts`` (a ground
        truth left out or None is not scored; ``crops[gt]``: the (H, W) pixels that count for it)."""
        crops = crops or {}
        for gt_name, region, scaling in PROTOCOLS_2D:
            gt = gts.get(gt_name)
            if gt is None:
                continue
            pixels = {"all": None, "outside_mask": outside_mask, "inside_mask": ~outside_mask}[region]
            crop = crops.get(gt_name)
            if crop is not None:
                pixels = crop if pixels is None else pixels & crop
            self.depth[f"{gt_name}/{region}/{scaling}"].append(
                depth_metrics(depth_m, gt, pixels, median_scaling=scaling == "median"))

    def into(self, r: RowResult) -> None:
        """The means over the frames, written into ``r``."""
        for key, items in self.depth.items():
            m = mean_depth_metrics(items)
            r.metrics_2d[key] = m.as_dict() if m is not None else None
        r.emd_m, r.efs_m2 = _mean(self.emd), _mean(self.efs)
        r.emd_hat_m, r.efs_hat_m2 = _mean(self.emd_hat), _mean(self.efs_hat)
        r.frames_3d = sum(v is not None for v in self.efs)
        r.long_tail_frac, r.misaligned_frac = _mean(self.long_tail), _mean(self.misaligned)
        r.ms_per_frame = _mean(self.ms)


def evaluate(cfg: EvalConfig) -> dict:
    """Run the table; returns the JSON-able result (see the module docstring)."""
    import torch

    threads_before = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        return _evaluate(cfg)
    finally:
        torch.set_num_threads(threads_before)


def _evaluate(cfg: EvalConfig) -> dict:
    from ..data import open_sequence
    from ..pipeline import Pipeline, PipelineConfig
    from ..sensor_config import load_sensor_config, with_sensor_config
    from .diagnostics import label_points, point_errors

    root, seq_id = resolve_sequence(cfg)
    seq = open_sequence(root, seq_id, bag=cfg.bag_options())
    if not getattr(seq, "has_lidar", True):   # a bag with a camera and a planar laser only
        raise DataError(seq.data_dir, f"sequence {seq.name!r} has no 3D LiDAR (PointCloud2) topic: the table scores "
                                      "against the projected LiDAR and Map_t (fm-viewer shows the rest)")
    frames = parse_frames(cfg.frames, len(seq))
    gt_dir = annotated_depth_dir(cfg.depth_gt_root, seq.name) if cfg.depth_gt_root is not None else None
    gt_missing: list[dict] = []         # frames read without an annotated-depth file
    gt_scored = 0
    cloud_cfg = CloudEvalConfig(num_points=cfg.emd_points, emd_draws=cfg.emd_draws)
    pcfg = PipelineConfig(laser_source=cfg.laser_source, pose_source=cfg.pose_source, stride=cfg.stride,
                          prior_resolution=cfg.prior_resolution, keep_laser_depth=cfg.keep_laser_depth,
                          compute_metrics=False, cloud_eval=cloud_cfg)
    sensor = load_sensor_config(cfg.sensor_config) if cfg.sensor_config is not None else None
    pcfg, sensor_notes = with_sensor_config(sensor, pcfg, seq, source=str(cfg.sensor_config))
    for note in sensor_notes:
        print(f"note: {note}", file=sys.stderr)
    specs = row_specs(cfg)
    pipes: dict[str, Pipeline] = {}
    results: dict[str, RowResult] = {}
    for s in specs:
        r = RowResult(s.name, str(s.depth_ckpt) if s.depth_ckpt else None,
                      str(s.refine_ckpt) if s.refine_ckpt else None, skipped=s.skipped)
        results[s.name] = r
        if s.skipped:
            continue
        pipes[s.name] = Pipeline.from_checkpoints(depth_ckpt=s.depth_ckpt, refine_ckpt=s.refine_ckpt, config=pcfg)
        r.variant = pipes[s.name].variant
    map_pipe = Pipeline.laser_only(pcfg)   # builds Map_t once per frame for every row

    scores = {name: _RowScores() for name in pipes}
    map_notes: list[str] = []
    skips = FrameSkips("eval", seq.name)
    iterator = frames
    if cfg.progress:
        from tqdm import tqdm

        iterator = tqdm(frames, desc=f"eval {seq.name}", unit="frame", file=sys.stderr)
    for i in iterator:
        try:
            frame = seq[i]
        except DataError as e:          # an unreadable frame costs only itself
            skips.add(i, e)
            continue
        notes: list[str] = []
        lm = map_pipe.local_map(seq, i, notes)
        map_notes += [f"frame {i}: {n}" for n in notes]
        gt_lidar = project_lidar_depth(frame.points_velo, frame.calib)
        gts = {"lidar": gt_lidar, "dense": frame.gt_depth_m}
        crops = {}
        if gt_dir is not None:          # a bad file stops the command (one line); a missing one costs its frame
            gt_file = annotated_depth_file(gt_dir, frame.name)
            if gt_file is None:
                gt_missing.append({"index": i, "name": frame.name})
            else:
                H, W = frame.image.shape[:2]
                gts["annotated"] = read_annotated_depth(gt_file, (W, H))
                gt_scored += 1
                if cfg.depth_gt_crop == "garg":
                    crops["annotated"] = garg_crop_mask(H, W)
        for name, pipe in pipes.items():
            acc = scores[name]
            t0 = time.perf_counter()
            res = pipe.process(seq, i, local_map=lm, frame=frame)
            acc.ms.append((time.perf_counter() - t0) * 1e3)
            if name != "ef2+refine":        # F_refine moves points, not the depth image: no 2D cells
                acc.add_depth(res.depth_m, gts, res.mask.depth_m <= 0, crops)
            if lm is None:
                continue
            cloud = res.pl_tilde_velo if res.pl_tilde_velo is not None else res.pl_hat_velo
            c = cloud_metrics(cloud, lm.points_velo, cloud_cfg, frame.calib, compute_emd=not cfg.no_emd)
            acc.emd.append(c.emd_m)
            acc.efs.append(c.efs_m2)
            if res.pl_tilde_velo is not None:
                ch = cloud_metrics(res.pl_hat_velo, lm.points_velo, cloud_cfg, frame.calib,
                                   compute_emd=not cfg.no_emd)
                acc.emd_hat.append(ch.emd_m)
                acc.efs_hat.append(ch.efs_m2)
                errs = (res.errors_tilde if res.errors_tilde is not None
                        else point_errors(cloud, lm.points_velo, max_range_m=lm.crop_radius_m))
                lt, ma = label_points(errs, cloud, res.pl_uv, res.band_score > pcfg.diagnostics.band_rel_residual,
                                      pcfg.diagnostics)
            else:
                lt, ma = res.long_tail, res.misaligned
            if len(cloud):
                acc.long_tail.append(float(lt.mean()))
                acc.misaligned.append(float(ma.mean()))
            for n_ in res.notes:
                if n_ not in results[name].notes:
                    results[name].notes.append(n_)

    skips.require_some(len(frames) - skips.count, seq.data_dir)
    for name, acc in scores.items():
        acc.into(results[name])
    depth_gt = None
    if gt_dir is not None:
        if gt_missing:
            names = ", ".join(m["name"] for m in gt_missing[:10]) + (", ..." if len(gt_missing) > 10 else "")
            logger.warning("eval %s: no annotated depth in %s for %d of %d frames (%s); the annotated-depth table "
                           "scores the other %d", seq.name, gt_dir, len(gt_missing), gt_scored + len(gt_missing),
                           names, gt_scored)
        depth_gt = {"root": str(cfg.depth_gt_root), "dir": str(gt_dir), "crop": cfg.depth_gt_crop,
                    "num_frames": gt_scored, "missing_frames": gt_missing}
    return {
        "sequence": seq.name,
        "data_root": str(root),
        "layout": seq.layout,
        "synthetic": bool(seq.is_synthetic),
        "frames": [frames[0], frames[-1] + 1],
        "frame_selection": cfg.frames or ":",
        "num_frames": len(frames),
        "num_evaluated": len(frames) - skips.count,
        "num_skipped": skips.count,
        "skipped_frames": skips.as_json(),
        "laser_source": cfg.laser_source,
        "pose_source": cfg.pose_source,
        "sensor_config": None if sensor is None else {"path": str(cfg.sensor_config), **sensor.as_json()},
        "cloud_protocol": asdict(cloud_cfg),
        "depth_protocol": {"min_depth_m": MIN_DEPTH_M, "max_depth_m": MAX_DEPTH_M, "lidar_crop": "none",
                           "dense_crop": "none", "annotated_crop": cfg.depth_gt_crop if gt_dir is not None else None},
        "depth_gt": depth_gt,
        "map_notes": sorted(set(n.split(": ", 1)[1] for n in map_notes)) if map_notes else [],
        "rows": [asdict(results[s.name]) for s in specs],
    }


def _fmt(v: float | None, digits: int = 3) -> str:
    return "NA" if v is None else f"{v:.{digits}f}"


def _skipped_text(result: dict) -> str:
    """``", 1 skipped as unreadable: 4"`` for the table's title (empty when none was)."""
    skipped = result.get("skipped_frames") or []
    if not skipped:
        return ""
    return f", {len(skipped)} skipped as unreadable: " + ", ".join(str(s["index"]) for s in skipped[:20])


def markdown(result: dict) -> str:
    """The tables of ``result`` as Markdown."""
    rows = result["rows"]
    lines = [f"# Ablation on {result['sequence']} ({result['layout']}"
             f"{', synthetic' if result['synthetic'] else ''}), "
             f"frames {result.get('frame_selection') or '{}:{}'.format(*result['frames'])} "
             f"({result['num_frames']} frames{_skipped_text(result)})", ""]
    cp = result["cloud_protocol"]
    lines.append(f"3D protocol: crop x {cp['x_min_m']:g}..{cp['x_max_m']:g} m, |y| <= {cp['y_abs_max_m']:g} m, "
                 f"z {cp['z_min_m']:g}..{cp['z_max_m']:g} m{' + camera frustum' if cp['frustum'] else ''}; "
                 f"EMD exact on {cp['num_points']} points after {cp['emd_voxel_m']} m voxels, mean of "
                 f"{cp['emd_draws']} draws (mean matched distance, m); EFS = PCL fitness score (m^2). "
                 f"Map_t poses: {result['pose_source']}.")
    dp = result.get("depth_protocol") or {"min_depth_m": MIN_DEPTH_M, "max_depth_m": MAX_DEPTH_M}
    rng = f"{dp['min_depth_m']:g} < d < {dp['max_depth_m']:g} m"
    gt = result.get("depth_gt")
    ann_crop = "Garg crop" if gt and gt["crop"] == "garg" else "no crop"
    lines += ["", f"2D protocol: Eigen metrics over the ground-truth pixels with {rng} (Monodepth2's range; "
                  "predictions clipped to it), means over frames; projected LiDAR: the frame's scan, nearest return "
                  "per pixel, no crop" + (f"; KITTI annotated depth: {ann_crop}" if gt else "") + "."]
    lines.append("")
    head = "| row | AbsRel | SqRel | RMSE | RMSE log | d<1.25 | d<1.25^2 | d<1.25^3 |"
    sep = "|---|" + "---|" * 7

    def metric_cells(m: dict | None) -> str:
        if m is None:
            return " NA |" * 7
        return "".join(f" {m[k]:.3f} |" for k in METRIC_NAMES)

    def table(key: str, title: str) -> list[str]:
        out = ["", f"## {title}", "", head, sep]
        return out + [f"| {r['name']} |{metric_cells(r['metrics_2d'].get(key))}" for r in rows if not r["skipped"]]

    lines += [f"## Table I: metric depth vs projected LiDAR (all GT pixels, {rng}, no crop); 3D vs Map_t", "",
              head + " EMD (m) | EFS (m^2) | long tail % | misaligned % | ms/frame | checkpoint |",
              sep + "---|" * 6]
    for r in rows:
        ck = r["checkpoint"] or "(no network)"
        if r["refine_checkpoint"]:
            ck += f" + {r['refine_checkpoint']}"
        if r["skipped"]:
            lines.append(f"| {r['name']} |" + " - |" * 12 + f" skipped: {r['skipped']} |")
            continue
        m = r["metrics_2d"].get("lidar/all/metric")
        lt = None if r["long_tail_frac"] is None else 100 * r["long_tail_frac"]
        ma = None if r["misaligned_frac"] is None else 100 * r["misaligned_frac"]
        lines.append(f"| {r['name']} |{metric_cells(m)} {_fmt(r['emd_m'])} | {_fmt(r['efs_m2'], 4)} | "
                     f"{_fmt(lt, 1)} | {_fmt(ma, 1)} | {_fmt(r['ms_per_frame'], 0)} | {ck} |")
    if gt:
        missing = gt["missing_frames"]
        frames_text = f"{gt['num_frames']} frames" + (
            f"; none for {len(missing)}: " + ", ".join(m["name"] for m in missing[:20]) if missing else "")
        lines += table("annotated/all/metric", f"metric depth vs KITTI annotated depth (data_depth_annotated, all GT "
                                               f"pixels, {rng}, {ann_crop}; {frames_text})")
    titles = {"lidar/all/median": "median-scaled vs projected LiDAR (all GT pixels)",
              "lidar/outside_mask/metric": "metric depth vs projected LiDAR, outside the 3D-Mask",
              "lidar/outside_mask/median": "median-scaled vs projected LiDAR, outside the 3D-Mask",
              "dense/all/metric": "metric depth vs dense ground-truth depth (all pixels)",
              "dense/all/median": "median-scaled vs dense ground-truth depth (all pixels)",
              "dense/outside_mask/metric": "metric depth vs dense ground-truth depth, outside the 3D-Mask",
              "dense/outside_mask/median": "median-scaled vs dense ground-truth depth, outside the 3D-Mask",
              "lidar/inside_mask/metric": "metric depth vs projected LiDAR, inside the 3D-Mask (where F_est is given "
                                          "the laser's depth)",
              "dense/inside_mask/metric": "metric depth vs dense ground-truth depth, inside the 3D-Mask"}
    if gt:
        titles |= {"annotated/all/median": f"median-scaled vs KITTI annotated depth ({ann_crop})",
                   "annotated/outside_mask/metric": f"metric depth vs KITTI annotated depth, outside the 3D-Mask "
                                                    f"({ann_crop})"}
    for key, title in titles.items():
        if key.startswith("dense") and not result["synthetic"]:
            continue
        lines += table(key, title)
    refine = [r for r in rows if r["name"] == "ef2+refine" and not r["skipped"]]
    if refine:
        r = refine[0]
        lines += ["", f"ef2+refine: hat PL_t EMD {_fmt(r['emd_hat_m'])} m / EFS {_fmt(r['efs_hat_m2'], 4)} m^2 -> "
                      f"tilde PL_t EMD {_fmt(r['emd_m'])} m / EFS {_fmt(r['efs_m2'], 4)} m^2 "
                      f"(2D metrics NA: F_refine moves points, not the depth image)."]
    if result["map_notes"]:
        lines += ["", "Map_t notes: " + "; ".join(result["map_notes"])]
    notes = [(r["name"], n) for r in rows for n in r["notes"]]
    if notes:
        lines += ["", "Notes:"] + [f"- {name}: {n}" for name, n in notes[:20]]
    return "\n".join(lines)


def main(argv: list[str], prog: str = "fusionmapping eval") -> int:
    cfg = tyro.cli(EvalConfig, args=argv, prog=prog)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s", stream=sys.stderr)
    if cfg.output is not None:
        check_output_file(cfg.output, need_bytes=1_000_000, what="--output file")
    if cfg.sensor_config is not None:
        from ..sensor_config import load_sensor_config

        load_sensor_config(cfg.sensor_config)   # a bad file is refused before any work
    result = evaluate(cfg)
    print(json.dumps(result) if cfg.json else markdown(result), flush=True)   # before --output: never lost
    if cfg.output is not None:
        atomic_write_json(cfg.output, result)
    return 0
