"""Top of the side panel: the error box (one line per kind of failure) and the status line."""

from __future__ import annotations

import logging
from typing import Any

logger = logging.getLogger("fm_viewer.app")


class StatusArea:
    def __init__(self, gui: Any) -> None:
        self.errors_md = gui.add_markdown("", visible=False)
        self.status_md = gui.add_markdown("_no sequence open_")
        self.errors: dict[str, str] = {}
        """kind -> message of every failure shown now (``sequence``, ``frame``, ``model``, ...)."""
        self._status = ""

    def set_error(self, kind: str, message: str) -> None:
        if self.errors.get(kind) != message:
            self.errors[kind] = message
            logger.warning("[%s] %s", kind, message)
            self._show_errors()

    def clear_error(self, kind: str) -> None:
        if self.errors.pop(kind, None) is not None:
            self._show_errors()

    def _show_errors(self) -> None:
        lines = [f"**⚠ {kind}:** {msg}" for kind, msg in self.errors.items()]
        self.errors_md.content = "\n\n".join(lines)
        self.errors_md.visible = bool(lines)

    def show_status(self, text: str, notices: list[str]) -> None:
        """The status line ``text``, then one italic line per notice; sent only when it changed."""
        text += "".join(f"\n\n_{n}_" for n in notices)
        if text != self._status:
            self._status = text
            self.status_md.content = text


def status_text(op: Any, drawn_key: Any, last_draw_ms: float) -> str:
    """Markdown status of the opened sequence ``op`` (``fm_viewer.app.Opened``, or None): frame,
    playback, whether the frame is computed, what is drawn, cache and timings."""
    if op is None:
        return "_no sequence open_ — use the **Sequence** tab"
    st = op.state
    pb = st.playback
    ready = op.worker.ready(st.key())
    fps = pb.achieved_fps()
    ws = op.worker.stats()
    seq = op.source.seq
    name = seq.frame_name(pb.frame) if hasattr(seq, "frame_name") else str(pb.frame)
    return (f"**{seq.name}** frame **{pb.frame}** / {pb.num_frames - 1} (`{name}`)"
            f" · {'playing' if pb.playing else 'paused'}"
            + (f" {fps:.1f} fps" if pb.playing and fps else "")
            + (" · **computing…**" if not ready else "")
            + (f" · showing frame {drawn_key.index}" if drawn_key is not None and drawn_key.index != pb.frame else "")
            + f"\n\ncache {int(ws['cached'])} frames ({ws['cache_mb']:.0f} MB)"
            + (f" · {ws['compute_ms_median']:.0f} ms/frame" if ws["computed"] else "")
            + f" · draw {last_draw_ms:.0f} ms")
