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

The side panel is built by :mod:`fm_viewer.gui`, one module per folder or tab, each owning its
widgets and their callbacks; this module owns the threads, the opened sequence and drawing. The
GUI is shared by every connected browser (one debugging session, several windows).
"""

from __future__ import annotations

import collections
import contextlib
import io
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import viser

import fusionmapping as fm

from .config import AppConfig, available_variants, pipeline_factory
from .frames import FrameBundle, FrameSource, ModelRunner, SourceConfig
from .gui.bookmarks import BookmarksTab, RecordJob
from .gui.diagnostics import DiagnosticsTab
from .gui.images import ImagesFolder
from .gui.inspect import InspectTab, nearest_shown_point, picked_point
from .gui.layers import LayersTab
from .gui.metrics import MetricsFolder
from .gui.model import ModelTab
from .gui.playback import PlaybackFolder
from .gui.sequence import SequenceTab
from .gui.status import StatusArea, status_text
from .gui.whatif import WhatIfTab, describe_sensor
from .scene import SceneLayers
from .state import (
    NO_MODEL,
    BookmarkStore,
    FrameKey,
    MetricsHistory,
    PickResult,
    Thresholds,
    ViewerState,
    assign,
    now_s,
)
from .worker import Failure, LRUCache, Precomputer

logger = logging.getLogger(__name__)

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
    sensor_path: Path | None = None
    """The sequence's sensor config file (What-if tab: loaded on open when it exists, Save writes it)."""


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
            if cfg.variant != NO_MODEL and cfg.variant not in fm.VARIANTS:
                raise fm.ConfigError(f"unknown variant {cfg.variant!r}; choose one of {', '.join(fm.VARIANTS)}")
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
        """The side panel: status and errors on top, then one builder per folder and tab."""
        gui, cfg = self.server.gui, self.config
        self.status_gui = StatusArea(gui)
        self.errors = self.status_gui.errors
        self.playback_gui = PlaybackFolder(gui, self, cfg.fps)
        self.images_gui = ImagesFolder(gui, self, cfg.panel_width)
        self.metrics_gui = MetricsFolder(gui, self)
        tabs = gui.add_tab_group()
        self.layers_gui = LayersTab(tabs, gui, self, show_lidar=cfg.show_lidar, max_points=cfg.max_points,
                                    store_points=cfg.store_points)
        self.model_gui = ModelTab(tabs, gui, self, variants=self.variants, default_variant=self.default_variant,
                                  refine=cfg.refine)
        self.whatif_gui = WhatIfTab(tabs, gui, self)
        self.diagnostics_gui = DiagnosticsTab(tabs, gui, self)
        self.inspect_gui = InspectTab(tabs, gui)
        self.bookmarks_gui = BookmarksTab(tabs, gui, self)
        self.sequence_gui = SequenceTab(tabs, gui, self)

    def open_in_background(self, data_root: str, sequence_id: str) -> None:
        """:meth:`open` on its own thread (the Sequence tab's Open button must not block)."""
        threading.Thread(target=self.open, args=(data_root, sequence_id), daemon=True).start()

    # ------------------------------------------------------------------ opening a sequence

    def open(self, data_root: str | Path, sequence_id: str, *, sequence: "fm.Sequence | None" = None) -> bool:
        """Open a sequence (or adopt an opened one). Errors go to the page; returns success."""
        data_root = Path(str(data_root)).expanduser()
        sequence_id = str(sequence_id).strip()
        self.sequence_gui.status.content = f"opening `{sequence_id}` under `{data_root}` …"
        try:
            seq = sequence if sequence is not None else fm.open_sequence(data_root, sequence_id)
            if len(seq) < 1:
                raise fm.DataError(data_root, f"sequence {sequence_id!r} has no frames")
        except Exception as e:  # noqa: BLE001 - shown in the page; the server keeps serving
            msg = f"sequence `{sequence_id}` under `{data_root}` failed to load: {fm.one_line(e)}"
            logger.error("%s", msg, exc_info=not isinstance(e, fm.FusionMappingError))
            self._set_error("sequence", msg)
            self.sequence_gui.status.content = msg
            return False
        self._close_opened()
        cfg = self.config
        source = FrameSource(seq, config=SourceConfig(store_points=cfg.store_points, panel_width=cfg.panel_width),
                             models=self.models, laser_source=cfg.laser_source)
        budget = LRUCache(max_bytes=int(cfg.cache_mb * 1e6), sizeof=lambda v: getattr(v, "nbytes", 1024))
        worker = Precomputer(source.compute, budget, num_workers=cfg.workers, on_done=self._on_done,
                             describe=lambda k: f"frame {k.index} ({k.variant}{'' if k.refine else ', no refine'})")
        state = ViewerState(playback=self.playback_gui.playback(len(seq)))
        self.model_gui.apply(state)
        self.layers_gui.apply(state)
        state.thresholds = self.diagnostics_gui.thresholds()
        state.lookahead = int(cfg.lookahead)
        state.prefetch_all = len(seq) <= cfg.prefetch_all_max
        state.compare_sensor = bool(self.whatif_gui.compare.value)
        sensor_path = cfg.sensor_config or default_sensor_config_path(cfg.sessions_dir, str(seq.name))
        state.sensor, sensor_note = self._load_sensor(source, sensor_path)
        bm_path = cfg.bookmarks or (cfg.sessions_dir / "bookmarks" / f"{_safe(seq.name)}.json")
        bookmarks = BookmarkStore(bm_path, sequence=str(seq.name), num_frames=len(seq))
        try:
            bookmarks.load()
            self._clear_error("bookmarks")
        except ValueError as e:
            self._set_error("bookmarks", f"{e} (bookmarks start empty; the file is replaced on the next change)")
        with self._lock:
            self.opened = Opened(data_root=data_root, sequence_id=sequence_id, source=source, worker=worker,
                                 state=state, bookmarks=bookmarks, history=MetricsHistory(), sensor_path=sensor_path)
            self._last_drawn = None
        self._clear_error("sequence")
        self._clear_error("frame")
        self._clear_error("failed frames")
        self.failed_frames.clear()
        self.playback_gui.reset(len(seq))
        self.sequence_gui.root.value = str(data_root)
        self.sequence_gui.seq.value = sequence_id
        kind = "synthetic" if getattr(seq, "is_synthetic", False) else seq.layout
        self.sequence_gui.status.content = f"**{seq.name}** ({kind}, {len(seq)} frames) under `{data_root}`"
        self.bookmarks_gui.show(bookmarks)
        self.whatif_gui.show_setting(state.sensor, None)
        self.whatif_gui.show_file(sensor_note)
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

    def update_state(self, mutate) -> None:
        """Apply ``mutate`` to the open sequence's state (under the lock), then redraw."""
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
        self.go_to_frame(frame)   # triggers set_frame via on_update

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
        self.playback_gui.show_playing(want)
        self._changed()

    def set_layer(self, name: str, visible: bool) -> None:
        self.update_state(lambda s: s.layers.__setitem__(name, visible))

    def set_variant(self, variant: str) -> None:
        self.update_state(lambda s: assign(s, variant=variant))

    def set_thresholds(self, th: Thresholds) -> None:
        self.update_state(lambda s: assign(s, thresholds=th))

    # ------------------------------------------------------------------ what-if sensor setting

    def _load_sensor(self, source: FrameSource, path: Path) -> tuple["fm.SensorConfig", str]:
        """(the setting to start with, a line for the What-if tab): the sequence's sensor config
        file where there is one, else the sequence's own setting; a bad file is an error in the page."""
        own = source.sensor_default
        if not path.is_file():
            self._clear_error("sensor config")
            return own, f"sensor config: `{path}` (not saved yet)"
        try:
            loaded = fm.load_sensor_config(path).resolved(source.base.config, source.seq)
        except fm.FusionMappingError as e:
            self._set_error("sensor config", f"{e} (the sequence's own setting is used)")
            return own, f"sensor config: `{path}` could not be read"
        self._clear_error("sensor config")
        return loaded, f"sensor config: loaded `{path}`"

    def set_sensor(self, sensor: "fm.SensorConfig") -> None:
        """Compute under the what-if ``sensor`` setting from now on; the setting it replaces is
        kept as the A/B's previous one, if its frame was computed (one passed on the way and
        never shown, e.g. a step of several key presses, is not worth comparing against: the
        previous one stays). Cached frames of any other setting are dropped, and the metrics
        plot starts again (its frames were of the old setting)."""
        with self._lock:
            op = self.opened
            if op is None:
                return
            st = op.state
            if sensor == st.sensor:
                return
            if st.sensor_prev is None or op.worker.ready(st.key()):
                st.sensor_prev = st.sensor
            st.sensor = sensor
            keep = (st.sensor, st.sensor_prev)
            op.worker.invalidate(lambda k, v: k.sensor not in keep)
            op.history.clear()
            st.touch()
            prev = st.sensor_prev
        self.whatif_gui.show_setting(sensor, prev)
        logger.info("sensor setting: %s (was %s)", describe_sensor(sensor), describe_sensor(prev))
        self._changed(frame_changed=True)

    def reset_sensor(self) -> None:
        """Back to the sequence's own setting (the current one becomes the previous)."""
        op = self.opened
        if op is not None:
            self.set_sensor(op.source.sensor_default)

    def save_sensor_config(self) -> Path | None:
        """Write the current setting to the sequence's sensor config file; returns its path."""
        with self._lock:
            op = self.opened
            if op is None or op.sensor_path is None or op.state.sensor is None:
                return None
            path, sensor, name = op.sensor_path, op.state.sensor, str(op.source.seq.name)
        try:
            fm.save_sensor_config(path, sensor, sequence=name)
        except (fm.FusionMappingError, OSError) as e:
            self._set_error("sensor config", f"could not save the sensor config: {fm.one_line(e)}")
            return None
        self._clear_error("sensor config")
        self.whatif_gui.show_file(f"sensor config: saved to `{path}` (use it with `--sensor-config {path}`)")
        return path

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
            if key.sensor not in (op.state.sensor, op.state.sensor_prev):
                op.worker.cache.discard(key)   # finished after its setting was left: dropped, never shown
                return
            if isinstance(result, FrameBundle) and result.model is not None and key.sensor == op.state.sensor:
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
        if st.comparing_sensor:
            keys.append(st.key(index, sensor=st.sensor_prev))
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
                        self.playback_gui.show_playing(False)
                    sleep = pb.seconds_to_next(now_s())
            if advanced is not None:
                self._changed(frame_changed=True)
                self.playback_gui.frame.value = advanced  # the slider follows; set_frame sees no change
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
            key_prev = st.key(sensor=st.sensor_prev) if st.comparing_sensor else None
            version = st.version
        bundle = op.worker.get(key)
        bundle_b = op.worker.get(key_b) if key_b is not None else None
        bundle_prev = op.worker.get(key_prev) if key_prev is not None else None
        if bundle is None:
            return False
        sig = (version, key, id(bundle), key_b, id(bundle_b), key_prev, id(bundle_prev), self.images_gui.which.value,
               self.metrics_gui.plot_metric.value)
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
                prev_ok = bundle_prev if isinstance(bundle_prev, FrameBundle) else None
                with self.server.atomic():
                    self.scene.draw(bundle, b_ok, st, op.source.poses_world_velo,
                                    max_error_m=op.source.config.max_error_m, bundle_prev=prev_ok)
                    self._update_panels(op, bundle, b_ok)
                    self.whatif_gui.show(bundle, prev_ok, st)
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
        sf, m = bundle.scene, bundle.model
        self.images_gui.show(bundle, st.pick if st.pick is not None and st.pick.frame == sf.index else None)
        mb = bundle_b.model if bundle_b is not None else None
        keys = [(st.variant, st.refine)] + ([(st.variant_b, st.refine)] if mb is not None else [])
        self.metrics_gui.show(m, mb, op.history, keys)
        self.diagnostics_gui.show_counts(m, self.scene.primary_cloud(m, st), st.max_points, st.thresholds)
        self.model_gui.show_notes(list(sf.notes) + (list(m.notes) if m is not None else []))

    def _clear_panels(self, op: Opened, index: int, message: str) -> None:
        """A frame that could not be computed: its 2D panels show a placeholder (never the
        previous frame's pictures), its metrics and counts are emptied and its note says why."""
        calib = op.source.seq.calib
        w = int(op.source.config.panel_width)
        self.images_gui.clear(w, max(32, int(round(w * calib.height / max(1, calib.width)))), index)
        self.metrics_gui.clear(index)
        self.diagnostics_gui.clear()
        self.model_gui.show_notes([message])

    def _set_model_error(self, bundle: FrameBundle) -> None:
        if bundle.model_error:
            self._set_error("model", bundle.model_error)
        else:
            self._clear_error("model")

    # ------------------------------------------------------------------ status / errors

    def _set_error(self, kind: str, message: str) -> None:
        self.status_gui.set_error(kind, message)

    def _clear_error(self, kind: str) -> None:
        self.status_gui.clear_error(kind)

    def _update_status(self) -> None:
        with self._lock:
            text = status_text(self.opened, self.drawn_key, self.last_draw_ms)
        self.status_gui.show_status(text, list(self.notices.values()))

    # ------------------------------------------------------------------ picking

    def _on_click(self, event: Any) -> None:
        if not self.inspect_gui.pick_on.value:
            return
        self.pick(event.ray_origin, event.ray_direction)

    def pick(self, ray_origin: Any, ray_direction: Any) -> PickResult | None:
        """Pick the shown predicted point nearest the click ray (server side)."""
        with self._draw_lock:
            hit = nearest_shown_point(self.scene, ray_origin, ray_direction)
            with self._lock:
                op = self.opened
        if hit is None or op is None:
            self.inspect_gui.show(None)
            return None
        bundle = op.worker.cache.peek(op.state.key())
        res = picked_point(*hit, op.state.playback.frame, op.state,
                           bundle if isinstance(bundle, FrameBundle) else None)
        self.inspect_gui.show(res)
        self.update_state(lambda s: assign(s, pick=res))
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
        self.bookmarks_gui.note.value = ""
        self.bookmarks_gui.show(op.bookmarks)

    def delete_bookmark(self, frame: int) -> None:
        op = self.opened
        if op is None:
            return
        try:
            op.bookmarks.remove(frame)
        except OSError as e:
            self._set_error("bookmarks", f"could not save the bookmarks: {e}")
        self.bookmarks_gui.show(op.bookmarks)

    def go_to_frame(self, index: int) -> None:
        """Move the frame slider to ``index`` (its callback moves the state)."""
        self.playback_gui.frame.value = index

    def record_seen_frames(self) -> None:
        """Record the frames seen so far (current variant) as a session, in the background."""
        op = self.opened
        if op is None or (self._recording is not None and self._recording.is_alive()):
            return
        st = op.state
        if st.variant == NO_MODEL or self.models is None:
            self.bookmarks_gui.record_md.content = "_choose a variant first: a session records the model's results_"
            return
        frames = sorted({k.index for k in op.worker.cache.keys()
                         if k.variant == st.variant and k.refine == st.refine and k.sensor == st.sensor}
                        | {st.playback.frame})
        job = RecordJob(models=self.models, opened=op, frames=frames, variant=st.variant, refine=st.refine,
                        sessions_dir=self.config.sessions_dir, sensor=st.sensor)
        self._recording = threading.Thread(target=job.run, args=(self.bookmarks_gui, self._set_error),
                                           name="fm-record", daemon=True)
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
    import torch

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


def _lacks_map(value: Any) -> bool:
    return isinstance(value, FrameBundle) and value.scene.map_pending


def _model_failed(value: Any) -> bool:
    return isinstance(value, FrameBundle) and value.model_error is not None


def default_sensor_config_path(sessions_dir: Path, sequence: str) -> Path:
    """Where a sequence's sensor config file lives unless ``--sensor-config`` says:
    ``<sessions_dir>/sensors/<sequence>.json`` (beside the bookmarks; never inside a data root)."""
    return Path(sessions_dir) / "sensors" / f"{_safe(sequence)}.json"


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name) or "sequence"


