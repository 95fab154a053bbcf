"""Two rules for the laser-only depth tried on development frames, and `none` scaled to the laser.

    python scripts/laser_prior_study.py ROOT:SEQ:A:B [--none-ckpt CKPT]

Prints the laser-only depth's AbsRel (metric depth against the projected LiDAR, all pixels, as
``fusionmapping eval`` scores it) on the frames of one source, and beside it:

- **see-through fill**: a run of laser returns farther than the returns on both its sides, which
  agree with each other, and narrower than ``w`` metres at their range (the laser passing
  through a gap or a window of a near object) takes their range, interpolated in 1/r, before the
  3D-Mask is drawn;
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
import dataclasses
import sys

import numpy as np

from fusionmapping.data.laser_prior import laser_only_depth
from fusionmapping.data.mask import build_mask, build_mask_with_source
from fusionmapping.data.types import LaserScan
from fusionmapping.errors import ConfigError
from fusionmapping.evaluation.metrics import project_lidar_depth
from fusionmapping.geometry import backproject_pixels, transform_points
from fusionmapping.pipeline import Pipeline, PipelineConfig
from fusionmapping.train.sources import development_frames, parse_source

FILL_WIDTHS_M = (0.3, 0.6, 1.5)
CAPS = ((3.0, 1.8), (5.0, 1.6), (8.0, 1.4))      # (segment length l, band top h), metres


def fill_see_through(scan: LaserScan, width_m: float, *, ratio: float = 1.2, agree_rel: float = 0.2,
                     agree_abs_m: float = 0.5, max_gap_deg: float = 1.0, jump_rel: float = 0.1,
                     jump_abs_m: float = 0.15) -> LaserScan:
    """``scan`` with see-through runs (module docstring) at the range of their sides."""
    r = np.asarray(scan.ranges_m, np.float64).copy()
    ang = np.asarray(scan.angles_rad, np.float64)
    idx = np.flatnonzero(np.isfinite(r))
    idx = idx[np.argsort(ang[idx])]
    gap = np.radians(max_gap_deg)
    for _ in range(10):                               # a filled run joins its sides; repeat
        rr, aa = r[idx], ang[idx]
        cut = (np.abs(np.diff(rr)) > jump_rel * np.minimum(rr[:-1], rr[1:]) + jump_abs_m) | (np.diff(aa) > gap)
        starts = np.r_[0, np.flatnonzero(cut) + 1]
        ends = np.r_[starts[1:] - 1, len(idx) - 1]
        changed = False
        for s, e in zip(starts[1:-1], ends[1:-1]):
            left, right = rr[s - 1], rr[e + 1]
            if aa[s] - aa[s - 1] > gap or aa[e + 1] - aa[e] > gap:
                continue
            if abs(left - right) > agree_rel * min(left, right) + agree_abs_m:
                continue
            if rr[s:e + 1].min() < ratio * max(left, right) or (aa[e + 1] - aa[s - 1]) * max(left, right) > width_m:
                continue
            t = (aa[s:e + 1] - aa[s - 1]) / (aa[e + 1] - aa[s - 1])
            r[idx[s:e + 1]] = 1.0 / ((1.0 - t) / left + t / right)
            changed = True
        if not changed:
            break
    valid = np.isfinite(r)
    pts = np.stack([r[valid] * np.cos(ang[valid]), r[valid] * np.sin(ang[valid]),
                    np.full(int(valid.sum()), scan.plane_z_velo_m)], axis=1).astype(np.float32)
    return dataclasses.replace(scan, ranges_m=r.astype(np.float32), points_velo=pts)


def cap_short_segments(scan: LaserScan, calib, ground, length_m: float, top_m: float) -> np.ndarray:
    """The laser-only depth with short segments' bands capped (module docstring), (H, W) metres."""
    mask, source = build_mask_with_source(scan, calib)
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
    sums: dict[str, float] = {}
    pixels = 0
    for i in frames:
        frame = seq[int(i)]
        scan = laser_pipe.laser_scan(frame, seq, [])
        ground = laser_pipe.ground_plane(seq, scan)
        gt = project_lidar_depth(frame.points_velo, frame.calib)
        valid = (gt > 0) & (gt <= 80.0)
        pixels += int(valid.sum())

        def score(row: str, depth: np.ndarray) -> None:
            err = np.abs(np.clip(depth[valid], 1e-3, 80.0) - gt[valid]) / gt[valid]
            sums[row] = sums.get(row, 0.0) + float(err.sum())

        md = build_mask(scan, frame.calib).depth_m
        score("laser-only", laser_only_depth(md, frame.calib, ground))
        for w in FILL_WIDTHS_M:
            filled = build_mask(fill_see_through(scan, w), frame.calib).depth_m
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
    print(f"{args.source}: {len(frames)} frames, AbsRel")
    for row, total in sums.items():
        print(f"  {row:48s} {total / pixels:.4f}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
