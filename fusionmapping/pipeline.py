"""The per-frame pipeline: Frame -> :class:`~fusionmapping.result.FusionResult`.

One object for the viewer, the recorder, the figures and the evaluation::

    pipe = Pipeline.from_checkpoints(depth_ckpt="shipped", refine_ckpt="shipped")
    result = pipe.process(sequence, index)       # FusionResult
    fm.save_bin("pl.bin", result.pl_tilde_velo)  # KITTI .bin (x, y, z, intensity): fusionmapping.cloud_io

:meth:`Pipeline.process` reads as the table of contents of the paper's Fig. 2:

1. load the frame;
2. 2D laser scan L_t (a real planar laser's scan where the frame has one, a bag's LaserScan;
   the synthetic native scan when ``laser_source="native"``; else sliced out of the Velodyne
   scan: :func:`~fusionmapping.data.laser.own_laser_scan`);
3. 3D-Mask at image resolution (returned) and at network resolution (fed to F_est);
4. F_est at network resolution, disparity upsampled bilinearly to the image size; a network
   with the laser prior gets the laser-only depth at network resolution, and its correction,
   upsampled, is applied to the laser-only depth at the image's resolution
   (``PipelineConfig.prior_resolution``); with ``PipelineConfig.keep_laser_depth`` the pixels
   of the 3D-Mask then take the mask's depth;
   the ``laser-only`` variant (no network) instead fills the image from the 3D-Mask plus a
   ground plane at the platform height (see :func:`laser_only_depth`);
5. back-projection to hat PL_t in the Velodyne frame (every ``stride``-th pixel, default 4,
   depth capped at ``max_depth_m``);
6. F_refine -> tilde PL_t (when a refine checkpoint is loaded; Eq. 9's neighbours from the
   pixel grid, :func:`fusionmapping.knn.grid_neighbours`);
7. Map_t from LiDAR-odometry poses (computed once per sequence and kept; scans cached), and
   the part of it in the camera's view with a kd-tree over it;
8. per-point errors against that part of Map_t (for points within its crop radius), the
   discontinuity band of the prediction and the long-tail / misaligned labels
   (:mod:`fusionmapping.evaluation.diagnostics`);
9. frame metrics: Eigen metrics against the frame's projected LiDAR (metric depth, all GT
   pixels) and EMD / EFS of hat and tilde PL_t against Map_t (:mod:`fusionmapping.evaluation.metrics`).

Step 7 needs nothing from steps 2-6, so it runs on a worker thread while F_est runs, and hat
PL_t's errors while F_refine runs (:data:`TIMED_STAGES`): on two cores F_est and F_refine leave
much of the second one idle.

Fallbacks never raise; they are written to ``FusionResult.notes``: empty laser scan or 3D-Mask
(F_est runs with an all-zero mask, F_refine is the identity), no Map_t (no poses, or the map
is empty: errors, labels and 3D metrics are left out), a frame near the start of the sequence
(Map_t built from fewer scans), native laser asked for but absent (extracted instead).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Literal

import numpy as np
import torch
import torch.nn.functional as F

from .checkpoint_paths import LASER_ONLY, WEIGHTS_DIR, checkpoint_path
from .data.laser import GroundPlane, LaserConfig, extract_laser_scan, ground_plane_velo, laser_config_for, own_laser_scan
from .data.laser_prior import laser_only_depth
from .data.localmap import LocalMapConfig, build_local_map
from .data.mask import MaskConfig, build_mask
from .data.types import Calibration, Frame, LaserScan, LocalMap, Sequence
from .defaults import MAX_DEPTH_M, MIN_PSEUDO_LIDAR_DEPTH_M, PSEUDO_LIDAR_STRIDE
from .errors import CheckpointError, ConfigError, DataError
from .evaluation.diagnostics import DiagnosticsConfig, band_score, crop_map_to_view, label_points, point_errors
from .evaluation.metrics import METRIC_NAMES, CloudEvalConfig, cloud_metrics, depth_metrics, project_lidar_depth
from .geometry import backproject_pixels, transform_points
from .knn import KnnIndex
from .odometry.kiss import OdometryConfig, load_or_run_odometry, recorded_poses
from .result import FrameMetrics, FusionResult

logger = logging.getLogger(__name__)

_WORKER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fm-pipeline")
"""The thread :meth:`Pipeline.process` builds Map_t on while F_est runs (shared by every pipeline:
its jobs are short and never wait on each other)."""


NO_LIDAR_NOTE = "no 3D LiDAR (PointCloud2) in this sequence: no Map_t, so no per-point errors, labels or 3D metrics"
"""What a sequence without a 3D LiDAR (a bag with a camera and a planar laser) gets instead of Map_t."""


def default_depth_checkpoint(variant: str) -> Path:
    """Path of the shipped depth checkpoint of a fusion variant."""
    return checkpoint_path("depth", variant)


def default_refine_checkpoint(variant: str = "ef2") -> Path:
    """Path of the shipped F_refine checkpoint trained behind ``variant``."""
    return checkpoint_path("refine", variant)


@dataclass(frozen=True)
class PipelineConfig:
    """Everything the per-frame pipeline needs besides the checkpoints."""

    laser_source: Literal["extracted", "native"] = "extracted"
    """``extracted``: slice the Velodyne scan at the laser plane (what F_est is trained with);
    ``native``: the frame's own planar scan where it has one (synthetic), else extracted."""
    laser: LaserConfig | None = None
    """Laser extraction; None = the defaults with the heights of synth.json on synthetic data."""
    mask: MaskConfig = MaskConfig()
    """3D-Mask band and segment joining."""
    stride: int = PSEUDO_LIDAR_STRIDE
    """Back-project every ``stride``-th pixel in u and v (1 = every pixel); the default, 4, is
    :data:`fusionmapping.defaults.PSEUDO_LIDAR_STRIDE` (why 4: see there)."""
    max_depth_m: float = MAX_DEPTH_M
    """Pseudo-LiDAR points deeper than this are dropped (KITTI's evaluation cap)."""
    min_depth_m: float = MIN_PSEUDO_LIDAR_DEPTH_M
    """... and shallower than this."""
    refine: bool = True
    """Run F_refine when a refine checkpoint is loaded."""
    pose_source: Literal["odometry", "ground-truth"] = "odometry"
    """Poses for Map_t: kiss-icp LiDAR odometry (the paper's LO module; a bag's own tf odometry
    where it has one, :func:`~fusionmapping.odometry.kiss.recorded_poses`) or the sequence's GT."""
    odometry: OdometryConfig = OdometryConfig()
    """kiss-icp settings (results are cached on disk per sequence and config)."""
    local_map: LocalMapConfig = LocalMapConfig()
    """Scans merged into Map_t and its crop radius."""
    compute_metrics: bool = True
    """Compute the frame metrics (2D vs projected LiDAR, EFS; EMD if ``compute_emd``)."""
    compute_emd: bool = True
    """EMD is the costly metric (``fusionmapping bench`` times it): switch off for live use."""
    diagnostics: DiagnosticsConfig = DiagnosticsConfig()
    """Long-tail / misalignment thresholds."""
    cloud_eval: CloudEvalConfig = CloudEvalConfig()
    """Crop and sample protocol of EMD / EFS."""
    expected_variant: str | None = None
    """If set, a depth checkpoint of another fusion variant is refused (CheckpointError)."""
    network_size: tuple[int, int] | None = None
    """If set, (height, width) the depth checkpoint must have been trained at."""
    prior_resolution: Literal["image", "network"] = "image"
    """For a network with a prior: ``image`` applies its output (upsampled bilinearly) to the
    laser-only depth computed at the image's resolution (:meth:`FusionDepthNet.depth_from_prior`);
    ``network`` upsamples the network-resolution depth like any other network's."""
    overlap: bool = True
    """Build Map_t (and find hat PL_t's errors) on a worker thread while F_est (and F_refine) run:
    faster on a multi-core machine. False runs every stage in line, so that each stage's time in
    ``FusionResult.timings_ms`` is its own (overlapping stages share the cores)."""
    keep_laser_depth: bool = False
    """For a fused F_est (ef1/ef2/ef3): True pastes the mask's depth (the laser's, extruded over the
    band) over F_est's inside the image-resolution 3D-Mask. False (default, the paper): F_est's own
    depth everywhere, since the confidence prior already weighs the laser-only depth per pixel
    (chosen on the leave-one-drive-out table: weights STUDIES.md, "Own depth inside the 3D-Mask")."""

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ConfigError(f"stride must be >= 1, got {self.stride}")
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise ConfigError(f"need 0 < min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}")
        if self.prior_resolution not in ("image", "network"):
            raise ConfigError(f"prior_resolution must be 'image' or 'network', got {self.prior_resolution!r}")


def lift_pixels(uv: np.ndarray, depth_m: np.ndarray, calib: Calibration) -> np.ndarray:
    """(N, 3) float64 Velodyne-frame points of camera-2 pixels ``uv`` (N, 2) at z-depths ``depth_m`` (N,)."""
    cam = backproject_pixels(calib.K, np.asarray(uv, dtype=np.float64), np.asarray(depth_m, dtype=np.float64))
    return transform_points(calib.T_velo_cam2, cam)


def backproject_depth(depth_m: np.ndarray, calib: Calibration, *, stride: int = 1,
                      min_depth_m: float = MIN_PSEUDO_LIDAR_DEPTH_M,
                      max_depth_m: float = MAX_DEPTH_M) -> tuple[np.ndarray, np.ndarray]:
    """hat PL_t from a depth image: ``(points_velo (N, 3) float32, uv (N, 2) int32)``.

    Pixels on a ``stride`` grid with ``min_depth_m < depth <= max_depth_m`` are lifted with the
    camera-2 intrinsics and moved into the Velodyne frame.
    """
    H, W = depth_m.shape
    vv, uu = np.mgrid[0:H:stride, 0:W:stride]
    d = depth_m[vv, uu]
    keep = (d > min_depth_m) & (d <= max_depth_m) & np.isfinite(d)
    uv = np.stack([uu[keep], vv[keep]], axis=1).astype(np.int32)
    return lift_pixels(uv, d[keep], calib).astype(np.float32), uv


def _in_line(fn, *args) -> Future:
    """``fn(*args)`` run now, as a finished future (``PipelineConfig.overlap=False``)."""
    done: Future = Future()
    done.set_result(fn(*args))
    return done


TIMED_STAGES = ("load", "laser", "mask", "f_est", "backproject", "refine", "local_map", "band", "map_view",
                "errors", "labels", "metrics")
"""The stages :meth:`Pipeline.process` times (``FusionResult.timings_ms``, in this order); local_map
and map_view run on a worker thread beside f_est and backproject, hat PL_t's errors beside refine."""


class _Timer:
    """Wall-clock ms per stage, summed over the stage's blocks; usable from two threads at once."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._lock = threading.Lock()

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            with self._lock:
                self.ms[stage] = self.ms.get(stage, 0.0) + (time.perf_counter() - t0) * 1e3


class Pipeline:
    """Laser -> 3D-Mask -> F_est -> hat PL_t -> F_refine -> diagnostics, for one frame at a time.

    Build with :meth:`from_checkpoints` (or :meth:`laser_only`). Keeps the odometry poses of
    each sequence it has seen, so a sweep over a sequence runs odometry once.
    """

    def __init__(self, depth_net=None, refine_net=None, *, config: PipelineConfig = PipelineConfig(),
                 depth_checkpoint: Path | None = None, refine_checkpoint: Path | None = None):
        self.config = config
        self.depth_net = depth_net.eval() if depth_net is not None else None
        self.refine_net = refine_net.eval() if refine_net is not None else None
        self.depth_checkpoint = Path(depth_checkpoint) if depth_checkpoint else None
        self.refine_checkpoint = Path(refine_checkpoint) if refine_checkpoint else None
        self._poses: dict[tuple[str, str], tuple[np.ndarray | None, str, str | None]] = {}
        self._scans: OrderedDict[tuple[str, str, int], np.ndarray] = OrderedDict()
        self._scans_lock = threading.Lock()

    # -- construction ------------------------------------------------------------------------

    @classmethod
    def from_checkpoints(cls, *, depth_ckpt: str | Path | None = "shipped", refine_ckpt: str | Path | None = None,
                         config: PipelineConfig = PipelineConfig()) -> "Pipeline":
        """Load F_est and optionally F_refine.

        Args:
            depth_ckpt: a depth checkpoint; ``"shipped"`` (default) = the package's weights of
                ``config.expected_variant`` (ef2 when unset); None = the ``laser-only`` variant.
            refine_ckpt: an F_refine checkpoint, ``"shipped"`` for the package's, or None (no
                refinement).

        Raises:
            CheckpointError: a file that is not such a checkpoint, one of another kind, a depth
                checkpoint of another variant or resolution than ``config`` asks for, or a refine
                checkpoint trained behind another depth variant / resolution.
        """
        from .models.depth import load_depth_checkpoint
        from .models.refine import load_refine_checkpoint

        want = config.expected_variant if config.expected_variant not in (None, LASER_ONLY) else "ef2"
        if isinstance(depth_ckpt, str) and depth_ckpt == "shipped":
            depth_ckpt = default_depth_checkpoint(want)
            if not depth_ckpt.is_file():
                raise CheckpointError(f"{depth_ckpt}: no shipped depth checkpoint for {want!r} (pass depth_ckpt=..., "
                                      "or depth_ckpt=None for the laser-only variant)")
        if isinstance(refine_ckpt, str) and refine_ckpt == "shipped":
            refine_ckpt = default_refine_checkpoint(want)
        depth_net = None
        variant, size = LASER_ONLY, None
        if depth_ckpt is not None:
            depth_net = load_depth_checkpoint(depth_ckpt)[0].fold_batchnorm()   # F_est only predicts here
            variant = depth_net.config.fusion
            size = (depth_net.config.height, depth_net.config.width)
            if config.expected_variant is not None and variant != config.expected_variant:
                raise CheckpointError(f"{depth_ckpt}: holds fusion variant {variant!r}, but the pipeline "
                                      f"was asked for {config.expected_variant!r}")
            if config.network_size is not None and tuple(config.network_size) != size:
                raise CheckpointError(f"{depth_ckpt}: trained at {size[0]}x{size[1]}, but the pipeline "
                                      f"was asked for {config.network_size[0]}x{config.network_size[1]}")
        elif config.expected_variant not in (None, LASER_ONLY):
            raise ConfigError(f"variant {config.expected_variant!r} needs a depth checkpoint")
        refine_net = None
        if refine_ckpt is not None:
            refine_net, rck = load_refine_checkpoint(refine_ckpt)
            want_v = rck.extra.get("depth_variant")
            want_s = rck.extra.get("depth_resolution")
            if want_v is not None and want_v != variant:
                raise CheckpointError(f"{refine_ckpt}: F_refine was trained behind depth variant {want_v!r}, "
                                      f"but the depth network is {variant!r}")
            if want_s is not None and size is not None and tuple(want_s) != size:
                raise CheckpointError(f"{refine_ckpt}: F_refine was trained behind a {want_s[0]}x{want_s[1]} "
                                      f"depth network, this one runs at {size[0]}x{size[1]}")
        return cls(depth_net, refine_net, config=config, depth_checkpoint=depth_ckpt, refine_checkpoint=refine_ckpt)

    @classmethod
    def laser_only(cls, config: PipelineConfig = PipelineConfig(), *,
                   refine_ckpt: str | Path | None = None) -> "Pipeline":
        """The network-free baseline: depth from the 3D-Mask and a ground plane."""
        return cls.from_checkpoints(depth_ckpt=None, refine_ckpt=refine_ckpt, config=config)

    def reconfigured(self, config: PipelineConfig) -> "Pipeline":
        """The same networks under another ``config`` (the viewer's what-if sensor settings),
        without loading anything again. The poses found so far are shared when ``config`` makes
        them the same way (pose source and odometry settings), so odometry is not rerun."""
        pipe = Pipeline(self.depth_net, self.refine_net, config=config, depth_checkpoint=self.depth_checkpoint,
                        refine_checkpoint=self.refine_checkpoint)
        if (config.pose_source, config.odometry) == (self.config.pose_source, self.config.odometry):
            pipe._poses = self._poses
        return pipe

    @property
    def variant(self) -> str:
        return self.depth_net.config.fusion if self.depth_net is not None else LASER_ONLY

    @property
    def network_size(self) -> tuple[int, int] | None:
        """(height, width) F_est runs at, None for laser-only."""
        return None if self.depth_net is None else (self.depth_net.config.height, self.depth_net.config.width)

    # -- stages ------------------------------------------------------------------------------

    def laser_config(self, sequence: Sequence) -> LaserConfig:
        if self.config.laser is not None:
            return self.config.laser
        return laser_config_for(sequence)

    def laser_scan(self, frame: Frame, sequence: Sequence, notes: list[str]) -> LaserScan:
        own = own_laser_scan(frame, self.config.laser_source)
        if own is not None:
            return own
        if self.config.laser_source == "native":
            notes.append("native laser scan asked for but the frame has none: extracted from the Velodyne scan")
        scan = extract_laser_scan(frame.points_velo, self.laser_config(sequence))
        if scan.num_hits == 0:
            notes.append("empty laser scan: no Velodyne points at the laser plane")
        return scan

    def ground_plane(self, sequence: Sequence, laser: LaserScan) -> GroundPlane:
        """The ground plane (LiDAR frame) of the laser-only depth: :func:`ground_plane_velo` of the platform."""
        return ground_plane_velo(self.laser_config(sequence), laser)

    def predict_depth(self, frame: Frame, laser: LaserScan, sequence: Sequence) -> np.ndarray:
        """F_est's depth at the image size, (H, W) metres (:meth:`predict_depths`)."""
        return self.predict_depths(frame, laser, sequence)[0]

    @torch.no_grad()
    def predict_depths(self, frame: Frame, laser: LaserScan, sequence: Sequence, *,
                       mask_depth_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """F_est's depth ``(at the image size (H, W), at network resolution (h, w))``, metres, float32.

        The first is the second upsampled bilinearly in disparity, except for a network with a
        prior under ``prior_resolution="image"``: its output is applied to the laser-only depth of
        the image-resolution 3D-Mask (:meth:`FusionDepthNet.depth_from_prior`; ``mask_depth_m``,
        (H, W) metres, built here when not given). With ``keep_laser_depth`` a fused network's masked pixels then take the mask's
        depth. ``sequence`` gives the platform's ground height, which the prior needs."""
        from .models.inputs import image_to_tensor

        c = self.depth_net.config
        calib = frame.calib.scaled(c.width, c.height)
        img = image_to_tensor(frame.image, c.height, c.width)[None]                # (1, 3, h, w)
        mask = prior = None
        # the platform's ground, for the laser-only depth at both resolutions (a fitted plane is fitted once)
        ground = self.ground_plane(sequence, laser) if self.depth_net.uses_prior else None
        if self.depth_net.uses_mask:
            m = build_mask(laser, calib, self.config.mask).depth_m
            mask = torch.from_numpy(np.ascontiguousarray(m, dtype=np.float32))[None, None]  # (1, 1, h, w)
            if self.depth_net.uses_prior:
                prior = torch.from_numpy(laser_only_depth(m, calib, ground))[None, None]
        out = self.depth_net(img, mask, prior_depth_m=prior, scales=1)
        net = out.depth_full_m                                                       # (1, 1, h, w)
        H, W = frame.calib.height, frame.calib.width
        at_image = self.depth_net.uses_prior and self.config.prior_resolution == "image"
        if (at_image or self.config.keep_laser_depth) and self.depth_net.uses_mask and mask_depth_m is None:
            mask_depth_m = build_mask(laser, frame.calib, self.config.mask).depth_m
        if (c.height, c.width) == (H, W):
            depth = net[0, 0].numpy()
        elif at_image:
            full = laser_only_depth(mask_depth_m, frame.calib, ground)
            depth = self.depth_net.depth_from_prior(torch.from_numpy(full)[None, None], out)[0, 0].numpy()
        else:
            depth = 1.0 / F.interpolate(1.0 / net, size=(H, W), mode="bilinear", align_corners=False)[0, 0].numpy()
        if self.config.keep_laser_depth and self.depth_net.uses_mask:
            depth = np.where(mask_depth_m > 0, mask_depth_m, depth)
        return depth.astype(np.float32), net[0, 0].numpy().astype(np.float32)

    def poses_world_velo(self, sequence: Sequence) -> tuple[np.ndarray | None, str, str | None]:
        """(poses or None, source name, note) for ``sequence``; computed once and kept."""
        key = (str(getattr(sequence, "root", "")), str(sequence.name))
        if key in self._poses:
            return self._poses[key]
        poses, source, note = None, self.config.pose_source, None
        if self.config.pose_source == "ground-truth":
            poses = sequence.poses_world_velo
            if poses is None:
                why = getattr(sequence, "poses_problem", None)
                note = "no ground-truth poses for this sequence" + (f" ({why})" if why else "") + ": no Map_t"
        else:
            try:
                own = recorded_poses(sequence)   # a bag's tf odometry comes before kiss-icp (odometry_poses)
                if own is not None:
                    poses, source = own
                else:
                    poses = load_or_run_odometry(sequence, self.config.odometry).poses_world_velo
                    source = "kiss-icp"
            except (DataError, OSError) as e:   # unreadable or unsuitable data: no Map_t, a note
                note = f"LiDAR odometry failed ({type(e).__name__}: {e}): no Map_t"
                logger.warning(note)
        if poses is not None and not getattr(sequence, "has_lidar", True):   # tf poses, but nothing to map with
            note = NO_LIDAR_NOTE
        self._poses[key] = (poses, source, note)
        return self._poses[key]

    def local_map(self, sequence: Sequence, index: int, notes: list[str]) -> LocalMap | None:
        if not getattr(sequence, "has_lidar", True):   # a bag with a camera and a planar laser only
            notes.append(NO_LIDAR_NOTE)
            return None
        poses, source, note = self.poses_world_velo(sequence)
        if poses is None:
            notes.append(note or "no poses: no Map_t")
            return None
        cfg = self.config.local_map
        try:
            lm = build_local_map(sequence, index, poses, cfg, pose_source=source,
                                 load_points=lambda k: self._load_scan(sequence, k))
        except (DataError, OSError) as e:   # unreadable or unsuitable data: no Map_t, a note
            notes.append(f"Map_t could not be built ({type(e).__name__}: {e})")
            return None
        notes += [f"Map_t: scan {k} left out, it cannot be read ({why})" for k, why in lm.skipped]
        if len(lm.points_velo) == 0:
            notes.append("Map_t is empty: errors and 3D metrics left out")
            return None
        if len(lm.frame_indices) + len(lm.skipped) < cfg.num_scans:
            oldest = min(lm.frame_indices + [k for k, _ in lm.skipped])
            why = ("frame near the start of the sequence" if oldest == 0 else
                   f"frame {int(sequence.frame_ids[oldest]) - 1} is not in the folder: a gap in the frame numbers")
            notes.append(f"Map_t built from {len(lm.frame_indices)} scan(s) instead of {cfg.num_scans} ({why})")
        return lm

    def _load_scan(self, sequence: Sequence, index: int, points: np.ndarray | None = None) -> np.ndarray:
        """``sequence.load_points(index)`` through a small LRU cache: a sweep over a sequence reads
        each scan once instead of ``num_scans`` times. ``points``: the scan, already read (the
        frame being processed), to remember instead of reading it."""
        key = (str(getattr(sequence, "root", "")), str(sequence.name), index)
        with self._scans_lock:                       # the viewer runs frames in worker threads
            pts = self._scans.get(key)
            if pts is not None:
                self._scans.move_to_end(key)
                return pts
        pts = sequence.load_points(index) if points is None else points
        with self._scans_lock:
            self._scans[key] = pts
            while len(self._scans) > self.config.local_map.num_scans + 1:
                self._scans.popitem(last=False)
        return pts

    # -- the frame ---------------------------------------------------------------------------

    def process(self, sequence: Sequence, index: int, *, local_map: LocalMap | None | Literal["auto"] = "auto",
                frame: Frame | None = None) -> FusionResult:
        """Run every stage on frame ``index`` of ``sequence``.

        Args:
            local_map: ``"auto"`` builds Map_t; pass one (or None for "no map") to reuse a map
                built elsewhere (the evaluation shares one map across its variants).
            frame: the already loaded frame, to skip reading it again.
        """
        cfg = self.config
        timer = _Timer()
        notes: list[str] = []
        with timer("load"):
            if frame is None:
                frame = sequence[index]
            if local_map == "auto":
                self._load_scan(sequence, index, frame.points_velo)   # Map_t's newest scan: read once
        with timer("laser"):
            laser = self.laser_scan(frame, sequence, notes)
        with timer("mask"):
            mask = build_mask(laser, frame.calib, cfg.mask)
            notes += [f"3D-Mask: {d}" for d in mask.diagnostics]
            if not (mask.depth_m > 0).any():
                notes.append("empty 3D-Mask: F_est sees no laser constraint")
        # Map_t and its index do not depend on the prediction: built on a worker thread while F_est runs
        # (numpy, torch and pykdtree release the GIL; F_est gains little from the second core)
        map_notes: list[str] = []
        submit = _WORKER.submit if cfg.overlap else _in_line
        map_job = submit(self._map_in_view, sequence, index, frame.calib, local_map, map_notes, timer)
        with timer("f_est"):
            if self.depth_net is None:
                depth = depth_net = laser_only_depth(mask.depth_m, frame.calib, self.ground_plane(sequence, laser),
                                                     max_depth_m=cfg.max_depth_m)
            else:
                depth, depth_net = self.predict_depths(frame, laser, sequence, mask_depth_m=mask.depth_m)
        with timer("backproject"):
            pl_hat, uv = backproject_depth(depth, frame.calib, stride=cfg.stride, min_depth_m=cfg.min_depth_m,
                                           max_depth_m=cfg.max_depth_m)
        lm, near, map_index = map_job.result()
        errors_job = None
        if map_index is not None:   # hat PL_t's errors on the worker while F_refine runs
            errors_job = submit(self._errors, pl_hat, near, map_index, lm.crop_radius_m, timer)
        pl_tilde = None
        if self.refine_net is not None and cfg.refine:
            from .models.refine import refine_points

            with timer("refine"):
                out = refine_points(self.refine_net, pl_hat, laser.points_velo,
                                    laser_plane_z_m=laser.plane_z_velo_m if np.isfinite(laser.plane_z_velo_m) else 0.0,
                                    pixel_uv=uv, stride=cfg.stride)
                pl_tilde = out.points_velo
                notes += [f"F_refine: {n}" for n in out.notes]
        notes += map_notes
        with timer("band"):
            # on F_est's own output, resized to the image (see fusionmapping.evaluation.diagnostics); kept in
            # the result for the viewer's live slider and the evaluation
            score = band_score(depth_net, cfg.diagnostics, image_size=depth.shape)
        errors_hat = errors_tilde = None
        long_tail = np.zeros(len(pl_hat), bool)
        misaligned = np.zeros(len(pl_hat), bool)
        if errors_job is not None:
            if pl_tilde is not None:
                errors_tilde = self._errors(pl_tilde, near, map_index, lm.crop_radius_m, timer)
            errors_hat = errors_job.result()
            with timer("labels"):
                long_tail, misaligned = label_points(errors_hat, pl_hat, uv, score > cfg.diagnostics.band_rel_residual,
                                                     cfg.diagnostics)
        elif lm is not None:
            notes.append("Map_t has no points in the camera's view: no per-point errors or labels")
        metrics = FrameMetrics(num_long_tail=int(long_tail.sum()), num_misaligned=int(misaligned.sum()))
        if cfg.compute_metrics:
            with timer("metrics"):
                self._frame_metrics(metrics, frame, depth, pl_hat, pl_tilde, lm)
        return FusionResult(frame=frame, laser=laser, mask=mask, depth_m=depth, pl_hat_velo=pl_hat, pl_uv=uv,
                            pl_tilde_velo=pl_tilde, local_map=lm, errors_hat=errors_hat,
                            errors_tilde=errors_tilde, long_tail=long_tail, misaligned=misaligned,
                            metrics=metrics, variant=self.variant, band_score=score, notes=notes,
                            timings_ms={k: timer.ms[k] for k in TIMED_STAGES if k in timer.ms})

    def _map_in_view(self, sequence: Sequence, index: int, calib: Calibration,
                     local_map: LocalMap | None | Literal["auto"], notes: list[str],
                     timer: _Timer) -> tuple[LocalMap | None, np.ndarray | None, KnnIndex | None]:
        """(Map_t, its points in the camera's view (M, 3), a :class:`KnnIndex` over them); the last
        two None without a map, the index None when no map point is in view."""
        with timer("local_map"):
            lm = self.local_map(sequence, index, notes) if local_map == "auto" else local_map
        near = map_index = None
        with timer("map_view"):
            if lm is not None:
                near = crop_map_to_view(lm.points_velo, calib, margin_px=self.config.diagnostics.map_margin_px,
                                        max_depth_m=self.config.max_depth_m)
                map_index = KnnIndex(near) if len(near) else None
        return lm, near, map_index

    @staticmethod
    def _errors(points_velo: np.ndarray, near: np.ndarray, map_index: KnnIndex, reach_m: float, timer: _Timer):
        """:func:`point_errors` against Map_t in view, for points within Map_t's crop radius
        ``reach_m`` (beyond it the map has no points: no reference)."""
        with timer("errors"):
            return point_errors(points_velo, near, map_index, max_range_m=reach_m)

    def _frame_metrics(self, m: FrameMetrics, frame: Frame, depth: np.ndarray, pl_hat: np.ndarray,
                       pl_tilde: np.ndarray | None, lm: LocalMap | None) -> None:
        gt = project_lidar_depth(frame.points_velo, frame.calib)
        dm = depth_metrics(depth, gt)
        if dm is not None:
            for k in METRIC_NAMES:
                setattr(m, k, getattr(dm, k))
        if lm is None:
            return
        c = cloud_metrics(pl_hat, lm.points_velo, self.config.cloud_eval, frame.calib,
                          compute_emd=self.config.compute_emd)
        m.emd_hat, m.efs_hat = c.emd_m, c.efs_m2
        if pl_tilde is not None:
            c = cloud_metrics(pl_tilde, lm.points_velo, self.config.cloud_eval, frame.calib,
                              compute_emd=self.config.compute_emd)
            m.emd_tilde, m.efs_tilde = c.emd_m, c.efs_m2


__all__ = ["LASER_ONLY", "WEIGHTS_DIR", "Pipeline", "PipelineConfig", "backproject_depth", "lift_pixels",
           "default_depth_checkpoint", "default_refine_checkpoint", "laser_only_depth"]
