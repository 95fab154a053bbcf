"""``fm-viewer``: serve the browser debugger (default), or ``record`` / ``replay`` a session.

    fm-viewer                                   # the bundled synthetic sequence, shipped weights
    fm-viewer --sequence 05 --data-root ROOT    # KITTI odometry (ROOT defaults to $KITTI_ROOT)
    fm-viewer --data-root .../raw --sequence 2011_09_26_drive_0001_sync     # KITTI raw
    fm-viewer record --sequence 05 ...          # see fm_viewer.record
    fm-viewer replay [SESSION]                  # see fm_viewer.replay
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
import dataclasses
from dataclasses import dataclass
from pathlib import Path

from . import _api
from .app import AppConfig

SUBCOMMANDS = {"record": "fm_viewer.record", "replay": "fm_viewer.replay"}

KITTI_HINT = (
    "Point the viewer at KITTI with --data-root ROOT (or export KITTI_ROOT=ROOT): for odometry, ROOT "
    "holds sequences/<id>/{image_2,velodyne,calib.txt} (and poses/<id>.txt); for raw drives, ROOT holds "
    "<date>/<date>_drive_<nnnn>_sync/ and <date>/calib_*.txt. Without --sequence the viewer opens the "
    "bundled synthetic sequence."
)


@dataclass
class ServeConfig(AppConfig):
    """Open a sequence in the browser debugger (prints the URL to open).

    Other verbs: ``fm-viewer record --help`` (write a rerun session), ``fm-viewer replay --help``.
    """

    sequence: str | None = None
    """Sequence id: KITTI odometry (``05``), a KITTI raw drive (``2011_09_26_drive_0001_sync``) or
    ``object``. Default: the bundled synthetic sequence (generated on first use, then cached)."""
    data_root: Path | None = None
    """Folder holding the sequence; default ``$KITTI_ROOT``."""
    log_level: str = "INFO"
    """Logging level (DEBUG, INFO, WARNING)."""

    def app_config(self) -> AppConfig:
        """The :class:`~fm_viewer.app.AppConfig` part (everything but what to open)."""
        return AppConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(AppConfig)})


def check_data_root(root: Path, sequence: str | None) -> None:
    """A data root that is missing or not a folder is said to be so, before anything else."""
    looked = f" (looked for sequence {sequence!r} there)" if sequence else ""
    if not root.exists():
        raise _api.DataError(root, f"data root not found{looked}. " + KITTI_HINT)
    if not root.is_dir():
        raise _api.DataError(root, f"data root is not a folder{looked}: point --data-root at the folder "
                                   "holding the sequences. " + KITTI_HINT)


def resolve_sequence(cfg: ServeConfig) -> tuple[Path, str]:
    """(data root, sequence id) to open; raises FusionMappingError when it is not there."""
    if cfg.data_root is not None:
        check_data_root(Path(cfg.data_root).expanduser(), cfg.sequence)
    if cfg.sequence is None:
        if cfg.data_root is not None:
            raise _api.ConfigError("--data-root needs --sequence ID (which sequence under it?). " + KITTI_HINT)
        print("fm-viewer: preparing the bundled synthetic sequence (generated on first use) ...", flush=True)
        root, seq_id = _api.default_sequence()
        return Path(root), str(seq_id)
    root = cfg.data_root or (Path(os.environ["KITTI_ROOT"]) if os.environ.get("KITTI_ROOT") else None)
    if root is None:
        raise _api.ConfigError(f"sequence {cfg.sequence!r}: no data root given (--data-root) and $KITTI_ROOT "
                               f"is not set. " + KITTI_HINT)
    root = Path(root).expanduser()
    check_data_root(root, cfg.sequence)
    try:
        ids = _api.available_sequences(root)
    except _api.FusionMappingError as e:
        raise _api.DataError(root, f"cannot list sequences: {e}. " + KITTI_HINT) from None
    if cfg.sequence not in ids:
        # open_sequence's message says where it looked and what is there
        try:
            _api.open_sequence(root, cfg.sequence)
        except _api.FusionMappingError as e:
            raise _api.DataError(None, f"{e}. {KITTI_HINT}") from None
    return root, cfg.sequence


def serve(argv: list[str], prog: str = "fm-viewer") -> int:
    import tyro

    cfg = tyro.cli(ServeConfig, args=argv, prog=prog)
    logging.basicConfig(level=getattr(logging, cfg.log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    root, seq_id = resolve_sequence(cfg)   # missing -> clear error, non-zero exit, no server

    from .app import ViewerApp

    app = ViewerApp(cfg.app_config())
    if cfg.port != app.port:
        print(f"fm-viewer: port {cfg.port} is busy; using {app.port}", flush=True)
    for note in app.notices.values():
        print(f"fm-viewer: note: {note}", flush=True)
    ok = app.open(root, seq_id)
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
    except Exception as e:  # noqa: BLE001 - FusionMappingError -> one clear line
        if any(c.__name__ == "FusionMappingError" for c in type(e).__mro__):
            print(f"error: {e}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
