"""The path a user takes with real KITTI: train on development frames from several sources, then
evaluate, run odometry, draw figures and open the viewer, on the real frames in
``../shared/kitti-real`` (KITTI odometry sequence 04 with ground-truth poses, the raw drive).

Skipped when the folder is absent; set FM_KITTI_REAL to point elsewhere.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_kitti_real import KITTI_REAL, OBJECT_ROOT, RAW_DRIVE, RAW_ROOT

from fusionmapping import cli

ODO_ROOT = KITTI_REAL / "odometry"

pytestmark = [
    pytest.mark.kitti,
    pytest.mark.skipif(not (ODO_ROOT / "sequences" / "04").is_dir() or not (RAW_ROOT / "2011_09_26").is_dir(),
                       reason=f"real KITTI frames not found at {KITTI_REAL} (set FM_KITTI_REAL)"),
]

TINY = ["--encoder", "resnet18", "--width-mult", "0.25", "--height", "64", "--width", "192", "--batch-size", "2",
        "--threads", "1", "--no-progress", "--no-cost-probe"]


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    return err


def test_a_source_naming_evaluation_frames_is_refused(tmp_path, capsys):
    argv = ["train-depth", *TINY, "--steps", "1", "--run-dir", str(tmp_path / "run"),
            "--source", f"{RAW_ROOT}:{RAW_DRIVE}:40:60"]
    assert cli.main(argv) == 2
    err = _one_line_error(capsys)
    assert "frames 50-59" in err and "evaluation only" in err
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_object_frames_never_reach_training(tmp_path, capsys):
    assert cli.main(["train-depth", *TINY, "--steps", "1", "--run-dir", str(tmp_path / "run"),
                     "--source", f"{OBJECT_ROOT}:object"]) == 2
    assert "no frame left" in _one_line_error(capsys)


def test_drive_0001_never_reaches_training(tmp_path, capsys):
    """The five frames with KITTI's annotated depth are evaluation only, whatever the range."""
    from fusionmapping.data import open_sequence
    from fusionmapping.data.splits import evaluation_only

    flags, why = evaluation_only(open_sequence(RAW_ROOT, "2011_09_26_drive_0001_sync"))
    assert flags.tolist() == [True] * 5 and "annotated depth" in why
    assert cli.main(["train-depth", *TINY, "--steps", "1", "--run-dir", str(tmp_path / "run"),
                     "--source", f"{RAW_ROOT}:2011_09_26_drive_0001_sync"]) == 2
    assert "no frame left" in _one_line_error(capsys)


def test_a_source_naming_a_missing_sequence_is_one_line(tmp_path, capsys):
    assert cli.main(["train-depth", *TINY, "--steps", "1", "--run-dir", str(tmp_path / "run"),
                     "--source", f"{ODO_ROOT}:04:0:10", "--source", f"{ODO_ROOT}:99"]) == 2
    assert "99" in _one_line_error(capsys)


def test_a_checkpoint_of_another_encoder_is_one_line(tmp_path, capsys):
    shipped = Path(__file__).resolve().parents[1] / "fusionmapping" / "weights" / "depth_ef2.pt"
    other = "resnet18" if "mobilenetv2" in json.dumps(_ckpt_model(shipped)) else "mobilenetv2"
    assert cli.main(["train-depth", "--fusion", "ef2", "--encoder", other, "--init-from", str(shipped),
                     "--height", "64", "--width", "192", "--steps", "1", "--no-progress", "--no-cost-probe",
                     "--run-dir", str(tmp_path / "run"), "--source", f"{ODO_ROOT}:04:0:6"]) == 2
    assert "another configuration" in _one_line_error(capsys)


def _ckpt_model(path: Path) -> dict:
    from fusionmapping.checkpoint import load_checkpoint

    return load_checkpoint(path).model_config


@pytest.mark.slow
def test_train_depth_on_two_real_sources_with_weights(tmp_path, capsys):
    """Odometry 04 (kiss-icp poses) and the raw drive without a range: the raw drive's evaluation
    frames are left out and said so; the LiDAR term, augmentation and the weights all run."""
    run = tmp_path / "run"
    argv = ["train-depth", *TINY, "--fusion", "ef2", "--steps", "3", "--run-dir", str(run),
            "--source", f"{ODO_ROOT}:04:0:12@2", "--source", f"{RAW_ROOT}:{RAW_DRIVE}",
            "--lidar-weight", "1", "--lidar-error", "log", "--color-jitter", "--flip"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "28 frames left out (the kitti-real raw drive's frames 50-77 are evaluation only)" in out
    resolved = json.loads((run / "config.json").read_text())["data_resolved"]
    assert [(r["sequence"], r["samples"]) for r in resolved] == [("04", 10), (RAW_DRIVE, 48)]
    assert (run / "checkpoints" / "last.pt").is_file()
    # resumable with the same sources, refused with others
    assert cli.main([*argv[:argv.index("--steps")], "--steps", "4", *argv[argv.index("--run-dir"):], "--resume"]) == 0
    capsys.readouterr()
    changed = [a.replace("0:12@2", "0:12@3") for a in argv] + ["--resume"]
    assert cli.main(changed) == 2
    assert "cannot resume" in _one_line_error(capsys)


@pytest.mark.slow
def test_train_depth_with_ground_truth_poses_on_odometry_04(tmp_path):
    run = tmp_path / "run"
    assert cli.main(["train-depth", *TINY, "--fusion", "none", "--steps", "2", "--run-dir", str(run),
                     "--data-root", str(ODO_ROOT), "--sequence", "04", "--poses", "gt"]) == 0
    resolved = json.loads((run / "config.json").read_text())["data_resolved"]
    assert resolved["sequence"] == "04" and resolved["samples"] == 38


@pytest.mark.slow
def test_odometry_on_real_04_follows_the_ground_truth(capsys):
    assert cli.main(["odometry", "--data-root", str(ODO_ROOT), "--sequence", "04", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["gt_poses"] is True and info["num_frames"] == 40
    assert info["path_length_m"] == pytest.approx(info["gt_path_length_m"], rel=0.02)
    assert info["ate_m"] < 0.5 and info["trans_err_pct"] < 3.0


@pytest.mark.slow
@pytest.mark.parametrize("root,seq,frames", [(RAW_ROOT, RAW_DRIVE, "50:53"), (ODO_ROOT, "04", "30:33")])
def test_eval_on_real_frames_with_the_shipped_weights(root, seq, frames, tmp_path, capsys):
    out = tmp_path / "res.json"
    assert cli.main(["eval", "--data-root", str(root), "--sequence", seq, "--frames", frames,
                     "--rows", "laser-only", "ef2", "ef2+refine", "--json", "--output", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert json.loads(out.read_text()) == res
    rows = {r["name"]: r for r in res["rows"]}
    for name in ("laser-only", "ef2"):
        m = rows[name]["metrics_2d"]["lidar/all/metric"]
        assert 0 < m["abs_rel"] < 1.0 and np.isfinite(m["rmse"]), (name, m)
    for name in ("laser-only", "ef2", "ef2+refine"):
        assert np.isfinite(rows[name]["emd_m"]) and rows[name]["emd_m"] > 0, name


@pytest.mark.slow
def test_figures_on_real_04(tmp_path):
    assert cli.main(["figures", "--data-root", str(ODO_ROOT), "--sequence", "04", "--frames", "20",
                     "--out", str(tmp_path), "--formats", "png", "--variants", "ef2+refine", "laser-only"]) == 0
    pngs = sorted(p.name for p in tmp_path.rglob("*.png"))
    assert pngs, "no figure written"
    import cv2

    img = cv2.imread(str(tmp_path / pngs[0]))
    assert img is not None and img.std() > 5  # a picture, not a blank page


@pytest.mark.slow
def test_viewer_opens_real_04_with_the_shipped_weights(tmp_path):
    from viewer_helpers import free_port

    from fm_viewer.app import AppConfig, ViewerApp

    app = ViewerApp(AppConfig(port=free_port(), bookmarks=tmp_path / "bookmarks.json",
                              sessions_dir=tmp_path / "sessions", variant="ef2"))
    try:
        assert app.open(ODO_ROOT, "04"), app.errors
        key = app.opened.state.key()
        assert app.wait_drawn(key, 120), f"frame {key} was not drawn; errors: {app.errors}"
        hat = app.scene.clouds["pl_hat"].points
        assert len(hat) > 1000 and np.isfinite(hat).all()
        assert app.scene.clouds["map"].visible and len(app.scene.clouds["map"].points) > 10_000
    finally:
        app.stop()


@pytest.mark.slow
def test_train_depth_leaves_out_an_unreadable_frame(tmp_path, capsys, caplog, monkeypatch):
    """A copy of the raw drive's frames 0-7 whose frame 4 scan is 7 bytes short: training goes on
    without it (and without the targets that would need it as a source) and says so."""
    import shutil

    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))
    date = RAW_ROOT / "2011_09_26"
    dst = tmp_path / "raw" / "2011_09_26"
    for sub in ("image_02/data", "velodyne_points/data"):
        (dst / RAW_DRIVE / sub).mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        shutil.copy(date / name, dst / name)
    for i in range(8):
        for sub, ext in (("image_02/data", "png"), ("velodyne_points/data", "bin")):
            shutil.copy(date / RAW_DRIVE / sub / f"{i:010d}.{ext}", dst / RAW_DRIVE / sub / f"{i:010d}.{ext}")
    bad = dst / RAW_DRIVE / "velodyne_points" / "data" / "0000000004.bin"
    bad.write_bytes(bad.read_bytes()[:-7])
    run = tmp_path / "run"
    with caplog.at_level("WARNING"):
        assert cli.main(["train-depth", *TINY, "--fusion", "ef2", "--steps", "1", "--run-dir", str(run),
                         "--source", f"{tmp_path / 'raw'}:{RAW_DRIVE}"]) == 0
    assert "1 frames left out (unreadable)" in capsys.readouterr().out
    assert sum(r.getMessage().startswith("train: skipping frame 4") and "0000000004.bin" in r.getMessage()
               for r in caplog.records) == 1  # (odometry says so once more: kiss-icp bridges the gap)
    resolved = json.loads((run / "config.json").read_text())["data_resolved"]
    assert resolved["samples"] == 3  # targets 1, 2 and 6: every other one needs frame 4
