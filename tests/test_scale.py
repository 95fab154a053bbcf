"""Training at scale: a source opens from one ``stat`` per file (no image is opened), and an image
found damaged only when read costs its samples with one warning line."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from fusionmapping.data import open_sequence, readable_frames
from fusionmapping.data.synth import SynthConfig, generate
from fusionmapping.train.datasets import DepthDataset
from fusionmapping.train.sources import open_source, parse_source


@pytest.fixture(scope="module")
def damaged_root(tmp_path_factory) -> Path:
    """A 6-frame synthetic sequence whose frame 3 image is cut short (its header intact)."""
    root = generate(SynthConfig(num_frames=6, image_width=192, image_height=64, lidar_columns=360, seed=2),
                    tmp_path_factory.mktemp("damaged"))
    png = root / "sequences" / "00" / "image_2" / "000003.png"
    png.write_bytes(png.read_bytes()[:200])
    return root


def test_a_training_source_opens_without_opening_its_images(damaged_root, monkeypatch):
    import fusionmapping.data.kitti as kitti

    opened: list[Path] = []
    for name in ("_check_png_complete", "image_size", "read_image_rgb"):
        real = getattr(kitti, name)
        monkeypatch.setattr(kitti, name, lambda path, *a, _real=real, **k: (opened.append(Path(path)), _real(path, *a, **k))[1])
    src = open_source(parse_source(f"{damaged_root}:00"), "gt")
    assert len(set(opened)) <= 1              # the sequence's image size, read from one header
    assert 3 in src.frames.tolist() and "unreadable" not in src.left_out
    monkeypatch.undo()
    assert [i for i, _ in readable_frames(open_sequence(damaged_root, "00"))[1]] == [3]   # the header check sees it


def test_a_sample_whose_image_is_damaged_is_replaced_and_its_frame_named_once(damaged_root, caplog):
    src = open_source(parse_source(f"{damaged_root}:00"), "gt")
    ds = DepthDataset(src.sequence, src.poses_world_cam2, height=64, width=192, frames=src.frames)
    assert ds.targets.tolist() == [1, 2, 3, 4]
    with caplog.at_level(logging.WARNING):
        got = [int(ds[i].index) for i in range(len(ds))]
    assert got == [1, 1, 1, 1]                # targets 2-4 read frame 3 (as target or source): the next readable sample
    warnings = [r.getMessage() for r in caplog.records if r.getMessage().startswith("train: skipping frame 3")]
    assert len(warnings) == 1 and "000003.png" in warnings[0]
    assert ds.skips.indices == [3]
    np.testing.assert_array_equal(ds[2].image.numpy(), ds[0].image.numpy())


@pytest.mark.slow
def test_bench_data_prints_the_loader_compute_and_limits_rows(synth_small, capsys):
    """``fusionmapping bench-data`` on a tiny sequence: a row per source and worker count (whole
    batches of 4), the step and F_est inference with the ratio to float32, the limiting stage
    (the numbers are not judged here; bf16 training steps are left out: on this CPU they take
    seconds even at 64 x 192)."""
    import json

    from fusionmapping.cli import main as cli_main

    root, seq = synth_small
    argv = ["bench-data", "--data-root", str(root), "--sequence", seq, "--sizes", "64", "192", "--bf16-sizes",
            "--workers", "0", "1", "--samples", "2", "--frames", "4", "--step-repeats", "1", "--inference-repeats", "1"]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)        # the suite's process: one thread (two spin against each other on a shared CPU)
    try:
        assert cli_main([*argv, "--json"]) == 0
    finally:
        torch.set_num_threads(threads)
    out = json.loads(capsys.readouterr().out)
    assert [(r["source"], r["workers"], r["samples"]) for r in out["loader"]] == [
        ("raw", 0, 4), ("raw", 1, 4), ("pack", 0, 4), ("pack", 1, 4)]
    assert all(r["samples_per_s"] > 0 for r in out["loader"])
    assert [(r["what"], r["precision"], r["ratio_to_float32"] == 1.0) for r in out["compute"]] == [
        ("train step", "float32", True), ("F_est inference", "float32", True), ("F_est inference", "bf16", False)]
    assert cli_main(["bench-data", "--data-root", str(root), "--sequence", seq, "--frames", "2"]) == 2
    assert "--frames at least 3" in capsys.readouterr().err
