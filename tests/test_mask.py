"""The 3D-Mask (paper Eq. 4-7) against exact ground truth: analytic walls, a ray-cast street,
and the synthetic sequences' dense depth and surface ids."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import pytest
from _sensor_scene import LIDAR_HEIGHT_M, kitti_calib, street, velo_pose

from fusionmapping.data.laser import LaserConfig, bin_angles_rad, extract_laser_scan, laser_config_for, laser_scan_from_polar
from fusionmapping.data.mask import MaskConfig, _rasterise, build_mask, build_mask_with_source
from fusionmapping.data.types import LaserScan
from fusionmapping.errors import ConfigError
from fusionmapping.geometry import invert_T, project, transform_points

PLANE_Z = -LIDAR_HEIGHT_M + 1.2
ANGLES = bin_angles_rad(LaserConfig()).astype(np.float64)


def wall_scan(x_m: float = 10.0, half_fov_deg: float = 60.0) -> LaserScan:
    """Planar scan of an infinite wall x = x_m (ranges exact at the bin centres)."""
    r = np.full(ANGLES.shape, np.inf)
    ok = np.abs(ANGLES) < math.radians(half_fov_deg)
    r[ok] = x_m / np.cos(ANGLES[ok])
    return laser_scan_from_polar(ANGLES, r, PLANE_Z, source="extracted")


def wall_depth(calib, x_m: float) -> np.ndarray:
    """Exact camera z-depth of the plane x_velo = x_m at every pixel."""
    W, H = calib.width, calib.height
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(calib.K).T
    T = invert_T(calib.T_cam2_velo)
    o, dv = T[:3, 3], d @ T[:3, :3].T
    return (x_m - o[0]) / dv[..., 0]


def test_wall_mask_depth_and_band_are_exact():
    calib = kitti_calib()
    scan = wall_scan(10.0)
    m = build_mask(scan, calib)
    assert m.depth_m.shape == (376, 1241) and m.depth_m.dtype == np.float32
    masked = m.depth_m > 0
    gt = wall_depth(calib, 10.0)
    rel = np.abs(m.depth_m[masked] - gt[masked]) / gt[masked]
    assert rel.max() < 1e-4
    # the band: rows between the projected upper (z + 0.8) and lower (z - 1.2) boundary
    for u in (100, 620, 1100):
        rows = np.flatnonzero(masked[:, u])
        assert len(rows) > 0 and np.all(np.diff(rows) == 1), "one contiguous run per column"
        # the boundary points of the wall under this column
        uc = (u - calib.K[0, 2]) / calib.K[0, 0]        # x/z in the camera
        p = transform_points(invert_T(calib.T_cam2_velo), np.array([[uc * 10.0, 0.0, 10.0]]))[0]
        y = p[1] * 10.0 / p[0]                           # where that ray meets x = 10 (approx.)
        ends = np.array([[10.0, y, PLANE_Z + 0.8], [10.0, y, PLANE_Z - 1.2]])
        uv, _, _ = project(calib.K, transform_points(calib.T_cam2_velo, ends))
        assert rows[0] == pytest.approx(math.ceil(uv[0, 1]), abs=1)
        assert rows[-1] == pytest.approx(math.floor(uv[1, 1]), abs=1)
    # every column the wall spans is masked: no gaps between laser points
    cols = np.flatnonzero(masked.any(axis=0))
    assert cols[0] == 0 and cols[-1] == 1240 and len(cols) == 1241
    # boundaries per laser point
    assert m.lower_velo.shape == m.upper_velo.shape == (scan.num_hits, 3)
    np.testing.assert_allclose(m.upper_velo[:, 2] - m.lower_velo[:, 2], 2.0, atol=1e-5)
    front = m.segment_id >= 0
    assert np.isfinite(m.lower_uv[front]).all() and np.isnan(m.lower_uv[~front]).all()


def test_range_jump_splits_surfaces():
    calib = kitti_calib()
    r = np.full(ANGLES.shape, np.inf)
    near = np.abs(ANGLES) < math.radians(5)
    far = (np.abs(ANGLES) >= math.radians(5)) & (np.abs(ANGLES) < math.radians(40))
    r[near] = 5.0 / np.cos(ANGLES[near])
    r[far] = 15.0 / np.cos(ANGLES[far])
    m = build_mask(laser_scan_from_polar(ANGLES, r, PLANE_Z), calib)
    d = m.depth_m[m.depth_m > 0]
    assert ((d > 5.3) & (d < 14.5)).sum() == 0, "no band interpolated across the depth jump"
    assert len(np.unique(m.segment_id[m.segment_id >= 0])) == 3
    # a single point still covers its bin
    r1 = np.full(ANGLES.shape, np.inf)
    r1[np.argmin(np.abs(ANGLES))] = 8.0
    m1 = build_mask(laser_scan_from_polar(ANGLES, r1, PLANE_Z), calib)
    width = np.flatnonzero(m1.depth_m.any(axis=0))
    bin_px = calib.K[0, 0] * math.radians(0.25)
    assert len(width) == pytest.approx(bin_px, abs=2)


def test_see_through_returns_are_drawn_at_the_near_object():
    """A car 10 m ahead seen through its windows: 2 far returns (0.13 m at 10 m) between returns
    on the car. With see_through_m = 0.3 m the mask draws them at the car's depth, not the far
    wall's; the paper's mask (the default, 0) and an opening wider than see_through_m keep them
    where they are."""
    calib = kitti_calib()
    r = np.full(ANGLES.shape, np.inf)
    wall = np.abs(ANGLES) < math.radians(20)
    r[wall] = 30.0 / np.cos(ANGLES[wall])                      # a far wall x = 30 m ...
    c = int(np.argmin(np.abs(ANGLES)))
    car = np.arange(c - 6, c + 6)
    r[car] = 10.0 / np.cos(ANGLES[car])                        # ... a car's rear x = 10 m ...
    window = np.array([c - 1, c])
    r[window] = 30.0 / np.cos(ANGLES[window])                  # ... seen through for two bins
    scan = laser_scan_from_polar(ANGLES, r, PLANE_Z, source="extracted")
    rows = np.flatnonzero(scan.valid)
    moved = np.isin(rows, window)
    # the window's columns: where the paper's mask draws the far wall inside the car's extent
    paper = build_mask(scan, calib)
    filled = build_mask(scan, calib, MaskConfig(see_through_m=0.3))
    uv, _, _ = project(calib.K, transform_points(calib.T_cam2_velo, scan.points_velo[np.isin(rows, car)].astype(np.float64)))
    row = int(np.round(uv[0, 1]))
    inside = np.arange(int(np.ceil(uv[:, 0].min())), int(np.floor(uv[:, 0].max())) + 1)
    cols = inside[paper.depth_m[row, inside] > 25.0]
    assert len(cols) >= 3
    np.testing.assert_allclose(filled.depth_m[row, inside], wall_depth(calib, 10.0)[row, inside], rtol=1e-3)
    np.testing.assert_array_equal(filled.see_through, moved)
    assert not paper.see_through.any()
    # the car's band is one segment now, its boundaries at the car
    assert len(np.unique(filled.segment_id[np.isin(rows, car)])) == 1
    np.testing.assert_allclose(np.hypot(*filled.lower_velo[moved, :2].T), 10.0 / np.cos(ANGLES[window]), rtol=1e-4)
    # outside the car's columns it is the paper's mask to the last bit
    other = np.ones(calib.width, dtype=bool)
    other[inside.min() - 10:inside.max() + 11] = False
    np.testing.assert_array_equal(filled.depth_m[:, other], paper.depth_m[:, other])
    # an opening of 0.13 m is kept where see_through_m is 0.1 m
    kept = build_mask(scan, calib, MaskConfig(see_through_m=0.1))
    np.testing.assert_array_equal(kept.depth_m, paper.depth_m)


def test_nearest_surface_wins_where_bands_overlap():
    calib = kitti_calib(320, 96)
    K = calib.K
    def band(u0, u1, z, half_h):     # camera-frame vertices of a fronto-parallel band
        x = (np.array([u0, u1]) - K[0, 2]) / K[0, 0] * z
        c = np.c_[x, np.zeros(2), np.full(2, z)]
        lo, up = c.copy(), c.copy()
        lo[:, 1] += half_h
        up[:, 1] -= half_h
        return c, lo, up
    a, b = band(40, 200, 10.0, 3.0), band(100, 260, 4.0, 0.6)      # far & tall, near & short
    cam_c, cam_l, cam_u = (np.concatenate([a[k], b[k]]) for k in range(3))
    pair_ok = np.array([True, False, True])
    depth, src = _rasterise(cam_c, cam_l, cam_u, np.array([0, 1, 2, 3]), pair_ok, calib, want_source=True)
    overlap = depth[:, 100:201]
    both = overlap > 0
    rows_near = np.abs(np.arange(96) - K[1, 2]) <= 0.6 * K[1, 1] / 4.0 - 1
    assert np.all(overlap[rows_near] == np.float32(4.0))
    assert np.all(np.isin(overlap[both], [np.float32(4.0), np.float32(10.0)]))
    assert (depth[:, 40:100][depth[:, 40:100] > 0] == np.float32(10.0)).all()
    assert set(np.unique(src[depth == np.float32(4.0)])) <= {2, 3}


def test_empty_and_behind_scans_give_zero_masks(caplog):
    calib = kitti_calib()
    empty = laser_scan_from_polar(ANGLES, np.full(ANGLES.shape, np.inf), PLANE_Z)
    with caplog.at_level(logging.WARNING, logger="fusionmapping.data.mask"):
        m = build_mask(empty, calib)
    assert m.depth_m.shape == (376, 1241) and not m.depth_m.any()
    assert m.diagnostics and "empty" in m.diagnostics[0]
    assert "empty" in caplog.text
    r = np.full(ANGLES.shape, np.inf)
    behind = np.abs(ANGLES) > math.radians(120)
    r[behind] = 6.0
    m2 = build_mask(laser_scan_from_polar(ANGLES, r, PLANE_Z), calib)
    assert not m2.depth_m.any() and "front of the camera" in m2.diagnostics[0]
    assert (m2.segment_id == -1).all() and np.isnan(m2.lower_uv).all()


def test_config_is_validated():
    with pytest.raises(ConfigError):
        MaskConfig(below_m=-1.0)
    with pytest.raises(ConfigError):
        MaskConfig(max_gap_deg=0.0)
    with pytest.raises(ConfigError):
        MaskConfig(see_through_m=-0.1)


def test_boundaries_follow_the_config():
    calib = kitti_calib()
    scan = wall_scan(10.0)
    tall = build_mask(scan, calib, MaskConfig(below_m=1.2, above_m=2.0))
    base = build_mask(scan, calib)
    assert (tall.depth_m > 0).sum() > 1.4 * (base.depth_m > 0).sum()
    np.testing.assert_allclose(tall.upper_velo[:, 2], PLANE_Z + 2.0, atol=1e-5)


@pytest.fixture(scope="module")
def street_frame():
    world = street(seed=5)
    T = velo_pose(25.0, yaw=0.05)
    calib = kitti_calib()
    depth, ids = world.camera(T @ invert_T(calib.T_cam2_velo), calib)
    scan = extract_laser_scan(world.lidar(T))
    truth, laser_ids = world.planar(T, PLANE_Z, scan.angles_rad.astype(np.float64))
    return calib, scan, depth, ids, laser_ids


def test_mask_matches_raycast_depth_on_the_laser_surface(street_frame):
    calib, scan, depth, ids, laser_ids = street_frame
    m, src = build_mask_with_source(scan, calib)
    masked = (m.depth_m > 0) & (depth > 0)
    pt_ids = laser_ids[scan.valid]
    same = masked & (src >= 0) & (pt_ids[np.maximum(src, 0)] == ids)
    assert same.sum() > 0.5 * masked.sum()
    rel = np.abs(m.depth_m[same] - depth[same]) / depth[same]
    assert np.median(rel) < 0.02
    assert m.coverage > 0.05


def test_mask_speed_full_resolution(street_frame):
    calib, scan, *_ = street_frame
    build_mask(scan, calib)
    times = []
    for _ in range(15):
        t0 = time.perf_counter()
        build_mask(scan, calib)
        times.append(time.perf_counter() - t0)
    # the bound leaves room for a loaded machine
    assert np.median(times) < 0.03, f"median {1e3 * np.median(times):.1f} ms"


# ---- synthetic sequences --------------------------------------------------------------------

@pytest.fixture(scope="module")
def synth_urban(synth_sequence):
    from fusionmapping.data import open_sequence
    from fusionmapping.data.synth import KITTI_HEIGHT, KITTI_WIDTH

    return open_sequence(*synth_sequence("urban", 2, seed=1, width=KITTI_WIDTH, height=KITTI_HEIGHT))


def test_mask_matches_synthetic_dense_depth(synth_urban):
    seq = synth_urban
    rel_same, wrong = [], []
    for i in range(len(seq)):
        f = seq[i]
        scan, surface_of_bin = f.gt_laser, f.extras["gt_laser_surface_id"]
        m, src = build_mask_with_source(scan, seq.calib)
        masked = (m.depth_m > 0) & (f.gt_depth_m > 0)
        pt_surface = surface_of_bin[scan.valid]
        same = masked & (src >= 0) & (pt_surface[np.maximum(src, 0)] == f.gt_surface_id)
        rel = np.abs(m.depth_m - f.gt_depth_m) / np.maximum(f.gt_depth_m, 1e-6)
        rel_same.append(rel[same])
        wrong.append(float((rel[masked] > 0.1).mean()))
        # the mask of the extracted scan sits on the same surfaces
        ext = build_mask(extract_laser_scan(f.points_velo, laser_config_for(seq)), seq.calib)
        both = (ext.depth_m > 0) & (m.depth_m > 0)
        assert np.median(np.abs(ext.depth_m[both] - m.depth_m[both]) / m.depth_m[both]) < 0.02
    r = np.concatenate(rel_same)
    assert len(r) > 10_000
    assert np.median(r) < 0.02, f"median rel err {np.median(r):.4f}"
    assert np.mean(wrong) < 0.5     # the long tails (ground, overhangs) are a minority
