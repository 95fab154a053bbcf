"""Eigen metrics, LiDAR depth projection, EMD and EFS against hand-computed ground truth."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fusionmapping.data.types import Calibration
from fusionmapping.evaluation.metrics import (
    CloudEvalConfig,
    cloud_metrics,
    crop_cloud,
    depth_metrics,
    efs_m2,
    emd_m,
    mean_depth_metrics,
    project_lidar_depth,
)
from fusionmapping.geometry import invert_T

# Velodyne (x fwd, y left, z up) -> camera (x right, y down, z fwd)
T_CAM_VELO = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
CALIB = Calibration(K=np.array([[100.0, 0, 50], [0, 100, 20], [0, 0, 1]]), T_cam2_velo=T_CAM_VELO,
                    image_size=(100, 40))


def test_perfect_and_scaled_predictions():
    rng = np.random.default_rng(0)
    gt = rng.uniform(2, 60, size=(20, 30))
    m = depth_metrics(gt, gt)
    assert m.abs_rel == 0 and m.rmse == 0 and m.delta1 == 1 and m.num_pixels == 600
    m = depth_metrics(1.1 * gt, gt)
    assert m.abs_rel == pytest.approx(0.1)
    assert m.sq_rel == pytest.approx(np.mean(0.01 * gt))
    assert m.rmse == pytest.approx(0.1 * np.sqrt(np.mean(gt**2)))
    assert m.rmse_log == pytest.approx(np.log(1.1))
    assert (m.delta1, m.delta2, m.delta3) == (1.0, 1.0, 1.0)
    # a scale error is invisible after median scaling
    ms = depth_metrics(2.0 * gt, gt, median_scaling=True)
    assert ms.scale == pytest.approx(0.5) and ms.abs_rel == pytest.approx(0.0, abs=1e-12)
    assert depth_metrics(2.0 * gt, gt).delta1 == 0.0


def test_hand_computed_metrics_cap_and_mask():
    gt = np.array([[10.0, 20.0, 0.0, 100.0]])      # 0 = no GT, 100 m > 80 m cap
    pred = np.array([[12.0, 15.0, 5.0, 100.0]])
    m = depth_metrics(pred, gt)
    assert m.num_pixels == 2
    assert m.abs_rel == pytest.approx((0.2 + 0.25) / 2)
    assert m.sq_rel == pytest.approx((4 / 10 + 25 / 20) / 2)
    assert m.rmse == pytest.approx(np.sqrt((4 + 25) / 2))
    assert m.rmse_log == pytest.approx(np.sqrt((np.log(1.2) ** 2 + np.log(0.75) ** 2) / 2))
    assert m.delta1 == pytest.approx(0.5)   # 1.2 < 1.25, 1.333 > 1.25
    assert m.delta2 == 1.0
    only_first = depth_metrics(pred, gt, mask=np.array([[True, False, True, True]]))
    assert only_first.num_pixels == 1 and only_first.abs_rel == pytest.approx(0.2)
    assert depth_metrics(pred, gt, mask=np.zeros((1, 4), bool)) is None
    # predictions are clipped to [1e-3, 80] as in the KITTI protocol
    assert depth_metrics(np.array([[200.0]]), np.array([[40.0]])).abs_rel == pytest.approx(1.0)
    avg = mean_depth_metrics([m, only_first, None])
    assert avg.abs_rel == pytest.approx((m.abs_rel + 0.2) / 2) and avg.num_pixels == 3


def test_project_lidar_depth_nearest_wins():
    # camera point (x, y, z) <- velodyne (z, -x, -y)
    cam_pts = np.array([[0.0, 0.0, 10.0],      # principal point (50, 20)
                        [0.0, 0.0, 5.0],       # same pixel, nearer: wins
                        [1.0, 0.5, 10.0],      # u = 60, v = 25
                        [0.0, 0.0, -5.0],      # behind the camera
                        [10.0, 0.0, 10.0]])    # u = 150: outside the image
    velo = (invert_T(T_CAM_VELO) @ np.c_[cam_pts, np.ones(5)].T).T[:, :3]
    d = project_lidar_depth(velo.astype(np.float32), CALIB)
    assert d.shape == (40, 100) and d.dtype == np.float32
    assert d[20, 50] == pytest.approx(5.0) and d[25, 60] == pytest.approx(10.0)
    assert (d > 0).sum() == 2


def test_emd_exact_against_permutations_and_translation():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(6, 3))
    b = rng.normal(size=(6, 3))
    best = min(np.linalg.norm(a - b[list(p)], axis=1).mean() for p in itertools.permutations(range(6)))
    assert emd_m(a, b, min_points=1) == pytest.approx(best)
    # a translated copy: EMD (W1) is exactly the translation length
    cloud = rng.uniform(0, 10, size=(500, 3))
    t = np.array([0.3, -0.2, 0.1])
    assert emd_m(cloud, cloud + t, num_points=500) == pytest.approx(np.linalg.norm(t), rel=1e-9)
    # the subsample is seeded: same value twice, a different one for another seed
    big_a, big_b = rng.uniform(0, 10, (3000, 3)), rng.uniform(0, 10, (3000, 3))
    v = emd_m(big_a, big_b, num_points=256, seed=1)
    assert v == emd_m(big_a, big_b, num_points=256, seed=1)
    assert v != emd_m(big_a, big_b, num_points=256, seed=2)
    assert emd_m(a[:3], b, min_points=16) is None


def test_efs_is_pcl_fitness_score():
    target = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    source = np.array([[0.5, 0, 0], [10.0, 1.0, 0], [5.0, 5.0, 0]])   # NN distances 0.5, 1, sqrt(50)
    assert efs_m2(source, target) == pytest.approx((0.25 + 1.0 + 50.0) / 3)
    assert efs_m2(source, target, max_dist_m=1.0) == pytest.approx((0.25 + 1.0) / 2)
    assert efs_m2(source, target, max_dist_m=0.1) is None
    assert efs_m2(np.zeros((0, 3)), target) is None


def test_crop_and_cloud_metrics():
    pts = np.array([[10.0, 0, 0], [-5.0, 0, 0], [10.0, 30.0, 0], [10.0, 0, 5.0], [10.0, 9.0, 0]])
    box = crop_cloud(pts, CloudEvalConfig(frustum=False))
    np.testing.assert_array_equal(box, pts[[0, 4]])
    # frustum: y = 9 m at x = 10 projects to u = 50 - 100 * 0.9 = -40, outside the 100-px image
    np.testing.assert_array_equal(crop_cloud(pts, CloudEvalConfig(), CALIB), pts[[0]])
    rng = np.random.default_rng(2)
    m = np.c_[rng.uniform(5, 30, 800), rng.uniform(-2, 2, 800), rng.uniform(-1.5, 1.0, 800)]
    res = cloud_metrics(m + [0.2, 0, 0], m, CloudEvalConfig(num_points=800, frustum=False, emd_voxel_m=None, lidar_fov=False))
    assert res.emd_m == pytest.approx(0.2, rel=1e-9)    # whole clouds: exact
    assert 0 < res.efs_m2 <= 0.04 + 1e-9
    # independent subsamples of the same cloud have a sampling floor well above zero, and a
    # shifted cloud stays above it
    floor = cloud_metrics(m, m, CloudEvalConfig(num_points=200, frustum=False)).emd_m
    shifted = cloud_metrics(m + [5.0, 0, 0], m, CloudEvalConfig(num_points=200, frustum=False)).emd_m
    assert 0 < floor and shifted > floor + 1.0
    # the LiDAR's vertical field of view comes from the map: a facade above it is left out
    facade = np.c_[np.full(400, 20.0), rng.uniform(-2, 2, 400), rng.uniform(4.0, 6.0, 400)]   # z 4-6 m at 20 m
    low = np.c_[np.full(400, 20.0), rng.uniform(-2, 2, 400), rng.uniform(-1.5, 0.5, 400)]
    cfg = CloudEvalConfig(frustum=False, z_max_m=10.0, num_points=400)
    with_fov = cloud_metrics(np.r_[low, facade], low, cfg)
    assert with_fov.num_source == 400 and with_fov.efs_m2 < 0.05
    assert cloud_metrics(np.r_[low, facade], low, CloudEvalConfig(frustum=False, z_max_m=10.0, num_points=400,
                                                                  lidar_fov=False)).num_source == 800
    none = cloud_metrics(m[:5], m, CloudEvalConfig(), CALIB)
    assert none.emd_m is None and none.efs_m2 is None


def test_emd_voxel_step_removes_density_differences():
    """Two samplings of the same ground patch, one 10x denser near the sensor (like pseudo-LiDAR
    against LiDAR): with the voxel step the EMD measures geometry, not density."""
    rng = np.random.default_rng(4)
    uniform = np.c_[rng.uniform(5, 25, 20000), rng.uniform(-5, 5, 20000), np.full(20000, -1.7)]
    near = np.c_[rng.uniform(5, 10, 30000), rng.uniform(-5, 5, 30000), np.full(30000, -1.7)]
    dense_near = np.r_[uniform[:5000], near]
    raw = cloud_metrics(dense_near, uniform, CloudEvalConfig(frustum=False, emd_voxel_m=None, num_points=400))
    vox = cloud_metrics(dense_near, uniform, CloudEvalConfig(frustum=False, emd_voxel_m=0.5, num_points=400))
    floor = cloud_metrics(uniform[10000:], uniform[:10000], CloudEvalConfig(frustum=False, emd_voxel_m=0.5,
                                                                            num_points=400))
    assert raw.emd_m > 3.0                      # mass must travel ~ 5-10 m
    assert vox.emd_m < 0.7 and vox.emd_m < 1.5 * floor.emd_m + 0.1


def test_emd_draws_average_independent_samples():
    rng = np.random.default_rng(9)
    a, b = rng.uniform(0, 10, (3000, 3)), rng.uniform(0, 10, (3000, 3))
    one = [emd_m(a, b, num_points=128, seed=s) for s in (0, 2, 4)]
    cfg = CloudEvalConfig(frustum=False, lidar_fov=False, emd_voxel_m=None, num_points=128, emd_draws=3,
                          x_max_m=20, z_min_m=-1, z_max_m=20)
    assert cloud_metrics(a, b, cfg).emd_m == pytest.approx(np.mean(one))
