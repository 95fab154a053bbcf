"""Neighbour searches of the per-frame hot path: pykdtree wrapper, organised-grid kNN, the
in-view crop of Map_t, and the OpenCV plane-fit residual against a scipy reference."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from fusionmapping.data.types import Calibration
from fusionmapping.evaluation.diagnostics import crop_map_to_view, plane_residual
from fusionmapping.geometry import project, transform_points
from fusionmapping.knn import KnnIndex, grid_neighbours
from fusionmapping.models.refine import RefineConfig


def test_knn_index_matches_ckdtree_and_pads():
    rng = np.random.default_rng(0)
    ref = rng.uniform(-20, 20, (5000, 3))
    q = rng.uniform(-25, 25, (700, 3))
    d, i = KnnIndex(ref).query(q, 4)
    d_ref, i_ref = cKDTree(ref).query(q, 4)
    np.testing.assert_allclose(d, d_ref, rtol=1e-5, atol=1e-4)
    assert (i == i_ref).mean() > 0.999          # float32 ties aside, the same neighbours
    # fewer points than k: the missing columns repeat the farthest neighbour found
    d3, i3 = KnnIndex(ref[:3]).query(q[:5], 5)
    assert i3.shape == (5, 5) and i3.max() < 3
    np.testing.assert_array_equal(i3[:, 3:], i3[:, 2:3].repeat(2, axis=1))
    np.testing.assert_array_equal(d3[:, 3:], d3[:, 2:3].repeat(2, axis=1))
    with pytest.raises(ValueError, match="non-empty"):
        KnnIndex(np.zeros((0, 3)))


def _window_brute_force(pts, uv, stride, k, radius):
    g = uv // stride
    out = []
    for i in range(len(pts)):
        w = np.flatnonzero((np.abs(g[:, 0] - g[i, 0]) <= radius) & (np.abs(g[:, 1] - g[i, 1]) <= radius))
        w = w[w != i]
        out.append(w[np.argsort(np.linalg.norm(pts[w] - pts[i], axis=1), kind="stable")[:k]])
    return out


def test_grid_neighbours_are_the_k_nearest_of_the_window():
    rng = np.random.default_rng(1)
    stride = 3
    vv, uu = np.mgrid[0:30 * stride:stride, 0:40 * stride:stride]
    keep = rng.random(vv.shape) > 0.15                   # holes: pixels without depth
    uv = np.stack([uu[keep], vv[keep]], axis=1)
    pts = rng.normal(size=(len(uv), 3)).astype(np.float32)
    idx = grid_neighbours(pts, uv, stride, k=9, radius=2)
    want = _window_brute_force(pts, uv, stride, 9, 2)
    for i in range(len(pts)):
        w = want[i]
        assert set(idx[i, :len(w)]) == set(w)
        assert i not in idx[i] or len(w) == 0
        dist = np.linalg.norm(pts[idx[i]] - pts[i], axis=1)
        assert np.all(np.diff(dist) >= -1e-6)             # nearest first
        if len(w) < 9:                                   # padded with the farthest one found
            assert np.all(idx[i, len(w):] == (idx[i, len(w) - 1] if len(w) else i))


def test_grid_neighbours_equal_exact_knn_on_a_smooth_surface():
    """On a surface seen from the camera (no occlusion) the grid search finds the exact kNN."""
    stride = 2
    vv, uu = np.mgrid[0:60:stride, 0:80:stride]
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
    pts = np.stack([uu.ravel() * 0.05, vv.ravel() * 0.05, 0.01 * np.sin(uu.ravel() * 0.1)], axis=1)
    idx = grid_neighbours(pts, uv, stride, k=8, radius=2)
    _, exact = cKDTree(pts).query(pts, 9)
    interior = (uu.ravel() >= 2 * stride) & (uu.ravel() < 80 - 2 * stride) & (vv.ravel() >= 2 * stride) & (
        vv.ravel() < 60 - 2 * stride)
    d_grid = np.linalg.norm(pts[idx] - pts[:, None], axis=2)
    d_exact = np.linalg.norm(pts[exact[:, 1:]] - pts[:, None], axis=2)
    np.testing.assert_allclose(d_grid[interior], d_exact[interior], atol=1e-6)  # float32 distances


def test_old_refine_checkpoints_keep_the_kdtree():
    assert RefineConfig.from_dict({"k_xy": 9}).neighbours == "kdtree"
    assert RefineConfig.from_dict(RefineConfig().to_dict()).neighbours == "grid"


def _calib() -> Calibration:
    K = np.array([[700.0, 0, 620], [0, 700.0, 185], [0, 0, 1]])
    T_cam_velo = np.array([[0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27], [0, 0, 0, 1]], float)
    return Calibration(K=K, T_cam2_velo=T_cam_velo, image_size=(1240, 370))


def test_crop_map_to_view_keeps_exactly_the_widened_frustum():
    calib = _calib()
    rng = np.random.default_rng(2)
    pts = rng.uniform([-60, -60, -3], [90, 60, 4], (20000, 3))
    margin = 50.0
    kept = crop_map_to_view(pts, calib, margin_px=margin, max_depth_m=80.0)
    cam = transform_points(calib.T_cam2_velo, pts)
    uv, z, valid = project(calib.K, cam)
    far = 80.0 * (1 + margin / calib.K[0, 0])
    inside = (valid & (uv[:, 0] >= -margin) & (uv[:, 0] <= calib.width + margin) & (uv[:, 1] >= -margin)
              & (uv[:, 1] <= calib.height + margin) & (z <= far))
    # float32 rounding may flip points within micrometres of a frustum side; none are that close here
    assert len(kept) == inside.sum()
    np.testing.assert_allclose(np.sort(kept[:, 0]), np.sort(pts[inside, 0]), atol=1e-4)


def _plane_residual_scipy(depth_m: np.ndarray, window_px: int) -> np.ndarray:
    """The float64 scipy.ndimage form of the same closed-form plane fit (reference)."""
    d = depth_m.astype(np.float64)
    inv = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
    r = window_px // 2
    offs = np.arange(-r, r + 1, dtype=np.float64)
    m2 = np.mean(offs**2)
    mean = ndimage.uniform_filter(inv, window_px, mode="reflect")
    mean_sq = ndimage.uniform_filter(inv * inv, window_px, mode="reflect")
    w = offs / window_px
    su = ndimage.uniform_filter1d(ndimage.correlate1d(inv, w, axis=1, mode="reflect"), window_px, axis=0, mode="reflect")
    sv = ndimage.uniform_filter1d(ndimage.correlate1d(inv, w, axis=0, mode="reflect"), window_px, axis=1, mode="reflect")
    var = np.maximum(mean_sq - mean**2 - (su**2 + sv**2) / m2, 0.0)
    return np.where(mean > 1e-9, np.sqrt(var) / np.maximum(mean, 1e-9), 0.0)


@pytest.mark.parametrize("window", [5, 9, 17])
def test_opencv_plane_residual_matches_the_scipy_reference(window):
    rng = np.random.default_rng(3)
    v, u = np.mgrid[0:120, 0:300].astype(np.float64)
    depth = 8.0 + 0.02 * u + 0.05 * v                     # a slanted plane ...
    depth[40:80, 100:180] = 3.0 + rng.uniform(0, 0.2)      # ... an object in front ...
    depth[:10] = 0.0                                       # ... and sky
    depth += rng.normal(0, 0.01, depth.shape)
    depth[:10] = 0.0
    got, want = plane_residual(depth, window), _plane_residual_scipy(depth, window)
    # float32 rounding of mean(I^2) - mean(I)^2: below 5 % of the default band threshold (0.02)
    np.testing.assert_allclose(got, want, atol=1e-3)
    assert got.max() > 0.05                                # the object's outline is found
