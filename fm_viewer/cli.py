"""``fm-viewer``: serve the browser debugger (default), or ``record`` / ``replay`` a session.

    fm-viewer                                   # the bundled synthetic sequence, shipped weights
    fm-viewer --sequence 05 --data-root ROOT    # KITTI odometry (ROOT defaults to $KITTI_ROOT)
    fm-viewer --data-root .../raw --sequence 2011_09_26_drive_0001_sync     # KITTI raw
    fm-viewer --bag run1.mcap [--laser-topic /scan ...]                      # a ROS 1 / ROS 2 bag or MCAP
    fm-viewer record --sequence 05 ...          # see fm_viewer.record
    fm-viewer replay [SESSION]                  # see fm_viewer.replay
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import fusionmapping as fm

from .config import AppConfig

SUBCOMMANDS = {"record": "fm_viewer.record", "replay": "fm_viewer.replay"}

KITTI_HINT = (
    "Point the viewer at KITTI with --data-root ROOT (or export KITTI_ROOT=ROOT): for odometry, ROOT "
    "holds sequences/<id>/{image_2,velodyne,calib.txt} (and poses/<id>.txt); for raw drives, ROOT holds "
    "<date>/<date>_drive_<nnnn>_sync/ and <date>/calib_*.txt. Without --sequence the viewer opens the "
    "bundled synthetic sequence."
)


@dataclass
class ServeConfig(AppConfig, fm.SequenceArgs):
    """Open a sequence in the browser debugger (prints the URL to open).

    Other verbs: ``fm-viewer record --help`` (write a rerun session), ``fm-viewer replay --help``.
    """

    log_level: str = "INFO"
    """Logging level (DEBUG, INFO, WARNING)."""

    def app_config(self) -> AppConfig:
        """The :class:`~fm_viewer.app.AppConfig` part (everything but what to open)."""
        return AppConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(AppConfig)})


def resolve_sequence(cfg: fm.SequenceArgs) -> tuple[Path, str]:
    """(data root, sequence id) to open (``fusionmapping.resolve_sequence``), checked to be there
    before any server starts; raises FusionMappingError naming what is missing."""
    if cfg.data_root is None and cfg.sequence is None:
        print("fm-viewer: preparing the bundled synthetic sequence (generated on first use) ...", flush=True)
    root, seq_id = fm.resolve_sequence(cfg, hint=KITTI_HINT)
    try:
        ids = fm.available_sequences(root)
    except fm.FusionMappingError as e:
        raise fm.DataError(root, f"cannot list sequences: {e}. " + KITTI_HINT) from None
    if seq_id not in ids:
        # open_sequence's message says where it looked and what is there
        try:
            fm.open_sequence(root, seq_id)
        except fm.FusionMappingError as e:
            raise fm.DataError(None, f"{e}. {KITTI_HINT}") from None
    return root, seq_id


def serve(argv: list[str], prog: str = "fm-viewer") -> int:
    import tyro

    cfg = tyro.cli(ServeConfig, args=argv, prog=prog)
    logging.basicConfig(level=getattr(logging, cfg.log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    root, seq_id = resolve_sequence(cfg)   # missing -> clear error, non-zero exit, no server
    # a bag is opened here, with its topic / calibration flags (and indexed on first use)
    bag = fm.open_sequence(root, seq_id, bag=cfg.bag_options()) if fm.is_bag_path(root) else None

    from .app import ViewerApp

    app = ViewerApp(cfg.app_config())
    if cfg.port != app.port:
        print(f"fm-viewer: port {cfg.port} is busy; using {app.port}", flush=True)
    for note in app.notices.values():
        print(f"fm-viewer: note: {note}", flush=True)
    ok = app.open(root, seq_id, sequence=bag)
    if not ok:
        print(f"fm-viewer: error: {app.errors.get('sequence')} (shown in the page; the server keeps serving)",
              file=sys.stderr, flush=True)
    print(f"fm-viewer: {seq_id} under {root}", flush=True)
    print(f"fm-viewer: open {app.url}  (Ctrl+C to stop)", flush=True)
    app.serve_forever()
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] in SUBCOMMANDS:
            module = importlib.import_module(SUBCOMMANDS[argv[0]])
            return int(module.main(argv[1:], prog=f"fm-viewer {argv[0]}") or 0)
        return serve(argv)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except fm.FusionMappingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
