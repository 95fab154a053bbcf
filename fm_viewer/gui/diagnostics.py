"""Diagnostics tab: live long-tail / misalignment thresholds and the labelled point counts."""

from __future__ import annotations

from typing import Any

import viser

from ..frames import Cloud, ModelFrame
from ..scene import live_labels
from ..state import Thresholds
from . import Controller


class DiagnosticsTab:
    def __init__(self, tabs: Any, gui: Any, app: Controller) -> None:
        th = Thresholds()
        with tabs.add_tab("Diagnostics", viser.Icon.ALERT_TRIANGLE):
            self.err_abs = gui.add_slider("Error ≥ (m)", min=0.05, max=3.0, step=0.05,
                                          initial_value=round(th.error_abs_m, 2))
            self.err_rel = gui.add_slider("… and ≥ range ×", min=0.0, max=0.2, step=0.005,
                                          initial_value=round(th.error_rel, 3))
            self.band = gui.add_slider("Band residual >", min=0.005, max=0.3, step=0.005,
                                       initial_value=round(th.band_rel_residual, 3),
                                       hint="depth-discontinuity band: relative plane-fit residual")
            for slider in (self.err_abs, self.err_rel, self.band):
                slider.on_update(lambda _: app.set_thresholds(self.thresholds()))
            self.counts = gui.add_markdown("")

    def thresholds(self) -> Thresholds:
        return Thresholds(error_abs_m=float(self.err_abs.value), error_rel=float(self.err_rel.value),
                          band_rel_residual=float(self.band.value))

    def show_counts(self, m: ModelFrame | None, primary: Cloud | None, max_points: int, thresholds: Thresholds) -> None:
        """Counts of the labelled points of the ``primary`` cloud (hat or tilde PL_t of ``m``)."""
        if m is None or primary is None:
            self.counts.content = "_choose a variant to label points_"
            return
        n = min(max_points, len(primary.points_velo))
        lt, mis = live_labels(primary, n, thresholds)
        frac = primary.total / max(1, len(primary.points_velo))
        which_cloud = "tilde PL_t" if primary is m.tilde else "hat PL_t"
        self.counts.content = (
            f"**{which_cloud}**, {n} of {primary.total} points shown\n\n"
            f"- long-tail: **{int(lt.sum())}** shown (≈{int(lt.sum() * frac)} in the full cloud)\n"
            f"- misaligned: **{int(mis.sum())}** shown (≈{int(mis.sum() * frac)} in the full cloud)\n\n"
            f"pipeline (default thresholds, hat PL_t): {m.metrics.get('num_long_tail')} long-tail, "
            f"{m.metrics.get('num_misaligned')} misaligned")

    def clear(self) -> None:
        self.counts.content = ""
