"""Metrics folder: the frame's metrics table (A, and B in A/B mode) and a plot along the sequence."""

from __future__ import annotations

from typing import Any

import numpy as np
from viser import uplot

from .. import panels as P
from ..frames import ModelFrame
from ..state import METRIC_LABELS, METRIC_NAMES, MetricsHistory
from . import Controller

PLOT_COLOURS = ("#4a8cff", "#ff8c00")
"""Line colours of variant A and variant B."""


class MetricsFolder:
    def __init__(self, gui: Any, app: Controller) -> None:
        with gui.add_folder("Metrics"):
            self.table = gui.add_markdown("_no model metrics yet_")
            self.plot_metric = gui.add_dropdown("Plot", tuple(METRIC_LABELS[m] for m in METRIC_NAMES),
                                                initial_value=METRIC_LABELS["abs_rel"])
            self.plot_metric.on_update(lambda _: app.update_state(lambda s: None))   # redraw
            self.plot = gui.add_uplot(
                data=(np.array([0.0, 1.0]), np.array([np.nan, np.nan])),
                series=(uplot.Series(label="frame"), uplot.Series(label="A", stroke=PLOT_COLOURS[0], width=2)),
                scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)},
                aspect=2.2)

    def show(self, m: ModelFrame | None, mb: ModelFrame | None, history: MetricsHistory,
             keys: list[tuple[str, bool]]) -> None:
        """Table of A (``m``) and B (``mb``); plot of the chosen metric for the (variant, refine) ``keys``."""
        rows = []
        for tag, mf in (("A", m), ("B", mb)):
            if mf is not None:
                rows.append((f"{tag}: {mf.variant}{' + refine' if mf.tilde is not None else ''}", mf.metrics))
        text = P.metrics_markdown(rows)
        if m is not None and m.error_stats.get("num_pixels"):
            es = m.error_stats
            text += (f"\n\nvs projected LiDAR ({int(es['num_pixels'])} px): mean |err| {P.fmt(es.get('mae_m'), 2)} m, "
                     f"median {P.fmt(es.get('median_m'), 2)} m")
        self.table.content = text
        metric = {METRIC_LABELS[k]: k for k in METRIC_NAMES}[self.plot_metric.value]
        data = history.aligned(metric, keys)
        if len(data[0]) < 2:  # uPlot needs two x values
            data = tuple(np.r_[d, d] if i else np.r_[d, d + 1] for i, d in enumerate(data)) if len(data[0]) else \
                (np.array([0.0, 1.0]),) + tuple(np.array([np.nan, np.nan]) for _ in keys)
        series = [uplot.Series(label="frame")] + [
            uplot.Series(label=f"{'AB'[i]}: {v}", stroke=PLOT_COLOURS[i], width=2) for i, (v, _) in enumerate(keys)]
        if len(self.plot.series) != len(series):
            self.plot.series = tuple(series)
        self.plot.data = data

    def clear(self, index: int) -> None:
        self.table.content = f"_frame {index} could not be read: no metrics_"
