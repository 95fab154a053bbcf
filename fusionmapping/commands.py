"""Light subcommands that need no torch: ``fusionmapping info``."""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import dataclass

import numpy as np
import tyro

from .data.selection import SequenceArgs, open_selected
from .errors import DataError, FusionMappingError, frame_out_of_range


@dataclass
class InfoConfig(SequenceArgs):
    """Describe a sequence: layout, frame count, image size, calibration, poses, timestamps.

    Example: fusionmapping info --data-root ../shared/kitti-real/raw --sequence 2011_09_26_drive_unknown_sync --json
    """

    json: bool = False
    """Print one JSON object instead of a human summary."""
    frame: int | None = None
    """Also load this frame and report its image and scan (point count, ranges, ground truth)."""
    check: bool = False
    """Read every image and scan once; fail (exit 2) naming every unreadable frame and the first
    one's problem (slow on long sequences)."""


def _frame_summary(seq, index: int) -> dict:
    n = len(seq)
    if not -n <= index < n:
        raise frame_out_of_range("--frame", index, n)
    f = seq[index]
    pts = f.points_velo
    rng = np.linalg.norm(pts[:, :3], axis=1) if len(pts) else np.zeros(1)
    out = {
        "index": f.index,
        "name": f.name,
        "timestamp_s": f.timestamp_s,
        "image_shape": list(f.image.shape),
        "num_points": int(len(pts)),
        "range_m": [float(rng.min()), float(np.median(rng)), float(rng.max())],
        "image_size": [f.calib.width, f.calib.height],
        "fx": float(f.calib.K[0, 0]),
        "has_pose": f.T_world_velo is not None,
    }
    if f.gt_depth_m is not None:
        out["gt_depth_valid_fraction"] = float((f.gt_depth_m > 0).mean())
    if f.gt_laser is not None:
        out["gt_laser_bins"] = int(len(f.gt_laser.ranges_m))
        out["gt_laser_hits"] = f.gt_laser.num_hits
    return out


def _human(info: dict) -> str:
    w, h = info["image_size"]
    lines = [
        f"{info['sequence']}  ({info['layout']}{', synthetic' if info['is_synthetic'] else ''})",
        f"  folder      {info['data_dir']}",
        f"  frames      {info['num_frames']}  ({info['first_frame']} .. {info['last_frame']})"
        + (f"; gaps: {info['gaps']} ({info['consecutive_runs']} runs of consecutive frames)" if info.get("gaps") else ""),
        f"  image       {w}x{h}, fx={info['fx']:.2f} fy={info['fy']:.2f} cx={info['cx']:.2f} cy={info['cy']:.2f}"
        + ("  (frame 0; calibration differs per frame)" if info["per_frame_calibration"] else ""),
        f"  cam2<-velo  t = [{', '.join(f'{row[3]:+.3f}' for row in info['T_cam2_velo'][:3])}] m",
        f"  timestamps  {info['timestamps_source']}, {info['duration_s']:.2f} s"
        + (f" at {info['hz']:.2f} Hz" if info.get("hz") else ""),
        f"  poses       {info['poses_source'] or 'none'}"
        + (f", path {info['path_length_m']:.1f} m" if "path_length_m" in info else ""),
    ]
    if info.get("ground_truth"):
        lines.append(f"  ground truth {', '.join(info['ground_truth'])}")
    if "bag_topics" in info:   # a bag: its topics, frames and what needs a 3D LiDAR
        t, fr, g = info["bag_topics"], info["bag_frames"], info["ground"]
        lines.append("  topics      " + ", ".join(f"{k} {v}" for k, v in t.items() if v)
                     + ("" if t["lidar"] else "  (no 3D LiDAR: no Map_t, LiDAR metrics or kiss-icp)"))
        lines.append(f"  tf frames   base {fr['base']}, LiDAR/velo {fr['velo']}, camera {fr['camera']}; "
                     f"ground z={g['z_velo_m']:+.3f} m ({g['source']})")
        lines.append(f"  sync        within {info['sync_tolerance_s']:g} s; frames without a scan: "
                     + (", ".join(f"{k} {v}" for k, v in info["unsynchronised_frames"].items()) or "none"))
    if "frame" in info:
        fr = info["frame"]
        lines.append(
            f"  frame {fr['index']} ({fr['name']}): {fr['num_points']} points, ranges "
            f"{fr['range_m'][0]:.1f}/{fr['range_m'][1]:.1f}/{fr['range_m'][2]:.1f} m (min/median/max)"
        )
    if "checked_frames" in info:
        lines.append(f"  check       all {info['checked_frames']} frames read without error")
    return "\n".join(lines)


def info_main(cfg: InfoConfig) -> dict:
    """Build the ``info`` dictionary for ``cfg`` (raises FusionMappingError on bad input)."""
    from .data import describe, readable_frames

    seq = open_selected(cfg)
    info = describe(seq)
    if cfg.frame is not None:
        info["frame"] = _frame_summary(seq, cfg.frame)
    if cfg.check:
        ok, bad = readable_frames(seq, decode=True)
        if bad:
            i, why = bad[0]
            raise DataError(seq.data_dir, f"{len(bad)} of {len(seq)} frames cannot be read "
                                          f"(frames {', '.join(str(j) for j, _ in bad[:20])}); first: frame {i}: {why}")
        info["checked_frames"] = len(ok)
    return info


def main(argv: list[str], prog: str = "fusionmapping info") -> int:
    cfg = tyro.cli(InfoConfig, args=argv, prog=prog)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s", stream=sys.stderr)
    info = info_main(cfg)
    if cfg.json:
        print(json.dumps(info))
    else:
        print(_human(info))
    return 0


if __name__ == "__main__":  # pragma: no cover
    try:
        sys.exit(main(sys.argv[1:]))
    except FusionMappingError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
