"""The 3D scene: one viser node per layer, created once and updated in place every frame.

Node tree (mirrors the transform tree)::

    /world                      identity, or inv(T_world_velo) of the current frame in follow mode
    /world/trajectory           poses so far (line segments, world frame)
    /world/ego                  T_world_velo of the current frame (Velodyne axes)
    /world/ego/camera           camera-2 frustum with the image, at T_velo_cam2
    /world/ego/{lidar, laser, mask_lower, mask_upper, pl_hat, pl_tilde, long_tail,
                misaligned, pl_b, map, pick}

Everything under ``/world/ego`` is in the *current* Velodyne frame, so coordinates stay small
(ego-centred) however far the car has driven; point clouds are sent as float32 besides. The
colour helpers at the top are pure numpy and unit-tested.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser
import viser.transforms as vtf

from . import panels as P
from .frames import Cloud, FrameBundle
from .state import LAYER_NAMES, Thresholds, ViewerState, label_points

logger = logging.getLogger(__name__)

FIXED_RGB: dict[str, tuple[int, int, int]] = {
    "lidar": (175, 175, 175),
    "laser": (0, 230, 255),
    "mask_lower": P.LOWER_RGB,
    "mask_upper": P.UPPER_RGB,
    "pl_hat": (70, 130, 255),       # the paper's figures: prediction in blue ...
    "pl_tilde": (0, 200, 150),
    "long_tail": (255, 0, 255),     # highlight colours stay clear of the green-yellow-red error scale
    "misaligned": (255, 255, 255),
    "pl_b": (255, 140, 0),
    "pl_prev": (175, 95, 255),      # the What-if A/B: the previous sensor setting's cloud, violet
    "map": (230, 60, 60),           # ... reference (Map_t) in red
    "trajectory": (240, 240, 240),
}
NEUTRAL_RGB: dict[str, tuple[int, int, int]] = {"lidar": (85, 85, 85), "map": (125, 125, 125)}
"""Reference clouds in the error colour mode: grey, so that red means a large error only."""
SIZE_FACTOR: dict[str, float] = {
    "lidar": 0.7, "laser": 2.5, "pl_hat": 1.0, "pl_tilde": 1.0, "long_tail": 1.6, "misaligned": 1.6,
    "pl_b": 1.0, "pl_prev": 1.0, "map": 0.6,
}
HEIGHT_RANGE_M = (-2.5, 2.5)
"""Colour scale of the height mode (Velodyne z; KITTI ground is at -1.73 m)."""
RANGE_RANGE_M = (0.0, 60.0)


# --------------------------------------------------------------------------- colours (pure)


def cloud_colors(points_velo: np.ndarray, mode: str, fixed: tuple[int, int, int], *,
                 error_m: np.ndarray | None = None, max_error_m: float = 2.0) -> np.ndarray:
    """(N, 3) uint8 colours of a cloud, or a (3,) uint8 colour when uniform (sent as 3 bytes).

    ``fixed``: the layer's colour; ``height``: turbo over Velodyne z; ``range``: turbo over the
    distance from the sensor; ``error``: green -> red over the per-point error (falls back to
    the layer colour for clouds without one).
    """
    pts = np.asarray(points_velo, dtype=np.float32).reshape(-1, 3)
    if mode == "height":
        return P.colormap(pts[:, 2], *HEIGHT_RANGE_M)
    if mode == "range":
        return P.colormap(np.linalg.norm(pts, axis=1), *RANGE_RANGE_M)
    if mode == "error" and error_m is not None:
        return P.error_colormap(error_m, max_error_m)
    if mode not in ("fixed", "error", "height", "range"):
        raise ValueError(f"unknown colour mode {mode!r}")
    return np.asarray(fixed, dtype=np.uint8)


def _labels_now(cloud: Cloud, n: int, thresholds: Thresholds) -> tuple[np.ndarray, np.ndarray]:
    if cloud.error_m is None:
        z = np.zeros(n, bool)
        return z, z.copy()
    if cloud.band_score is None:
        lt = cloud.long_tail[:n] if cloud.long_tail is not None else np.zeros(n, bool)
        mis = cloud.misaligned[:n] if cloud.misaligned is not None else np.zeros(n, bool)
        return lt, mis
    return label_points(cloud.error_m[:n], cloud.range_m[:n], cloud.band_score[:n], thresholds)


def live_labels(cloud: Cloud, n: int, thresholds: Thresholds) -> tuple[np.ndarray, np.ndarray]:
    """(long_tail, misaligned) of the first ``n`` points with the live thresholds.

    Same definition as fusionmapping.evaluation.diagnostics: erroneous = error > max(abs, rel * range);
    long tail = erroneous in the discontinuity band; misaligned = erroneous off it. Without a
    band score the pipeline's own labels are used. Memoised on the cloud.
    """
    return cloud.labels(n, thresholds, _labels_now)


def colors_for(cloud: Cloud, mode: str, fixed: tuple[int, int, int], n: int, max_error_m: float) -> np.ndarray:
    """Colours of the first ``n`` points of ``cloud`` (memoised per mode on the cloud)."""
    if mode == "fixed" or (mode == "error" and cloud.error_m is None):
        return np.asarray(fixed, dtype=np.uint8)

    def make(c: Cloud, m: str) -> np.ndarray:
        return cloud_colors(c.points_velo, m, fixed, error_m=c.error_m, max_error_m=max_error_m)

    cols = cloud.colors(mode, make)
    return cols if cols.ndim == 1 else cols[:n]


def set_frustum_jpeg(handle: Any, image: np.ndarray, jpeg: bytes | None) -> None:
    """Like ``handle.image = image`` but sends pre-encoded JPEG bytes (see panels.set_gui_jpeg)."""
    if jpeg is not None and hasattr(handle, "_image_data"):
        object.__setattr__(handle, "_image", image)
        handle._format = "jpeg"
        handle._image_data = jpeg
    else:
        handle.image = image


def pose_to_wxyz_position(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T, dtype=np.float64)
    return vtf.SO3.from_matrix(T[:3, :3]).wxyz, T[:3, 3].copy()


# --------------------------------------------------------------------------- the layers


@dataclass
class DrawStats:
    """What the last draw sent (for the status line and the benchmark)."""

    points_sent: int = 0
    layers_sent: list[str] = field(default_factory=list)


_EMPTY_PTS = np.zeros((1, 3), np.float32)
_EMPTY_SEGS = np.zeros((1, 2, 3), np.float32)


class SceneLayers:
    """Owns the scene nodes; :meth:`draw` updates them for a frame inside ``server.atomic()``."""

    def __init__(self, server: viser.ViserServer, *, precision: str = "float32") -> None:
        self.server = server
        self.precision = precision
        sc = server.scene
        sc.set_up_direction("+z")
        self.world = sc.add_frame("/world", show_axes=False)
        self.trajectory = sc.add_line_segments("/world/trajectory", _EMPTY_SEGS, FIXED_RGB["trajectory"],
                                               thickness=3.0, thickness_units="screen", visible=False)
        self.ego = sc.add_frame("/world/ego", show_axes=True, axes_length=1.0, axes_radius=0.04)
        self.camera = sc.add_camera_frustum("/world/ego/camera", fov=0.8, aspect=3.3, scale=1.2,
                                            thickness=2.0, thickness_units="screen", color=(255, 255, 255),
                                            visible=False, cast_shadow=False, receive_shadow=False)
        self.clouds: dict[str, Any] = {}
        for name in ("map", "lidar", "pl_b", "pl_prev", "pl_hat", "pl_tilde", "laser", "long_tail", "misaligned"):
            self.clouds[name] = sc.add_point_cloud(
                f"/world/ego/{name}", _EMPTY_PTS, FIXED_RGB[name], point_size=0.05, precision=precision,
                point_shape="circle" if name in ("laser", "long_tail", "misaligned") else "square",
                point_shading="flat", visible=False)
        self.lines = {
            name: sc.add_line_segments(f"/world/ego/{name}", _EMPTY_SEGS, FIXED_RGB[name], thickness=2.5,
                                       thickness_units="screen", visible=False)
            for name in ("mask_lower", "mask_upper")
        }
        self.pick_marker = sc.add_icosphere("/world/ego/pick", radius=0.12, color=P.PICK_RGB, visible=False,
                                            cast_shadow=False, receive_shadow=False)
        # What the browser shows now (picking uses exactly these points): per layer the points,
        # the Cloud they come from and, per shown point, its row in that Cloud.
        self.shown: dict[str, tuple[np.ndarray, Cloud | None, np.ndarray | None]] = {}
        self.visible: dict[str, bool] = {}
        self.T_display_ego = np.eye(4)
        self.stats = DrawStats()
        self._traj_len = -1
        self._drawn_key: tuple | None = None
        self.drawn_model: Any = None
        """The ModelFrame of the frame drawn last (None without a model)."""

    # -- helpers
    def _set_cloud(self, name: str, pts: np.ndarray, colors: np.ndarray, size: float, source: Cloud | None,
                   rows: np.ndarray | None = None) -> None:
        h = self.clouds[name]
        if len(pts) == 0:
            h.visible = False
            self.shown[name] = (np.zeros((0, 3), np.float32), source, np.zeros(0, np.int64))
            return
        h.points = np.ascontiguousarray(pts, dtype=np.float32)
        h.colors = colors
        h.point_size = float(size)
        h.visible = True
        self.shown[name] = (pts, source, np.arange(len(pts)) if rows is None else rows)
        self.stats.points_sent += len(pts)
        self.stats.layers_sent.append(name)

    def _hide(self, name: str) -> None:
        if name in self.clouds:
            self.clouds[name].visible = False
        elif name in self.lines:
            self.lines[name].visible = False
        self.shown.pop(name, None)

    def layer_nodes(self) -> dict[str, list[Any]]:
        """Scene handles of each GUI layer (tests read their visibility)."""
        out: dict[str, list[Any]] = {name: [] for name in LAYER_NAMES}
        out["camera"] = [self.camera]
        out["mask"] = [self.lines["mask_lower"], self.lines["mask_upper"]]
        out["trajectory"] = [self.trajectory]
        for name in self.clouds:
            out[name] = [self.clouds[name]]
        return out

    # -- the frame
    def draw(self, bundle: FrameBundle, bundle_b: FrameBundle | None, state: ViewerState,
             poses_world_velo: np.ndarray | None, *, max_error_m: float = 2.0,
             bundle_prev: FrameBundle | None = None) -> DrawStats:
        """Update every layer for ``bundle`` (call inside ``server.atomic()``); ``bundle_b`` is
        variant B's (A/B), ``bundle_prev`` the previous sensor setting's (What-if A/B)."""
        self.stats = DrawStats()
        sf = bundle.scene
        idx = sf.index
        cap = int(state.max_points)
        ps = float(state.point_size)
        mode = state.color_mode

        # Poses: ego node at the frame's pose; world node undoes it in follow mode.
        T = poses_world_velo[idx] if poses_world_velo is not None else np.eye(4)
        wxyz, pos = pose_to_wxyz_position(T)
        self.ego.wxyz, self.ego.position = wxyz, pos
        if state.follow:
            Tw = np.linalg.inv(T)
            self.world.wxyz, self.world.position = pose_to_wxyz_position(Tw)
            self.T_display_ego = Tw @ T
        else:
            self.world.wxyz, self.world.position = np.array([1.0, 0, 0, 0]), np.zeros(3)
            self.T_display_ego = T.copy()

        vis = {name: state.layer_visible(name) for name in LAYER_NAMES}
        self.visible = vis

        # Trajectory so far (world frame).
        if vis["trajectory"] and poses_world_velo is not None and idx >= 1:
            p = poses_world_velo[: idx + 1, :3, 3].astype(np.float32)
            self.trajectory.points = np.stack([p[:-1], p[1:]], axis=1)
            self.trajectory.visible = True
            self.stats.layers_sent.append("trajectory")
        else:
            self.trajectory.visible = False

        # Camera frustum with the image.
        if vis["camera"]:
            cw, cp = pose_to_wxyz_position(sf.T_velo_cam2)
            self.camera.fov = sf.fov_y_rad
            self.camera.aspect = sf.aspect
            self.camera.wxyz, self.camera.position = cw, cp
            set_frustum_jpeg(self.camera, sf.image_small, sf.image_jpeg)
            self.camera.visible = True
            self.stats.layers_sent.append("camera")
        else:
            self.camera.visible = False

        # No-model layers.
        if vis["lidar"]:
            pts = sf.lidar.points_velo[:cap]
            cols = colors_for(sf.lidar, mode, FIXED_RGB["lidar"] if mode == "fixed" else NEUTRAL_RGB["lidar"],
                              len(pts), max_error_m)
            self._set_cloud("lidar", pts, cols, ps * SIZE_FACTOR["lidar"], None)
        else:
            self._hide("lidar")
        if vis["laser"]:
            self._set_cloud("laser", sf.laser_velo, np.asarray(FIXED_RGB["laser"], np.uint8),
                            ps * SIZE_FACTOR["laser"], None)
        else:
            self._hide("laser")
        for name, segs in (("mask_lower", sf.mask_lower), ("mask_upper", sf.mask_upper)):
            h = self.lines[name]
            if vis["mask"] and len(segs):
                h.points = segs
                h.visible = True
                self.stats.layers_sent.append(name)
            else:
                h.visible = False
        if vis["map"] and sf.map_cloud is not None:
            pts = sf.map_cloud.points_velo[:cap]
            cols = colors_for(sf.map_cloud, mode, FIXED_RGB["map"] if mode == "fixed" else NEUTRAL_RGB["map"],
                              len(pts), max_error_m)
            self._set_cloud("map", pts, cols, ps * SIZE_FACTOR["map"], None)
        else:
            self._hide("map")

        # Model layers. The labelled points of the primary cloud are drawn by the highlight
        # layers *instead of* in it (same positions in two clouds would z-fight, and the
        # highlight could lose).
        model = bundle.model
        self.drawn_model = model
        primary = self.primary_cloud(model, state)
        labels = None
        if primary is not None and (vis["long_tail"] or vis["misaligned"]):
            n = min(cap, len(primary.points_velo))
            lt, mis = live_labels(primary, n, state.thresholds)
            labels = (lt & vis["long_tail"], mis & vis["misaligned"])
        for name in ("pl_hat", "pl_tilde"):
            cloud = None if model is None else (model.hat if name == "pl_hat" else model.tilde)
            if vis[name] and cloud is not None:
                pts = cloud.points_velo[:cap]
                cols = colors_for(cloud, mode, FIXED_RGB[name], len(pts), max_error_m)
                rows = None
                if cloud is primary and labels is not None:
                    rows = np.flatnonzero(~(labels[0] | labels[1]))
                    pts = pts[rows]
                    cols = cols[rows] if cols.ndim == 2 else cols
                self._set_cloud(name, pts, cols, ps * SIZE_FACTOR[name], cloud, rows)
            else:
                self._hide(name)
        for name, k in (("long_tail", 0), ("misaligned", 1)):
            if vis[name] and labels is not None:
                rows = np.flatnonzero(labels[k])
                self._set_cloud(name, primary.points_velo[rows], np.asarray(FIXED_RGB[name], np.uint8),
                                ps * SIZE_FACTOR[name], primary, rows)
            else:
                self._hide(name)
        mb = bundle_b.model if bundle_b is not None else None
        cloud_b = self.primary_cloud(mb, state) if mb is not None else None
        if vis["pl_b"] and cloud_b is not None:
            pts = cloud_b.points_velo[:cap]
            self._set_cloud("pl_b", pts, np.asarray(FIXED_RGB["pl_b"], np.uint8), ps * SIZE_FACTOR["pl_b"], cloud_b)
        else:
            self._hide("pl_b")
        mp = bundle_prev.model if bundle_prev is not None else None
        cloud_prev = self.primary_cloud(mp, state) if mp is not None else None
        if vis["pl_prev"] and cloud_prev is not None:
            self._set_cloud("pl_prev", cloud_prev.points_velo[:cap], np.asarray(FIXED_RGB["pl_prev"], np.uint8),
                            ps * SIZE_FACTOR["pl_prev"], cloud_prev)
        else:
            self._hide("pl_prev")

        # Pick marker follows the frame: it is only meaningful on the frame it was made on.
        pick = state.pick
        if pick is not None and pick.frame == idx:
            self.pick_marker.position = np.asarray(pick.point_velo, dtype=np.float64)
            self.pick_marker.visible = True
        else:
            self.pick_marker.visible = False
        self._drawn_key = (bundle.key, None if bundle_b is None else bundle_b.key)
        return self.stats

    @staticmethod
    def primary_cloud(model: Any, state: ViewerState) -> Cloud | None:
        """The cloud labels and A/B refer to: refined when refinement is on, else preliminary."""
        if model is None:
            return None
        if state.refine and model.tilde is not None:
            return model.tilde
        return model.hat

    def ray_to_ego(self, origin: tuple[float, float, float], direction: tuple[float, float, float]
                   ) -> tuple[np.ndarray, np.ndarray]:
        """A click ray (viser world coordinates) in the current Velodyne frame."""
        inv = np.linalg.inv(self.T_display_ego)
        o = inv[:3, :3] @ np.asarray(origin, dtype=np.float64) + inv[:3, 3]
        d = inv[:3, :3] @ np.asarray(direction, dtype=np.float64)
        return o, d

    def pickable(self) -> list[tuple[str, np.ndarray, Cloud, np.ndarray]]:
        """Shown predicted clouds a click can pick from: (layer, points, Cloud, row in Cloud)."""
        out = []
        for name in ("long_tail", "misaligned", "pl_tilde", "pl_hat", "pl_b"):
            entry = self.shown.get(name)
            if entry is not None and entry[1] is not None and len(entry[0]):
                out.append((name, entry[0], entry[1], entry[2]))
        return out
