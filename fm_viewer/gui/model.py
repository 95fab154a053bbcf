"""Model tab: fusion variant A, F_refine on / off, A/B compare with variant B, retry, the frame's notes."""

from __future__ import annotations

from typing import Any

import viser

from ..state import NO_MODEL, ViewerState, assign
from . import Controller


class ModelTab:
    def __init__(self, tabs: Any, gui: Any, app: Controller, *, variants: list[str], default_variant: str,
                 refine: bool) -> None:
        options = (NO_MODEL, *variants)
        with tabs.add_tab("Model", viser.Icon.BRAIN):
            self.variant = gui.add_dropdown("Variant (A)", options, initial_value=default_variant)
            self.variant.on_update(lambda _: app.set_variant(self.variant.value))

            self.refine = gui.add_checkbox("Refinement (F_refine)", initial_value=refine)
            self.refine.on_update(lambda _: app.update_state(lambda s: assign(s, refine=bool(self.refine.value))))

            self.ab = gui.add_checkbox("A/B compare", initial_value=False,
                                       hint="show a second variant's cloud (orange) beside A")
            self.ab.on_update(lambda _: app.update_state(lambda s: assign(s, ab_mode=bool(self.ab.value))))

            b_default = "none" if "none" in variants else variants[0]
            self.variant_b = gui.add_dropdown("Variant (B)", options, initial_value=b_default)
            self.variant_b.on_update(lambda _: app.update_state(
                lambda s: assign(s, variant_b=self.variant_b.value)))

            self.retry = gui.add_button("Retry failed frames", icon=viser.Icon.REFRESH)
            self.retry.on_click(lambda _: app.retry_failed())

            self.notes = gui.add_markdown("")

    def apply(self, state: ViewerState) -> None:
        """Copy the tab's settings into a new sequence's state."""
        state.variant = self.variant.value
        state.variant_b = self.variant_b.value
        state.refine = bool(self.refine.value)
        state.ab_mode = bool(self.ab.value)

    def show_notes(self, notes: list[str]) -> None:
        self.notes.content = "\n".join(f"- {n}" for n in notes) if notes else ""
