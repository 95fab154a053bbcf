"""fm-viewer's What-if tab with a live viser server but no browser: a changed sensor setting
recomputes the frame under it and never serves a frame cached under another one; the A/B keeps
the previous setting beside the new; the setting saves as the sequence's sensor config file and
is found again on open. Real synthetic data and real (tiny, untrained) checkpoints."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from _session_data import SEQ_ID
from viewer_helpers import free_port, synthetic_root, tiny_checkpoints, wait_until

import fusionmapping as fm
from fm_viewer.app import AppConfig, ViewerApp, default_sensor_config_path
from fm_viewer.frames import FrameBundle
from fm_viewer.gui.whatif import COMMIT_AFTER_S, delta_markdown, sensor_from_values
from fm_viewer.state import FrameKey, Playback, ViewerState


def test_the_cache_key_and_the_wish_list_carry_the_setting():
    a, b = fm.SensorConfig(mask_above_m=0.8), fm.SensorConfig(mask_above_m=1.6)
    st = ViewerState(playback=Playback(num_frames=5), variant="ef2", sensor=a, lookahead=1)
    assert st.key() == FrameKey(0, "ef2", True, a) != FrameKey(0, "ef2", True, b)
    assert st.wanted_keys() == [FrameKey(0, "ef2", True, a), FrameKey(1, "ef2", True, a)]
    st.sensor_prev, st.sensor = a, b
    assert st.wanted_keys() == [FrameKey(0, "ef2", True, b), FrameKey(0, "ef2", True, a),
                                FrameKey(1, "ef2", True, b), FrameKey(1, "ef2", True, a)]
    st.compare_sensor = False
    assert st.wanted_keys() == [FrameKey(0, "ef2", True, b), FrameKey(1, "ef2", True, b)]
    assert not st.layer_visible("pl_prev")
    # slider positions round to stable keys
    assert sensor_from_values({"mask_above_m": 0.1 + 0.05 * 5, "stride": 3.0}) == fm.SensorConfig(
        mask_above_m=0.35, stride=3)


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    base = tmp_path_factory.getbasetemp()
    tmp = tmp_path_factory.mktemp("whatif_app")
    a = ViewerApp(AppConfig(port=free_port(), variant="ef2", checkpoints=tiny_checkpoints(base), lookahead=1,
                            prefetch_all_max=0, bookmarks=tmp / "bookmarks.json", sessions_dir=tmp / "sessions"))
    assert a.open(synthetic_root(), SEQ_ID)
    assert wait_until(lambda: a.opened.source.poses_ready, 120)
    assert a.wait_drawn(a.opened.state.key(), 120), a.errors
    yield a
    a.stop()


def _drawn_bundle(app, key) -> FrameBundle:
    assert app.wait_drawn(key, 120), (key, app.errors)
    bundle = app.opened.worker.cache.peek(key)
    assert isinstance(bundle, FrameBundle) and bundle.key == key
    return bundle


def test_a_changed_setting_never_serves_a_stale_frame(app):
    op = app.opened
    st = op.state
    own = op.source.sensor_default
    assert st.sensor == own and own.mask_above_m == 0.8 and own.stride == 4
    old_key = st.key()
    old = _drawn_bundle(app, old_key)
    assert not old.scene.map_pending

    higher = replace(own, mask_above_m=1.6, stride=8)
    app.set_sensor(higher)
    new_key = st.key()
    assert new_key == old_key._replace(sensor=higher)
    # until it is computed under the new setting nothing is served for the new key
    served = op.worker.get(new_key)
    assert served is None or served.key.sensor == higher
    new = _drawn_bundle(app, new_key)
    assert app.drawn_key == new_key
    # the new frame is the pipeline's under the new setting: mask reaching higher, sparser cloud
    direct = fm.Pipeline.laser_only(higher.apply(fm.PipelineConfig(), op.source.seq)).process(op.source.seq, 0)
    assert new.scene.mask_coverage == pytest.approx(direct.mask.coverage)
    assert new.scene.mask_coverage > old.scene.mask_coverage
    assert new.scene.mask_upper[..., 2].max() == pytest.approx(old.scene.mask_upper[..., 2].max() + 0.8, abs=1e-4)
    assert new.model.hat.total < old.model.hat.total / 3            # stride 8 against 4: a quarter
    # the A/B: the previous setting's frame kept and drawn beside the new
    assert st.sensor_prev == own and op.worker.cache.peek(old_key) is old
    assert wait_until(lambda: app.scene.clouds["pl_prev"].visible, 30)
    prev_cloud = old.model.tilde if old.model.tilde is not None else old.model.hat
    np.testing.assert_array_equal(app.scene.clouds["pl_prev"].points, prev_cloud.points_velo[: st.max_points])
    table = app.whatif_gui.table.content
    assert "| previous | new | Δ |" in table and "3D-Mask pixels" in table
    assert app.whatif_gui.prev_mask.visible and app.whatif_gui.new_depth.visible
    assert not app.whatif_gui.laser_note.visible        # a sliced scan: the laser height moves it

    # a third setting: the first (neither current nor previous) is dropped from the cache
    lower = replace(own, laser_height_m=0.6)
    app.set_sensor(lower)
    assert op.worker.cache.peek(old_key) is None
    assert st.sensor_prev == higher
    # a frame of a left setting that lands late is dropped too, never kept or drawn
    op.worker.cache.put(old_key, old)
    app._on_done(old_key, old)
    assert op.worker.cache.peek(old_key) is None
    low = _drawn_bundle(app, st.key())
    assert low.key.sensor == lower and app.drawn_key.sensor == lower
    assert np.nanmax(low.scene.laser_velo[:, 2]) == pytest.approx(
        np.nanmax(old.scene.laser_velo[:, 2]) - (own.laser_height_m - 0.6), abs=1e-4)   # the plane moved down
    # a setting passed on the way (never computed) does not become the previous one
    passing, final = replace(own, stride=5), replace(own, stride=6)
    app.set_sensor(passing)
    app.set_sensor(final)
    assert st.sensor == final and st.sensor_prev == lower
    # the metrics plot holds the current setting's frames only
    final_bundle = _drawn_bundle(app, st.key())
    assert wait_until(lambda: op.history.get(st.key()) is not None, 10)
    assert op.history.get(st.key()) == final_bundle.model.metrics != low.model.metrics


def test_sliders_commit_once_still_and_the_setting_saves_and_reopens(app):
    op = app.opened
    gui = app.whatif_gui
    before = op.state.sensor
    gui.sliders["mask_below_m"].value = 0.5
    gui.sliders["mask_below_m"].value = 0.45          # a drag: only where it stops is committed
    assert op.state.sensor == before                  # nothing yet: waiting for the sliders to be still
    assert wait_until(lambda: op.state.sensor != before, COMMIT_AFTER_S * 20)
    assert op.state.sensor == replace(before, mask_below_m=0.45) and op.state.sensor_prev == before
    path = app.save_sensor_config()
    assert path == default_sensor_config_path(app.config.sessions_dir, SEQ_ID) and path.is_file()
    assert fm.load_sensor_config(path) == op.state.sensor
    saved = op.state.sensor
    # reopening the sequence finds its file and starts from it
    assert app.open(synthetic_root(), SEQ_ID)
    assert app.opened.state.sensor == saved and app.opened.state.sensor_prev is None
    assert gui.sliders["mask_below_m"].value == pytest.approx(0.45)
    assert "loaded" in gui.file_md.content
    app.reset_sensor()
    assert app.opened.state.sensor == app.opened.source.sensor_default
    # a bad file is an error in the page, and the sequence opens with its own setting
    path.write_text('{"stride": 0}')
    assert app.open(synthetic_root(), SEQ_ID)
    assert "'stride'" in app.errors["sensor config"] and app.opened.state.sensor == app.opened.source.sensor_default


def test_delta_table_reads_both_bundles(app):
    op = app.opened
    key = op.state.key()
    b = _drawn_bundle(app, key)
    text = delta_markdown(b, b)
    assert "| 3D-Mask pixels (%) |" in text and "| previous | new | Δ |" in text
    assert f"| {b.model.hat.total} | {b.model.hat.total} | 0 |" in text
