"""fm-viewer: the browser debugging app.

:class:`ViewerApp` wires the pieces together::

    GUI callbacks ──mutate──> ViewerState ──wanted keys──> Precomputer (worker threads, LRU cache)
          ^                        │                              │ on_done
          │                        └──────── dirty ────> render thread ──> SceneLayers / Panels
    playback thread (ticks; advances only onto computed frames)       (inside server.atomic())

GUI callbacks never compute anything: they change the state and return, so the slider never
blocks on the model. The render thread draws the newest state whose frame is computed; a frame
not computed yet shows "computing" and is drawn the moment the worker finishes it. Every
failure (sequence, frame, checkpoint, bookmarks file) lands in the page's error box and the
log; the server keeps serving.

The GUI is shared by every connected browser (one debugging session, several windows).
"""

from __future__ import annotations

import collections
import contextlib
import io
import logging
import os
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import viser
from viser import uplot

import fusionmapping as fm

from . import panels as P
from .frames import FrameBundle, FrameSource, ModelRunner, SourceConfig
from .scene import SceneLayers
from .state import (
    LAYERS, METRIC_LABELS, METRIC_NAMES, NO_MODEL, VARIANTS, BookmarkStore, FrameKey, MetricsHistory,
    PickResult, Playback, Thresholds, ViewerState, now_s, pick_on_ray,
)
from .worker import Failure, LRUCache, Precomputer

logger = logging.getLogger(__name__)

PLOT_COLOURS = ("#4a8cff", "#ff8c00")


@dataclass
class AppConfig:
    """How the viewer runs. ``fm-viewer``'s flags are these fields (``fm_viewer.cli.ServeConfig``
    adds only which sequence to open); tests and the benchmark build it directly."""

    host: str = "127.0.0.1"
    """Address to bind (``0.0.0.0`` exposes the viewer to the network)."""
    port: int = 8080
    """Port to bind; when busy, the next free one is used (the printed URL is the real one)."""
    variant: Literal["no model", "none", "ef1", "ef2", "ef3", "laser-only"] | None = None
    """Initial fusion variant; default ``ef2`` with the shipped weights, else ``laser-only``."""
    refine: bool = True
    """Start with F_refine on (tilde PL_t)."""
    checkpoints: Path | None = None
    """Folder with ``depth_<variant>.pt`` and ``refine_<variant>.pt``; default: the shipped weights."""
    max_points: int = 60_000
    """Points per cloud sent to the browser (changeable in the page up to ``store_points``)."""
    store_points: int = 150_000
    """Points per cloud kept in the frame cache."""
    cache_mb: int = 1024
    """Memory budget of the frame cache."""
    workers: int = 1
    """Background threads computing frames ahead."""
    lookahead: int = 30
    """Frames computed ahead of the current one."""
    prefetch_all_max: int = 400
    """Sequences with at most this many frames are computed whole in the background."""
    fps: float = 10.0
    """Playback frame rate at speed 1."""
    emd: bool = False
    """Compute EMD per frame too (about 0.4 s per cloud on 2 cores); EFS is always computed."""
    laser_source: Literal["extracted", "native"] = "extracted"
    """2D laser scan: sliced from the Velodyne scan, or the synthetic planar scanner's own."""
    bookmarks: Path | None = None
    """Bookmarks file; default ``sessions/bookmarks/<sequence>.json`` under the working folder."""
    sessions_dir: Path = Path("sessions")
    """Where the Record control writes sessions."""
    show_lidar: bool = False
    """Show the raw LiDAR layer from the start."""
    panel_width: int = 640
    """Width of the control panel (pixels)."""
    precision: Literal["float16", "float32"] = "float32"
    """Dtype of the point positions sent to the browser (viser's ``precision``; float16 halves
    the traffic, float32 keeps centimetres far from the origin)."""
    torch_threads: int | None = 1
    """Threads torch may use per worker (None: torch's default, one per core). One keeps a
    core free for drawing and the server; on this 2-core box it is also faster than two
    (less contention), 12 ms against 140 ms for a tiny F_est under load."""


@dataclass
class Opened:
    """One opened sequence and everything that lives as long as it does."""

    data_root: Path
    sequence_id: str
    source: FrameSource
    worker: Precomputer
    state: ViewerState
    bookmarks: BookmarkStore
    history: MetricsHistory


def available_variants(checkpoints: Path | None) -> list[str]:
    """Variants with a depth checkpoint in ``checkpoints`` (shipped weights when None), plus
    ``laser-only`` (no network), in the paper's order."""
    out = []
    for v in VARIANTS:
        if v == "laser-only" or fm.checkpoint_path("depth", v, checkpoints).is_file():
            out.append(v)
    return out


def pipeline_factory(config: AppConfig):
    """variant, refine -> Pipeline (the checkpoints of ``config``; raises CheckpointError)."""
    base_cfg = fm.PipelineConfig(laser_source=config.laser_source, compute_emd=config.emd)
    loaded: dict[str, Any] = {}
    lock = threading.Lock()

    def make(variant: str, refine: bool) -> Any:
        with lock:
            if variant not in loaded:
                if variant == "laser-only":
                    depth = None
                else:
                    depth = fm.checkpoint_path("depth", variant, config.checkpoints)
                    if not depth.is_file():
                        raise fm.CheckpointError(
                            f"{depth}: no depth checkpoint for variant {variant!r} (train one with "
                            f"`fusionmapping train-depth`, or pass --checkpoints DIR)")
                rck = fm.checkpoint_path("refine", variant, config.checkpoints)
                loaded[variant] = fm.Pipeline.from_checkpoints(
                    depth_ckpt=depth, refine_ckpt=rck if rck.is_file() else None,
                    config=replace(base_cfg, expected_variant=variant))
            pipe = loaded[variant]
        if refine == pipe.config.refine:
            return pipe
        return fm.Pipeline(pipe.depth_net, pipe.refine_net, config=replace(pipe.config, refine=refine),
                             depth_checkpoint=pipe.depth_checkpoint, refine_checkpoint=pipe.refine_checkpoint)

    return make


class ViewerApp:
    """The viser server, its GUI and scene, and the threads behind them."""

    def __init__(self, config: AppConfig | None = None) -> None:
        self.config = config or AppConfig()
        cfg = self.config
        if cfg.torch_threads is not None:
            _limit_torch_threads(cfg.torch_threads)
        # viser prints its own banner; the CLI prints the one URL that matters.
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host=cfg.host, port=cfg.port, verbose=False)
        self.port = self.server.get_port()
        shown_host = "localhost" if cfg.host in ("0.0.0.0", "") else cfg.host
        self.url = f"http://{shown_host}:{self.port}"
        self._lock = threading.RLock()
        self._draw_lock = threading.Lock()
        self._dirty = threading.Event()
        self._stop = threading.Event()
        self.opened: Opened | None = None
        self.errors: dict[str, str] = {}
        self.notices: dict[str, str] = {}
        self.variants = available_variants(cfg.checkpoints)
        self.models = ModelRunner(pipeline_factory(cfg), self.variants)
        self.default_variant = self._default_variant()
        # benchmark / test hooks
        self.latencies: collections.deque[tuple[float, bool]] = collections.deque(maxlen=4096)
        self.draw_count = 0
        self.drawn_key: FrameKey | None = None
        self.last_draw_ms = 0.0
        self._last_drawn: tuple | None = None
        self._change: tuple[int, float, bool] | None = None
        self._status_text = ""
        self._recording: threading.Thread | None = None
        self.failed_frames: dict[int, str] = {}

        self.server.gui.configure_theme(control_width="large", dark_mode=True, show_logo=False,
                                        show_share_button=False)
        self.server.initial_camera.position = (-14.0, 0.0, 9.0)
        self.server.initial_camera.look_at = (12.0, 0.0, 0.0)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self.scene = SceneLayers(self.server, precision=cfg.precision)
        self._build_gui()
        self.server.scene.on_click()(self._on_click)
        self._threads = [
            threading.Thread(target=self._render_loop, name="fm-render", daemon=True),
            threading.Thread(target=self._playback_loop, name="fm-playback", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _default_variant(self) -> str:
        cfg = self.config
        if cfg.variant is not None:
            if cfg.variant != NO_MODEL and cfg.variant not in VARIANTS:
                raise fm.ConfigError(f"unknown variant {cfg.variant!r}; choose one of {', '.join(VARIANTS)}")
            return cfg.variant
        if "ef2" in self.variants:
            return "ef2"
        msg = (f"no shipped weights found in {cfg.checkpoints or fm.WEIGHTS_DIR}: showing the laser-only "
               "baseline (no network). Train with `fusionmapping train-depth` or pass --checkpoints DIR.")
        self.notices["model"] = msg
        logger.warning(msg)
        return "laser-only"

    # ------------------------------------------------------------------ GUI

    def _build_gui(self) -> None:
        gui = self.server.gui
        self.gui_errors = gui.add_markdown("", visible=False)
        self.gui_status = gui.add_markdown("_no sequence open_")
        with gui.add_folder("Playback"):
            self.gui_frame = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0, disabled=True)
            self.gui_step = gui.add_button_group("Step", ("-10", "-1", "+1", "+10"))
            self.gui_play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.gui_speed = gui.add_slider("Speed", min=0.25, max=4.0, step=0.25, initial_value=1.0,
                                            hint="multiplier of the base frame rate")
            self.gui_fps = gui.add_number("Base fps", initial_value=float(self.config.fps), min=1.0, max=60.0,
                                          step=1.0)
            self.gui_loop = gui.add_checkbox("Loop", initial_value=True)
        with gui.add_folder("2D panels"):
            self.gui_panel_which = gui.add_dropdown("Show", ("all", "image + mask", "depth", "error"),
                                                    initial_value="all")
            w = self.config.panel_width
            blank = P.placeholder(w, max(1, w * 376 // 1241), "waiting for the first frame")
            self.gui_img = gui.add_image(blank, label="Image + 3D-Mask (L_l blue, L_u green)", format="jpeg",
                                         jpeg_quality=85)
            self.gui_depth = gui.add_image(blank, label="Predicted depth (near red, far blue)", format="jpeg",
                                           jpeg_quality=85)
            self.gui_err = gui.add_image(blank, label="|depth − LiDAR| per pixel (green 0 → red ≥ 2 m)",
                                         format="jpeg", jpeg_quality=85)
        with gui.add_folder("Metrics"):
            self.gui_metrics = gui.add_markdown("_no model metrics yet_")
            self.gui_plot_metric = gui.add_dropdown("Plot", tuple(METRIC_LABELS[m] for m in METRIC_NAMES),
                                                    initial_value=METRIC_LABELS["abs_rel"])
            self.gui_plot = gui.add_uplot(
                data=(np.array([0.0, 1.0]), np.array([np.nan, np.nan])),
                series=(uplot.Series(label="frame"), uplot.Series(label="A", stroke=PLOT_COLOURS[0], width=2)),
                scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)},
                aspect=2.2)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Layers", viser.Icon.STACK_2):
            self.gui_layers = {spec.name: gui.add_checkbox(spec.label, initial_value=spec.default_visible
                                                            or (spec.name == "lidar" and self.config.show_lidar))
                               for spec in LAYERS}
            self.gui_color = gui.add_dropdown("Colour mode", ("fixed", "height", "range", "error"),
                                              initial_value="error")
            self.gui_point_size = gui.add_slider("Point size", min=0.01, max=0.3, step=0.01, initial_value=0.05)
            self.gui_max_points = gui.add_slider("Max points / cloud", min=1000,
                                                 max=int(self.config.store_points), step=1000,
                                                 initial_value=int(min(self.config.max_points,
                                                                       self.config.store_points)))
            self.gui_follow = gui.add_checkbox("Follow the car", initial_value=True,
                                               hint="keep the car at the origin of the 3D view")
        with tabs.add_tab("Model", viser.Icon.BRAIN):
            options = (NO_MODEL, *self.variants) if self.variants else (NO_MODEL,)
            self.gui_variant = gui.add_dropdown("Variant (A)", options, initial_value=self.default_variant)
            self.gui_refine = gui.add_checkbox("Refinement (F_refine)", initial_value=self.config.refine)
            self.gui_ab = gui.add_checkbox("A/B compare", initial_value=False,
                                           hint="show a second variant's cloud (orange) beside A")
            b_default = "none" if "none" in self.variants else (self.variants[0] if self.variants else NO_MODEL)
            self.gui_variant_b = gui.add_dropdown("Variant (B)", options, initial_value=b_default)
            self.gui_retry = gui.add_button("Retry failed frames", icon=viser.Icon.REFRESH)
            self.gui_model_notes = gui.add_markdown("")
        with tabs.add_tab("Diagnostics", viser.Icon.ALERT_TRIANGLE):
            th = Thresholds()
            self.gui_err_abs = gui.add_slider("Error ≥ (m)", min=0.05, max=3.0, step=0.05,
                                              initial_value=round(th.error_abs_m, 2))
            self.gui_err_rel = gui.add_slider("… and ≥ range ×", min=0.0, max=0.2, step=0.005,
                                              initial_value=round(th.error_rel, 3))
            self.gui_band = gui.add_slider("Band residual >", min=0.005, max=0.3, step=0.005,
                                           initial_value=round(th.band_rel_residual, 3),
                                           hint="depth-discontinuity band: relative plane-fit residual")
            self.gui_counts = gui.add_markdown("")
        with tabs.add_tab("Inspect", viser.Icon.POINTER):
            self.gui_pick_on = gui.add_checkbox("Pick on click", initial_value=True)
            self.gui_pick = gui.add_markdown("_click a predicted point in the 3D view_")
        with tabs.add_tab("Bookmarks", viser.Icon.BOOKMARK):
            self.gui_bm_note = gui.add_text("Note", initial_value="")
            self.gui_bm_add = gui.add_button("Bookmark this frame", icon=viser.Icon.BOOKMARK_PLUS)
            self.gui_bm_list = gui.add_dropdown("Go to", ("(none)",), initial_value="(none)")
            self.gui_bm_jump = gui.add_button("Jump")
            self.gui_bm_del = gui.add_button("Delete bookmark", color="red")
            self.gui_bm_md = gui.add_markdown("")
            self.gui_record = gui.add_button("Record session (frames seen)", icon=viser.Icon.PLAYER_RECORD)
            self.gui_record_md = gui.add_markdown("")
        with tabs.add_tab("Sequence", viser.Icon.FOLDER):
            self.gui_root = gui.add_text("Data root", initial_value=os.environ.get("KITTI_ROOT", ""))
            self.gui_seq = gui.add_text("Sequence", initial_value="")
            self.gui_open = gui.add_button("Open", icon=viser.Icon.FOLDER_OPEN)
            self.gui_seq_md = gui.add_markdown("")

        # callbacks: mutate the state, never compute
        self.gui_frame.on_update(lambda e: self.set_frame(int(self.gui_frame.value)))
        self.gui_step.on_click(lambda e: self.step(int(self.gui_step.value)))
        self.gui_play.on_click(lambda e: self.toggle_play())
        self.gui_speed.on_update(lambda e: self._set(lambda s: setattr(s.playback, "speed", float(self.gui_speed.value))))
        self.gui_fps.on_update(lambda e: self._set(lambda s: setattr(s.playback, "base_fps", float(self.gui_fps.value))))
        self.gui_loop.on_update(lambda e: self._set(lambda s: setattr(s.playback, "loop", bool(self.gui_loop.value))))
        for name, cb in self.gui_layers.items():
            cb.on_update(lambda e, name=name: self.set_layer(name, bool(self.gui_layers[name].value)))
        self.gui_color.on_update(lambda e: self._set(lambda s: setattr(s, "color_mode", self.gui_color.value)))
        self.gui_point_size.on_update(lambda e: self._set(lambda s: setattr(s, "point_size", float(self.gui_point_size.value))))
        self.gui_max_points.on_update(lambda e: self._set(lambda s: setattr(s, "max_points", int(self.gui_max_points.value))))
        self.gui_follow.on_update(lambda e: self._set(lambda s: setattr(s, "follow", bool(self.gui_follow.value))))
        self.gui_variant.on_update(lambda e: self.set_variant(self.gui_variant.value))
        self.gui_refine.on_update(lambda e: self._set(lambda s: setattr(s, "refine", bool(self.gui_refine.value))))
        self.gui_ab.on_update(lambda e: self._set(lambda s: setattr(s, "ab_mode", bool(self.gui_ab.value))))
        self.gui_variant_b.on_update(lambda e: self._set(lambda s: setattr(s, "variant_b", self.gui_variant_b.value)))
        self.gui_retry.on_click(lambda e: self.retry_failed())
        for h in (self.gui_err_abs, self.gui_err_rel, self.gui_band):
            h.on_update(lambda e: self.set_thresholds(Thresholds(
                error_abs_m=float(self.gui_err_abs.value), error_rel=float(self.gui_err_rel.value),
                band_rel_residual=float(self.gui_band.value))))
        self.gui_panel_which.on_update(lambda e: self._set(lambda s: None))
        self.gui_plot_metric.on_update(lambda e: self._set(lambda s: None))
        self.gui_bm_add.on_click(lambda e: self.add_bookmark(self.gui_bm_note.value))
        self.gui_bm_jump.on_click(lambda e: self._jump_to_selected_bookmark())
        self.gui_bm_del.on_click(lambda e: self._delete_selected_bookmark())
        self.gui_record.on_click(lambda e: self.record_seen_frames())
        self.gui_open.on_click(lambda e: threading.Thread(
            target=self.open, args=(self.gui_root.value, self.gui_seq.value), daemon=True).start())

    # ------------------------------------------------------------------ opening a sequence

    def open(self, data_root: str | Path, sequence_id: str, *, sequence: Any = None) -> bool:
        """Open a sequence (or adopt an opened one). Errors go to the page; returns success."""
        data_root = Path(str(data_root)).expanduser()
        sequence_id = str(sequence_id).strip()
        self.gui_seq_md.content = f"opening `{sequence_id}` under `{data_root}` …"
        try:
            seq = sequence if sequence is not None else fm.open_sequence(data_root, sequence_id)
            if len(seq) < 1:
                raise fm.DataError(data_root, f"sequence {sequence_id!r} has no frames")
        except Exception as e:  # noqa: BLE001 - shown in the page; the server keeps serving
            msg = f"sequence `{sequence_id}` under `{data_root}` failed to load: {fm.one_line(e)}"
            logger.error("%s", msg, exc_info=not isinstance(e, fm.FusionMappingError))
            self._set_error("sequence", msg)
            self.gui_seq_md.content = msg
            return False
        self._close_opened()
        cfg = self.config
        source = FrameSource(seq, config=SourceConfig(store_points=cfg.store_points, panel_width=cfg.panel_width),
                             models=self.models, laser_source=cfg.laser_source)
        budget = LRUCache(max_bytes=int(cfg.cache_mb * 1e6), sizeof=lambda v: getattr(v, "nbytes", 1024))
        worker = Precomputer(source.compute, budget, num_workers=cfg.workers, on_done=self._on_done,
                             describe=lambda k: f"frame {k.index} ({k.variant}{'' if k.refine else ', no refine'})")
        state = ViewerState(playback=Playback(num_frames=len(seq), base_fps=float(self.gui_fps.value),
                                              loop=bool(self.gui_loop.value), speed=float(self.gui_speed.value)))
        state.variant = self.gui_variant.value
        state.variant_b = self.gui_variant_b.value
        state.refine = bool(self.gui_refine.value)
        state.ab_mode = bool(self.gui_ab.value)
        state.layers = {name: bool(cb.value) for name, cb in self.gui_layers.items()}
        state.color_mode = self.gui_color.value
        state.point_size = float(self.gui_point_size.value)
        state.max_points = int(self.gui_max_points.value)
        state.follow = bool(self.gui_follow.value)
        state.thresholds = Thresholds(error_abs_m=float(self.gui_err_abs.value),
                                      error_rel=float(self.gui_err_rel.value),
                                      band_rel_residual=float(self.gui_band.value))
        state.lookahead = int(cfg.lookahead)
        state.prefetch_all = len(seq) <= cfg.prefetch_all_max
        bm_path = cfg.bookmarks or (cfg.sessions_dir / "bookmarks" / f"{_safe(seq.name)}.json")
        bookmarks = BookmarkStore(bm_path, sequence=str(seq.name), num_frames=len(seq))
        try:
            bookmarks.load()
            self._clear_error("bookmarks")
        except ValueError as e:
            self._set_error("bookmarks", f"{e} (bookmarks start empty; the file is replaced on the next change)")
        with self._lock:
            self.opened = Opened(data_root=data_root, sequence_id=sequence_id, source=source, worker=worker,
                                 state=state, bookmarks=bookmarks, history=MetricsHistory())
            self._last_drawn = None
        self._clear_error("sequence")
        self._clear_error("frame")
        self._clear_error("failed frames")
        self.failed_frames.clear()
        self.gui_frame.max = max(1, len(seq) - 1)
        self.gui_frame.disabled = len(seq) < 2
        with contextlib.suppress(Exception):
            self.gui_frame.value = 0
        self.gui_root.value = str(data_root)
        self.gui_seq.value = sequence_id
        kind = "synthetic" if getattr(seq, "is_synthetic", False) else seq.layout
        self.gui_seq_md.content = f"**{seq.name}** ({kind}, {len(seq)} frames) under `{data_root}`"
        self._refresh_bookmarks()
        self._changed(frame_changed=True)
        threading.Thread(target=self._prepare_poses, args=(source,), name="fm-odometry", daemon=True).start()
        logger.info("opened %s (%d frames) under %s", seq.name, len(seq), data_root)
        return True

    def _prepare_poses(self, source: FrameSource) -> None:
        self.notices["poses"] = "running LiDAR odometry (kiss-icp) for Map_t and the trajectory …"
        self._dirty.set()
        source.prepare_poses()
        self.notices.pop("poses", None)
        if source.pose_note:
            self.notices["poses"] = source.pose_note
        with self._lock:
            op = self.opened
        if op is not None and op.source is source:
            # Frames computed before the poses were there lack Map_t: compute them again.
            op.worker.invalidate(lambda k, v: _lacks_map(v))
            self._changed()

    def _close_opened(self) -> None:
        with self._lock:
            op, self.opened = self.opened, None
        if op is not None:
            op.worker.stop(timeout_s=0.1)

    # ------------------------------------------------------------------ state changes

    def _set(self, mutate) -> None:
        with self._lock:
            op = self.opened
            if op is None:
                return
            mutate(op.state)
            op.state.touch()
        self._changed()

    def _changed(self, *, frame_changed: bool = False) -> None:
        with self._lock:
            op = self.opened
            if op is None:
                return
            if frame_changed:
                key = op.state.key()
                self._change = (op.state.playback.frame, time.perf_counter(), op.worker.ready(key))
            op.worker.want(op.state.wanted_keys())
        self._dirty.set()

    def set_frame(self, index: int) -> None:
        with self._lock:
            op = self.opened
            if op is None or op.state.playback.clamp(index) == op.state.playback.frame:
                return
            op.state.playback.seek(index)
            op.state.touch()
        self._changed(frame_changed=True)

    def step(self, delta: int) -> None:
        with self._lock:
            op = self.opened
            if op is None:
                return
            frame = op.state.playback.step(delta)
        self.gui_frame.value = frame   # triggers set_frame via on_update

    def toggle_play(self, playing: bool | None = None) -> None:
        with self._lock:
            op = self.opened
            if op is None:
                return
            pb = op.state.playback
            want = (not pb.playing) if playing is None else playing
            if want:
                pb.play(now_s())
            else:
                pb.pause()
            op.state.touch()
        self.gui_play.label = "Pause" if want else "Play"
        self.gui_play.icon = viser.Icon.PLAYER_PAUSE if want else viser.Icon.PLAYER_PLAY
        self._changed()

    def set_layer(self, name: str, visible: bool) -> None:
        self._set(lambda s: s.layers.__setitem__(name, visible))

    def set_variant(self, variant: str) -> None:
        self._set(lambda s: setattr(s, "variant", variant))

    def set_thresholds(self, th: Thresholds) -> None:
        self._set(lambda s: setattr(s, "thresholds", th))

    def retry_failed(self) -> None:
        with self._lock:
            op = self.opened
        if op is not None:
            if self.models is not None:
                self.models.forget_errors()
            op.worker.invalidate(lambda k, v: isinstance(v, Failure) or _model_failed(v))
            self._clear_error("frame")
            self._clear_error("model")
            self._clear_error("failed frames")
            self.failed_frames.clear()
            self._changed()

    # ------------------------------------------------------------------ worker results

    def _on_done(self, key: FrameKey, result: Any) -> None:
        with self._lock:
            op = self.opened
            if op is None:
                return
            if isinstance(result, Failure):
                self.failed_frames[key.index] = result.message
                shown = ", ".join(str(i) for i in sorted(self.failed_frames)[:20])
                self._set_error("failed frames", f"{len(self.failed_frames)} frame(s) could not be computed ({shown}); "
                                f"last: {result.message}. Fix the input and press *Retry failed frames* (Model tab).")
            if _lacks_map(result) and op.source.poses_ready:
                # computed while odometry ran, landed after the app invalidated such frames
                op.worker.invalidate(lambda k, v: k == key)
            if isinstance(result, FrameBundle) and result.model is not None:
                op.history.record(key, result.model.metrics)
            wanted_now = key in op.state.wanted_keys()[:2]
            st = op.state
            mode, th, cap = st.color_mode, st.thresholds, st.max_points
        if isinstance(result, FrameBundle):
            warm(result, mode, th, cap, op.source.config.max_error_m)  # in the worker: drawing only sends
        if wanted_now or isinstance(result, FrameBundle):
            self._dirty.set()

    def _ready(self, op: Opened, index: int) -> bool:
        st = op.state
        keys = [st.key(index)]
        if st.ab_mode and st.model_on and st.variant_b != st.variant:
            keys.append(st.key(index, variant=st.variant_b))
        return all(op.worker.ready(k) for k in keys)

    # ------------------------------------------------------------------ threads

    def _playback_loop(self) -> None:
        while not self._stop.is_set():
            sleep = 0.05
            advanced = None
            with self._lock:
                op = self.opened
                if op is not None and op.state.playback.playing:
                    pb = op.state.playback
                    advanced = pb.tick(now_s(), lambda i: self._ready(op, i))
                    if advanced is not None:
                        op.state.touch()
                    if not pb.playing:  # reached the end without loop
                        self.gui_play.label = "Play"
                        self.gui_play.icon = viser.Icon.PLAYER_PLAY
                    sleep = pb.seconds_to_next(now_s())
            if advanced is not None:
                self._changed(frame_changed=True)
                self.gui_frame.value = advanced  # the slider follows; set_frame sees no change
            self._stop.wait(max(0.002, sleep))

    def _render_loop(self) -> None:
        last_status = 0.0
        while not self._stop.is_set():
            self._dirty.wait(0.25)
            self._dirty.clear()
            try:
                self.render_once()
                if time.monotonic() - last_status > 0.5:
                    self._update_status()
                    last_status = time.monotonic()
            except Exception:  # noqa: BLE001 - a drawing bug must not kill the page
                logger.exception("drawing failed")
                self._set_error("draw", "drawing the frame failed (see the server log)")

    def render_once(self) -> bool:
        """Draw the current state if its frame is computed and not drawn yet; True if drawn."""
        with self._lock:
            op = self.opened
            if op is None:
                return False
            st = op.state
            key = st.key()
            key_b = (st.key(variant=st.variant_b)
                     if st.ab_mode and st.model_on and st.variant_b != st.variant else None)
            version = st.version
        bundle = op.worker.get(key)
        bundle_b = op.worker.get(key_b) if key_b is not None else None
        if bundle is None:
            return False
        sig = (version, key, id(bundle), key_b, id(bundle_b), self.gui_panel_which.value, self.gui_plot_metric.value)
        if sig == self._last_drawn:
            return False
        with self._draw_lock:
            t0 = time.perf_counter()
            if isinstance(bundle, Failure):
                self._set_error("frame", bundle.message)
                with self.server.atomic():
                    for nodes in self.scene.layer_nodes().values():
                        for h in nodes:
                            h.visible = False
                    self._clear_panels(op, key.index, bundle.message)
                self.server.flush()
            else:
                self._clear_error("frame")
                self._set_model_error(bundle)
                b_ok = bundle_b if isinstance(bundle_b, FrameBundle) else None
                with self.server.atomic():
                    self.scene.draw(bundle, b_ok, st, op.source.poses_world_velo,
                                    max_error_m=op.source.config.max_error_m)
                    self._update_panels(op, bundle, b_ok)
                self.server.flush()
            self.last_draw_ms = (time.perf_counter() - t0) * 1e3
            self._last_drawn = sig
            self.drawn_key = key
            self.draw_count += 1
            ch = self._change
            if ch is not None and ch[0] == key.index:
                self.latencies.append(((time.perf_counter() - ch[1]) * 1e3, ch[2]))
                self._change = None
        return True

    def wait_drawn(self, key: FrameKey, timeout_s: float = 30.0) -> bool:
        """Block until ``key`` is what the scene shows (tests, benchmark)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.drawn_key == key and self._last_drawn is not None:
                with self._lock:
                    if self.opened is not None and self._last_drawn[0] == self.opened.state.version:
                        return True
            time.sleep(0.01)
        return False

    # ------------------------------------------------------------------ panels

    def _update_panels(self, op: Opened, bundle: FrameBundle, bundle_b: FrameBundle | None) -> None:
        st = op.state
        sf = bundle.scene
        which = self.gui_panel_which.value
        pick = st.pick if st.pick is not None and st.pick.frame == sf.index else None

        def show(handle: Any, img: np.ndarray, jpeg: bytes | None) -> None:
            if pick is not None:  # the marked pixel changes the image: encode it now
                P.set_gui_jpeg(handle, img, P.encode_jpeg(P.mark_pixel(img, pick.pixel_uv, sf.image_size[0])))
            else:
                P.set_gui_jpeg(handle, img, jpeg)

        self.gui_img.visible = which in ("all", "image + mask")
        self.gui_depth.visible = which in ("all", "depth")
        self.gui_err.visible = which in ("all", "error")
        if self.gui_img.visible:
            show(self.gui_img, sf.overlay, sf.overlay_jpeg)
        m = bundle.model
        if self.gui_depth.visible:
            if m is not None:
                show(self.gui_depth, m.depth_panel, m.depth_jpeg)
            else:
                P.set_gui_jpeg(self.gui_depth, *_no_model_panel(sf))
        if self.gui_err.visible:
            if m is not None:
                show(self.gui_err, m.error_panel, m.error_jpeg)
            else:
                P.set_gui_jpeg(self.gui_err, *_no_model_panel(sf))

        # metrics table (A, and B in A/B mode) and the plot along the sequence
        rows = []
        if m is not None:
            rows.append((f"A: {m.variant}{' + refine' if m.tilde is not None else ''}", m.metrics))
        mb = bundle_b.model if bundle_b is not None else None
        if mb is not None:
            rows.append((f"B: {mb.variant}{' + refine' if mb.tilde is not None else ''}", mb.metrics))
        text = P.metrics_markdown(rows)
        if m is not None and m.error_stats.get("num_pixels"):
            es = m.error_stats
            text += (f"\n\nvs projected LiDAR ({int(es['num_pixels'])} px): mean |err| {P.fmt(es.get('mae_m'), 2)} m, "
                     f"median {P.fmt(es.get('median_m'), 2)} m")
        self.gui_metrics.content = text
        metric = {METRIC_LABELS[k]: k for k in METRIC_NAMES}[self.gui_plot_metric.value]
        keys = [(st.variant, st.refine)]
        if mb is not None:
            keys.append((st.variant_b, st.refine))
        data = op.history.aligned(metric, keys)
        if len(data[0]) < 2:  # uPlot needs two x values
            data = tuple(np.r_[d, d] if i else np.r_[d, d + 1] for i, d in enumerate(data)) if len(data[0]) else \
                (np.array([0.0, 1.0]),) + tuple(np.array([np.nan, np.nan]) for _ in keys)
        series = [uplot.Series(label="frame")] + [
            uplot.Series(label=f"{'AB'[i]}: {v}", stroke=PLOT_COLOURS[i], width=2) for i, (v, _) in enumerate(keys)]
        if len(self.gui_plot.series) != len(series):
            self.gui_plot.series = tuple(series)
        self.gui_plot.data = data

        # diagnostics counts (live thresholds)
        primary = self.scene.primary_cloud(m, st)
        if primary is not None:
            from .scene import live_labels

            n = min(st.max_points, len(primary.points_velo))
            lt, mis = live_labels(primary, n, st.thresholds)
            frac = primary.total / max(1, len(primary.points_velo))
            which_cloud = "tilde PL_t" if primary is m.tilde else "hat PL_t"
            self.gui_counts.content = (
                f"**{which_cloud}**, {n} of {primary.total} points shown\n\n"
                f"- long-tail: **{int(lt.sum())}** shown (≈{int(lt.sum() * frac)} in the full cloud)\n"
                f"- misaligned: **{int(mis.sum())}** shown (≈{int(mis.sum() * frac)} in the full cloud)\n\n"
                f"pipeline (default thresholds, hat PL_t): {m.metrics.get('num_long_tail')} long-tail, "
                f"{m.metrics.get('num_misaligned')} misaligned")
        else:
            self.gui_counts.content = "_choose a variant to label points_"
        notes = list(sf.notes) + (list(m.notes) if m is not None else [])
        self.gui_model_notes.content = ("\n".join(f"- {n}" for n in notes)) if notes else ""

    def _clear_panels(self, op: Opened, index: int, message: str) -> None:
        """A frame that could not be computed: its 2D panels show a placeholder (never the
        previous frame's pictures), its metrics and counts are emptied and its note says why."""
        calib = op.source.seq.calib
        w = int(op.source.config.panel_width)
        h = max(32, int(round(w * calib.height / max(1, calib.width))))
        img = P.placeholder(w, h, f"frame {index}: no data (see the note)")
        jpeg = P.encode_jpeg(img)
        for handle in (self.gui_img, self.gui_depth, self.gui_err):
            P.set_gui_jpeg(handle, img, jpeg)
        self.gui_metrics.content = f"_frame {index} could not be read: no metrics_"
        self.gui_counts.content = ""
        self.gui_model_notes.content = f"- {message}"

    def _set_model_error(self, bundle: FrameBundle) -> None:
        if bundle.model_error:
            self._set_error("model", bundle.model_error)
        else:
            self._clear_error("model")

    # ------------------------------------------------------------------ status / errors

    def _set_error(self, kind: str, message: str) -> None:
        if self.errors.get(kind) != message:
            self.errors[kind] = message
            logger.warning("[%s] %s", kind, message)
            self._render_errors()

    def _clear_error(self, kind: str) -> None:
        if self.errors.pop(kind, None) is not None:
            self._render_errors()

    def _render_errors(self) -> None:
        lines = [f"**⚠ {kind}:** {msg}" for kind, msg in self.errors.items()]
        self.gui_errors.content = "\n\n".join(lines)
        self.gui_errors.visible = bool(lines)

    def _update_status(self) -> None:
        with self._lock:
            op = self.opened
            if op is None:
                text = "_no sequence open_ — use the **Sequence** tab"
            else:
                st = op.state
                pb = st.playback
                key = st.key()
                ready = op.worker.ready(key)
                fps = pb.achieved_fps()
                ws = op.worker.stats()
                drawn = self.drawn_key
                seq = op.source.seq
                name = seq.frame_name(pb.frame) if hasattr(seq, "frame_name") else str(pb.frame)
                text = (f"**{seq.name}** frame **{pb.frame}** / {pb.num_frames - 1} (`{name}`)"
                        f" · {'playing' if pb.playing else 'paused'}"
                        + (f" {fps:.1f} fps" if pb.playing and fps else "")
                        + (" · **computing…**" if not ready else "")
                        + (f" · showing frame {drawn.index}" if drawn is not None and drawn.index != pb.frame else "")
                        + f"\n\ncache {int(ws['cached'])} frames ({ws['cache_mb']:.0f} MB)"
                        + (f" · {ws['compute_ms_median']:.0f} ms/frame" if ws["computed"] else "")
                        + f" · draw {self.last_draw_ms:.0f} ms")
        for n in self.notices.values():
            text += f"\n\n_{n}_"
        if text != self._status_text:
            self._status_text = text
            self.gui_status.content = text

    # ------------------------------------------------------------------ picking

    def _on_click(self, event: Any) -> None:
        if not self.gui_pick_on.value:
            return
        self.pick(event.ray_origin, event.ray_direction)

    def pick(self, ray_origin: Any, ray_direction: Any) -> PickResult | None:
        """Pick the shown predicted point nearest the click ray (server side)."""
        with self._draw_lock:
            o, d = self.scene.ray_to_ego(ray_origin, ray_direction)
            best = None
            for layer, pts, cloud, rows in self.scene.pickable():
                j = pick_on_ray(o, d, pts)
                if j is None:
                    continue
                t = float((pts[j] - o) @ (d / np.linalg.norm(d)))
                if best is None or t < best[0] - 0.05:
                    best = (t, layer, int(rows[j]), cloud)
            with self._lock:
                op = self.opened
                frame = op.state.playback.frame if op is not None else -1
        if best is None:
            self.gui_pick.content = "_no predicted point near the click (enable hat/tilde PL_t and a variant)_"
            return None
        _, layer, i, cloud = best
        if layer in ("long_tail", "misaligned"):   # highlighted points are rows of the primary cloud
            layer = "pl_tilde" if cloud is getattr(self.scene.drawn_model, "tilde", None) else "pl_hat"
        pt = cloud.points_velo[i]
        thresholds = op.state.thresholds
        from .scene import live_labels

        lt, mis = live_labels(cloud, min(op.state.max_points, len(cloud.points_velo)), thresholds)
        label = "long-tail" if lt[i] else ("misaligned" if mis[i] else "ok")
        u, v = (int(x) for x in cloud.uv[i])
        bundle = op.worker.cache.peek(op.state.key())
        lidar_d = bundle.scene.lidar_depth_at(u, v) if isinstance(bundle, FrameBundle) else None
        err = float(cloud.error_m[i]) if cloud.error_m is not None and np.isfinite(cloud.error_m[i]) else None
        gt = float(cloud.gt_depth_m[i]) if cloud.gt_depth_m is not None and cloud.gt_depth_m[i] > 0 else None
        res = PickResult(layer=layer, frame=frame, point_velo=tuple(float(x) for x in pt), pixel_uv=(u, v),
                         depth_m=float(cloud.depth_m[i]), error_m=err, label=label, lidar_depth_m=lidar_d,
                         gt_depth_m=gt)
        self.gui_pick.content = (
            f"**{layer}** point at ({res.point_velo[0]:.2f}, {res.point_velo[1]:.2f}, {res.point_velo[2]:.2f}) m\n\n"
            f"- pixel (u, v): **({u}, {v})**\n- predicted depth: **{res.depth_m:.2f} m**\n"
            f"- error to Map_t: **{P.fmt(err, 2)} m**\n- label: **{label}**\n"
            f"- LiDAR depth at pixel: {P.fmt(lidar_d, 2)} m" + (f"\n- ground-truth depth: {gt:.2f} m" if gt else ""))
        self._set(lambda s: setattr(s, "pick", res))
        return res

    # ------------------------------------------------------------------ bookmarks / recording

    def add_bookmark(self, note: str) -> None:
        with self._lock:
            op = self.opened
            if op is None:
                return
            try:
                op.bookmarks.add(op.state.playback.frame, note)
                self._clear_error("bookmarks")
            except (OSError, ValueError) as e:
                self._set_error("bookmarks", f"could not save the bookmark: {e}")
        self.gui_bm_note.value = ""
        self._refresh_bookmarks()

    def _bookmark_label(self, frame: int, note: str) -> str:
        return f"{frame}: {note}" if note else f"{frame}"

    def _refresh_bookmarks(self) -> None:
        op = self.opened
        items = op.bookmarks.items if op is not None else []
        options = tuple(self._bookmark_label(b.frame, b.note) for b in items) or ("(none)",)
        self.gui_bm_list.options = options
        self.gui_bm_list.value = options[0]
        if op is not None:
            where = op.bookmarks.path
            self.gui_bm_md.content = (
                "\n".join(f"- frame **{b.frame}**: {b.note or '_no note_'}" for b in items) or "_no bookmarks_"
            ) + (f"\n\nsaved to `{where}`" if where else "")

    def _selected_bookmark_frame(self) -> int | None:
        value = self.gui_bm_list.value
        if value == "(none)":
            return None
        try:
            return int(value.split(":", 1)[0])
        except ValueError:
            return None

    def _jump_to_selected_bookmark(self) -> None:
        f = self._selected_bookmark_frame()
        if f is not None:
            self.gui_frame.value = f

    def _delete_selected_bookmark(self) -> None:
        f = self._selected_bookmark_frame()
        op = self.opened
        if f is not None and op is not None:
            try:
                op.bookmarks.remove(f)
            except OSError as e:
                self._set_error("bookmarks", f"could not save the bookmarks: {e}")
            self._refresh_bookmarks()

    def record_seen_frames(self) -> None:
        """Record the frames seen so far (current variant) as a session, in the background."""
        op = self.opened
        if op is None or (self._recording is not None and self._recording.is_alive()):
            return
        st = op.state
        frames = sorted({k.index for k in op.worker.cache.keys()
                         if k.variant == st.variant and k.refine == st.refine} | {st.playback.frame})
        if st.variant == NO_MODEL or self.models is None:
            self.gui_record_md.content = "_choose a variant first: a session records the model's results_"
            return

        def run() -> None:
            try:
                from . import record

                name = f"{op.source.seq.name}_{st.variant}"
                out = record.new_session_dir(self.config.sessions_dir, name)
                self.gui_record_md.content = f"recording {len(frames)} frames to `{out}` …"
                variant, refine = st.variant, st.refine
                results = (self.models.process(op.source.seq, i, variant, refine) for i in frames)
                summary = record.record_session(
                    results, out, total=len(frames), poses_world_velo=op.source.poses_world_velo,
                    bookmarks={b.frame: b.note for b in op.bookmarks.items},
                    run_info={"command": "fm-viewer (Record control)", "sequence": str(op.source.seq.name),
                              "data_root": str(op.data_root), "variant": st.variant, "refine": st.refine,
                              "frames": frames})
                self.gui_record_md.content = (f"recorded {summary.num_frames} frames to `{summary.session_dir}` "
                                              f"({summary.mb_per_frame:.2f} MB/frame); "
                                              f"replay: `fm-viewer replay {summary.session_dir}`")
            except Exception as e:  # noqa: BLE001
                logger.error("recording failed: %s", fm.one_line(e), exc_info=not isinstance(e, fm.FusionMappingError))
                self._set_error("record", f"recording failed: {fm.one_line(e)}")
                self.gui_record_md.content = ""

        self._recording = threading.Thread(target=run, name="fm-record", daemon=True)
        self._recording.start()

    # ------------------------------------------------------------------ lifecycle

    def serve_forever(self) -> None:
        try:
            while not self._stop.is_set():
                self._stop.wait(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def stop(self) -> None:
        self._stop.set()
        self._dirty.set()
        self._close_opened()
        for t in self._threads:
            t.join(timeout=2.0)
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()


# ---------------------------------------------------------------------- helpers


def _limit_torch_threads(n: int) -> None:
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency of fusionmapping
        return
    torch.set_num_threads(max(1, int(n)))


def warm(bundle: FrameBundle, mode: str, thresholds: Thresholds, cap: int, max_error_m: float) -> None:
    """Compute (memoise) the colours and labels a draw of ``bundle`` needs, off the render path."""
    from .scene import FIXED_RGB, NEUTRAL_RGB, colors_for, live_labels

    sf = bundle.scene
    colors_for(sf.lidar, mode, NEUTRAL_RGB["lidar"], cap, max_error_m)
    if sf.map_cloud is not None:
        colors_for(sf.map_cloud, mode, NEUTRAL_RGB["map"], cap, max_error_m)
    m = bundle.model
    if m is not None:
        for name, cloud in (("pl_hat", m.hat), ("pl_tilde", m.tilde)):
            if cloud is not None:
                colors_for(cloud, mode, FIXED_RGB[name], cap, max_error_m)
                live_labels(cloud, min(cap, len(cloud.points_velo)), thresholds)


_NO_MODEL_PANELS: dict[tuple[int, int], tuple[np.ndarray, bytes]] = {}


def _no_model_panel(sf: Any) -> tuple[np.ndarray, bytes]:
    h, w = sf.overlay.shape[:2]
    if (h, w) not in _NO_MODEL_PANELS:
        img = P.placeholder(w, h, "no model: choose a variant in the Model tab")
        _NO_MODEL_PANELS[(h, w)] = (img, P.encode_jpeg(img))
    return _NO_MODEL_PANELS[(h, w)]


def _lacks_map(value: Any) -> bool:
    return isinstance(value, FrameBundle) and value.scene.map_pending


def _model_failed(value: Any) -> bool:
    return isinstance(value, FrameBundle) and value.model_error is not None


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name) or "sequence"


