"""The 2D laser scan L_t cut out of a 3D scan, checked against a ray-cast planar scanner
(exact ground truth), the synthetic sequences' native planar laser, and real KITTI scans."""

from __future__ import annotations

import logging
import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from _sensor_scene import LIDAR_HEIGHT_M, kitti_calib, street, velo_pose

from fusionmapping.data.laser import (
    LaserConfig,
    bin_angles_rad,
    extract_laser_scan,
    fit_ground_plane_velo,
    fit_ground_z_velo,
    laser_config_for,
    laser_scan_from_polar,
)
from fusionmapping.errors import ConfigError

KITTI_REAL = Path(os.environ.get("FM_KITTI_REAL") or Path(__file__).resolve().parents[1].parent / "shared" / "kitti-real")
RAW_DRIVE = "2011_09_26_drive_unknown_sync"

PLANE_Z = -LIDAR_HEIGHT_M + 1.2


@pytest.fixture(scope="module")
def world():
    return street(seed=3)


@pytest.fixture(scope="module")
def scan_and_truth(world):
    T = velo_pose(20.0)
    pts = world.lidar(T)
    cfg = LaserConfig()
    scan = extract_laser_scan(pts, cfg)
    truth, _ = world.planar(T, PLANE_Z, scan.angles_rad.astype(np.float64))
    return pts, scan, truth


def test_bins_tile_the_field_of_view():
    a = bin_angles_rad(LaserConfig())
    assert len(a) == 1440
    assert a[0] == pytest.approx(-math.pi + math.radians(0.125), abs=1e-6)
    assert np.allclose(np.diff(a), math.radians(0.25), atol=1e-6)
    front = bin_angles_rad(LaserConfig(fov_deg=270.0))
    assert len(front) == 1080
    assert front.min() > -math.radians(135.0) and front.max() < math.radians(135.0)


def test_extracted_scan_matches_raycast_planar_laser(scan_and_truth):
    _, scan, truth = scan_and_truth
    assert scan.source == "extracted"
    assert scan.plane_z_velo_m == pytest.approx(PLANE_Z)
    both = scan.valid & np.isfinite(truth)
    assert both.sum() > 0.6 * np.isfinite(truth).sum()
    err = np.abs(scan.ranges_m[both] - truth[both])
    assert np.median(err) < 0.05
    # hits are where the bins say they are
    v = scan.valid
    assert len(scan.points_velo) == v.sum()
    np.testing.assert_allclose(np.hypot(scan.points_velo[:, 0], scan.points_velo[:, 1]), scan.ranges_m[v], rtol=1e-5)
    az = np.arctan2(scan.points_velo[:, 1], scan.points_velo[:, 0])
    dang = np.angle(np.exp(1j * (az - scan.angles_rad[v])))
    assert np.abs(dang).max() <= math.radians(0.125) + 1e-5
    assert np.all(scan.points_velo[:, 2] == np.float32(PLANE_Z))


def test_nearest_return_per_bin():
    a = math.radians(10.0)
    pts = np.array([[8.0 * math.cos(a), 8.0 * math.sin(a), PLANE_Z],
                    [5.0 * math.cos(a), 5.0 * math.sin(a), PLANE_Z + 0.05],
                    [9.0 * math.cos(a), 9.0 * math.sin(a), PLANE_Z - 0.05],
                    [4.0 * math.cos(a), 4.0 * math.sin(a), PLANE_Z + 0.5]])   # outside the band
    scan = extract_laser_scan(pts)
    assert scan.num_hits == 1
    assert scan.ranges_m[scan.valid][0] == pytest.approx(5.0, abs=1e-5)
    # a return at the plane's own height beats a nearer one at the band's edge (a sill, say)
    edge = np.array([[4.0 * math.cos(a), 4.0 * math.sin(a), PLANE_Z - 0.08],
                     [6.0 * math.cos(a), 6.0 * math.sin(a), PLANE_Z + 0.01]])
    assert extract_laser_scan(edge).ranges_m[extract_laser_scan(edge).valid][0] == pytest.approx(6.0, abs=1e-5)
    whole_band = extract_laser_scan(edge, LaserConfig(core_m=None))
    assert whole_band.ranges_m[whole_band.valid][0] == pytest.approx(4.0, abs=1e-5)


def test_non_finite_points_are_dropped(scan_and_truth):
    pts, scan, _ = scan_and_truth
    bad = np.array([[np.nan, 1.0, PLANE_Z, 0], [np.inf, 0.0, PLANE_Z, 0], [3.0, -np.inf, PLANE_Z, 0],
                    [2.0, 1.0, np.nan, 0], [np.nan, np.nan, np.nan, 0]], dtype=np.float32)
    rng = np.random.default_rng(0)
    dirty = np.concatenate([pts, bad])[rng.permutation(len(pts) + len(bad))]
    again = extract_laser_scan(dirty)
    np.testing.assert_array_equal(again.ranges_m, scan.ranges_m)
    assert np.isfinite(again.points_velo).all()


def test_empty_band_gives_empty_scan_and_a_warning(caplog):
    ground_only = np.array([[x, y, -LIDAR_HEIGHT_M] for x in range(2, 20) for y in range(-5, 5)], dtype=np.float32)
    with caplog.at_level(logging.WARNING, logger="fusionmapping.data.laser"):
        scan = extract_laser_scan(ground_only)
    assert scan.num_hits == 0 and len(scan.points_velo) == 0
    assert len(scan.ranges_m) == 1440 and np.isinf(scan.ranges_m).all()
    assert "no points" in caplog.text
    assert extract_laser_scan(np.zeros((0, 4), np.float32)).num_hits == 0


def test_front_scanner_sees_nothing_behind(world):
    pts = world.lidar(velo_pose(20.0))
    scan = extract_laser_scan(pts, LaserConfig(fov_deg=270.0))
    assert scan.num_hits > 500
    az = np.arctan2(scan.points_velo[:, 1], scan.points_velo[:, 0])
    assert np.abs(az).max() <= math.radians(135.0) + 1e-6


def test_ground_plane_fit(world):
    # a sensor 1.5 m up instead of 1.73 m: the fitted plane must follow it
    T = velo_pose(30.0)
    T[2, 3] = 1.5
    pts = world.lidar(T)
    z = fit_ground_z_velo(pts)
    assert z == pytest.approx(-1.5, abs=0.02)
    scan = extract_laser_scan(pts, LaserConfig(ground_z_velo_m=None))
    assert scan.plane_z_velo_m == pytest.approx(-0.3, abs=0.02)
    truth, _ = world.planar(T, scan.plane_z_velo_m, scan.angles_rad.astype(np.float64))
    both = scan.valid & np.isfinite(truth)
    assert np.median(np.abs(scan.ranges_m[both] - truth[both])) < 0.05
    # only vertical surfaces (the building fronts): no ground plane, an empty scan, no crash
    walls = pts[np.abs(pts[:, 1]) > 9.6]
    assert extract_laser_scan(walls, LaserConfig(ground_z_velo_m=None)).num_hits == 0


def test_ground_plane_fit_follows_a_pitched_sensor(world):
    # a sensor pitched nose-down by 0.6 degrees and rolled by 0.3: in its own frame the road ahead
    # rises, z = z_m + slope_x x + slope_y y, with the plane the world's z = 0 moved into that frame
    T = velo_pose(30.0)
    pitch, roll = math.radians(0.6), math.radians(0.3)
    Ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]])
    T[:3, :3] = Ry @ Rx
    n = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])           # the world's up in the sensor frame
    d = -T[2, 3]                                          # n . p = d on the ground (world z = 0)
    plane = fit_ground_plane_velo(world.lidar(T))
    assert plane.slope_x == pytest.approx(-n[0] / n[2], abs=1e-3)
    assert plane.slope_y == pytest.approx(-n[1] / n[2], abs=1e-3)
    assert plane.z_m == pytest.approx(d / n[2], abs=0.02)
    assert abs(plane.slope_x) > 0.008                     # the pitch is visible at all


def test_config_is_validated():
    with pytest.raises(ConfigError):
        LaserConfig(resolution_deg=0.0)
    with pytest.raises(ConfigError):
        LaserConfig(fov_deg=400.0)
    with pytest.raises(ConfigError):
        LaserConfig(min_range_m=5.0, max_range_m=1.0)
    with pytest.raises(ConfigError):
        LaserConfig(band_m=0.1, core_m=0.2)


def test_polar_scan_round_trip():
    a = bin_angles_rad(LaserConfig())
    r = np.full(a.shape, np.inf, np.float32)
    r[100:200] = 7.5
    r[300] = 0.0        # a zero range is no return
    scan = laser_scan_from_polar(a, r, -0.53)
    assert scan.num_hits == 100 and scan.source == "native"
    np.testing.assert_allclose(np.hypot(scan.points_velo[:, 0], scan.points_velo[:, 1]), 7.5, rtol=1e-6)


# ---- synthetic sequences (fusionmapping.data.synth) -------------------------------------------

@pytest.mark.parametrize("scene", [("urban", 24), ("indoor", 40)])
def test_extracted_scan_matches_native_planar_laser(scene, synth_sequence):
    from fusionmapping.data import open_sequence

    seq = open_sequence(*synth_sequence(*scene))
    cfg = laser_config_for(seq)
    assert cfg.ground_z_velo_m == -seq.synth_meta["lidar_height_m"]
    errs = []
    for i in range(0, len(seq), 4):
        f = seq[i]
        native = f.gt_laser
        assert native is not None and native.source == "native"
        ext = extract_laser_scan(f.points_velo, cfg)
        assert ext.plane_z_velo_m == pytest.approx(native.plane_z_velo_m, abs=1e-6)
        # same bins? match by angle
        j = np.searchsorted(native.angles_rad, ext.angles_rad).clip(0, len(native.angles_rad) - 1)
        assert np.allclose(native.angles_rad[j], ext.angles_rad, atol=1e-4)
        both = ext.valid & native.valid[j]
        assert both.sum() > 0.5 * native.num_hits, (i, both.sum(), native.num_hits)
        errs.append(np.abs(ext.ranges_m[both] - native.ranges_m[j][both]))
    e = np.concatenate(errs)
    assert np.median(e) < 0.05, f"median {np.median(e):.3f} m, p95 {np.percentile(e, 95):.3f} m"


# ---- real KITTI --------------------------------------------------------------------------------

@pytest.mark.kitti
@pytest.mark.skipif(not (KITTI_REAL / "raw" / "2011_09_26").is_dir(), reason=f"real KITTI raw drive not found at {KITTI_REAL}")
def test_real_kitti_scans_are_plausible_on_every_frame():
    from fusionmapping.data import open_sequence

    seq = open_sequence(KITTI_REAL / "raw", RAW_DRIVE)
    assert len(seq) == 78
    cfg = LaserConfig()
    for i in range(len(seq)):
        scan = extract_laser_scan(seq.load_points(i), cfg)
        r = scan.ranges_m[scan.valid]
        # a street under an overpass: most bins see something, at street-scale ranges
        assert scan.num_hits > 0.5 * len(scan.ranges_m), (i, scan.num_hits)
        assert 1.0 < r.min() and r.max() < 100.0 and 2.0 < np.median(r) < 30.0, (i, r.min(), np.median(r))
        front = np.abs(scan.angles_rad[scan.valid]) < math.radians(45)
        assert front.sum() > 100, (i, front.sum())
    # frame 77 is partial (no near-range returns) but still a full planar scan
    last = extract_laser_scan(seq.load_points(77), replace(cfg, ground_z_velo_m=None))
    assert last.plane_z_velo_m == pytest.approx(-0.53, abs=0.1)
    assert last.num_hits > 700


def test_laser_only_depth_puts_the_ground_on_the_sloped_plane():
    """Without a laser return every pixel below the horizon sees the ground: lifted back into the
    LiDAR frame at the laser-only depth, it lies on the platform's plane, slopes included."""
    from fusionmapping.data.laser import GroundPlane
    from fusionmapping.data.laser_prior import laser_only_depth
    from fusionmapping.pipeline import lift_pixels

    calib = kitti_calib()
    for ground in (GroundPlane(-1.73), GroundPlane(-1.73, 0.0091, 0.0056), GroundPlane(-1.6, -0.02, 0.01)):
        depth = laser_only_depth(np.zeros((calib.height, calib.width), np.float32), calib, ground, max_depth_m=80.0)
        v, u = np.nonzero(depth < 79.0)
        assert len(v) > 0.3 * depth.size                 # the lower part of the image
        p = lift_pixels(np.stack([u, v], axis=1), depth[v, u], calib)
        np.testing.assert_allclose(p[:, 2], ground.z_at(p), atol=1e-4 * np.abs(p[:, 0]).max())
    # a slope moves the far road: where the road rises ahead it is seen nearer
    flat = laser_only_depth(np.zeros((calib.height, calib.width), np.float32), calib, GroundPlane(-1.73))
    up = laser_only_depth(np.zeros((calib.height, calib.width), np.float32), calib, GroundPlane(-1.73, 0.01))
    assert (up[300, 620] < flat[300, 620]) and (up[200, 620] < 0.8 * flat[200, 620])


def test_laser_only_depth_fills_a_gap_in_the_mask_from_its_farther_side():
    """Columns the 3D-Mask misses (a range jump at an object's edge, glass, open space) take the
    farther of the nearest masked columns on either side; beyond the outermost one, its wall."""
    from fusionmapping.data.laser import GroundPlane
    from fusionmapping.data.laser_prior import laser_only_depth

    calib = kitti_calib()
    mask = np.zeros((calib.height, calib.width), np.float32)
    mask[150:200, 100:400] = 6.0                     # a near car
    mask[170:190, 500:900] = 25.0                    # a wall behind a gap
    mask[150:200, 1000:1100] = 9.0                   # another car, then nothing to the right
    depth = laser_only_depth(mask, calib, GroundPlane(-1.73), max_depth_m=80.0)
    top = depth[10]                                  # above the horizon: only walls are met
    np.testing.assert_array_equal(top[:400], 6.0)    # left of the first masked column: its wall
    np.testing.assert_array_equal(top[400:500], 25.0)
    np.testing.assert_array_equal(top[900:1000], 25.0)
    np.testing.assert_array_equal(top[1100:], 9.0)
    assert (depth[mask > 0] == mask[mask > 0]).all()
