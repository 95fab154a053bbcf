"""fm-viewer state logic, without a server or a browser: playback, look-ahead, labels, bookmarks,
picking, metrics history, the frame cache and worker, colours and 2D panels."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from fm_viewer import panels as P
from fm_viewer.frames import Cloud, boundary_segments, shuffled_order
from fm_viewer.scene import cloud_colors, colors_for, live_labels
from fm_viewer.state import (
    BookmarkStore,
    FrameKey,
    MetricsHistory,
    Playback,
    Thresholds,
    ViewerState,
    frames_ahead,
    label_points,
    pick_on_ray,
)
from fm_viewer.worker import Failure, LRUCache, Precomputer

# --------------------------------------------------------------------------- playback


def test_seek_clamps_and_step_wraps_only_when_looping():
    pb = Playback(num_frames=5, loop=True)
    assert pb.seek(9) == 4 and pb.seek(-3) == 0
    assert pb.step(-1) == 4          # wraps backwards
    assert pb.step(+2) == 1          # wraps forwards
    pb.loop = False
    pb.seek(4)
    assert pb.step(+3) == 4          # clamps at the end
    assert pb.step(-10) == 0
    with pytest.raises(ValueError):
        Playback(num_frames=0)


def test_next_frame_at_the_end_depends_on_loop():
    pb = Playback(num_frames=3, frame=2, loop=True)
    assert pb.next_frame() == 0
    pb.loop = False
    assert pb.next_frame() is None


def test_tick_advances_on_schedule_only_onto_ready_frames():
    pb = Playback(num_frames=10, base_fps=10.0)
    ready = {1, 2, 3}
    pb.play(now_s=0.0)                                   # first advance due at 0.1 s
    assert pb.tick(0.05, ready.__contains__) is None     # not due yet
    assert pb.tick(0.10, ready.__contains__) == 1
    assert pb.tick(0.15, ready.__contains__) is None
    assert pb.tick(0.20, ready.__contains__) == 2
    assert pb.tick(0.301, ready.__contains__) == 3
    # frame 4 is not computed: playback stalls instead of skipping it
    for t in (0.4, 0.5, 0.6, 0.7):
        assert pb.tick(t, ready.__contains__) is None
    assert pb.frame == 3 and pb.stalls == 4
    ready.add(4)
    ready.add(5)
    assert pb.tick(0.71, ready.__contains__) == 4
    # after a stall the cadence restarts from now: no burst through frames to catch up
    assert pb.tick(0.72, ready.__contains__) is None
    assert pb.tick(0.811, ready.__contains__) == 5


def test_playback_rate_follows_speed():
    pb = Playback(num_frames=1000, base_fps=10.0, speed=2.0)
    pb.play(0.0)
    t, shown = 0.0, 0
    while t < 5.0:
        t += 0.001
        shown += pb.tick(t, lambda i: True) is not None
    assert shown == pytest.approx(100, abs=1)            # 20 fps for 5 s
    assert pb.achieved_fps() == pytest.approx(20.0, rel=0.02)


def test_playback_stops_at_the_end_without_loop_and_restarts_from_zero():
    pb = Playback(num_frames=3, frame=1, loop=False)
    pb.play(0.0)
    assert pb.tick(0.1, lambda i: True) == 2
    assert pb.tick(0.2, lambda i: True) is None and not pb.playing
    pb.play(1.0)
    assert pb.frame == 0 and pb.playing


def test_frames_ahead_and_wanted_keys_order():
    pb = Playback(num_frames=6, frame=4, loop=True)
    assert frames_ahead(pb, 3) == [4, 5, 0, 1]
    pb.loop = False
    assert frames_ahead(pb, 3) == [4, 5]
    st = ViewerState(playback=Playback(num_frames=6, frame=2), variant="ef2", refine=True, lookahead=2)
    assert st.wanted_keys() == [FrameKey(2, "ef2", True), FrameKey(3, "ef2", True), FrameKey(4, "ef2", True)]
    st.ab_mode, st.variant_b = True, "none"
    assert st.wanted_keys()[:2] == [FrameKey(2, "ef2", True), FrameKey(2, "none", True)]
    st.ab_mode, st.prefetch_all = False, True
    st.playback.loop = False
    frames = [k.index for k in st.wanted_keys()]
    assert frames[:3] == [2, 3, 4] and sorted(frames) == list(range(6))   # every frame, once


# --------------------------------------------------------------------------- labels


def _depth_with_edge(h: int = 40, w: int = 60) -> np.ndarray:
    d = np.full((h, w), 30.0, np.float32)
    d[10:30, 20:40] = 8.0                       # a box in front of a wall: two occlusion edges
    d[:, 50:] = np.linspace(10, 14, h)[:, None]  # a slanted plane (no edge inside it)
    return d


@pytest.mark.parametrize("thr", [0.01, 0.04, 0.1])
@pytest.mark.parametrize("dilate", [0, 1, 2])
@pytest.mark.parametrize("windows", [(5,), (5, 9)])
def test_band_score_threshold_equals_fusionmapping_band(thr, dilate, windows):
    from fusionmapping.evaluation.diagnostics import DiagnosticsConfig, band_score, discontinuity_band

    depth = _depth_with_edge()
    cfg = DiagnosticsConfig(windows_px=windows, band_rel_residual=thr, band_dilate_px=dilate,
                            reference_width_px=depth.shape[1])
    ref = discontinuity_band(depth, cfg)
    mine = band_score(depth, cfg) > thr
    assert ref.any() and not ref.all()
    np.testing.assert_array_equal(mine, ref)


def test_live_labels_match_fusionmapping_at_its_thresholds():
    from fusionmapping.evaluation.diagnostics import DiagnosticsConfig, band_score, discontinuity_band
    from fusionmapping.evaluation.diagnostics import label_points as fm_label_points
    from fusionmapping.result import PointErrors

    rng = np.random.default_rng(0)
    depth = _depth_with_edge()
    cfg = DiagnosticsConfig(windows_px=(5, 7), reference_width_px=60)
    n = 500
    uv = np.stack([rng.integers(0, 60, n), rng.integers(0, 40, n)], axis=1)
    pts = rng.normal(0, 10, (n, 3)).astype(np.float32)
    err = rng.uniform(0, 2, n).astype(np.float32)
    err[:5] = np.nan
    errors = PointErrors(error_m=err, bev_m=err, height_m=err)
    ref_lt, ref_mis = fm_label_points(errors, pts, uv, discontinuity_band(depth, cfg), cfg)
    score = band_score(depth, cfg)[uv[:, 1], uv[:, 0]]
    lt, mis = label_points(err, np.linalg.norm(pts, axis=1), score, Thresholds.from_config(cfg))
    assert ref_lt.sum() > 10 and ref_mis.sum() > 10
    np.testing.assert_array_equal(lt, ref_lt)
    np.testing.assert_array_equal(mis, ref_mis)
    # the same through the memoised per-cloud path the scene uses
    cloud = Cloud(points_velo=pts, total=n, uv=uv.astype(np.int32), error_m=err, band_score=score)
    lt2, mis2 = live_labels(cloud, n, Thresholds.from_config(cfg))
    np.testing.assert_array_equal(lt2, ref_lt)
    # a stricter error threshold can only remove labels
    lt3, mis3 = label_points(err, np.linalg.norm(pts, axis=1), score, Thresholds(error_abs_m=1.5))
    assert lt3.sum() < lt.sum() and not (lt3 & ~lt).any() and not (mis3 & ~mis).any()


# --------------------------------------------------------------------------- bookmarks


def test_bookmarks_round_trip_through_the_file(tmp_path):
    path = tmp_path / "b" / "bookmarks.json"
    store = BookmarkStore(path, sequence="05", num_frames=100)
    store.add(40, " long tail on the van ")
    store.add(12, "misaligned wall")
    store.add(40, "replaced note")
    assert [b.frame for b in store.items] == [12, 40] and store.get(40).note == "replaced note"
    on_disk = json.loads(path.read_text())
    assert on_disk["sequence"] == "05" and [b["frame"] for b in on_disk["bookmarks"]] == [12, 40]
    again = BookmarkStore(path, sequence="05", num_frames=100)
    assert again.load() == 2 and again.get(12).note == "misaligned wall"
    assert again.neighbour(12, +1) == 40 and again.neighbour(12, -1) is None
    assert again.remove(12) and not again.remove(12)
    assert len(json.loads(path.read_text())["bookmarks"]) == 1
    with pytest.raises(ValueError):
        store.add(100, "outside the sequence")
    assert not list(path.parent.glob(".*.tmp"))          # atomic writes leave no temporaries


def test_bookmarks_refuse_other_files_naming_them(tmp_path):
    path = tmp_path / "bookmarks.json"
    BookmarkStore(path, sequence="05", num_frames=10).add(3, "x")
    with pytest.raises(ValueError, match="sequence '05', not '07'"):
        BookmarkStore(path, sequence="07", num_frames=10).load()
    path.write_text("{not json")
    with pytest.raises(ValueError, match=str(path)):
        BookmarkStore(path, sequence="05", num_frames=10).load()
    path.write_text(json.dumps({"something": "else"}))
    with pytest.raises(ValueError, match="not an fm-viewer bookmarks file"):
        BookmarkStore(path, sequence="05", num_frames=10).load()


# --------------------------------------------------------------------------- picking


def test_pick_on_ray_selects_the_point_on_the_ray_nearest_the_camera():
    pts = np.array([[10.0, 0.0, 0.0],     # on the ray, far
                    [5.0, 0.01, 0.0],     # on the ray (0.1 mrad), near: wins
                    [5.0, 2.0, 0.0],      # off the ray
                    [-3.0, 0.0, 0.0]])    # behind the camera
    assert pick_on_ray(np.zeros(3), np.array([2.0, 0, 0]), pts) == 1
    assert pick_on_ray(np.zeros(3), np.array([1.0, 0.4, 0]), pts) == 2
    assert pick_on_ray(np.zeros(3), np.array([-1.0, 0, 0]), pts) == 3
    assert pick_on_ray(np.zeros(3), np.array([0.0, 0, 1.0]), pts) is None
    assert pick_on_ray(np.zeros(3), np.array([1.0, 0, 0]), np.zeros((0, 3))) is None


def test_pick_prefers_the_exact_hit_among_near_equal_depths():
    pts = np.array([[20.0, 0.0, 0.0], [19.99, 0.25, 0.0]])     # 12 mrad off, 1 cm nearer
    assert pick_on_ray(np.zeros(3), np.array([1.0, 0, 0]), pts) == 0


# --------------------------------------------------------------------------- metrics history


def test_metrics_history_series_and_alignment():
    h = MetricsHistory()
    h.record(FrameKey(3, "ef2", True), {"abs_rel": 0.2, "rmse": 4.0})
    h.record(FrameKey(1, "ef2", True), {"abs_rel": 0.1, "rmse": None})
    h.record(FrameKey(2, "none", True), {"abs_rel": 0.3})
    x, y = h.series("ef2", True, "rmse")
    np.testing.assert_array_equal(x, [1, 3])
    assert np.isnan(y[0]) and y[1] == 4.0
    x, a, b = h.aligned("abs_rel", [("ef2", True), ("none", True)])
    np.testing.assert_array_equal(x, [1, 2, 3])
    np.testing.assert_array_equal(a[[0, 2]], [0.1, 0.2])
    assert np.isnan(a[1]) and b[1] == 0.3 and np.isnan(b[[0, 2]]).all()


# --------------------------------------------------------------------------- cache and worker


class _Sized:
    def __init__(self, n: int):
        self.nbytes = n


def test_lru_cache_evicts_least_recent_but_not_protected():
    c = LRUCache(max_bytes=300)
    for k in "abc":
        c.put(k, _Sized(100))
    c.get("a")                                   # a is now the most recent
    assert c.put("d", _Sized(100)) == ["b"]
    assert c.put("e", _Sized(100), protect=["c"]) == ["a"]   # c is protected, a is next
    assert set(c.keys()) == {"c", "d", "e"} and c.nbytes == 300


def test_precomputer_computes_wanted_keys_in_order_and_caches_failures():
    order: list[int] = []
    done = threading.Event()

    def compute(k: int) -> _Sized:
        order.append(k)
        if k == 3:
            raise RuntimeError("frame 3 is broken")
        if len(order) == 4:
            done.set()
        return _Sized(10)

    pre = Precomputer(compute, LRUCache(max_bytes=10_000), num_workers=1)
    try:
        pre.want([2, 0, 3, 1])
        assert pre.wait_for(1, 10) is not None and done.wait(10)
        assert order == [2, 0, 3, 1]
        failure = pre.get(3)
        assert isinstance(failure, Failure) and "frame 3 is broken" in failure.message
        pre.want([3])
        time.sleep(0.2)
        assert order.count(3) == 1                # a failure is not retried in a loop
        pre.retry()
        assert pre.wait_for(3, 10) is not None and order.count(3) == 2
    finally:
        pre.stop()


def test_precomputer_does_not_chase_its_tail_when_the_budget_is_small():
    calls: list[int] = []

    def compute(k: int) -> _Sized:
        calls.append(k)
        return _Sized(100)

    pre = Precomputer(compute, LRUCache(max_bytes=350), num_workers=1)
    try:
        pre.want(list(range(10)))                 # wants 10 x 100 B, only 3 fit
        time.sleep(1.0)
        assert len(calls) <= 4 and len(set(calls)) == len(calls)   # no recomputation churn
        assert all(k in pre.cache for k in (0, 1))                 # the most urgent stay cached
    finally:
        pre.stop()


# --------------------------------------------------------------------------- frames, colours, panels


def test_shuffled_order_prefixes_are_uniform_subsamples():
    o = shuffled_order(1000, 400, seed=0)
    assert len(o) == 400 and len(set(o.tolist())) == 400 and o.max() < 1000
    np.testing.assert_array_equal(shuffled_order(1000, 100, seed=0), o[:100])
    assert abs(np.mean(o[:200]) - 500) < 60          # a prefix is spread over the whole range
    assert len(shuffled_order(10, 400)) == 10 and len(shuffled_order(0, 5)) == 0


def test_boundary_segments_join_only_points_of_one_segment():
    pts = np.arange(15, dtype=np.float32).reshape(5, 3)
    segs = boundary_segments(pts, np.array([0, 0, 1, 1, -1]))
    np.testing.assert_array_equal(segs, np.stack([pts[[0, 2]], pts[[1, 3]]], axis=1))


def test_cloud_colours_per_mode():
    pts = np.array([[1.0, 0, -2.5], [30.0, 0, 0.0], [60.0, 0, 2.5]], np.float32)
    fixed = cloud_colors(pts, "fixed", (1, 2, 3))
    assert fixed.shape == (3,) and tuple(fixed) == (1, 2, 3)
    h = cloud_colors(pts, "height", (0, 0, 0))
    r = cloud_colors(pts, "range", (0, 0, 0))
    assert h.shape == (3, 3) and h.dtype == np.uint8 and not np.array_equal(h[0], h[2])
    np.testing.assert_array_equal(h[0], P.colormap(np.array([-2.5]), -2.5, 2.5)[0])
    assert not np.array_equal(r[0], r[2])
    e = cloud_colors(pts, "error", (0, 0, 0), error_m=np.array([0.0, np.nan, 5.0]), max_error_m=2.0)
    assert e[0, 1] > 200 and e[0, 0] < 60          # small error: green
    assert e[2, 0] > 200 and e[2, 1] < 60          # large error: red
    assert tuple(e[1]) == (128, 128, 128)          # no error known: grey
    with pytest.raises(ValueError):
        cloud_colors(pts, "rainbow", (0, 0, 0))
    cloud = Cloud(points_velo=pts, total=3, error_m=np.array([0.0, 1.0, 5.0], np.float32))
    full = cloud_colors(pts, "error", (0, 0, 0), error_m=cloud.error_m, max_error_m=2.0)
    np.testing.assert_array_equal(colors_for(cloud, "error", (0, 0, 0), 2, 2.0), full[:2])
    assert tuple(colors_for(cloud, "fixed", (9, 8, 7), 2, 2.0)) == (9, 8, 7)   # not memoised as "error"


def test_error_panel_statistics_against_known_errors():
    img = np.full((20, 40, 3), 100, np.uint8)
    pred = np.full((20, 40), 10.0, np.float32)
    uv = np.array([[5, 5], [10, 10], [30, 15]], np.int32)
    z = np.array([10.0, 11.0, 12.0], np.float32)           # errors 0, 1, 2 m
    panel, stats = P.error_panel(img, pred, uv, z, panel_width=40, max_error_m=2.0)
    assert stats["num_pixels"] == 3 and stats["mae_m"] == pytest.approx(1.0)
    assert stats["median_m"] == pytest.approx(1.0)
    assert panel[5, 5, 1] > 200 and panel[15, 30, 0] > 200        # green where exact, red where 2 m off
    assert panel[0, 0, 0] == panel[0, 0, 1] < 100                  # elsewhere: dimmed grey image


def test_mask_overlay_tints_masked_pixels_and_leaves_the_input_alone():
    img = np.zeros((30, 60, 3), np.uint8)
    mask = np.zeros((30, 60), np.float32)
    mask[10:20, 10:50] = 7.0
    lower = np.array([[10.0, 20.0], [50.0, 20.0]])
    upper = np.array([[10.0, 10.0], [50.0, 10.0]])
    out = P.mask_overlay(img, mask, lower, upper, np.array([0, 0]), panel_width=60)
    assert img.max() == 0
    assert out[15, 30, 1] > 80 and out[25, 30].max() == 0            # tinted inside, untouched outside
    assert tuple(out[20, 30]) != (0, 0, 0) and out[20, 30, 2] > 100  # lower boundary drawn (blue)
    assert P.mask_overlay(img, None, None, None, None, 30).shape == (15, 30, 3)


def test_assign_sets_dataclass_fields_and_refuses_an_unknown_name():
    from fm_viewer.state import Playback, assign

    pb = Playback(num_frames=5)
    assign(pb, speed=2.0, loop=False)
    assert pb.speed == 2.0 and pb.loop is False
    with pytest.raises(TypeError, match="speeed"):
        assign(pb, speeed=3.0)
    assert not hasattr(pb, "speeed")
