"""fm-viewer app behaviour with a live viser server but no browser: layers per frame, caps,
A/B, picking, precision far from the origin, start-up errors, failures that must not kill the
server. Real synthetic data and real (tiny, untrained) checkpoints throughout."""

from __future__ import annotations

import shutil
import socket
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from _session_data import NUM_FRAMES, SEQ_ID
from viewer_helpers import REFINE_DZ_M, all_computed, free_port, synthetic_root, tiny_checkpoints, wait_until

from fm_viewer.app import AppConfig, ViewerApp
from fm_viewer.state import NO_MODEL, FrameKey, Thresholds, assign


@pytest.fixture(scope="session")
def synth(tmp_path_factory) -> Path:
    return synthetic_root()


@pytest.fixture(scope="session")
def ckpts(tmp_path_factory) -> Path:
    return tiny_checkpoints(tmp_path_factory.getbasetemp())


def _app(tmp_path: Path, **kw) -> ViewerApp:
    kw.setdefault("port", free_port())
    kw.setdefault("bookmarks", tmp_path / "bookmarks.json")
    kw.setdefault("sessions_dir", tmp_path / "sessions")
    return ViewerApp(AppConfig(**kw))



def _drawn(app: ViewerApp, timeout_s: float = 90.0) -> FrameKey:
    key = app.opened.state.key()
    assert app.wait_drawn(key, timeout_s), f"frame {key} was not drawn; errors: {app.errors}"
    return key


@pytest.fixture(scope="module")
def model_app(synth, ckpts, tmp_path_factory):
    """ef2 + refinement on the synthetic sequence, every frame precomputed."""
    tmp = tmp_path_factory.mktemp("model_app")
    app = _app(tmp, variant="ef2", checkpoints=ckpts, max_points=200_000, store_points=200_000)
    assert app.open(synth, SEQ_ID)
    _drawn(app)
    assert wait_until(lambda: all_computed(app), 180)
    yield app
    app.stop()


@pytest.mark.slow
def test_scene_holds_the_layers_of_the_current_frame(model_app):
    app = model_app
    app.set_frame(2)
    key = _drawn(app)
    bundle = app.opened.worker.get(key)
    sc = app.scene
    for name in ("pl_hat", "pl_tilde", "laser", "map"):
        assert sc.clouds[name].visible, name
        assert sc.clouds[name].points.dtype == np.float32      # precision="float32", not float16
    assert not sc.clouds["lidar"].visible                      # off by default
    assert sc.camera.visible and sc.lines["mask_lower"].visible and sc.lines["mask_upper"].visible
    assert sc.trajectory.visible and len(sc.trajectory.points) == 2   # poses 0..2 -> 2 segments
    m = bundle.model
    np.testing.assert_array_equal(sc.clouds["pl_hat"].points, m.hat.points_velo)
    np.testing.assert_array_equal(sc.clouds["laser"].points, bundle.scene.laser_velo)
    np.testing.assert_array_equal(sc.clouds["map"].points, bundle.scene.map_cloud.points_velo)
    # tilde PL_t is what F_refine made of hat PL_t: this checkpoint lifts every point by REFINE_DZ_M
    # (the tilde layer leaves out the points the highlight layers draw; rows say which are shown)
    pts, cloud, rows = sc.shown["pl_tilde"]
    assert cloud is m.tilde and len(rows) < len(m.tilde.points_velo)
    dz = sc.clouds["pl_tilde"].points - m.hat.points_velo[rows]
    np.testing.assert_allclose(dz[:, 2], REFINE_DZ_M, atol=1e-4)
    np.testing.assert_allclose(dz[:, :2], 0.0, atol=1e-5)
    # one node per layer: redrawing another frame updates the same handles
    handles = {n: id(h) for n, h in sc.clouds.items()}
    app.set_frame(3)
    _drawn(app)
    assert {n: id(h) for n, h in sc.clouds.items()} == handles
    assert not np.array_equal(sc.clouds["pl_hat"].points, m.hat.points_velo)


@pytest.mark.slow
def test_live_labels_counts_and_point_cap(model_app):
    app = model_app
    st = app.opened.state
    # at the pipeline's thresholds, on hat PL_t (refinement off) with every point shown, the
    # viewer's live labels are exactly the pipeline's
    app.update_state(lambda s: assign(s, refine=False))
    key = _drawn(app)
    assert not key.refine
    m = app.opened.worker.get(key).model
    assert m.hat.band_score is not None            # live thresholds available for this frame
    lt = app.scene.clouds["long_tail"]
    mis = app.scene.clouds["misaligned"]
    n_lt = len(lt.points) if lt.visible else 0
    n_mis = len(mis.points) if mis.visible else 0
    assert (n_lt, n_mis) == (m.metrics["num_long_tail"], m.metrics["num_misaligned"])
    assert n_lt + n_mis > 0
    # hat PL_t, long-tail and misaligned layers partition the shown cloud: every point drawn once
    n_hat = len(app.scene.shown["pl_hat"][0])
    assert n_hat + n_lt + n_mis == len(m.hat.points_velo)
    shown_rows = np.concatenate([app.scene.shown[k][2] for k in ("pl_hat", "long_tail", "misaligned")
                                 if k in app.scene.shown])
    assert len(np.unique(shown_rows)) == len(m.hat.points_velo)
    assert f"long-tail: **{n_lt}**" in app.diagnostics_gui.counts.content
    app.set_thresholds(Thresholds(error_abs_m=50.0, error_rel=0.0, band_rel_residual=st.thresholds.band_rel_residual))
    _drawn(app)
    assert not app.scene.clouds["long_tail"].visible and not app.scene.clouds["misaligned"].visible
    app.set_thresholds(Thresholds(error_abs_m=0.05, error_rel=0.0, band_rel_residual=st.thresholds.band_rel_residual))
    _drawn(app)
    grown = len(app.scene.clouds["long_tail"].points) + len(app.scene.clouds["misaligned"].points)
    assert grown >= n_lt + n_mis and grown > 0     # a lower threshold labels at least as many
    # the point cap applies to what is sent, live
    app.update_state(lambda s: assign(s, max_points=1000))
    _drawn(app)
    sent = sum(len(app.scene.shown[k][0]) for k in ("pl_hat", "long_tail", "misaligned") if k in app.scene.shown)
    assert sent == 1000 and len(app.scene.clouds["map"].points) == 1000
    app.update_state(lambda s: assign(s, max_points=200_000, refine=True))
    app.set_thresholds(Thresholds())
    _drawn(app)


@pytest.mark.slow
def test_ab_mode_draws_the_second_variant(model_app):
    app = model_app
    app.update_state(lambda s: assign(s, ab_mode=True, variant_b="none"))
    op = app.opened
    key_b = op.state.key(variant="none")
    assert wait_until(lambda: op.worker.ready(key_b), 120)
    _drawn(app)
    assert app.wait_drawn(op.state.key(), 30)
    assert wait_until(lambda: app.scene.clouds["pl_b"].visible and "B: none" in app.metrics_gui.table.content, 20)
    b = op.worker.get(key_b)
    assert b.model.variant == "none"
    np.testing.assert_array_equal(app.scene.clouds["pl_b"].points, b.model.tilde.points_velo
                                  if b.model.tilde is not None else b.model.hat.points_velo)
    assert not np.array_equal(app.scene.clouds["pl_b"].points, app.scene.clouds["pl_hat"].points)
    assert "B: none" in app.metrics_gui.table.content and "A: ef2" in app.metrics_gui.table.content
    app.update_state(lambda s: assign(s, ab_mode=False))
    _drawn(app)
    assert not app.scene.clouds["pl_b"].visible


@pytest.mark.slow
def test_pick_reads_pixel_depth_error_label_and_marks_the_panel(model_app):
    app = model_app
    key = _drawn(app)
    cloud = app.opened.worker.get(key).model.tilde     # drawn across the tilde + highlight layers
    pts = cloud.points_velo
    i = int(np.argmax(pts[:, 2]))                      # the highest point: nothing in front of it
    target = pts[i].astype(np.float64)
    origin = target + np.array([-6.0, 1.0, 4.0])
    before = bytes(app.images_gui.img._data)
    res = app.pick(tuple(origin), tuple(target - origin))
    assert res is not None and res.layer == "pl_tilde" and res.frame == key.index
    np.testing.assert_allclose(res.point_velo, target, atol=1e-5)
    assert res.pixel_uv == tuple(int(x) for x in cloud.uv[i])
    assert res.depth_m == pytest.approx(float(cloud.depth_m[i]))
    assert res.label in ("long-tail", "misaligned", "ok")
    assert f"({res.pixel_uv[0]}, {res.pixel_uv[1]})" in app.inspect_gui.result.content
    _drawn(app)
    assert app.scene.pick_marker.visible
    np.testing.assert_allclose(app.scene.pick_marker.position, target, atol=1e-5)
    assert bytes(app.images_gui.img._data) != before          # the pixel is marked in the 2D panel
    assert app.pick((0.0, 0.0, 100.0), (0.0, 0.0, 1.0)) is None   # a ray into the sky picks nothing


@pytest.mark.slow
def test_record_control_writes_a_session_with_the_bookmarks(model_app, monkeypatch):
    import json

    monkeypatch.setenv("RERUN_TELEMETRY_ENABLED", "false")
    app = model_app
    app.set_frame(1)
    _drawn(app)
    app.add_bookmark("look here")
    app.record_seen_frames()
    app._recording.join(120)
    assert not app._recording.is_alive() and "record" not in app.errors, app.errors
    sessions = [p for p in (app.config.sessions_dir).iterdir() if p.is_dir() and not p.is_symlink()]
    assert len(sessions) == 1
    run = json.loads((sessions[0] / "run.json").read_text())
    assert run["status"] == "complete" and run["num_frames"] == NUM_FRAMES
    assert {"frame": 1, "note": "look here"} in run["bookmarks"]
    assert (sessions[0] / "session.rrd").stat().st_size > 0
    assert "recorded" in app.bookmarks_gui.record_md.content


def test_points_stay_precise_far_from_the_origin(synth, tmp_path):
    """Ego-centred float32 clouds under a float64 pose: nothing is quantised 5 km out."""
    app = _app(tmp_path, variant=NO_MODEL)
    try:
        assert app.open(synth, SEQ_ID)
        key = _drawn(app)
        op = app.opened
        bundle = op.worker.get(key)
        far = np.tile(np.eye(4), (NUM_FRAMES, 1, 1))
        far[:, :3, 3] = [5123.456, -3210.987, 12.345]
        app.update_state(lambda s: assign(s, follow=False))
        # the render loop redraws with the sequence's own poses whenever the state changes: read
        # what this draw left while holding the draw lock, so that no redraw comes in between
        with app._draw_lock:
            with app.server.atomic():
                app.scene.draw(bundle, None, op.state, far)
            ego = np.array(app.scene.ego.position, dtype=np.float64)
            laser = np.array(app.scene.clouds["laser"].points)
        np.testing.assert_allclose(ego, far[key.index, :3, 3], rtol=0, atol=1e-9)
        assert laser.dtype == np.float32
        np.testing.assert_array_equal(laser, bundle.scene.laser_velo)          # exact, not rounded
        assert np.abs(laser).max() < 1000.0        # ego-centred: the 5 km offset is in the pose only
    finally:
        app.stop()


def test_missing_sequence_says_where_it_looked_and_exits_nonzero(tmp_path, capsys, monkeypatch):
    from fm_viewer.cli import main

    (tmp_path / "sequences" / "07").mkdir(parents=True)
    assert main(["--sequence", "05", "--data-root", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "05" in err and str(tmp_path) in err and "KITTI_ROOT" in err and "looked" in err
    monkeypatch.delenv("KITTI_ROOT", raising=False)
    assert main(["--sequence", "05"]) == 2
    assert "KITTI_ROOT" in capsys.readouterr().err
    assert main(["--sequence", "05", "--data-root", str(tmp_path / "nowhere")]) == 2
    assert "data root not found" in capsys.readouterr().err


def test_busy_port_moves_to_the_next_free_one_and_the_url_is_real(tmp_path):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]
    app = _app(tmp_path, port=port, variant=NO_MODEL)
    try:
        assert app.port != port and app.url == f"http://127.0.0.1:{app.port}"
        with urllib.request.urlopen(app.url, timeout=10) as r:
            assert r.status == 200
    finally:
        app.stop()
        busy.close()


def test_failures_are_shown_and_the_server_keeps_serving(synth, ckpts, tmp_path):
    seq_copy = tmp_path / "data"
    shutil.copytree(synth, seq_copy)
    broken_png = seq_copy / "sequences" / SEQ_ID / "image_2" / "000002.png"
    broken_png.write_bytes(b"not a png")
    bad_ckpts = tmp_path / "ckpts"
    bad_ckpts.mkdir()
    (bad_ckpts / "depth_ef2.pt").write_bytes(b"garbage")
    shutil.copy(ckpts / "depth_none.pt", bad_ckpts / "depth_none.pt")
    app = _app(tmp_path, variant="ef2", checkpoints=bad_ckpts, fps=30.0)
    try:
        # a sequence that does not load: the page says so, the server serves
        assert not app.open(tmp_path / "nowhere", "05")
        assert "failed to load" in app.errors["sequence"]
        with urllib.request.urlopen(app.url, timeout=10) as r:
            assert r.status == 200
        # a checkpoint that does not load: named in the page; the no-model layers still drawn
        assert app.open(seq_copy, SEQ_ID) and "sequence" not in app.errors
        _drawn(app)
        assert "depth_ef2.pt" in app.errors["model"]
        assert app.scene.clouds["laser"].visible and not app.scene.clouds["pl_hat"].visible
        assert app.status_gui.errors_md.visible and "depth_ef2.pt" in app.status_gui.errors_md.content
        # a frame that fails mid-playback: shown, and playback goes on past it
        app.set_variant("none")
        app.update_state(lambda s: assign(s.playback, loop=False))
        app.toggle_play(True)
        assert wait_until(lambda: app.opened.state.playback.frame == NUM_FRAMES - 1, 120), app.errors
        assert wait_until(lambda: not app.opened.state.playback.playing, 10)
        seen = app.errors.get("frame", "")
        op = app.opened
        failure = op.worker.get(op.state.key(2))
        assert failure is not None and "000002.png" in failure.message
        assert "frame" not in app.errors or "000002" in seen   # cleared once a good frame is drawn
        assert "(2)" in app.errors["failed frames"] and "000002.png" in app.errors["failed frames"]  # stays
        assert "000002.png" in app.status_gui.errors_md.content
        with urllib.request.urlopen(app.url, timeout=10) as r:
            assert r.status == 200
    finally:
        app.stop()


def test_no_weights_falls_back_to_laser_only_with_a_note(tmp_path):
    empty = tmp_path / "no-weights"
    empty.mkdir()
    app = _app(tmp_path, checkpoints=empty)
    try:
        assert app.default_variant == "laser-only" and app.variants == ["laser-only"]
        assert "laser-only" in app.notices["model"] and str(empty) in app.notices["model"]
    finally:
        app.stop()


def test_bookmarks_are_saved_and_listed_again(synth, tmp_path):
    app = _app(tmp_path, variant=NO_MODEL)
    try:
        assert app.open(synth, SEQ_ID)
        app.set_frame(3)
        app.add_bookmark("car smeared into the wall")
        assert app.bookmarks_gui.choice.options == ("3: car smeared into the wall",)
    finally:
        app.stop()
    app = _app(tmp_path, variant=NO_MODEL)
    try:
        assert app.open(synth, SEQ_ID)
        assert app.bookmarks_gui.choice.options == ("3: car smeared into the wall",)
        app.bookmarks_gui.choice.value = "3: car smeared into the wall"
        app.go_to_frame(app.bookmarks_gui.selected_frame())
        assert app.opened.state.playback.frame == 3
    finally:
        app.stop()


def test_keep_laser_depth_flag_reaches_every_variants_pipeline(ckpts):
    from fm_viewer.config import pipeline_factory

    for keep in (True, False):
        make = pipeline_factory(AppConfig(checkpoints=ckpts, keep_laser_depth=keep))
        assert make("ef2", True).config.keep_laser_depth is keep
        assert make("ef2", False).config.keep_laser_depth is keep    # the refine toggle keeps it
