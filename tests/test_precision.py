"""``--precision bf16``: train-depth and train-refine under torch.autocast on the CPU give finite
losses and end near the float32 run of the same seed (float32 master weights)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fusionmapping.data.synth import SynthConfig, generate
from fusionmapping.models.depth import FusionDepthNet
from fusionmapping.train.common import seed_everything
from fusionmapping.train.depth import TrainDepthConfig, train
from fusionmapping.train.depth import main as depth_main


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    return generate(SynthConfig(num_frames=6, image_width=384, image_height=116, lidar_columns=720, seed=3),
                    tmp_path_factory.mktemp("synth"))


def _flat(state: dict[str, torch.Tensor], names: list[str]) -> torch.Tensor:
    """The parameters ``names`` of a state dict (not the batch-norm statistics) as one float64 vector."""
    return torch.cat([state[k].detach().double().flatten() for k in names])


def test_bf16_training_of_f_est_on_the_cpu_stays_near_float32(synth_root, tmp_path):
    """Same seed, same batches: the weights stay float32, and their change over 3 Adam steps
    points the way float32's does (cosine > 0.9; batch-norm statistics left out)."""
    argv = ["--data-root", str(synth_root), "--sequence", "00", "--poses", "gt", "--fusion", "ef2",
            "--prior", "confidence", "--lidar-weight", "1", "--height", "64", "--width", "192",
            "--width-mult", "0.25", "--batch-size", "2", "--threads", "1", "--no-progress", "--no-cost-probe",
            "--steps", "3"]
    runs = {}
    for precision in ("float32", "bf16"):
        assert depth_main([*argv, "--precision", precision, "--run-dir", str(tmp_path / precision)]) == 0
        runs[precision] = torch.load(tmp_path / precision / "checkpoints" / "last.pt", weights_only=False)
    import tyro

    config = tyro.cli(TrainDepthConfig, args=argv, config=(tyro.conf.OmitArgPrefixes,))
    seed_everything(config.seed)
    net = FusionDepthNet(config.model)                                 # the initial weights of both runs
    names = [k for k, _ in net.named_parameters()]
    start = _flat(net.state_dict(), names)
    moved = {p: _flat(r["model_state"], names) - start for p, r in runs.items()}
    assert all(v.dtype == torch.float32 for v in runs["bf16"]["model_state"].values() if v.is_floating_point())
    cos = float(moved["bf16"] @ moved["float32"] / (moved["bf16"].norm() * moved["float32"].norm()))
    assert cos > 0.9, cos         # measured 0.96 (Adam's steps are sign-like: their lengths agree anyway)
    assert torch.isfinite(moved["bf16"]).all()


def test_bf16_losses_are_finite_and_the_first_matches_float32(synth_root, tmp_path):
    base = dict(steps=2, batch_size=2, threads=1, progress=False, cost_probe=False, seed=1)
    from fusionmapping.models.depth import DepthNetConfig
    from fusionmapping.train.common import DataConfig

    losses = {}
    for precision in ("float32", "bf16"):
        cfg = TrainDepthConfig(model=DepthNetConfig(fusion="ef1", height=64, width=192, width_mult=0.25),
                               data=DataConfig(data_root=synth_root, sequence="00", poses="gt"),
                               run_dir=tmp_path / precision, precision=precision, **base)
        losses[precision] = train(cfg).losses
    assert np.all(np.isfinite(losses["bf16"]))
    assert abs(losses["bf16"][0] - losses["float32"][0]) < 0.01 * losses["float32"][0]


def test_bf16_training_of_f_refine_on_the_cpu_stays_near_float32(synth_small, tmp_path, monkeypatch):
    """train-refine --precision bf16: finite losses, the first within 1 % of float32's (same
    weights, same points), the weights' change over 4 steps pointing float32's way (cosine > 0.9)."""
    import copy

    import fusionmapping.train.refine as refine_training
    from fusionmapping.checkpoint_paths import checkpoint_path
    from fusionmapping.models.depth import DepthNetConfig
    from fusionmapping.models.refine import RefineConfig, RefineNet
    from fusionmapping.train.common import DataConfig
    from fusionmapping.train.refine import TrainRefineConfig, train_refine

    initial: list[dict[str, torch.Tensor]] = []

    class Recorded(RefineNet):               # keeps the weights each run starts from
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            initial.append(copy.deepcopy(self.state_dict()))

    monkeypatch.setattr(refine_training, "RefineNet", Recorded)
    root, seq = synth_small
    torch.manual_seed(0)
    depth = checkpoint_path("depth", "ef2", tmp_path)
    FusionDepthNet(DepthNetConfig(fusion="ef2", width_mult=0.25, height=64, width=208)).save_checkpoint(depth, step=1)
    model = RefineConfig(hidden_xy=(16,), hidden_z=(16,))
    out = {}
    for precision in ("float32", "bf16"):
        cfg = TrainRefineConfig(depth_ckpt=depth, model=model, run_dir=tmp_path / precision, steps=4,
                                frames_per_step=2, points_per_frame=512, eval_points=1000, threads=1,
                                progress=False, precision=precision,
                                data=DataConfig(data_root=root, sequence=seq, poses="gt"))
        out[precision] = (train_refine(cfg).losses, torch.load(tmp_path / precision / "checkpoints" / "last.pt",
                                                                weights_only=False)["model_state"])
    (l32, w32), (l16, w16) = out["float32"], out["bf16"]
    assert np.all(np.isfinite(l16)) and abs(l16[0] - l32[0]) < 0.01 * l32[0]
    names = [k for k, _ in RefineNet(model).named_parameters()]
    assert all(torch.equal(initial[0][k], initial[1][k]) for k in names)     # the same seed, the same start
    a, b = _flat(w32, names) - _flat(initial[0], names), _flat(w16, names) - _flat(initial[1], names)
    assert float(a @ b / (a.norm() * b.norm())) > 0.9
