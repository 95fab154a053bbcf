"""KITTI's annotated depth (``data_depth_annotated``) as ground truth: the reader, ``eval
--depth-gt-root`` on a synthetic sequence whose depth is written as annotated-depth PNGs, the real
five frames of drive 0001, and bad input (one line, exit code 2)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fusionmapping.checkpoint_paths import checkpoint_path
from fusionmapping.cli import main as cli_main
from fusionmapping.data import open_sequence
from fusionmapping.data.kitti_depth import (
    GROUNDTRUTH_SUBDIR,
    annotated_depth_dir,
    annotated_depth_file,
    read_annotated_depth,
    write_annotated_depth,
)
from fusionmapping.errors import DataError
from fusionmapping.evaluation.evaluate import EvalConfig, evaluate, markdown
from fusionmapping.evaluation.metrics import METRIC_NAMES, depth_metrics, garg_crop_mask
from fusionmapping.models.depth import DepthNetConfig, FusionDepthNet
from fusionmapping.pipeline import Pipeline, PipelineConfig

KITTI_REAL = Path(os.environ.get("FM_KITTI_REAL") or Path(__file__).resolve().parents[1].parent / "shared" / "kitti-real")
DRIVE_0001 = "2011_09_26_drive_0001_sync"


def _write_gt(root: Path, seq, frames, keep: np.ndarray | None = None) -> Path:
    """``root/train/<seq>/proj_depth/groundtruth/image_02/<frame:010d>.png`` from the frames' dense
    depth (``keep``: the (H, W) pixels given a value; 0 elsewhere)."""
    d = root / "train" / seq.name / GROUNDTRUTH_SUBDIR
    for i in frames:
        f = seq[i]
        depth = f.gt_depth_m if keep is None else np.where(keep, f.gt_depth_m, 0)
        write_annotated_depth(d / f"{int(f.name):010d}.png", depth)
    return d


def _eval_json(capsys, *args: str) -> tuple[dict, str]:
    capsys.readouterr()
    assert cli_main(["eval", *args, "--json", "--no-progress", "--no-emd", "--threads", "1"]) == 0
    out, err = capsys.readouterr()
    return json.loads(out), err


def _fails(capsys, args: list[str], *needles: str) -> str:
    capsys.readouterr()
    assert cli_main(["eval", *args, "--no-progress", "--no-emd", "--threads", "1"]) == 2
    out, err = capsys.readouterr()
    last = err.strip().splitlines()[-1]
    assert out == "" and "Traceback" not in err and last.startswith("error: "), err
    for n in needles:
        assert n in last, f"{n!r} not in {last!r}"
    return last


# ---- the reader --------------------------------------------------------------------------------


def test_annotated_depth_round_trips_at_a_256th_of_a_metre(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 90.0, (37, 53)).astype(np.float32)
    depth[::4] = 0                                   # no ground truth
    path = tmp_path / "0000000005.png"
    write_annotated_depth(path, depth)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (37, 53)
    np.testing.assert_array_equal(raw, np.round(depth.astype(np.float64) * 256).astype(np.uint16))
    back = read_annotated_depth(path, (53, 37))
    assert back.dtype == np.float32 and np.all(back[::4] == 0)
    assert np.abs(back - depth).max() <= 1 / 512 + 1e-6
    m = depth_metrics(depth, back)                  # a perfect prediction scores ~0
    assert m.abs_rel < 1e-4 and m.rmse < 2e-3 and m.delta1 == 1.0
    assert m.num_pixels == int(((back > 1e-3) & (back < 80)).sum())


def test_annotated_depth_dir_accepts_the_root_its_split_folder_or_the_drive_folder(tmp_path):
    gt = tmp_path / "data_depth_annotated" / "val" / DRIVE_0001 / GROUNDTRUTH_SUBDIR
    gt.mkdir(parents=True)
    for root in (tmp_path / "data_depth_annotated", gt.parents[3], gt.parents[2]):
        assert annotated_depth_dir(root, DRIVE_0001) == gt
    with pytest.raises(DataError, match="holds the annotated depth of 2011_09_26_drive_0001_sync, not of x_sync"):
        annotated_depth_dir(gt.parents[2], "x_sync")
    with pytest.raises(DataError, match=r"no annotated depth of 2011_09_26_drive_0002_sync: expected \{train,val\}"):
        annotated_depth_dir(tmp_path / "data_depth_annotated", "2011_09_26_drive_0002_sync")
    with pytest.raises(DataError, match="--depth-gt-root not found"):
        annotated_depth_dir(tmp_path / "nope", DRIVE_0001)
    (gt / "0000000025.png").write_bytes(b"")
    assert annotated_depth_file(gt, "0000000025") == gt / "0000000025.png"
    assert annotated_depth_file(gt, "000025") == gt / "0000000025.png"      # by number, as KITTI names them
    assert annotated_depth_file(gt, "0000000026") is None


def test_garg_crop_is_monodepth2s_on_a_kitti_image():
    m = garg_crop_mask(375, 1242)
    rows, cols = np.nonzero(m)
    assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (153, 371, 44, 1197)
    assert m.sum() == (371 - 153) * (1197 - 44)


# ---- eval on a synthetic sequence ---------------------------------------------------------------


@pytest.fixture(scope="module")
def ef2_weights(tmp_path_factory):
    d = tmp_path_factory.mktemp("weights_gt")
    torch.manual_seed(0)
    FusionDepthNet(DepthNetConfig(fusion="ef2", width_mult=0.25, height=64, width=208)).save_checkpoint(
        checkpoint_path("depth", "ef2", d), step=2)
    return d


def test_annotated_depth_of_the_dense_truth_scores_as_the_dense_truth(synth_small, ef2_weights, tmp_path):
    """The dense ground truth, written at KITTI's 1/256 m, gives the dense table's numbers (to the
    quantisation) for every row and pixel set: same frames, same pixels, same rules."""
    root, seq_id = synth_small
    seq = open_sequence(root, seq_id)
    _write_gt(tmp_path / "gt", seq, range(len(seq)))
    res = evaluate(EvalConfig(data_root=root, sequence=seq_id, weights_dir=ef2_weights, rows=("laser-only", "ef2"),
                              pose_source="ground-truth", no_emd=True, threads=1, progress=False,
                              depth_gt_root=tmp_path / "gt"))
    assert res["depth_gt"]["num_frames"] == len(seq) and res["depth_gt"]["missing_frames"] == []
    assert res["depth_gt"]["crop"] == "none" and res["depth_protocol"]["annotated_crop"] == "none"
    for r in res["rows"]:
        for region in ("all", "outside_mask", "inside_mask"):
            for scaling in ("metric", "median"):
                a = r["metrics_2d"][f"annotated/{region}/{scaling}"]
                d = r["metrics_2d"][f"dense/{region}/{scaling}"]
                assert abs(a["num_pixels"] - d["num_pixels"]) <= 0.001 * d["num_pixels"], (r["name"], region)
                assert a["abs_rel"] == pytest.approx(d["abs_rel"], abs=1e-3), (r["name"], region, scaling)
                assert a["rmse"] == pytest.approx(d["rmse"], abs=5e-3), (r["name"], region, scaling)
                assert a["delta1"] == pytest.approx(d["delta1"], abs=2e-3), (r["name"], region, scaling)
        assert r["metrics_2d"]["annotated/all/metric"]["abs_rel"] > 0.01          # laser-only and ef2 are not exact
    assert res["rows"][0]["metrics_2d"]["annotated/all/metric"] != res["rows"][1]["metrics_2d"]["annotated/all/metric"]


def _numpy_metrics(preds: list[np.ndarray], gts: list[np.ndarray], crop: np.ndarray | None) -> dict[str, float]:
    """Monodepth2's evaluation written out: GT in (1e-3, 80) m, prediction clipped, frame means."""
    per = []
    for p, g in zip(preds, gts):
        ok = (g > 1e-3) & (g < 80)
        if crop is not None:
            ok &= crop
        gg, pp = g[ok].astype(np.float64), np.clip(p[ok].astype(np.float64), 1e-3, 80)
        th = np.maximum(gg / pp, pp / gg)
        per.append([np.mean(np.abs(gg - pp) / gg), np.mean((gg - pp) ** 2 / gg), np.sqrt(np.mean((gg - pp) ** 2)),
                    np.sqrt(np.mean((np.log(gg) - np.log(pp)) ** 2)), np.mean(th < 1.25), np.mean(th < 1.25**2),
                    np.mean(th < 1.25**3), ok.sum()])
    per = np.array(per)
    out = dict(zip(METRIC_NAMES, per[:, :7].mean(0)))
    out["num_pixels"] = int(per[:, 7].sum())
    return out


def test_eval_annotated_metrics_equal_numpy_on_the_same_pixels_and_a_frame_without_gt_is_left_out(
        synth_small, tmp_path, capsys, caplog):
    root, seq_id = synth_small
    seq = open_sequence(root, seq_id)
    H, W = seq.calib.height, seq.calib.width
    vv, uu = np.mgrid[:H, :W]
    keep = ((uu * 7 + vv * 3) % 5 == 0) & (vv > H // 3)          # sparse, lower part: like KITTI's
    scored = [1, 2, 3]                                            # frame 0 has no file
    _write_gt(tmp_path / "gt", seq, scored, keep)
    laser = Pipeline.laser_only(PipelineConfig(pose_source="ground-truth", compute_metrics=False))
    preds = [laser.process(seq, i, local_map=None).depth_m for i in scored]
    gts = [np.where(keep, np.round(seq[i].gt_depth_m.astype(np.float64) * 256) / 256, 0) for i in scored]
    args = ["--data-root", str(root), "--sequence", seq_id, "--rows", "laser-only", "--pose-source", "ground-truth",
            "--depth-gt-root", str(tmp_path / "gt")]
    lidar = None
    for crop in ("none", "garg"):
        caplog.clear()
        with caplog.at_level("WARNING", logger="fusionmapping.evaluation.evaluate"):
            res, _ = _eval_json(capsys, *args, "--depth-gt-crop", crop)
        warn = [r.getMessage() for r in caplog.records if "annotated depth" in r.getMessage()]
        assert len(warn) == 1 and "\n" not in warn[0], warn
        assert "1 of 4 frames (000000)" in warn[0] and "scores the other 3" in warn[0], warn
        assert res["depth_gt"]["missing_frames"] == [{"index": 0, "name": "000000"}]
        assert res["depth_gt"]["num_frames"] == 3 and res["num_evaluated"] == 4
        got = res["rows"][0]["metrics_2d"]["annotated/all/metric"]
        want = _numpy_metrics(preds, gts, garg_crop_mask(H, W) if crop == "garg" else None)
        assert got["num_pixels"] == want["num_pixels"]
        for k in METRIC_NAMES:
            assert got[k] == pytest.approx(want[k], abs=1e-6), (crop, k)
        # the crop is the annotated depth's only: the projected-LiDAR numbers are the same in both runs
        assert lidar is None or res["rows"][0]["metrics_2d"]["lidar/all/metric"] == lidar
        lidar = res["rows"][0]["metrics_2d"]["lidar/all/metric"]
        md = markdown(res)
        header = "## metric depth vs KITTI annotated depth (data_depth_annotated, all GT pixels, 0.001 < d < 80 m, "
        assert header + ("no crop" if crop == "none" else "Garg crop") + "; 3 frames; none for 1: 000000)" in md
        assert "## Table I: metric depth vs projected LiDAR (all GT pixels, 0.001 < d < 80 m, no crop)" in md
    # with the crop fewer pixels count and the numbers change
    assert got["num_pixels"] < _numpy_metrics(preds, gts, None)["num_pixels"]


def test_eval_without_depth_gt_root_has_no_annotated_table(synth_small):
    root, seq_id = synth_small
    res = evaluate(EvalConfig(data_root=root, sequence=seq_id, frames="1:2", rows=("laser-only",),
                              pose_source="ground-truth", no_emd=True, threads=1, progress=False))
    assert res["depth_gt"] is None and res["rows"][0]["metrics_2d"]["annotated/all/metric"] is None
    assert "annotated" not in markdown(res)


# ---- bad input: one line, exit code 2 -----------------------------------------------------------


def test_bad_annotated_depth_is_one_line_naming_the_file(synth_small, tmp_path, capsys):
    root, seq_id = synth_small
    seq = open_sequence(root, seq_id)
    H, W = seq.calib.height, seq.calib.width
    args = ["--data-root", str(root), "--sequence", seq_id, "--rows", "laser-only", "--pose-source", "ground-truth",
            "--frames", "1:2"]
    gt = tmp_path / "gt" / "train" / seq_id / GROUNDTRUTH_SUBDIR
    gt.mkdir(parents=True)
    f = gt / "0000000001.png"
    cv2.imwrite(str(f), np.full((H // 2, W), 2560, np.uint16))                      # another size
    _fails(capsys, args + ["--depth-gt-root", str(tmp_path / "gt")], str(f), f"is {W}x{H // 2} pixels",
           f"the image is {W}x{H}")
    cv2.imwrite(str(f), np.full((H, W), 10, np.uint8))                               # 8-bit
    _fails(capsys, args + ["--depth-gt-root", str(tmp_path / "gt")], str(f), "16-bit", "uint8")
    cv2.imwrite(str(f), np.full((H, W, 3), 2560, np.uint16))                         # 16-bit colour
    _fails(capsys, args + ["--depth-gt-root", str(tmp_path / "gt")], str(f), "single-channel 16-bit")
    f.write_bytes(f.read_bytes()[:100])                                              # truncated
    _fails(capsys, args + ["--depth-gt-root", str(tmp_path / "gt")], str(f), "corrupt PNG")
    _fails(capsys, args + ["--depth-gt-root", str(tmp_path / "missing")], str(tmp_path / "missing"),
           "--depth-gt-root not found")
    _fails(capsys, args + ["--depth-gt-root", str(f)], str(f), "--depth-gt-root is not a folder")
    _fails(capsys, args + ["--depth-gt-root", str(tmp_path)], str(tmp_path), f"no annotated depth of {seq_id}")


# ---- the real five frames of drive 0001 ---------------------------------------------------------


@pytest.mark.kitti
@pytest.mark.slow
@pytest.mark.skipif(not (KITTI_REAL / "raw" / "2011_09_26" / DRIVE_0001).is_dir()
                    or not (KITTI_REAL / "depth" / "train" / DRIVE_0001).is_dir(),
                    reason=f"real KITTI drive 0001 and its annotated depth not found at {KITTI_REAL} (set FM_KITTI_REAL)")
def test_real_drive_0001_against_both_ground_truths_with_the_shipped_weights():
    rows = ("laser-only", "none", "ef1", "ef2", "ef3")
    res = evaluate(EvalConfig(data_root=KITTI_REAL / "raw", sequence=DRIVE_0001, rows=rows, threads=1, progress=False,
                              no_emd=True, depth_gt_root=KITTI_REAL / "depth"))
    assert res["num_frames"] == res["num_evaluated"] == 5 and res["skipped_frames"] == []
    gt = res["depth_gt"]
    assert gt["num_frames"] == 5 and gt["missing_frames"] == [] and gt["dir"].endswith(f"train/{DRIVE_0001}/"
                                                                                         "proj_depth/groundtruth/image_02")
    assert [r["name"] for r in res["rows"]] == list(rows)
    for r in res["rows"]:
        assert r["skipped"] is None, r
        ann, lid = r["metrics_2d"]["annotated/all/metric"], r["metrics_2d"]["lidar/all/metric"]
        for m in (ann, lid):
            assert all(np.isfinite(m[k]) for k in METRIC_NAMES) and 0 <= m["delta1"] <= m["delta2"] <= m["delta3"] <= 1
        # 11 accumulated scans against one: several times the pixels (about 19 % of the image against 5 %)
        assert ann["num_pixels"] > 3 * lid["num_pixels"], r["name"]
        assert ann["num_pixels"] < 0.2 * 5 * 1242 * 375
        assert r["emd_m"] is None and r["frames_3d"] == 0           # five frames 20 apart: no Map_t
    lo = res["rows"][0]["metrics_2d"]["annotated/all/metric"]
    assert lo["abs_rel"] < 0.2 and lo["delta1"] > 0.8, lo             # the laser-only depth is close on this drive
    md = markdown(res)
    assert "KITTI annotated depth (data_depth_annotated, all GT pixels, 0.001 < d < 80 m, no crop; 5 frames)" in md
    assert "| laser-only |" in md and " NA | NA |" in md
