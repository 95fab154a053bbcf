"""Viewer benchmark: frame-change latency (cached / uncached), playback rate, bytes per frame.

    python -m fm_viewer.bench                                  # bundled synthetic sequence, ef2
    python -m fm_viewer.bench --sequence 00 --data-root ROOT --variant laser-only --frames 20

What is measured, all server-side and with a real viser server:

* **uncached frame change**: the user moves to a frame nobody has computed yet; time from the
  slider change to the scene update being sent (= the pipeline for that frame + drawing). The
  look-ahead is switched off for this part, so every change is a true miss.
* **cached frame change**: the same for frames already in the cache (what scrubbing through
  a precomputed stretch costs): drawing and sending only. Target < 100 ms.
* **playback**: frames per second the playback loop achieves over cached frames at the
  requested rate (10 fps = KITTI's rate), and at the fastest setting (60 fps x 4).
* **bytes per frame**: what a browser receives per frame change, counted by a websocket
  client connected to the server like a browser (viser's own wire format).

Prints a table (``--json`` for machine-readable output).
"""

from __future__ import annotations

import json
import logging
import shutil
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import fusionmapping as fm


@dataclass
class BenchConfig(fm.SequenceArgs):
    """Benchmark the viewer on one sequence."""

    variant: Literal["no model", "none", "ef1", "ef2", "ef3", "laser-only"] | None = None
    """Variant to benchmark; default as the viewer chooses (ef2, else laser-only)."""
    refine: bool = True
    checkpoints: Path | None = None
    frames: int = 12
    """Frames to use (from the start of the sequence)."""
    max_points: int = 60_000
    """Point cap per cloud sent to the browser (the viewer's default)."""
    fps: float = 10.0
    """Playback rate to measure."""
    playback_s: float = 4.0
    """Seconds of playback per measured rate."""
    json: bool = False
    """Print JSON instead of the table."""


@dataclass
class BenchResult:
    sequence: str
    variant: str
    frames: int
    image_size: tuple[int, int]
    points_per_cloud: dict[str, int]
    uncached_ms: list[float] = field(default_factory=list)
    cached_ms: list[float] = field(default_factory=list)
    playback_fps: dict[str, float] = field(default_factory=dict)
    playback_stalls: dict[str, int] = field(default_factory=dict)
    bytes_per_frame: list[int] = field(default_factory=list)
    compute_ms: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        def med(x):
            return statistics.median(x) if x else float("nan")

        def p95(x):
            return sorted(x)[max(0, int(round(0.95 * (len(x) - 1))))] if x else float("nan")

        return {
            "uncached_ms_median": med(self.uncached_ms), "uncached_ms_p95": p95(self.uncached_ms),
            "cached_ms_median": med(self.cached_ms), "cached_ms_p95": p95(self.cached_ms),
            "kb_per_frame_median": med(self.bytes_per_frame) / 1e3 if self.bytes_per_frame else float("nan"),
            "compute_ms_median": med(self.compute_ms),
        }


class _WireCounter:
    """A websocket client that receives what a browser would and counts the bytes."""

    def __init__(self, port: int):
        import viser
        from websockets.sync.client import connect

        self._ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        self.bytes = 0
        self._stop = False
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                raw = self._ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return
            with self._lock:
                self.bytes += len(raw)

    def read(self) -> int:
        with self._lock:
            return self.bytes

    def close(self) -> None:
        self._stop = True
        self._t.join(1.0)
        self._ws.close()


def _wait(pred, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.002)
    return False


def run(cfg: BenchConfig) -> BenchResult:
    from .app import AppConfig, ViewerApp
    from .cli import resolve_sequence
    from .state import assign

    root, seq_id = resolve_sequence(cfg)
    scratch = Path(tempfile.mkdtemp(prefix="fm-viewer-bench-"))
    app = ViewerApp(AppConfig(port=8123, variant=cfg.variant, refine=cfg.refine, checkpoints=cfg.checkpoints,
                              max_points=cfg.max_points, lookahead=0, prefetch_all_max=0, fps=cfg.fps,
                              bookmarks=scratch / "bookmarks.json", sessions_dir=scratch))
    wire = None
    try:
        if not app.open(root, seq_id):
            raise fm.DataError(root, f"cannot open {seq_id}: {app.errors.get('sequence')}")
        op = app.opened
        n = min(cfg.frames, len(op.source.seq))
        if n < 3:
            raise fm.ConfigError("the benchmark needs at least 3 frames")
        op.source.prepare_poses()            # odometry first (cached on disk), as a user would have it
        op.worker.invalidate(lambda k, v: True)
        wire = _WireCounter(app.port)
        time.sleep(0.5)
        st = op.state
        res = BenchResult(sequence=str(op.source.seq.name), variant=st.variant, frames=n,
                          image_size=tuple(op.source.seq.calib.image_size), points_per_cloud={})

        def change(i: int) -> tuple[float, int]:
            b0 = wire.read()
            app.set_frame(i)
            key = st.key(i)
            assert app.wait_drawn(key, 600), f"frame {i} was not drawn ({app.errors})"
            time.sleep(0.15)                 # let the last bytes arrive before counting
            lat, cached = app.latencies[-1]
            return lat, wire.read() - b0

        # 1. uncached: every change is a miss (look-ahead off)
        for i in range(1, n):
            lat, nbytes = change(i)
            res.uncached_ms.append(lat)
        res.compute_ms = [op.worker.get(st.key(i)).compute_ms for i in range(1, n)]
        # 2. cached: every frame is in the cache now
        for rep in range(2):
            for i in list(range(n - 1, 0, -1)) if rep == 0 else list(range(1, n)):
                if i == st.playback.frame:
                    continue
                lat, nbytes = change(i)
                res.cached_ms.append(lat)
                res.bytes_per_frame.append(nbytes)
        bundle = op.worker.get(st.key())
        shown = {name: len(entry[0]) for name, entry in app.scene.shown.items()}
        res.points_per_cloud = shown
        # 3. playback over the cached frames (looping inside 0..n-1 via a shorter sequence view)
        for label, fps, speed in ((f"{cfg.fps:g} fps", cfg.fps, 1.0), ("fastest (60 fps x4)", 60.0, 4.0)):
            app.update_state(lambda s: assign(s.playback, base_fps=fps, speed=speed, loop=True, num_frames=n))
            app.set_frame(0)
            _wait(lambda: app.drawn_key == st.key(0), 30)
            stalls0 = st.playback.stalls
            draws0 = app.draw_count
            app.toggle_play(True)
            t0 = time.monotonic()
            time.sleep(cfg.playback_s)
            app.toggle_play(False)
            dt = time.monotonic() - t0
            res.playback_fps[label] = (app.draw_count - draws0) / dt
            res.playback_stalls[label] = st.playback.stalls - stalls0
        del bundle
        return res
    finally:
        if wire is not None:
            wire.close()
        app.stop()
        shutil.rmtree(scratch, ignore_errors=True)


def format_table(res: BenchResult) -> str:
    s = res.summary()
    rows = [
        ("sequence", f"{res.sequence} ({res.image_size[0]}x{res.image_size[1]}), {res.frames} frames, "
                     f"variant {res.variant}"),
        ("points sent per cloud", ", ".join(f"{k} {v}" for k, v in sorted(res.points_per_cloud.items()))),
        ("uncached frame change (ms)", f"median {s['uncached_ms_median']:.0f}, p95 {s['uncached_ms_p95']:.0f} "
                                       f"(pipeline + bundle {s['compute_ms_median']:.0f})"),
        ("cached frame change (ms)", f"median {s['cached_ms_median']:.1f}, p95 {s['cached_ms_p95']:.1f} "
                                     f"(target < 100)"),
        ("bytes per frame change", f"median {s['kb_per_frame_median']:.0f} kB"),
    ]
    rows += [(f"playback at {k}", f"{v:.1f} fps achieved, {res.playback_stalls[k]} stalls")
             for k, v in res.playback_fps.items()]
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)


def main(argv: list[str] | None = None, prog: str = "python -m fm_viewer.bench") -> int:
    import tyro

    cfg = tyro.cli(BenchConfig, args=sys.argv[1:] if argv is None else argv, prog=prog)
    logging.basicConfig(level=logging.WARNING)
    res = run(cfg)
    if cfg.json:
        print(json.dumps({**asdict(res), "summary": res.summary()}, indent=2, default=float))
    else:
        print(format_table(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
