"""The bag reader (fusionmapping.data.bag) on bags the tests write themselves (fusionmapping.data.bag_write).

Synthetic sequences (small, a few frames) written as ROS 1 bags, ROS 2 bags (sqlite3 and MCAP
storage) and lone MCAP files read back to the same frames; a synthetic indoor sequence with its
native planar scan as a LaserScan and no 3D LiDAR gives L_t and the 3D-Mask of the native path;
bad bags (several candidate topics, no camera_info, a frame without a scan, truncated) are one
line naming the bag and the topic.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from fusionmapping import cli
from fusionmapping.data import open_sequence, readable_frames
from fusionmapping.data.bag import match_nearest
from fusionmapping.data.bag_index import BagOptions
from fusionmapping.data.bag_write import FORMATS, sequence_content, write_bag
from fusionmapping.data.laser import laser_config_for
from fusionmapping.data.mask import build_mask
from fusionmapping.errors import DataError

SUFFIX = {"ros1": ".bag", "ros2-sqlite3": "", "ros2-mcap": "", "mcap": ".mcap"}


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))


def _synth(synth_sequence, scene: str, frames: int):
    root, sid = synth_sequence(scene, frames)
    return open_sequence(root, sid)


def _ground(seq) -> float:
    return -float(seq.synth_meta["lidar_height_m"])


def _run(args: list[str], capsys) -> tuple[int, str, str]:
    rc = cli.main(args)
    out, err = capsys.readouterr()
    return rc, out, err


# ---- formats --------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_reads_back_the_frames(fmt, synth_sequence, tmp_path):
    seq = _synth(synth_sequence, "urban", 3)
    path = write_bag(tmp_path / f"run{SUFFIX[fmt]}", sequence_content(seq, range(3), ground_z_m=_ground(seq)), fmt)
    bag = open_sequence(path)
    assert bag.layout == "ros_bag" and len(bag) == 3 and bag.has_lidar and not bag.has_laser
    np.testing.assert_array_equal(bag.calib.K, seq.calib.K)
    assert bag.calib.image_size == seq.calib.image_size
    np.testing.assert_allclose(bag.calib.T_cam2_velo, seq.calib.T_cam2_velo, atol=1e-9)
    for i in range(3):
        f, g = bag[i], seq[i]
        np.testing.assert_array_equal(f.image, g.image)
        np.testing.assert_array_equal(f.points_velo, g.points_velo)
        assert f.timestamp_s == pytest.approx(0.1 * i, abs=1e-9)
    cfg = laser_config_for(bag)
    assert cfg.ground_z_velo_m == pytest.approx(_ground(seq), abs=1e-12) and cfg.ground_slope_velo == pytest.approx((0, 0))


def test_compressed_images_and_the_cached_index(synth_sequence, tmp_path, monkeypatch):
    seq = _synth(synth_sequence, "urban", 3)
    content = sequence_content(seq, range(3), ground_z_m=_ground(seq), compressed=True)
    path = write_bag(tmp_path / "c.mcap", content, "mcap")
    np.testing.assert_array_equal(open_sequence(path)[1].image, seq[1].image)   # PNG: lossless

    import fusionmapping.data.bag_index as bag_index

    def no_indexing(*a, **k):
        raise AssertionError("indexed again although the cache is valid")

    monkeypatch.setattr(bag_index, "build_index", no_indexing)
    assert len(open_sequence(path)) == 3                       # from the cache
    os.utime(path, ns=(1, 1))                                  # the bag changed: its index is rebuilt
    with pytest.raises(AssertionError, match="indexed again"):
        open_sequence(path)


# ---- the real 2D laser path, no 3D LiDAR -----------------------------------------------------


@pytest.fixture
def indoor_bag(synth_sequence, tmp_path):
    seq = _synth(synth_sequence, "indoor", 4)
    content = sequence_content(seq, range(4), lidar=False, scan=True, odom=True, ground_z_m=_ground(seq),
                               T_base_velo=np.eye(4))
    return seq, write_bag(tmp_path / "indoor", content, "ros2-sqlite3")


def test_laserscan_is_l_t_mounted_where_tf_says(indoor_bag):
    from fusionmapping.pipeline import Pipeline, PipelineConfig

    seq, path = indoor_bag
    bag = open_sequence(path)
    assert bag.has_laser and not bag.has_lidar
    f, g = bag[2], seq[2]
    assert f.points_velo.shape == (0, 4)
    scan = f.gt_laser
    assert scan.source == "scanner" and scan.num_hits == g.gt_laser.num_hits
    assert scan.plane_z_velo_m == pytest.approx(g.gt_laser.plane_z_velo_m, abs=1e-9)
    # LaserScan stores angle_min / angle_increment as float32: the last of 1440 beams drifts by ~4e-5 rad
    np.testing.assert_allclose(scan.angles_rad, g.gt_laser.angles_rad, atol=1e-4)
    np.testing.assert_allclose(scan.points_velo, g.gt_laser.points_velo, atol=2e-3)
    # the pipeline takes it as L_t under the default laser_source ("extracted"), so the 3D-Mask is
    # the one of the native path
    res = Pipeline.laser_only(PipelineConfig(compute_metrics=False)).process(bag, 2)
    assert res.laser is f.gt_laser or res.laser.source == "scanner"
    native = build_mask(g.gt_laser, seq.calib).depth_m
    assert (res.mask.depth_m > 0).sum() > 0.05 * native.size
    agree = ((res.mask.depth_m > 0) == (native > 0)).mean()
    assert agree > 0.995
    assert sum("no 3D LiDAR" in n for n in res.notes) == 1   # no Map_t, said in one note


def test_tf_odometry_gives_the_poses(indoor_bag):
    seq, path = indoor_bag
    bag = open_sequence(path)
    assert bag.poses_source == "tf odom -> base_link"
    np.testing.assert_allclose(bag.poses_world_velo, seq.poses_world_velo, atol=1e-9)


def test_tf_poses_come_before_kiss_icp(synth_sequence, tmp_path):
    from fusionmapping.pipeline import Pipeline

    seq = _synth(synth_sequence, "urban", 3)
    path = write_bag(tmp_path / "odom.bag", sequence_content(seq, range(3), odom=True, ground_z_m=_ground(seq)), "ros1")
    poses, source, note = Pipeline.laser_only().poses_world_velo(open_sequence(path))
    assert source == "tf odom -> base_link" and note is None
    np.testing.assert_allclose(poses, seq.poses_world_velo[:3], atol=1e-9)


def test_commands_without_a_lidar_say_so_in_one_line(indoor_bag, capsys):
    _, path = indoor_bag
    rc, out, err = _run(["info", "--bag", str(path), "--json"], capsys)
    assert rc == 0 and json.loads(out)["bag_topics"]["laser"] == "/scan" and json.loads(out)["has_lidar"] is False
    for args in (["odometry", "--bag", str(path)], ["eval", "--source", f"bag:{path}", "--no-progress"]):
        rc, out, err = _run(args, capsys)
        lines = [ln for ln in err.strip().splitlines() if ln.startswith("error")]
        assert rc == 2 and len(lines) == 1 and "no 3D LiDAR" in lines[0] and str(path) in lines[0], err
        assert "Traceback" not in err


# ---- synchronisation ------------------------------------------------------------------------


def test_match_nearest_tolerance():
    k, dt = match_nearest(np.array([0, 100, 200]), np.array([210, 95, -3]), 6)
    assert k.tolist() == [2, 1, -1] and dt.tolist() == [3, 5, 10]


def test_a_frame_without_a_scan_is_unreadable(synth_sequence, tmp_path, capsys):
    seq = _synth(synth_sequence, "indoor", 4)
    c = sequence_content(seq, range(4), lidar=False, scan=True, ground_z_m=_ground(seq), T_base_velo=np.eye(4))
    c.scans = [s for j, s in enumerate(c.scans) if j != 1]                        # frame 1: no scan at all
    c.scans[1] = (c.scans[1][0] + 80_000_000, *c.scans[1][1:])                     # frame 2: 80 ms late
    path = write_bag(tmp_path / "gaps.bag", c, "ros1")
    bag = open_sequence(path)
    ok, skipped = readable_frames(bag)
    assert ok == [0, 3] and [i for i, _ in skipped] == [1, 2]
    assert all("/scan" in why and str(path) in why for _, why in skipped)
    assert "0.080 s away" in skipped[1][1]
    with pytest.raises(DataError, match="frame 1 is unreadable"):
        bag[1]
    assert len(readable_frames(open_sequence(path, bag=BagOptions(sync_tolerance_s=0.09)))[0]) == 3


# ---- bad bags: one line naming the bag and the topic ------------------------------------------


def _error_line(args, capsys) -> str:
    rc, _, err = _run(args, capsys)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert rc == 2 and "Traceback" not in err and lines, err
    return lines[-1]


def test_several_candidate_topics(synth_sequence, tmp_path, capsys):
    seq = _synth(synth_sequence, "urban", 2)
    c = sequence_content(seq, range(2), ground_z_m=_ground(seq))
    c.extra = [("/camera2/image_raw", "image"), ("/ouster/points", "cloud"), ("/camera2/camera_info", "camera_info")]
    path = write_bag(tmp_path / "many.mcap", c, "mcap")
    line = _error_line(["info", "--bag", str(path)], capsys)
    assert str(path) in line and "/camera/image_raw" in line and "/camera2/image_raw" in line and "--image-topic" in line
    line = _error_line(["info", "--bag", str(path), "--image-topic", "/camera/image_raw"], capsys)
    assert "/ouster/points" in line and "/velodyne_points" in line and "--lidar-topic" in line
    rc, out, _ = _run(["info", "--bag", str(path), "--image-topic", "/camera/image_raw",
                       "--lidar-topic", "/velodyne_points", "--json"], capsys)
    topics = json.loads(out)["bag_topics"]
    assert rc == 0 and topics["lidar"] == "/velodyne_points" and topics["camera_info"] == "/camera/camera_info"
    line = _error_line(["info", "--bag", str(path), "--image-topic", "/nope"], capsys)
    assert "/nope" in line and "no such topic" in line


def test_missing_camera_info(synth_sequence, tmp_path, capsys):
    seq = _synth(synth_sequence, "urban", 2)
    c = sequence_content(seq, range(2), ground_z_m=_ground(seq))
    c.camera_info_topic = None
    path = write_bag(tmp_path / "noinfo.bag", c, "ros1")
    line = _error_line(["info", "--bag", str(path)], capsys)
    assert str(path) in line and "/camera/image_raw" in line and "intrinsics" in line and "--bag-calib" in line


def test_calibration_file_replaces_camera_info_and_tf(synth_sequence, tmp_path):
    seq = _synth(synth_sequence, "urban", 2)
    c = sequence_content(seq, range(2), ground_z_m=_ground(seq))
    c.camera_info_topic, c.tf_static = None, []
    path = write_bag(tmp_path / "bare.bag", c, "ros1")
    calib = tmp_path / "calib.yaml"
    T_base_cam = np.linalg.inv(seq.calib.T_cam2_velo)
    calib.write_text(json.dumps({"base_frame": "base_link",
                                 "camera": {"K": seq.calib.K.reshape(-1).tolist(), "image_size": list(seq.calib.image_size)},
                                 "T_base_camera": T_base_cam.reshape(-1).tolist(), "T_base_lidar": np.eye(4).reshape(-1).tolist(),
                                 "ground_z_base_m": _ground(seq)}))
    bag = open_sequence(path, bag=BagOptions(calib_file=calib))
    np.testing.assert_allclose(bag.calib.T_cam2_velo, seq.calib.T_cam2_velo, atol=1e-12)
    np.testing.assert_array_equal(bag[1].image, seq[1].image)
    assert laser_config_for(bag).ground_z_velo_m == pytest.approx(_ground(seq))


@pytest.mark.parametrize("fmt", ["ros1", "mcap", "ros2-sqlite3"])
def test_truncated_bag(fmt, synth_sequence, tmp_path, capsys):
    seq = _synth(synth_sequence, "urban", 3)
    path = write_bag(tmp_path / f"cut{SUFFIX[fmt]}", sequence_content(seq, range(3), ground_z_m=_ground(seq)), fmt)
    storage = next(path.glob("*.db3")) if path.is_dir() else path
    data = storage.read_bytes()
    storage.write_bytes(data[: len(data) // 2])
    line = _error_line(["info", "--bag", str(path)], capsys)
    assert str(path) in line and ("truncated" in line or "not a readable bag" in line)


def test_viewer_refuses_a_bad_bag_in_one_line(synth_sequence, tmp_path, capsys):
    from fm_viewer.cli import main as viewer_main

    seq = _synth(synth_sequence, "urban", 2)
    c = sequence_content(seq, range(2), ground_z_m=_ground(seq))
    c.extra = [("/camera2/image_raw", "image")]
    path = write_bag(tmp_path / "two_cameras.bag", c, "ros1")
    rc = viewer_main(["--bag", str(path), "--port", "0"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("error")]
    assert rc == 2 and len(lines) == 1 and str(path) in lines[0] and "/camera2/image_raw" in lines[0], err


def test_a_bag_sequence_pickles_for_dataloader_workers(synth_sequence, tmp_path):
    import pickle

    seq = _synth(synth_sequence, "urban", 2)
    path = write_bag(tmp_path / "p.mcap", sequence_content(seq, range(2), ground_z_m=_ground(seq)), "mcap")
    bag = open_sequence(path)
    again = pickle.loads(pickle.dumps(bag))
    np.testing.assert_array_equal(again[1].points_velo, bag[1].points_velo)


def test_not_a_bag(tmp_path, capsys):
    p = tmp_path / "notes.txt"
    p.write_text("hello")
    line = _error_line(["info", "--bag", str(p)], capsys)
    assert str(p) in line and "not a bag" in line


# ---- the source syntax and training -----------------------------------------------------------


def test_source_syntax_sets_frames(synth_sequence, tmp_path):
    from fusionmapping.data.selection import SequenceArgs, SequenceFramesArgs, resolve_sequence
    from fusionmapping.errors import ConfigError
    from fusionmapping.train.sources import open_spec_sequence, parse_source

    seq = _synth(synth_sequence, "urban", 3)
    path = write_bag(tmp_path / "s.bag", sequence_content(seq, range(3), ground_z_m=_ground(seq)), "ros1")
    args = SequenceFramesArgs(source=f"bag:{path}:1:3")
    assert args.frames == "1:3" and resolve_sequence(args) == (path, "s")
    with pytest.raises(ConfigError, match="whole sequence"):
        SequenceArgs(source=f"bag:{path}:1:3")
    assert len(open_spec_sequence(parse_source(f"bag:{path}:0:2"))) == 3


# ---- decoding -------------------------------------------------------------------------------


def test_laserscan_validity_as_ros_defines_it():
    from types import SimpleNamespace

    from fusionmapping.data.bag_msgs import decode_scan

    msg = SimpleNamespace(ranges=np.array([1.0, np.nan, np.inf, -np.inf, 0.01, 50.0, 2.0], np.float32),
                          angle_min=-0.3, angle_increment=0.1, range_min=0.05, range_max=30.0)
    s = decode_scan(msg)
    assert np.isfinite(s.ranges_m).tolist() == [True, False, False, False, False, False, True]
    np.testing.assert_allclose(s.angles_rad, -0.3 + 0.1 * np.arange(7))


def test_image_encodings_and_padded_rows():
    from types import SimpleNamespace

    from fusionmapping.data.bag_msgs import decode_image

    rgb = np.random.default_rng(0).integers(0, 255, (3, 4, 3), dtype=np.uint8)
    pad = lambda a, step: np.concatenate([np.r_[row.reshape(-1), np.zeros(step - row.size, np.uint8)] for row in a])  # noqa: E731
    bgr = SimpleNamespace(encoding="bgr8", height=3, width=4, step=16, is_bigendian=0, data=pad(rgb[..., ::-1], 16))
    np.testing.assert_array_equal(decode_image(bgr, "sensor_msgs/msg/Image"), rgb)
    mono = SimpleNamespace(encoding="mono8", height=3, width=4, step=4, is_bigendian=0, data=rgb[..., 0].reshape(-1))
    np.testing.assert_array_equal(decode_image(mono, "sensor_msgs/msg/Image"), np.repeat(rgb[..., :1], 3, axis=2))
    bad = SimpleNamespace(encoding="yuv422", height=3, width=4, step=8, is_bigendian=0, data=np.zeros(24, np.uint8))
    with pytest.raises(ValueError, match="yuv422"):
        decode_image(bad, "sensor_msgs/msg/Image")


# ---- a long recording: indexed once, read lazily ----------------------------------------------


@pytest.mark.slow
def test_a_thousand_frame_bag_is_indexed_once_and_read_lazily(tmp_path, monkeypatch):
    """The first open writes the index into the cache; a later open in another process reads it
    (the cache file is not rewritten) and reads the last frame. Its time and memory are measured by
    ``scripts/bag_open_check.py`` and the bench's ``bag_open_1000`` row, not here."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from bag_open_check import long_bag_content, open_in_fresh_process

    path = write_bag(tmp_path / "long.mcap", long_bag_content(1000), "mcap")
    cache = tmp_path / "cache"
    assert open_in_fresh_process(path, cache)[0] == 1000
    index = [p for p in (cache / "bags").rglob("*") if p.is_file()]
    assert len(index) == 1
    stamp = index[0].stat().st_mtime_ns
    assert open_in_fresh_process(path, cache)[0] == 1000
    assert [p for p in (cache / "bags").rglob("*") if p.is_file()] == index and index[0].stat().st_mtime_ns == stamp


def test_tf_interpolation_and_lookup_both_ways():
    from scipy.spatial.transform import Rotation

    from fusionmapping.data.bag_tf import TransformTree

    tree = TransformTree()
    for t, deg, x in ((0, 0.0, 0.0), (100, 90.0, 2.0)):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix()
        T[0, 3] = x
        tree.add("odom", "base_link", t, T, static=False)
    cam = np.eye(4)
    cam[2, 3] = 1.5
    tree.add("base_link", "camera", 0, cam, static=True)
    tree.finish()
    mid = tree.lookup("odom", "camera", 50)
    np.testing.assert_allclose(Rotation.from_matrix(mid[:3, :3]).as_euler("xyz", degrees=True)[2], 45.0, atol=1e-9)
    np.testing.assert_allclose(mid[:3, 3], [1.0, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(tree.lookup("camera", "odom", 50), np.linalg.inv(mid), atol=1e-12)
    assert tree.lookup("odom", "camera", 200) is None and tree.lookup("odom", "camera", 200, max_extrapolation_ns=100) is not None
    T, ok = tree.lookup_many("odom", "camera", np.array([0, 50, 100, 300]))
    assert ok.tolist() == [True, True, True, False]
    np.testing.assert_allclose(T[1], mid, atol=1e-12)
    assert tree.lookup("odom", "nowhere") is None


def test_record_takes_a_bag(indoor_bag, tmp_path, capsys):
    from fm_viewer.record import main as record_main

    _, path = indoor_bag
    rc = record_main(["--source", f"bag:{path}:1:3", "--sessions-dir", str(tmp_path / "sessions")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "(2 frames" in out + err and (tmp_path / "sessions" / "latest" / "session.rrd").is_file()
    assert "no 3D LiDAR" in err          # Map_t: one note line, the rest recorded


def test_calibration_file_without_tf_or_lidar(synth_sequence, tmp_path):
    seq = _synth(synth_sequence, "indoor", 2)
    c = sequence_content(seq, range(2), lidar=False, scan=True, ground_z_m=_ground(seq), T_base_velo=np.eye(4))
    c.tf_static = []
    path = write_bag(tmp_path / "notf.bag", c, "ros1")
    with pytest.raises(DataError, match="record /tf_static or give --bag-calib"):
        open_sequence(path)
    T_base_laser = np.eye(4)
    T_base_laser[2, 3] = seq[0].gt_laser.plane_z_velo_m
    calib = tmp_path / "calib.yaml"
    calib.write_text(f"T_base_camera: {np.linalg.inv(seq.calib.T_cam2_velo).reshape(-1).tolist()}\n"
                     f"T_base_laser: {T_base_laser.reshape(-1).tolist()}\nground_z_base_m: {_ground(seq)}\n")
    bag = open_sequence(path, bag=BagOptions(calib_file=calib))
    np.testing.assert_allclose(bag.calib.T_cam2_velo, seq.calib.T_cam2_velo, atol=1e-12)
    np.testing.assert_allclose(bag[1].gt_laser.points_velo, seq[1].gt_laser.points_velo, atol=2e-3)
    assert laser_config_for(bag).ground_z_velo_m == pytest.approx(_ground(seq))


def test_bench_rows_read_frames_from_bags(synth_sequence):
    from fusionmapping.evaluation import bench
    from fusionmapping.evaluation.bench_bag import bench_stages

    seq = _synth(synth_sequence, "urban", 3)
    for kw in bench_stages():
        bench.register_stage(**kw)
    ctx = bench.BenchContext(seq, 1, repeats=1)
    names = ["frame_read_folder", "frame_read_bag_ros1", "frame_read_bag_mcap", "frame_read_bag_mcap_png", "bag_open_1000"]
    rows = {r.name: r for r in bench.run_benchmarks(ctx, names, warmup=0)}
    assert set(rows) == set(names) and all(r.median_ms > 0 for r in rows.values())
    bag, k = ctx.memo("bag_mcap_False", lambda: None)
    np.testing.assert_array_equal(bag.load_frame(k).image, seq[1].image)   # the row reads the bench's frame
