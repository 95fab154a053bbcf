"""EMD / EFS of hat vs tilde PL_t for one F_refine checkpoint on a validation sequence (how the
F_refine training options in fusionmapping/weights/README.md were compared).

    python scripts/refine_probe.py REFINE_CKPT DATA_ROOT [--sequence 00] [--stride 4] [--emd-voxel-m 0.2|none]

Shipped ef2 depth weights, kiss-icp Map_t, frames 8, 12, 16, ... of the sequence, EMD averaged
over 3 draws per frame (``--emd-voxel-m none``: on raw points instead of 0.2 m voxels). Prints one
line: mean EMD hat / tilde and their ratio, mean EFS, the mean absolute offset F_refine applies per
axis (m) and, on synthetic sequences, the mean distance of hat and tilde points to their true
positions (their pixels at the ground-truth depth).
"""

from __future__ import annotations

import argparse

import numpy as np

from fusionmapping.data import open_sequence
from fusionmapping.defaults import MAX_DEPTH_M
from fusionmapping.evaluation.metrics import CloudEvalConfig
from fusionmapping.pipeline import Pipeline, PipelineConfig, lift_pixels


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("refine_ckpt")
    ap.add_argument("data_root")
    ap.add_argument("--sequence", default="00")
    ap.add_argument("--stride", type=int, default=4)
    ap.add_argument("--emd-voxel-m", default="0.2", help="EMD voxel size in metres, or 'none' for raw points")
    args = ap.parse_args()
    voxel = None if args.emd_voxel_m.lower() == "none" else float(args.emd_voxel_m)
    seq = open_sequence(args.data_root, args.sequence)
    cfg = PipelineConfig(stride=args.stride, cloud_eval=CloudEvalConfig(emd_draws=3, emd_voxel_m=voxel))
    pipe = Pipeline.from_checkpoints(depth_ckpt="shipped", refine_ckpt=args.refine_ckpt, config=cfg)
    eh, et, fh, ft, off, dh, dt = [], [], [], [], [], [], []
    for i in range(8, len(seq), 4):
        r = pipe.process(seq, i)
        m = r.metrics
        if m.emd_hat is None or m.emd_tilde is None:
            continue
        eh.append(m.emd_hat)
        et.append(m.emd_tilde)
        fh.append(m.efs_hat)
        ft.append(m.efs_tilde)
        off.append(np.abs(r.pl_tilde_velo - r.pl_hat_velo).mean(0))
        if r.frame.gt_depth_m is not None:
            # distance of each point to its true position: its pixel at the ground-truth depth
            g = r.frame.gt_depth_m[r.pl_uv[:, 1], r.pl_uv[:, 0]]
            ok = (g > 0.5) & (g <= MAX_DEPTH_M)
            true = lift_pixels(r.pl_uv[ok], g[ok], r.frame.calib)
            dh.append(np.linalg.norm(r.pl_hat_velo[ok] - true, axis=1).mean())
            dt.append(np.linalg.norm(r.pl_tilde_velo[ok] - true, axis=1).mean())
    truth = f" | distance to the true position hat {np.mean(dh):.3f} tilde {np.mean(dt):.3f} m" if dh else ""
    print(f"{len(eh)} frames | EMD hat {np.mean(eh):.3f} tilde {np.mean(et):.3f} ratio {np.mean(et) / np.mean(eh):.3f} "
          f"| EFS hat {np.mean(fh):.3f} tilde {np.mean(ft):.3f} | mean |offset| {np.mean(off, 0).round(3)}{truth}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
