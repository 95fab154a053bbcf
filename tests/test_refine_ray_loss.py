"""train-refine's ``ray`` loss: the target of a hat point is its own pixel lifted at the depth of
Map_t seen through that pixel (paper Eq. 12 with the correspondence taken along the camera ray)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _sensor_scene import kitti_calib
from scipy.spatial import cKDTree

from fusionmapping.geometry import backproject_pixels, transform_points
from fusionmapping.train.refine import RefineFrame, TrainRefineConfig, frame_loss, ray_targets


def _lift(calib, uv, depth):
    cam = backproject_pixels(calib.K, uv.astype(np.float64), np.broadcast_to(depth, len(uv)).astype(np.float64))
    return transform_points(calib.T_velo_cam2, cam)


def _wall_map(calib, depth_m, step_px=3):
    """Map_t: a fronto-parallel wall at camera depth ``depth_m``, one point every ``step_px`` pixels."""
    vv, uu = np.mgrid[40:120:step_px, 100:400:step_px]
    return _lift(calib, np.c_[uu.ravel(), vv.ravel()], depth_m).astype(np.float32)


def test_ray_targets_lift_each_pixel_at_the_map_depth_and_skip_pixels_without_map():
    calib = kitti_calib(640, 192)
    m = _wall_map(calib, 12.0)
    uv = np.array([[200, 60], [300, 100], [20, 20], [600, 180]], np.int32)   # 2 on the wall, 2 off it
    t, ok = ray_targets(uv, m, calib, radius_px=4.0)
    assert ok.tolist() == [True, True, False, False]
    np.testing.assert_allclose(t[ok], _lift(calib, uv[ok], 12.0), atol=1e-3)
    # a nearer surface in front of part of the wall wins where both project (nearest return)
    near = _wall_map(calib, 6.0)[:50]
    t2, ok2 = ray_targets(uv, np.concatenate([m, near]), calib, radius_px=4.0)
    cam = transform_points(calib.T_cam2_velo, t2[ok2].astype(np.float64))
    assert set(np.round(cam[:, 2]).tolist()) <= {6.0, 12.0}


def test_ray_loss_is_zero_at_the_target_and_pulls_points_along_their_ray():
    calib = kitti_calib(640, 192)
    m = _wall_map(calib, 12.0)
    rng = np.random.default_rng(0)
    uv = np.c_[rng.integers(110, 390, 64), rng.integers(50, 110, 64)].astype(np.int32)
    hat = _lift(calib, uv, 10.0).astype(np.float32)                 # 2 m too near, along the ray
    t, ok = ray_targets(uv, m, calib, radius_px=4.0)
    assert ok.all()
    fr = RefineFrame(0, torch.from_numpy(hat), torch.ones(64, dtype=torch.bool), torch.zeros(64, 1),
                     torch.zeros(64, 1), torch.from_numpy(m), cKDTree(m), None, None,
                     torch.from_numpy(t), torch.from_numpy(ok))
    cfg = TrainRefineConfig(loss="ray", offset_weight=0.0)
    idx = torch.arange(64)
    h = torch.from_numpy(hat)
    assert float(frame_loss(torch.from_numpy(t), h, fr.supervised, fr, cfg, idx=idx)) == pytest.approx(0.0, abs=1e-9)
    refined = h.clone().requires_grad_(True)
    loss = frame_loss(refined, h, fr.supervised, fr, cfg, idx=idx)
    # 2 m of camera depth along oblique rays: |t - hat| = 2 m x (ray length / depth) >= 2 m
    assert float(loss.detach()) == pytest.approx(float(((t - hat) ** 2).sum(1).mean()), rel=1e-4)
    assert 4.0 <= float(loss.detach()) < 4.0 * 1.3
    loss.backward()
    step = -refined.grad.numpy()
    ray = (t - hat) / np.linalg.norm(t - hat, axis=1, keepdims=True)
    cos = (step * ray).sum(1) / np.linalg.norm(step, axis=1)
    assert cos.min() > 0.999                                         # descent = along the ray, outward
    with pytest.raises(ValueError):
        frame_loss(refined, h, fr.supervised, fr, cfg)               # the ray loss needs the indices


def test_assign_loss_is_the_mean_matched_distance_and_spreads_collapsed_points():
    """The transport term matches points one-to-one: two map surfaces, all refined points on one
    of them -> half must travel to the other (a nearest-point loss would call this perfect)."""
    from fusionmapping.train.refine import assign_loss

    rng = np.random.default_rng(0)
    a = np.c_[np.full(64, 10.0), rng.uniform(-2, 2, 64), rng.uniform(-1, 1, 64)].astype(np.float32)
    b = a + np.float32([4.0, 0.0, 0.0])                            # a second surface 4 m behind
    map_vox = np.concatenate([a, b])
    on_map = torch.from_numpy(map_vox.copy())
    w = np.ones(128)
    assert float(assign_loss(on_map, w, map_vox, 128, np.random.default_rng(1))) < 1e-2
    collapsed = torch.from_numpy(np.concatenate([a, a])).requires_grad_(True)
    loss = assign_loss(collapsed, w, map_vox, 128, np.random.default_rng(1))
    assert 1.8 < float(loss.detach()) < 2.2                        # half the points 4 m from their match
    loss.backward()
    assert int((collapsed.grad[:, 0] < -1e-3).sum()) >= 60         # ~half are pushed toward x = 14 m
    # points outside the crop (weight 0) are never drawn
    w0 = np.r_[np.ones(64), np.zeros(64)]
    far = torch.from_numpy(np.concatenate([a, a + 100])).requires_grad_(True)
    assign_loss(far, w0, map_vox, 128, np.random.default_rng(2)).backward()
    assert float(far.grad[64:].abs().max()) == 0.0


def test_assign_data_weights_follow_voxel_occupancy_inside_the_crop():
    from fusionmapping.train.refine import assign_data

    calib = kitti_calib(640, 192)
    m = _wall_map(calib, 12.0)
    pl = np.array([[12.05, 0.05, -0.5], [12.1, 0.1, -0.5], [12.15, 0.15, -0.45],   # one voxel, 3 points
                   [15.05, 2.05, -0.5],                                           # alone in its voxel
                   [60.0, 0.0, 0.0]], np.float32)                                 # outside the crop
    vox, w = assign_data(pl, m, calib)
    np.testing.assert_allclose(w, [1 / 3, 1 / 3, 1 / 3, 1.0, 0.0])
    assert 0 < len(vox) <= len(m)
