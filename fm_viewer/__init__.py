"""fm-viewer: the browser debugger for FusionMapping (viser), plus rerun recording and replay.

    fm-viewer                      # the bundled synthetic sequence, shipped weights; prints the URL
    fm-viewer --sequence 05        # a KITTI sequence under $KITTI_ROOT (or --data-root)
    fm-viewer record / replay      # rerun sessions (fm_viewer.record, fm_viewer.replay)

Library use::

    from fm_viewer import AppConfig, ViewerApp
    app = ViewerApp(AppConfig(port=8080))
    app.open(data_root, "00")
    print(app.url); app.serve_forever()

Modules: ``app`` (threads, the opened sequence, drawing), ``gui`` (the side panel, one module
per folder or tab), ``config`` (``AppConfig``, the pipelines it loads), ``state`` (pure state
logic), ``scene`` (3D layers), ``panels`` (2D panel images), ``frames`` (what a frame looks like
to the viewer), ``worker`` (background precompute + LRU cache), ``session`` (a recorded session
folder), ``rr_log`` (its rerun layout), ``record`` / ``replay`` (the two commands), ``bench``
(``python -m fm_viewer.bench``). fm_viewer
reaches fusionmapping only through its public API (``import fusionmapping as fm``).

Names are imported lazily so that ``import fm_viewer`` (e.g. for ``fm-viewer replay``) loads
neither viser nor torch.
"""

from __future__ import annotations

from typing import Any

__all__ = ["AppConfig", "ViewerApp", "ViewerState"]

_LAZY = {"AppConfig": "fm_viewer.config", "ViewerApp": "fm_viewer.app", "ViewerState": "fm_viewer.state"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'fm_viewer' has no attribute {name!r}")
