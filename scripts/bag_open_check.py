"""Opening a long recording: a 1,000-camera-frame bag in each format, opened in fresh processes.

    python scripts/bag_open_check.py [--frames 1000] [--work DIR]

Writes the bag (64x24 rgb8 images, 200-point PointCloud2s, a 360-beam LaserScan and tf at every
frame), then opens it twice in a new Python process each time, reading its last frame: the first
open indexes the bag (cached under ``$FM_CACHE_DIR/bags``), the second reads the cached index.
Prints a table of seconds (imports included) and peak resident memory per open. The issue's
targets: <= 5 s and <= 0.5 GB after the first indexing.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from fusionmapping.data.bag_write import BagContent, write_bag

OPEN = ("import resource, sys, time; from pathlib import Path; t0 = time.perf_counter();"
        "from fusionmapping.data import open_sequence; seq = open_sequence(Path(sys.argv[1])); f = seq[len(seq) - 1];"
        "print(len(seq), time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20)")


def long_bag_content(frames: int) -> BagContent:
    """A bag of ``frames`` camera frames 0.1 s apart, each with a cloud, a scan and a tf pose."""
    rng = np.random.default_rng(0)
    c = BagContent(scan_topic="/scan", K=np.array([[50.0, 0, 32], [0, 50, 12], [0, 0, 1]]), image_size=(64, 24))
    c.P = np.c_[c.K, np.zeros(3)]
    T = np.eye(4)
    c.tf_static = [("base_link", "velodyne", T), ("base_link", "laser", T),
                   ("base_link", "camera_optical", np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1.0]]))]
    for i in range(frames):
        t = 1_000_000_000 + i * 100_000_000
        c.images.append((t, rng.integers(0, 255, (24, 64, 3), dtype=np.uint8)))
        c.clouds.append((t + 1_000_000, rng.normal(size=(200, 4)).astype(np.float32)))
        c.scans.append((t - 2_000_000, np.linspace(-np.pi, np.pi, 360, endpoint=False), np.full(360, 3.0, np.float32)))
        c.tf.append((t, "odom", "base_link", np.eye(4)))
    return c


def open_in_fresh_process(path: Path, cache: Path) -> tuple[int, float, float]:
    """(frames, seconds, peak GiB) of one ``open_sequence`` + last-frame read in a new process."""
    env = {**os.environ, "FM_CACHE_DIR": str(cache)}
    out = subprocess.run([sys.executable, "-c", OPEN, str(path)], capture_output=True, text=True, env=env, check=True)
    n, seconds, gib = out.stdout.split()
    return int(n), float(seconds), float(gib)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--work", type=Path, default=None, help="folder for the bags and their cache (default: a temporary one)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="fm-bag-open-") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        content = long_bag_content(args.frames)
        print("| format | frames | first open (indexing), s | peak GiB | later open, s | peak GiB |")
        print("|---|---:|---:|---:|---:|---:|")
        for fmt, name in (("mcap", "long.mcap"), ("ros1", "long.bag"), ("ros2-sqlite3", "long_ros2")):
            path = write_bag(work / name, content, fmt)
            cache = work / f"cache-{fmt}"
            n, t1, m1 = open_in_fresh_process(path, cache)
            _, t2, m2 = open_in_fresh_process(path, cache)
            print(f"| {fmt} | {n} | {t1:.2f} | {m1:.2f} | {t2:.2f} | {m2:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
