"""Depth refinement network F_refine (paper Section III-C, Eq. 8-11).

The preliminary pseudo-LiDAR hat PL_t (back-projected F_est depth, Velodyne frame) is refined
with two geometric constraints taken from the 2D laser scan L_t:

* **Misalignment** (Eq. 8, 10): for each point p, ``F_xy = [n_i.x - p.x, n_i.y - p.y | i=1..k]``
  are the BEV offsets to its ``k`` nearest laser points (2D KNN over ``LaserScan.points_velo``);
  an MLP turns them into an (x, y) correction.
* **Long tails** (Eq. 9, 11): ``F_z = [n_i.z - p.z, bev_i | i=1..k]`` are the height
  differences to its ``k`` nearest neighbours in hat PL_t (3D KNN, the point itself excluded)
  and each neighbour's BEV confidence ``bev_i``; a second MLP turns them into a z correction.
  The confidence map is a Gaussian kernel over the laser scan in BEV:
  ``bev(q) = max_j exp(-|q_xy - l_j|^2 / (2 sigma^2))`` (``confidence="max"``) or the sum of
  those terms (``confidence="sum"``) over the ``k_xy`` nearest laser points ``l_j``.

``tilde p.xy = hat p.xy + MLP_xy(F_xy)`` and ``tilde p.z = hat p.z + MLP_z(F_z)``. Each MLP's
output goes through ``max_offset * tanh(.)`` (a refinement never moves a point further than
that) and its last layer starts at zero, so an untrained F_refine is the identity.

Loss (Eq. 12): mean over points of ``|tilde p_i - Map_t(j*)|^2`` with ``j*`` the nearest
Map_t point *of the refined point* (recomputed every step on ``tilde p.detach()``; the gradient
flows through the refined coordinates, not through the argmin).

Neighbour searches go through libraries, never Python loops: the laser kNN through
:class:`fusionmapping.knn.KnnIndex` (pykdtree), the hat PL_t neighbours of Eq. 9 either through
the organised-cloud search :func:`fusionmapping.knn.grid_neighbours` (``neighbours="grid"``, the
default: hat PL_t is back-projected from a depth image, so the k nearest points in 3D are picked
from each point's 5 x 5 pixel-grid window, with no tree to build) or an exact kd-tree over the
whole cloud (``neighbours="kdtree"``; a checkpoint config without the field means this one).
Fallbacks, reported in :attr:`RefineOutput.notes`:

* empty laser scan -> no constraint exists: identity refinement (tilde PL_t = hat PL_t);
* fewer than ``k`` laser points / hat points -> neighbour lists are padded by repeating the
  farthest neighbour found (the features keep their width).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from ..knn import KnnIndex, grid_neighbours


@dataclass(frozen=True)
class RefineConfig:
    """Architecture and feature parameters of F_refine (saved inside every checkpoint)."""

    k_xy: int = 9
    """Number of nearest 2D-laser points in F_xy (paper: 9)."""
    k_z: int = 9
    """Number of nearest hat PL_t neighbours in F_z (paper: k, same as k_xy)."""
    sigma_m: float = 0.5
    """Width of the Gaussian kernel of the BEV confidence map (metres)."""
    confidence: Literal["max", "sum"] = "max"
    """How kernel responses of the nearby laser points combine into one confidence."""
    hidden_xy: tuple[int, ...] = (32, 32)
    """Hidden widths of the xy MLP."""
    hidden_z: tuple[int, ...] = (32, 32)
    """Hidden widths of the z MLP."""
    feature_scale_m: float = 2.0
    """Offsets are divided by this before they enter the MLPs (keeps inputs near unit scale)."""
    feature_clip_m: float = 20.0
    """Offsets are clipped to +-this (metres) first: far-away laser points carry no detail."""
    max_offset_xy_m: float = 2.0
    """Largest (x, y) correction per axis (tanh bound, metres)."""
    max_offset_z_m: float = 2.0
    """Largest z correction (tanh bound, metres)."""
    neighbours: Literal["grid", "kdtree"] = "grid"
    """How the k_z hat PL_t neighbours of Eq. 9 are found: ``grid`` = the k nearest in 3D among
    each point's pixel-grid window (needs the points' pixels, as the pipeline has them);
    ``kdtree`` = exact kNN over the whole cloud."""
    grid_radius: int = 2
    """Half-size of the ``grid`` window in grid cells (2: 5 x 5 cells, 24 candidates)."""
    self_features: bool = True
    """Append the point's own BEV confidence and its height above the laser plane to both
    feature vectors (an addition to Eq. 8-9: it lets the MLPs tell points on the laser's
    surfaces from points far above or below them). ``False`` is the paper's exact features."""

    def __post_init__(self) -> None:
        if self.k_xy < 1 or self.k_z < 1:
            raise ValueError(f"k_xy and k_z must be >= 1, got {self.k_xy}, {self.k_z}")
        if self.sigma_m <= 0 or self.feature_scale_m <= 0:
            raise ValueError("sigma_m and feature_scale_m must be positive")
        if self.neighbours not in ("grid", "kdtree"):
            raise ValueError(f"neighbours must be 'grid' or 'kdtree', got {self.neighbours!r}")
        if self.neighbours == "grid" and (self.grid_radius < 1 or (2 * self.grid_radius + 1) ** 2 - 1 < self.k_z):
            raise ValueError(f"grid_radius {self.grid_radius} gives fewer than k_z={self.k_z} candidates")

    @property
    def in_xy(self) -> int:
        return 2 * self.k_xy + (2 if self.self_features else 0)

    @property
    def in_z(self) -> int:
        return 2 * self.k_z + (2 if self.self_features else 0)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden_xy"] = list(self.hidden_xy)
        d["hidden_z"] = list(self.hidden_z)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "RefineConfig":
        d = dict(d)
        d["hidden_xy"] = tuple(d.get("hidden_xy", cls.hidden_xy))
        d["hidden_z"] = tuple(d.get("hidden_z", cls.hidden_z))
        d.setdefault("neighbours", "kdtree")  # a config without the field means the kd-tree
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass
class RefineFeatures:
    """Per-point inputs of the two MLPs (numpy, float32)."""

    f_xy: np.ndarray
    """(N, in_xy) scaled BEV offsets to the k_xy nearest laser points (+ self features)."""
    f_z: np.ndarray
    """(N, in_z) scaled height differences to k_z hat neighbours and their confidences."""
    confidence: np.ndarray
    """(N,) BEV confidence of each hat point itself (0..1 for ``max``)."""
    identity: bool = False
    """True when no constraint exists (empty laser scan): the refinement is the identity."""
    notes: list[str] = field(default_factory=list)


@dataclass
class RefineOutput:
    """Result of :func:`refine_points`."""

    points_velo: np.ndarray
    """(N, 3) float32 refined pseudo-LiDAR tilde PL_t."""
    offsets: np.ndarray
    """(N, 3) float32 applied correction (tilde - hat)."""
    confidence: np.ndarray
    """(N,) float32 BEV confidence of each hat point."""
    notes: list[str] = field(default_factory=list)


def _pad_neighbours(idx: np.ndarray, dist: np.ndarray, n_valid: int) -> tuple[np.ndarray, np.ndarray]:
    """cKDTree returns index ``n`` and distance inf where fewer than k neighbours exist;
    replace those entries by the farthest neighbour that was found."""
    missing = idx >= n_valid
    if missing.any():
        last = (~missing).sum(axis=1) - 1  # >= 0 whenever the tree has a point
        rows = np.arange(idx.shape[0])
        idx = np.where(missing, idx[rows, last][:, None], idx)
        dist = np.where(missing, dist[rows, last][:, None], dist)
    return idx, dist


def _knn(tree: cKDTree, query: np.ndarray, k: int, n_valid: int) -> tuple[np.ndarray, np.ndarray]:
    dist, idx = tree.query(query, k=k, workers=-1)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    idx, dist = _pad_neighbours(idx, dist, n_valid)
    return dist, idx


def _as_xy(points: np.ndarray) -> np.ndarray:
    """(M, 2) float64 x, y of (M, 2|3|4) points; (0, 2) for an empty array."""
    a = np.asarray(points, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, 2))
    return a.reshape(-1, a.shape[-1])[:, :2]


def bev_confidence(points_xy: np.ndarray, laser_xy: np.ndarray, config: RefineConfig,
                   index: KnnIndex | None = None) -> np.ndarray:
    """(N,) Gaussian-kernel confidence of BEV positions ``points_xy`` (N, 2) against the laser
    points ``laser_xy`` (M, 2); zeros when the scan is empty."""
    laser_xy = _as_xy(laser_xy)
    if len(laser_xy) == 0:
        return np.zeros(len(points_xy), np.float32)
    index = index if index is not None else KnnIndex(laser_xy)
    dist, _ = index.query(points_xy, min(config.k_xy, len(laser_xy)))
    return _kernel(dist, config)


def _kernel(dist: np.ndarray, config: RefineConfig) -> np.ndarray:
    w = np.exp((dist.astype(np.float32) ** 2) * np.float32(-0.5 / config.sigma_m**2))
    return (w.max(axis=1) if config.confidence == "max" else w.sum(axis=1)).astype(np.float32)


def hat_neighbours(pl_hat_velo: np.ndarray, config: RefineConfig, *, pixel_uv: np.ndarray | None = None,
                   stride: int | None = None) -> tuple[np.ndarray, str]:
    """(N, k_z) int64 nearest hat PL_t neighbours of each point, itself excluded (Eq. 9), and
    the search used (``grid`` or ``kdtree``).

    ``neighbours="grid"`` searches the pixel grid when ``pixel_uv`` (N, 2) and the
    back-projection ``stride`` are given; a cloud without pixels (not from a depth image) falls
    back to the exact kd-tree, whose neighbours the grid search approximates.
    """
    p = np.asarray(pl_hat_velo, dtype=np.float32).reshape(-1, 3)
    n, k_z = len(p), config.k_z
    if config.neighbours == "grid" and pixel_uv is not None and stride is not None:
        return grid_neighbours(p, pixel_uv, stride, k_z, config.grid_radius), "grid"
    if n == 1:
        return np.zeros((1, k_z), np.int64), "kdtree"
    _, idx = _knn(cKDTree(p.astype(np.float64), balanced_tree=False, compact_nodes=False), p, min(k_z + 1, n), n)
    idx = idx[:, 1:]                                                           # drop the point itself
    if idx.shape[1] < k_z:
        idx = np.concatenate([idx, np.repeat(idx[:, -1:], k_z - idx.shape[1], axis=1)], axis=1)
    return idx, "kdtree"


def compute_features(pl_hat_velo: np.ndarray, laser_points_velo: np.ndarray,
                     config: RefineConfig, *, laser_plane_z_m: float = 0.0, pixel_uv: np.ndarray | None = None,
                     stride: int | None = None) -> RefineFeatures:
    """Eq. 8-9 features for every point of hat PL_t.

    Args:
        pl_hat_velo: (N, 3) preliminary pseudo-LiDAR, Velodyne frame (metres).
        laser_points_velo: (M, 3) or (M, 2) laser hits, Velodyne frame (only x, y are used).
        config: feature parameters.
        laser_plane_z_m: laser plane height in the Velodyne frame (used by ``self_features``).
        pixel_uv, stride: (N, 2) source pixel of each point and the pixel stride of the
            back-projection; needed by ``config.neighbours == "grid"``.
    """
    p32 = np.ascontiguousarray(np.asarray(pl_hat_velo, dtype=np.float32).reshape(-1, 3))
    n = len(p32)
    laser_xy = _as_xy(laser_points_velo)
    s, c = config.feature_scale_m, config.feature_clip_m
    notes: list[str] = []
    if n == 0:
        return RefineFeatures(np.zeros((0, config.in_xy), np.float32), np.zeros((0, config.in_z), np.float32),
                              np.zeros(0, np.float32), identity=True, notes=["empty pseudo-LiDAR: nothing to refine"])
    if len(laser_xy) == 0:
        return RefineFeatures(np.zeros((n, config.in_xy), np.float32), np.zeros((n, config.in_z), np.float32),
                              np.zeros(n, np.float32), identity=True,
                              notes=["empty laser scan: F_refine has no constraint, tilde PL_t = hat PL_t"])
    # --- F_xy (Eq. 8): BEV offsets to the k nearest laser points.
    k_xy = config.k_xy
    if len(laser_xy) < k_xy:
        notes.append(f"only {len(laser_xy)} laser points (< k_xy={k_xy}): neighbours padded")
    dist_l, idx_l = KnnIndex(laser_xy).query(p32[:, :2], k_xy)                 # (N, k)
    conf = _kernel(dist_l, config)                                             # (N,)
    # --- F_z (Eq. 9): height differences to the k nearest hat points and their confidences.
    k_z = config.k_z
    if n - 1 < k_z:
        notes.append(f"only {n} pseudo-LiDAR points (<= k_z={k_z}): neighbours padded")
    idx_p, how = hat_neighbours(p32, config, pixel_uv=pixel_uv, stride=stride)
    if how != config.neighbours:
        notes.append("no pixel grid given: hat PL_t neighbours from the exact kd-tree")
    # --- assemble [F_xy | own], [F_z dz | F_z bev | own]; offsets and heights are clipped to
    # +-feature_clip_m and divided by feature_scale_m, confidences are used as they are. In torch,
    # one coordinate at a time: multi-threaded gathers, cheaper than numpy's (N, k, 2) indexing.
    x, y, z = torch.from_numpy(np.ascontiguousarray(p32.T))                    # (N,) each
    lx, ly = torch.from_numpy(np.ascontiguousarray(laser_xy.T, dtype=np.float32))
    il, ip = torch.from_numpy(idx_l), torch.from_numpy(idx_p)
    conf_t = torch.from_numpy(conf)
    inv_s = 1.0 / s
    off = torch.stack([lx[il] - x[:, None], ly[il] - y[:, None]], dim=2)       # (N, k, 2) Eq. 8
    parts_xy = [off.view(n, 2 * k_xy).clamp_(-c, c).mul_(inv_s)]
    parts_z = [(z[ip] - z[:, None]).clamp_(-c, c).mul_(inv_s), conf_t[ip]]     # (N, k) x 2, Eq. 9
    if config.self_features:
        own = torch.stack([conf_t, (z - float(laser_plane_z_m)).clamp_(-c, c).mul_(inv_s)], dim=1)
        parts_xy.append(own)
        parts_z.append(own)
    f_xy, f_z = torch.cat(parts_xy, dim=1).numpy(), torch.cat(parts_z, dim=1).numpy()
    return RefineFeatures(f_xy, f_z, conf, notes=notes)


def _mlp(d_in: int, hidden: tuple[int, ...], d_out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(d_in, h), nn.ReLU(inplace=True)]
        d_in = h
    last = nn.Linear(d_in, d_out)
    nn.init.zeros_(last.weight)  # untrained F_refine = identity
    nn.init.zeros_(last.bias)
    layers.append(last)
    return nn.Sequential(*layers)


class RefineNet(nn.Module):
    """The two per-point MLPs of Eq. 10-11. Batch-agnostic: inputs (..., in_xy) and (..., in_z)."""

    def __init__(self, config: RefineConfig = RefineConfig()):
        super().__init__()
        self.config = config
        self.mlp_xy = _mlp(config.in_xy, config.hidden_xy, 2)
        self.mlp_z = _mlp(config.in_z, config.hidden_z, 1)

    def forward(self, f_xy: torch.Tensor, f_z: torch.Tensor) -> torch.Tensor:
        """Returns (..., 3) offsets (dx, dy, dz) in metres."""
        d_xy = self.config.max_offset_xy_m * torch.tanh(self.mlp_xy(f_xy))   # (..., 2)
        d_z = self.config.max_offset_z_m * torch.tanh(self.mlp_z(f_z))       # (..., 1)
        return torch.cat([d_xy, d_z], dim=-1)

    def refine(self, pl_hat: torch.Tensor, f_xy: torch.Tensor, f_z: torch.Tensor) -> torch.Tensor:
        """tilde PL_t = hat PL_t + offsets, differentiable (training)."""
        return pl_hat + self.forward(f_xy, f_z)


@torch.no_grad()
def refine_points(model: RefineNet, pl_hat_velo: np.ndarray, laser_points_velo: np.ndarray, *,
                  laser_plane_z_m: float = 0.0, pixel_uv: np.ndarray | None = None, stride: int | None = None,
                  chunk: int = 262144) -> RefineOutput:
    """Run F_refine on one frame (inference). Handles empty inputs with the identity fallback.

    ``pixel_uv`` / ``stride``: see :func:`compute_features` (needed for ``neighbours="grid"``).
    """
    pl = np.asarray(pl_hat_velo, dtype=np.float32).reshape(-1, 3)
    feats = compute_features(pl, laser_points_velo, model.config, laser_plane_z_m=laser_plane_z_m,
                             pixel_uv=pixel_uv, stride=stride)
    if feats.identity:
        return RefineOutput(pl.copy(), np.zeros_like(pl), feats.confidence, feats.notes)
    model.eval()
    f_xy = torch.from_numpy(feats.f_xy)
    f_z = torch.from_numpy(feats.f_z)
    offs = torch.cat([model(f_xy[i:i + chunk], f_z[i:i + chunk]) for i in range(0, len(pl), chunk)])
    off = offs.numpy().astype(np.float32)
    return RefineOutput(pl + off, off, feats.confidence, feats.notes)


def refine_loss(refined: torch.Tensor, map_tree: cKDTree, map_points: torch.Tensor,
                max_dist_m: float | None = None, *, map_normals: torch.Tensor | None = None,
                tangential_weight: float = 0.0) -> torch.Tensor:
    """Eq. 12, averaged over points: mean ``|tilde p_i - Map_t(nn(tilde p_i))|^2``.

    Args:
        refined: (N, 3) refined points (requires grad).
        map_tree: cKDTree over ``map_points``.
        map_points: (M, 3) Map_t as a float tensor (same dtype as ``refined``).
        max_dist_m: if set, points whose nearest map point is farther are left out (points the
            map cannot supervise, e.g. beyond its crop radius); ``None`` = the paper's plain sum.
        map_normals: (M, 3) unit normals of Map_t. When given, the squared distance is split into
            its part along the nearest map point's normal (kept) and the tangential rest
            (weighted by ``tangential_weight``): a point-to-plane loss. Map_t is a set of LiDAR
            rings; the plain point-to-point distance rewards pulling pseudo-LiDAR that lies
            correctly on the ground between two rings onto the rings, which the point-to-plane
            form does not.
    """
    _, j = map_tree.query(refined.detach().cpu().numpy(), k=1, workers=-1)
    j = torch.from_numpy(np.asarray(j, dtype=np.int64))
    diff = refined - map_points[j]                                             # (N, 3)
    d2 = (diff**2).sum(dim=-1)
    if map_normals is not None:
        along2 = ((diff * map_normals[j]).sum(dim=-1)) ** 2
        loss_i = along2 + tangential_weight * (d2 - along2)
    else:
        loss_i = d2
    if max_dist_m is not None:
        keep = d2.detach() <= max_dist_m**2
        if not bool(keep.any()):
            return refined.sum() * 0.0
        loss_i = loss_i[keep]
    return loss_i.mean()


def map_normals(points: np.ndarray, *, radius_m: float = 1.0, max_nn: int = 30) -> np.ndarray:
    """(M, 3) float32 unit normals of a LiDAR map (Open3D PCA over a hybrid radius/KNN
    neighbourhood), oriented towards the sensor at the origin."""
    import open3d as o3d

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros((0, 3), np.float32)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    return np.asarray(pcd.normals, dtype=np.float32)


# -- checkpoints ---------------------------------------------------------------------------------

REFINE_CHECKPOINT_KIND = "fusionmapping.refine"
"""The ``kind`` of checkpoints holding a :class:`RefineNet`."""


def save_refine_checkpoint(path, model: RefineNet, *, step: int = 0, optimizer_state: dict | None = None,
                           extra: dict | None = None):
    """Write F_refine (config + weights) atomically. ``extra`` should name the depth checkpoint
    it was trained behind (``depth_variant``, ``depth_resolution``) so a pipeline can check."""
    from ..checkpoint import save_checkpoint

    return save_checkpoint(path, kind=REFINE_CHECKPOINT_KIND, model_config=model.config.to_dict(),
                           model_state=model.state_dict(), step=step, optimizer_state=optimizer_state,
                           extra=extra)


def load_refine_checkpoint(path, *, map_location: str | torch.device = "cpu"):
    """``(model, checkpoint)`` from a refine checkpoint, model in eval mode.

    Raises CheckpointError for a non-checkpoint, another kind (e.g. a depth checkpoint) or
    weights that do not fit the stored config."""
    from ..checkpoint import load_checkpoint
    from ..errors import CheckpointError

    ckpt = load_checkpoint(path, kind=REFINE_CHECKPOINT_KIND, map_location=map_location)
    try:
        model = RefineNet(RefineConfig.from_dict(ckpt.model_config))
        model.load_state_dict(ckpt.model_state)
    except (RuntimeError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: refine weights do not fit the config they carry ({e})") from None
    return model.eval(), ckpt
