"""How far could *any* F_refine move EMD on a validation sequence? Oracle and hybrid clouds.

    python scripts/emd_oracle.py DATA_ROOT [--sequence 00] [--frames 8:40:2] [--emd-voxel-m 0.2|none]

For each frame the shipped ef2 network gives hat PL_t (stride 4) and the shipped F_refine tilde
PL_t; both are scored against Map_t (kiss-icp poses) with the 3D protocol of ``fusionmapping eval``
(EMD mean of 3 draws), next to clouds that use the synthetic ground truth:

* ``GT depth in R``: dense ground-truth depth in the pixels of region R, F_est's elsewhere (R = all
  pixels is the protocol's floor: a perfect depth network);
* ``oracle, clip c``: every hat point moved toward its true position (same pixel, GT depth) by at
  most c metres per axis: the best a refinement bounded like F_refine (2 m) could do;
* ``Eq. 12 optimum``: every hat point moved to its nearest Map_t point (clipped at 2 or 5 m per
  axis, or not at all: EFS 0), what the paper's loss rewards.

``--emd-voxel-m none`` scores EMD on raw points (a random subsample of each cropped cloud, the
usual point-cloud EMD) instead of the eval's 0.2 m voxel centroids.

Prints a markdown table of mean EMD / EFS and the EMD ratio to ef2. Synthetic sequences only.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree

from fusionmapping.data import open_sequence
from fusionmapping.data.selection import FRAME_SYNTAX, parse_frames
from fusionmapping.defaults import MAX_DEPTH_M
from fusionmapping.evaluation.metrics import CloudEvalConfig, cloud_metrics
from fusionmapping.pipeline import Pipeline, PipelineConfig, backproject_depth, lift_pixels

GROUND_KINDS = {"road", "lane_marking", "sidewalk", "kerb", "terrain"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_root")
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--frames", default="8:40:2", help=FRAME_SYNTAX)
    ap.add_argument("--emd-voxel-m", default="0.2", help="EMD voxel size in metres, or 'none' for raw points")
    args = ap.parse_args()
    seq = open_sequence(args.data_root, args.sequence)
    if not seq.is_synthetic:
        raise SystemExit(f"{args.data_root}: not a synthetic sequence (the oracles need its ground truth)")
    kinds = np.array(seq.synth_meta["surface_kinds"])
    stride = 4
    voxel = None if args.emd_voxel_m.lower() == "none" else float(args.emd_voxel_m)
    cfg = CloudEvalConfig(emd_draws=3, emd_voxel_m=voxel)
    pipe = Pipeline.from_checkpoints(depth_ckpt="shipped", refine_ckpt="shipped",
                                     config=PipelineConfig(stride=stride, compute_metrics=False))
    scores: dict[str, list[tuple[float, float]]] = {}

    def score(name: str, cloud: np.ndarray, map_velo: np.ndarray, calib) -> None:
        c = cloud_metrics(cloud, map_velo, cfg, calib)
        scores.setdefault(name, []).append((c.emd_m, c.efs_m2))

    for i in parse_frames(args.frames, len(seq)):
        r = pipe.process(seq, i)
        f, lm = r.frame, r.local_map
        if lm is None:
            continue
        m, calib, pred, gt = lm.points_velo, f.calib, r.depth_m, f.gt_depth_m
        gt_ok = (gt > 0.5) & (gt <= MAX_DEPTH_M)
        kind = np.where(f.gt_surface_id >= 0, kinds[np.clip(f.gt_surface_id, 0, len(kinds) - 1)], "sky")
        ground = gt_ok & np.isin(kind, list(GROUND_KINDS))
        score("ef2 (hat PL_t)", r.pl_hat_velo, m, calib)
        score("ef2 + shipped F_refine (tilde PL_t)", r.pl_tilde_velo, m, calib)
        regions = {"all pixels (the floor)": np.ones_like(gt_ok), "non-ground pixels": ~ground,
                   "ground pixels": ground, "pixels with GT depth < 20 m": gt_ok & (gt < 20.0),
                   "3D-Mask pixels": r.mask.depth_m > 0}
        for name, region in regions.items():
            hybrid = np.where(region, np.where(gt_ok, gt, 0.0), pred).astype(np.float32)
            score(f"GT depth in {name}", backproject_depth(hybrid, calib, stride=stride)[0], m, calib)
        # the true position of each hat point: its pixel at the ground-truth depth
        g = gt[r.pl_uv[:, 1], r.pl_uv[:, 0]]
        ok = (g > 0.5) & (g <= MAX_DEPTH_M)
        true_pts = lift_pixels(r.pl_uv, np.where(ok, g, 1.0), calib)
        delta = np.where(ok[:, None], true_pts - r.pl_hat_velo, 0.0)
        for c in (0.5, 1.0, 2.0, 5.0):
            score(f"oracle, clip {c:g} m per axis", r.pl_hat_velo + np.clip(delta, -c, c), m, calib)
        score("oracle, clip 2 m, x and y only", r.pl_hat_velo + np.clip(delta * [1, 1, 0], -2, 2), m, calib)
        score("oracle, clip 2 m, z only", r.pl_hat_velo + np.clip(delta * [0, 0, 1], -2, 2), m, calib)
        _, j = cKDTree(m).query(r.pl_hat_velo)
        for c in (2.0, 5.0, np.inf):
            score(f"Eq. 12 optimum (nearest Map_t point), clip {c:g} m",
                  r.pl_hat_velo + np.clip(m[j] - r.pl_hat_velo, -c, c), m, calib)
        print(f"frame {i} done", flush=True)

    base = np.mean([e for e, _ in scores["ef2 (hat PL_t)"]])
    print(f"\n{args.data_root} sequence {args.sequence}, frames {args.frames}, stride {stride}, "
          f"EMD mean of {cfg.emd_draws} draws, voxels {voxel} m\n")
    print("| cloud | EMD (m) | EMD / ef2 | EFS (m^2) |\n|---|---:|---:|---:|")
    for name, v in scores.items():
        e, f2 = np.mean([a for a, _ in v]), np.mean([b for _, b in v])
        print(f"| {name} | {e:.3f} | {e / base:.3f} | {f2:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
