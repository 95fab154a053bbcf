"""Training at the paper's scale without growth (issue 27 item 3): prints two tables.

1. **Opening a 22k-frame source list**: a synthetic tree in KITTI odometry layout, ``--sequences``
   sequences of ``--frames`` frames each (default 11 x 2,000 = 22,000, KITTI 00-10's size), every
   frame a hard link to one of ``--distinct`` generated frames (so the tree costs a few MB), listed
   in a sources file; the time ``train-depth`` takes to open it (the sequences, the readable-frame
   rule, the poses) and build its dataset, through the same function the command uses
   (:func:`fusionmapping.train.depth.build_dataset`). Ground-truth poses: with ``--poses
   odometry`` kiss-icp would run once over every scan (then cached), which is not what opening
   costs.
2. **Memory over a run**: the resident set size of a training run on that list after each
   ``--rss-every`` steps up to ``--steps`` (default 500; frames drawn at random over the 22k, so
   every caching layer sees new frames all the time), and the growth from step 50 to the last.

::

    python scripts/scale_check.py --work /tmp/scale      # ~5 min on a shared 2-core machine

Targets: the list opens in <= 30 s; RSS after 500 steps within 10 % of RSS after 50.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np


def rss_mb() -> float:
    """This process's resident set size (MiB), from /proc/self/statm."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def build_tree(work: Path, sequences: int, frames: int, distinct: int) -> Path:
    """The linked tree (see the module docstring) under ``work/tree``; its sources file's path."""
    from fusionmapping.data.synth import SynthConfig, generate

    src = work / "distinct"
    if not (src / "sequences" / "00").is_dir():
        generate(SynthConfig(num_frames=distinct, image_width=640, image_height=192, lidar_columns=1024, seed=4), src)
    seq_src = src / "sequences" / "00"
    images = sorted((seq_src / "image_2").glob("*.png"))
    scans = sorted((seq_src / "velodyne").glob("*.bin"))
    poses = np.loadtxt(src / "poses" / "00.txt").reshape(-1, 12)
    tree = work / "tree"
    shutil.rmtree(tree, ignore_errors=True)
    (tree / "poses").mkdir(parents=True)
    lines = []
    for s in range(sequences):
        sid = f"{s:02d}"
        d = tree / "sequences" / sid
        (d / "image_2").mkdir(parents=True)
        (d / "velodyne").mkdir()
        shutil.copy(seq_src / "calib.txt", d / "calib.txt")
        for i in range(frames):
            os.link(images[i % len(images)], d / "image_2" / f"{i:06d}.png")
            os.link(scans[i % len(scans)], d / "velodyne" / f"{i:06d}.bin")
        (d / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(frames)))
        np.savetxt(tree / "poses" / f"{sid}.txt", poses[np.arange(frames) % len(poses)], fmt="%.9e")
        lines.append(f"{tree}:{sid}")
    listing = work / "sources.txt"
    listing.write_text("\n".join(lines) + "\n")
    return listing


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the tree and the run (created)")
    ap.add_argument("--sequences", type=int, default=11)
    ap.add_argument("--frames", type=int, default=2000, help="frames per sequence")
    ap.add_argument("--distinct", type=int, default=8, help="distinct generated frames the tree links to")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--rss-every", type=int, default=50)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=320)
    args = ap.parse_args()

    import torch

    import fusionmapping.train.depth as depth_training
    from fusionmapping.models.depth import DepthNetConfig
    from fusionmapping.train.common import DataConfig
    from fusionmapping.train.depth import TrainDepthConfig, build_dataset, train
    from fusionmapping.train.losses import DepthLossConfig
    from fusionmapping.train.sources import development_frames

    args.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    listing = build_tree(args.work, args.sequences, args.frames, args.distinct)
    built = time.perf_counter() - t0
    config = TrainDepthConfig(
        model=DepthNetConfig(fusion="ef2", encoder="resnet18", width_mult=0.25, prior="confidence",
                             height=args.height, width=args.width),
        data=DataConfig(sources_file=listing, poses="gt"), loss=DepthLossConfig(lidar_weight=1.0),
        steps=args.steps, batch_size=4, threads=2, progress=False, cost_probe=False, checkpoint_every=10**9,
        run_dir=args.work / "run")
    t0 = time.perf_counter()
    dataset = build_dataset(config, report=lambda _m: None)
    opened = time.perf_counter() - t0
    total = args.sequences * args.frames
    print(f"# Opening a source list of {args.sequences} x {args.frames:,} = {total:,} frames "
          f"(hard links to {args.distinct} generated frames; tree built in {built:.1f} s)\n")
    print("| what | frames | samples | s | target |\n|---|---:|---:|---:|---|")
    print(f"| train-depth's dataset from --sources-file (open, readable-frame rule, poses gt, samples) | "
          f"{total:,} | {len(dataset):,} | {opened:.1f} | <= 30 s |")
    del dataset
    t0 = time.perf_counter()
    for spec in config.data.specs():      # the same frames judged by every image's header and end
        development_frames(spec, files_only=False)
    print(f"| for comparison: the readable-frame rule by every image's PNG header and IEND chunk (the check "
          f"before a training source opened from a stat per file; page cache warm) | {total:,} | | "
          f"{time.perf_counter() - t0:.1f} | |")

    shutil.rmtree(args.work / "run", ignore_errors=True)
    seen: dict[int, float] = {}
    step = {"n": 0}
    real_step = depth_training.optimizer_step

    def counted(*a, **k):       # the training loop's step, with the process's RSS after it
        out = real_step(*a, **k)
        step["n"] += 1
        if step["n"] % args.rss_every == 0 or step["n"] == 1:
            seen[step["n"]] = rss_mb()
        return out

    depth_training.optimizer_step = counted
    t0 = time.perf_counter()
    train(config, report=lambda _m: None)
    ran = time.perf_counter() - t0
    depth_training.optimizer_step = real_step
    print(f"\n# Resident memory over {args.steps} steps (ef2 ResNet-18 x0.25 at {args.height}x{args.width}, batch 4, "
          f"frames drawn at random over {total:,}, DataLoader in the process, torch {torch.__version__}; "
          f"{ran:.0f} s)\n")
    print("| step | RSS (MiB) | vs step 50 |\n|---:|---:|---:|")
    base = seen.get(50)
    for k in sorted(seen):
        rel = f"{(seen[k] / base - 1) * 100:+.1f} %" if base else ""
        print(f"| {k} | {seen[k]:.0f} | {rel} |")
    if base is not None:
        last = max(seen)
        print(f"\nRSS growth from step 50 to step {last}: {(seen[last] / base - 1) * 100:+.1f} % (target <= 10 %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
