"""``fusionmapping train-refine`` and ``fusionmapping eval`` end to end on a tiny synthetic sequence."""

from __future__ import annotations

import json

import pytest
import torch

from fusionmapping.checkpoint import load_checkpoint
from fusionmapping.checkpoint_paths import checkpoint_path
from fusionmapping.cli import main as cli_main
from fusionmapping.errors import ConfigError
from fusionmapping.evaluation.evaluate import ROWS, EvalConfig, evaluate, markdown, parse_frames
from fusionmapping.models.depth import DepthNetConfig, FusionDepthNet
from fusionmapping.models.refine import RefineConfig, RefineNet, save_refine_checkpoint


@pytest.fixture(scope="module")
def data(synth_small):
    return synth_small


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    d = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    for fusion in ("none", "ef1", "ef2", "ef3"):
        FusionDepthNet(DepthNetConfig(fusion=fusion, width_mult=0.25, height=64, width=208)).save_checkpoint(
            checkpoint_path("depth", fusion, d), step=2)
    return d


def test_parse_frames():
    assert parse_frames(None, 5) == [0, 1, 2, 3, 4]
    assert parse_frames("1:3", 5) == [1, 2]
    assert parse_frames(":2", 5) == [0, 1] and parse_frames("3:", 5) == [3, 4]
    assert parse_frames("-2:", 5) == [3, 4]
    assert parse_frames("0:5:2", 5) == [0, 2, 4] and parse_frames("4,1", 5) == [1, 4]
    for bad in ("a:b", "4:2", "0:9", "1:2:0", "1:2:3:4", "5", ""):
        with pytest.raises(ConfigError):
            parse_frames(bad, 5)


@pytest.fixture(scope="module")
def weights_with_refine(weights):
    """The depth weights plus an untrained F_refine behind ef2 (eval only needs a valid file)."""
    torch.manual_seed(0)
    save_refine_checkpoint(checkpoint_path("refine", "ef2", weights), RefineNet(RefineConfig(hidden_xy=(16,), hidden_z=(16,))),
                           step=1, extra={"depth_variant": "ef2", "depth_resolution": [64, 208]})
    return weights


@pytest.mark.slow
def test_train_refine_resumes_to_the_new_step_count_and_refuses_a_changed_config(data, weights, tmp_path, capsys):
    root, seq = data
    run = tmp_path / "run"
    args = ["train-refine", "--depth-ckpt", str(weights / "depth_ef2.pt"), "--data-root", str(root),
            "--sequence", seq, "--poses", "gt", "--run-dir", str(run), "--frames-per-step", "2",
            "--points-per-frame", "512", "--eval-points", "2000", "--hidden-xy", "16", "--hidden-z", "16",
            "--threads", "1", "--no-progress"]
    assert cli_main(args + ["--steps", "3"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["final_step"] == 3
    assert cli_main(args + ["--steps", "5", "--resume"]) == 0
    ck = load_checkpoint(run / "checkpoints" / "last.pt", kind="fusionmapping.refine")
    assert ck.step == 5 and ck.extra["depth_variant"] == "ef2" and ck.extra["depth_resolution"] == [64, 208]
    assert (run / "config.json").is_file() and json.loads((run / "run.json").read_text())["final_step"] == 5
    # resuming the finished run trains nothing and keeps the checkpoint and its loss
    mtime = (run / "checkpoints" / "last.pt").stat().st_mtime_ns
    assert cli_main(["train-refine", "--run-dir", str(run), "--resume", "--no-progress"]) == 0   # the short form
    assert (run / "checkpoints" / "last.pt").stat().st_mtime_ns == mtime
    assert json.loads((run / "run.json").read_text())["final_loss"] == ck.extra["loss"] is not None
    assert cli_main(args + ["--steps", "6", "--resume", "--lr", "0.5"]) == 2
    assert "cannot resume" in capsys.readouterr().err
    assert cli_main(["train-refine", "--run-dir", str(run), "--resume", "--points-per-frame", "256"]) == 2
    assert "points_per_frame: checkpoint 512 != now 256" in capsys.readouterr().err


@pytest.mark.slow
def test_eval_table_has_every_row_with_2d_and_3d_metrics(data, weights_with_refine):
    root, seq = data
    cfg = EvalConfig(data_root=root, sequence=seq, frames="2:4", weights_dir=weights_with_refine,
                     pose_source="ground-truth", emd_points=128, emd_draws=1, threads=1, progress=False)
    res = evaluate(cfg)
    assert res["num_frames"] == 2 and res["synthetic"] and [r["name"] for r in res["rows"]] == list(ROWS)
    rows = {r["name"]: r for r in res["rows"]}
    assert rows["laser-only"]["checkpoint"] is None and rows["ef1"]["checkpoint"].endswith("depth_ef1.pt")
    assert rows["ef2+refine"]["refine_checkpoint"].endswith("refine_ef2.pt")
    for name in ("laser-only", "none", "ef1", "ef2", "ef3"):
        r = rows[name]
        assert r["skipped"] is None and r["emd_m"] > 0 and r["efs_m2"] > 0 and r["frames_3d"] == 2
        for key in ("lidar/all/metric", "lidar/all/median", "lidar/outside_mask/metric", "dense/all/metric",
                    "dense/outside_mask/median"):
            m = r["metrics_2d"][key]
            assert 0 <= m["delta1"] <= m["delta2"] <= m["delta3"] <= 1 and m["abs_rel"] >= 0
        assert r["metrics_2d"]["lidar/all/median"]["scale"] != 1.0
    # inside the 3D-Mask laser-only copies the mask depth (the laser's): its best region
    lo = rows["laser-only"]["metrics_2d"]
    assert lo["dense/inside_mask/metric"]["abs_rel"] < lo["dense/all/metric"]["abs_rel"], lo
    # and every network row scores its own depth there (keep_laser_depth off, the default)
    for name in ("none", "ef1", "ef2", "ef3"):
        assert rows[name]["metrics_2d"]["dense/inside_mask/metric"] != lo["dense/inside_mask/metric"], name
    ref = rows["ef2+refine"]
    assert ref["metrics_2d"]["lidar/all/metric"] is None          # NA, as in the paper
    assert ref["emd_hat_m"] == pytest.approx(rows["ef2"]["emd_m"]) and ref["efs_m2"] is not None
    md = markdown(res)
    assert "| ef2+refine |" in md and "depth_ef3.pt" in md and "dense ground-truth" in md
    assert "inside the 3D-Mask" in md


def test_eval_keep_laser_depth_scores_the_lasers_depth_inside_the_mask(data, weights):
    """By default a fused row scores F_est's own depth inside the 3D-Mask; ``--keep-laser-depth``
    pastes the laser's there, so the row's inside-the-mask scores are laser-only's."""
    root, seq = data
    inside = "dense/inside_mask/metric"
    by_setting = {}
    for keep in (False, True):
        cfg = EvalConfig(data_root=root, sequence=seq, frames="2:3", weights_dir=weights, rows=("laser-only", "ef2"),
                         pose_source="ground-truth", no_emd=True, keep_laser_depth=keep, threads=1, progress=False)
        by_setting[keep] = {r["name"]: r["metrics_2d"][inside] for r in evaluate(cfg)["rows"]}
    assert by_setting[True]["ef2"] == by_setting[True]["laser-only"]
    assert by_setting[False]["ef2"]["abs_rel"] > by_setting[False]["laser-only"]["abs_rel"] + 0.05   # an untrained ef2


def test_eval_cli_skips_a_row_without_default_weights_and_fails_on_a_missing_named_one(data, weights, tmp_path,
                                                                                      capsys):
    root, seq = data
    partial = tmp_path / "weights"
    partial.mkdir()
    (partial / "depth_ef2.pt").write_bytes((weights / "depth_ef2.pt").read_bytes())   # no depth_ef3.pt
    assert cli_main(["eval", "--data-root", str(root), "--sequence", seq, "--frames", "3:4", "--weights-dir",
                     str(partial), "--pose-source", "ground-truth", "--rows", "laser-only", "ef3", "--no-emd",
                     "--json", "--no-progress"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert js["rows"][1]["skipped"].startswith("no checkpoint at") and js["rows"][0]["emd_m"] is None
    assert cli_main(["eval", "--data-root", str(root), "--sequence", seq, "--rows", "ef1", "--ckpt-ef1",
                     str(tmp_path / "nope.pt"), "--no-progress"]) == 2
    assert "nope.pt" in capsys.readouterr().err
