"""``fusionmapping pack`` and ``--source pack:DIR``: a packed sample is the raw one (exactly for the
3D-Mask, the prior, poses and intrinsics; on KITTI's 1/256 m grid for the sparse depth; within the
manifest's stated error for JPEG images), training from either gives the same losses, the
neighbour / evaluation-only / unreadable rules are those of the raw files, packing resumes per
shard, and bad packs are one line naming the file."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from kitti_fixtures import write_raw

from fusionmapping import cli
from fusionmapping.data import open_sequence
from fusionmapping.data.laser import ground_plane_velo, laser_config_for
from fusionmapping.data.synth import SynthConfig, generate
from fusionmapping.errors import ConfigError, DataError
from fusionmapping.models.depth import DepthNetConfig
from fusionmapping.train.common import DataConfig, camera_poses
from fusionmapping.train.datasets import DepthDataset
from fusionmapping.train.depth import TrainDepthConfig, train
from fusionmapping.train.losses import DepthLossConfig
from fusionmapping.train.pack import MANIFEST, open_pack
from fusionmapping.train.pack_write import PackConfig, write_pack
from fusionmapping.train.sources import open_source, parse_source

H, W = 64, 192


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """A small synthetic sequence from the project's generator (6 frames, 384 x 116)."""
    return generate(SynthConfig(num_frames=6, image_width=384, image_height=116, lidar_columns=720, seed=3),
                    tmp_path_factory.mktemp("synth"))


def _pack(source: str, out: Path, **options) -> Path:
    write_pack(PackConfig(source=source, height=options.pop("height", H), width=options.pop("width", W), out=out,
                          odometry=False, progress=False, **options), report=lambda _m: None)
    return out


@pytest.fixture(scope="module")
def packs(synth_root, tmp_path_factory) -> dict[str, Path]:
    """The synthetic sequence packed at 64 x 192 as JPEG (quality 92, 4 frames a shard) and as PNG."""
    base = tmp_path_factory.mktemp("packs")
    return {"jpeg": _pack(f"{synth_root}:00", base / "jpeg", shard_frames=4),
            "png": _pack(f"{synth_root}:00", base / "png", image_format="png")}


def _datasets(synth_root, pack_dir, **kw) -> tuple[DepthDataset, DepthDataset]:
    seq, pk = open_sequence(synth_root, "00"), open_pack(pack_dir)
    ground = ground_plane_velo(laser_config_for(seq))
    raw = DepthDataset(seq, camera_poses(seq, "gt"), height=H, width=W, with_lidar=True, prior_ground=ground, **kw)
    packed = DepthDataset(pk, pk.camera_poses("gt"), height=H, width=W, with_lidar=True, prior_ground=ground, **kw)
    return raw, packed


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_a_packed_sample_is_the_raw_sample(synth_root, packs, fmt):
    raw, packed = _datasets(synth_root, packs[fmt])
    stated = json.loads((packs[fmt] / MANIFEST).read_text())["image_error"]
    assert np.array_equal(raw.targets, packed.targets) and np.array_equal(raw.sources, packed.sources)
    assert np.array_equal(raw.poses_world_cam2, packed.poses_world_cam2)
    for i in range(len(raw)):
        a, b = raw[i], packed[i]
        for name in ("mask_depth_m", "prior_depth_m", "K", "T_source_target", "index", "photometric"):
            assert torch.equal(getattr(a, name), getattr(b, name)), name
        # the sparse depth on KITTI's grid: the raw depth rounded to 1/256 m, the same pixels
        assert torch.equal(torch.round(a.lidar_depth_m * 256) / 256, b.lidar_depth_m)
        assert torch.equal(a.lidar_depth_m > 0, b.lidar_depth_m > 0)
        assert float((a.lidar_depth_m - b.lidar_depth_m).abs().max()) <= 1 / 512 + 1e-6
        for x, y in ((a.image, b.image), *zip(a.sources, b.sources)):
            err = (x - y).abs() * 255
            assert float(err.mean()) <= stated["mean_abs"] + 1e-3
            assert float(err.max()) <= stated["max_abs"] + 1e-3
    if fmt == "png":
        assert stated == {**stated, "mean_abs": 0.0, "max_abs": 0.0}
        assert torch.equal(raw[0].image, packed[0].image) and torch.equal(raw[0].sources, packed[0].sources)
    else:
        assert 0 < stated["mean_abs"] < 4.0      # quality 92, 4:2:0 chroma: a few grey levels


def _short_run(source: str, run_dir: Path) -> list[float]:
    config = TrainDepthConfig(
        model=DepthNetConfig(fusion="ef2", height=H, width=W, width_mult=0.25, prior="confidence"),
        data=DataConfig(source=(source,), poses="gt"), loss=DepthLossConfig(lidar_weight=1.0, confidence_weight=1.0),
        steps=3, batch_size=2, threads=1, progress=False, cost_probe=False, run_dir=run_dir)
    return train(config, report=lambda _m: None).losses


@pytest.mark.slow
def test_a_short_training_run_from_a_pack_has_the_raw_runs_losses(synth_root, packs, tmp_path):
    """Same seed, same batches: with PNG images only the sparse depth's 1/256 m grid differs (the
    losses agree to 1e-5), with JPEG images also the stated image error (to 0.5 %)."""
    raw = np.array(_short_run(f"{synth_root}:00", tmp_path / "raw"))
    png = np.array(_short_run(f"pack:{packs['png']}", tmp_path / "png"))
    jpeg = np.array(_short_run(f"pack:{packs['jpeg']}", tmp_path / "jpeg"))
    assert len(raw) == 3 and np.all(np.isfinite(raw))
    np.testing.assert_allclose(png, raw, rtol=1e-5)
    np.testing.assert_allclose(jpeg, raw, rtol=5e-3)
    assert not np.array_equal(jpeg, raw)        # the JPEG error does reach the loss: the comparison can fail


@pytest.fixture(scope="module")
def gapped_root(tmp_path_factory) -> Path:
    """A 10-frame synthetic sequence with frame 4 removed (a gap) and frame 8's scan truncated."""
    root = generate(SynthConfig(num_frames=10, image_width=192, image_height=64, lidar_columns=360, seed=5),
                    tmp_path_factory.mktemp("gapped"))
    seq_dir = root / "sequences" / "00"
    for p in seq_dir.rglob("000004.*"):
        p.unlink()
    (seq_dir / "velodyne" / "000008.bin").write_bytes(b"\0" * 10)
    return root


def test_the_pack_keeps_the_neighbour_gap_and_unreadable_rules_of_the_raw_files(gapped_root, tmp_path):
    pack_dir = _pack(f"{gapped_root}:00", tmp_path / "p", shard_frames=3)
    # targets (indices): frames 1, 2 and 6; not 3 or 5 (the gap), not 7 (frame 8 unreadable)
    for raw_spec, pack_spec, targets in ((f"{gapped_root}:00", f"pack:{pack_dir}", [1, 2, 5]),
                                         (f"{gapped_root}:00:0:6", f"pack:{pack_dir}:0:6", [1, 2])):
        raw, packed = open_source(parse_source(raw_spec), "gt"), open_source(parse_source(pack_spec), "gt")
        assert np.array_equal(raw.frames, packed.frames) and raw.left_out == packed.left_out
        assert np.array_equal(raw.poses_world_cam2, packed.poses_world_cam2)
        a = DepthDataset(raw.sequence, raw.poses_world_cam2, height=H, width=W, frames=raw.frames)
        b = DepthDataset(packed.sequence, packed.poses_world_cam2, height=H, width=W, frames=packed.frames)
        assert a.targets.tolist() == targets
        assert np.array_equal(a.targets, b.targets) and np.array_equal(a.sources, b.sources)
        assert a.num_gapped == b.num_gapped
    assert "unreadable" in open_source(parse_source(f"pack:{pack_dir}"), "gt").left_out
    assert open_pack(pack_dir).frame_ids.tolist() == [0, 1, 2, 3, 5, 6, 7, 8, 9]
    with pytest.raises(DataError, match="unreadable when packed"):
        open_pack(pack_dir).check_frame(7)          # index 7 is frame 8, whose scan is truncated
    partial = _pack(f"{gapped_root}:00:0:4", tmp_path / "part")
    with pytest.raises(ConfigError, match="not in the pack"):
        open_source(parse_source(f"pack:{partial}:2:6"), "gt")


def test_a_frame_that_does_not_decode_is_left_out_of_the_pack_with_one_warning(synth_root, tmp_path, caplog):
    """Sources open from a stat per file, so an image damaged inside is found when packing reads it:
    that frame is left out (and counted as unreadable), the rest is packed."""
    source = tmp_path / "src"
    shutil.copytree(synth_root, source)
    image = source / "sequences" / "00" / "image_2" / "000002.png"
    image.write_bytes(image.read_bytes()[: image.stat().st_size // 2])
    pack_dir = _pack(f"{source}:00", tmp_path / "p", shard_frames=4)
    manifest = json.loads((pack_dir / MANIFEST).read_text())
    assert manifest["frames"] == [0, 1, 3, 4, 5] and [u[0] for u in manifest["unreadable"]] == [2]
    assert str(image) in manifest["unreadable"][0][1]
    assert sum("skipping frame 2" in r.getMessage() for r in caplog.records) == 1
    src = open_source(parse_source(f"pack:{pack_dir}"), "gt")
    assert src.frames.tolist() == [0, 1, 3, 4, 5] and src.left_out == {"unreadable": 1}


def test_evaluation_only_frames_are_left_out_of_a_pack_by_the_training_rule(tmp_path):
    root = tmp_path / "raw"
    oxts = np.zeros((53, 6))
    oxts[:, 0], oxts[:, 1], oxts[:, 2] = 49.0, 8.4 + 1e-5 * np.arange(53), 110.0
    write_raw(root, drive="2011_09_26_drive_unknown_sync", n=53, size=(96, 32), oxts=oxts)
    pack_dir = _pack(f"{root}:2011_09_26_drive_unknown_sync", tmp_path / "p", height=16, width=48)
    manifest = json.loads((pack_dir / MANIFEST).read_text())
    assert manifest["frames"] == list(range(50))
    assert list(manifest["left_out"].values()) == [3]
    with pytest.raises(ConfigError, match="evaluation only"):
        open_source(parse_source(f"pack:{pack_dir}:45:53"), "gt")


def test_packing_resumes_per_shard_and_ends_with_the_bytes_of_an_uninterrupted_pack(synth_root, tmp_path, monkeypatch):
    import fusionmapping.train.pack_write as pw

    real_encode, calls = pw._encode, []

    def dies_on_the_third_frame(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_encode(*a, **k)

    monkeypatch.setattr(pw, "_encode", dies_on_the_third_frame)
    with pytest.raises(KeyboardInterrupt):
        _pack(f"{synth_root}:00", tmp_path / "p", shard_frames=2)
    monkeypatch.setattr(pw, "_encode", real_encode)
    out = tmp_path / "p"
    assert sorted(p.name for p in out.iterdir()) == ["pack.json", "shard-00000.zip"]  # no partial shard
    with pytest.raises(DataError, match="did not finish"):
        open_pack(out)
    first = (out / "shard-00000.zip").stat().st_mtime_ns
    summary = write_pack(PackConfig(source=f"{synth_root}:00", height=H, width=W, out=out, odometry=False,
                                    shard_frames=2, progress=False))
    assert (summary.shards_kept, summary.shards_written) == (1, 2)
    assert (out / "shard-00000.zip").stat().st_mtime_ns == first
    fresh = _pack(f"{synth_root}:00", tmp_path / "fresh", shard_frames=2)
    for k in range(3):
        assert (out / f"shard-0000{k}.zip").read_bytes() == (fresh / f"shard-0000{k}.zip").read_bytes()
    # another resolution into the same folder is refused; the same command again writes nothing
    with pytest.raises(ConfigError, match="another source or settings"):
        _pack(f"{synth_root}:00", out, shard_frames=2, width=96)
    again = write_pack(PackConfig(source=f"{synth_root}:00", height=H, width=W, out=out, odometry=False,
                                  shard_frames=2, progress=False))
    assert (again.shards_kept, again.shards_written) == (3, 0)


def _train_depth_cli(capsys, pack_dir: Path, *extra: str) -> tuple[int, str]:
    rc = cli.main(["train-depth", "--source", f"pack:{pack_dir}", "--poses", "gt", "--fusion", "ef2", "--height",
                   str(H), "--width", str(W), "--width-mult", "0.25", "--batch-size", "2", "--steps", "1",
                   "--threads", "1", "--no-progress", "--no-cost-probe", "--run-dir", str(pack_dir.parent / "run"),
                   *extra])
    return rc, capsys.readouterr().err.strip()


def _damage(kind: str, pack_dir: Path, source: Path) -> Path:
    """Damage a copy of a pack (or its source) one way; returns the file the error must name."""
    if kind == "version":
        m = json.loads((pack_dir / MANIFEST).read_text())
        (pack_dir / MANIFEST).write_text(json.dumps(m | {"format_version": 99}))
        return pack_dir / MANIFEST
    if kind == "truncated shard":
        shard = pack_dir / "shard-00000.zip"
        shard.write_bytes(shard.read_bytes()[:-100])
        return shard
    if kind == "damaged shard":             # same size, a byte of every member's data flipped
        import zipfile

        for shard in pack_dir.glob("shard-*.zip"):
            data = bytearray(shard.read_bytes())
            for info in zipfile.ZipFile(shard).infolist():
                data[info.header_offset + 30 + len(info.filename.encode()) + info.compress_size // 2] ^= 0xFF
            shard.write_bytes(bytes(data))
        return pack_dir / "shard-00000.zip"
    image = source / "sequences" / "00" / "image_2" / "000002.png"
    data = bytearray(image.read_bytes())
    data[-20] ^= 0xFF                       # same size, other content
    image.write_bytes(bytes(data))
    return image


@pytest.mark.parametrize("kind", ["version", "resolution", "truncated shard", "damaged shard", "changed source"])
def test_a_bad_pack_is_one_line_naming_the_file(synth_root, packs, tmp_path, capsys, kind):
    source = tmp_path / "src"
    shutil.copytree(synth_root, source)
    pack_dir = _pack(f"{source}:00", tmp_path / "pack", shard_frames=4)
    named = pack_dir / MANIFEST if kind == "resolution" else _damage(kind, pack_dir, source)
    extra = ("--width", "256") if kind == "resolution" else ()
    rc, err = _train_depth_cli(capsys, pack_dir, *extra)
    assert rc == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    if kind == "damaged shard":              # whichever shard the first batch reads from
        assert f"{pack_dir}/shard-0000" in err and "damaged" in err, err
        return
    assert str(named) in err, err
    assert {"version": "format version", "resolution": "64x192", "truncated shard": "truncated",
            "changed source": "changed since it was packed"}[kind] in err


def test_a_copied_source_with_new_times_but_the_same_content_still_matches(synth_root, tmp_path, capsys):
    source = tmp_path / "src"
    shutil.copytree(synth_root, source)
    pack_dir = _pack(f"{source}:00", tmp_path / "pack")
    image = source / "sequences" / "00" / "image_2" / "000002.png"
    image.write_bytes(image.read_bytes())          # new modification time, same bytes
    rc, err = _train_depth_cli(capsys, pack_dir)
    assert rc == 0, err


def test_train_refine_refuses_a_pack_in_one_line(packs, capsys):
    from fusionmapping.checkpoint_paths import checkpoint_path

    rc = cli.main(["train-refine", "--depth-ckpt", str(checkpoint_path("depth", "ef2")), "--source",
                   f"pack:{packs['png']}", "--poses", "gt", "--steps", "1", "--threads", "1", "--no-progress",
                   "--run-dir", str(packs["png"].parent / "refine-run")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "train-depth" in err and str(packs["png"]) in err, err


@pytest.mark.parametrize("command", [["info"], ["eval", "--rows", "laser-only"], ["odometry"]])
def test_a_per_sequence_command_refuses_a_pack_in_one_line(packs, command, capsys):
    """A pack holds training samples, not frames: info, eval and odometry say so and where to look."""
    assert cli.main([*command, "--source", f"pack:{packs['png']}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "train-depth reads it" in err and "pack.json" in err, err


@pytest.mark.slow
def test_two_processes_training_from_packs_see_the_batches_of_one_process_with_twice_the_batch(packs, tmp_path):
    """torchrun, 2 CPU processes (gloo), batch 1 each, against 1 process with batch 2: at every step
    rank 0's sample and rank 1's are, byte for byte, the single process's first and second."""
    import os
    import subprocess
    import sys

    recorder = str(Path(__file__).with_name("_record_batches.py"))
    common = ["--poses", "gt", "--height", str(H), "--width", str(W), "--width-mult", "0.25", "--threads", "1",
              "--no-progress", "--no-cost-probe", "--fusion", "ef2", "--steps", "3", "--device", "cpu",
              "--lidar-weight", "1", "--prior", "laser",
              "--source", f"pack:{packs['jpeg']}:0:5@2", "--source", f"pack:{packs['png']}"]  # two weighted packs
    logs = {}
    for name, launch, batch in (("ddp", [sys.executable, "-m", "torch.distributed.run", "--standalone",
                                         "--nproc-per-node", "2", recorder], 1),
                                ("one", [sys.executable, recorder], 2)):
        logs[name] = tmp_path / name
        logs[name].mkdir()
        env = dict(os.environ, OMP_NUM_THREADS="1", FM_BATCH_LOG=str(logs[name]),
                   PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")]))
        proc = subprocess.run([*launch, *common, "--batch-size", str(batch), "--run-dir", str(tmp_path / f"run-{name}")],
                              capture_output=True, text=True, timeout=240, cwd=tmp_path, env=env)
        assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads((tmp_path / "run-ddp" / "run.json").read_text())
    assert info["world_size"] == 2 and info["final_step"] == 3 and info["ddp_replicas_in_sync"] is True

    def steps(path: Path) -> list[list[str]]:
        return [json.loads(line) for line in path.read_text().splitlines()]

    one, rank0, rank1 = (steps(logs["one"] / "rank0.jsonl"), steps(logs["ddp"] / "rank0.jsonl"),
                         steps(logs["ddp"] / "rank1.jsonl"))
    assert len(one) == len(rank0) == len(rank1) == 3
    assert [a + b for a, b in zip(rank0, rank1)] == one
    assert len({d for batch in one for d in batch}) > 1     # the steps draw different samples


@pytest.mark.parametrize("source, says", [("pack:{pack}", "packs a sequence"), ("{root}:00@2", "no sampling weight"),
                                          ("{root}:00:0:99", "out of range")])
def test_the_pack_command_refuses_in_one_line(synth_root, packs, tmp_path, capsys, source, says):
    rc = cli.main(["pack", "--source", source.format(pack=packs["png"], root=synth_root), "--height", "64", "--width",
                   "192", "--out", str(tmp_path / "p"), "--no-progress", "--no-odometry"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and says in err, err


def test_dataloader_workers_read_a_pack_as_the_main_process_does(synth_root, packs):
    """Each worker process opens its own shard handles (a zip file offset shared across a fork would
    mix reads): two workers give the batches one process gives."""
    from fusionmapping.train.datasets import collate_depth

    _, packed = _datasets(synth_root, packs["jpeg"])
    packed[0]                                         # the main process has shards open before the fork

    def batches(workers: int) -> list:
        loader = torch.utils.data.DataLoader(packed, batch_size=2, num_workers=workers, collate_fn=collate_depth)
        return [(b.index.tolist(), b.image.sum().item(), b.lidar_depth_m.sum().item()) for b in loader]

    assert batches(2) == batches(0)
