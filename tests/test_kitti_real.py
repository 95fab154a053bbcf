"""Readers on real KITTI data (../shared/kitti-real, see its README): the 78-frame raw drive
and the three object-benchmark frames. Each scan is projected into its image with the
sequence's calibration and checked against what the geometry of the car says, and against the
object benchmark's hand-labelled 3D and 2D boxes.

Skipped when the folder is absent; set FM_KITTI_REAL to point elsewhere.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from kitti_fixtures import SEQ03_CALIB, SEQ03_SIZE, write_odometry

from fusionmapping import cli
from fusionmapping.data import open_sequence
from fusionmapping.geometry import invert_T, project, transform_points

KITTI_REAL = Path(os.environ.get("FM_KITTI_REAL") or Path(__file__).resolve().parents[1].parent / "shared" / "kitti-real")
RAW_ROOT = KITTI_REAL / "raw"
RAW_DRIVE = "2011_09_26_drive_unknown_sync"
OBJECT_ROOT = KITTI_REAL / "object"

pytestmark = [
    pytest.mark.kitti,
    pytest.mark.skipif(not (RAW_ROOT / "2011_09_26").is_dir() or not (OBJECT_ROOT / "training").is_dir(),
                       reason=f"real KITTI frames not found at {KITTI_REAL} (set FM_KITTI_REAL)"),
]

CAMERA_AHEAD_OF_LIDAR_M = 0.27
"""KITTI set-up (Geiger et al. 2013, Fig. 3): the cameras sit 0.27 m in front of the Velodyne."""


def _frustum_points(points: np.ndarray, calib, margin_deg: float = 3.0, min_x_m: float = 5.0) -> np.ndarray:
    """Points well inside the camera's field of view, judged in the Velodyne frame by azimuth
    and elevation only (no calibration beyond the nominal FOV from K)."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    half_h = np.arctan2(calib.width / 2, calib.K[0, 0]) - np.radians(margin_deg)
    half_v = np.arctan2(calib.height / 2, calib.K[1, 1]) - np.radians(margin_deg)
    az = np.arctan2(y, x)
    el = np.arctan2(z, np.hypot(x, y))
    return points[(x > min_x_m) & (np.abs(az) < half_h) & (np.abs(el) < half_v)]


def _inside_image(uv: np.ndarray, valid: np.ndarray, calib) -> np.ndarray:
    return valid & (uv[:, 0] >= 0) & (uv[:, 0] < calib.width) & (uv[:, 1] >= 0) & (uv[:, 1] < calib.height)


@pytest.fixture(scope="module")
def raw_stats():
    """One pass over all 78 raw frames: per-frame projection statistics."""
    seq = open_sequence(RAW_ROOT, RAW_DRIVE)
    c = seq.calib
    stats = []
    for f in seq:
        p = f.points_velo
        fwd = _frustum_points(p, c)
        uv, _, valid = project(c.K, transform_points(c.T_cam2_velo, fwd[:, :3]))
        ahead = p[(p[:, 0] > 3) & (np.abs(p[:, 1]) < 1.0) & (np.abs(p[:, 2]) < 1.8)]
        z_cam = transform_points(c.T_cam2_velo, ahead[:, :3])[:, 2]
        behind = p[p[:, 0] < -1.0]
        ground = fwd[fwd[:, 2] < -1.4]
        uv_g, _, _ = project(c.K, transform_points(c.T_cam2_velo, ground[:, :3]))
        lead = p[(p[:, 0] > 2) & (np.abs(p[:, 1]) < 0.8) & (p[:, 2] > -1.3) & (p[:, 2] < 0.3)]
        stats.append({
            "name": f.name,
            "image_shape": f.image.shape,
            "image_mean": float(f.image.mean()),
            "num_points": len(p),
            "inside_fraction": float(_inside_image(uv, valid, c).mean()),
            "num_forward": len(fwd),
            "depth_err_max": float(np.abs(z_cam - (ahead[:, 0] - CAMERA_AHEAD_OF_LIDAR_M)).max()),
            "num_ahead": len(ahead),
            "behind_in_front": int((transform_points(c.T_cam2_velo, behind[:, :3])[:, 2] > 0.5).sum()),
            "ground_below_centre": float((uv_g[:, 1] > c.K[1, 2]).mean()),
            "lead_x_m": float(np.percentile(lead[:, 0], 1)),
        })
    return seq, stats


def test_raw_drive_loads_all_78_frames(raw_stats):
    seq, stats = raw_stats
    assert seq.layout == "kitti_raw" and len(seq) == 78
    assert [s["name"] for s in stats] == [f"{i:010d}" for i in range(78)]
    assert seq.calib.image_size == (1242, 375)
    assert all(s["image_shape"] == (375, 1242, 3) and s["image_mean"] > 20 for s in stats)
    assert seq.timestamps_source == "assumed 10 Hz" and seq.poses_world_velo is None
    np.testing.assert_allclose(np.diff(seq.timestamps_s), 0.1)
    counts = np.array([s["num_points"] for s in stats])
    assert np.all(counts[:77] > 100_000)
    assert 60_000 < counts[77] < 80_000  # the partial last scan (README: about 70k)
    assert counts[77] == len(seq.load_points(77))


def test_raw_scans_land_inside_the_image(raw_stats):
    seq, stats = raw_stats
    for s in stats:
        assert s["num_forward"] > 5_000
        assert s["inside_fraction"] > 0.99, s
        assert s["behind_in_front"] == 0  # nothing behind the car ends up in front of the camera
        assert s["ground_below_centre"] > 0.99  # the road projects below the principal point


def test_raw_projected_depth_is_range_minus_camera_offset(raw_stats):
    seq, stats = raw_stats
    assert max(s["depth_err_max"] for s in stats) < 0.05
    assert min(s["num_ahead"] for s in stats) > 100
    # the camera centre, seen from the Velodyne
    t = invert_T(seq.calib.T_cam2_velo)[:3, 3]
    assert t[0] == pytest.approx(CAMERA_AHEAD_OF_LIDAR_M, abs=0.01)


def test_raw_lead_car_approaches_then_stops(raw_stats):
    """README: the lead car's range falls from about 8.1 m to 4.5 m over frames 0-52, then holds."""
    _, stats = raw_stats
    lead = np.array([s["lead_x_m"] for s in stats])
    assert 7.5 < lead[0] < 8.5 and 4.0 < lead[52] < 5.0
    assert np.ptp(lead[53:]) < 0.3


def test_raw_calibration_equals_kitti_odometry_sequence_03(tmp_path):
    """Odometry sequence 03 was recorded on 2011_09_26: its calib.txt (KITTI's own P2 and Tr)
    must give the same camera as the raw day's calib_cam_to_cam + calib_velo_to_cam."""
    raw = open_sequence(RAW_ROOT / "2011_09_26", RAW_DRIVE).calib
    write_odometry(tmp_path, "03", n=1, size=SEQ03_SIZE, calib=SEQ03_CALIB)
    odo = open_sequence(tmp_path, "03").calib
    np.testing.assert_allclose(raw.K, odo.K, atol=1e-6)
    np.testing.assert_allclose(raw.T_cam2_velo, odo.T_cam2_velo, atol=1e-9)
    np.testing.assert_allclose(raw.T_cam0_velo, odo.T_cam0_velo, atol=1e-9)
    assert raw.image_size == odo.image_size == (1242, 375)


def _labels(name: str) -> list[dict]:
    out = []
    for line in (OBJECT_ROOT / "training" / "label_2" / f"{name}.txt").read_text().splitlines():
        v = line.split()
        if v and v[0] != "DontCare":
            out.append({"type": v[0], "box": np.array(v[4:8], float), "hwl": np.array(v[8:11], float),
                        "loc": np.array(v[11:14], float), "ry": float(v[14])})
    return out


def _in_3d_box(points_rect0: np.ndarray, lab: dict) -> np.ndarray:
    """KITTI label convention: location = bottom centre in rectified cam0, y down, yaw ry about y."""
    h, w, length = lab["hwl"]
    d = points_rect0 - lab["loc"]
    c, s = np.cos(lab["ry"]), np.sin(lab["ry"])
    bx = c * d[:, 0] - s * d[:, 2]
    bz = s * d[:, 0] + c * d[:, 2]
    return (np.abs(bx) < length / 2) & (np.abs(bz) < w / 2) & (d[:, 1] < 0) & (d[:, 1] > -h)


def _iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_object_frames_load_with_their_own_calibration():
    seq = open_sequence(OBJECT_ROOT, "object")
    assert seq.layout == "kitti_object" and len(seq) == 3 and not seq.is_continuous
    frames = list(seq)
    assert frames[0].image.shape == (370, 1224, 3) and frames[0].calib.image_size == (1224, 370)
    assert frames[1].image.shape == frames[2].image.shape == (375, 1242, 3)
    assert frames[0].calib.K[0, 0] == pytest.approx(707.0493)
    assert frames[1].calib.K[0, 0] == pytest.approx(721.5377)
    assert not np.allclose(frames[0].calib.K, frames[1].calib.K)
    assert seq.calib.image_size == (1224, 370)  # Sequence.calib is frame 0's
    for f in frames:
        assert len(f.points_velo) > 100_000
        fwd = _frustum_points(f.points_velo, f.calib)
        uv, _, valid = project(f.calib.K, transform_points(f.calib.T_cam2_velo, fwd[:, :3]))
        assert _inside_image(uv, valid, f.calib).mean() > 0.99
    # 000001 was recorded on 2011_09_26: same camera as the raw drive, via another file format
    raw = open_sequence(RAW_ROOT, RAW_DRIVE).calib
    np.testing.assert_allclose(frames[1].calib.T_cam2_velo, raw.T_cam2_velo, atol=1e-9)


def test_object_lidar_points_in_labelled_3d_boxes_project_into_the_2d_boxes():
    """Ground truth from the benchmark's labels: LiDAR points inside each labelled 3D box (taken
    to rectified cam0 with T_cam0_velo) project, through K and T_cam2_velo, into the labelled
    2D box; with the other recording day's calibration they fit clearly worse."""
    seq = open_sequence(OBJECT_ROOT, "object")
    own_iou, other_iou, checked = [], [], 0
    for i in range(len(seq)):
        f = seq[i]
        other = seq.calib_for(1 if i == 0 else 0)
        rect0 = transform_points(f.calib.T_cam0_velo, f.points_velo[:, :3].astype(np.float64))
        for lab in _labels(f.name):
            inb = _in_3d_box(rect0, lab)
            if inb.sum() < 5:
                continue
            x1, y1, x2, y2 = lab["box"]
            results = []
            for calib in (f.calib, other):
                uv, _, valid = project(calib.K, transform_points(calib.T_cam2_velo, f.points_velo[inb, :3]))
                inside = valid & (uv[:, 0] > x1 - 5) & (uv[:, 0] < x2 + 5) & (uv[:, 1] > y1 - 5) & (uv[:, 1] < y2 + 5)
                results.append((inside.mean(), _iou([*uv.min(0), *uv.max(0)], lab["box"])))
            checked += 1
            assert results[0][0] > 0.98, (f.name, lab["type"], results)
            if inb.sum() >= 50:
                own_iou.append(results[0][1])
                other_iou.append(results[1][1])
                assert results[0][1] > 0.6, (f.name, lab["type"], results)
    assert checked >= 5 and len(own_iou) >= 3
    assert np.mean(own_iou) - np.mean(other_iou) > 0.08


def test_info_on_real_drive(capsys):
    assert cli.main(["info", "--data-root", str(RAW_ROOT), "--sequence", RAW_DRIVE, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["layout"] == "kitti_raw" and info["num_frames"] == 78
    assert info["image_size"] == [1242, 375] and info["fx"] == pytest.approx(721.5377)
    assert info["has_poses"] is False and info["is_synthetic"] is False
    np.testing.assert_allclose(info["T_cam2_velo"], open_sequence(RAW_ROOT, RAW_DRIVE).calib.T_cam2_velo)
    assert cli.main(["info", "--data-root", str(OBJECT_ROOT), "--sequence", "object", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["image_size"] == [1224, 370] and obj["per_frame_calibration"] is True
