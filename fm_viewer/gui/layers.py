"""Layers tab: which 3D layers are shown, how points are coloured, their size and number, follow."""

from __future__ import annotations

from typing import Any

import viser

from ..state import COLOR_MODES, LAYERS, ViewerState, assign
from . import Controller


class LayersTab:
    def __init__(self, tabs: Any, gui: Any, app: Controller, *, show_lidar: bool, max_points: int,
                 store_points: int) -> None:
        with tabs.add_tab("Layers", viser.Icon.STACK_2):
            self.layers = {}
            for spec in LAYERS:
                box = gui.add_checkbox(spec.label, initial_value=spec.default_visible
                                       or (spec.name == "lidar" and show_lidar))
                box.on_update(lambda _, name=spec.name, box=box: app.set_layer(name, bool(box.value)))
                self.layers[spec.name] = box

            self.color = gui.add_dropdown("Colour mode", COLOR_MODES, initial_value="error")
            self.color.on_update(lambda _: app.update_state(lambda s: assign(s, color_mode=self.color.value)))

            self.point_size = gui.add_slider("Point size", min=0.01, max=0.3, step=0.01, initial_value=0.05)
            self.point_size.on_update(lambda _: app.update_state(
                lambda s: assign(s, point_size=float(self.point_size.value))))

            self.max_points = gui.add_slider("Max points / cloud", min=1000, max=int(store_points), step=1000,
                                             initial_value=int(min(max_points, store_points)))
            self.max_points.on_update(lambda _: app.update_state(
                lambda s: assign(s, max_points=int(self.max_points.value))))

            self.follow = gui.add_checkbox("Follow the car", initial_value=True,
                                           hint="keep the car at the origin of the 3D view")
            self.follow.on_update(lambda _: app.update_state(lambda s: assign(s, follow=bool(self.follow.value))))

    def apply(self, state: ViewerState) -> None:
        """Copy the tab's settings into a new sequence's state."""
        state.layers = {name: bool(box.value) for name, box in self.layers.items()}
        state.color_mode = self.color.value
        state.point_size = float(self.point_size.value)
        state.max_points = int(self.max_points.value)
        state.follow = bool(self.follow.value)
