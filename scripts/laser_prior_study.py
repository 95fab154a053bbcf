"""Two rules for the laser-only depth tried on development frames, and `none` scaled to the laser.

    python scripts/laser_prior_study.py ROOT:SEQ:A:B [--none-ckpt CKPT]

Prints the laser-only depth's AbsRel and RMSE (metric depth against the projected LiDAR, all
pixels, frame-averaged: ``fusionmapping eval``'s Table I metrics) on the frames of one source, and
beside it:

- **see-through fill** (``MaskConfig.see_through_m``, :mod:`fusionmapping.data.mask`): a run of
  laser returns farther than the returns on both its sides, which agree with each other, and
  narrower than ``w`` metres at their range (the laser through a gap or a window of a near
  object) is drawn at their range; the paper's mask (``w = 0``) is the baseline of every row;
- **short-segment cap**: the band of a laser segment shorter than ``l`` metres (a car, a post,
  not a wall) ends ``h`` metres above the road, and its pixels above take the farther of the
  walls beside the segment (what stands behind an object);
- with ``--none-ckpt``: that ``none`` network's depth, the same scaled per frame by the median
  ratio of the mask depth to it on the masked pixels (metric scale from the laser), and the
  scaled depth outside the 3D-Mask with the laser's inside.

Evaluation-only frames are refused or left out, as training does
(:func:`fusionmapping.train.sources.development_frames`).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from fusionmapping.cli import run_main
from fusionmapping.data.laser_prior import laser_only_depth
from fusionmapping.data.mask import MaskConfig, build_mask, build_mask_with_source
from fusionmapping.data.types import LaserScan
from fusionmapping.evaluation.metrics import depth_metrics, mean_depth_metrics, project_lidar_depth
from fusionmapping.geometry import backproject_pixels, transform_points
from fusionmapping.pipeline import Pipeline, PipelineConfig
from fusionmapping.train.sources import development_frames, parse_source

FILL_WIDTHS_M = (0.3, 0.6, 1.5)
PAPER = MaskConfig(see_through_m=0.0)               # every return drawn where it is
CAPS = ((3.0, 1.8), (5.0, 1.6), (8.0, 1.4))      # (segment length l, band top h), metres


def cap_short_segments(scan: LaserScan, calib, ground, length_m: float, top_m: float) -> np.ndarray:
    """The laser-only depth with short segments' bands capped (module docstring), (H, W) metres."""
    mask, source = build_mask_with_source(scan, calib, PAPER)
    md = mask.depth_m.copy()
    masked = md > 0
    vv, uu = np.nonzero(masked)
    p = transform_points(calib.T_velo_cam2, backproject_pixels(
        calib.K, np.stack([uu, vv], 1).astype(np.float64), md[vv, uu].astype(np.float64)))
    height = np.zeros(md.shape)
    height[vv, uu] = p[:, 2] - ground.z_at(p)
    seg = mask.segment_id
    pix_seg = np.where(source >= 0, seg[np.maximum(source, 0)], -1)
    pts = np.asarray(scan.points_velo, np.float64)
    wall = np.array([np.median(md[masked[:, c], c]) if masked[:, c].any() else np.nan for c in range(md.shape[1])])
    behind = np.zeros_like(md)
    for s in range(int(seg.max()) + 1):
        xy = pts[seg == s, :2]
        here = pix_seg == s
        if len(xy) == 0 or not here.any() or np.linalg.norm(xy.max(0) - xy.min(0)) >= length_m:
            continue
        cols = np.flatnonzero(here.any(axis=0))
        own = float(np.median(md[here]))
        left, right = wall[:cols[0]], wall[cols[-1] + 1:]
        sides = [w[~np.isnan(w)][k] for w, k in ((left, -1), (right, 0)) if (~np.isnan(w)).any()]
        back = max([own, *sides])
        if back > 1.05 * own:
            top = here & (height > top_m)
            md[top] = 0.0
            behind[top] = back
    depth = laser_only_depth(md, calib, ground)
    return np.where(behind > 0, behind, depth)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", help="ROOT:SEQ:A:B (development frames)")
    ap.add_argument("--none-ckpt", default=None, help="a `none` F_est checkpoint to scale to the laser")
    args = ap.parse_args(argv)
    seq, frames, _ = development_frames(parse_source(args.source, where="source"))
    laser_pipe = Pipeline.laser_only(PipelineConfig(compute_metrics=False))
    none_pipe = (Pipeline.from_checkpoints(depth_ckpt=args.none_ckpt, config=PipelineConfig(compute_metrics=False))
                 if args.none_ckpt else None)
    rows: dict[str, list] = {}
    for i in frames:
        frame = seq[int(i)]
        scan = laser_pipe.laser_scan(frame, seq, [])
        ground = laser_pipe.ground_plane(seq, scan)
        gt = project_lidar_depth(frame.points_velo, frame.calib)

        def score(row: str, depth: np.ndarray) -> None:
            rows.setdefault(row, []).append(depth_metrics(depth, gt))

        md = build_mask(scan, frame.calib, PAPER).depth_m
        score("laser-only, the paper's 3D-Mask", laser_only_depth(md, frame.calib, ground))
        for w in FILL_WIDTHS_M:
            filled = build_mask(scan, frame.calib, MaskConfig(see_through_m=w)).depth_m
            score(f"see-through fill, w {w} m", laser_only_depth(filled, frame.calib, ground))
        for length, top in CAPS:
            score(f"short-segment cap, l {length} m, h {top} m",
                  cap_short_segments(scan, frame.calib, ground, length, top))
        if none_pipe is not None:
            d = none_pipe.predict_depth(frame, scan, seq)
            m = md > 0
            s = float(np.median(md[m] / d[m])) if m.any() else 1.0
            score("none", d)
            score("none x median(mask / none)", s * d)
            score("the same outside the 3D-Mask, laser inside", np.where(m, md, s * d))
    print(f"{args.source}: {len(frames)} frames, AbsRel, RMSE (m)")
    for row, per_frame in rows.items():
        m = mean_depth_metrics(per_frame)
        print(f"  {row:48s} {m.abs_rel:.4f}  {m.rmse:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(lambda: main(sys.argv[1:])))
