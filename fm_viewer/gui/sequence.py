"""Sequence tab: open another sequence (data root + id) in the running viewer."""

from __future__ import annotations

import os
from typing import Any

import viser

from . import Controller


class SequenceTab:
    def __init__(self, tabs: Any, gui: Any, app: Controller) -> None:
        with tabs.add_tab("Sequence", viser.Icon.FOLDER):
            self.root = gui.add_text("Data root", initial_value=os.environ.get("KITTI_ROOT", ""))
            self.seq = gui.add_text("Sequence", initial_value="")
            self.open = gui.add_button("Open", icon=viser.Icon.FOLDER_OPEN)
            self.open.on_click(lambda _: app.open_in_background(self.root.value, self.seq.value))
            self.status = gui.add_markdown("")
