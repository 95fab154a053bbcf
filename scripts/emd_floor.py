"""The floor of the EMD / EFS protocol: pseudo-LiDAR from the *ground-truth* depth of a synthetic
sequence, scored against Map_t exactly as ``fusionmapping eval`` scores a network's.

    python scripts/emd_floor.py DATA_ROOT SEQUENCE [--frames 20:36:2] [--strides 2 4]

A perfect depth network would score this; a network's EMD can approach it, not go below it.
Prints one markdown row per stride (mean over the frames; kiss-icp Map_t as in the eval).
"""

from __future__ import annotations

import argparse

import numpy as np

from fusionmapping.data import open_sequence
from fusionmapping.data.selection import FRAME_SYNTAX, parse_frames
from fusionmapping.evaluation.metrics import CloudEvalConfig, cloud_metrics
from fusionmapping.pipeline import Pipeline, PipelineConfig, backproject_depth


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_root")
    ap.add_argument("sequence")
    ap.add_argument("--frames", default="20:36:2", help=FRAME_SYNTAX)
    ap.add_argument("--strides", type=int, nargs="+", default=[2, 4])
    args = ap.parse_args()
    seq = open_sequence(args.data_root, args.sequence)
    frames = parse_frames(args.frames, len(seq))
    maps = Pipeline.laser_only(PipelineConfig(compute_metrics=False))
    cfg = CloudEvalConfig(emd_draws=3)
    print("| stride | frames | EMD of GT-depth pseudo-LiDAR (m) | EFS (m^2) |\n|---:|---:|---:|---:|")
    for stride in args.strides:
        emd, efs = [], []
        for i in frames:
            frame = seq[i]
            if frame.gt_depth_m is None:
                raise SystemExit(f"{args.data_root}: frame {i} has no ground-truth depth (not a synthetic sequence)")
            lm = maps.local_map(seq, i, [])
            if lm is None:
                continue
            cloud, _ = backproject_depth(frame.gt_depth_m, frame.calib, stride=stride)
            c = cloud_metrics(cloud, lm.points_velo, cfg, frame.calib)
            emd.append(c.emd_m)
            efs.append(c.efs_m2)
        print(f"| {stride} | {len(emd)} | {np.mean(emd):.3f} | {np.mean(efs):.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
