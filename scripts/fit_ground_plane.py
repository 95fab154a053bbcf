"""Fit the platform's ground plane (``LaserConfig.ground_slope_velo``) to development LiDAR frames.

    python scripts/fit_ground_plane.py ROOT:SEQ:A:B [ROOT:SEQ:A:B ...]

For every frame, :func:`fusionmapping.data.laser.fit_ground_plane_velo` on the LiDAR points the
camera sees (camera 2's frustum, within 40 m); prints each source's mean plane and the mean over
sources (each drive counts once), which is what ``KITTI_GROUND_SLOPE_VELO`` holds. Evaluation-only
frames are refused or left out, as training does (:func:`fusionmapping.train.sources.development_frames`).
"""

import sys

import numpy as np

from fusionmapping.cli import run_main
from fusionmapping.data.laser import fit_ground_plane_velo
from fusionmapping.errors import ConfigError
from fusionmapping.evaluation.diagnostics import crop_map_to_view
from fusionmapping.train.sources import development_frames, parse_source


def fit_source(text: str) -> np.ndarray:
    """(n_frames, 3) rows (slope_x, slope_y, z_m), one per frame of a ``ROOT:SEQ:A:B`` source."""
    seq, frames, _ = development_frames(parse_source(text, where="source"))
    rows = []
    for i in frames:
        seen = crop_map_to_view(seq.load_points(int(i)), seq.calib, margin_px=0.0, max_depth_m=40.0)
        plane = fit_ground_plane_velo(seen)
        if plane is None:
            print(f"  {seq.name} frame {i}: no ground plane found, left out", file=sys.stderr)
            continue
        rows.append((plane.slope_x, plane.slope_y, plane.z_m))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3)


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__, file=sys.stderr)
        return 2
    means = []
    for text in argv:
        rows = fit_source(text)
        if len(rows) == 0:
            raise ConfigError(f"source {text!r}: no frame with a ground plane")
        m, s = rows.mean(axis=0), rows.std(axis=0)
        means.append(m)
        print(f"{text}: {len(rows)} frames, slope_x {m[0]:+.4f} (std {s[0]:.4f}), slope_y {m[1]:+.4f} "
              f"(std {s[1]:.4f}), z_m {m[2]:+.3f} (std {s[2]:.3f})")
    m = np.mean(means, axis=0)
    print(f"mean over {len(means)} source(s): ground_slope_velo = ({m[0]:.4f}, {m[1]:.4f}), z_m {m[2]:+.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(run_main(lambda: main(sys.argv[1:])))
