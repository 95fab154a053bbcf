"""``fusionmapping train-depth``: smoke runs, learning, resume after kill -9, DDP with gloo."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _fest_scene import CorridorSequence, band_mask

from fusionmapping.checkpoint import load_checkpoint
from fusionmapping.data import open_sequence
from fusionmapping.data.synth import SynthConfig, generate
from fusionmapping.errors import ConfigError
from fusionmapping.models.depth import FUSION_VARIANTS, DepthNetConfig, FusionDepthNet, load_depth_checkpoint
from fusionmapping.train.common import DataConfig, batch_indices, check_resumable, jsonable, step_decay_lr
from fusionmapping.train.datasets import DepthDataset, collate_depth
from fusionmapping.train.depth import TrainDepthConfig, main, train
from fusionmapping.train.losses import DepthLossConfig, self_supervised_loss

TINY = ["--height", "64", "--width", "192", "--width-mult", "0.25", "--batch-size", "2", "--threads", "1",
        "--no-progress"]


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """A small synthetic sequence from the project's generator (6 frames, 384 x 116)."""
    return generate(SynthConfig(num_frames=6, image_width=384, image_height=116, lidar_columns=720, seed=3),
                    tmp_path_factory.mktemp("synth"))


def _data_args(root: Path) -> list[str]:
    return ["--data-root", str(root), "--sequence", "00"]


def test_warp_with_synthetic_ground_truth(synth_root):
    """The warp test again, on the generator's own images, depth and poses."""
    from fusionmapping.geometry import invert_T
    from fusionmapping.train.common import camera_poses
    from fusionmapping.train.losses import photometric_error, warp

    seq = open_sequence(synth_root, "00")
    P = camera_poses(seq, "gt")
    target, source = seq[2], seq[3]
    img = lambda a: torch.from_numpy(a / 255.0).float().permute(2, 0, 1)[None]  # noqa: E731
    depth = torch.from_numpy(target.gt_depth_m)[None, None]
    K = torch.tensor(seq.calib.K, dtype=torch.float32)[None]

    def median_error(T: np.ndarray) -> float:
        warped, valid = warp(img(source.image), depth.clamp(min=0.1), K, torch.tensor(T, dtype=torch.float32)[None])
        return float(photometric_error(warped, img(target.image))[valid & (depth > 0)].median())

    right = median_error(invert_T(P[3]) @ P[2])
    reversed_, identity = median_error(invert_T(P[2]) @ P[3]), median_error(np.eye(4))
    assert right < 0.05 and reversed_ > 4 * right and identity > 4 * right, (right, reversed_, identity)


@pytest.mark.slow
@pytest.mark.parametrize("fusion", FUSION_VARIANTS)
def test_two_step_smoke_train_per_variant(fusion, synth_root, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))
    run = tmp_path / "run"
    poses = ["--poses", "odometry"] if fusion == "ef2" else ["--poses", "gt"]  # the default path once
    probe = [] if fusion == "none" else ["--no-cost-probe"]
    argv = [*_data_args(synth_root), *poses, *TINY, *probe, "--fusion", fusion, "--steps", "2",
            "--run-dir", str(run)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    if fusion == "none":
        assert "ms/step" in out and "GFLOPs/step" in out
    ckpt = load_checkpoint(run / "checkpoints" / "last.pt", kind="fusionmapping.depth")
    assert ckpt.step == 2 and ckpt.optimizer_state is not None
    assert ckpt.model_config["fusion"] == fusion
    config = json.loads((run / "config.json").read_text())
    assert config["model"]["fusion"] == fusion and config["steps"] == 2
    assert config["data_resolved"]["frames"] == 6 and config["data"]["poses"] == poses[1]
    info = json.loads((run / "run.json").read_text())
    assert info["final_step"] == 2 and np.isfinite(info["final_loss"])
    model = FusionDepthNet.from_checkpoint(run / "checkpoints" / "last.pt")
    assert model.config.height == 64 and model.config.width_mult == 0.25


def test_loss_falls_on_a_small_sequence(tmp_path):
    seq = CorridorSequence(num_frames=10, height=128, width=384)
    mask_fn = band_mask(seq)
    cfg = TrainDepthConfig(model=DepthNetConfig(fusion="ef2", width_mult=0.25, height=64, width=192),
                           data=DataConfig(poses="gt"), run_dir=tmp_path / "run", steps=20, batch_size=2,
                           lr=3e-3, lr_decay_at=1.0, threads=1, progress=False, cost_probe=False)
    ds = DepthDataset(seq, seq.poses_world_cam2, height=64, width=192, mask_fn=mask_fn)
    everything = collate_depth([ds[i] for i in range(len(ds))])

    def loss_of(model: FusionDepthNet) -> float:
        model.train()  # batch statistics, as in training
        with torch.no_grad():
            out = model(everything.image, everything.mask_depth_m)
            return float(self_supervised_loss(out, target=everything.image, sources=everything.sources,
                                              K=everything.K, T_source_target=everything.T_source_target,
                                              config=DepthLossConfig()).photometric)

    torch.manual_seed(cfg.seed)
    before = loss_of(FusionDepthNet(cfg.model))
    result = train(cfg, sequence=seq, mask_fn=mask_fn)
    after = loss_of(load_depth_checkpoint(result.checkpoint)[0])
    assert result.final_step == 20 and len(result.losses) == 20
    assert after < 0.6 * before, (before, after)


def test_sample_order_is_a_pure_function_of_seed_step_and_rank():
    kw = dict(num_samples=5, batch_size=2, seed=7)
    one = [batch_indices(s, 0, world_size=1, **kw) for s in range(5)]
    assert one == [batch_indices(s, 0, world_size=1, **kw) for s in range(5)]
    flat = [i for b in one for i in b]
    assert sorted(flat[:5]) == list(range(5)) and sorted(flat[5:10]) == list(range(5))  # epochs
    two = [batch_indices(0, r, world_size=2, **kw) for r in range(2)]
    assert len(set(two[0]) | set(two[1])) == 4  # ranks never share a sample within a step


def test_a_run_saved_before_an_option_existed_resumes_while_the_option_keeps_its_default(tmp_path):
    import dataclasses

    keys = ("model", "loss", "lr")
    now = TrainDepthConfig(loss=DepthLossConfig())
    saved = jsonable(dataclasses.asdict(now))
    del saved["loss"]["mask_weight"]                     # a run written before --mask-weight existed
    check_resumable(saved, now, keys, tmp_path / "last.pt")
    with pytest.raises(ConfigError, match=r"last\.pt: cannot resume.*loss"):
        check_resumable(saved, dataclasses.replace(now, loss=DepthLossConfig(mask_weight=0.1)), keys,
                        tmp_path / "last.pt")
    with pytest.raises(ConfigError, match="lr: checkpoint"):
        check_resumable(saved, dataclasses.replace(now, lr=now.lr * 2), keys, tmp_path / "last.pt")


def test_resume_takes_every_option_left_out_from_the_saved_config(tmp_path):
    """--resume: the run's config.json is the default of every option; a repeatable option
    (--source) given with it replaces the saved list rather than adding to it (open_run then
    refuses a different one, naming data); a malformed field is one line naming the file."""
    from fusionmapping.train.common import RUN_CONFIG, parse_train_cli, run_folder

    run = tmp_path / "run"
    started = TrainDepthConfig(data=DataConfig(source=("/d:00", "/d:01@2"), poses="gt"), lr=3e-4, steps=9,
                               model=DepthNetConfig(fusion="ef1", height=64, width=192),
                               encoder_weights=tmp_path / "enc.pt", run_dir=run)
    run.mkdir()
    (run / RUN_CONFIG).write_text(json.dumps(jsonable(dataclasses.asdict(started)) | {"world_size": 1}))

    def parse(*argv: str) -> TrainDepthConfig:
        return parse_train_cli(TrainDepthConfig, list(argv), "t", lambda c: run_folder(c.run_dir, "x"))

    short = parse("--run-dir", str(run), "--resume")
    assert short == dataclasses.replace(started, resume=True)
    assert parse("--run-dir", str(run), "--resume", "--source", "/d:00", "--source", "/d:01@2") == short
    assert parse("--run-dir", str(run), "--resume", "--steps", "20").steps == 20
    assert parse("--run-dir", str(run), "--resume", "--source", "/e:00").data.source == ("/e:00",)
    assert parse("--run-dir", str(run), "--resume", "--lr", "1e-3").lr == 1e-3   # refused later by open_run
    assert parse("--run-dir", str(tmp_path / "none"), "--resume").lr == TrainDepthConfig().lr
    # an option valid only beside a saved one: --confidence-weight needs the run's --prior confidence
    with_prior = dataclasses.replace(started, model=dataclasses.replace(started.model, prior="confidence"),
                                     loss=DepthLossConfig(lidar_weight=1.0))
    (run / RUN_CONFIG).write_text(json.dumps(jsonable(dataclasses.asdict(with_prior))))
    assert parse(f"--run-dir={run}", "--resume", "--confidence-weight", "1").loss.confidence_weight == 1.0
    with pytest.raises(ConfigError, match="--confidence-weight"):
        parse("--run-dir", str(run), "--confidence-weight", "1")        # without --resume: the defaults
    (run / RUN_CONFIG).write_text(json.dumps({"batch_size": 2, "model": "ef1"}))
    with pytest.raises(ConfigError, match=r"config\.json: field 'model'"):
        parse("--run-dir", str(run), "--resume")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "fusionmapping.cli", "train-depth", *args]


@pytest.mark.slow
def test_resume_after_kill_9_reaches_the_same_step_and_weights(synth_root, tmp_path):
    steps = 6
    common = [*_data_args(synth_root), "--poses", "gt", *TINY, "--fusion", "ef1", "--steps", str(steps),
              "--no-cost-probe"]
    run = tmp_path / "killed"
    ckpt_path = run / "checkpoints" / "last.pt"
    proc = subprocess.Popen(_cli(*common, "--run-dir", str(run), "--checkpoint-every", "1"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 120
        killed_at = None
        while time.monotonic() < deadline and proc.poll() is None:
            if ckpt_path.is_file():
                killed_at = load_checkpoint(ckpt_path).step
                if killed_at >= 1:
                    os.kill(proc.pid, signal.SIGKILL)
                    break
            time.sleep(0.05)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]
    assert killed_at is not None and killed_at < steps
    # the atomic writes left a loadable checkpoint, whatever the moment of the kill
    assert load_checkpoint(ckpt_path).step >= killed_at

    # without --resume the run folder is protected
    with pytest.raises(ConfigError, match="--resume"):
        main([*common, "--run-dir", str(run)])
    # a resumed run must not silently change the recipe: a differing option is refused by name,
    # given in full or alone beside the short form
    with pytest.raises(ConfigError, match=r"cannot resume.*lr: checkpoint 0\.0001 != now 0\.01"):
        main([*common, "--run-dir", str(run), "--resume", "--lr", "0.01"])
    with pytest.raises(ConfigError, match=r"cannot resume.*model: checkpoint"):
        main(["--run-dir", str(run), "--resume", "--fusion", "ef2"])
    # the short form of the module docstring: the run's saved config.json supplies every option,
    # and an option given with it that equals the saved value is accepted
    assert main(["--run-dir", str(run), "--resume", "--batch-size", "2", "--no-progress"]) == 0
    resumed = load_checkpoint(ckpt_path)
    assert resumed.step == steps
    # resuming a finished run trains nothing and keeps the checkpoint (and its loss) as it was
    loss = resumed.extra["loss"]
    assert loss is not None and np.isfinite(loss)
    mtime = ckpt_path.stat().st_mtime_ns
    assert main([*common, "--run-dir", str(run), "--resume"]) == 0
    assert ckpt_path.stat().st_mtime_ns == mtime
    assert json.loads((run / "run.json").read_text())["final_loss"] == loss

    # the same run without interruption ends with the same weights (deterministic, same batches)
    straight = tmp_path / "straight"
    assert main([*common, "--run-dir", str(straight)]) == 0
    reference = load_checkpoint(straight / "checkpoints" / "last.pt")
    assert reference.step == steps
    for k, v in reference.model_state.items():   # bit-identical: the same batches, the same arithmetic
        assert torch.equal(v, resumed.model_state[k]), k


def test_average_every_keeps_the_mean_of_the_weights_and_resumes_it(synth_root, tmp_path):
    """--average-every 2 over 4 steps: average.pt holds the mean of the weights after steps 2 and 4
    (parameters and batch-norm statistics), also when the run stops after step 2 and is resumed."""
    common = [*_data_args(synth_root), "--poses", "gt", *TINY, "--fusion", "ef1", "--no-cost-probe",
              "--checkpoint-every", "2"]
    assert main([*common, "--steps", "4", "--average-every", "2", "--run-dir", str(tmp_path / "avg")]) == 0
    mean = load_checkpoint(tmp_path / "avg" / "checkpoints" / "average.pt")
    assert mean.step == 4 and mean.extra["averaged_steps"] == [2, 4] and mean.optimizer_state is None
    # the same run stopped after step 2 and resumed: its weights at steps 2 and 4, and the same mean
    half = tmp_path / "half"
    assert main([*common, "--steps", "2", "--run-dir", str(half)]) == 0
    w2 = load_checkpoint(half / "checkpoints" / "last.pt").model_state
    assert main([*common, "--steps", "4", "--run-dir", str(half), "--resume"]) == 0
    w4 = load_checkpoint(half / "checkpoints" / "last.pt").model_state
    moved = 0
    for k, v in mean.model_state.items():
        if v.is_floating_point():
            np.testing.assert_allclose(v.numpy(), ((w2[k] + w4[k]) / 2).numpy(), atol=1e-6, err_msg=k)
            moved += int(not torch.equal(w2[k], w4[k]))
    assert moved > 10                                   # the two steps' weights differ: the mean is not either
    resumed = tmp_path / "resumed"
    assert main([*common, "--steps", "2", "--average-every", "2", "--run-dir", str(resumed)]) == 0
    assert main([*common, "--steps", "4", "--average-every", "2", "--run-dir", str(resumed), "--resume"]) == 0
    again = load_checkpoint(resumed / "checkpoints" / "average.pt")
    assert again.extra["averaged_steps"] == [2, 4]
    for k, v in mean.model_state.items():
        assert torch.allclose(v.float(), again.model_state[k].float(), atol=1e-6), k
    # the averaged checkpoint is an ordinary depth checkpoint
    assert load_depth_checkpoint(resumed / "checkpoints" / "average.pt")[0].config.fusion == "ef1"
    with pytest.raises(ConfigError, match="cannot resume"):          # the mean's recipe is part of the run
        main([*common, "--steps", "6", "--average-every", "1", "--run-dir", str(resumed), "--resume"])


def test_step_decay_lr_cuts_the_rate_once_at_its_fraction_of_the_steps():
    assert [step_decay_lr(2e-4, s, 100) for s in (0, 74, 75, 99)] == [2e-4, 2e-4, 2e-4 * 0.1, 2e-4 * 0.1]
    assert step_decay_lr(1.0, 49, 100, decay_at=0.5, factor=0.5) == 1.0
    assert step_decay_lr(1.0, 50, 100, decay_at=0.5, factor=0.5) == 0.5


def test_frozen_image_stages_keep_their_weights_and_statistics(synth_root, tmp_path):
    """--freeze-image-stages 2 from a start checkpoint: the image branch's first two stages end the
    run bit-identical to the start (weights and batch-norm statistics), the rest of it, the 3D-Mask
    branch and the decoder train; the frozen count is part of the run's recipe."""
    torch.manual_seed(2)
    start = FusionDepthNet(DepthNetConfig(fusion="ef1", height=64, width=192, width_mult=0.25))
    for m in start.modules():                          # statistics unlike a fresh BN, as ImageNet ones are
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    start.save_checkpoint(tmp_path / "start.pt")
    before = {k: v.clone() for k, v in start.state_dict().items()}
    common = [*_data_args(synth_root), "--poses", "gt", *TINY, "--fusion", "ef1", "--no-cost-probe",
              "--init-from", str(tmp_path / "start.pt"), "--freeze-image-stages", "2"]
    run = tmp_path / "frozen"
    assert main([*common, "--steps", "2", "--run-dir", str(run)]) == 0
    after = load_checkpoint(run / "checkpoints" / "last.pt").model_state
    frozen = ("encoder.image.conv1.", "encoder.image.bn1.", "encoder.image.layer1.")
    same = {k: torch.equal(after[k], v) for k, v in before.items() if v.is_floating_point()}
    assert all(same[k] for k in same if k.startswith(frozen)) and sum(k.startswith(frozen) for k in same) > 20
    for part in ("encoder.image.layer2.", "encoder.mask.", "decoder."):
        assert not all(same[k] for k in same if k.startswith(part)), part
    assert not torch.equal(after["encoder.image.layer2.0.bn1.running_mean"],   # unfrozen BN keeps learning
                           before["encoder.image.layer2.0.bn1.running_mean"])
    with pytest.raises(ConfigError, match="freeze_image_stages"):
        main([*common[:-1], "1", "--steps", "4", "--run-dir", str(run), "--resume"])
    with pytest.raises(ConfigError, match="0..5"):
        TrainDepthConfig(freeze_image_stages=6)


@pytest.mark.slow
def test_two_process_ddp_with_gloo(synth_root, tmp_path):
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "fusionmapping.cli", "train-depth", "--poses", "gt", *TINY,
           "--source", f"{synth_root}:00:0:6@2", "--source", f"{synth_root}:00",  # two weighted sources
           "--batch-size", "1", "--fusion", "ef2", "--steps", "3", "--run-dir", str(run), "--device", "cpu",
           "--no-cost-probe"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads((run / "run.json").read_text())
    assert info["world_size"] == 2 and info["final_step"] == 3
    assert info["ddp_replicas_in_sync"] is True
    resolved = json.loads((run / "config.json").read_text())["data_resolved"]
    assert [r["samples"] for r in resolved] == [4, len(open_sequence(synth_root, "00")) - 2]
    assert load_checkpoint(run / "checkpoints" / "last.pt").step == 3
    assert proc.stdout.count('"final_step": 3') == 1  # only rank 0 reports


def test_dataset_samples_match_the_scene(synth_root):
    from fusionmapping.geometry import invert_T
    from fusionmapping.train.common import camera_poses

    seq = open_sequence(synth_root, "00")
    P = camera_poses(seq, "gt")
    ds = DepthDataset(seq, P, height=64, width=192, with_lidar=True, cache_bytes=2**20)   # ~6 of its 0.15 MB targets
    assert len(ds) == len(seq) - 2  # every frame with both neighbours
    s = ds[0]  # target frame 1, sources 0 and 2
    assert int(s.index) == 1
    assert s.image.shape == (3, 64, 192) and s.sources.shape == (2, 3, 64, 192)
    assert 0.0 <= float(s.image.min()) and float(s.image.max()) <= 1.0
    for j, f in enumerate((0, 2)):
        assert np.allclose(s.T_source_target[j].numpy(), invert_T(P[f]) @ P[1], atol=1e-5)
    K = seq.calib.K
    assert np.allclose(s.K.numpy(), [[K[0, 0] * 192 / seq.calib.width, 0, K[0, 2] * 192 / seq.calib.width],
                                     [0, K[1, 1] * 64 / seq.calib.height, K[1, 2] * 64 / seq.calib.height],
                                     [0, 0, 1]], rtol=1e-5)
    # the 3D-Mask (real laser extraction + mask builder) at network resolution, depth from GT scene
    gt = seq[1].gt_depth_m
    import cv2

    gt_small = cv2.resize(gt, (192, 64), interpolation=cv2.INTER_NEAREST)
    mask = s.mask_depth_m[0].numpy()
    assert mask.shape == (64, 192) and (mask > 0).mean() > 0.05
    inside = (mask > 0) & (gt_small > 0)
    assert np.median(np.abs(mask[inside] - gt_small[inside]) / gt_small[inside]) < 0.1
    # the sparse LiDAR depth agrees with the GT depth where both exist
    lidar = s.lidar_depth_m[0].numpy()
    both = (lidar > 0) & (gt_small > 0)
    assert both.sum() > 100
    assert np.median(np.abs(lidar[both] - gt_small[both]) / gt_small[both]) < 0.05
    # the laser prior: the laser-only depth of that mask on the given ground plane
    from fusionmapping.data.laser import GroundPlane
    from fusionmapping.data.laser_prior import laser_only_depth

    ground = GroundPlane(-1.73, 0.01, 0.005)
    with_prior = DepthDataset(seq, P, height=64, width=192, prior_ground=ground)
    expected = laser_only_depth(mask, seq.calib.scaled(192, 64), ground)
    np.testing.assert_array_equal(with_prior[0].prior_depth_m[0].numpy(), expected)
    assert s.prior_depth_m is None
    # the cache is bounded
    for i in range(len(ds)):
        ds[i]
    assert 0 < ds.cache.nbytes <= ds.cache.max_bytes == 2**20
    batch = collate_depth([ds[0], ds[1]])
    assert batch.image.shape == (2, 3, 64, 192) and batch.T_source_target.shape == (2, 2, 4, 4)
    assert batch.lidar_depth_m.shape == (2, 1, 64, 192) and batch.index.tolist() == [1, 2]


def test_encoder_weights_option_starts_the_image_branch_from_the_file(tmp_path):
    from fusionmapping.models.resnet import ResNet
    from fusionmapping.train.common import Dist
    from fusionmapping.train.depth import _build_model

    torch.manual_seed(5)
    donor = ResNet("resnet18")
    path = tmp_path / "resnet18-imagenet.pth"
    torch.save(donor.state_dict() | {"fc.weight": torch.zeros(1000, 512), "fc.bias": torch.zeros(1000)}, path)
    cfg = TrainDepthConfig(model=DepthNetConfig(fusion="ef1", height=64, width=192), encoder_weights=path)
    model, _, start = _build_model(cfg, Dist(rank=0, world_size=1, local_rank=0, device=torch.device("cpu")), None)
    assert start == 0
    for k, v in donor.state_dict().items():
        assert torch.equal(model.encoder.image.state_dict()[k], v), k


def test_user_errors_are_one_line_messages(tmp_path, capsys):
    from fusionmapping import cli

    assert cli.main(["train-depth", "--sequence", "05", "--data-root", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err
    assert cli.main(["train-depth", "--run-dir", str(tmp_path / "r"), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    assert cli.main(["train-depth", "--steps", "0"]) == 2
    assert "must be positive" in capsys.readouterr().err


def test_the_supervised_confidence_prior_trains_its_confidence(synth_root, tmp_path, capsys):
    """--prior confidence --confidence-weight: the confidence heads (zero at the start) train, the
    term is logged, and it is refused without the LiDAR term it is built on."""
    run = tmp_path / "run"
    assert main([*_data_args(synth_root), "--poses", "gt", *TINY, "--fusion", "ef2", "--prior", "confidence",
                 "--confidence-weight", "1", "--lidar-weight", "1", "--lidar-error", "log", "--no-cost-probe",
                 "--steps", "2", "--run-dir", str(run)]) == 0
    model = FusionDepthNet.from_checkpoint(run / "checkpoints" / "last.pt")
    assert model.config.prior == "confidence"
    assert any(float(h.weight[1].detach().abs().max()) > 0 for h in model.decoder.disp_heads)
    with pytest.raises(ConfigError, match="needs --prior confidence and --lidar-weight"):
        main([*_data_args(synth_root), *TINY, "--fusion", "ef2", "--prior", "confidence", "--confidence-weight", "1",
              "--steps", "1", "--run-dir", str(tmp_path / "x")])


def test_laser_prior_option_trains_and_is_stored_in_the_checkpoint(synth_root, tmp_path, capsys):
    run = tmp_path / "run"
    assert main([*_data_args(synth_root), "--poses", "gt", *TINY, "--fusion", "ef1", "--prior", "laser",
                 "--prior-weight", "0.5", "--no-cost-probe", "--flip", "--steps", "2", "--run-dir", str(run)]) == 0
    model = FusionDepthNet.from_checkpoint(run / "checkpoints" / "last.pt")
    assert model.config.prior == "laser" and model.uses_prior
    assert any(float(h.weight.detach().abs().max()) > 0 for h in model.decoder.disp_heads)  # the correction trained
    from fusionmapping import cli

    assert cli.main(["train-depth", "--fusion", "none", "--prior", "laser", "--run-dir", str(tmp_path / "x")]) == 2
    assert "needs a fused variant" in capsys.readouterr().err
    assert cli.main(["train-depth", "--fusion", "ef2", "--prior-weight", "0.5", "--run-dir", str(tmp_path / "x")]) == 2
    assert "needs --prior laser" in capsys.readouterr().err


def test_init_from_starts_a_new_run_from_a_checkpoints_weights(synth_root, tmp_path):
    common = [*_data_args(synth_root), "--poses", "gt", *TINY, "--fusion", "ef2", "--no-cost-probe"]
    assert main([*common, "--steps", "2", "--run-dir", str(tmp_path / "first")]) == 0
    start = load_checkpoint(tmp_path / "first" / "checkpoints" / "last.pt")
    # one step at a negligible learning rate: the new run's weights are the checkpoint's, its step count its own
    assert main([*common, "--steps", "1", "--lr", "1e-12", "--mask-weight", "1.0", "--run-dir", str(tmp_path / "ft"),
                 "--init-from", str(tmp_path / "first" / "checkpoints" / "last.pt")]) == 0
    ft = load_checkpoint(tmp_path / "ft" / "checkpoints" / "last.pt")
    assert ft.step == 1
    params = dict(FusionDepthNet(DepthNetConfig.from_dict(start.model_config)).named_parameters())
    for k in params:
        assert torch.allclose(ft.model_state[k].float(), start.model_state[k].float(), atol=1e-6), k
    # another architecture is refused, and the mask term needs a fused variant
    with pytest.raises(ConfigError, match="another configuration"):
        main([*_data_args(synth_root), "--poses", "gt", *TINY[:4], "--width-mult", "0.5", *TINY[6:], "--fusion", "ef2",
              "--no-cost-probe", "--steps", "1", "--run-dir", str(tmp_path / "bad"),
              "--init-from", str(tmp_path / "first" / "checkpoints" / "last.pt")])
    # the refusal names every field that differs, and only those (one prior differs here)
    with pytest.raises(ConfigError, match=r"asks for: prior 'none', not 'confidence'$"):
        main([*common, "--prior", "confidence", "--steps", "1", "--run-dir", str(tmp_path / "bad2"),
              "--init-from", str(tmp_path / "first" / "checkpoints" / "last.pt")])
    with pytest.raises(ConfigError, match="fused variant"):
        TrainDepthConfig(model=DepthNetConfig(fusion="none"), loss=DepthLossConfig(mask_weight=1.0))
