"""Rerun logging of FusionResults: entity layout, static context, one frame, the blueprint.

Entity paths mirror the frame tree (rerun examples' convention)::

    world                              ViewCoordinates RIGHT_HAND_Z_UP (static); world = first LiDAR pose
    world/trajectory                   LineStrips3D of the LiDAR positions so far (world frame)
    world/velo                         Transform3D T_world_velo per frame; AnnotationContext of the
                                       pseudo-LiDAR classes (static)
    world/velo/lidar                   Points3D Velodyne scan (decimated; hidden in the default view)
    world/velo/laser                   Points3D 2D laser scan L_t
    world/velo/mask/lower|upper        LineStrips3D 3D-Mask boundaries L_l, L_u
    world/velo/pl_hat                  Points3D hat PL_t, class_ids 0 ok / 1 long-tail / 2 misaligned / 3 both
    world/velo/pl_tilde                Points3D tilde PL_t (same decimation as pl_hat)
    world/velo/diagnostics/long_tail   Points3D long-tail points of hat PL_t (all of them, larger)
    world/velo/diagnostics/misaligned  Points3D misaligned points of hat PL_t
    world/velo/map                     Points3D Map_t (decimated)
    world/velo/cam2                    Transform3D T_velo_cam2 (static)
    world/velo/cam2/image              Pinhole K, resolution, RDF (static)
    world/velo/cam2/image/rgb          EncodedImage (JPEG)
    world/velo/cam2/image/mask         SegmentationImage of the 3D-Mask (1 = masked), own AnnotationContext
    world/velo/cam2/image/mask_lower|mask_upper   LineStrips2D projected boundaries
    world/velo/cam2/image/depth        predicted depth, uint16 in 1/256 m (KITTI style): EncodedDepthImage
                                       (16-bit PNG, lossless) or DepthImage (raw)
    metrics/eigen/*, metrics/3d/*, metrics/counts/*, metrics/timing_ms/*   Scalars
    notes, bookmarks                   TextLog

Timelines: ``frame`` (sequence index) and ``time`` (seconds since the first frame, a duration).
Everything here takes an explicit :class:`rerun.RecordingStream`; nothing touches rerun's global
recording. Colours come from :data:`COLORS_RGB`, ``fusionmapping.PALETTE`` as (r, g, b).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterable, Literal

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

import fusionmapping as fm

if TYPE_CHECKING:
    from fusionmapping import Calibration, FusionResult

APPLICATION_ID = "fusionmapping"
"""Rerun application id: the default blueprint is stored per application id."""

# -- entity paths -------------------------------------------------------------------------
WORLD = "world"
TRAJECTORY = "world/trajectory"
VELO = "world/velo"
LIDAR = "world/velo/lidar"
LASER = "world/velo/laser"
MASK_LOWER_3D = "world/velo/mask/lower"
MASK_UPPER_3D = "world/velo/mask/upper"
PL_HAT = "world/velo/pl_hat"
PL_TILDE = "world/velo/pl_tilde"
LONG_TAIL = "world/velo/diagnostics/long_tail"
MISALIGNED = "world/velo/diagnostics/misaligned"
MAP = "world/velo/map"
CAM = "world/velo/cam2"
IMAGE = "world/velo/cam2/image"
RGB = "world/velo/cam2/image/rgb"
MASK_IMAGE = "world/velo/cam2/image/mask"
MASK_LOWER_2D = "world/velo/cam2/image/mask_lower"
MASK_UPPER_2D = "world/velo/cam2/image/mask_upper"
DEPTH = "world/velo/cam2/image/depth"
METRICS = "metrics"
NOTES = "notes"
BOOKMARKS = "bookmarks"

FRAME_TIMELINE = "frame"
TIME_TIMELINE = "time"

# -- colours: fusionmapping's palette, as (r, g, b) -----------------------------------------
COLORS_RGB: dict[str, tuple[int, int, int]] = {
    k: (int(v[1:3], 16), int(v[3:5], 16), int(v[5:7], 16)) for k, v in fm.PALETTE.items()
}
"""Layer name -> (r, g, b) 0-255."""

# Pseudo-LiDAR class ids (AnnotationContext on world/velo).
CLASS_OK, CLASS_LONG_TAIL, CLASS_MISALIGNED, CLASS_BOTH = 0, 1, 2, 3
# Depth images are stored like KITTI's depth PNGs: uint16 = metres * 256 (range 256 m, 3.9 mm steps).
DEPTH_UNITS_PER_M = 256.0

METRIC_GROUPS: dict[str, tuple[str, ...]] = {
    "eigen": ("abs_rel", "rmse_log", "delta1", "delta2", "delta3"),
    "eigen_m": ("rmse", "sq_rel"),
    "3d": ("emd_hat", "emd_tilde", "efs_hat", "efs_tilde"),
    "counts": ("num_long_tail", "num_misaligned"),
}


@dataclass(frozen=True)
class LogOptions:
    """What goes into a recording and how densely (file size is dominated by the points)."""

    jpeg_quality: int = 85
    """JPEG quality of the camera image."""
    pl_max_points: int = 60_000
    """hat/tilde PL_t are decimated (uniform stride) to at most this many points each."""
    map_max_points: int = 40_000
    """Map_t is voxel-decimated to at most this many points."""
    map_voxel_m: float = 0.2
    """Voxel size of the first decimation pass of Map_t."""
    lidar_max_points: int = 20_000
    """Velodyne scan points kept (0: do not log the raw scan)."""
    diagnostics_max_points: int = 10_000
    """Cap on each of the long-tail / misaligned highlight entities (pl_hat's class ids hold all)."""
    depth_encoding: Literal["png", "raw"] = "png"
    """Predicted depth as a 16-bit PNG (EncodedDepthImage, smaller) or a raw uint16 DepthImage."""
    point_radius_m: float = 0.04
    """Radius of pseudo-LiDAR / map points in the 3D view."""


# -- blueprint -----------------------------------------------------------------------------
def default_blueprint() -> rrb.Blueprint:
    """The default layout: 3D scene | image + 3D-Mask, predicted depth, metrics plots.

    The one place the layout is defined (rerun examples: the blueprint is data).
    """
    scene = rrb.Spatial3DView(
        name="3D scene (world)",
        origin=WORLD,
        contents=["+ /world/**", f"- /{DEPTH}", f"- /{MASK_IMAGE}"],
        overrides={LIDAR: rrb.EntityBehavior(visible=False)},
    )
    image = rrb.Spatial2DView(
        name="Image + 3D-Mask",
        origin=IMAGE,
        contents=[f"+ /{RGB}", f"+ /{MASK_IMAGE}", f"+ /{MASK_LOWER_2D}", f"+ /{MASK_UPPER_2D}"],
    )
    depth = rrb.Spatial2DView(name="Predicted depth", origin=IMAGE, contents=[f"+ /{DEPTH}"])
    plots = rrb.Tabs(
        rrb.TimeSeriesView(name="Eigen metrics", origin=f"{METRICS}/eigen"),
        rrb.TimeSeriesView(name="RMSE, SqRel (m)", origin=f"{METRICS}/eigen_m"),
        rrb.TimeSeriesView(name="EMD / EFS", origin=f"{METRICS}/3d"),
        rrb.TimeSeriesView(name="Long-tail / misaligned", origin=f"{METRICS}/counts"),
        rrb.TimeSeriesView(name="Timings (ms)", origin=f"{METRICS}/timing_ms"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(scene, rrb.Vertical(image, depth, plots, row_shares=[1, 1, 1]), column_shares=[3, 2]),
        rrb.TimePanel(timeline=FRAME_TIMELINE),
        collapse_panels=True,
    )


# -- helpers -------------------------------------------------------------------------------
def _stride_indices(n: int, cap: int) -> np.ndarray:
    if cap <= 0:
        return np.zeros(0, dtype=np.int64)
    if n <= cap:
        return np.arange(n)
    return np.linspace(0, n - 1, cap).astype(np.int64)


def voxel_decimate(points: np.ndarray, voxel_m: float, cap: int) -> np.ndarray:
    """At most ``cap`` points: uniform thinning to 4 x cap, one point per ``voxel_m`` voxel (the
    first seen), then a uniform stride down to ``cap``."""
    pts = np.asarray(points)
    if cap <= 0 or len(pts) == 0:
        return np.zeros((0, 3), np.float32)
    if len(pts) > 4 * cap:  # a uniform pre-thinning keeps the voxel pass (a sort) cheap on big maps
        pts = pts[_stride_indices(len(pts), 4 * cap)]
    pts = np.asarray(pts[:, :3], dtype=np.float32)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        return pts
    if voxel_m > 0:
        ijk = np.floor(pts / voxel_m).astype(np.int64)
        ijk -= ijk.min(axis=0)
        dims = ijk.max(axis=0) + 1
        keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]  # one int64 per voxel
        _, first = np.unique(keys, return_index=True)
        pts = pts[np.sort(first)]
    return pts[_stride_indices(len(pts), cap)]


def point_classes(long_tail: np.ndarray, misaligned: np.ndarray) -> np.ndarray:
    """(N,) uint16 class id per hat PL_t point: 0 ok, 1 long-tail, 2 misaligned, 3 both."""
    lt = np.asarray(long_tail, dtype=bool)
    mis = np.asarray(misaligned, dtype=bool)
    return (lt.astype(np.uint16) * CLASS_LONG_TAIL + mis.astype(np.uint16) * CLASS_MISALIGNED)


def depth_to_u16(depth_m: np.ndarray) -> np.ndarray:
    """Depth (metres, 0/NaN = none) to KITTI-style uint16 (metres * 256, clipped to 255.99 m)."""
    d = np.nan_to_num(np.asarray(depth_m, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.round(d * DEPTH_UNITS_PER_M), 0, 65535).astype(np.uint16)


def depth_archetype(depth_m: np.ndarray, encoding: str = "png") -> rr.DepthImage | rr.EncodedDepthImage:
    """The predicted depth for the pinhole: uint16 (1/256 m) raw, or the same losslessly as PNG."""
    u16 = depth_to_u16(depth_m)
    if encoding == "raw":
        return rr.DepthImage(u16, meter=DEPTH_UNITS_PER_M, colormap="turbo")
    import cv2

    ok, png = cv2.imencode(".png", u16, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:  # cannot happen for a 2D uint16 array; fall back to raw rather than lose the frame
        return rr.DepthImage(u16, meter=DEPTH_UNITS_PER_M, colormap="turbo")
    return rr.EncodedDepthImage(png.tobytes(), media_type="image/png", meter=DEPTH_UNITS_PER_M, colormap="turbo")


def _transform(T: np.ndarray) -> rr.Transform3D:
    T = np.asarray(T, dtype=np.float64)
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


# -- logging -------------------------------------------------------------------------------
def log_static(rec: rr.RecordingStream, calib: "Calibration") -> None:
    """World coordinates, annotation contexts, camera extrinsics and intrinsics: logged once."""
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    c = COLORS_RGB
    rec.log(
        VELO,
        rr.AnnotationContext([
            (CLASS_OK, "hat PL_t", c["pl_hat"]),
            (CLASS_LONG_TAIL, "long-tail", c["long_tail"]),
            (CLASS_MISALIGNED, "misaligned", c["misaligned"]),
            (CLASS_BOTH, "long-tail + misaligned", c["long_tail"]),
        ]),
        static=True,
    )
    rec.log(
        MASK_IMAGE,
        rr.AnnotationContext([(0, "outside 3D-Mask", (0, 0, 0, 0)), (1, "3D-Mask", (*c["mask_area"], 255))]),
        static=True,
    )
    T_velo_cam2 = np.linalg.inv(np.asarray(calib.T_cam2_velo, dtype=np.float64))
    rec.log(CAM, _transform(T_velo_cam2), static=True)
    rec.log(
        IMAGE,
        rr.Pinhole(
            image_from_camera=np.asarray(calib.K, dtype=np.float64),
            resolution=[calib.width, calib.height],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=2.0,
        ),
        static=True,
    )


@dataclass
class FrameLogger:
    """Logs FusionResults frame by frame into one RecordingStream; keeps the trajectory so far."""

    rec: rr.RecordingStream
    options: LogOptions = field(default_factory=LogOptions)
    trajectory_world: list[np.ndarray] = field(default_factory=list)
    _static_done: bool = False

    def log(self, result: "FusionResult", *, T_world_velo: np.ndarray | None = None) -> dict[str, int]:
        """Log one frame. ``T_world_velo`` overrides the frame's own pose (e.g. odometry poses
        for sequences without ground truth); with neither the LiDAR frame is the world frame.
        Returns the number of points logged per layer (for size accounting)."""
        rec, opt, c = self.rec, self.options, COLORS_RGB
        frame = result.frame
        if not self._static_done:
            log_static(rec, frame.calib)
            self._static_done = True
        rec.set_time(FRAME_TIMELINE, sequence=int(frame.index))
        rec.set_time(TIME_TIMELINE, duration=float(frame.timestamp_s))
        counts: dict[str, int] = {}

        T = T_world_velo if T_world_velo is not None else frame.T_world_velo
        if T is None:
            T = np.eye(4)
        T = np.asarray(T, dtype=np.float64)
        rec.log(VELO, _transform(T))
        self.trajectory_world.append(T[:3, 3].copy())
        path = np.asarray(self.trajectory_world if len(self.trajectory_world) > 1 else self.trajectory_world * 2)
        rec.log(TRAJECTORY, rr.LineStrips3D([path], colors=c["trajectory"], radii=0.08))

        # camera: image, 3D-Mask, boundaries, depth
        rec.log(RGB, rr.Image(np.ascontiguousarray(frame.image)).compress(jpeg_quality=opt.jpeg_quality))
        mask = result.mask
        rec.log(MASK_IMAGE, rr.SegmentationImage((np.asarray(mask.depth_m) > 0).astype(np.uint8), opacity=0.45))
        strips = {name: fm.boundary_polylines(getattr(mask, name), mask.segment_id, np.float32)
                  for name in ("lower_uv", "upper_uv", "lower_velo", "upper_velo")}
        rec.log(MASK_LOWER_2D, rr.LineStrips2D(strips["lower_uv"], colors=c["mask_lower"], radii=1.5))
        rec.log(MASK_UPPER_2D, rr.LineStrips2D(strips["upper_uv"], colors=c["mask_upper"], radii=1.5))
        rec.log(MASK_LOWER_3D, rr.LineStrips3D(strips["lower_velo"], colors=c["mask_lower"], radii=0.03))
        rec.log(MASK_UPPER_3D, rr.LineStrips3D(strips["upper_velo"], colors=c["mask_upper"], radii=0.03))
        rec.log(DEPTH, depth_archetype(result.depth_m, opt.depth_encoding))

        # 3D layers
        if opt.lidar_max_points > 0:
            pts = np.asarray(frame.points_velo, dtype=np.float32)[:, :3]
            pts = pts[_stride_indices(len(pts), opt.lidar_max_points)]
            rec.log(LIDAR, rr.Points3D(pts, colors=c["lidar"], radii=0.02))
            counts["lidar"] = len(pts)
        laser_pts = np.asarray(result.laser.points_velo, dtype=np.float32).reshape(-1, 3)
        rec.log(LASER, rr.Points3D(laser_pts, colors=c["laser"], radii=0.06))
        counts["laser"] = len(laser_pts)

        hat = np.asarray(result.pl_hat_velo, dtype=np.float32).reshape(-1, 3)
        keep = _stride_indices(len(hat), opt.pl_max_points)
        classes = point_classes(result.long_tail, result.misaligned)
        rec.log(PL_HAT, rr.Points3D(hat[keep], class_ids=classes[keep], radii=opt.point_radius_m))
        counts["pl_hat"] = len(keep)
        if result.pl_tilde_velo is not None:
            tilde = np.asarray(result.pl_tilde_velo, dtype=np.float32).reshape(-1, 3)
            rec.log(PL_TILDE, rr.Points3D(tilde[keep], colors=c["pl_tilde"], radii=opt.point_radius_m))
            counts["pl_tilde"] = len(keep)
        else:
            rec.log(PL_TILDE, rr.Clear(recursive=False))
        for path, flags, name in ((LONG_TAIL, result.long_tail, "long_tail"), (MISALIGNED, result.misaligned, "misaligned")):
            sel = hat[np.asarray(flags, dtype=bool)]
            sel = sel[_stride_indices(len(sel), opt.diagnostics_max_points)]
            rec.log(path, rr.Points3D(sel, colors=c[name], radii=1.8 * opt.point_radius_m))
            counts[name] = len(sel)
        if result.local_map is not None:
            mp = voxel_decimate(result.local_map.points_velo, opt.map_voxel_m, opt.map_max_points)
            rec.log(MAP, rr.Points3D(mp, colors=c["gt"], radii=0.03))
            counts["map"] = len(mp)
        else:
            rec.log(MAP, rr.Clear(recursive=False))

        # scalars and notes
        log_metrics(rec, result)
        for note in list(result.notes) + list(mask.diagnostics):
            rec.log(NOTES, rr.TextLog(str(note), level=rr.TextLogLevel.WARN))
        return counts


def log_metrics(rec: rr.RecordingStream, result: "FusionResult") -> None:
    """Per-frame metrics and stage timings as Scalars (None values are skipped)."""
    values = result.metrics.as_dict()
    for group, names in METRIC_GROUPS.items():
        for name in names:
            v = values.get(name)
            if v is not None and np.isfinite(float(v)):
                rec.log(f"{METRICS}/{group}/{name}", rr.Scalars(float(v)))
    for stage, ms in result.timings_ms.items():
        if ms is not None and np.isfinite(float(ms)):
            rec.log(f"{METRICS}/timing_ms/{rr.escape_entity_path_part(str(stage))}", rr.Scalars(float(ms)))


def log_bookmarks(rec: rr.RecordingStream, bookmarks: Iterable[tuple[int, str]]) -> int:
    """Log ``(frame index, note)`` bookmarks as TextLog entries on the ``frame`` timeline."""
    n = 0
    for index, note in bookmarks:
        rec.reset_time()
        rec.set_time(FRAME_TIMELINE, sequence=int(index))
        rec.log(BOOKMARKS, rr.TextLog(f"frame {int(index)}: {note}", level=rr.TextLogLevel.INFO))
        n += 1
    return n
