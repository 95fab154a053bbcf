"""``fusionmapping bench`` rows of the pipeline: F_refine at full resolution, whole-pipeline sweeps,
the Map_t nearest-point search (pykdtree against cKDTree) and the EMD / EFS metrics.

Listed in :data:`fusionmapping.evaluation.bench.STAGE_MODULES`; :func:`bench_stages` returns the rows.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch

from ..data.mask import build_mask
from ..data.types import LaserScan
from ..errors import ConfigError
from ..knn import KnnIndex
from ..pipeline import (
    Pipeline,
    PipelineConfig,
    backproject_depth,
    default_depth_checkpoint,
    default_refine_checkpoint,
    laser_only_depth,
)


def _bench_nets(ctx, size: tuple[int, int] | None = None):
    """(depth net, refine net, description) for the bench: the shipped ef2 weights at their own
    resolution, or, when ``size`` differs, the same weights run at ``size`` (F_est is fully
    convolutional: the cost is that of a network trained at ``size``, and its predictions, unlike
    fresh weights', have the error distribution of a trained network, which the map searches'
    cost depends on); a fresh ResNet-18 ef2 when nothing is shipped."""
    from ..checkpoint import load_checkpoint
    from ..models.depth import DepthNetConfig, FusionDepthNet
    from ..models.refine import load_refine_checkpoint

    def make():
        d_path, r_path = default_depth_checkpoint("ef2"), default_refine_checkpoint("ef2")
        ckpt = load_checkpoint(d_path) if d_path.is_file() else None
        h, w = size or ((ckpt.model_config["height"], ckpt.model_config["width"]) if ckpt else (192, 640))
        cfg = DepthNetConfig.from_dict({**(ckpt.model_config if ckpt else {"fusion": "ef2"}), "height": h, "width": w})
        depth = FusionDepthNet(cfg)
        if ckpt is not None:
            depth.load_state_dict(ckpt.model_state)
            what = f"shipped {d_path.name}" + (f" run at {h}x{w}" if size else "")
        else:
            what = f"{cfg.fusion} {cfg.encoder} x{cfg.width_mult:g} at {h}x{w}, fresh weights"
        depth = depth.eval().to(memory_format=torch.channels_last).fold_batchnorm()   # as Pipeline.from_checkpoints
        if r_path.is_file():
            refine = load_refine_checkpoint(r_path)[0]
            what += f" + shipped {r_path.name}"
        else:
            from ..models.refine import RefineNet

            refine = RefineNet().eval()
            what += " + F_refine (default widths, fresh weights)"
        return depth, refine, what

    return ctx.memo(f"fm_nets_{size}", make)


def _bench_hat(ctx) -> tuple[np.ndarray, np.ndarray, LaserScan]:
    """Full-resolution hat PL_t (stride 1, laser-only depth: no network needed), its pixels and
    the laser scan."""
    def make():
        pipe = Pipeline.laser_only(PipelineConfig(compute_metrics=False))
        frame = ctx.frame()
        laser = pipe.laser_scan(frame, ctx.sequence, [])
        depth = laser_only_depth(build_mask(laser, frame.calib).depth_m, frame.calib, pipe.ground_plane(ctx.sequence, laser))
        return (*backproject_depth(depth, frame.calib, stride=1), laser)
    return ctx.memo("fm_hat_full", make)


def _bench_refine(ctx):
    from ..models.refine import refine_points

    pl, uv, laser = _bench_hat(ctx)
    refine = _bench_nets(ctx)[1]
    return lambda: refine_points(refine, pl, laser.points_velo, laser_plane_z_m=laser.plane_z_velo_m,
                                 pixel_uv=uv, stride=1)


def _bench_pipeline(size: tuple[int, int] | None, prior_resolution: str = "image", overlap: bool = True):
    """A sweep: every call processes the next frame of a 10-frame window around the bench frame
    (as the viewer and the recorder do), so per-sequence state (odometry, cached scans) is what a
    real run has, not a re-run of one frame. ``size`` None: the shipped weights as they are."""
    def setup(ctx):
        depth, refine, _ = _bench_nets(ctx, size)
        pipe = Pipeline(depth, refine, config=PipelineConfig(compute_metrics=False, prior_resolution=prior_resolution,
                                                             overlap=overlap))
        n = len(ctx.sequence)
        start = max(0, min(ctx.frame_index - 5, n - 10))
        frames = itertools.cycle(range(start, min(n, start + 10)))
        return lambda: pipe.process(ctx.sequence, next(frames))
    return setup


def _bench_cloud_metric(which: str):
    def setup(ctx):
        from .metrics import CloudEvalConfig, cloud_metrics, crop_cloud, efs_m2

        pl, _, _ = _bench_hat(ctx)
        lm = Pipeline.laser_only(PipelineConfig(compute_metrics=False)).local_map(ctx.sequence, ctx.frame_index, [])
        if lm is None:
            raise ConfigError("no Map_t for this frame (odometry unavailable)")
        calib, cfg = ctx.frame().calib, CloudEvalConfig()
        if which == "emd":
            return lambda: cloud_metrics(pl, lm.points_velo, cfg, calib, compute_emd=True)
        return lambda: efs_m2(crop_cloud(pl, cfg, calib), crop_cloud(lm.points_velo, cfg, calib))
    return setup


def _bench_map_errors(library: str):
    """Nearest-Map_t errors of a stride-4 hat PL_t: index build + query, cKDTree vs pykdtree."""
    def setup(ctx):
        from .diagnostics import crop_map_to_view

        def make():
            pl, uv, _ = _bench_hat(ctx)
            keep = (uv[:, 0] % 4 == 0) & (uv[:, 1] % 4 == 0)
            lm = Pipeline.laser_only(PipelineConfig(compute_metrics=False)).local_map(ctx.sequence, ctx.frame_index, [])
            if lm is None:
                raise ConfigError("no Map_t for this frame (odometry unavailable)")
            return pl[keep], crop_map_to_view(lm.points_velo, ctx.frame().calib)

        pl, near = ctx.memo("fm_map_errors", make)
        if library == "ckdtree":
            from scipy.spatial import cKDTree

            p64, m64 = pl.astype(np.float64), near.astype(np.float64)
            return lambda: cKDTree(m64, balanced_tree=False, compact_nodes=False).query(p64, k=1, workers=-1)
        return lambda: KnnIndex(near).query(pl, 1)
    return setup


def bench_stages() -> list[dict]:
    """Benchmark rows of this module as keyword arguments of
    :func:`fusionmapping.evaluation.bench.register_stage` (``for kw in bench_stages(): register_stage(**kw)``)."""
    return [
        dict(name="f_refine_full_res", setup=_bench_refine, unit="frame",
             description="F_refine (features + MLPs) on a full-resolution hat PL_t (every pixel)"),
        dict(name="pipeline_192x640", setup=_bench_pipeline((192, 640)), unit="frame",
             description="Pipeline.process sweeping 10 frames, F_est at 192x640 (the shipped ef2 weights, run at that size): "
                         "load, laser, mask, F_est, back-projection (stride 4), F_refine, Map_t, diagnostics "
                         "(no metrics)"),
        dict(name="pipeline_shipped", setup=_bench_pipeline(None), unit="frame",
             description="the same with the shipped ef2 + F_refine weights at their own resolution (what "
                         "fm-viewer runs)"),
        dict(name="pipeline_shipped_in_line", setup=_bench_pipeline(None, overlap=False), unit="frame",
             description="the same with every stage in line (PipelineConfig.overlap=False; pipeline_shipped builds "
                         "Map_t on a worker thread while F_est runs): each sub-stage's time is its own"),
        dict(name="pipeline_shipped_prior_network", setup=_bench_pipeline(None, "network"), unit="frame",
             description="the same, the laser prior's correction applied at network resolution "
                         "(PipelineConfig.prior_resolution='network'; pipeline_shipped applies it at the image's)"),
        dict(name="map_errors_ckdtree", setup=_bench_map_errors("ckdtree"), unit="frame",
             description="nearest Map_t point (in view) of a stride-4 hat PL_t: scipy cKDTree build + query"),
        dict(name="map_errors_pykdtree", setup=_bench_map_errors("pykdtree"), unit="frame",
             description="the same through fusionmapping.knn.KnnIndex (pykdtree, float32)"),
        dict(name="emd_per_frame", setup=_bench_cloud_metric("emd"), unit="frame",
             description="EMD + EFS of one full-resolution cloud vs Map_t (crop, 0.2 m voxels, 1024-point Hungarian)"),
        dict(name="efs_per_frame", setup=_bench_cloud_metric("efs"), unit="frame",
             description="EFS (PCL fitness score) of one full-resolution cloud vs Map_t (crop + KD-tree)"),
    ]
