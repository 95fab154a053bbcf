"""Paper-style figures (PNG + PDF), headless; ``fusionmapping figures`` (:mod:`fusionmapping.evaluation.figures_cli`).

``fusionmapping figures [--data-root ROOT --sequence ID] --frames 12,40 --out DIR
[--variants none ef2+refine laser-only]`` runs the pipeline for each frame and variant and writes

1. ``fig1_problem_lidar-vs-monocular-vs-fused_<seq>_f<frame>``: LiDAR (Map_t) | monocular
   pseudo-LiDAR (the first variant, ``none`` where given) | fused (the last variant),
   bird's-eye view, with long-tail and misaligned points highlighted (paper Fig. 1);
2. ``fig2_3d-mask_laser-bev-side-and-image-boundaries_<seq>_f<frame>``: the 2D laser scan from
   above, its lower / upper boundaries from the side, the image with the projected boundaries
   and the masked area, and the 3D-Mask's depth (paper Fig. 3);
3. ``fig3_refinement_before-after_long-tails-circled_<seq>_f<frame>_<variant>``: hat PL_t and
   tilde PL_t from above and from the side, long-tail clusters circled (paper Fig. 4, 7);
   for variants with refinement only;
4. ``fig4_gt-red-vs-prediction-blue_bev-and-side_<seq>_f<frame>_<variant>``: Map_t in red,
   hat PL_t in blue (paper Fig. 6);
5. ``fig5_qualitative-grid_<F>frames-x-<V>variants_<seq>``: rows = frames, columns = the image
   with its 3D-Mask, then one bird's-eye panel per variant (paper Fig. 8);

plus ``figures.json`` listing every file with what it shows. Colours, labels and legends come
from :data:`PALETTE` and :data:`LABELS`, the same for every figure.

Library use: each ``figure_*`` function takes FusionResults and returns a matplotlib Figure;
:func:`save_figure` writes it as PNG and PDF atomically. matplotlib is imported lazily with the
Agg backend, so ``import fusionmapping.evaluation.figures`` is cheap and never needs a display.
"""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING
from typing import Sequence as Seq

import numpy as np

from ..errors import ConfigError
from ..geometry import project, transform_points
from ..io import atomic_write_bytes

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from ..result import FusionResult

logger = logging.getLogger(__name__)

PALETTE: dict[str, str] = {
    "gt": "#d62728",          # Map_t / LiDAR reference: red (the paper's ground-truth colour)
    "lidar": "#8c8c8c",       # raw Velodyne scan
    "pl_hat": "#1f77b4",      # preliminary pseudo-LiDAR hat PL_t: blue (the paper's prediction colour)
    "pl_tilde": "#17becf",    # refined pseudo-LiDAR tilde PL_t
    "laser": "#e6b800",       # 2D laser scan L_t
    "mask_lower": "#2ca02c",  # lower boundary L_l (green, as in the paper's Fig. 3)
    "mask_upper": "#9467bd",  # upper boundary L_u (purple)
    "mask_area": "#c5b0d5",   # pixels inside the 3D-Mask
    "long_tail": "#ff7f0e",   # long-tail points
    "misaligned": "#e41a9c",  # misaligned points
    "trajectory": "#bcbd22",  # sensor trajectory
}
"""One colour per layer (``#rrggbb``), shared by every figure and by fm_viewer's rerun recordings."""

LABELS: dict[str, str] = {
    "gt": r"Map$_t$ (LiDAR reference)",
    "lidar": "LiDAR scan",
    "pl_hat": r"$\hat{PL}_t$ (preliminary pseudo-LiDAR)",
    "pl_tilde": r"$\tilde{PL}_t$ (refined pseudo-LiDAR)",
    "laser": r"2D laser scan $L_t$",
    "mask_lower": r"lower boundary $L_l$",
    "mask_upper": r"upper boundary $L_u$",
    "mask_area": "3D-Mask area",
    "long_tail": "long-tail points",
    "misaligned": "misaligned points",
    "trajectory": "trajectory",
}
"""Legend text per layer (matplotlib mathtext)."""

FIGURE_KINDS = ("problem", "mask", "refinement", "gt-vs-pred", "grid")


def _plt():
    import matplotlib

    if matplotlib.get_backend().lower() != "agg":
        matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


# -- geometry helpers -----------------------------------------------------------------------
def in_camera_view(points_velo: np.ndarray, calib, *, margin_px: float = 0.0) -> np.ndarray:
    """(N,) bool: points in front of camera 2 that project inside the image."""
    p = np.asarray(points_velo, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros(0, bool)
    uv, _, valid = project(calib.K, transform_points(calib.T_cam2_velo, p))
    return (valid & (uv[:, 0] >= -margin_px) & (uv[:, 0] < calib.width + margin_px)
            & (uv[:, 1] >= -margin_px) & (uv[:, 1] < calib.height + margin_px))


def decimate(points: np.ndarray, max_points: int) -> np.ndarray:
    """Deterministic uniform-stride subset of at most ``max_points`` rows."""
    points = np.asarray(points)
    if len(points) <= max_points:
        return points
    return points[np.linspace(0, len(points) - 1, max_points).astype(np.int64)]


def boundary_polylines(values: np.ndarray, segment_id: np.ndarray, dtype: type = np.float64) -> list[np.ndarray]:
    """(N, D) boundary points (3D-Mask ``lower_uv``, ``upper_velo``, ...) with (N,) ``segment_id``
    -> polylines: runs of consecutive finite rows with the same segment id >= 0, each (K >= 2, D)
    in ``dtype``. Figures and fm_viewer's recordings draw the 3D-Mask boundaries with it."""
    values = np.asarray(values, dtype=dtype)
    seg = np.asarray(segment_id)
    ok = np.isfinite(values).all(axis=1) & (seg >= 0)
    lines, start = [], None
    for i in range(len(values) + 1):
        if i < len(values) and ok[i] and start is not None and seg[i] == seg[i - 1]:
            continue
        if start is not None and i - start >= 2:
            lines.append(values[start:i])
        start = i if i < len(values) and ok[i] else None
    return lines


def point_clusters(xy: np.ndarray, *, cell_m: float = 1.0, min_points: int = 10,
                   max_clusters: int = 6) -> list[tuple[float, float, float, int]]:
    """Groups of nearby 2D points (8-connected occupied ``cell_m`` cells), largest first.

    Returns ``(centre_x, centre_y, radius, count)`` per cluster with at least ``min_points``;
    the radius covers 95 % of the cluster's points plus half a cell.
    """
    from scipy import ndimage

    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(xy) < min_points:
        return []
    ij = np.floor(xy / cell_m).astype(np.int64)
    lo = ij.min(axis=0)
    ij -= lo
    shape = tuple(ij.max(axis=0) + 1)
    if shape[0] * shape[1] > 4_000_000:  # far outliers: fall back to a coarser grid
        return point_clusters(xy, cell_m=cell_m * 4, min_points=min_points, max_clusters=max_clusters)
    grid = np.zeros(shape, np.int32)
    np.add.at(grid, (ij[:, 0], ij[:, 1]), 1)
    labels, n = ndimage.label(grid > 0, structure=np.ones((3, 3)))
    if n == 0:
        return []
    lab = labels[ij[:, 0], ij[:, 1]]
    counts = np.bincount(lab, minlength=n + 1)
    out = []
    for k in np.argsort(counts[1:])[::-1][:max_clusters] + 1:
        if counts[k] < min_points:
            break
        pts = xy[lab == k]
        c = pts.mean(axis=0)
        r = float(np.percentile(np.linalg.norm(pts - c, axis=1), 95)) + 0.5 * cell_m
        out.append((float(c[0]), float(c[1]), r, int(counts[k])))
    return out


# -- drawing helpers -------------------------------------------------------------------------
@dataclass(frozen=True)
class Style:
    """Sizes and extents shared by the figures."""

    forward_m: float = 40.0
    """Bird's-eye and side views show x in [0, forward_m] (metres ahead of the LiDAR)."""
    max_points: int = 25_000
    """Each cloud is decimated to at most this many points per panel."""
    point_size: float = 1.0
    """Marker area (points^2) of cloud points."""
    highlight_size: float = 4.0
    """Marker area of long-tail / misaligned points."""
    dpi: int = 150
    """Raster resolution (PNG, and the rasterised point layers of the PDF)."""
    lateral_m: float | None = None
    """Half-width of bird's-eye panels (metres); None fits it to the clouds shown together."""


def _handles(keys: Seq[str]) -> list:
    """Legend handles in the palette's colours (markers big enough to read, unlike 1-pt scatters)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = []
    for k in keys:
        label = LABELS[k]
        if k == "mask_area":
            handles.append(Patch(facecolor=PALETTE[k], edgecolor="none", alpha=0.8, label=label))
        elif k in ("mask_lower", "mask_upper", "trajectory"):
            handles.append(Line2D([], [], color=PALETTE[k], lw=2, label=label))
        else:
            handles.append(Line2D([], [], color=PALETTE[k], marker="o", ls="", ms=4, label=label))
    return handles


def _legend(ax: "Axes", keys: Seq[str], *, loc: str = "upper right", fontsize: float = 7.0) -> None:
    ax.legend(handles=_handles(keys), loc=loc, fontsize=fontsize, framealpha=0.85)


def _scatter(ax: "Axes", a: np.ndarray, b: np.ndarray, key: str, style: Style, *, size: float | None = None,
             alpha: float = 1.0, zorder: int = 2) -> None:
    if len(a):
        ax.scatter(a, b, s=size if size is not None else style.point_size, c=PALETTE[key], alpha=alpha,
                   linewidths=0, zorder=zorder, rasterized=True)


def _side_coords(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, z) of (N, 3) Velodyne points: the side view's axes (forward, up)."""
    q = np.asarray(p).reshape(-1, 3)
    return q[:, 0], q[:, 2]


def _bev_coords(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bird's-eye plot coordinates: lateral (right positive, = -y) and forward (x)."""
    p = np.asarray(p).reshape(-1, 3)
    return -p[:, 1], p[:, 0]


def _front(p: np.ndarray, style: Style) -> np.ndarray:
    p = np.asarray(p, dtype=np.float32).reshape(-1, 3)
    return p[(p[:, 0] > -1.0) & (p[:, 0] < style.forward_m)]


def _setup_bev(ax: "Axes", style: Style, title: str, lateral_m: float | None = None) -> None:
    half = style.forward_m * 0.6 if lateral_m is None else lateral_m
    ax.set_xlim(-half, half)
    ax.set_ylim(-1.0, style.forward_m)
    ax.set_aspect("equal")
    ax.set_xlabel("lateral (m, right +)", fontsize=8)
    ax.set_ylabel("forward x (m)", fontsize=8)
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7)
    ax.plot([0], [0], marker="^", color="k", ms=6, zorder=5)


def _setup_side(ax: "Axes", style: Style, title: str, z_range: tuple[float, float]) -> None:
    ax.set_xlim(-1.0, style.forward_m)
    ax.set_ylim(*z_range)
    ax.set_xlabel("forward x (m)", fontsize=8)
    ax.set_ylabel("height z (m, Velodyne frame)", fontsize=8)
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7)
    ax.plot([0], [0], marker=">", color="k", ms=6, zorder=5)


def _map_points(result: "FusionResult") -> tuple[np.ndarray, str]:
    """The reference cloud in the camera's view: Map_t, else the frame's own LiDAR scan."""
    if result.local_map is not None and len(result.local_map.points_velo):
        pts, what = np.asarray(result.local_map.points_velo, np.float32), "Map$_t$"
    else:
        pts, what = np.asarray(result.frame.points_velo, np.float32)[:, :3], "LiDAR scan (no Map$_t$)"
    return pts[in_camera_view(pts, result.frame.calib)], what


def _prediction(result: "FusionResult", stage: str) -> tuple[np.ndarray, str]:
    if stage == "tilde" and result.pl_tilde_velo is not None:
        return np.asarray(result.pl_tilde_velo, np.float32), "pl_tilde"
    return np.asarray(result.pl_hat_velo, np.float32), "pl_hat"


def _lateral_extent(style: Style, *clouds: np.ndarray) -> float:
    """Half-width of a bird's-eye panel that holds 99 % of the clouds' points ahead."""
    if style.lateral_m is not None:
        return float(style.lateral_m)
    lat = [np.abs(_front(c, style)[:, 1]) for c in clouds if len(c)]
    lat = np.concatenate(lat) if lat else np.zeros(0)
    if len(lat) < 10:
        return style.forward_m * 0.6
    return float(np.clip(np.percentile(lat, 99) + 2.0, 5.0, style.forward_m * 0.6))


def _z_range(*clouds: np.ndarray) -> tuple[float, float]:
    zs = np.concatenate([np.asarray(c).reshape(-1, 3)[:, 2] for c in clouds if len(c)] or [np.zeros(1)])
    lo, hi = np.percentile(zs, [0.5, 99.5]) if len(zs) > 10 else (-2.0, 2.0)
    return float(min(lo, -2.0) - 0.5), float(max(hi, 1.0) + 0.5)


def _draw_cloud_panel(ax: "Axes", result: "FusionResult", style: Style, *, stage: str, view: str,
                      highlight: bool, title: str, show_gt: bool = True, circles: list | None = None,
                      lateral_m: float | None = None, z_range: tuple[float, float] | None = None) -> None:
    """One bird's-eye or side panel: reference (red), prediction, optional highlights and circles."""
    gt, _ = _map_points(result)
    pred, key = _prediction(result, stage)
    coords = _bev_coords if view == "bev" else _side_coords
    if show_gt:
        _scatter(ax, *coords(decimate(_front(gt, style), style.max_points)), "gt", style, alpha=0.55, zorder=1)
    _scatter(ax, *coords(decimate(_front(pred, style), style.max_points)), key, style, zorder=2)
    if highlight:
        hat = np.asarray(result.pl_hat_velo, np.float32)
        for name, flags in (("long_tail", result.long_tail), ("misaligned", result.misaligned)):
            sel = _front(hat[np.asarray(flags, bool)], style) if key == "pl_hat" else np.zeros((0, 3), np.float32)
            _scatter(ax, *coords(decimate(sel, style.max_points)), name, style, size=style.highlight_size, zorder=3)
    for cx, cy, r, _n in circles or []:
        from matplotlib.patches import Circle

        ax.add_patch(Circle((cx, cy), r, fill=False, ec=PALETTE["long_tail"], lw=1.6, zorder=4))
    if view == "bev":
        _setup_bev(ax, style, title, lateral_m if lateral_m is not None else _lateral_extent(style, gt, pred))
    else:
        _setup_side(ax, style, title, z_range if z_range is not None else _z_range(_front(gt, style), _front(pred, style)))


def _draw_image_mask(ax: "Axes", result: "FusionResult", *, boundaries: bool = True, title: str = "") -> None:
    img = np.asarray(result.frame.image)
    ax.imshow(img, interpolation="nearest")
    m = np.asarray(result.mask.depth_m) > 0
    if m.any():
        rgba = np.zeros(m.shape + (4,), np.float32)
        c = np.array([int(PALETTE["mask_area"][i:i + 2], 16) / 255 for i in (1, 3, 5)])
        rgba[m, :3] = c
        rgba[m, 3] = 0.55
        ax.imshow(rgba, interpolation="nearest")
    if boundaries:
        for key, uv in (("mask_lower", result.mask.lower_uv), ("mask_upper", result.mask.upper_uv)):
            for line in boundary_polylines(uv, result.mask.segment_id):
                ax.plot(line[:, 0], line[:, 1], color=PALETTE[key], lw=1.2)
    H, W = img.shape[:2]
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)


def _variant_label(result: "FusionResult") -> str:
    return result.variant + (" + F_refine" if result.pl_tilde_velo is not None else "")


def metrics_text(result: "FusionResult") -> str:
    """One line of the frame's metrics for captions and progress lines."""
    m = result.metrics
    parts = []
    if m.abs_rel is not None:
        parts.append(f"AbsRel {m.abs_rel:.3f}")
    emd = m.emd_tilde if (result.pl_tilde_velo is not None and m.emd_tilde is not None) else m.emd_hat
    if emd is not None:
        parts.append(f"EMD {emd:.2f} m")
    parts.append(f"LT {m.num_long_tail}, MA {m.num_misaligned}")
    return ", ".join(parts)


# -- the five figures --------------------------------------------------------------------------
def figure_problem(mono: "FusionResult", fused: "FusionResult", *, style: Style = Style()) -> "Figure":
    """Paper Fig. 1: LiDAR | monocular pseudo-LiDAR | fused, bird's-eye, problems highlighted."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.6), constrained_layout=True)
    gt, what = _map_points(mono)
    _scatter(axes[0], *_bev_coords(decimate(_front(gt, style), style.max_points)), "gt", style)
    lateral = _lateral_extent(style, gt, mono.pl_hat_velo, fused.pl_hat_velo)
    _setup_bev(axes[0], style, f"(a) LiDAR: {what}", lateral)
    _legend(axes[0], ["gt"])
    _draw_cloud_panel(axes[1], mono, style, stage="hat", view="bev", highlight=True, lateral_m=lateral,
                      title=f"(b) monocular pseudo-LiDAR [{mono.variant}]\n{metrics_text(mono)}")
    _legend(axes[1], ["gt", "pl_hat", "long_tail", "misaligned"])
    stage = "tilde" if fused.pl_tilde_velo is not None else "hat"
    _draw_cloud_panel(axes[2], fused, style, stage=stage, view="bev", highlight=stage == "hat", lateral_m=lateral,
                      title=f"(c) fused with the 2D laser [{_variant_label(fused)}]\n{metrics_text(fused)}")
    _legend(axes[2], ["gt", "pl_tilde"] if stage == "tilde" else ["gt", "pl_hat", "long_tail", "misaligned"])
    f = mono.frame
    fig.suptitle(f"Long tails and misalignment of pseudo-LiDAR: sequence {f.sequence}, frame {f.index}", fontsize=11)
    return fig


def figure_mask(result: "FusionResult", *, style: Style = Style()) -> "Figure":
    """Paper Fig. 3: laser scan (BEV), its boundaries (side), image with boundaries + mask, mask depth."""
    plt = _plt()
    fig = plt.figure(figsize=(15, 8), constrained_layout=True)
    gs = fig.add_gridspec(2, 2, width_ratios=[1.0, 2.3])
    ax_bev, ax_side = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[1, 0])
    ax_img, ax_depth = fig.add_subplot(gs[0, 1]), fig.add_subplot(gs[1, 1])
    laser, mask, calib = result.laser, result.mask, result.frame.calib
    pts = np.asarray(laser.points_velo, np.float32).reshape(-1, 3)
    front = in_camera_view(pts, calib)
    # (a) laser scan from above, the camera's field of view as a wedge
    r = style.forward_m
    _scatter(ax_bev, *_bev_coords(pts[~front]), "laser", style, size=3, alpha=0.35)
    _scatter(ax_bev, *_bev_coords(pts[front]), "laser", style, size=5)
    K = calib.K
    for u in (0.0, calib.width - 1.0):
        ray_cam = np.array([(u - K[0, 2]) / K[0, 0], 0.0, 1.0])
        ray_v = calib.T_velo_cam2[:3, :3] @ ray_cam
        ray_v = ray_v / max(np.hypot(ray_v[0], ray_v[1]), 1e-9) * r
        ax_bev.plot([0, -ray_v[1]], [0, ray_v[0]], color="k", lw=0.8, ls="--")
    _setup_bev(ax_bev, style, f"(a) 2D laser scan $L_t$ from above ({laser.num_hits} returns; dashed: camera view)")
    ax_bev.set_xlim(-r, r)
    ax_bev.set_ylim(-r * 0.5, r)
    _legend(ax_bev, ["laser"])
    # (b) side view: laser plane and the two boundaries
    lidar = np.asarray(result.frame.points_velo, np.float32)[:, :3]
    lidar = lidar[in_camera_view(lidar, calib)]
    _scatter(ax_side, lidar[:, 0], lidar[:, 2], "lidar", style, alpha=0.4, zorder=1)
    lower = np.asarray(mask.lower_velo, np.float32).reshape(-1, 3)
    upper = np.asarray(mask.upper_velo, np.float32).reshape(-1, 3)
    # rows of the boundaries belong to laser points; keep those the camera sees (their midpoint is
    # on the laser point's vertical line, inside the mask band)
    seen = (np.asarray(mask.segment_id) >= 0) & in_camera_view(0.5 * (lower + upper), calib)
    for key, p3 in (("mask_lower", lower), ("mask_upper", upper)):
        _scatter(ax_side, p3[seen, 0], p3[seen, 2], key, style, size=4, zorder=3)
    _scatter(ax_side, pts[front, 0], pts[front, 2], "laser", style, size=5, zorder=4)
    _setup_side(ax_side, style, "(b) side view: $L_t$ and the boundaries (camera view)",
                (min(float(laser.plane_z_velo_m) - 2.5, -2.5), 2.0))
    _legend(ax_side, ["lidar", "laser", "mask_upper", "mask_lower"])
    # (c) image with projected boundaries and the masked area
    _draw_image_mask(ax_img, result, title=f"(c) image with the projected boundaries and the 3D-Mask "
                                           f"({100 * mask.coverage:.1f} % of pixels)")
    _legend(ax_img, ["mask_upper", "mask_lower", "mask_area"], loc="upper right")
    # (d) the 3D-Mask channel: depth s of the laser point per masked pixel
    md = np.where(np.asarray(mask.depth_m) > 0, mask.depth_m, np.nan)
    im = ax_depth.imshow(md, cmap="viridis", interpolation="nearest")
    ax_depth.set_xticks([])
    ax_depth.set_yticks([])
    ax_depth.set_title("(d) 3D-Mask channel: depth of the laser point per masked pixel (m)", fontsize=9)
    fig.colorbar(im, ax=ax_depth, shrink=0.8, label="depth (m)")
    f = result.frame
    fig.suptitle(f"The 3D-Mask: sequence {f.sequence}, frame {f.index}", fontsize=11)
    return fig


def figure_refinement(result: "FusionResult", *, style: Style = Style()) -> "Figure":
    """Paper Fig. 4/7: hat PL_t (before) and tilde PL_t (after), BEV and side, long tails circled."""
    if result.pl_tilde_velo is None:
        raise ConfigError(f"the refinement figure needs a variant with F_refine; {result.variant!r} has none")
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(13, 10), constrained_layout=True)
    hat = np.asarray(result.pl_hat_velo, np.float32)
    lt = _front(hat[np.asarray(result.long_tail, bool)], style)
    bev_c = point_clusters(np.stack(_bev_coords(lt), axis=1))
    n_lt = int(np.asarray(result.long_tail, bool).sum())
    gt = _map_points(result)[0]
    lateral = _lateral_extent(style, gt, hat, result.pl_tilde_velo)
    z_range = _z_range(_front(gt, style), _front(hat, style), _front(result.pl_tilde_velo, style))
    for col, (stage, name) in enumerate((("hat", "before"), ("tilde", "after"))):
        _draw_cloud_panel(axes[0, col], result, style, stage=stage, view="bev", highlight=stage == "hat",
                          circles=bev_c, lateral_m=lateral, title=f"({'ab'[col]}) {name} refinement, from above")
        _draw_cloud_panel(axes[1, col], result, style, stage=stage, view="side", highlight=stage == "hat",
                          z_range=z_range, title=f"({'cd'[col]}) {name} refinement, from the side")
    m = result.metrics
    extra = []
    if m.emd_hat is not None and m.emd_tilde is not None:
        extra.append(f"EMD {m.emd_hat:.2f} -> {m.emd_tilde:.2f} m")
    if m.efs_hat is not None and m.efs_tilde is not None:
        extra.append(f"EFS {m.efs_hat:.2f} -> {m.efs_tilde:.2f} m$^2$")
    _legend(axes[0, 0], ["gt", "pl_hat", "long_tail", "misaligned"])
    _legend(axes[0, 1], ["gt", "pl_tilde"])
    f = result.frame
    fig.suptitle(f"Refinement by F_refine [{result.variant}]: sequence {f.sequence}, frame {f.index}; "
                 f"{n_lt} long-tail points (largest clusters circled)" + (", " + ", ".join(extra) if extra else ""),
                 fontsize=11)
    return fig


def figure_gt_vs_prediction(result: "FusionResult", *, style: Style = Style()) -> "Figure":
    """Paper Fig. 6: ground truth (Map_t) in red against hat PL_t in blue, from above and the side."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(14, 5.8), constrained_layout=True, width_ratios=[1, 1.4])
    _draw_cloud_panel(axes[0], result, style, stage="hat", view="bev", highlight=False,
                      title="(a) bird's-eye view")
    _draw_cloud_panel(axes[1], result, style, stage="hat", view="side", highlight=False,
                      title="(b) side view")
    _legend(axes[0], ["gt", "pl_hat"])
    _legend(axes[1], ["gt", "pl_hat"])
    f = result.frame
    fig.suptitle(f"Ground truth (red) vs prediction (blue) [{result.variant}]: sequence {f.sequence}, "
                 f"frame {f.index}; {metrics_text(result)}", fontsize=11)
    return fig


def figure_grid(results: dict[tuple[int, str], "FusionResult"], frames: Seq[int], variants: Seq[str], *,
                style: Style = Style()) -> "Figure":
    """Paper Fig. 8: rows = frames; columns = image + 3D-Mask, then one BEV panel per variant."""
    plt = _plt()
    nf, nv = len(frames), len(variants)
    fig, axes = plt.subplots(nf, 1 + nv, figsize=(5.2 + 4.0 * nv, 3.9 * nf), constrained_layout=True,
                             squeeze=False, width_ratios=[1.6] + [1.0] * nv)
    for r, fi in enumerate(frames):
        first = results[(fi, variants[0])]
        _draw_image_mask(axes[r, 0], first, title=f"frame {fi}: image + 3D-Mask")
        lateral = _lateral_extent(style, _map_points(first)[0], *(results[(fi, v)].pl_hat_velo for v in variants))
        for c, v in enumerate(variants):
            res = results[(fi, v)]
            stage = "tilde" if res.pl_tilde_velo is not None else "hat"
            _draw_cloud_panel(axes[r, c + 1], res, style, stage=stage, view="bev", highlight=stage == "hat",
                              lateral_m=lateral, title=f"{v}\n{metrics_text(res)}")
            if r < nf - 1:
                axes[r, c + 1].set_xlabel("")
    keys = ["gt", "pl_hat", "long_tail", "misaligned"]
    if any(results[(fi, v)].pl_tilde_velo is not None for fi in frames for v in variants):
        keys.insert(2, "pl_tilde")
    fig.legend(handles=_handles(["mask_area", "mask_upper", "mask_lower"] + keys), loc="outside lower center",
               ncol=4, fontsize=8, frameon=False)
    fig.suptitle(f"Qualitative comparison over {nf} frame(s) and {nv} variant(s) "
                 f"(sequence {results[(frames[0], variants[0])].frame.sequence})", fontsize=11)
    return fig


def save_figure(fig: "Figure", out_dir: str | Path, stem: str, *, formats: Seq[str] = ("png", "pdf"),
                dpi: int = 150) -> list[Path]:
    """Write ``fig`` as ``out_dir/stem.<fmt>`` for each format (atomic), close it, return the paths."""
    plt = _plt()
    out_dir = Path(out_dir)
    paths = []
    try:
        for fmt in formats:
            buf = io.BytesIO()
            fig.savefig(buf, format=fmt, dpi=dpi, metadata={"Creator": "fusionmapping figures"} if fmt == "png" else None)
            path = out_dir / f"{stem}.{fmt}"
            atomic_write_bytes(path, buf.getvalue())
            paths.append(path)
    finally:
        plt.close(fig)
    return paths


__all__ = ["FIGURE_KINDS", "LABELS", "PALETTE", "Style", "boundary_polylines", "figure_grid",
           "figure_gt_vs_prediction", "figure_mask", "figure_problem", "figure_refinement",
           "point_clusters", "save_figure"]
