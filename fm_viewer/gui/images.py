"""2D panels folder: the camera image with the 3D-Mask, the predicted depth, the per-pixel error."""

from __future__ import annotations

from typing import Any

import numpy as np

from .. import panels as P
from ..frames import FrameBundle
from ..state import PickResult
from . import Controller

SHOW_OPTIONS = ("all", "image + mask", "depth", "error")

_NO_MODEL_PANELS: dict[tuple[int, int], tuple[np.ndarray, bytes]] = {}


def no_model_panel(height: int, width: int) -> tuple[np.ndarray, bytes]:
    """(image, JPEG) placeholder of a panel that needs a model, memoised per size."""
    if (height, width) not in _NO_MODEL_PANELS:
        img = P.placeholder(width, height, "no model: choose a variant in the Model tab")
        _NO_MODEL_PANELS[(height, width)] = (img, P.encode_jpeg(img))
    return _NO_MODEL_PANELS[(height, width)]


class ImagesFolder:
    def __init__(self, gui: Any, app: Controller, panel_width: int) -> None:
        with gui.add_folder("2D panels"):
            self.which = gui.add_dropdown("Show", SHOW_OPTIONS, initial_value="all")
            self.which.on_update(lambda _: app.update_state(lambda s: None))     # redraw

            blank = P.placeholder(panel_width, max(1, panel_width * 376 // 1241), "waiting for the first frame")
            self.img = gui.add_image(blank, label="Image + 3D-Mask (L_l blue, L_u green)", format="jpeg",
                                     jpeg_quality=85)
            self.depth = gui.add_image(blank, label="Predicted depth (near red, far blue)", format="jpeg",
                                       jpeg_quality=85)
            self.err = gui.add_image(blank, label="|depth − LiDAR| per pixel (green 0 → red ≥ 2 m)",
                                     format="jpeg", jpeg_quality=85)

    def show(self, bundle: FrameBundle, pick: PickResult | None) -> None:
        """Draw the panels of ``bundle``; ``pick`` (on this frame) is marked in each."""
        sf = bundle.scene

        def show(handle: Any, img: np.ndarray, jpeg: bytes | None) -> None:
            if pick is not None:  # the marked pixel changes the image: encode it now
                P.set_gui_jpeg(handle, img, P.encode_jpeg(P.mark_pixel(img, pick.pixel_uv, sf.image_size[0])))
            else:
                P.set_gui_jpeg(handle, img, jpeg)

        which = self.which.value
        self.img.visible = which in ("all", "image + mask")
        self.depth.visible = which in ("all", "depth")
        self.err.visible = which in ("all", "error")
        if self.img.visible:
            show(self.img, sf.overlay, sf.overlay_jpeg)
        m = bundle.model
        placeholder = no_model_panel(*sf.overlay.shape[:2])
        if self.depth.visible:
            if m is not None:
                show(self.depth, m.depth_panel, m.depth_jpeg)
            else:
                P.set_gui_jpeg(self.depth, *placeholder)
        if self.err.visible:
            if m is not None:
                show(self.err, m.error_panel, m.error_jpeg)
            else:
                P.set_gui_jpeg(self.err, *placeholder)

    def clear(self, width: int, height: int, index: int) -> None:
        """Frame ``index`` could not be computed: every panel shows a placeholder saying so."""
        img = P.placeholder(width, height, f"frame {index}: no data (see the note)")
        jpeg = P.encode_jpeg(img)
        for handle in (self.img, self.depth, self.err):
            P.set_gui_jpeg(handle, img, jpeg)
