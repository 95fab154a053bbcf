"""F_refine (paper Eq. 8-12): features against brute force, identity start, loss, learnability."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from fusionmapping.models.refine import RefineConfig, RefineNet, bev_confidence, compute_features, refine_loss, refine_points


def _brute_knn(q: np.ndarray, ref: np.ndarray, k: int) -> np.ndarray:
    d = np.linalg.norm(q[:, None, :] - ref[None, :, :], axis=-1)
    return np.argsort(d, axis=1, kind="stable")[:, :k]


@pytest.fixture
def one_thread():
    """Tiny MLPs: torch's intra-op threads only add overhead (and spin on a busy machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def cloud():
    rng = np.random.default_rng(3)
    pl = rng.uniform([-5, -5, -1.5], [5, 5, 1.0], size=(300, 3)).astype(np.float32)
    laser = np.c_[rng.uniform(-6, 6, size=(40, 2)), np.full(40, -0.5)].astype(np.float32)
    return pl, laser


def test_features_match_brute_force(cloud):
    pl, laser = cloud
    cfg = RefineConfig(k_xy=9, k_z=5, sigma_m=0.7, feature_scale_m=1.0, feature_clip_m=1e6, self_features=False)
    f = compute_features(pl, laser, cfg)
    assert f.f_xy.shape == (300, 18) and f.f_z.shape == (300, 10)
    # F_xy: offsets to the 9 nearest laser points in BEV (Eq. 8).
    nn_l = _brute_knn(pl[:, :2].astype(np.float64), laser[:, :2].astype(np.float64), 9)
    want_xy = (laser[nn_l, :2] - pl[:, None, :2]).reshape(300, 18)
    np.testing.assert_allclose(f.f_xy, want_xy, atol=1e-5)
    # BEV confidence: max Gaussian kernel response over the nearby laser points.
    d_l = np.linalg.norm(pl[:, None, :2] - laser[None, :, :2], axis=-1)
    conf = np.exp(-(d_l**2) / (2 * 0.7**2)).max(axis=1)
    np.testing.assert_allclose(f.confidence, conf, atol=1e-5)
    # F_z: height differences to the 5 nearest other hat points and their confidences (Eq. 9).
    nn_p = _brute_knn(pl.astype(np.float64), pl.astype(np.float64), 6)[:, 1:]
    want_dz = pl[nn_p, 2] - pl[:, None, 2]
    np.testing.assert_allclose(f.f_z[:, :5], want_dz, atol=1e-5)
    np.testing.assert_allclose(f.f_z[:, 5:], conf[nn_p], atol=1e-5)


def test_confidence_kernel_values():
    laser = np.array([[10.0, 0.0, -0.5], [10.0, 5.0, -0.5]], np.float32)
    cfg = RefineConfig(sigma_m=0.5)
    c = bev_confidence(np.array([[10.0, 0.0], [10.5, 0.0], [30.0, 0.0]]), laser[:, :2], cfg)
    np.testing.assert_allclose(c, [1.0, np.exp(-0.25 / 0.5), 0.0], atol=1e-6)
    c_sum = bev_confidence(np.array([[10.0, 2.5]]), laser[:, :2], RefineConfig(sigma_m=2.0, confidence="sum"))
    np.testing.assert_allclose(c_sum, [2 * np.exp(-6.25 / 8.0)], atol=1e-6)


def test_untrained_is_identity_and_shapes(cloud):
    pl, laser = cloud
    model = RefineNet(RefineConfig(hidden_xy=(16,), hidden_z=(16,)))
    out = refine_points(model, pl, laser, laser_plane_z_m=-0.5)
    np.testing.assert_array_equal(out.points_velo, pl)
    assert out.points_velo.dtype == np.float32 and out.offsets.shape == (300, 3)


def test_empty_laser_scan_falls_back_to_identity(cloud):
    pl, _ = cloud
    model = RefineNet(RefineConfig())
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3)  # a non-identity network: the fallback must still be the identity
    out = refine_points(model, pl, np.zeros((0, 3), np.float32))
    np.testing.assert_array_equal(out.points_velo, pl)
    assert any("empty laser scan" in n for n in out.notes)
    empty = refine_points(model, np.zeros((0, 3), np.float32), np.zeros((5, 3), np.float32))
    assert empty.points_velo.shape == (0, 3)


def test_few_laser_points_are_padded(cloud):
    pl, laser = cloud
    cfg = RefineConfig(k_xy=9, self_features=False, feature_scale_m=1.0, feature_clip_m=1e6)
    f = compute_features(pl[:10], laser[:3], cfg)
    assert f.f_xy.shape == (10, 18) and np.isfinite(f.f_xy).all()
    assert any("padded" in n for n in f.notes)
    # the padding repeats the farthest of the three neighbours
    off = f.f_xy.reshape(10, 9, 2)
    np.testing.assert_allclose(off[:, 3:], np.repeat(off[:, 2:3], 6, axis=1))
    f1 = compute_features(pl[:1], laser, cfg)  # a single hat point has no hat neighbours
    assert np.isfinite(f1.f_z).all()


def test_loss_is_mean_squared_nn_distance_with_gradient():
    rng = np.random.default_rng(0)
    m = rng.uniform(-3, 3, size=(200, 3))
    q = rng.uniform(-3, 3, size=(50, 3))
    refined = torch.tensor(q, dtype=torch.float64, requires_grad=True)
    loss = refine_loss(refined, cKDTree(m), torch.tensor(m))
    d = np.linalg.norm(q[:, None] - m[None], axis=-1)
    j = d.argmin(1)
    assert loss.item() == pytest.approx(float((d.min(1) ** 2).mean()), rel=1e-9)
    loss.backward()
    np.testing.assert_allclose(refined.grad.numpy(), 2 * (q - m[j]) / 50, atol=1e-12)
    # truncation leaves out the points the map cannot supervise
    far = torch.tensor(np.r_[q, [[100.0, 0, 0]]], dtype=torch.float64)
    assert float(refine_loss(far, cKDTree(m), torch.tensor(m), max_dist_m=5.0)) == pytest.approx(loss.item())


def test_refinement_learns_to_remove_a_misalignment(one_thread):
    """A wall at x = 10 seen by the laser; hat PL_t puts it at x = 10.8 (misaligned). Trained
    with Eq. 12 against the wall (Map_t), F_refine must pull the points back onto it."""
    rng = np.random.default_rng(1)
    ys = np.linspace(-6, 6, 121)
    laser = np.c_[np.full_like(ys, 10.0), ys, np.full_like(ys, -0.5)].astype(np.float32)
    wall = np.c_[np.full(4000, 10.0), rng.uniform(-6, 6, 4000), rng.uniform(-1.7, 1.0, 4000)]
    hat = np.c_[np.full(1500, 10.8) + rng.normal(0, 0.05, 1500), rng.uniform(-5, 5, 1500),
                rng.uniform(-1.7, 1.0, 1500)].astype(np.float32)
    cfg = RefineConfig(hidden_xy=(32, 32), hidden_z=(16,))
    torch.manual_seed(0)
    model = RefineNet(cfg)
    f = compute_features(hat, laser, cfg, laser_plane_z_m=-0.5)
    fx, fz, p = torch.from_numpy(f.f_xy), torch.from_numpy(f.f_z), torch.from_numpy(hat)
    tree, mp = cKDTree(wall), torch.tensor(wall, dtype=torch.float32)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    before = float(refine_loss(p, tree, mp))
    for _ in range(150):
        opt.zero_grad()
        loss = refine_loss(model.refine(p, fx, fz), tree, mp)
        loss.backward()
        opt.step()
    out = refine_points(model, hat, laser, laser_plane_z_m=-0.5)
    err_after = np.abs(out.points_velo[:, 0] - 10.0).mean()
    assert before > 0.6
    assert err_after < 0.15, err_after


def test_coverage_term_is_zero_on_the_map_and_pulls_toward_uncovered_surfaces():
    """The reverse Chamfer half of train-refine's ``coverage_weight``: zero when the refined points
    are the map, positive when a map surface has no refined point near it, and its gradient moves
    the nearest refined points toward that surface."""
    from scipy.spatial import cKDTree

    from fusionmapping.train.refine import RefineFrame, coverage_loss

    rng = np.random.default_rng(0)
    wall = np.c_[np.full(200, 10.0), rng.uniform(-5, 5, 200), rng.uniform(-1, 1, 200)].astype(np.float32)
    far = wall + np.float32([5.0, 0.0, 0.0])                       # a second surface 5 m behind
    m = np.concatenate([wall, far])
    fr = RefineFrame(0, torch.zeros(0, 3), torch.zeros(0, dtype=torch.bool), torch.zeros(0, 1), torch.zeros(0, 1),
                     torch.from_numpy(m), cKDTree(m), None, np.arange(len(m)))
    on_map = torch.from_numpy(m.copy())
    assert float(coverage_loss(on_map, fr, np.random.default_rng(1))) < 1e-5     # cdist rounding only
    only_wall = torch.from_numpy(np.concatenate([wall, wall])).requires_grad_(True)
    loss = coverage_loss(only_wall, fr, np.random.default_rng(1))
    assert float(loss.detach()) > 5.0                               # half the map is 5 m from any point
    loss.backward()
    assert float(only_wall.grad[:, 0].min()) < 0.0                  # descent moves points toward x = 15 m
