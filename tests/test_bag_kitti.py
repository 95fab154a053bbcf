"""A real KITTI drive written into bags reads back as the KITTI reader reads it.

The first frames of ``../shared/kitti-real``'s raw drive (laid out as a raw folder of their own,
linked, so both readers see the same frames) are written as a ROS 1 bag and as an MCAP file
(images, PointCloud2, CameraInfo, tf_static from the drive's calibration and its ground plane)
by :mod:`fusionmapping.data.bag_write`. They read back to the same images, scans and intrinsics;
the extrinsics through tf agree to the precision of a quaternion (KITTI's rotation matrices are
orthonormal only to ~1e-7, so tf cannot carry them exactly), and with the exact matrices from a
calibration file (``--bag-calib``) the whole ``fusionmapping eval`` table agrees to 1e-6.
Skipped when the folder is absent (FM_KITTI_REAL overrides its path).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from fusionmapping.data import open_sequence
from fusionmapping.data.bag_index import BagOptions
from fusionmapping.data.bag_write import T_BASE_VELO, sequence_content, write_bag
from fusionmapping.data.laser import KITTI_GROUND_SLOPE_VELO, KITTI_GROUND_Z_VELO_M, LaserConfig, laser_config_for

KITTI_REAL = Path(os.environ.get("FM_KITTI_REAL") or Path(__file__).resolve().parents[1].parent / "shared" / "kitti-real")
DATE = KITTI_REAL / "raw" / "2011_09_26"
DRIVE = "2011_09_26_drive_unknown_sync"
N = 7

pytestmark = [pytest.mark.kitti,
              pytest.mark.skipif(not (DATE / DRIVE).is_dir(), reason=f"real KITTI frames not found at {KITTI_REAL} "
                                                                     "(set FM_KITTI_REAL)")]


@pytest.fixture(scope="module")
def kitti_bags(tmp_path_factory):
    """(raw root of the first N frames, {format: bag path}, calibration file with the exact extrinsics)."""
    tmp = tmp_path_factory.mktemp("kitti_bags")
    date = tmp / "raw" / "2011_09_26"
    for sub, ext in (("image_02/data", ".png"), ("velodyne_points/data", ".bin")):
        (date / DRIVE / sub).mkdir(parents=True)
        for i in range(N):
            os.symlink(DATE / DRIVE / sub / f"{i:010d}{ext}", date / DRIVE / sub / f"{i:010d}{ext}")
    for f in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        os.symlink(DATE / f, date / f)
    seq = open_sequence(tmp / "raw", DRIVE)
    content = sequence_content(seq, range(N), ground_z_m=KITTI_GROUND_Z_VELO_M, ground_slope=KITTI_GROUND_SLOPE_VELO)
    bags = {"ros1": write_bag(tmp / "drive.bag", content, "ros1"), "mcap": write_bag(tmp / "drive.mcap", content, "mcap")}
    calib = tmp / "exact.yaml"
    calib.write_text(json.dumps({"T_base_camera": (T_BASE_VELO @ np.linalg.inv(seq.calib.T_cam2_velo)).reshape(-1).tolist(),
                                 "T_base_lidar": T_BASE_VELO.reshape(-1).tolist()}))
    return tmp / "raw", bags, calib


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_frames_and_calibration_read_back(fmt, kitti_bags):
    raw, bags, calib_file = kitti_bags
    seq = open_sequence(raw, DRIVE)
    bag = open_sequence(bags[fmt])
    assert len(bag) == len(seq) == N
    np.testing.assert_array_equal(bag.calib.K, seq.calib.K)
    np.testing.assert_array_equal(bag.calib.P2, seq.calib.P2)
    assert bag.calib.image_size == seq.calib.image_size
    np.testing.assert_allclose(bag.calib.T_cam2_velo, seq.calib.T_cam2_velo, atol=1e-7)   # a quaternion's precision
    np.testing.assert_allclose(bag.timestamps_s, seq.timestamps_s, atol=1e-9)
    cfg = laser_config_for(bag)   # the ground plane, from tf's base_footprint, is KITTI's
    assert cfg.ground_z_velo_m == pytest.approx(KITTI_GROUND_Z_VELO_M, abs=1e-12)
    np.testing.assert_allclose(cfg.ground_slope_velo, KITTI_GROUND_SLOPE_VELO, atol=1e-12)
    assert laser_config_for(seq) == LaserConfig()
    for i in range(N):
        f, g = bag[i], seq[i]
        np.testing.assert_array_equal(f.image, g.image)
        np.testing.assert_array_equal(f.points_velo, g.points_velo)
    exact = open_sequence(bags[fmt], bag=BagOptions(calib_file=calib_file))
    np.testing.assert_allclose(exact.calib.T_cam2_velo, seq.calib.T_cam2_velo, atol=1e-14)


def _numbers(x, path=""):
    """{path: value} of every number and string in an eval result, timings and paths left out."""
    if isinstance(x, dict):
        out = {}
        for k, v in x.items():
            if k not in ("ms_per_frame", "data_root", "sequence", "layout", "checkpoint", "refine_checkpoint"):
                out.update(_numbers(v, f"{path}/{k}"))
        return out
    if isinstance(x, list):
        out = {}
        for i, v in enumerate(x):
            out.update(_numbers(v, f"{path}[{i}]"))
        return out
    return {path: x}


def _differ(a: dict, b: dict, atol: float) -> list:
    bad = [k for k in a.keys() ^ b.keys()]
    for k in a.keys() & b.keys():
        x, y = a[k], b[k]
        if isinstance(x, float) and isinstance(y, float):
            if not (math.isnan(x) and math.isnan(y)) and abs(x - y) > atol:
                bad.append((k, x, y))
        elif x != y:
            bad.append((k, x, y))
    return bad


@pytest.mark.slow
def test_eval_table_matches_the_kitti_reader(kitti_bags):
    """`fusionmapping eval` on the ROS 1 bag (exact extrinsics from --bag-calib, --kitti-lidar as
    kiss-icp treats KITTI folders) gives the KITTI reader's table to 1e-6; on the MCAP through tf
    alone, its 2D columns (the 3D ones move with a cloud's point count: EMD is on a seeded subsample)."""
    from fusionmapping.evaluation.evaluate import EvalConfig, evaluate

    raw, bags, calib_file = kitti_bags
    frames = "5:7"
    emd = dict(emd_points=256, emd_draws=1)   # the exact EMD on 1024 points is most of the run's time
    ref = _numbers(evaluate(EvalConfig(data_root=raw, sequence=DRIVE, frames=frames, progress=False, **emd)))
    exact = _numbers(evaluate(EvalConfig(source=f"bag:{bags['ros1']}:{frames}", bag_calib=calib_file,
                                         kitti_lidar=True, progress=False, **emd)))
    assert not _differ(ref, exact, 1e-6)
    assert sum(1 for k, v in ref.items() if isinstance(v, float) and "metrics_2d" in k and not math.isnan(v)) > 50
    tf_only = _numbers(evaluate(EvalConfig(source=f"bag:{bags['mcap']}:{frames}", kitti_lidar=True, no_emd=True,
                                           progress=False)))
    two_d = lambda d: {k: v for k, v in d.items() if "metrics_2d" in k}  # noqa: E731
    assert not _differ(two_d(ref), two_d(tf_only), 1e-6)
