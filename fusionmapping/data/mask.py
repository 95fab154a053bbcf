"""The 3D-Mask of paper Eq. 4-7: the 2D laser scan painted into the image as a depth band.

Each laser point p is copied down by ``below_m`` (lower boundary L_l, Eq. 4: on the ground for a
laser 1.2 m up) and up by ``above_m`` (upper boundary L_u, Eq. 5: 2.0 m above the ground, the
height of most road objects); both are projected with the calibration (Eq. 6), and every pixel
between the two projected boundaries gets the camera depth ``s`` of p (Eq. 7), zero elsewhere.

A planar scan is a set of samples, not a surface: to leave no gaps between image columns,
neighbouring scan points that lie on the same surface (no range jump, no angular gap) are joined
into segments, and each segment is drawn as a band whose boundaries and depth are interpolated
per image column (depth with perspective-correct ``1/s`` interpolation, exact for a planar
surface between the two points). Each segment is extended by half a bin at both ends, so even
an isolated point covers its bin's width. Where bands overlap, the nearest surface wins
(z-buffer minimum).

An option beyond the paper, off by default (``MaskConfig.see_through_m``): a planar laser at
1.2 m passes through the windows of the car ahead and through narrow gaps in a near object, and
the band paints the far return over the near object's body. With ``see_through_m > 0``, a run of
returns farther than the returns on both its sides, where those agree with each other and the run
spans at most ``see_through_m`` at their range, is drawn at their range (interpolated in 1/r).

Everything is vectorised: segments -> (column, pair) items -> pixel runs -> ``np.minimum.at``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..geometry import project, transform_points
from .types import Calibration, LaserScan, Mask3D

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MaskConfig:
    """Geometry of the 3D-Mask band and how scan points are joined into surfaces."""

    below_m: float = 1.2
    """Lower boundary: laser points shifted down by this much (paper Eq. 4)."""
    above_m: float = 0.8
    """Upper boundary: laser points shifted up by this much (paper Eq. 5)."""
    min_depth_m: float = 0.5
    """Laser points closer to the camera than this (camera z), or behind it, are not drawn."""
    max_gap_deg: float = 1.0
    """Neighbouring scan points farther apart in azimuth than this are not joined."""
    jump_rel: float = 0.1
    """Neighbours are joined only if their range differs by at most
    ``jump_rel * min(range) * (gap / bin width) + jump_abs_m`` (a range jump = a new surface)."""
    jump_abs_m: float = 0.15
    """Absolute part of the range-jump threshold (metres)."""
    end_caps: bool = True
    """Extend each segment by half a bin at both ends (an isolated point then covers its bin)."""
    see_through_m: float = 0.0
    """Widest run of far returns between two agreeing nearer ones that is drawn at their range
    (metres at that range; module docstring); 0 draws every return where it is (the paper)."""

    def __post_init__(self) -> None:
        if self.below_m < 0 or self.above_m < 0 or self.below_m + self.above_m <= 0:
            raise ConfigError(f"mask needs below_m, above_m >= 0 with a positive sum, got "
                              f"{self.below_m}, {self.above_m}")
        if self.max_gap_deg <= 0 or self.jump_rel < 0 or self.jump_abs_m < 0 or self.see_through_m < 0:
            raise ConfigError("mask max_gap_deg must be positive, jump thresholds and see_through_m non-negative")


SEE_THROUGH_RATIO = 1.2
"""A see-through run is at least this many times as far as the farther of its two sides."""
SEE_THROUGH_AGREE_REL, SEE_THROUGH_AGREE_ABS_M = 0.2, 0.5
"""Its two sides agree when their ranges differ by at most ``rel * min(range) + abs``."""


def _scan_order(scan: LaserScan) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Hit points (M, 3) float64 and their azimuths (M,) in ascending azimuth, the bin width
    (rad), and the permutation from that order back to the scan's rows."""
    pts = np.asarray(scan.points_velo, dtype=np.float64).reshape(-1, 3)
    angles = np.asarray(scan.angles_rad, dtype=np.float64)
    valid = scan.valid
    if len(angles) > 1:
        bin_w = float(np.median(np.diff(angles)))
    else:
        bin_w = math.radians(0.25)
    if int(valid.sum()) == len(pts):
        az = angles[valid]
    else:  # points not aligned with bins: derive azimuths from the points themselves
        az = np.arctan2(pts[:, 1], pts[:, 0])
    order = np.argsort(az, kind="stable")
    return pts[order], az[order], bin_w, order


def _joined(r: np.ndarray, az: np.ndarray, bin_w: float, config: MaskConfig) -> np.ndarray:
    """(M-1,) bool: scan neighbours j, j+1 (ascending azimuth ``az``, ranges ``r``) lie on one
    surface: no angular gap beyond ``max_gap_deg`` and a range step within
    ``jump_rel * min(range) * (gap / bin width) + jump_abs_m``."""
    gap = np.diff(az)
    allowed = config.jump_rel * np.minimum(r[:-1], r[1:]) * np.maximum(gap / max(bin_w, 1e-9), 1.0) + config.jump_abs_m
    return (gap <= math.radians(config.max_gap_deg)) & (np.abs(np.diff(r)) <= allowed)


def fill_see_through(pts: np.ndarray, az: np.ndarray, bin_w: float, config: MaskConfig
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Scan points with see-through runs (module docstring) moved to the range of their sides.

    Args:
        pts: (M, 3) hit points in ascending azimuth ``az`` (M,), Velodyne frame; ``bin_w`` the bin
            width (rad).
    Returns:
        ``(points, moved)``: (M, 3) float64 copy with the runs' points moved along their rays
        (azimuth and height kept), and the (M,) bool of the points that moved.
    """
    pts = np.array(pts, dtype=np.float64)
    if config.see_through_m <= 0 or len(pts) < 3:    # the paper's mask: nothing moves
        return pts, np.zeros(len(pts), dtype=bool)
    r0 = np.hypot(pts[:, 0], pts[:, 1])
    r = r0.copy()
    max_gap = math.radians(config.max_gap_deg)
    for _ in range(len(r)):                          # a filled run joins its sides: look again
        starts = np.flatnonzero(np.r_[True, ~_joined(r, az, bin_w, config)])
        ends = np.r_[starts[1:] - 1, len(r) - 1]
        s, e = starts[1:-1], ends[1:-1]               # runs with a neighbour on both sides
        left, right = r[s - 1], r[e + 1]
        near = np.maximum(left, right)
        fill = ((az[s] - az[s - 1] <= max_gap) & (az[e + 1] - az[e] <= max_gap)
                & (np.abs(left - right) <= SEE_THROUGH_AGREE_REL * np.minimum(left, right) + SEE_THROUGH_AGREE_ABS_M)
                & (np.minimum.reduceat(r, starts)[1:-1] >= SEE_THROUGH_RATIO * near)
                & ((az[e + 1] - az[s - 1]) * near <= config.see_through_m))
        if not fill.any():
            break
        s, e, left, right = s[fill], e[fill], left[fill], right[fill]
        n = e - s + 1
        k = np.repeat(s, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))   # the runs' points
        a0, a1 = np.repeat(az[s - 1], n), np.repeat(az[e + 1], n)
        t = (az[k] - a0) / (a1 - a0)
        r[k] = 1.0 / ((1.0 - t) / np.repeat(left, n) + t / np.repeat(right, n))
    moved = r != r0
    pts[moved, :2] *= (r[moved] / r0[moved])[:, None]
    return pts, moved


def _segments(pts: np.ndarray, az: np.ndarray, front: np.ndarray, bin_w: float,
              config: MaskConfig) -> np.ndarray:
    """(M,) int32 segment id per point (ascending along the scan), -1 where not ``front``."""
    m = len(pts)
    seg = np.full(m, -1, dtype=np.int32)
    if m == 0 or not front.any():
        return seg
    join = front[:-1] & front[1:] & _joined(np.hypot(pts[:, 0], pts[:, 1]), az, bin_w, config)
    starts = np.ones(m, dtype=bool)
    starts[1:] = ~join
    ids = np.cumsum(starts & front) - 1
    seg[front] = ids[front]
    return seg


def _rasterise(cam_c: np.ndarray, cam_l: np.ndarray, cam_u: np.ndarray, src: np.ndarray,
               pair_ok: np.ndarray, calib: Calibration, want_source: bool
               ) -> tuple[np.ndarray, np.ndarray | None]:
    """Draw the bands between consecutive vertices (j, j+1) where ``pair_ok[j]``.

    ``cam_*`` are (V, 3) camera-frame vertices: the laser-plane point, and its lower and upper
    copies. Returns the (H, W) float32 depth image and, if asked, the (H, W) int32 index of the
    laser point (``src`` of the nearer vertex) that each masked pixel took its depth from.
    """
    W, H = calib.width, calib.height

    def nothing() -> tuple[np.ndarray, np.ndarray | None]:
        return (np.zeros((H, W), dtype=np.float32),
                np.full((H, W), -1, dtype=np.int32) if want_source else None)

    j = np.flatnonzero(pair_ok)
    if len(j) == 0:
        return nothing()
    K = calib.K
    uv_c, s, _ = project(K, cam_c)
    uv_l, _, _ = project(K, cam_l)
    uv_u, _, _ = project(K, cam_u)

    u0, u1 = uv_c[j, 0], uv_c[j + 1, 0]
    lo = np.maximum(np.ceil(np.minimum(u0, u1)), 0).astype(np.int64)
    hi = np.minimum(np.floor(np.maximum(u0, u1)), W - 1).astype(np.int64)
    ncol = np.maximum(hi - lo + 1, 0)
    total = int(ncol.sum())
    if total == 0:
        return nothing()
    # one item per (pair, column)
    item_pair = np.repeat(np.arange(len(j)), ncol)
    first = np.cumsum(ncol) - ncol
    col = lo[item_pair] + (np.arange(total) - first[item_pair])
    jj = j[item_pair]
    u = col.astype(np.float64)

    def along(uv: np.ndarray) -> np.ndarray:
        """v of the projected segment (jj, jj+1) of ``uv`` at column u (a straight image line)."""
        a, b = uv[jj], uv[jj + 1]
        du = b[:, 0] - a[:, 0]
        t = np.where(np.abs(du) > 1e-9, (u - a[:, 0]) / np.where(np.abs(du) > 1e-9, du, 1.0), 0.5)
        return a[:, 1] + t * (b[:, 1] - a[:, 1])

    dc = u1[item_pair] - u0[item_pair]
    t = np.where(np.abs(dc) > 1e-9, (u - u0[item_pair]) / np.where(np.abs(dc) > 1e-9, dc, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    inv_s = (1.0 - t) / s[jj] + t / s[jj + 1]      # 1/z is affine in screen space along a line
    s_item = (1.0 / inv_s).astype(np.float32)

    v_l, v_u = along(uv_l), along(uv_u)
    top = np.maximum(np.ceil(np.minimum(v_l, v_u)), 0).astype(np.int64)
    bot = np.minimum(np.floor(np.maximum(v_l, v_u)), H - 1).astype(np.int64)
    nrow = np.maximum(bot - top + 1, 0)
    npix = int(nrow.sum())
    if npix == 0:
        return nothing()
    # Pixels of item i are the rows top_i..bot_i of column col_i: the k-th pixel overall is at
    # flat index (top_i + k - first_i) * W + col_i = k * W + base_i.
    first = np.cumsum(nrow) - nrow
    base = ((top - first) * W + col).astype(np.int32)
    flat = np.arange(npix, dtype=np.int32) * np.int32(W) + np.repeat(base, nrow)
    s_pix = np.repeat(s_item, nrow)
    zbuf = np.full(H * W, np.inf, dtype=np.float32)
    np.minimum.at(zbuf, flat, s_pix)             # nearest surface wins
    zbuf[zbuf == np.inf] = 0.0
    depth = zbuf.reshape(H, W)
    source = None
    if want_source:
        src_item = np.where(t < 0.5, src[jj], src[jj + 1]).astype(np.int32)
        winner = zbuf[flat] == s_pix
        src_flat = np.full(H * W, -1, dtype=np.int32)
        src_flat[flat[winner]] = np.repeat(src_item, nrow)[winner]
        source = src_flat.reshape(H, W)
    return depth, source


def build_mask_with_source(scan: LaserScan, calib: Calibration,
                           config: MaskConfig = MaskConfig()) -> tuple[Mask3D, np.ndarray]:
    """:func:`build_mask`, plus the (H, W) int32 row of ``scan.points_velo`` each masked pixel
    took its depth from (-1 where unmasked). The viewer uses it to link mask pixels to laser
    points; the tests use it to compare against ground truth surface by surface."""
    mask, source = _build(scan, calib, config, want_source=True)
    assert source is not None
    return mask, source


def _build(scan: LaserScan, calib: Calibration, config: MaskConfig, *, want_source: bool
           ) -> tuple[Mask3D, np.ndarray | None]:
    H, W = calib.height, calib.width
    pts_in = np.asarray(scan.points_velo, dtype=np.float64).reshape(-1, 3)
    m = len(pts_in)
    diagnostics: list[str] = []
    lower = pts_in.copy()
    lower[:, 2] -= config.below_m
    upper = pts_in.copy()
    upper[:, 2] += config.above_m

    def empty(why: str) -> tuple[Mask3D, np.ndarray | None]:
        diagnostics.append(why)
        logger.warning("3D-Mask: %s", why)
        nan_uv = np.full((m, 2), np.nan, dtype=np.float32)
        mask = Mask3D(depth_m=np.zeros((H, W), dtype=np.float32), lower_velo=lower.astype(np.float32),
                      upper_velo=upper.astype(np.float32), lower_uv=nan_uv, upper_uv=nan_uv.copy(),
                      segment_id=np.full(m, -1, dtype=np.int32), see_through=np.zeros(m, dtype=bool),
                      diagnostics=diagnostics)
        return mask, (np.full((H, W), -1, dtype=np.int32) if want_source else None)

    if m == 0:
        return empty("laser scan is empty (no returns): all-zero mask")

    pts, az, bin_w, order = _scan_order(scan)
    pts, moved = fill_see_through(pts, az, bin_w, config)
    lower[order, :2] = upper[order, :2] = pts[:, :2]    # the boundaries of moved points move with them
    see_through = np.zeros(m, dtype=bool)
    see_through[order] = moved
    T = calib.T_cam2_velo
    cam = transform_points(T, pts)
    low_v = pts.copy()
    low_v[:, 2] -= config.below_m
    up_v = pts.copy()
    up_v[:, 2] += config.above_m
    cam_l, cam_u = transform_points(T, low_v), transform_points(T, up_v)
    front = ((cam[:, 2] > config.min_depth_m) & (cam_l[:, 2] > config.min_depth_m)
             & (cam_u[:, 2] > config.min_depth_m))
    if not front.any():
        return empty("no laser points in front of the camera: all-zero mask")
    seg = _segments(pts, az, front, bin_w, config)

    # vertices: each segment's points, plus half-bin end caps at the same range
    fidx = np.flatnonzero(front)                      # ascending, so segments are contiguous
    fseg = seg[fidx]
    nseg = int(fseg.max()) + 1
    seg_start = np.flatnonzero(np.r_[True, fseg[1:] != fseg[:-1]])
    seg_end = np.r_[seg_start[1:] - 1, len(fidx) - 1]
    if config.end_caps:
        pos = np.arange(len(fidx)) + 2 * fseg + 1
        nv = len(fidx) + 2 * nseg
        vert_xy = np.zeros((nv, 2))
        vert_src = np.zeros(nv, dtype=np.int64)
        vert_seg = np.zeros(nv, dtype=np.int64)
        vert_xy[pos] = pts[fidx, :2]
        vert_src[pos] = fidx
        vert_seg[pos] = fseg
        k = np.arange(nseg)
        for end, sign, p in ((seg_start, -1.0, pos[seg_start] - 1), (seg_end, 1.0, pos[seg_end] + 1)):
            i = fidx[end]
            r = np.hypot(pts[i, 0], pts[i, 1])
            a = az[i] + sign * bin_w / 2.0
            vert_xy[p] = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
            vert_src[p] = i
            vert_seg[p] = k
    else:
        vert_xy, vert_src, vert_seg = pts[fidx, :2], fidx, fseg
    vc = np.c_[vert_xy, pts[vert_src, 2]]            # each vertex at its laser point's height
    vl, vu = vc.copy(), vc.copy()
    vl[:, 2] -= config.below_m
    vu[:, 2] += config.above_m
    pair_ok = vert_seg[:-1] == vert_seg[1:]
    depth, src_sorted = _rasterise(transform_points(T, vc), transform_points(T, vl),
                                   transform_points(T, vu), vert_src, pair_ok, calib,
                                   want_source=want_source)

    # boundary outputs, back in the scan's own row order
    uv_l, _, _ = project(calib.K, cam_l)
    uv_u, _, _ = project(calib.K, cam_u)
    uv_l[~front] = np.nan
    uv_u[~front] = np.nan
    inv = np.empty_like(order)
    inv[order] = np.arange(m)
    mask = Mask3D(depth_m=depth, lower_velo=lower.astype(np.float32), upper_velo=upper.astype(np.float32),
                  lower_uv=uv_l[inv].astype(np.float32), upper_uv=uv_u[inv].astype(np.float32),
                  segment_id=seg[inv], see_through=see_through, diagnostics=diagnostics)
    source = None
    if src_sorted is not None:
        source = np.where(src_sorted >= 0, order[np.maximum(src_sorted, 0)], -1).astype(np.int32)
    if not (depth > 0).any():
        diagnostics.append(f"{int(front.sum())} laser points in front of the camera, "
                           "none of them inside the image: all-zero mask")
        logger.info("3D-Mask: %s", diagnostics[-1])
    return mask, source


def build_mask(scan: LaserScan, calib: Calibration, config: MaskConfig = MaskConfig()) -> Mask3D:
    """The 3D-Mask of ``scan`` on camera 2 of ``calib`` (paper Eq. 4-7).

    Args:
        scan: the 2D laser scan (extracted or native), Velodyne frame.
        calib: camera intrinsics/extrinsics and image size (use ``calib.scaled`` for a network
            resolution).
        config: band heights and segment joining.

    Returns:
        :class:`Mask3D` whose ``depth_m`` is (H, W) float32 camera z of the laser point drawn at
        each pixel (a see-through point at its sides' range; 0 elsewhere), with per-laser-point
        boundaries in 3D and in pixels and the segment each point was joined into. An empty scan
        or one with nothing in front of the camera gives an all-zero mask and a line in
        ``diagnostics``.
    """
    return _build(scan, calib, config, want_source=False)[0]
