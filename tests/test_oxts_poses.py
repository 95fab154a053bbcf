"""Ground-truth poses of KITTI raw from OXTS, checked against pykitti itself.

pykitti's convention (``load_oxts_packets_and_poses``): a Mercator projection scaled at the first
packet's latitude, the IMU pose per packet; ``calib_imu_to_velo`` and ``calib_velo_to_cam`` take it
to the LiDAR and the cameras. The packets are the real ones of drives 0005 and 0013 in
``../shared/kitti-real/oxts/`` (``FM_KITTI_REAL``); the drives' own frames, when laid out, are
read from ``$FM_KITTI_MORE`` (default ``$FM_CACHE_DIR`` or ``~/.cache/fusionmapping``, +
``/kitti-more``). Each test skips with its reason when its data is absent.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from kitti_fixtures import frame_image, frame_points, write_png

from fusionmapping import cli
from fusionmapping.data import open_sequence
from fusionmapping.data.kitti_raw import oxts_to_imu_poses, read_oxts_packet
from fusionmapping.errors import DataError

pykitti = pytest.importorskip("pykitti", reason="pykitti (a test dependency: pip install -e '.[dev]') is not installed")

KITTI_REAL = Path(os.environ.get("FM_KITTI_REAL") or Path(__file__).resolve().parents[1].parent / "shared" / "kitti-real")
OXTS = KITTI_REAL / "oxts"
CALIB = KITTI_REAL / "raw" / "2011_09_26"
KITTI_MORE = Path(os.environ.get("FM_KITTI_MORE")
                  or Path(os.environ.get("FM_CACHE_DIR") or Path.home() / ".cache" / "fusionmapping") / "kitti-more")
MORE_RAW = KITTI_MORE / "raw"
DRIVES = ["2011_09_26_drive_0005_sync", "2011_09_26_drive_0013_sync"]
CALIB_FILES = ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt")

pytestmark = [
    pytest.mark.kitti,
    pytest.mark.skipif(not (OXTS / DRIVES[0] / "data").is_dir() or not (CALIB / "calib_imu_to_velo.txt").is_file(),
                       reason=f"real KITTI oxts packets / calibration not found under {KITTI_REAL} (set FM_KITTI_REAL)"),
]
needs_more = pytest.mark.skipif(not (MORE_RAW / "2011_09_26" / DRIVES[0] / "velodyne_points").is_dir(),
                                reason=f"KITTI raw drive 0005 not laid out at {KITTI_MORE} (set FM_KITTI_MORE; "
                                       "see ../shared/kitti-real/more/)")

POS_TOL_M = 1e-9
ROT_TOL = 1e-12


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))


def _packet_files(drive: str) -> list[Path]:
    return sorted((OXTS / drive / "data").glob("*.txt"))


def _temp_drive(root: Path, drive: str, frames=None, *, oxts_frames=None, scans_from: Path | None = None) -> Path:
    """``root/2011_09_26/<drive>/`` with the shared calibration and oxts packets (all, or
    ``oxts_frames``; timestamps and dataformat too) and, for ``frames`` (default: every packet),
    tiny stand-in images and scans, or links to the real ones under ``scans_from`` (a drive folder)."""
    n = len(_packet_files(drive))
    frames = list(range(n)) if frames is None else list(frames)
    date = root / "2011_09_26"
    d = date / drive
    (d / "oxts" / "data").mkdir(parents=True)
    for f in CALIB_FILES:
        (date / f).symlink_to(CALIB / f)
    for f in ("timestamps.txt", "dataformat.txt"):
        (d / "oxts" / f).symlink_to(OXTS / drive / f)
    for i in (range(n) if oxts_frames is None else oxts_frames):
        (d / "oxts" / "data" / f"{i:010d}.txt").symlink_to(OXTS / drive / "data" / f"{i:010d}.txt")
    for sub in ("image_02", "velodyne_points"):
        (d / sub / "data").mkdir(parents=True)
    for i in frames:
        img, scan = d / "image_02" / "data" / f"{i:010d}.png", d / "velodyne_points" / "data" / f"{i:010d}.bin"
        if scans_from is None:
            write_png(img, frame_image(i, (32, 12)))
            frame_points(i).tofile(scan)
        else:
            img.symlink_to(scans_from / "image_02" / "data" / img.name)
            scan.symlink_to(scans_from / "velodyne_points" / "data" / scan.name)
    return d


def _pykitti_raw(root: Path, drive: str, frames=None):
    return pykitti.raw(str(root), "2011_09_26", drive.split("_drive_")[1].removesuffix("_sync"), frames=frames)


def _assert_poses_equal(ours: np.ndarray, theirs: np.ndarray) -> None:
    assert ours.shape == theirs.shape
    assert np.abs(ours[:, :3, 3] - theirs[:, :3, 3]).max() <= POS_TOL_M
    assert np.abs(ours[:, :3, :3] - theirs[:, :3, :3]).max() <= ROT_TOL


@pytest.mark.parametrize("drive", DRIVES)
def test_imu_poses_are_pykitti_load_oxts_packets_and_poses(drive):
    files = _packet_files(drive)
    theirs = np.stack([o.T_w_imu for o in pykitti.utils.load_oxts_packets_and_poses([str(f) for f in files])])
    ours = oxts_to_imu_poses(np.stack([read_oxts_packet(f) for f in files]))
    _assert_poses_equal(ours, theirs)
    assert np.linalg.norm(ours[-1, :3, 3]) > 50.0      # the drives move (0005: ~69 m, 0013: ~173 m of path)


@pytest.mark.parametrize("drive", DRIVES)
def test_lidar_and_camera_poses_are_pykittis_chain(tmp_path, drive):
    """LiDAR poses ``T_w_imu @ inv(T_velo_imu)``, cam0 ``T_w_imu @ inv(T_cam0_imu)``, cam2 with this
    reader's ``T_cam2_velo``, all in the world of the first LiDAR pose, against pykitti.raw."""
    _temp_drive(tmp_path, drive)
    seq = open_sequence(tmp_path, drive)
    pk = _pykitti_raw(tmp_path, drive)
    T_w_imu = np.stack([o.T_w_imu for o in pk.oxts])
    assert len(T_w_imu) == len(seq) and seq.poses_source is not None
    T_w_velo = T_w_imu @ np.linalg.inv(pk.calib.T_velo_imu)
    to_ours = np.linalg.inv(T_w_velo[0])                  # our world: the first LiDAR pose
    _assert_poses_equal(seq.poses_world_velo, to_ours @ T_w_velo)
    np.testing.assert_allclose(seq.calib.T_cam0_velo, pk.calib.T_cam0_velo, atol=1e-12)
    ours_cam0 = seq.poses_world_velo @ np.linalg.inv(seq.calib.T_cam0_velo)
    _assert_poses_equal(ours_cam0, to_ours @ T_w_imu @ np.linalg.inv(pk.calib.T_cam0_imu))
    ours_cam2 = seq.poses_world_velo @ seq.calib.T_velo_cam2
    _assert_poses_equal(ours_cam2, to_ours @ T_w_imu @ np.linalg.inv(seq.calib.T_cam2_velo @ pk.calib.T_velo_imu))
    # pykitti's own T_cam2_velo keeps only P_rect_02[0, 3] / fx of the rectified offset (ours is
    # K^-1 P_rect_02[:, 3]): the same rotation, the camera centre within 3 mm
    np.testing.assert_allclose(seq.calib.T_cam2_velo[:3, :3], pk.calib.T_cam2_velo[:3, :3], atol=1e-12)
    assert np.abs(seq.calib.T_cam2_velo[:3, 3] - pk.calib.T_cam2_velo[:3, 3]).max() < 3e-3


def test_a_folder_with_some_frames_uses_their_packets_as_pykitti_frames_does(tmp_path):
    drive = DRIVES[0]
    frames = [*range(3, 10), *range(40, 50)]
    _temp_drive(tmp_path, drive, frames)                 # the whole oxts/, some frames
    seq = open_sequence(tmp_path, drive)
    np.testing.assert_array_equal(seq.frame_ids, frames)
    pk = _pykitti_raw(tmp_path, drive, frames=frames)
    T_w_velo = np.stack([o.T_w_imu for o in pk.oxts]) @ np.linalg.inv(pk.calib.T_velo_imu)
    _assert_poses_equal(seq.poses_world_velo, np.linalg.inv(T_w_velo[0]) @ T_w_velo)


# ---- bad input: one line ---------------------------------------------------------------------------

def test_oxts_missing_for_some_frames_opens_but_gt_is_refused_in_one_line(tmp_path, capsys):
    from fusionmapping.train.common import camera_poses

    drive = DRIVES[0]
    _temp_drive(tmp_path, drive, range(12), oxts_frames=[i for i in range(12) if i not in (3, 4)])
    seq = open_sequence(tmp_path, drive)                  # opens: only ground truth is missing
    assert len(seq) == 12 and seq.poses_world_velo is None
    assert "no oxts packet for 2 of the 12 frames (frames 3, 4)" in seq.poses_problem
    with pytest.raises(DataError, match=r"no ground-truth poses \(.*frames 3, 4\).*; use --poses odometry"):
        camera_poses(seq, "gt")
    args = ["odometry", "--data-root", str(tmp_path), "--sequence", drive, "--poses", "gt"]
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "no ground-truth poses" in err and "frames 3, 4" in err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert cli.main(["info", "--data-root", str(tmp_path), "--sequence", drive, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["has_poses"] is False


def test_a_garbled_packet_or_no_imu_calibration_costs_only_the_ground_truth(tmp_path):
    drive = DRIVES[0]
    d = _temp_drive(tmp_path, drive, range(4), oxts_frames=range(4))
    bad = d / "oxts" / "data" / "0000000002.txt"
    bad.unlink()
    bad.write_text("49.0 8.4 not-a-number\n")
    seq = open_sequence(tmp_path, drive)
    assert seq.poses_world_velo is None and "0000000002.txt: oxts packet is not numbers" in seq.poses_problem
    bad.unlink()
    bad.symlink_to(OXTS / drive / "data" / bad.name)
    (tmp_path / "2011_09_26" / "calib_imu_to_velo.txt").unlink()
    seq = open_sequence(tmp_path, drive)
    assert seq.poses_world_velo is None and "calib_imu_to_velo.txt: not found" in seq.poses_problem


# ---- fusionmapping odometry --poses gt on a real drive ----------------------------------------------

@pytest.mark.slow
@needs_more
def test_odometry_reports_drift_and_ate_against_oxts(tmp_path, capsys):
    """kiss-icp over the first 40 frames of drive 0005 (its own scans, linked from FM_KITTI_MORE)
    scored against the oxts poses: drift and ATE reported, and small."""
    drive = DRIVES[0]
    _temp_drive(tmp_path, drive, range(40), oxts_frames=range(40), scans_from=MORE_RAW / "2011_09_26" / drive)
    assert cli.main(["odometry", "--data-root", str(tmp_path), "--sequence", drive, "--poses", "gt", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["gt_poses"] and report["gt_poses_source"].endswith("oxts/data")
    seen = {k: report[k] for k in ("gt_path_length_m", "path_length_m", "trans_err_pct", "rot_err_deg_per_m", "ate_m")}
    assert 10.0 < report["gt_path_length_m"] < 20.0, seen       # the car pulls away from the intersection: ~13 m
    assert report["num_segments"] > 0 and 0.0 < report["trans_err_pct"] < 10.0, seen
    assert 0.0 < report["ate_m"] < 1.0 and report["rot_err_deg_per_m"] < 0.1, seen
    assert cli.main(["odometry", "--data-root", str(tmp_path), "--sequence", drive, "--poses", "none", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["gt_poses"] is False
