"""``fusionmapping train-refine``: train F_refine behind a frozen F_est (paper Eq. 8-12).

::

    fusionmapping train-refine --depth-ckpt fusionmapping/weights/depth_ef2.pt --steps 3000 \\
        --run-dir sessions/train-refine-ef2
    fusionmapping train-refine --run-dir sessions/train-refine-ef2 --resume      # the run's saved options
    torchrun --standalone --nproc-per-node 2 -m fusionmapping.cli train-refine ...   # DDP (gloo on CPU)

Data: every training frame is passed once through the frozen depth network (the same stages as
:class:`fusionmapping.pipeline.Pipeline`: laser scan, 3D-Mask at network resolution, F_est,
disparity upsampled to the image, back-projection with ``--stride``) to give hat PL_t, and
Map_t is merged from the last ``num_scans`` LiDAR scans with odometry (or ground-truth)
poses. The F_refine features of hat PL_t are computed once and kept. Each step takes
``frames-per-step`` frames (a stateless seeded walk, so ``--resume`` sees the batches an
uninterrupted run would) and ``points-per-frame`` random points of each, and minimises the mean
squared distance of the refined points to their nearest Map_t point (Eq. 12).

Supervised points: Map_t can only supervise what the LiDAR sees. Points farther than the map's
crop radius, and points above the LiDAR's vertical field of view (elevation from the sensor
above the map's 99.5th-percentile elevation plus ``fov_margin_deg``: upper facades, tree tops)
have no map counterpart; pulling them onto the nearest map point would flatten correct
geometry. Their target is their own position instead (weight ``unsupervised_weight``, 0 leaves
them out): where the map says nothing, F_refine learns to leave points alone.

Loss form (``--loss``): ``point`` is Eq. 12 as written. The default ``plane`` keeps only the
component of ``tilde p - Map_t(j*)`` along the normal of the map at ``j*`` (point-to-plane, as in
ICP), plus ``offset_weight * |tilde p - hat p|^2``. Why: Map_t is a few LiDAR scans, i.e. rings
on the ground about a metre apart at 20 m; with the point-to-point form, pseudo-LiDAR lying
correctly on the road between two rings lowers its loss by sliding onto a ring (EFS falls while
the cloud's geometry, and EMD, get worse). Point-to-plane is indifferent to sliding along the
surface and the small offset penalty then keeps such points in place.

Run folder: ``config.json`` (resolved config), ``run.json`` (loss at identity and after
training on a fixed evaluation sample, timings, world size) and ``checkpoints/last.pt``
(atomic, carries the model config, the optimizer state, the step and the depth checkpoint's
variant and resolution, which the pipeline checks).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..checkpoint_paths import checkpoint_path
from ..data.localmap import LocalMapConfig, build_local_map
from ..defaults import MAP_MARGIN_PX, MAX_DEPTH_M, PSEUDO_LIDAR_STRIDE
from ..errors import ConfigError, DataError, FusionMappingError
from ..evaluation.diagnostics import crop_map_to_view
from ..io import atomic_write_json
from ..models.refine import (
    REFINE_CHECKPOINT_KIND,
    RefineConfig,
    RefineNet,
    compute_features,
    map_normals,
    refine_loss,
    save_refine_checkpoint,
)
from .common import (
    DataConfig,
    Precision,
    autocast,
    barrier,
    batch_indices,
    init_distributed,
    jsonable,
    open_run,
    open_training_sources,
    parse_train_cli,
    replicas_in_sync,
    run_folder,
    seed_everything,
    step_decay_lr,
)
from .memory import steady_malloc
from .sources import sample_probabilities

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainRefineConfig:
    """Train the refinement network F_refine on the output of a frozen depth checkpoint."""

    depth_ckpt: Path = checkpoint_path("depth", "ef2")
    """Frozen F_est whose hat PL_t is refined (default: the shipped ef2 weights)."""
    model: RefineConfig = field(default_factory=RefineConfig)
    data: DataConfig = field(default_factory=DataConfig)
    local_map: LocalMapConfig = field(default_factory=LocalMapConfig)
    """Map_t: scans merged, crop radius, voxel size."""
    run_dir: Path | None = None
    """Run folder; None: ``sessions/train-refine-<depth variant>``."""
    resume: bool = False
    """Continue from ``<run-dir>/checkpoints/last.pt``."""
    steps: int = 2000
    """Total optimiser steps."""
    frames_per_step: int = 2
    """Frames per step and process."""
    points_per_frame: int = 4096
    """Random hat PL_t points per frame and step."""
    lr: float = 1e-3
    """Adam learning rate (decayed x0.1 after 75 % of the steps)."""
    stride: int = PSEUDO_LIDAR_STRIDE
    """Pixel stride of hat PL_t for training (default 4: ~29k points per KITTI-sized frame)."""
    max_depth_m: float = MAX_DEPTH_M
    """Pseudo-LiDAR depth cap."""
    loss: Literal["point", "plane", "ray"] = "plane"
    """``point``: Eq. 12 as written (squared distance to the nearest Map_t point); ``plane``: its
    component along that point's normal (see the module docstring); ``ray``: squared distance to
    the Map_t point *along the point's camera ray* (Map_t projected into image 2, nearest return per
    pixel, the nearest projected pixel within ``ray_radius_px``), the correspondence a depth error
    calls for; points without such a map pixel get the identity target."""
    ray_radius_px: float = 4.0
    """``ray`` loss: a hat point takes the Map_t depth of the nearest pixel with a projected Map_t
    return within this many pixels of its own (else it has no ray target)."""
    ray_min_height_m: float | None = None
    """``ray`` loss: points (or their ray targets) less than this above the ground get the
    point-to-plane loss instead: on the road seen at grazing angles the LiDAR rings are several
    pixels apart, so the nearest projected ring is a poor depth. None: ray targets everywhere."""
    tangential_weight: float = 0.0
    """``plane`` loss: weight of the tangential rest of the squared distance."""
    offset_weight: float = 0.1
    """Weight of ``|tilde p - hat p|^2`` over all sampled points (move only where it pays)."""
    normal_radius_m: float = 1.0
    """Neighbourhood radius of the Map_t normals (``plane`` loss)."""
    loss_max_dist_m: float | None = None
    """Leave out points whose nearest Map_t point is farther than this (None: keep all)."""
    map_margin_px: float = MAP_MARGIN_PX
    """Map_t is cut to the camera frustum widened by this many pixels (as the pipeline's
    diagnostics do, see ``DiagnosticsConfig.map_margin_px``)."""
    fov_margin_deg: float = 0.5
    """Points more than this above the LiDAR's vertical field of view are not supervised."""
    coverage_weight: float = 0.0
    """Weight of the reverse (coverage) term: as many in-view Map_t points as sampled hat points,
    each to its nearest refined point. Eq. 12 alone lets refined points collapse onto the nearest
    map surface; with this term the pair is a Chamfer distance (0: the paper's one-sided loss)."""
    assign_weight: float = 0.0
    """Weight of the transport term: Eq. 12 with ``W_ij`` from an exact one-to-one matching (scipy)
    of ``assign_points`` refined points in the 3D-metric crop to as many 0.2 m Map_t voxels, points
    drawn as the EMD sample draws them. A matching, unlike the nearest point, cannot collapse. 0: off."""
    assign_points: int = 256
    """Points per frame and step of the transport term."""
    unsupervised_weight: float = 1.0
    """Weight of the identity target of unsupervised points (0: leave them out of the loss)."""
    checkpoint_every: int = 250
    """Write ``checkpoints/last.pt`` every N steps and at the end."""
    eval_points: int = 20000
    """Size of the fixed sample the identity / trained losses are reported on."""
    seed: int = 0
    """Seed of the initialisation and of the sample walk."""
    threads: int | None = None
    """torch CPU threads per process."""
    precision: Precision = "float32"
    """``bf16``: F_refine's MLPs under torch.autocast to bfloat16 (float32 master weights; the
    offsets are added to hat PL_t and the loss computed in float32:
    :func:`~fusionmapping.train.common.autocast`). Part of the recipe: a resumed run keeps it."""
    progress: bool = True
    """Progress bar (rank 0)."""

    def __post_init__(self) -> None:
        if min(self.steps, self.frames_per_step, self.points_per_frame, self.checkpoint_every, self.stride) < 1:
            raise ConfigError("steps, frames_per_step, points_per_frame, checkpoint_every and stride must be positive")
        if self.lr <= 0:
            raise ConfigError(f"lr must be positive, got {self.lr}")


_RESUME_MUST_MATCH = ("model", "data", "local_map", "frames_per_step", "points_per_frame", "lr", "stride",
                      "max_depth_m", "map_margin_px", "loss_max_dist_m", "fov_margin_deg",
                      "unsupervised_weight", "coverage_weight", "loss", "tangential_weight", "offset_weight",
                      "normal_radius_m", "seed",
                      "ray_radius_px", "ray_min_height_m", "assign_weight", "assign_points", "precision")


@dataclass
class RefineFrame:
    """One training frame, prepared once: hat PL_t, its features, Map_t."""

    index: int
    pl_hat: torch.Tensor
    """(N, 3) float32 hat PL_t points within the map's crop radius."""
    supervised: torch.Tensor
    """(N,) bool: inside the LiDAR's vertical field of view (Map_t can supervise them)."""
    f_xy: torch.Tensor
    f_z: torch.Tensor
    map_points: torch.Tensor
    """(M, 3) float32 Map_t."""
    map_tree: cKDTree
    map_normals: torch.Tensor | None = None
    """(M, 3) float32 unit normals of Map_t (``plane`` loss)."""
    map_in_reach: np.ndarray | None = None
    """Indices of the Map_t points within the crop radius (the ``coverage_weight`` term)."""
    ray_target: torch.Tensor | None = None
    """(N, 3) float32 ``ray`` loss target of each point: its pixel lifted at the Map_t depth."""
    has_ray_target: torch.Tensor | None = None
    """(N,) bool: the point has a ray target (a projected Map_t return near its pixel)."""
    assign_map: np.ndarray | None = None
    """(V, 3) float32 Map_t in the 3D-metric crop, one point per 0.2 m voxel (transport term)."""
    assign_w: np.ndarray | None = None
    """(N,) float64 sampling weight of each hat point in the transport term (0 outside the crop)."""


@dataclass
class TrainRefineResult:
    run_dir: Path
    checkpoint: Path
    start_step: int
    final_step: int
    losses: list[float]
    identity_loss: float | None = None
    """Eq. 12 on the fixed evaluation sample with no refinement (m^2)."""
    trained_loss: float | None = None
    """The same after training (m^2)."""


def supervised(points: np.ndarray, map_points: np.ndarray, crop_radius_m: float, fov_margin_deg: float) -> np.ndarray:
    """(N,) bool: points Map_t can supervise (inside its crop radius and the LiDAR's vertical FOV)."""
    from ..evaluation.metrics import elevation_deg, fov_top_deg

    keep = np.linalg.norm(points, axis=1) <= crop_radius_m
    if len(map_points):
        keep &= elevation_deg(points) <= fov_top_deg(map_points, fov_margin_deg)
    return keep


def prepare_frames(config: TrainRefineConfig, depth_net, sequence, poses_world_velo: np.ndarray,
                   indices: list[int], report: Callable[[str], None] = logger.info) -> list[RefineFrame]:
    """hat PL_t (frozen F_est), features and Map_t of each training frame."""
    from ..pipeline import Pipeline, PipelineConfig, backproject_depth

    if not getattr(sequence, "has_lidar", True):   # a bag with a camera and a planar laser only
        raise DataError(getattr(sequence, "root", None), f"sequence {sequence.name!r} has no 3D LiDAR (PointCloud2) "
                                                         "topic: F_refine trains against Map_t, which needs one")

    pipe = Pipeline(depth_net, None, config=PipelineConfig(laser_source=config.data.laser,
                                                           max_depth_m=config.max_depth_m,
                                                           stride=config.stride))
    frames = []
    for i in indices:
        frame = sequence[i]
        notes: list[str] = []
        laser = pipe.laser_scan(frame, sequence, notes)
        depth = pipe.predict_depth(frame, laser, sequence)
        pl, uv = backproject_depth(depth, frame.calib, stride=config.stride, max_depth_m=config.max_depth_m)
        lm = build_local_map(sequence, i, poses_world_velo, config.local_map)
        if len(lm.points_velo) == 0 or laser.num_hits == 0:
            report(f"frame {i}: skipped ({'empty Map_t' if len(lm.points_velo) == 0 else 'empty laser scan'})")
            continue
        plane_z = laser.plane_z_velo_m if np.isfinite(laser.plane_z_velo_m) else 0.0
        feats = compute_features(pl, laser.points_velo, config.model, laser_plane_z_m=plane_z, pixel_uv=uv,
                                 stride=config.stride)
        inside = np.linalg.norm(pl, axis=1) <= config.local_map.crop_radius_m
        sup = supervised(pl, lm.points_velo, config.local_map.crop_radius_m, config.fov_margin_deg)[inside]
        if sup.sum() <= config.model.k_z:
            report(f"frame {i}: skipped (only {int(sup.sum())} supervised points)")
            continue
        # Map_t in the camera's view, as the pipeline's diagnostics measure errors against it
        # (a map point the camera cannot see explains no pseudo-LiDAR point); far fewer points
        # for the normals and the kd-tree.
        m = crop_map_to_view(lm.points_velo, frame.calib, margin_px=config.map_margin_px,
                             max_depth_m=config.max_depth_m)
        if len(m) <= config.model.k_z:
            report(f"frame {i}: skipped (only {len(m)} Map_t points in the camera's view)")
            continue
        need_normals = config.loss == "plane" or (config.loss == "ray" and config.ray_min_height_m is not None)
        normals = torch.from_numpy(map_normals(m, radius_m=config.normal_radius_m)) if need_normals else None
        ray_t = ray_ok = None
        if config.loss == "ray":
            t, ok = ray_targets(uv[inside], m, frame.calib, config.ray_radius_px)
            if config.ray_min_height_m is not None:
                ground = pipe.ground_plane(sequence, laser)
                p = pl[inside]
                ok &= ((t[:, 2] >= ground.z_at(t) + config.ray_min_height_m)
                       & (p[:, 2] >= ground.z_at(p) + config.ray_min_height_m))
            ray_t, ray_ok = torch.from_numpy(t), torch.from_numpy(ok)
        a_map = a_w = None
        if config.assign_weight > 0:
            a_map, a_w = assign_data(pl[inside], lm.points_velo, frame.calib)
        frames.append(RefineFrame(i, torch.from_numpy(pl[inside]), torch.from_numpy(sup),
                                  torch.from_numpy(feats.f_xy[inside]), torch.from_numpy(feats.f_z[inside]),
                                  torch.from_numpy(m), cKDTree(m, balanced_tree=False, compact_nodes=False),
                                  normals, np.flatnonzero(np.linalg.norm(m, axis=1) <= config.local_map.crop_radius_m),
                                  ray_t, ray_ok, a_map, a_w))
    if not frames:
        raise DataError(getattr(sequence, "root", None), "no usable training frame (all had an empty Map_t, "
                                                         "an empty laser scan or no supervised points)")
    return frames


def ray_targets(pl_uv: np.ndarray, map_velo: np.ndarray, calib, radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """``(targets (N, 3) float32, ok (N,) bool)``: each pixel ``pl_uv`` (N, 2) lifted at the depth
    of the nearest pixel of the projected Map_t (nearest return per pixel) within ``radius_px``."""
    from scipy.ndimage import distance_transform_edt

    from ..evaluation.metrics import project_lidar_depth
    from ..pipeline import lift_pixels

    md = project_lidar_depth(map_velo, calib)
    if not (md > 0).any():
        return np.zeros((len(pl_uv), 3), np.float32), np.zeros(len(pl_uv), bool)
    dist, (iy, ix) = distance_transform_edt(md <= 0, return_indices=True)
    u, v = pl_uv[:, 0], pl_uv[:, 1]
    d = md[iy[v, u], ix[v, u]]
    ok = (dist[v, u] <= radius_px) & (d > 0)
    return lift_pixels(pl_uv, np.where(ok, d, 1.0), calib).astype(np.float32), ok


def assign_data(pl: np.ndarray, map_velo: np.ndarray, calib) -> tuple[np.ndarray, np.ndarray]:
    """Transport-term data of one frame: Map_t cut to the 3D-metric crop and voxelised (V, 3), and
    each hat point's sampling weight (N,): 1 / (hat points in its voxel) inside the crop (the
    lidar-FOV cut included), else 0, so weighted draws follow the voxelised cloud the EMD samples
    (crop and voxel size: :class:`~fusionmapping.evaluation.metrics.CloudEvalConfig`'s)."""
    from ..data.localmap import voxel_downsample
    from ..evaluation.metrics import CloudEvalConfig, crop_cloud, crop_mask, elevation_deg, fov_top_deg

    cfg = CloudEvalConfig()
    voxel_m = cfg.emd_voxel_m
    tgt = crop_cloud(map_velo, cfg, calib)
    w = np.zeros(len(pl))
    if len(tgt) < cfg.min_points:
        return np.zeros((0, 3), np.float32), w
    p = np.asarray(pl, np.float64)
    keep = crop_mask(p, cfg, calib) & (elevation_deg(p) <= fov_top_deg(tgt))
    idx = np.flatnonzero(keep)
    if len(idx):
        key = np.floor(p[idx] / voxel_m).astype(np.int64)
        _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        w[idx] = 1.0 / cnt[inv.ravel()]
    return voxel_downsample(tgt, voxel_m), w


def assign_loss(refined: torch.Tensor, w: np.ndarray, map_vox: np.ndarray, n: int,
                rng: np.random.Generator) -> torch.Tensor:
    """Mean matched distance of up to ``n`` refined points (drawn with weights ``w``) and as many
    map voxels, under the exact one-to-one assignment (the EMD of the 3D metrics, differentiable
    in the refined points for a fixed matching)."""
    from scipy.optimize import linear_sum_assignment

    ok = np.flatnonzero(w > 0)
    m = min(n, len(ok), len(map_vox))
    if m < 16:
        return refined.sum() * 0.0
    pick = rng.choice(ok, size=m, replace=False, p=w[ok] / w[ok].sum())
    tgt = map_vox[rng.choice(len(map_vox), size=m, replace=False)]
    src = refined[torch.from_numpy(pick)]
    cost = torch.cdist(src.detach(), torch.from_numpy(tgt)).numpy()
    r, c = linear_sum_assignment(cost)
    d = src[torch.from_numpy(r)] - torch.from_numpy(tgt[c])
    return torch.sqrt((d ** 2).sum(-1) + 1e-6).mean()


def _sample(frame: RefineFrame, n: int, rng: np.random.Generator) -> np.ndarray:
    return rng.choice(len(frame.pl_hat), size=min(n, len(frame.pl_hat)), replace=False)


def coverage_loss(refined: torch.Tensor, frame: RefineFrame, rng: np.random.Generator) -> torch.Tensor:
    """Mean squared distance from a sample of Map_t (as many points as ``refined``, within the
    crop radius) to the nearest refined point: the reverse half of a Chamfer distance."""
    reach = frame.map_in_reach
    if reach is None or len(reach) == 0 or len(refined) == 0:
        return refined.sum() * 0.0
    pick = reach[rng.choice(len(reach), size=min(len(refined), len(reach)), replace=False)]
    d = torch.cdist(frame.map_points[torch.from_numpy(pick)], refined)          # (m, n)
    return (d.min(dim=1).values ** 2).mean()


def frame_loss(refined: torch.Tensor, hat: torch.Tensor, sup: torch.Tensor, frame: RefineFrame,
               config: TrainRefineConfig, rng: np.random.Generator | None = None, *,
               idx: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 12 (point or point-to-plane form) over the supervised points, the identity target of the
    others, the offset penalty and (``coverage_weight``) the reverse Chamfer term, per point.
    The ``ray`` loss needs ``idx``, the rows of ``frame`` that ``refined`` / ``hat`` are."""
    n = len(refined)
    total = config.offset_weight * ((refined - hat) ** 2).sum(-1).mean() if config.offset_weight > 0 else \
        refined.sum() * 0.0
    if config.loss == "ray":
        if frame.ray_target is None or idx is None:
            raise ValueError("the ray loss needs a frame prepared with loss='ray' and the sample's indices")
        ray = frame.has_ray_target[idx]
        if bool(ray.any()):
            total = total + ((refined[ray] - frame.ray_target[idx][ray]) ** 2).sum(-1).mean() * (float(ray.sum()) / n)
        rest = sup & ~ray if frame.map_normals is not None else torch.zeros_like(ray)
        if bool(rest.any()):                       # ray_min_height_m: point-to-plane where no ray target
            total = total + refine_loss(refined[rest], frame.map_tree, frame.map_points, config.loss_max_dist_m,
                                        map_normals=frame.map_normals,
                                        tangential_weight=config.tangential_weight) * (float(rest.sum()) / n)
        sup = ray | rest
    elif bool(sup.any()):
        total = total + refine_loss(refined[sup], frame.map_tree, frame.map_points, config.loss_max_dist_m,
                                    map_normals=frame.map_normals,
                                    tangential_weight=config.tangential_weight) * (float(sup.sum()) / n)
    free = ~sup
    if config.unsupervised_weight > 0 and bool(free.any()):
        total = total + config.unsupervised_weight * ((refined[free] - hat[free]) ** 2).sum(-1).mean() * (
            float(free.sum()) / n)
    if config.assign_weight > 0 and rng is not None and frame.assign_w is not None and idx is not None:
        total = total + config.assign_weight * assign_loss(refined, frame.assign_w[idx.numpy()], frame.assign_map,
                                                           config.assign_points, rng)
    if config.coverage_weight > 0 and rng is not None:
        total = total + config.coverage_weight * coverage_loss(refined[sup], frame, rng)
    return total


def _eval_loss(model: RefineNet | None, frames: list[RefineFrame], n_total: int, seed: int) -> float:
    """Eq. 12 over supervised points of a fixed sample spread over all frames (identity when
    ``model`` is None)."""
    rng = np.random.default_rng([seed, 10**6])
    per = max(1, n_total // len(frames))
    total, count = 0.0, 0
    with torch.no_grad():
        for fr in frames:
            idx = torch.from_numpy(_sample(fr, per, rng))
            idx = idx[fr.supervised[idx]]
            if len(idx) == 0:
                continue
            p = fr.pl_hat[idx]
            refined = p if model is None else model.refine(p, fr.f_xy[idx], fr.f_z[idx])
            total += float(refine_loss(refined, fr.map_tree, fr.map_points)) * len(idx)
            count += len(idx)
    return total / max(count, 1)


def train_refine(config: TrainRefineConfig, *, sequence=None, poses_world_velo: np.ndarray | None = None,
                 report: Callable[[str], None] = logger.info) -> TrainRefineResult:
    """Run (or resume) F_refine training; ``sequence``/``poses_world_velo`` override the data config."""
    steady_malloc()   # RSS flat over a long run (fusionmapping.train.memory)
    dist = init_distributed("cpu")
    threads_before = torch.get_num_threads()
    try:
        return _train(config, dist, sequence, poses_world_velo, report)
    finally:
        torch.set_num_threads(threads_before)
        if dist.enabled and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


def _train(config: TrainRefineConfig, dist, sequence, poses_velo, report) -> TrainRefineResult:
    from tqdm import tqdm

    from ..models.depth import load_depth_checkpoint

    if config.threads is not None:
        torch.set_num_threads(config.threads)
    seed_everything(config.seed)
    say = report if dist.is_main else (lambda _msg: None)
    depth_net = load_depth_checkpoint(config.depth_ckpt)[0].fold_batchnorm()   # F_est only predicts here
    variant = depth_net.config.fusion
    resolution = [depth_net.config.height, depth_net.config.width]
    run_dir, ckpt_path, ckpt = open_run(config.run_dir, _run_name(variant), resume=config.resume,
                                        kind=REFINE_CHECKPOINT_KIND, config=config, must_match=_RESUME_MUST_MATCH)

    if sequence is None:
        if not dist.is_main:
            barrier(dist)
        sources = [(s.sequence, s.poses_world_cam2 @ s.sequence.calib.T_cam2_velo, s.frames.tolist(), s.spec.weight)
                   for s in open_training_sources(config.data, say)]
        if dist.is_main:
            barrier(dist)
    else:
        if poses_velo is None:
            from .common import camera_poses

            poses_velo = camera_poses(sequence, config.data.poses) @ sequence.calib.T_cam2_velo
        n = len(sequence) if config.data.max_frames is None else min(len(sequence), config.data.max_frames)
        sources = [(sequence, poses_velo, list(range(n)), 1.0)]
    t0 = time.perf_counter()
    per_source = [prepare_frames(config, depth_net, seq, np.asarray(poses), indices, report=say)
                  for seq, poses, indices, _ in sources]
    frames = [f for part in per_source for f in part]
    probabilities = sample_probabilities([w for *_, w in sources], [len(part) for part in per_source])
    prep_s = time.perf_counter() - t0
    names = ", ".join(repr(seq.name) for seq, *_ in sources)
    say(f"prepared {len(frames)} frames of {names} behind {config.depth_ckpt} ({variant}, "
        f"{resolution[0]}x{resolution[1]}): {sum(len(f.pl_hat) for f in frames)} points "
        f"({sum(int(f.supervised.sum()) for f in frames)} supervised by Map_t) in {prep_s:.1f} s")

    model = RefineNet(config.model)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    start = 0
    if ckpt is not None:
        model.load_state_dict(ckpt.model_state)
        if ckpt.optimizer_state is not None:
            optimizer.load_state_dict(ckpt.optimizer_state)
        start = ckpt.step
        say(f"resuming {ckpt_path} at step {start}")
    resolved = dataclasses.asdict(config) | {"run_dir": str(run_dir), "depth_variant": variant,
                                             "depth_resolution": resolution, "world_size": dist.world_size,
                                             "frames_used": [f.index for f in frames]}
    if dist.is_main:
        atomic_write_json(run_dir / "config.json", jsonable(resolved))
    identity_loss = _eval_loss(None, frames, config.eval_points, config.seed)
    net: torch.nn.Module = model
    if dist.enabled:
        net = torch.nn.parallel.DistributedDataParallel(model)

    def save(step: int, loss: float | None) -> None:
        if dist.is_main:
            save_refine_checkpoint(ckpt_path, model, step=step, optimizer_state=optimizer.state_dict(),
                                   extra={"train_config": jsonable(dataclasses.asdict(config)),
                                          "depth_variant": variant, "depth_resolution": resolution,
                                          "depth_checkpoint": str(config.depth_ckpt), "loss": loss,
                                          "world_size": dist.world_size})

    schedule = dict(num_samples=len(frames), batch_size=config.frames_per_step, world_size=dist.world_size,
                    seed=config.seed, probabilities=probabilities)
    losses: list[float] = []
    step, last = start, None
    bar = tqdm(total=config.steps, initial=start, unit="step", dynamic_ncols=True, desc=f"train-refine {variant}",
               disable=not (config.progress and dist.is_main))
    net.train()
    t_start = time.perf_counter()
    while step < config.steps:
        lr = step_decay_lr(config.lr, step, config.steps)
        for g in optimizer.param_groups:
            g["lr"] = lr
        rng = np.random.default_rng([config.seed, step, dist.rank])
        picks = [frames[k] for k in batch_indices(step, dist.rank, **schedule)]
        idxs = [torch.from_numpy(_sample(fr, config.points_per_frame, rng)) for fr in picks]
        p = torch.cat([fr.pl_hat[i] for fr, i in zip(picks, idxs)])             # (n, 3) hat PL_t
        with autocast(dist.device, config.precision):
            offsets = net(torch.cat([fr.f_xy[i] for fr, i in zip(picks, idxs)]),
                          torch.cat([fr.f_z[i] for fr, i in zip(picks, idxs)]))  # (n, 3) metres
        refined = p + offsets.float()                                            # (n, 3) tilde PL_t
        sizes = [len(i) for i in idxs]
        total = sum(frame_loss(r, h, fr.supervised[i], fr, config, rng, idx=i) for r, h, fr, i in
                    zip(torch.split(refined, sizes), torch.split(p, sizes), picks, idxs)) / len(picks)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        loss = float(total.detach())
        step += 1
        last = loss
        if not math.isfinite(loss):
            raise FusionMappingError(f"training diverged at step {step}: loss {loss} (try a lower --lr); "
                                     f"last good checkpoint: {ckpt_path}")
        losses.append(loss)
        bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
        bar.update(1)
        if step % config.checkpoint_every == 0 and step < config.steps:
            save(step, loss)
    bar.close()
    elapsed = time.perf_counter() - t_start
    if step > start or ckpt is None:
        save(step, last)
    else:
        # nothing left to train (resuming a finished run): the checkpoint stays as it is, and the
        # loss reported is the one it recorded (as train-depth does)
        last = ckpt.extra.get("loss")
        say(f"nothing to train: the run is already at step {step} of {config.steps}")
    trained_loss = _eval_loss(model.eval(), frames, config.eval_points, config.seed)
    in_sync = replicas_in_sync(model, dist)
    if dist.is_main:
        atomic_write_json(run_dir / "run.json", jsonable({
            "kind": "train-refine", "start_step": start, "final_step": step, "final_loss": last,
            "identity_loss_m2": identity_loss, "trained_loss_m2": trained_loss,
            "depth_checkpoint": str(config.depth_ckpt), "depth_variant": variant,
            "frames": len(frames), "prepare_s": prep_s, "world_size": dist.world_size,
            "ddp_replicas_in_sync": in_sync,
            "steps_per_s": (step - start) / elapsed if elapsed > 0 and step > start else None,
            "torch": torch.__version__, "python": platform.python_version(),
        }))
    say(f"done: step {step}; Eq. 12 on {config.eval_points} fixed points: identity {identity_loss:.4f} m^2 -> "
        f"trained {trained_loss:.4f} m^2; checkpoint {ckpt_path}")
    barrier(dist)
    return TrainRefineResult(run_dir, ckpt_path, start, step, losses, identity_loss, trained_loss)


def _run_name(variant: str) -> str:
    """The run folder's name under ``sessions/`` when ``--run-dir`` is left out (``variant``: the
    depth checkpoint's fusion variant)."""
    return f"train-refine-{variant}"


def _default_run_dir(config: TrainRefineConfig) -> Path:
    """``--run-dir`` when it is left out: named after the variant of ``--depth-ckpt``."""
    if config.run_dir is not None:
        return Path(config.run_dir)
    from ..checkpoint import load_checkpoint

    return run_folder(None, _run_name(str(load_checkpoint(config.depth_ckpt).model_config.get("fusion"))))


def main(argv: list[str], prog: str = "fusionmapping train-refine") -> int:
    config = parse_train_cli(TrainRefineConfig, argv, prog, _default_run_dir)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    result = train_refine(config, report=print)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({"run_dir": str(result.run_dir), "checkpoint": str(result.checkpoint),
                          "final_step": result.final_step, "identity_loss_m2": result.identity_loss,
                          "trained_loss_m2": result.trained_loss}))
    return 0

