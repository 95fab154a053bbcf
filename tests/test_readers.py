"""Sequence readers on tiny KITTI-layout folders written here: odometry, raw, object, synthetic
extras, plus the ``fusionmapping info`` command. Real KITTI data: tests/test_kitti_real.py."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from kitti_fixtures import (
    OBJECT_CALIB_A,
    SEQ00_CALIB,
    SEQ00_SIZE,
    SEQ03_CALIB,
    SEQ03_SIZE,
    frame_image,
    frame_points,
    snapshot,
    write_object,
    write_odometry,
    write_raw,
    write_synth_extras,
)

from fusionmapping import cli
from fusionmapping.data import (
    KittiObjectSequence,
    KittiOdometrySequence,
    KittiRawSequence,
    available_sequences,
    open_sequence,
)
from fusionmapping.data import kitti as kitti_mod
from fusionmapping.geometry import invert_T, make_T, rotation_about_z, transform_points


def _calib_floats(text: str, key: str) -> np.ndarray:
    for line in text.splitlines():
        if line.startswith(key + ":"):
            return np.array([float(v) for v in line.split()[1:]])
    raise KeyError(key)


def _random_rigid(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    return make_T(R, rng.normal(scale=5.0, size=3))


# ---------------------------------------------------------------------------------------------
# KITTI odometry
# ---------------------------------------------------------------------------------------------


def test_odometry_frames_roundtrip(tmp_path):
    write_odometry(tmp_path, "00", n=3)
    seq = open_sequence(tmp_path, "00")
    assert isinstance(seq, KittiOdometrySequence) and seq.layout == "kitti_odometry"
    assert len(seq) == 3 and seq.name == "00"
    assert seq.calib.image_size == (64, 24)
    for i, f in enumerate(seq):
        assert f.index == i and f.name == f"{i:06d}" and f.sequence == "00"
        assert f.image.dtype == np.uint8 and f.image.shape == (24, 64, 3)
        np.testing.assert_array_equal(f.image, frame_image(i, (64, 24)))  # RGB, not BGR
        assert f.points_velo.dtype == np.float32
        np.testing.assert_array_equal(f.points_velo, frame_points(i))
        assert f.timestamp_s == pytest.approx(0.1036 * i)
        assert f.T_world_velo is None and f.gt_depth_m is None and f.gt_laser is None
    np.testing.assert_array_equal(seq.load_points(2), frame_points(2))
    assert seq[-1].index == 2
    with pytest.raises(IndexError):
        seq[3]
    assert not seq.is_synthetic and seq.synth_meta is None and seq.poses_world_velo is None


def test_odometry_calibration_from_p2_and_tr(tmp_path):
    write_odometry(tmp_path, "00", n=1)
    c = open_sequence(tmp_path, "00").calib
    P2 = _calib_floats(SEQ00_CALIB, "P2").reshape(3, 4)
    Tr = np.vstack([_calib_floats(SEQ00_CALIB, "Tr").reshape(3, 4), [0, 0, 0, 1]])
    fx, cx, fy, cy = 718.856, 607.1928, 718.856, 185.2157
    np.testing.assert_allclose(c.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    # P2 = K [I | t]: solve the triangular system by hand.
    tz = P2[2, 3]
    t = np.array([(P2[0, 3] - cx * tz) / fx, (P2[1, 3] - cy * tz) / fy, tz])
    assert t[0] == pytest.approx(0.0599, abs=5e-4)  # camera 2 sits ~6 cm left of camera 0
    np.testing.assert_allclose(c.T_cam2_velo, make_T(np.eye(3), t) @ Tr, atol=1e-12)
    np.testing.assert_allclose(c.T_cam0_velo, Tr)
    # Projecting with K @ T_cam2_velo equals KITTI's P2 @ Tr on points in front of the camera.
    p_velo = np.array([[10.0, 1.0, -0.5, 1.0], [30.0, -4.0, 1.0, 1.0]])
    h = (P2 @ Tr @ p_velo.T).T
    uv_devkit = h[:, :2] / h[:, 2:]
    pc = (c.T_cam2_velo @ p_velo.T).T[:, :3]
    uv = (c.K @ pc.T).T
    np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], uv_devkit, atol=1e-9)


def test_odometry_intrinsics_and_size_per_sequence(tmp_path):
    """calib.txt and image size are read per sequence (00: 1241x376, 03: 1242x375)."""
    write_odometry(tmp_path, "00", n=2, size=SEQ00_SIZE, calib=SEQ00_CALIB)
    write_odometry(tmp_path, "03", n=2, size=SEQ03_SIZE, calib=SEQ03_CALIB)
    s0, s3 = open_sequence(tmp_path, "00"), open_sequence(tmp_path, "03")
    assert s0.calib.image_size == (1241, 376) and s3.calib.image_size == (1242, 375)
    assert s0.calib.K[0, 0] == pytest.approx(718.856) and s3.calib.K[0, 0] == pytest.approx(721.5377)
    assert s0.calib.K[1, 2] == pytest.approx(185.2157) and s3.calib.K[1, 2] == pytest.approx(172.854)
    assert not np.allclose(s0.calib.T_cam2_velo, s3.calib.T_cam2_velo, atol=1e-3)
    assert s0[1].image.shape == (376, 1241, 3) and s3[1].image.shape == (375, 1242, 3)
    assert available_sequences(tmp_path) == ["00", "03"]


def test_odometry_poses_become_lidar_poses(tmp_path):
    """cam0 poses (with a non-identity first pose) -> LiDAR poses with world = first scan."""
    rng = np.random.default_rng(3)
    n = 4
    Tr = np.vstack([_calib_floats(SEQ00_CALIB, "Tr").reshape(3, 4), [0, 0, 0, 1]])
    T_velo0_velo = [np.eye(4)] + [_random_rigid(rng) for _ in range(n - 1)]
    W = _random_rigid(rng)  # an arbitrary world frame for the cam0 poses
    poses_cam0 = np.stack([W @ Tr @ T @ np.linalg.inv(Tr) for T in T_velo0_velo])
    write_odometry(tmp_path, "05", n=n, poses_cam0=poses_cam0)
    seq = open_sequence(tmp_path, "05")
    got = seq.poses_world_velo
    assert got.shape == (n, 4, 4)
    np.testing.assert_allclose(got, np.stack(T_velo0_velo), atol=1e-9)
    np.testing.assert_allclose(seq[2].T_world_velo, T_velo0_velo[2], atol=1e-9)
    # A fixed world point seen from LiDAR frame i, mapped back with the pose, is the same point.
    p_world = np.array([[3.0, -2.0, 0.5]])
    for i in range(n):
        p_velo_i = transform_points(invert_T(T_velo0_velo[i]), p_world)
        np.testing.assert_allclose(transform_points(got[i], p_velo_i), p_world, atol=1e-9)
    # and the camera pose follows from the calibration
    np.testing.assert_allclose(seq[1].T_world_cam2, got[1] @ invert_T(seq.calib.T_cam2_velo), atol=1e-9)


def test_missing_times_assumes_10hz_and_warns_once(tmp_path, caplog):
    write_odometry(tmp_path, "07", n=3, times=False)
    with caplog.at_level(logging.WARNING, logger="fusionmapping"):
        a = open_sequence(tmp_path, "07")
        open_sequence(tmp_path, "07")
    np.testing.assert_allclose(a.timestamps_s, [0.0, 0.1, 0.2])
    assert a.timestamps_source == "assumed 10 Hz"
    hits = [r for r in caplog.records if "10 Hz" in r.getMessage()]
    assert len(hits) == 1 and "times.txt" in hits[0].getMessage()


def test_root_may_be_the_sequences_folder(tmp_path):
    write_odometry(tmp_path, "04", n=2, poses_cam0=np.tile(np.eye(4), (2, 1, 1)))
    seq = open_sequence(tmp_path / "sequences", "04")
    assert seq.layout == "kitti_odometry" and len(seq) == 2
    assert seq.poses_world_velo is None  # poses/ would lie outside this data root


def test_lazy_listing_does_not_decode_images(tmp_path, monkeypatch):
    """Opening reads calibration and one PNG header; load_points never touches the image."""
    write_odometry(tmp_path, "00", n=3)
    calls = []
    real = kitti_mod.read_image_rgb
    monkeypatch.setattr(kitti_mod, "read_image_rgb", lambda p: calls.append(p) or real(p))
    seq = open_sequence(tmp_path, "00")
    pts = seq.load_points(1)
    assert calls == [] and len(pts) == 50
    seq.load_frame(1)
    assert [p.name for p in calls] == ["000001.png"]


# ---------------------------------------------------------------------------------------------
# KITTI raw
# ---------------------------------------------------------------------------------------------


def test_raw_drive_calibration_and_timestamps(tmp_path):
    stamps = ["2011-09-26 13:02:25.964389445", "2011-09-26 13:02:26.068543682", "2011-09-26 13:02:26.172709801"]
    write_raw(tmp_path, n=3, timestamps=stamps)
    seq = open_sequence(tmp_path, "2011_09_26_drive_0001_sync")
    assert isinstance(seq, KittiRawSequence) and seq.layout == "kitti_raw"
    assert len(seq) == 3 and seq[2].name == "0000000002"
    np.testing.assert_allclose(seq.timestamps_s, [0.0, 0.104154237, 0.208320356], atol=1e-9)
    assert seq.timestamps_source == "velodyne_points/timestamps.txt"
    # devkit projection: P_rect_02 @ R_rect_00 @ [R|T]
    from kitti_fixtures import RAW_CAM_TO_CAM, RAW_VELO_TO_CAM

    P = _calib_floats(RAW_CAM_TO_CAM, "P_rect_02").reshape(3, 4)
    R0 = np.eye(4)
    R0[:3, :3] = _calib_floats(RAW_CAM_TO_CAM, "R_rect_00").reshape(3, 3)
    RT = make_T(_calib_floats(RAW_VELO_TO_CAM, "R").reshape(3, 3), _calib_floats(RAW_VELO_TO_CAM, "T"))
    p_velo = np.array([[12.0, 2.0, -1.0, 1.0], [40.0, -6.0, 0.5, 1.0]])
    h = (P @ R0 @ RT @ p_velo.T).T
    pc = transform_points(seq.calib.T_cam2_velo, p_velo[:, :3])
    uv = (seq.calib.K @ pc.T).T
    np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], h[:, :2] / h[:, 2:], atol=1e-9)
    np.testing.assert_allclose(seq.calib.T_cam0_velo, R0 @ RT, atol=1e-12)
    # the same drive is found with --data-root at the date folder
    seq2 = open_sequence(tmp_path / "2011_09_26", "2011_09_26_drive_0001_sync")
    np.testing.assert_allclose(seq2.calib.T_cam2_velo, seq.calib.T_cam2_velo)
    np.testing.assert_array_equal(seq2[1].points_velo, frame_points(1))


def test_raw_oxts_poses(tmp_path):
    """oxts packets driving 1 m per frame north with heading north: LiDAR moves along its +x."""
    lat0, lon0 = 49.0, 8.4
    m_per_deg = np.pi / 180 * 6378137.0  # Mercator at the reference latitude
    n = 4
    packets = np.array([[lat0 + i / m_per_deg, lon0, 110.0, 0.0, 0.0, np.pi / 2] for i in range(n)])
    write_raw(tmp_path, n=n, oxts=packets)
    seq = open_sequence(tmp_path, "2011_09_26_drive_0001_sync")
    poses = seq.poses_world_velo
    assert poses is not None and poses.shape == (n, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    for i in range(n):
        np.testing.assert_allclose(poses[i][:3, 3], [i, 0.0, 0.0], atol=2e-3)
        np.testing.assert_allclose(poses[i][:3, :3], np.eye(3), atol=1e-6)


def test_raw_oxts_turn_left(tmp_path):
    """A 90 degree left turn in the oxts yaw is a +90 degree yaw of the LiDAR pose."""
    packets = np.array([[49.0, 8.4, 110.0, 0.0, 0.0, 0.0], [49.0, 8.4, 110.0, 0.0, 0.0, np.pi / 2]])
    write_raw(tmp_path, n=2, oxts=packets)
    poses = open_sequence(tmp_path, "2011_09_26_drive_0001_sync").poses_world_velo
    np.testing.assert_allclose(poses[1][:3, :3], rotation_about_z(np.pi / 2), atol=1e-6)
    # rotating about the IMU, which sits 0.81 m behind / 0.32 m left of the LiDAR (calib_imu_to_velo)
    t_imu_in_velo = np.array([-8.086759e-01, 3.195559e-01, -7.997231e-01])
    expected = t_imu_in_velo - rotation_about_z(np.pi / 2) @ t_imu_in_velo
    np.testing.assert_allclose(poses[1][:3, 3], expected, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# KITTI object
# ---------------------------------------------------------------------------------------------


def test_object_frames_have_their_own_calibration(tmp_path):
    write_object(tmp_path)
    seq = open_sequence(tmp_path, "object")
    assert isinstance(seq, KittiObjectSequence) and seq.layout == "kitti_object"
    assert not seq.is_continuous and seq.poses_world_velo is None
    f0, f1 = seq[0], seq[1]
    assert f0.calib.image_size == (61, 18) and f1.calib.image_size == (62, 19)
    assert f0.image.shape == (18, 61, 3) and f1.image.shape == (19, 62, 3)
    assert f0.calib.K[0, 0] == pytest.approx(707.0493) and f1.calib.K[0, 0] == pytest.approx(721.5377)
    assert seq.calib is seq.calib_for(0)
    np.testing.assert_allclose(seq.calib.K, f0.calib.K)
    # devkit projection P2 @ R0_rect @ Tr_velo_to_cam
    P = _calib_floats(OBJECT_CALIB_A, "P2").reshape(3, 4)
    R0 = np.eye(4)
    R0[:3, :3] = _calib_floats(OBJECT_CALIB_A, "R0_rect").reshape(3, 3)
    Tr = np.vstack([_calib_floats(OBJECT_CALIB_A, "Tr_velo_to_cam").reshape(3, 4), [0, 0, 0, 1]])
    p = np.array([[15.0, 3.0, -1.2, 1.0]])
    h = (P @ R0 @ Tr @ p.T).T
    pc = transform_points(f0.calib.T_cam2_velo, p[:, :3])
    uv = (f0.calib.K @ pc.T).T
    np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], h[:, :2] / h[:, 2:], atol=1e-9)
    assert open_sequence(tmp_path, "training").layout == "kitti_object"
    assert "object" in available_sequences(tmp_path)


# ---------------------------------------------------------------------------------------------
# Synthetic ground truth (format of fusionmapping.data.synth)
# ---------------------------------------------------------------------------------------------


def test_synthetic_extras(tmp_path):
    size = (40, 16)
    d = write_odometry(tmp_path, "synth_urban", n=2, size=size, poses_cam0=np.tile(np.eye(4), (2, 1, 1)))
    truth = write_synth_extras(d, 2, size, plane_z=-0.53, bins=8)
    seq = open_sequence(tmp_path, "synth_urban")
    assert seq.is_synthetic and seq.synth_meta["laser_plane_z_velo_m"] == -0.53
    assert set(seq.ground_truth) == {"depth_2", "surface_2", "laser_2d"}
    for i in range(2):
        f = seq[i]
        t = truth[i]
        assert f.gt_depth_m.dtype == np.float32 and f.gt_depth_m.shape == (16, 40)
        np.testing.assert_array_equal(f.gt_depth_m, t["depth_m"])
        assert f.gt_surface_id.dtype == np.int32
        np.testing.assert_array_equal(f.gt_surface_id, t["surface_id"])
        scan = f.gt_laser
        assert scan.source == "native" and scan.plane_z_velo_m == -0.53
        np.testing.assert_array_equal(scan.angles_rad, t["angles"])
        np.testing.assert_array_equal(scan.ranges_m, t["ranges"])
        valid = np.isfinite(t["ranges"])
        assert scan.num_hits == valid.sum() == len(scan.points_velo) == 4
        np.testing.assert_allclose(np.hypot(scan.points_velo[:, 0], scan.points_velo[:, 1]), t["ranges"][valid], rtol=1e-6)
        np.testing.assert_allclose(np.arctan2(scan.points_velo[:, 1], scan.points_velo[:, 0]), t["angles"][valid], atol=1e-6)
        assert np.all(scan.points_velo[:, 2] == np.float32(-0.53))
        np.testing.assert_array_equal(f.extras["gt_laser_surface_id"], t["ids"].astype(np.int32))
    info = _info_json(["--data-root", str(tmp_path), "--sequence", "synth_urban"])
    assert info["is_synthetic"] is True and info["synth"]["scene"] == "urban" and info["has_poses"] is True


# ---------------------------------------------------------------------------------------------
# fusionmapping info
# ---------------------------------------------------------------------------------------------


def _info_json(args, capsys=None):
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(["info", *args, "--json"])
    assert rc == 0
    lines = [ln for ln in buf.getvalue().splitlines() if ln.strip()]
    assert len(lines) == 1  # one JSON object, nothing else on stdout
    return json.loads(lines[0])


def test_info_json_contract(tmp_path):
    write_odometry(tmp_path, "00", n=3, size=SEQ00_SIZE, poses_cam0=np.tile(np.eye(4), (3, 1, 1)))
    info = _info_json(["--data-root", str(tmp_path), "--sequence", "00"])
    assert info["layout"] == "kitti_odometry" and info["num_frames"] == 3
    assert info["image_size"] == [1241, 376] and info["has_poses"] is True
    assert info["fx"] == pytest.approx(718.856)
    T = np.array(info["T_cam2_velo"])
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T, open_sequence(tmp_path, "00").calib.T_cam2_velo)
    assert info["timestamps_source"] == "times.txt" and info["is_synthetic"] is False


def test_info_single_sequence_frame_and_human(tmp_path, capsys):
    write_raw(tmp_path, n=2)
    info = _info_json(["--data-root", str(tmp_path / "2011_09_26"), "--frame", "1"])  # id inferred
    assert info["sequence"] == "2011_09_26_drive_0001_sync" and info["layout"] == "kitti_raw"
    assert info["frame"]["num_points"] == 50 and info["frame"]["name"] == "0000000001"
    assert info["timestamps_source"] == "assumed 10 Hz"
    assert cli.main(["info", "--data-root", str(tmp_path), "--sequence", "2011_09_26_drive_0001_sync"]) == 0
    out = capsys.readouterr().out
    assert "kitti_raw" in out and "frames      2" in out and "64x24" in out


def test_info_help():
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.raises(SystemExit) as e:
        cli.main(["info", "--help"])
    assert e.value.code == 0
    assert "--data-root" in buf.getvalue() and "--sequence" in buf.getvalue() and "--json" in buf.getvalue()


def test_nothing_is_written_to_the_data_root(tmp_path):
    d = write_odometry(tmp_path, "00", n=3, poses_cam0=np.tile(np.eye(4), (3, 1, 1)))
    write_synth_extras(d, 3, (64, 24))
    write_raw(tmp_path / "raw", n=2)
    write_object(tmp_path / "obj")
    before = snapshot(tmp_path)
    for root, sid in ((tmp_path, "00"), (tmp_path / "raw", "2011_09_26_drive_0001_sync"), (tmp_path / "obj", "object")):
        seq = open_sequence(root, sid)
        list(seq)
        assert cli.main(["info", "--data-root", str(root), "--sequence", sid, "--check", "--json"]) == 0
    assert snapshot(tmp_path) == before


def test_info_defaults_to_the_embedded_synthetic_sequence(tmp_path, monkeypatch):
    """Without --data-root, info describes synth.default_sequence() (stubbed here: the real
    generator is tested in its own file)."""
    import sys
    import types

    d = write_odometry(tmp_path, "urban", n=2, size=(40, 16), poses_cam0=np.tile(np.eye(4), (2, 1, 1)))
    write_synth_extras(d, 2, (40, 16))
    stub = types.ModuleType("fusionmapping.data.synth")
    stub.default_sequence = lambda: (tmp_path, "urban")
    monkeypatch.setitem(sys.modules, "fusionmapping.data.synth", stub)
    info = _info_json([])
    assert info["sequence"] == "urban" and info["is_synthetic"] is True and info["num_frames"] == 2
    assert cli.main(["info", "--sequence", "urban"]) == 2  # a sequence needs its data root
