"""The laser-only depth: a dense depth image from the 3D-Mask and a ground plane, no network.

It is the ``laser-only`` row of the evaluation (what copying the laser gives) and the prior that
F_est corrects when it is built with ``DepthNetConfig.prior = "laser"``
(:mod:`fusionmapping.models.depth`).
"""

from __future__ import annotations

import functools

import numpy as np

from ..defaults import MAX_DEPTH_M
from .laser import GroundPlane
from .types import Calibration


def laser_only_depth(mask_depth_m: np.ndarray, calib: Calibration, ground: GroundPlane, *,
                     max_depth_m: float = MAX_DEPTH_M) -> np.ndarray:
    """A network-free depth image from the 3D-Mask and a ground plane ("laser-only" baseline).

    The world is modelled as the platform's ground plane (``ground``, LiDAR frame; see
    :func:`fusionmapping.data.laser.ground_plane_velo`) plus, in every image column, a
    fronto-parallel wall at the laser's depth in that column (median 3D-Mask depth of the
    column). A column the mask misses is a gap in the scan (a range jump at an object's edge,
    glass, open space), so it takes the farther of the nearest masked columns on its left and
    right (beyond the outermost masked column, that column's). Masked pixels keep the
    mask depth; other pixels see whichever of ground and wall their ray meets first; rays that
    meet neither (sky, no laser at all) get ``max_depth_m``.

    Returns:
        (H, W) float32 depth in metres at ``calib``'s resolution.
    """
    H, W = calib.height, calib.width
    md = np.asarray(mask_depth_m, dtype=np.float32)
    # a camera point p lies on the plane z = c + a x + b y (LiDAR frame) where
    # (T[2] - a T[0] - b T[1]) @ [p, 1] = c, T = T_velo_cam2: one row, as for a flat ground
    T = np.asarray(calib.T_velo_cam2, np.float64)
    row = T[2] - ground.slope_x * T[0] - ground.slope_y * T[1]
    t_ground = _ground_depth(np.asarray(calib.K, np.float64).tobytes(), row.tobytes(), H, W,
                             float(ground.z_m))                                  # (H, W), cached per camera
    # walls: per-column median mask depth, gaps filled from their farther side
    masked = md > 0
    col = np.full(W, np.inf)
    has = masked.any(axis=0)
    if has.any():
        cols = np.flatnonzero(has)
        # median of each masked column's mask depths: sort with the unmasked pixels last (inf)
        vals = np.sort(np.where(masked, md, np.inf).T[cols], axis=1)           # (n_cols, H)
        n = masked.sum(axis=0)[cols]
        j = np.arange(len(cols))
        med = 0.5 * (vals[j, (n - 1) // 2] + vals[j, n // 2])
        wall = np.full(W, np.nan)
        wall[cols] = med
        # a column without a mask: the farther of the nearest masked columns left and right
        i = np.searchsorted(cols, np.arange(W))                                # first masked column >= each
        right, left = cols[np.clip(i, 0, len(cols) - 1)], cols[np.clip(i - 1, 0, len(cols) - 1)]
        col = np.where(has, wall, np.maximum(wall[left], wall[right]))
    depth = np.minimum(t_ground, col[None, :].astype(np.float32))
    depth = np.where(masked, md, depth)
    return np.where(np.isfinite(depth), np.minimum(depth, np.float32(max_depth_m)), np.float32(max_depth_m))


@functools.lru_cache(maxsize=16)
def _ground_depth(K: bytes, row: bytes, H: int, W: int, height_m: float) -> np.ndarray:
    """(H, W) float32 camera depth at which each pixel's ray meets the plane ``row @ [p_cam, 1] =
    height_m``, inf where it never does (rays pointing away from it, the sky); read-only, cached
    per camera and plane (a sweep has one).

    The ray of pixel (u, v) is d_cam = K^-1 [u, v, 1] (z = 1, so the ray parameter is the z-depth);
    ``row`` picks the plane's height coordinate (for a flat ground the velo z row of T_velo_cam2),
    whose change per unit depth is linear in (u, v): dz = row[:3] K^-1 [u, v, 1]."""
    k = np.frombuffer(K, dtype=np.float64).reshape(3, 3)
    t = np.frombuffer(row, dtype=np.float64)
    a, b, c = t[:3] @ np.linalg.inv(k)
    dz = a * np.arange(W, dtype=np.float64)[None, :] + (b * np.arange(H, dtype=np.float64)[:, None] + c)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = (height_m - t[3]) / dz
    depth = np.where((dz < 0) & (depth > 0), depth, np.inf).astype(np.float32)
    depth.flags.writeable = False
    return depth
