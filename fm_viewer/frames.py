"""What one frame looks like to the viewer, and how it is computed (in the worker threads).

:class:`FrameSource` opens a sequence and turns a :class:`~fm_viewer.state.FrameKey`
(frame, variant, refine) into a :class:`FrameBundle`: every array a scene or panel update
needs, prepared ahead of time so that drawing a cached frame is only sending it. The no-model
layers (image, LiDAR, laser scan, 3D-Mask, Map_t, trajectory) come from fusionmapping's sensor
API; with a variant they come from the pipeline's :class:`FusionResult`, so the page shows
exactly what the model saw.

Clouds are stored in a fixed pseudo-random order (seeded), capped at ``store_points``: the
first ``n`` points are a uniform subsample, so the point cap sent to the browser can change
live without recomputing anything.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

import fusionmapping as fm

from . import panels as P
from .state import NO_MODEL, FrameKey

if TYPE_CHECKING:
    from fusionmapping import (
        Calibration,
        Frame,
        FusionResult,
        LaserScan,
        LocalMap,
        Mask3D,
        Pipeline,
        PointErrors,
        SensorConfig,
        Sequence,
    )

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------- data


@dataclass
class Cloud:
    """One point cloud as stored for display (Velodyne frame of the current scan)."""

    points_velo: np.ndarray
    """(n, 3) float32, shuffled, n <= store cap."""
    total: int
    """Points in the full cloud before the cap."""
    uv: np.ndarray | None = None
    """(n, 2) int32 source pixel (pseudo-LiDAR only)."""
    depth_m: np.ndarray | None = None
    """(n,) float32 predicted depth of the source pixel."""
    error_m: np.ndarray | None = None
    """(n,) float32 distance to Map_t (NaN without a map)."""
    band_score: np.ndarray | None = None
    """(n,) float32 discontinuity-band score at the source pixel (band: score > threshold)."""
    gt_depth_m: np.ndarray | None = None
    """(n,) float32 ground-truth depth of the source pixel (synthetic), 0 where none."""
    long_tail: np.ndarray | None = None
    """(n,) bool label as the pipeline computed it."""
    misaligned: np.ndarray | None = None
    range_m: np.ndarray | None = None
    """(n,) float32 distance from the sensor (filled in __post_init__)."""
    _colors: dict = field(default_factory=dict, repr=False)
    _labels: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if self.range_m is None:
            self.range_m = np.linalg.norm(self.points_velo, axis=1).astype(np.float32)

    def colors(self, mode: str, make: Any) -> np.ndarray:
        """Colours of every stored point for ``mode`` (memoised: ``make(self, mode)`` runs once)."""
        if mode not in self._colors:
            self._colors[mode] = make(self, mode)
        return self._colors[mode]

    def labels(self, n: int, thresholds: Any, make: Any) -> tuple[np.ndarray, np.ndarray]:
        """(long_tail, misaligned) of the first ``n`` points (memoised per n and thresholds)."""
        k = (n, thresholds.error_abs_m, thresholds.error_rel, thresholds.band_rel_residual)
        if k not in self._labels:
            if len(self._labels) > 8:
                self._labels.clear()
            self._labels[k] = make(self, n, thresholds)
        return self._labels[k]

    @property
    def nbytes(self) -> int:
        n = sum(a.nbytes for a in vars(self).values() if isinstance(a, np.ndarray))
        return n + sum(getattr(c, "nbytes", 0) for c in self._colors.values())


@dataclass
class SceneFrame:
    """The layers that need no model."""

    index: int
    name: str
    timestamp_s: float
    image_small: np.ndarray
    """(h, w, 3) uint8 camera image for the frustum."""
    image_size: tuple[int, int]
    """(width, height) of the full image."""
    fov_y_rad: float
    aspect: float
    T_velo_cam2: np.ndarray
    lidar: Cloud
    lidar_uv: np.ndarray
    """(L, 2) int32 pixels (u, v) hit by projected LiDAR points (nearest point per pixel)."""
    lidar_z: np.ndarray
    """(L,) float32 their camera depth: the sparse projected-LiDAR depth, for the error panel and picking."""
    laser_velo: np.ndarray
    """(M, 3) float32 laser hits."""
    laser_source: str
    mask_lower: np.ndarray
    """(S, 2, 3) float32 line segments of the lower boundary L_l."""
    mask_upper: np.ndarray
    map_cloud: Cloud | None
    map_source: str | None
    overlay: np.ndarray
    """Image panel: image + 3D-Mask + projected boundaries (panel resolution)."""
    overlay_jpeg: bytes
    image_jpeg: bytes
    """The frustum image, encoded ahead of time (drawing a cached frame encodes nothing)."""
    mask_coverage: float
    notes: list[str] = field(default_factory=list)
    map_pending: bool = False
    """Computed before the odometry finished (no Map_t yet); the app recomputes it."""

    def lidar_depth_at(self, u: int, v: int) -> float | None:
        """Projected LiDAR depth at pixel (u, v), or None where no LiDAR point lands."""
        hit = np.flatnonzero((self.lidar_uv[:, 0] == u) & (self.lidar_uv[:, 1] == v))
        return float(self.lidar_z[hit[0]]) if len(hit) else None

    @property
    def nbytes(self) -> int:
        n = self.image_small.nbytes + self.lidar.nbytes + self.laser_velo.nbytes + self.overlay.nbytes
        n += len(self.overlay_jpeg) + len(self.image_jpeg)
        n += self.mask_lower.nbytes + self.mask_upper.nbytes + self.lidar_uv.nbytes + self.lidar_z.nbytes
        if self.map_cloud is not None:
            n += self.map_cloud.nbytes
        return n


@dataclass
class ModelFrame:
    """The layers a variant produced for this frame."""

    variant: str
    refine: bool
    hat: Cloud
    tilde: Cloud | None
    depth_panel: np.ndarray
    error_panel: np.ndarray
    depth_jpeg: bytes
    error_jpeg: bytes
    error_stats: dict[str, float]
    metrics: dict[str, float | int | None]
    notes: list[str]
    timings_ms: dict[str, float]

    @property
    def nbytes(self) -> int:
        n = self.hat.nbytes + self.depth_panel.nbytes + self.error_panel.nbytes + len(self.depth_jpeg) + len(self.error_jpeg)
        return n + (self.tilde.nbytes if self.tilde is not None else 0)


@dataclass
class FrameBundle:
    """Everything the viewer draws for one key; the cache's value type."""

    key: FrameKey
    scene: SceneFrame
    model: ModelFrame | None
    model_error: str | None = None
    """Why the model layers are missing although a variant was asked for."""
    compute_ms: float = 0.0

    @property
    def nbytes(self) -> int:
        return self.scene.nbytes + (self.model.nbytes if self.model is not None else 0)


# --------------------------------------------------------------------------- helpers


def shuffled_order(n: int, cap: int, seed: int = 0) -> np.ndarray:
    """First ``min(n, cap)`` entries of a fixed permutation of ``range(n)``: a uniform
    subsample whose prefixes are uniform subsamples too."""
    if n <= 0:
        return np.zeros(0, np.int64)
    return np.random.default_rng(seed).permutation(n)[: min(n, cap)]


def boundary_segments(points: np.ndarray, segment_id: np.ndarray) -> np.ndarray:
    """(S, 2, 3) float32 line segments joining consecutive boundary points of one segment."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    seg = np.asarray(segment_id).reshape(-1)
    if len(pts) < 2:
        return np.zeros((0, 2, 3), np.float32)
    ok = (seg[1:] == seg[:-1]) & (seg[1:] >= 0) & np.isfinite(pts[1:]).all(1) & np.isfinite(pts[:-1]).all(1)
    idx = np.flatnonzero(ok)
    return np.stack([pts[idx], pts[idx + 1]], axis=1).astype(np.float32)


def fov_y(calib: "Calibration") -> float:
    return float(2.0 * math.atan2(calib.height / 2.0, calib.K[1, 1]))


# --------------------------------------------------------------------------- the source


@dataclass
class SourceConfig:
    store_points: int = 150_000
    """Most points kept per cloud in the cache (the live cap cannot exceed it)."""
    panel_width: int = 640
    """Width of the 2D panels and of the frustum image (pixels)."""
    max_error_m: float = 2.0
    """Error colour scale: this error and above is red."""


class FrameSource:
    """One opened sequence, its poses and Map_t; computes :class:`FrameBundle` s.

    The no-model layers go through a network-free pipeline (``Pipeline.laser_only``) so that the
    laser scan, the 3D-Mask, the odometry poses and Map_t are made exactly as the model
    pipelines make them. Map_t is built once per frame and handed to every variant's
    ``process`` (A/B mode does not build it twice), and odometry runs once per sequence.

    A key's what-if sensor setting (``FrameKey.sensor``) reaches every stage through
    ``fusionmapping.SensorConfig.apply``: the laser plane, the 3D-Mask, Map_t's scan count and
    the stride; Map_t is kept per (frame, scan count), the one setting it depends on.
    """

    def __init__(self, sequence: "Sequence", *, config: SourceConfig | None = None, models: "ModelRunner | None" = None,
                 laser_source: str = "extracted"):
        self.seq = sequence
        self.config = config or SourceConfig()
        self.models = models
        self.num_frames = len(sequence)
        self.base = fm.Pipeline.laser_only(fm.PipelineConfig(laser_source=laser_source, compute_metrics=False))
        self._poses: np.ndarray | None = None
        self.poses_source: str | None = None
        self.pose_note: str | None = None
        self._poses_ready = threading.Event()
        self._poses_lock = threading.Lock()
        self._maps: dict[tuple[int, int], tuple["LocalMap | None", list[str]]] = {}
        self._maps_lock = threading.Lock()
        self._diag_config = self.base.config.diagnostics
        self.sensor_default: "SensorConfig" = fm.SensorConfig().resolved(self.base.config, sequence)
        """The sequence's own sensor setting (every field set): what the What-if tab resets to."""
        self._bases: dict["SensorConfig", "Pipeline"] = {}

    # -- poses
    @property
    def poses_world_velo(self) -> np.ndarray | None:
        """Poses used for Map_t and the trajectory; ground truth until odometry is done."""
        if self._poses_ready.is_set():
            return self._poses
        gt = self.seq.poses_world_velo
        return None if gt is None else np.asarray(gt, dtype=np.float64)

    @property
    def poses_ready(self) -> bool:
        return self._poses_ready.is_set()

    def prepare_poses(self) -> None:
        """LiDAR odometry for Map_t and the trajectory (cached on disk by fusionmapping).

        Runs once; frames computed meanwhile are drawn without Map_t (``map_pending``) and
        recomputed by the app afterwards. Failures become a note, never an exception.
        """
        with self._poses_lock:
            if self._poses_ready.is_set():
                return
            try:
                poses, source, note = self.base.poses_world_velo(self.seq)
            except Exception as e:  # noqa: BLE001
                if isinstance(e, fm.FusionMappingError):
                    logger.warning("poses failed: %s", fm.one_line(e))
                else:
                    logger.exception("poses failed")
                poses, source, note = None, None, f"poses failed: {fm.one_line(e)}"
            self._poses = None if poses is None else np.asarray(poses, dtype=np.float64)
            self.poses_source = source if poses is not None else None
            self.pose_note = note
            with self._maps_lock:
                self._maps.clear()
            self._poses_ready.set()

    def base_for(self, sensor: "SensorConfig | None") -> "Pipeline":
        """The network-free pipeline under a what-if sensor setting (None: the sequence's own);
        it shares the poses of :attr:`base`."""
        if sensor is None or sensor == self.sensor_default:
            return self.base
        with self._maps_lock:
            pipe = self._bases.get(sensor)
            if pipe is None:
                pipe = self.base.reconfigured(sensor.apply(self.base.config, self.seq))
                self._bases[sensor] = pipe
                while len(self._bases) > 4:
                    self._bases.pop(next(iter(self._bases)))
            return pipe

    def local_map(self, index: int, sensor: "SensorConfig | None" = None) -> tuple["LocalMap | None", list[str], bool]:
        """(Map_t or None, notes, pending): pending while odometry has not finished."""
        if not self._poses_ready.is_set():
            return None, ["Map_t pending: LiDAR odometry is still running"], True
        base = self.base_for(sensor)
        mkey = (index, base.config.local_map.num_scans)
        with self._maps_lock:
            hit = self._maps.get(mkey)
        if hit is None:
            notes: list[str] = []
            lm = base.local_map(self.seq, index, notes)
            hit = (lm, notes)
            with self._maps_lock:
                self._maps[mkey] = hit
                while len(self._maps) > 8:  # A and B of the few frames in flight share one map
                    self._maps.pop(next(iter(self._maps)))
        return hit[0], list(hit[1]), False

    # -- the bundle
    def compute(self, key: FrameKey) -> FrameBundle:
        t0 = time.perf_counter()
        frame = self.seq[key.index]
        local_map, map_notes, pending = self.local_map(key.index, key.sensor)
        result = None
        model_error = None
        if key.variant != NO_MODEL:
            if self.models is None:
                model_error = "no model is available in this build"
            else:
                try:
                    result = self.models.process(self.seq, key.index, key.variant, key.refine,
                                                 frame=frame, local_map=local_map, sensor=key.sensor)
                except Exception as e:  # noqa: BLE001 - shown in the page; no-model layers still drawn
                    if not isinstance(e, fm.FusionMappingError):
                        logger.exception("pipeline failed on frame %d (%s)", key.index, key.variant)
                    model_error = f"frame {key.index} ({key.variant}): {fm.one_line(e)}"
        if result is not None:
            laser, mask = result.laser, result.mask
        else:
            notes: list[str] = []
            base = self.base_for(key.sensor)
            laser = base.laser_scan(frame, self.seq, notes)
            mask = fm.build_mask(laser, frame.calib, base.config.mask)
            map_notes += notes
        scene = self._scene_frame(frame, laser, mask, local_map)
        scene.notes += map_notes
        scene.map_pending = pending
        model = self._model_frame(result, scene) if result is not None else None
        if model is not None and key.refine and model.tilde is None:
            model.notes.append(f"no F_refine checkpoint for {key.variant}: tilde PL_t not available")
        return FrameBundle(key=key, scene=scene, model=model, model_error=model_error,
                           compute_ms=(time.perf_counter() - t0) * 1e3)

    def _scene_frame(self, frame: "Frame", laser: "LaserScan", mask: "Mask3D", local_map: "LocalMap | None") -> SceneFrame:
        cfg = self.config
        calib = frame.calib
        pts = np.asarray(frame.points_velo[:, :3], dtype=np.float32)
        order = shuffled_order(len(pts), cfg.store_points, seed=1)
        lidar = Cloud(points_velo=pts[order], total=len(pts))
        lidar_depth = fm.project_lidar_depth(pts, calib)
        lv, lu = np.nonzero(lidar_depth > 0)
        s = P.panel_scale(calib.width, cfg.panel_width)
        image_small = P.resize(frame.image, s)
        if local_map is not None and len(local_map.points_velo):
            mp = np.asarray(local_map.points_velo[:, :3], dtype=np.float32)
            morder = shuffled_order(len(mp), cfg.store_points, seed=2)
            map_cloud = Cloud(points_velo=mp[morder], total=len(mp))
            map_source = f"{len(local_map.frame_indices)} scans, {local_map.pose_source} poses"
        else:
            map_cloud, map_source = None, None
        overlay = P.mask_overlay(frame.image, mask.depth_m, mask.lower_uv, mask.upper_uv, mask.segment_id,
                                 cfg.panel_width)
        notes = [f"3D-Mask: {d}" for d in mask.diagnostics]
        return SceneFrame(
            index=frame.index, name=frame.name, timestamp_s=float(frame.timestamp_s),
            image_small=image_small, image_size=(calib.width, calib.height),
            fov_y_rad=fov_y(calib), aspect=calib.width / calib.height,
            T_velo_cam2=np.asarray(calib.T_velo_cam2, dtype=np.float64),
            lidar=lidar, lidar_uv=np.stack([lu, lv], axis=1).astype(np.int32),
            lidar_z=lidar_depth[lv, lu].astype(np.float32),
            laser_velo=np.asarray(laser.points_velo, dtype=np.float32).reshape(-1, 3), laser_source=laser.source,
            mask_lower=boundary_segments(mask.lower_velo, mask.segment_id),
            mask_upper=boundary_segments(mask.upper_velo, mask.segment_id),
            map_cloud=map_cloud, map_source=map_source, overlay=overlay, overlay_jpeg=P.encode_jpeg(overlay),
            image_jpeg=P.encode_jpeg(image_small), mask_coverage=mask.coverage, notes=notes,
        )

    def _model_frame(self, result: "FusionResult", scene: SceneFrame) -> ModelFrame:
        cfg = self.config
        depth = np.asarray(result.depth_m, dtype=np.float32)
        n = len(result.pl_hat_velo)
        order = shuffled_order(n, cfg.store_points, seed=3)
        uv = np.asarray(result.pl_uv, dtype=np.int32)[order]
        H, W = depth.shape
        uu = np.clip(uv[:, 0], 0, W - 1)
        vv = np.clip(uv[:, 1], 0, H - 1)
        pt_depth = depth[vv, uu]
        score = result.band_score[vv, uu]          # the pipeline's score image (always set)
        gt = result.frame.gt_depth_m
        gt_pts = gt[vv, uu].astype(np.float32) if gt is not None and gt.shape == depth.shape else None

        def cloud(points: np.ndarray, errors: "PointErrors | None", labels: bool) -> Cloud:
            return Cloud(
                points_velo=np.asarray(points, dtype=np.float32)[order], total=n, uv=uv, depth_m=pt_depth,
                error_m=(np.asarray(errors.error_m, dtype=np.float32)[order] if errors is not None
                         else np.full(len(order), np.nan, np.float32)),
                band_score=score, gt_depth_m=gt_pts,
                long_tail=np.asarray(result.long_tail, bool)[order] if labels else None,
                misaligned=np.asarray(result.misaligned, bool)[order] if labels else None,
            )

        hat = cloud(result.pl_hat_velo, result.errors_hat, True)
        notes_extra = []
        if result.errors_hat is not None:
            # Live thresholds must reproduce the pipeline's labels at its own thresholds.
            from .state import Thresholds, label_points

            th = Thresholds.from_config(self._diag_config)
            lt, mis = label_points(hat.error_m, hat.range_m, score, th)
            if not (np.array_equal(lt, hat.long_tail) and np.array_equal(mis, hat.misaligned)):
                logger.warning("frame %d: live labels differ from the pipeline's; using the pipeline's",
                               result.frame.index)
                notes_extra.append("live thresholds unavailable for this frame (labels as the pipeline made them)")
                hat.band_score = None
                score = None
        tilde = cloud(result.pl_tilde_velo, result.errors_tilde, False) if result.pl_tilde_velo is not None else None
        err_img, err_stats = P.error_panel(result.frame.image, depth, scene.lidar_uv, scene.lidar_z,
                                           cfg.panel_width, max_error_m=cfg.max_error_m)
        depth_img = P.depth_panel(depth, cfg.panel_width)
        return ModelFrame(
            variant=result.variant, refine=result.pl_tilde_velo is not None, hat=hat, tilde=tilde,
            depth_panel=depth_img, error_panel=err_img, depth_jpeg=P.encode_jpeg(depth_img),
            error_jpeg=P.encode_jpeg(err_img), error_stats=err_stats,
            metrics=result.metrics.as_dict(), notes=list(result.notes) + notes_extra,
            timings_ms=dict(result.timings_ms),
        )


# --------------------------------------------------------------------------- models


class ModelRunner:
    """The pipelines of the variants the user can choose, built lazily once per (variant, refine).

    A pipeline that fails to build (missing or broken checkpoint) is remembered, so every frame
    reports the same clear error without reloading the file; :meth:`forget_errors` retries.
    Under a what-if sensor setting the same networks run reconfigured
    (``Pipeline.reconfigured``: nothing is loaded again).
    """

    def __init__(self, factory: "Callable[[str, bool], Pipeline]", variants: list[str]):
        self._factory = factory
        self.variants = list(variants)
        self._pipelines: dict[tuple[str, bool], "Pipeline"] = {}
        self._errors: dict[tuple[str, bool], BaseException] = {}
        self._locks: dict[tuple[str, bool], threading.Lock] = {}
        self._lock = threading.Lock()
        self._sensed: dict[tuple[str, bool, "SensorConfig"], "Pipeline"] = {}

    def pipeline(self, variant: str, refine: bool) -> "Pipeline":
        k = (variant, bool(refine))
        with self._lock:
            if k in self._errors:
                raise self._errors[k]
            if k not in self._pipelines:
                try:
                    self._pipelines[k] = self._factory(variant, bool(refine))
                except Exception as e:  # noqa: BLE001 - remembered, re-raised for every frame
                    logger.error("could not load the %s pipeline: %s", variant, e)
                    self._errors[k] = e
                    raise
                self._locks[k] = threading.Lock()
            return self._pipelines[k]

    def sensed_pipeline(self, variant: str, refine: bool, sensor: "SensorConfig | None", seq: "Sequence") -> "Pipeline":
        """:meth:`pipeline` under the what-if ``sensor`` setting on ``seq`` (None: as built)."""
        pipe = self.pipeline(variant, refine)
        if sensor is None:
            return pipe
        k = (variant, bool(refine), sensor)
        with self._lock:
            hit = self._sensed.get(k)
            if hit is None:
                hit = pipe.reconfigured(sensor.apply(pipe.config, seq))
                self._sensed[k] = hit
                while len(self._sensed) > 8:
                    self._sensed.pop(next(iter(self._sensed)))
            return hit

    def process(self, seq: "Sequence", index: int, variant: str, refine: bool, *,
                sensor: "SensorConfig | None" = None, **kwargs: Any) -> "FusionResult":
        pipe = self.sensed_pipeline(variant, refine, sensor, seq)
        with self._locks[(variant, bool(refine))]:     # the networks are shared by every setting
            return pipe.process(seq, index, **kwargs)

    def forget_errors(self) -> None:
        with self._lock:
            self._errors.clear()
