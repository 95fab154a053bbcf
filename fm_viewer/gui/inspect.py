"""Inspect tab: pick a predicted point by clicking it in the 3D view; what is known about it."""

from __future__ import annotations

from typing import Any

import numpy as np
import viser

from .. import panels as P
from ..frames import Cloud, FrameBundle
from ..scene import SceneLayers, live_labels
from ..state import PickResult, ViewerState, pick_on_ray


def nearest_shown_point(scene: SceneLayers, ray_origin: Any, ray_direction: Any) -> tuple[str, int, Cloud] | None:
    """(layer, row, cloud) of the shown predicted point nearest the click ray's origin among those
    close to the ray, or None. Highlighted long-tail / misaligned points count as rows of the cloud
    they were drawn from (hat or tilde PL_t). Call it under the app's draw lock."""
    o, d = scene.ray_to_ego(ray_origin, ray_direction)
    best = None
    for layer, pts, cloud, rows in scene.pickable():
        j = pick_on_ray(o, d, pts)
        if j is None:
            continue
        t = float((pts[j] - o) @ (d / np.linalg.norm(d)))
        if best is None or t < best[0] - 0.05:
            best = (t, layer, int(rows[j]), cloud)
    if best is None:
        return None
    _, layer, row, cloud = best
    if layer in ("long_tail", "misaligned"):
        layer = "pl_tilde" if cloud is getattr(scene.drawn_model, "tilde", None) else "pl_hat"
    return layer, row, cloud


def picked_point(layer: str, i: int, cloud: Cloud, frame: int, state: ViewerState,
                 bundle: FrameBundle | None) -> PickResult:
    """What is known about row ``i`` of ``cloud``: position, pixel, depths, Map_t error, live label."""
    lt, mis = live_labels(cloud, min(state.max_points, len(cloud.points_velo)), state.thresholds)
    u, v = (int(x) for x in cloud.uv[i])
    err = float(cloud.error_m[i]) if cloud.error_m is not None and np.isfinite(cloud.error_m[i]) else None
    gt = float(cloud.gt_depth_m[i]) if cloud.gt_depth_m is not None and cloud.gt_depth_m[i] > 0 else None
    return PickResult(layer=layer, frame=frame, point_velo=tuple(float(x) for x in cloud.points_velo[i]),
                      pixel_uv=(u, v), depth_m=float(cloud.depth_m[i]), error_m=err,
                      label="long-tail" if lt[i] else ("misaligned" if mis[i] else "ok"),
                      lidar_depth_m=bundle.scene.lidar_depth_at(u, v) if bundle is not None else None,
                      gt_depth_m=gt)


class InspectTab:
    def __init__(self, tabs: Any, gui: Any) -> None:
        with tabs.add_tab("Inspect", viser.Icon.POINTER):
            self.pick_on = gui.add_checkbox("Pick on click", initial_value=True)
            self.result = gui.add_markdown("_click a predicted point in the 3D view_")

    def show(self, res: PickResult | None) -> None:
        """Describe the picked point (``None``: nothing near the click)."""
        if res is None:
            self.result.content = "_no predicted point near the click (enable hat/tilde PL_t and a variant)_"
            return
        (x, y, z), (u, v) = res.point_velo, res.pixel_uv
        gt = f"\n- ground-truth depth: {res.gt_depth_m:.2f} m" if res.gt_depth_m else ""
        self.result.content = (
            f"**{res.layer}** point at ({x:.2f}, {y:.2f}, {z:.2f}) m\n\n"
            f"- pixel (u, v): **({u}, {v})**\n- predicted depth: **{res.depth_m:.2f} m**\n"
            f"- error to Map_t: **{P.fmt(res.error_m, 2)} m**\n- label: **{res.label}**\n"
            f"- LiDAR depth at pixel: {P.fmt(res.lidar_depth_m, 2)} m" + gt)
