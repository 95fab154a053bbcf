"""``scripts/train_gpu.sh`` end to end on the CPU: the probe sizes the run, the shipped recipe trains
from a development-pack folder (``sources.txt`` naming packs through ``$FM_PACKS``, the encoder
weights beside them), and the checkpoints, the run's JSON and the exported weights land under $OUT."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from fusionmapping.checkpoint import load_checkpoint
from fusionmapping.data.synth import SynthConfig, generate
from fusionmapping.models.mobilenet import MobileNetV2
from fusionmapping.train.pack_write import PackConfig, write_pack

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_train_gpu_script_runs_the_recipe_from_a_pack_folder_on_the_cpu(tmp_path, monkeypatch):
    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))          # kiss-icp's cache for the packing
    synth = generate(SynthConfig(num_frames=6, image_width=384, image_height=116, lidar_columns=720, seed=3),
                     tmp_path / "synth")
    packs = tmp_path / "packs"
    write_pack(PackConfig(source=f"{synth}:00", height=64, width=192, out=packs / "synth", progress=False),
               report=lambda _m: None)                                    # odometry poses, as the recipe trains on
    (packs / "sources.txt").write_text("# two weighted sources, as the development list\n"
                                       "pack:$FM_PACKS/synth@0.5\npack:$FM_PACKS/synth:0:5\n")
    torch.save(MobileNetV2().state_dict(), packs / "mobilenetv2_imagenet.pt")   # stands for the ImageNet file
    out = tmp_path / "out"
    env = dict(os.environ, PACKS=str(packs), OUT=str(out), PYTHON=sys.executable, DEVICE="cpu", WORKERS="0",
               HEIGHT="64", WIDTH="192", PROBE_STEPS="1", BUDGET_S="2", OMP_NUM_THREADS="1",
               FM_CACHE_DIR=str(tmp_path / "empty-cache"))                # nothing to fetch: the pack has it all
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "train_gpu.sh")], capture_output=True, text=True,
                          timeout=300, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    summary = json.loads((out / "train_gpu.json").read_text())
    steps = summary["steps"]
    assert summary["probe_steps_per_s"] > 0 and steps >= 1 and summary["device_name"] == "cpu"
    run = out / "depth-ef2"
    info = json.loads((run / "run.json").read_text())
    assert info["final_step"] == steps and summary["run"]["final_step"] == steps
    config = json.loads((run / "config.json").read_text())
    assert (config["model"]["height"], config["model"]["width"]) == (64, 192)
    assert config["model"]["encoder"] == "mobilenetv2" and config["model"]["prior"] == "confidence"
    assert config["loss"]["lidar_weight"] == 1 and config["batch_size"] == 4 and config["data"]["poses"] == "odometry"
    assert [r["sequence"] for r in config["data_resolved"]] == ["00", "00"]
    assert load_checkpoint(run / "checkpoints" / "last.pt").step == steps
    exported = load_checkpoint(out / "export" / "depth_ef2.pt")
    assert exported.optimizer_state is None and exported.model_config["confidence_offset"] == 2
    assert "probe:" in proc.stdout
