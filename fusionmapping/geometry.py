"""Rigid transforms, pinhole projection and back-projection: pure, batch-agnostic functions.

Conventions (README, "Frames"): Velodyne x forward / y left / z up; camera OpenCV x right /
y down / z forward; transforms are named ``T_<to>_<from>`` and act on column vectors, so
``p_cam2 = T_cam2_velo @ p_velo`` and ``T_a_c = T_a_b @ T_b_c``.

Every function accepts arbitrary leading batch dimensions (``...``) and never mutates its
inputs. Pixel centres are at integer coordinates + 0.5 is *not* used: pixel (u, v) is the
centre of column u, row v, as in OpenCV and KITTI's devkit.
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray


def make_T(R: Array, t: Array) -> Array:
    """Stack rotation ``R`` (..., 3, 3) and translation ``t`` (..., 3) into (..., 4, 4)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T: Array) -> Array:
    """Inverse of rigid transforms (..., 4, 4), using R^T rather than a general inverse
    (exact for rigid motions, and stable for the long pose chains of odometry)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T: Array, points: Array) -> Array:
    """Apply ``T`` (..., 4, 4) to ``points`` (..., N, 3); returns (..., N, 3) in ``points``' dtype.

    Works on float64 internally so that world-frame coordinates hundreds of metres from the
    origin keep millimetre precision, then casts back.
    """
    points = np.asarray(points)
    T = np.asarray(T, dtype=np.float64)
    p = points[..., :3].astype(np.float64)
    out = np.einsum("...ij,...nj->...ni", T[..., :3, :3], p) + T[..., None, :3, 3]
    return out.astype(points.dtype if np.issubdtype(points.dtype, np.floating) else np.float64)


def project(K: Array, points_cam: Array, *, min_depth_m: float = 1e-3) -> tuple[Array, Array, Array]:
    """Pinhole projection of camera-frame points.

    Args:
        K: (..., 3, 3) intrinsics.
        points_cam: (..., N, 3) points in the camera frame (metres, z forward).
        min_depth_m: points closer than this (or behind the camera) are marked invalid.

    Returns:
        uv: (..., N, 2) pixel coordinates (float, column then row); undefined where invalid.
        depth_m: (..., N) camera z (the ``s`` of paper Eq. 6).
        valid: (..., N) bool, ``depth_m > min_depth_m``.
    """
    K = np.asarray(K, dtype=np.float64)
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[..., 2]
    valid = z > min_depth_m
    zs = np.where(valid, z, 1.0)
    x = p[..., 0] / zs
    y = p[..., 1] / zs
    u = K[..., None, 0, 0] * x + K[..., None, 0, 1] * y + K[..., None, 0, 2]
    v = K[..., None, 1, 1] * y + K[..., None, 1, 2]
    return np.stack([u, v], axis=-1), z, valid


def pixel_grid(height: int, width: int) -> Array:
    """(H, W, 2) float64 grid of pixel coordinates (u, v)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.stack([u, v], axis=-1)


def backproject(K: Array, depth_m: Array) -> Array:
    """Lift a z-depth image to camera-frame points.

    Args:
        K: (..., 3, 3) intrinsics.
        depth_m: (..., H, W) camera z per pixel, metres (0 = no depth).

    Returns:
        (..., H, W, 3) points in the camera frame; pixels with depth 0 map to the origin.
    """
    K = np.asarray(K, dtype=np.float64)
    d = np.asarray(depth_m, dtype=np.float64)
    H, W = d.shape[-2:]
    uv = pixel_grid(H, W)
    fx = K[..., 0, 0][..., None, None]
    fy = K[..., 1, 1][..., None, None]
    cx = K[..., 0, 2][..., None, None]
    cy = K[..., 1, 2][..., None, None]
    skew = K[..., 0, 1][..., None, None]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - skew * y) / fx
    return np.stack([x * d, y * d, d], axis=-1)


def backproject_pixels(K: Array, uv: Array, depth_m: Array) -> Array:
    """Lift chosen pixels ``uv`` (..., N, 2) with depths (..., N) to camera points (..., N, 3)."""
    K = np.asarray(K, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    d = np.asarray(depth_m, dtype=np.float64)
    fx, fy = K[..., None, 0, 0], K[..., None, 1, 1]
    cx, cy, skew = K[..., None, 0, 2], K[..., None, 1, 2], K[..., None, 0, 1]
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - skew * y) / fx
    return np.stack([x * d, y * d, d], axis=-1)


def rotation_about_z(yaw_rad: float | Array) -> Array:
    """(..., 3, 3) rotation by ``yaw_rad`` about +z (counter-clockwise seen from above)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    c = np.asarray(c, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    R = np.zeros(c.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1] = c, -s
    R[..., 1, 0], R[..., 1, 1] = s, c
    R[..., 2, 2] = 1.0
    return R


def rotation_angle_rad(R: Array) -> Array:
    """Angle (..., ) of rotation matrices (..., 3, 3), robust near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))
