"""k-nearest-neighbour search for the per-frame hot paths (F_refine features, Map_t errors).

:class:`KnnIndex` wraps `pykdtree <https://github.com/storpipfugl/pykdtree>`_ (a kd-tree with
OpenMP-parallel queries, float32), which builds and queries faster than
:class:`scipy.spatial.cKDTree` (``fusionmapping bench --stages map_errors_ckdtree map_errors_pykdtree``
compares them); the per-frame pipeline makes three such searches per frame. Training code, which needs neither
speed nor float32, keeps using cKDTree.

:func:`grid_neighbours` is the organised-cloud search (PCL's ``OrganizedNeighbor`` idea): for
points back-projected from a depth image on a regular pixel grid, a point's nearest 3D
neighbours lie among its image neighbours, so the k nearest are picked, by true 3D distance,
from the ``(2 r + 1)^2 - 1`` grid cells around it. No tree, O(N) and vectorised.
"""

from __future__ import annotations

import numpy as np
import torch
from pykdtree.kdtree import KDTree

_MISSING = np.iinfo(np.uint32).max  # pykdtree's index where fewer than k points exist


class KnnIndex:
    """Nearest neighbours in a fixed (M, D) point set, D = 2 or 3 (float32 internally)."""

    def __init__(self, points: np.ndarray):
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32))
        if pts.ndim != 2 or len(pts) == 0:
            raise ValueError(f"KnnIndex needs a non-empty (M, D) array, got shape {pts.shape}")
        self.points = pts
        self._tree = KDTree(pts)

    def __len__(self) -> int:
        return len(self.points)

    def query(self, x: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """``(dist (N, k) float32 metres, idx (N, k) int64)``, nearest first.

        Where the set holds fewer than ``k`` points the missing columns repeat the farthest
        neighbour found, so the result always has ``k`` columns.
        """
        q = np.ascontiguousarray(np.asarray(x, dtype=np.float32)[:, :self.points.shape[1]])
        if len(q) == 0:
            return np.zeros((0, k), np.float32), np.zeros((0, k), np.int64)
        dist, idx = self._tree.query(q, k=k)
        if k == 1:
            dist, idx = dist[:, None], idx[:, None]
        idx = idx.astype(np.int64)
        missing = idx == _MISSING
        if missing.any():
            last = min(len(self.points), k) - 1          # the same for every row
            idx = np.where(missing, idx[:, last:last + 1], idx)
            dist = np.where(missing, dist[:, last:last + 1], dist)
        return dist.astype(np.float32, copy=False), idx


def grid_neighbours(points: np.ndarray, pixel_uv: np.ndarray, stride: int, k: int,
                    radius: int = 2) -> np.ndarray:
    """(N, k) int64 indices of each point's k nearest 3D neighbours among its grid neighbours.

    Args:
        points: (N, 3) points back-projected from pixels ``pixel_uv``.
        pixel_uv: (N, 2) integer (u, v) pixel of each point, all on one ``stride`` grid
            (as :func:`fusionmapping.pipeline.backproject_depth` returns them).
        stride: pixel spacing of that grid.
        k: neighbours per point (the point itself excluded).
        radius: candidates are the grid cells within ``radius`` in u and v (2: a 5 x 5 window,
            24 candidates).

    Neighbours are sorted nearest first. Where fewer than ``k`` candidates exist (holes of the
    grid: pixels without depth, image borders) the list is padded with the farthest one found,
    and a point with no candidate at all is its own neighbour (zero offsets).
    """
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(p)
    if n == 0:
        return np.zeros((0, k), np.int64)
    # torch for the grid arithmetic and the top-k (multi-threaded)
    g = torch.from_numpy(np.asarray(pixel_uv, dtype=np.int64).reshape(-1, 2)) // int(stride)
    r = int(radius)
    rows, cols = int(g[:, 1].max()) + 1, int(g[:, 0].max()) + 1
    offsets = [(dv, du) for dv in range(-r, r + 1) for du in range(-r, r + 1) if (dv, du) != (0, 0)]
    # the points as a (3, rows, cols) image padded by r, NaN in empty cells: the squared distance
    # to the candidate at one offset is a difference of two shifted views of it, contiguous
    # element-wise work instead of an (N, C) gather per axis
    img = torch.full((3, rows + 2 * r, cols + 2 * r), float("nan"))
    img[:, g[:, 1] + r, g[:, 0] + r] = torch.from_numpy(np.ascontiguousarray(p.T))
    centre_img = img[:, r:r + rows, r:r + cols]
    d2_img = torch.empty((rows, cols, len(offsets)))
    diff = torch.empty((3, rows, cols))
    for j, (dv, du) in enumerate(offsets):
        torch.sub(img[:, r + dv:r + dv + rows, r + du:r + du + cols], centre_img, out=diff)
        d2_img[:, :, j] = diff.square_().sum(0)
    d2 = d2_img.view(rows * cols, -1)[g[:, 1] * cols + g[:, 0]]                  # (N, C)
    d2 = torch.nan_to_num_(d2, nan=float("inf"))                              # empty cell: never picked
    kk = min(k, d2.shape[1])
    dist, order = torch.topk(d2, kk, dim=1, largest=False, sorted=True)       # nearest first
    # the point index of each picked cell, from a flat (padded rows, padded cols) lookup table
    width = cols + 2 * r
    lut = torch.full(((rows + 2 * r) * width,), -1, dtype=torch.int64)
    centre = (g[:, 1] + r) * width + (g[:, 0] + r)
    self_idx = torch.arange(n)
    lut[centre] = self_idx
    steps = torch.tensor([dv * width + du for dv, du in offsets])
    found = torch.isfinite(dist)
    idx = torch.where(found, lut[centre[:, None] + steps[order]], self_idx[:, None])
    if not bool(found.all()):
        # pad with the farthest neighbour found; a point with none is its own neighbour
        last = (found.sum(dim=1) - 1).clamp_(min=0)
        fill = torch.where(found[:, 0], idx.gather(1, last[:, None])[:, 0], self_idx)
        idx = torch.where(found, idx, fill[:, None])
    if kk < k:
        idx = torch.cat([idx, idx[:, -1:].expand(n, k - kk)], dim=1)
    return idx.numpy()


__all__ = ["KnnIndex", "grid_neighbours"]
