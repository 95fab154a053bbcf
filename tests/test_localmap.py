"""The local dense map Map_t (paper Eq. 3): the right scans, moved by the right poses, cropped,
downsampled; consistent to the noise level with ground-truth poses and with kiss-icp's."""

from __future__ import annotations

import numpy as np
import pytest
from _sensor_scene import LIDAR_HEIGHT_M, MemorySequence, street, velo_pose

from fusionmapping.data import open_sequence
from fusionmapping.data.localmap import (
    LocalMapConfig,
    build_local_map,
    consecutive_scan_distance,
    map_frame_indices,
    voxel_downsample,
)
from fusionmapping.errors import ConfigError
from fusionmapping.geometry import invert_T, transform_points
from fusionmapping.odometry.kiss import load_or_run_odometry

GROUND_CUT = -LIDAR_HEIGHT_M + 0.25


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def world():
    return street(seed=2)


@pytest.fixture(scope="module")
def seq(world):
    poses = np.array([velo_pose(0.8 * k, 0.0, 0.02 * k) for k in range(8)])
    scans = [world.lidar(P, noise_m=0.01, seed=k) for k, P in enumerate(poses)]
    return MemorySequence(scans, poses)


def test_frames_are_the_most_recent_ones():
    assert map_frame_indices(7, 5) == [7, 6, 5, 4, 3]
    assert map_frame_indices(1, 5) == [1, 0]
    assert map_frame_indices(0, 1) == [0]


def test_map_is_the_scans_moved_into_the_current_frame(seq):
    P = seq.poses_world_velo
    m = build_local_map(seq, 6, P, LocalMapConfig(crop_radius_m=1e4), pose_source="ground-truth")
    assert m.frame_indices == [6, 5, 4, 3, 2] and m.pose_source == "ground-truth"
    parts = [transform_points(invert_T(P[6]) @ P[k], seq.load_points(k)[:, :3].astype(np.float64)) for k in m.frame_indices]
    expect = np.concatenate(parts)
    assert m.points_velo.shape == expect.shape and m.points_velo.dtype == np.float32
    np.testing.assert_allclose(m.points_velo, expect, atol=1e-4)
    # at the start of the sequence: what exists
    assert build_local_map(seq, 1, P).frame_indices == [1, 0]


def test_crop_and_voxel(seq):
    P = seq.poses_world_velo
    full = build_local_map(seq, 7, P, LocalMapConfig(crop_radius_m=1e4))
    near = build_local_map(seq, 7, P, LocalMapConfig(crop_radius_m=10.0))
    assert np.linalg.norm(near.points_velo, axis=1).max() <= 10.0 + 1e-4
    d = np.linalg.norm(full.points_velo, axis=1)
    assert len(near.points_velo) == int((d <= 10.0).sum())
    vox = build_local_map(seq, 7, P, LocalMapConfig(crop_radius_m=10.0, voxel_m=0.5))
    p = near.points_velo
    keys = np.unique(np.floor((p - p.min(axis=0)) / 0.5).astype(np.int64), axis=0)
    assert len(vox.points_velo) == pytest.approx(len(keys), rel=0.05)   # one point per occupied voxel
    assert len(vox.points_velo) < len(near.points_velo) / 4
    assert len(voxel_downsample(np.zeros((0, 3), np.float32), 0.2)) == 0


def test_config_and_inputs_are_validated(seq):
    with pytest.raises(ConfigError):
        LocalMapConfig(num_scans=0)
    with pytest.raises(ConfigError):
        LocalMapConfig(crop_radius_m=-1.0)
    with pytest.raises(ValueError):
        build_local_map(seq, 3, seq.poses_world_velo[:4])
    with pytest.raises(IndexError):
        build_local_map(seq, 8, seq.poses_world_velo)


def test_consistency_detects_wrong_poses(seq):
    P = seq.poses_world_velo
    good, n = consecutive_scan_distance(seq.load_points(4), seq.load_points(5), invert_T(P[5]) @ P[4], min_z_m=GROUND_CUT)
    wrong, _ = consecutive_scan_distance(seq.load_points(4), seq.load_points(5), np.eye(4), min_z_m=GROUND_CUT)
    assert n > 5000
    assert good < 0.06 and wrong > 2 * good


def test_synthetic_map_is_consistent_with_gt_and_kiss_icp_poses(synth_sequence):
    s = open_sequence(*synth_sequence("urban", 24))
    gt = s.poses_world_velo
    kiss = load_or_run_odometry(s).poses_world_velo
    cut = -s.synth_meta["lidar_height_m"] + 0.25
    d_gt, d_kiss = [], []
    for i in range(2, len(s), 3):
        a, b = s.load_points(i - 1)[::2], s.load_points(i)
        d_gt.append(consecutive_scan_distance(a, b, invert_T(gt[i]) @ gt[i - 1], min_z_m=cut)[0])
        d_kiss.append(consecutive_scan_distance(a, b, invert_T(kiss[i]) @ kiss[i - 1], min_z_m=cut)[0])
    assert np.mean(d_gt) < 0.08
    assert abs(np.mean(d_kiss) - np.mean(d_gt)) < 0.03, (np.mean(d_gt), np.mean(d_kiss))
    m = build_local_map(s, 8, kiss)
    assert m.frame_indices == [8, 7, 6, 5, 4]
    assert len(m.points_velo) > 3 * len(s.load_points(8)) * 0.8
