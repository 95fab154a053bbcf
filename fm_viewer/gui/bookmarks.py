"""Bookmarks tab: bookmark frames with a note, jump to or delete one, record the frames seen."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import viser

import fusionmapping as fm

from ..state import BookmarkStore
from . import Controller

logger = logging.getLogger(__name__)

NONE = "(none)"


def bookmark_label(frame: int, note: str) -> str:
    return f"{frame}: {note}" if note else f"{frame}"


class BookmarksTab:
    def __init__(self, tabs: Any, gui: Any, app: Controller) -> None:
        with tabs.add_tab("Bookmarks", viser.Icon.BOOKMARK):
            self.note = gui.add_text("Note", initial_value="")
            self.add = gui.add_button("Bookmark this frame", icon=viser.Icon.BOOKMARK_PLUS)
            self.add.on_click(lambda _: app.add_bookmark(self.note.value))

            self.choice = gui.add_dropdown("Go to", (NONE,), initial_value=NONE)
            self.jump = gui.add_button("Jump")
            self.jump.on_click(lambda _: self._jump(app))
            self.delete = gui.add_button("Delete bookmark", color="red")
            self.delete.on_click(lambda _: self._delete(app))
            self.listing = gui.add_markdown("")

            self.record = gui.add_button("Record session (frames seen)", icon=viser.Icon.PLAYER_RECORD)
            self.record.on_click(lambda _: app.record_seen_frames())
            self.record_md = gui.add_markdown("")

    def selected_frame(self) -> int | None:
        """Frame of the bookmark chosen in the dropdown, or None."""
        value = self.choice.value
        if value == NONE:
            return None
        try:
            return int(value.split(":", 1)[0])
        except ValueError:
            return None

    def _jump(self, app: Controller) -> None:
        frame = self.selected_frame()
        if frame is not None:
            app.go_to_frame(frame)

    def _delete(self, app: Controller) -> None:
        frame = self.selected_frame()
        if frame is not None:
            app.delete_bookmark(frame)

    def show(self, bookmarks: BookmarkStore | None) -> None:
        """List ``bookmarks`` (None: no sequence open) in the dropdown and below it."""
        items = bookmarks.items if bookmarks is not None else []
        options = tuple(bookmark_label(b.frame, b.note) for b in items) or (NONE,)
        self.choice.options = options
        self.choice.value = options[0]
        if bookmarks is not None:
            where = bookmarks.path
            self.listing.content = (
                "\n".join(f"- frame **{b.frame}**: {b.note or '_no note_'}" for b in items) or "_no bookmarks_"
            ) + (f"\n\nsaved to `{where}`" if where else "")


@dataclass
class RecordJob:
    """The Record control's job: run the pipeline over ``frames`` and write a rerun session."""

    models: Any
    """``fm_viewer.frames.ModelRunner`` the viewer computes with."""
    opened: Any
    """``fm_viewer.app.Opened``: the sequence, its poses and bookmarks."""
    frames: list[int]
    variant: str
    refine: bool
    sessions_dir: Path
    sensor: Any = None
    """The what-if sensor setting (``fusionmapping.SensorConfig``) the frames are computed under."""

    def run(self, tab: BookmarksTab, set_error: Callable[[str, str], None]) -> None:
        """Record, saying how it goes in ``tab``; a failure goes to ``set_error("record", ...)``."""
        from .. import session

        op = self.opened
        try:
            out = session.new_session_dir(self.sessions_dir, f"{op.source.seq.name}_{self.variant}")
            tab.record_md.content = f"recording {len(self.frames)} frames to `{out}` …"
            results = (self.models.process(op.source.seq, i, self.variant, self.refine, sensor=self.sensor)
                       for i in self.frames)
            summary = session.record_session(
                results, out, total=len(self.frames), poses_world_velo=op.source.poses_world_velo,
                bookmarks={b.frame: b.note for b in op.bookmarks.items},
                run_info={"command": "fm-viewer (Record control)", "sequence": str(op.source.seq.name),
                          "data_root": str(op.data_root), "variant": self.variant, "refine": self.refine,
                          "frames": self.frames,
                          "sensor_config": self.sensor.as_json() if self.sensor is not None else None})
            tab.record_md.content = (f"recorded {summary.num_frames} frames to `{summary.session_dir}` "
                                     f"({summary.mb_per_frame:.2f} MB/frame); "
                                     f"replay: `fm-viewer replay {summary.session_dir}`")
        except Exception as e:  # noqa: BLE001 - shown in the page; the viewer keeps running
            logger.error("recording failed: %s", fm.one_line(e), exc_info=not isinstance(e, fm.FusionMappingError))
            set_error("record", f"recording failed: {fm.one_line(e)}")
            tab.record_md.content = ""
