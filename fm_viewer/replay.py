"""Session replay: serve rerun's web viewer on localhost for a recorded session.

``fm-viewer replay [SESSION_DIR_or_rrd]`` (default ``sessions/latest``) starts rerun's gRPC
server and web viewer for the recording and prints the URL; ``--native`` opens the native
viewer instead where a display exists.

Why the rerun CLI and not ``rr.serve_grpc`` + ``rr.serve_web_viewer``: in rerun-sdk 0.41 both
of those bind 0.0.0.0 and take no address (checked with ``ss -ltnp``), while the ``rerun``
binary that ships in the same wheel takes ``--bind``. Replay runs that binary with
``--serve-web --bind 127.0.0.1`` so a recording is never served to the network by accident;
the recording's own blueprint (stored in the .rrd) is used. ``--engine sdk`` keeps the pure
Python path (it warns when it binds all interfaces).
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

import fusionmapping as fm

from .session import LATEST_NAME, RRD_NAME


@dataclass
class ReplayConfig:
    """Serve a recorded session in rerun's web viewer (or open the native viewer)."""

    path: tyro.conf.Positional[Path] = Path("sessions") / LATEST_NAME
    """Session folder (holding session.rrd) or an .rrd file; default: sessions/latest."""
    host: str = "127.0.0.1"
    """Address the web viewer and the gRPC server bind to."""
    web_port: int = 9090
    """HTTP port of the web viewer (the next free one is used when taken)."""
    grpc_port: int = 9876
    """Port of rerun's gRPC server that streams the recording (next free one when taken)."""
    native: bool = False
    """Open rerun's native viewer instead (needs a display: $DISPLAY or $WAYLAND_DISPLAY)."""
    engine: Literal["cli", "sdk"] = "cli"
    """``cli``: the rerun binary with --bind (default); ``sdk``: rr.serve_grpc + rr.serve_web_viewer
    (rerun 0.41 binds those to all interfaces)."""
    server_memory_limit: str = "2GiB"
    """How much of the recording the gRPC server keeps in memory for viewers that connect."""


def resolve_rrd(path: str | Path) -> Path:
    """The .rrd a session path names: ``DIR/session.rrd``, or the file itself."""
    p = Path(path)
    if p.is_dir():
        rrd = p / RRD_NAME
        if not rrd.is_file():
            raise fm.DataError(p, f"is not a session folder: it has no {RRD_NAME}")
        return rrd.resolve()
    if p.is_file():
        if p.suffix != ".rrd":
            raise fm.DataError(p, "is not a rerun recording (expected a session folder or an .rrd file)")
        return p.resolve()
    if p.is_symlink():
        raise fm.DataError(p, f"is a dangling link (to {os.readlink(p)!r}); record a session first")
    hint = " (record one with `fm-viewer record`)" if p.name == LATEST_NAME else ""
    raise fm.DataError(p, f"no such session folder or .rrd file{hint}")


def has_footer(rrd: str | Path) -> bool:
    """Whether the recording was closed properly (False: cut off, e.g. killed while recording;
    rerun then scans the whole file). Raises DataError for a file rerun cannot read at all."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            RrdReader(str(rrd))
        except (RuntimeError, OSError, ValueError) as e:
            raise fm.DataError(rrd, f"is not a readable rerun recording ({e})") from None
    return not any("no footer" in str(w.message) for w in caught)


def recorded_frames(rrd: str | Path) -> list[int]:
    """The values of the ``frame`` timeline the recording holds data at (sorted), read from the
    small per-frame transform entity only, so the images and clouds are never decoded."""
    import warnings

    from rerun.chunk import RrdReader

    from . import rr_log

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            reader = RrdReader(str(rrd))
            chunks = list(reader.stream()) if reader.recordings() else []
        except (RuntimeError, OSError, ValueError) as e:
            raise fm.DataError(rrd, f"is not a readable rerun recording ({e})") from None
    frames: set[int] = set()
    for ch in chunks:
        if ch.entity_path.strip("/") != rr_log.VELO or ch.is_static:
            continue
        rb = ch.to_record_batch()
        if rr_log.FRAME_TIMELINE in rb.schema.names:
            frames |= {int(v) for v in rb.column(rr_log.FRAME_TIMELINE).to_pylist() if v is not None}
    return sorted(frames)


def session_note(rrd: Path) -> str | None:
    """What a user should know before replaying ``rrd``: None for a complete session; for a
    partial one how many frames it holds and how to complete it. A recording with no frame at
    all is refused (DataError): there would be nothing to show."""
    frames = recorded_frames(rrd)
    run_path = rrd.parent / "run.json"
    run: dict = {}
    with contextlib.suppress(OSError, ValueError):
        import json

        run = json.loads(run_path.read_text(encoding="utf-8"))
    status = run.get("status") if isinstance(run, dict) else None
    if not frames:
        raise fm.DataError(rrd, f"holds no frames (status {status or 'unknown'}: the recording stopped before "
                                  "its first frame was written); nothing to replay")
    closed = has_footer(rrd)
    if closed and status in (None, "complete"):
        return None
    requested = run.get("frames_requested") or run.get("frames") if isinstance(run, dict) else None
    of = f" of the {len(requested)} requested" if isinstance(requested, list) else ""
    how = (f"; `fm-viewer record --resume {rrd.parent}` completes it" if run_path.is_file() else "")
    state = "was not closed (recording killed or still running)" if not closed else f"is {status}"
    return f"partial session: {rrd} {state}; it holds {len(frames)} frame(s){of}{how}"


def rerun_binary() -> Path:
    """The ``rerun`` executable shipped in the rerun-sdk wheel (rerun_cli/rerun)."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin:
        exe = Path(spec.origin).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if exe.is_file():
            return exe
    found = shutil.which("rerun")
    if found:
        return Path(found)
    raise fm.ConfigError("cannot find the rerun executable (rerun-sdk's rerun_cli); reinstall rerun-sdk")


def port_is_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str, start: int, *, avoid: set[int] = frozenset(), tries: int = 50) -> int:
    for port in range(start, start + tries):
        if port not in avoid and port_is_free(host, port):
            return port
    raise fm.ConfigError(f"no free port on {host} in {start}..{start + tries - 1}")


def viewer_url(host: str, web_port: int, grpc_port: int) -> str:
    grpc = f"rerun+http://{host}:{grpc_port}/proxy"
    return f"http://{host}:{web_port}/?url={urllib.parse.quote(grpc, safe='')}"


def _wait_http(url: str, timeout_s: float, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise fm.FusionMappingError(f"rerun exited with code {proc.returncode} before serving {url}")
        with contextlib.suppress(OSError):
            with urllib.request.urlopen(url, timeout=1.0) as r:
                if r.status == 200:
                    return
        time.sleep(0.1)
    raise fm.FusionMappingError(f"rerun's web viewer did not answer at {url} within {timeout_s:.0f} s")


def _die_with_parent() -> None:
    """In the child, before exec: ask Linux to SIGTERM it when the replay process dies, so a
    ``kill -9`` of ``fm-viewer replay`` never leaves rerun's server holding the ports."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


class ReplayServer:
    """rerun's web viewer + gRPC server for one recording (a child process); a context manager."""

    def __init__(self, rrd: str | Path, *, host: str = "127.0.0.1", web_port: int = 9090,
                 grpc_port: int = 9876, server_memory_limit: str = "2GiB", startup_timeout_s: float = 30.0):
        self.rrd = resolve_rrd(rrd)
        self.complete = has_footer(self.rrd)
        self.host = host
        self.web_port = free_port(host, web_port)
        self.grpc_port = free_port(host, grpc_port, avoid={self.web_port})
        shown = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
        self.url = viewer_url(shown, self.web_port, self.grpc_port)
        self.log_path: Path | None = None
        cmd = [str(rerun_binary()), str(self.rrd), "--serve-web", "--bind", host,
               "--port", str(self.grpc_port), "--web-viewer-port", str(self.web_port),
               "--server-memory-limit", server_memory_limit]
        env = dict(os.environ, RERUN_TELEMETRY_ENABLED="false")
        self._log = tempfile.TemporaryFile()  # rerun's own log, quoted if it fails to start
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
        try:
            _wait_http(f"http://{shown}:{self.web_port}/", startup_timeout_s, self.proc)
        except fm.FusionMappingError as e:
            tail = self.log_tail()
            self.stop()
            raise fm.FusionMappingError(f"{e}{': ' + tail if tail else ''}") from None
        except BaseException:
            self.stop()
            raise

    def log_tail(self, max_chars: int = 800) -> str:
        """The end of rerun's output (ANSI colours stripped)."""
        import re

        try:
            self._log.seek(0)
            text = self._log.read().decode("utf-8", "replace")
        except (OSError, ValueError):
            return ""
        return re.sub(r"\x1b\[[0-9;]*m", "", text).strip()[-max_chars:]

    def wait(self) -> int:
        return self.proc.wait()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()

    def __enter__(self) -> "ReplayServer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _serve_sdk(rrd: Path, cfg: ReplayConfig) -> int:
    """rr.serve_grpc + rr.serve_web_viewer, streaming the recording's chunks (binds 0.0.0.0)."""
    import rerun as rr
    from rerun.chunk import RrdReader

    from . import rr_log

    print("warning: rerun-sdk 0.41's serve_grpc/serve_web_viewer listen on all interfaces", file=sys.stderr)
    rec = rr.RecordingStream(rr_log.APPLICATION_ID, recording_id=rrd.parent.name)
    grpc_port = free_port("0.0.0.0", cfg.grpc_port)
    web_port = free_port("0.0.0.0", cfg.web_port, avoid={grpc_port})
    uri = rec.serve_grpc(grpc_port=grpc_port, default_blueprint=rr_log.default_blueprint(),
                         server_memory_limit=cfg.server_memory_limit)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(str(rrd))
    rec.send_chunks(reader.stream())
    rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
    print(viewer_url("127.0.0.1", web_port, grpc_port), flush=True)
    print("serving; Ctrl-C to stop", file=sys.stderr)
    with contextlib.suppress(KeyboardInterrupt):
        while True:
            time.sleep(3600)
    return 0


def main(argv: list[str] | None = None, prog: str = "fm-viewer replay") -> int:
    cfg = tyro.cli(ReplayConfig, args=argv, prog=prog)
    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
    rrd = resolve_rrd(cfg.path)
    note = session_note(rrd)  # refuses files that are not recordings or hold no frame
    if note:
        print(f"note: {note}", file=sys.stderr, flush=True)
    if cfg.native:
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise fm.ConfigError("--native needs a display ($DISPLAY / $WAYLAND_DISPLAY are unset); "
                                   "drop --native to use the web viewer")
        return subprocess.call([str(rerun_binary()), str(rrd)],
                               env=dict(os.environ, RERUN_TELEMETRY_ENABLED="false"))
    if cfg.engine == "sdk":
        return _serve_sdk(rrd, cfg)
    server = ReplayServer(rrd, host=cfg.host, web_port=cfg.web_port, grpc_port=cfg.grpc_port,
                          server_memory_limit=cfg.server_memory_limit)
    if server.web_port != cfg.web_port or server.grpc_port != cfg.grpc_port:
        print(f"note: port {cfg.web_port} or {cfg.grpc_port} was busy; using web {server.web_port}, "
              f"gRPC {server.grpc_port}", file=sys.stderr)
    print(f"replaying {rrd}", file=sys.stderr)
    print(server.url, flush=True)
    print("serving; Ctrl-C to stop", file=sys.stderr)
    try:
        return server.wait()
    except KeyboardInterrupt:
        return 0
    finally:
        server.stop()
