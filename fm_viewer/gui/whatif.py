"""What-if tab: a new platform's sensor setting (laser plane, 3D-Mask extents, Map_t scans, stride)
with an A/B of the previous setting beside the new one, and saving it as the sensor config file.

A slider move is committed once the sliders have been still for :data:`COMMIT_AFTER_S` (a drag
sends many values; only where the user stops is a setting worth computing, and the previous
setting of the A/B is then the one before the drag, not a value passed on the way). The app
recomputes the current frame under the new setting (:meth:`Controller.set_sensor`); the frame
cache is keyed on the setting, so a frame of the old one is never shown as the new one.

The A/B: the previous setting's mask and depth panels below the new ones, its pseudo-LiDAR as a
layer of its own (``pl_prev``, violet; Layers tab) and a metrics table with the change.
"""

from __future__ import annotations

import threading
from typing import Any, Callable

import numpy as np
import viser

import fusionmapping as fm

from .. import panels as P
from ..frames import FrameBundle
from ..state import ViewerState, assign
from . import Controller
from .images import no_model_panel

COMMIT_AFTER_S = 0.35
"""A setting is committed this long after the last slider move."""

SLIDERS: dict[str, tuple[str, float, float, float, str]] = {
    "laser_height_m": ("Laser height (m)", 0.1, 3.0, 0.05,
                       "laser plane above the ground (scans sliced from the 3D LiDAR)"),
    "mask_below_m": ("3D-Mask below L_l (m)", 0.0, 3.0, 0.05, "lower boundary: the scan shifted down (Eq. 4)"),
    "mask_above_m": ("3D-Mask above L_u (m)", 0.0, 3.0, 0.05, "upper boundary: the scan shifted up (Eq. 5)"),
    "map_num_scans": ("Map_t scans", 1, 20, 1, "scans merged into the local map Map_t (Eq. 3)"),
    "stride": ("Pixel stride", 1, 16, 1, "back-project every stride-th pixel into pseudo-LiDAR"),
}
"""Sensor config field -> (label, min, max, step, hint) of its slider."""

OWN_SCAN_SOURCES = ("native", "scanner")
"""``LaserScan.source`` of a scan the frame brings (not sliced out of the 3D scan at the laser height)."""

DELTA_ROWS: tuple[tuple[str, str, int], ...] = (
    ("mask_px", "3D-Mask pixels (%)", 2), ("points", "hat PL_t points", 0), ("abs_rel", "AbsRel", 3),
    ("rmse", "RMSE (m)", 2), ("delta1", "δ<1.25", 3), ("efs_hat", "EFS hat (m²)", 3), ("emd_hat", "EMD hat (m)", 3),
    ("efs_tilde", "EFS tilde (m²)", 3), ("emd_tilde", "EMD tilde (m)", 3), ("num_long_tail", "long-tail pts", 0),
    ("num_misaligned", "misaligned pts", 0),
)
"""Rows of the A/B table: (key, label, digits)."""


def sensor_from_values(values: dict[str, float]) -> fm.SensorConfig:
    """The setting of the sliders' ``values`` (rounded to the millimetre / whole numbers, so the
    same position is always the same cache key)."""
    out: dict[str, Any] = {}
    for name, v in values.items():
        step = SLIDERS[name][3]
        out[name] = int(round(v)) if isinstance(step, int) else round(float(v), 3)
    return fm.SensorConfig(**out)


def describe_sensor(s: fm.SensorConfig | None) -> str:
    """One line: ``laser 1.20 m · mask −1.20 / +0.80 m · Map_t 5 scans · stride 4``."""
    if s is None:
        return "the sequence's own"
    return (f"laser {P.fmt(s.laser_height_m, 2)} m · mask −{P.fmt(s.mask_below_m, 2)} / +{P.fmt(s.mask_above_m, 2)} m"
            f" · Map_t {s.map_num_scans} scans · stride {s.stride}")


def bundle_numbers(bundle: FrameBundle) -> dict[str, float | int | None]:
    """What the A/B table compares for one bundle: mask coverage (% of pixels), hat PL_t's point
    count and the frame metrics (None where a number needs the model)."""
    out: dict[str, float | int | None] = {"mask_px": 100.0 * float(bundle.scene.mask_coverage)}
    m = bundle.model
    out["points"] = int(m.hat.total) if m is not None else None
    for key, _, _ in DELTA_ROWS[2:]:
        out[key] = m.metrics.get(key) if m is not None else None
    return out


def delta_markdown(new: FrameBundle, prev: FrameBundle | None) -> str:
    """Markdown table: previous, new and new − previous of :func:`bundle_numbers`."""
    a = bundle_numbers(new)
    if prev is None:
        return "| | new |\n|---|---:|\n" + "\n".join(f"| {label} | {P.fmt(a[k], d) if d else P.fmt(a[k])} |"
                                                   for k, label, d in DELTA_ROWS)
    b = bundle_numbers(prev)
    lines = ["| | previous | new | Δ |", "|---|---:|---:|---:|"]
    for k, label, d in DELTA_ROWS:
        pa, pb = a[k], b[k]
        delta = (pa - pb) if pa is not None and pb is not None else None
        show = (lambda v: P.fmt(v)) if d == 0 else (lambda v, d=d: P.fmt(v, d))
        sign = "+" if delta is not None and delta > 0 else ""
        lines.append(f"| {label} | {show(pb)} | {show(pa)} | {sign}{show(delta)} |")
    return "\n".join(lines)


class _Debounce:
    """Calls ``fn`` once, ``delay_s`` after the last :meth:`poke` (on a timer thread)."""

    def __init__(self, delay_s: float, fn: Callable[[], None]) -> None:
        self.delay_s, self._fn = delay_s, fn
        self._timer: threading.Timer | None = None
        self._lock = threading.Lock()

    def poke(self) -> None:
        with self._lock:
            if self._timer is not None:
                self._timer.cancel()
            self._timer = threading.Timer(self.delay_s, self._fn)
            self._timer.daemon = True
            self._timer.start()


class WhatIfTab:
    def __init__(self, tabs: Any, gui: Any, app: Controller) -> None:
        self._app = app
        self._syncing = False
        self._commit = _Debounce(COMMIT_AFTER_S, self._commit_now)
        with tabs.add_tab("What-if", viser.Icon.ADJUSTMENTS):
            self.intro = gui.add_markdown(
                "A new platform's sensors: a change recomputes the current frame; A/B shows the previous "
                "setting beside it.")
            self.laser_note = gui.add_markdown("", visible=False)
            self.sliders: dict[str, Any] = {}
            for name, (label, lo, hi, step, hint) in SLIDERS.items():
                h = gui.add_slider(label, min=lo, max=hi, step=step, initial_value=lo, hint=hint)
                h.on_update(lambda _: self._moved())
                self.sliders[name] = h
            self.compare = gui.add_checkbox("A/B: previous setting beside the new", initial_value=True,
                                            hint="previous mask and depth panels, its cloud (violet) and the change")
            self.compare.on_update(lambda _: app.update_state(
                lambda s: assign(s, compare_sensor=bool(self.compare.value))))
            self.reset = gui.add_button("Reset to the sequence's own", icon=viser.Icon.ARROW_BACK_UP)
            self.reset.on_click(lambda _: app.reset_sensor())
            self.save = gui.add_button("Save as sensor config", icon=viser.Icon.DEVICE_FLOPPY)
            self.save.on_click(lambda _: app.save_sensor_config())
            self.file_md = gui.add_markdown("")
            self.setting_md = gui.add_markdown("")
            self.table = gui.add_markdown("")
            blank = P.placeholder(320, 100, "no comparison yet: move a slider")
            self.new_mask = gui.add_image(blank, label="New: image + 3D-Mask", format="jpeg")
            self.prev_mask = gui.add_image(blank, label="Previous: image + 3D-Mask", format="jpeg")
            self.new_depth = gui.add_image(blank, label="New: predicted depth", format="jpeg")
            self.prev_depth = gui.add_image(blank, label="Previous: predicted depth", format="jpeg")

    # -- the sliders
    def values(self) -> dict[str, float]:
        return {name: h.value for name, h in self.sliders.items()}

    def _moved(self) -> None:
        if not self._syncing:
            self._commit.poke()

    def _commit_now(self) -> None:
        try:
            sensor = sensor_from_values(self.values())
        except fm.ConfigError as e:        # e.g. both mask extents at 0: said in the tab, not committed
            self.file_md.content = f"**not applied:** {e}"
            return
        self._app.set_sensor(sensor)

    def commit(self) -> None:
        """Commit the sliders' setting now (tests; the page commits after :data:`COMMIT_AFTER_S`)."""
        self._commit_now()

    def show_setting(self, sensor: fm.SensorConfig, previous: fm.SensorConfig | None) -> None:
        """Put the sliders at ``sensor`` (without committing anything) and say what is compared."""
        self._syncing = True
        try:
            for name, h in self.sliders.items():
                v = getattr(sensor, name)
                if v is not None:
                    if v > h.max:
                        h.max = v
                    h.value = v
        finally:
            self._syncing = False
        self.setting_md.content = (f"**now:** {describe_sensor(sensor)}"
                                   + (f"\n\n**previous:** {describe_sensor(previous)}" if previous is not None else ""))

    def show_file(self, text: str) -> None:
        self.file_md.content = text

    # -- the A/B
    def show(self, bundle: FrameBundle, prev: FrameBundle | None, state: ViewerState) -> None:
        """The A/B of the current frame: new against previous (``prev``, None while it computes)."""
        own_scan = bundle.scene.laser_source in OWN_SCAN_SOURCES
        self.laser_note.visible = own_scan
        if own_scan:
            self.laser_note.content = (f"_L_t is the frame's own planar scan ({bundle.scene.laser_source}): the laser "
                                       "height does not move it; where the platform states no ground height it "
                                       "sets the ground the laser-only depth assumes (scan plane − height)._")
        on = state.comparing_sensor
        for h in (self.new_mask, self.prev_mask, self.new_depth, self.prev_depth):
            h.visible = on
        if not on:
            self.table.content = ""
            return
        self.table.content = delta_markdown(bundle, prev) + ("" if prev is not None else
                                                             "\n\n_previous setting: computing…_")
        sf = bundle.scene
        h, w = sf.overlay.shape[:2]
        P.set_gui_jpeg(self.new_mask, sf.overlay, sf.overlay_jpeg)
        if prev is not None:
            P.set_gui_jpeg(self.prev_mask, prev.scene.overlay, prev.scene.overlay_jpeg)
        else:
            P.set_gui_jpeg(self.prev_mask, *_computing_panel(h, w))
        for handle, b in ((self.new_depth, bundle), (self.prev_depth, prev)):
            if b is None:
                P.set_gui_jpeg(handle, *_computing_panel(h, w))
            elif b.model is None:
                P.set_gui_jpeg(handle, *no_model_panel(h, w))
            else:
                P.set_gui_jpeg(handle, b.model.depth_panel, b.model.depth_jpeg)


_COMPUTING: dict[tuple[int, int], tuple[np.ndarray, bytes]] = {}


def _computing_panel(height: int, width: int) -> tuple[np.ndarray, bytes]:
    """(image, JPEG) placeholder of the previous setting's panel while it computes, memoised per size."""
    if (height, width) not in _COMPUTING:
        img = P.placeholder(width, height, "previous setting: computing")
        _COMPUTING[(height, width)] = (img, P.encode_jpeg(img))
    return _COMPUTING[(height, width)]
