"""``fusionmapping odometry``: run (or load) kiss-icp over a sequence and report it.

Prints the frame count, the registration rate, whether the cache was used and, where
ground-truth poses exist, KITTI-style drift (translational %, rotational deg/m over fixed path
lengths) and ATE (:mod:`fusionmapping.odometry.metrics`).
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from ..data.selection import SequenceArgs, open_selected
from ..data.types import Sequence, describe_gaps, ground_truth_poses
from ..io import atomic_write, check_output_file
from .kiss import OdometryConfig, OdometryResult, load_or_run_odometry
from .metrics import ate_m, kitti_drift, path_distances_m


@dataclass
class OdometryCommand(SequenceArgs):
    """Run kiss-icp LiDAR odometry over a sequence's 3D scans (cached in the user cache).

    Settings left unset come from the sequence's platform preset (real KITTI: kiss-icp's
    defaults; synthetic: ground/ceiling dropped; see fusionmapping.odometry.kiss.odometry_config_for).

    Drift and ATE are reported against the sequence's ground-truth poses where it has them (KITTI
    odometry's poses/, KITTI raw's oxts/); --poses gt requires them.

    Example: fusionmapping odometry --data-root ../shared/kitti-real/raw --sequence 2011_09_26_drive_unknown_sync --json
    """

    json: bool = False
    """Print one JSON object instead of a human summary."""
    cache: bool = True
    """Reuse (and write) the pose cache; ``--no-cache`` recomputes and overwrites it."""
    poses_out: Path | None = None
    """Also write the camera-2 poses (KITTI format: 12 numbers per line, camera-to-world)."""
    poses: Literal["auto", "gt", "none"] = "auto"
    """Ground truth to score kiss-icp against: ``auto`` where the sequence has it, ``gt`` requires
    it (one line saying why it is missing: no oxts/, packets missing for some frames, ...),
    ``none`` reports no drift."""
    odometry: Annotated[OdometryConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=OdometryConfig)
    """kiss-icp settings."""


def summarise(sequence: Sequence, result: OdometryResult, poses_gt: Literal["auto", "gt", "none"] = "auto") -> dict:
    """The JSON-ready report of ``fusionmapping odometry`` (``poses_gt``: as ``--poses``)."""
    poses = result.poses_world_velo
    runs = result.runs or [(0, len(poses))]
    steps = np.concatenate([np.linalg.norm(np.diff(poses[a:b, :3, 3], axis=0), axis=1) for a, b in runs])
    out: dict = {
        "sequence": sequence.name,
        "layout": sequence.layout,
        "num_frames": result.num_frames,
        "hz": round(result.hz, 2),
        "hz_median": round(result.hz_median, 2),
        "cached": result.cached,
        "cache_path": None if result.cache_path is None else str(result.cache_path),
        "path_length_m": round(float(steps.sum()), 4),
        "final_position_m": np.round(poses[-1, :3, 3], 4).tolist(),
        "mean_step_m": round(float(steps.mean()), 5) if len(steps) else 0.0,
        "config": asdict(result.config),
        "gt_poses": False,
        "num_skipped": len(result.skipped),
        "skipped_frames": [{"index": i, "reason": r} for i, r in result.skipped],
    }
    if len(runs) > 1:
        ids = sequence.frame_ids
        out["runs"] = [[int(ids[a]), int(ids[b - 1])] for a, b in runs]   # first, last frame number
        out["note"] = (f"gaps in the frame numbers ({describe_gaps(ids)}): kiss-icp ran on each of the "
                       f"{len(runs)} runs of consecutive frames, each in its own world; drift and ATE per run, pooled")
    gt = (None if poses_gt == "none" else
          ground_truth_poses(sequence, "use --poses auto or none") if poses_gt == "gt" else sequence.poses_world_velo)
    if gt is None and poses_gt == "auto" and getattr(sequence, "poses_problem", None):
        out["gt_poses_problem"] = sequence.poses_problem
    if gt is not None:
        drift = kitti_drift(gt, poses, runs=runs)
        out.update({
            "gt_poses": True,
            "gt_poses_source": None if getattr(sequence, "poses_source", None) is None else str(sequence.poses_source),
            "gt_path_length_m": round(float(sum(path_distances_m(gt[a:b])[-1] for a, b in runs)), 4),
            "trans_err_pct": None if drift.trans_err_pct is None else round(drift.trans_err_pct, 4),
            "rot_err_deg_per_m": None if drift.rot_err_deg_per_m is None else round(drift.rot_err_deg_per_m, 6),
            "segment_lengths_m": list(drift.lengths_m),
            "num_segments": drift.num_segments,
            "ate_m": round(ate_m(gt, poses, runs), 5),
        })
    return out


def write_kitti_poses(path: Path, poses: np.ndarray) -> None:
    with atomic_write(path, "w") as f:
        for T in poses:
            f.write(" ".join(f"{v:.9e}" for v in T[:3].reshape(-1)) + "\n")


def main(argv: list[str], prog: str = "fusionmapping odometry") -> int:
    cmd = tyro.cli(OdometryCommand, args=argv, prog=prog)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s", stream=sys.stderr)
    if cmd.poses_out is not None:
        check_output_file(cmd.poses_out, need_bytes=1_000_000, what="poses file")
    seq = open_selected(cmd)
    if cmd.poses == "gt":   # before kiss-icp runs: refuse at once
        ground_truth_poses(seq, "use --poses auto or none")
    result = load_or_run_odometry(seq, cmd.odometry, use_cache=cmd.cache, progress=len(seq) > 20)
    report = summarise(seq, result, cmd.poses)
    if cmd.poses_out is not None:
        write_kitti_poses(cmd.poses_out, result.poses_world_cam2)
        report["poses_out"] = str(cmd.poses_out)
    if cmd.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"{report['sequence']} ({report['layout']}): {report['num_frames']} frames, "
              f"{report['hz']:.1f} Hz registration{' (cached run)' if report['cached'] else ''}, "
              f"path {report['path_length_m']:.2f} m")
        if report["gt_poses"]:
            te, re_ = report["trans_err_pct"], report["rot_err_deg_per_m"]
            print(f"  vs ground truth: translational {te if te is None else f'{te:.3f}'} %, "
                  f"rotational {re_ if re_ is None else f'{re_:.5f}'} deg/m over "
                  f"{report['segment_lengths_m']} m segments ({report['num_segments']}), "
                  f"ATE {report['ate_m']:.4f} m")
        if "note" in report:
            print(f"  {report['note']}")
        if report["num_skipped"]:
            shown = ", ".join(str(s["index"]) for s in report["skipped_frames"][:20])
            print(f"  skipped {report['num_skipped']} unreadable frame(s) (poses predicted across the gap): {shown}")
        if report["cache_path"]:
            print(f"  cache: {report['cache_path']}")
    return 0
