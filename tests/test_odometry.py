"""LiDAR odometry with kiss-icp: accuracy against ground-truth poses (ray-cast street, synthetic
urban and indoor sequences), the pose cache (reuse, invalidation, corruption), the CLI, bad
input, and the real KITTI raw drive (the car stops after about frame 53)."""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path

import numpy as np
import pytest
from _sensor_scene import LIDAR_HEIGHT_M, MemorySequence, street, velo_pose
from kitti_fixtures import write_odometry

from fusionmapping import cli
from fusionmapping.data import open_sequence
from fusionmapping.errors import DataError
from fusionmapping.geometry import invert_T, make_T, rotation_about_z
from fusionmapping.odometry.cache import cache_key
from fusionmapping.odometry.kiss import OdometryConfig, load_or_run_odometry, odometry_config_for, run_odometry
from fusionmapping.odometry.metrics import ate_m, kitti_drift

KITTI_REAL = Path(os.environ.get("FM_KITTI_REAL") or Path(__file__).resolve().parents[1].parent / "shared" / "kitti-real")
RAW_DRIVE = "2011_09_26_drive_unknown_sync"


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))


# ---- metrics ------------------------------------------------------------------------------------

def _straight(n: int, step: float = 1.0, yaw_rate: float = 0.0) -> np.ndarray:
    poses, T = [np.eye(4)], np.eye(4)
    for _ in range(n - 1):
        T = T @ make_T(rotation_about_z(yaw_rate), np.array([step, 0.0, 0.0]))
        poses.append(T)
    return np.array(poses)


def test_drift_metrics_on_known_errors():
    gt = _straight(300, 0.2, 0.002)
    d0 = kitti_drift(gt, gt)
    assert d0.trans_err_pct == pytest.approx(0.0, abs=1e-9) and d0.rot_err_deg_per_m == pytest.approx(0.0, abs=1e-9)
    assert d0.lengths_m == (5.0, 10.0, 20.0, 30.0, 40.0, 50.0)
    short = gt.copy()
    short[:, :3, 3] *= 0.98                      # 2% scale drift
    d = kitti_drift(gt, short)
    # the devkit divides by L although a segment runs to the first frame *beyond* L (+ <1 step)
    assert d.trans_err_pct == pytest.approx(2.0, rel=0.05)
    yawing = _straight(300, 0.2, 0.002 + math.radians(0.01))   # 0.01 deg per 0.2 m = 0.05 deg/m extra
    assert kitti_drift(gt, yawing).rot_err_deg_per_m == pytest.approx(0.05, rel=0.05)
    assert ate_m(gt, gt) == 0.0
    off = gt.copy()
    off[:, 1, 3] += 0.3                        # a constant offset is removed by the alignment
    assert ate_m(gt, off) == pytest.approx(0.0, abs=1e-9)
    i = np.arange(len(gt))
    off[:, 1, 3] += 0.001 * i                  # lateral drift growing 1 mm per frame
    assert ate_m(gt, off) == pytest.approx(0.001 * np.sqrt(np.mean(i ** 2.0)), rel=1e-6)


# ---- kiss-icp on ray-cast scans ----------------------------------------------------------------

@pytest.fixture(scope="module")
def street_sequence():
    world = street(seed=1)
    poses = np.array([velo_pose(1.0 * k, 0.002 * k ** 2, 0.01 * k) for k in range(14)])
    scans = [world.lidar(P, noise_m=0.01, seed=k) for k, P in enumerate(poses)]
    return MemorySequence(scans, poses)


def test_kiss_icp_tracks_a_raycast_street(street_sequence):
    seq = street_sequence
    cfg = OdometryConfig(z_min_m=-LIDAR_HEIGHT_M + 0.25)     # flat synthetic ground removed
    result = load_or_run_odometry(seq, cfg)
    assert not result.cached and result.cache_path is None    # in-memory: nothing to key a cache on
    gt = seq.poses_world_velo
    np.testing.assert_allclose(result.poses_world_velo[0], np.eye(4), atol=1e-12)
    d = kitti_drift(gt, result.poses_world_velo)
    assert d.trans_err_pct < 1.5, d
    assert ate_m(gt, result.poses_world_velo) < 0.2
    # camera poses follow from the calibration
    T_velo_cam2 = invert_T(seq.calib.T_cam2_velo)
    np.testing.assert_allclose(result.poses_world_cam2, result.poses_world_velo @ T_velo_cam2, atol=1e-12)
    assert result.hz > 1.0 and result.frame_time_s.shape == (len(seq),)


def test_an_empty_scan_is_bridged_not_fatal(street_sequence, caplog):
    scans = [street_sequence.load_points(i)[::3] for i in range(8)]
    scans[5] = np.zeros((0, 4), np.float32)
    seq = MemorySequence(scans, street_sequence.poses_world_velo[:8])
    with caplog.at_level(logging.WARNING, logger="fusionmapping.odometry.kiss"):
        poses, _ = run_odometry(seq, OdometryConfig(z_min_m=-LIDAR_HEIGHT_M + 0.25))
    assert "scan 5" in caplog.text and np.isfinite(poses).all()
    x = poses[:, 0, 3]
    assert x[4] < x[5] < x[6] and ate_m(seq.poses_world_velo, poses) < 0.3


def test_too_short_sequence_is_refused(street_sequence):
    one = MemorySequence(street_sequence._scans[:1], None)
    with pytest.raises(DataError, match="at least 2"):
        load_or_run_odometry(one)


# ---- cache --------------------------------------------------------------------------------------

@pytest.fixture()
def disk_sequence(tmp_path, street_sequence):
    """The ray-cast scans written as a KITTI odometry sequence (fresh per test)."""
    root = tmp_path / "data"
    d = write_odometry(root, "07", n=6)
    for i in range(6):   # every 3rd point: the cache tests need scans, not accuracy
        street_sequence.load_points(i)[::3].astype(np.float32).tofile(d / "velodyne" / f"{i:06d}.bin")
    return root


def test_cache_is_reused_and_lives_outside_the_data_root(disk_sequence, tmp_path):
    seq = open_sequence(disk_sequence, "07")
    first = load_or_run_odometry(seq)
    assert not first.cached and first.cache_path.is_file()
    assert tmp_path / "cache" in first.cache_path.parents
    assert disk_sequence not in first.cache_path.parents
    again = load_or_run_odometry(open_sequence(disk_sequence, "07"))
    assert again.cached
    np.testing.assert_array_equal(again.poses_world_velo, first.poses_world_velo)
    np.testing.assert_array_equal(again.frame_time_s, first.frame_time_s)
    assert not load_or_run_odometry(seq, use_cache=False).cached


def test_cache_key_follows_files_and_config(disk_sequence):
    seq = open_sequence(disk_sequence, "07")
    k = cache_key(seq, OdometryConfig())
    assert k == cache_key(open_sequence(disk_sequence, "07"), OdometryConfig())
    assert k != cache_key(seq, OdometryConfig(max_range_m=50.0))
    scan = disk_sequence / "sequences" / "07" / "velodyne" / "000003.bin"
    st = scan.stat()
    os.utime(scan, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert cache_key(open_sequence(disk_sequence, "07"), OdometryConfig()) != k


@pytest.mark.parametrize("damage", ["truncate", "garbage", "wrong_key", "nan", "short"])
def test_corrupt_cache_is_detected_and_rebuilt(disk_sequence, damage, caplog):
    seq = open_sequence(disk_sequence, "07")
    good = load_or_run_odometry(seq)
    path = good.cache_path
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "garbage":
        path.write_bytes(b"not an npz at all")
    else:
        with np.load(path) as z:
            d = {k: z[k] for k in z.files}
        if damage == "wrong_key":
            d["key"] = np.array("0" * 64)
        elif damage == "nan":
            d["poses_world_velo"][3, 0, 3] = np.nan
        elif damage == "short":
            d["poses_world_velo"] = d["poses_world_velo"][:-1]
        with open(path, "wb") as f:
            np.savez(f, **d)
    with caplog.at_level(logging.WARNING, logger="fusionmapping.odometry.kiss"):
        again = load_or_run_odometry(open_sequence(disk_sequence, "07"))
    assert not again.cached
    assert "recomputing" in caplog.text and str(path) in caplog.text
    np.testing.assert_allclose(again.poses_world_velo, good.poses_world_velo, atol=1e-9)
    assert load_or_run_odometry(open_sequence(disk_sequence, "07")).cached   # rebuilt file is valid


# ---- synthetic sequences ----------------------------------------------------------------------

URBAN = ("urban", 24)
INDOOR = ("indoor", 100)
MAX_TRANS_ERR_PCT = {"urban": 1.5, "indoor": 1.5}
"""Translational drift allowed on the synthetic urban (24 frames) and indoor (100 frames: 10 m
of corridor, 5 m segments) runs."""


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["urban", "indoor"])
def test_synthetic_translational_error(scene, capsys, synth_sequence):
    root, sid = synth_sequence(*(URBAN if scene == "urban" else INDOOR))
    assert cli.main(["odometry", "--data-root", str(root), "--sequence", sid, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["num_frames"] == (URBAN if scene == "urban" else INDOOR)[1]
    assert out["gt_poses"] and not out["cached"] and out["hz"] > 1.0
    assert out["trans_err_pct"] < MAX_TRANS_ERR_PCT[scene], out
    assert out["rot_err_deg_per_m"] < 0.6, out
    assert out["ate_m"] < 0.3, out
    seq = open_sequence(root, sid)
    cfg = odometry_config_for(seq)
    assert cfg.z_min_m == pytest.approx(-seq.synth_meta["lidar_height_m"] + 0.25)
    assert out["config"]["z_min_m"] == pytest.approx(cfg.z_min_m)
    if scene == "indoor":  # the crop is symmetric about the sensor, under the ceiling
        assert cfg.z_max_m == pytest.approx(-cfg.z_min_m) and out["config"]["z_max_m"] == pytest.approx(cfg.z_max_m)
        assert cfg.z_max_m < seq.synth_meta["scene_info"]["ceiling_m"] - seq.synth_meta["lidar_height_m"] - 0.25
        assert out["rot_err_deg_per_m"] < 0.1, out   # no pitch drift (0.13 deg/m with the old crop)
    else:
        assert cfg.z_max_m is None
    # the second run comes from the cache
    assert cli.main(["odometry", "--data-root", str(root), "--sequence", sid, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["cached"] is True


def test_indoor_preset_crops_symmetrically_about_the_sensor():
    from types import SimpleNamespace

    def preset(lidar_height_m, ceiling_m=None, **overrides):
        meta = {"lidar_height_m": lidar_height_m}
        if ceiling_m is not None:
            meta["scene_info"] = {"ceiling_m": ceiling_m}
        return odometry_config_for(SimpleNamespace(synth_meta=meta), **overrides)

    indoor = preset(0.85, 2.9)     # the VLP-16 robot: floor cut 0.6 m below, so 0.6 m above too
    assert (indoor.z_min_m, indoor.z_max_m) == pytest.approx((-0.6, 0.6))
    assert (indoor.max_range_m, indoor.voxel_size_m) == (30.0, 0.2)
    low = preset(1.5, 2.4)         # the ceiling cut is the nearer one: the floor cut follows it
    assert (low.z_min_m, low.z_max_m) == pytest.approx((-0.65, 0.65))
    assert preset(0.85, 2.9, z_max_m=1.5).z_max_m == 1.5   # an explicit setting wins
    urban = preset(1.73)           # no ceiling: only the ground is cut, kiss-icp's range and voxels
    assert (urban.z_min_m, urban.z_max_m, urban.max_range_m, urban.voxel_size_m) == (pytest.approx(-1.48), None, 100.0, 1.0)


def test_cli_refuses_a_single_frame(tmp_path, capsys):
    write_odometry(tmp_path / "one", "00", n=1)
    assert cli.main(["odometry", "--data-root", str(tmp_path / "one"), "--sequence", "00"]) == 2
    err = capsys.readouterr().err
    assert "at least 2" in err and "1 frame" in err


# ---- real KITTI raw drive ------------------------------------------------------------------------

@pytest.mark.kitti
@pytest.mark.slow
@pytest.mark.skipif(not (KITTI_REAL / "raw" / "2011_09_26").is_dir(), reason=f"real KITTI raw drive not found at {KITTI_REAL}")
def test_real_drive_runs_and_the_car_stops():
    seq = open_sequence(KITTI_REAL / "raw", RAW_DRIVE)
    result = load_or_run_odometry(seq)   # (its Hz is reported by the bench, not asserted here)
    assert result.num_frames == 78 and np.isfinite(result.poses_world_velo).all()
    step = np.linalg.norm(np.diff(result.poses_world_velo[:, :3, 3], axis=0), axis=1)
    # slowly rolling forward through frames 0-52, then standing (README of kitti-real)
    assert step[:30].mean() > 0.1
    assert step[57:].mean() < 0.02 and step[57:].max() < 0.05
    forward = result.poses_world_velo[53, 0, 3] - result.poses_world_velo[0, 0, 3]
    assert 4.0 < forward < 12.0


# ---- fusionmapping bench ---------------------------------------------------------------------------

def test_bench_rows_registration_and_json(capsys, monkeypatch, synth_sequence):
    from fusionmapping.evaluation import bench

    monkeypatch.setattr(bench, "STAGE_MODULES", [])   # the model stages (torch) are not under test here
    calls = []
    bench.register_stage("test_counter", lambda ctx: (lambda: calls.append(ctx.frame_index)), unit="thing")
    bench.register_stage("test_broken", lambda ctx: 1 / 0)
    # a call returning an object with timings_ms (as Pipeline.process does) gets its sub-stages reported
    split = iter([{"a": 1.0, "b": 10.0}, {"a": 3.0, "b": 20.0}, {"a": 2.0, "b": 30.0}, {"a": 5.0, "b": 40.0},
                  {"a": 4.0, "b": 50.0}])
    bench.register_stage("test_split", lambda ctx: (lambda: type("R", (), {"timings_ms": next(split)})()))
    try:
        root, sid = synth_sequence(*URBAN)
        ctx = bench.BenchContext(open_sequence(root, sid), 3, repeats=4)
        rows = {r.name: r for r in bench.run_benchmarks(ctx, ["test_counter", "test_broken", "mask_3d", "test_split"])}
        assert calls == [3] * 5                       # one warm-up + 4 timed calls
        assert rows["test_counter"].repeats == 4 and rows["test_counter"].median_ms >= 0
        assert rows["test_broken"].error.startswith("ZeroDivisionError")
        assert rows["mask_3d"].error is None and rows["mask_3d"].median_ms > 0
        assert rows["test_counter"].breakdown_ms is None
        assert rows["test_split"].breakdown_ms == {"a": 3.5, "b": 35.0}   # medians of the 4 timed calls
        table = bench.format_table(list(rows.values()))
        assert "| test_counter | thing |" in table and "failed: ZeroDivisionError" in table
        assert "| stage | a | b |" in table and "| test_split | 3.5 | 35.0 |" in table
    finally:
        bench.STAGES[:] = [s for s in bench.STAGES if not s.name.startswith("test_")]
    assert cli.main(["bench", "--data-root", str(root), "--sequence", sid, "--repeats", "3", "--json",
                     "--stages", "laser_extraction", "mask_3d", "odometry_per_scan", "local_map"]) == 0
    out = json.loads(capsys.readouterr().out)
    st = {s["name"]: s for s in out["stages"]}
    assert set(st) == {"laser_extraction", "mask_3d", "odometry_per_scan", "local_map"}
    assert st["odometry_per_scan"]["repeats"] == URBAN[1] - 1 and st["mask_3d"]["repeats"] == 3
    assert all(s["error"] is None and s["median_ms"] > 0 for s in st.values())
    assert cli.main(["bench", "--data-root", str(root), "--sequence", sid, "--stages", "nope"]) == 2
