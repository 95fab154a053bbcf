"""The photometric warp and the self-supervised loss, against analytic ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _fest_scene import CorridorSequence, intrinsics, relative_pose, render_planes, rot_y

from fusionmapping.geometry import make_T
from fusionmapping.models.depth import DepthOutput, disp_to_depth
from fusionmapping.train.losses import (
    DepthLossConfig,
    backproject,
    edge_aware_smoothness,
    photometric_error,
    self_supervised_loss,
    ssim_dissimilarity,
    warp,
)


def _t(a) -> torch.Tensor:
    return torch.from_numpy(np.asarray(a, dtype=np.float32))


def _img(a) -> torch.Tensor:
    return _t(a).permute(2, 0, 1)[None]  # (1, 3, H, W)


def _warp_error(I_src, D_tgt, I_tgt, K, T) -> float:
    warped, valid = warp(_img(I_src), _t(D_tgt)[None, None], _t(K)[None], _t(T)[None])
    assert valid.float().mean() > 0.5
    return float(photometric_error(warped, _img(I_tgt))[valid].mean())


def test_warp_with_true_depth_and_pose_reproduces_the_target_and_a_wrong_pose_does_not():
    """The README's photometric-warp convention: T_f_0 = inv(P_f) @ P_0 with camera-to-world poses."""
    H, W = 96, 320
    K = intrinsics(H, W)
    n = np.array([0.0, -0.35, 1.0])
    plane = [(n / np.linalg.norm(n), 6.0)]  # a tilted wall, depth 5.8-7.0 m
    P_t = make_T(rot_y(-0.02), [0.1, 0.0, 0.0])
    P_s = make_T(rot_y(0.05), [0.3, 0.05, 0.6])
    I_t, D_t = render_planes(K, P_t, plane, H, W)
    I_s, _ = render_planes(K, P_s, plane, H, W)

    right = _warp_error(I_s, D_t, I_t, K, relative_pose(P_s, P_t))
    reversed_ = _warp_error(I_s, D_t, I_t, K, relative_pose(P_t, P_s))  # the classic convention bug
    identity = _warp_error(I_s, D_t, I_t, K, np.eye(4))
    wrong_depth = _warp_error(I_s, D_t * 1.3, I_t, K, relative_pose(P_s, P_t))
    assert right < 2e-3
    assert reversed_ > 20 * right and identity > 20 * right and wrong_depth > 10 * right


def test_warp_on_the_corridor_scene_with_gt_depth_and_poses():
    seq = CorridorSequence(num_frames=3, height=96, width=288)
    K = seq.calib.K
    f0, f1 = seq[1], seq[2]
    T = relative_pose(seq.poses_world_cam2[2], seq.poses_world_cam2[1])  # target 1 -> source 2
    I_t, I_s = f0.image / 255.0, f1.image / 255.0
    right = _warp_error(I_s, f0.gt_depth_m, I_t, K, T)
    wrong = _warp_error(I_s, f0.gt_depth_m, I_t, K, relative_pose(seq.poses_world_cam2[1], seq.poses_world_cam2[2]))
    assert right < 0.02  # uint8 quantisation and far-wall aliasing, still small
    assert wrong > 4 * right


def test_warp_is_batch_agnostic():
    """Every batch element is warped with its own pose and K; batch size is not baked in."""
    torch.manual_seed(0)
    B, H, W = 3, 16, 24
    src = torch.rand(B, 3, H, W)
    depth = torch.rand(B, 1, H, W) * 5 + 2
    K = torch.tensor([[20.0, 0, 12], [0, 20, 8], [0, 0, 1]]).repeat(B, 1, 1)
    T = torch.eye(4).repeat(B, 1, 1)
    T[1, 0, 3] = 0.3
    T[2, 2, 3] = -0.4
    batched, valid = warp(src, depth, K, T)
    for b in range(B):
        single, v = warp(src[b:b + 1], depth[b:b + 1], K[b:b + 1], T[b:b + 1])
        assert torch.allclose(single, batched[b:b + 1], atol=1e-6)
        assert torch.equal(v, valid[b:b + 1])
    # the identity pose reproduces the source exactly (pixel-centre convention is consistent)
    assert torch.allclose(batched[0], src[0], atol=1e-5)


def test_backproject_matches_pinhole_model():
    K = torch.tensor([[[50.0, 0, 10], [0, 40, 5], [0, 0, 1]]])
    depth = torch.full((1, 1, 4, 6), 2.0)
    pts = backproject(depth, torch.linalg.inv(K)).reshape(3, 4, 6)
    # pixel (u=3, v=2): x = (3 - 10) / 50 * 2, y = (2 - 5) / 40 * 2
    assert torch.allclose(pts[:, 2, 3], torch.tensor([-0.28, -0.15, 2.0]), atol=1e-6)


def test_ssim_and_photometric_error_ranges():
    torch.manual_seed(0)
    x = torch.rand(2, 3, 12, 12)
    assert float(ssim_dissimilarity(x, x).max()) < 1e-6
    assert float(photometric_error(x, x).max()) < 1e-6
    err = photometric_error(x, 1 - x)
    assert err.shape == (2, 1, 12, 12) and 0.2 < float(err.mean()) <= 1.0
    # alpha = 0 is pure L1
    assert torch.allclose(photometric_error(x, 1 - x, ssim_weight=0.0), (2 * x - 1).abs().mean(1, keepdim=True))


def test_smoothness_is_edge_aware_and_scale_invariant():
    disp = torch.zeros(1, 1, 8, 8)
    disp[..., 4:] = 1.0
    disp = disp + 0.5
    flat = torch.full((1, 3, 8, 8), 0.5)
    edge = flat.clone()
    edge[..., 4:] = 1.0  # an image edge where the disparity jumps
    assert edge_aware_smoothness(disp, edge) < edge_aware_smoothness(disp, flat)
    # mean-normalised: scaling the disparity changes nothing
    assert torch.allclose(edge_aware_smoothness(disp, flat), edge_aware_smoothness(3 * disp, flat))


def _gt_output(depth_m: torch.Tensor, num_scales: int = 2) -> DepthOutput:
    depths = [depth_m] + [torch.nn.functional.interpolate(depth_m, scale_factor=0.5 ** s, mode="nearest")
                          for s in range(1, num_scales)]
    disps = [(1 / d - 1 / 100.0) / (1 / 0.1 - 1 / 100.0) for d in depths]
    for d, dd in zip(disps, depths):
        assert torch.allclose(disp_to_depth(d, 0.1, 100.0), dd, rtol=1e-4)
    return DepthOutput(disp=disps, depth_m=depths)


def test_loss_is_lowest_for_true_depth_and_automask_drops_static_pixels():
    seq = CorridorSequence(num_frames=3, height=64, width=192)
    frames = [seq[i] for i in range(3)]
    imgs = torch.stack([_img(f.image / 255.0)[0] for f in frames])  # (3, 3, H, W)
    target, sources = imgs[1:2], torch.stack([imgs[0], imgs[2]])[None]
    T = torch.stack([_t(relative_pose(seq.poses_world_cam2[i], seq.poses_world_cam2[1])) for i in (0, 2)])[None]
    K = _t(seq.calib.K)[None]
    gt = _t(frames[1].gt_depth_m)[None, None].clamp(max=100.0)
    cfg = DepthLossConfig()
    true = self_supervised_loss(_gt_output(gt), target=target, sources=sources, K=K, T_source_target=T, config=cfg)
    for wrong_depth in (gt * 0.5, gt * 2.0, torch.full_like(gt, 10.0)):
        wrong = self_supervised_loss(_gt_output(wrong_depth), target=target, sources=sources, K=K,
                                     T_source_target=T, config=cfg)
        assert float(true.photometric) < 0.7 * float(wrong.photometric)
    assert 0.5 < float(true.automask_fraction) <= 1.0
    # a static camera (sources equal to the target) is auto-masked almost everywhere
    static = self_supervised_loss(_gt_output(gt), target=target, sources=target[:, None].repeat(1, 2, 1, 1, 1),
                                  K=K, T_source_target=T, config=cfg)
    assert float(static.automask_fraction) < 0.05
    # the optional LiDAR term is off by default and exact for the true depth
    assert float(true.lidar) == 0.0
    lidar = torch.where(torch.rand_like(gt) < 0.05, gt, torch.zeros_like(gt))
    with_lidar = self_supervised_loss(_gt_output(gt * 1.1), target=target, sources=sources, K=K,
                                      T_source_target=T, config=DepthLossConfig(lidar_weight=1.0),
                                      lidar_depth_m=lidar)
    valid = lidar > 0
    assert float(with_lidar.lidar) == pytest.approx(float((0.1 * gt[valid]).mean()), rel=1e-4)
    # the optional 3D-Mask consistency term: mean relative error on the masked pixels only
    assert float(true.mask) == 0.0
    mask = torch.where(torch.rand_like(gt) < 0.1, gt, torch.zeros_like(gt))
    far = torch.where(mask > 0, gt * 1.25, gt * 3.0)                      # unmasked pixels do not count
    with_mask = self_supervised_loss(_gt_output(far), target=target, sources=sources, K=K, T_source_target=T,
                                     config=DepthLossConfig(mask_weight=2.0), mask_depth_m=mask)
    assert float(with_mask.mask) == pytest.approx(0.25, rel=1e-4)
    base = self_supervised_loss(_gt_output(far), target=target, sources=sources, K=K, T_source_target=T, config=cfg)
    assert float(with_mask.total) == pytest.approx(float(base.total) + 2.0 * 0.25, rel=1e-4)
    with pytest.raises(ValueError, match="3D-Mask"):
        self_supervised_loss(_gt_output(gt), target=target, sources=sources, K=K, T_source_target=T,
                             config=DepthLossConfig(mask_weight=1.0))


def test_the_confidence_term_pulls_w_towards_the_depth_nearer_the_lidar():
    """confidence_term: the own depth's LiDAR error plus BCE(w, [laser-only nearer the LiDAR]), over
    the LiDAR pixels only; its gradient raises w where the laser-only depth is the better one and
    lowers it where the own depth is."""
    from fusionmapping.train.losses import confidence_term

    lidar = torch.zeros(1, 1, 2, 3)
    lidar[0, 0, 0] = torch.tensor([10.0, 10.0, 10.0])                     # row 1: no returns
    prior = torch.tensor([[10.0, 20.0, 10.0], [99.0, 99.0, 99.0]]).reshape(1, 1, 2, 3)
    own = torch.tensor([[20.0, 10.0, 10.0 * math.e], [1.0, 1.0, 1.0]]).reshape(1, 1, 2, 3)
    logit = torch.zeros(1, 1, 2, 3, requires_grad=True)                  # w = 0.5 everywhere
    out = DepthOutput(disp=[], depth_m=[], own_depth_m=[own], own_disp=[], confidence=[torch.sigmoid(logit)])
    loss = confidence_term(out, prior, lidar)
    own_err = (math.log(2) + 0.0 + 1.0) / 3                                # |log own - log r| over row 0
    assert float(loss.detach()) == pytest.approx(own_err + math.log(2), rel=1e-5)   # BCE of w = 0.5: log 2
    loss.backward()
    g = logit.grad[0, 0]
    assert g[0, 0] < 0 and g[0, 2] < 0          # laser nearer: descending the loss raises w
    assert g[0, 1] > 0                          # own nearer: it lowers w
    assert bool((g[1] == 0).all())              # no LiDAR return: no say
