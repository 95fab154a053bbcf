"""Analytic test scenes for the F_est tests: exact images, depth and poses, rendered in numpy.

A camera drives down a textured corridor (ground, two walls, an end wall). Every pixel's
colour is a smooth function of the 3D point it sees, so warping one view into another with the
true depth and pose reproduces it up to bilinear interpolation error - the ground truth the
warp and loss tests need, with no dependency on the synthetic generator.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusionmapping.data.types import Calibration, Frame, Sequence
from fusionmapping.geometry import invert_T, make_T

CAMERA_HEIGHT_M = 1.5
# OpenCV camera axes expressed in the Velodyne frame (x fwd, y left, z up): cam = R @ velo
R_CAM_VELO = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def rot_y(angle_rad: float) -> np.ndarray:
    """Rotation about the camera's y axis (down): a yaw of the vehicle."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def texture(X: np.ndarray) -> np.ndarray:
    """(..., 3) points -> (..., 3) RGB in [0.05, 0.95]; smooth, different per channel."""
    x, y, z = X[..., 0], X[..., 1], X[..., 2]
    r = 0.5 + 0.2 * np.sin(2.3 * x + 1.1 * z) + 0.15 * np.sin(1.7 * y - 2.9 * z + 0.3)
    g = 0.5 + 0.2 * np.sin(1.3 * x - 2.1 * y + 0.7) + 0.15 * np.sin(3.1 * z + 0.9 * x)
    b = 0.5 + 0.2 * np.sin(2.7 * y + 1.9 * z + 1.1) + 0.15 * np.sin(1.1 * x - 1.4 * z)
    return np.stack([r, g, b], axis=-1)


def intrinsics(height: int, width: int) -> np.ndarray:
    """KITTI-like normalised intrinsics (Monodepth2's) at ``height`` x ``width``."""
    return np.array([[0.58 * width, 0.0, 0.5 * width], [0.0, 1.92 * height, 0.5 * height], [0.0, 0.0, 1.0]])


def render_planes(K: np.ndarray, P_world_cam: np.ndarray, planes: list[tuple[np.ndarray, float]],
                  height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast planes ``n . X = d`` (world frame) from a camera with pose ``P_world_cam``.

    Returns (H, W, 3) float32 RGB and (H, W) float32 z-depth of the nearest plane hit.
    """
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T  # z = 1 in camera
    R, o = P_world_cam[:3, :3], P_world_cam[:3, 3]
    dirs = rays @ R.T
    best = np.full((height, width), np.inf)
    for n, d in planes:
        denom = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (d - n @ o) / denom
        t = np.where((t > 1e-3) & np.isfinite(t), t, np.inf)
        best = np.minimum(best, t)
    X = o + best[..., None] * dirs
    return texture(X).astype(np.float32), best.astype(np.float32)


def corridor_planes(half_width_m: float = 3.0, end_m: float = 30.0) -> list[tuple[np.ndarray, float]]:
    """Ground (1.5 m below the first camera), two side walls and an end wall, world = camera 0."""
    return [
        (np.array([0.0, 1.0, 0.0]), CAMERA_HEIGHT_M),  # ground y = +1.5 (y points down)
        (np.array([1.0, 0.0, 0.0]), half_width_m),  # right wall
        (np.array([1.0, 0.0, 0.0]), -half_width_m),  # left wall
        (np.array([0.0, 0.0, 1.0]), end_m),  # end wall
    ]


def corridor_poses(num_frames: int, step_m: float = 0.4, yaw_rad: float = 0.02) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses driving forward with a slight weave."""
    poses = []
    for i in range(num_frames):
        yaw = yaw_rad * np.sin(0.9 * i)
        poses.append(make_T(rot_y(yaw), [0.15 * np.sin(0.7 * i), 0.0, step_m * i]))
    return np.stack(poses)


class CorridorSequence(Sequence):
    """An in-memory :class:`Sequence` of the corridor, rendered at ``height`` x ``width``."""

    layout = "kitti_odometry"

    def __init__(self, num_frames: int = 8, *, height: int = 96, width: int = 288):
        self.name = "corridor"
        self.root = Path("/nonexistent/corridor")
        self.num_frames = num_frames
        self.planes = corridor_planes()
        self.poses_world_cam2 = corridor_poses(num_frames)
        T_cam2_velo = make_T(R_CAM_VELO, np.zeros(3))
        self.calib = Calibration(K=intrinsics(height, width), T_cam2_velo=T_cam2_velo,
                                 image_size=(width, height))

    def __len__(self) -> int:
        return self.num_frames

    @property
    def poses_world_velo(self) -> np.ndarray:
        return self.poses_world_cam2 @ self.calib.T_cam2_velo

    def render(self, index: int, calib: Calibration) -> tuple[np.ndarray, np.ndarray]:
        return render_planes(calib.K, self.poses_world_cam2[index], self.planes, calib.height, calib.width)

    def load_frame(self, index: int) -> Frame:
        rgb, depth = self.render(index, self.calib)
        # a LiDAR-like point set: every 7th pixel's 3D point, in the Velodyne frame
        v, u = np.mgrid[0:self.calib.height:3, 0:self.calib.width:7]
        d = depth[v, u]
        Kinv = np.linalg.inv(self.calib.K)
        cam = (np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ Kinv.T) * d.reshape(-1, 1)
        velo = cam @ R_CAM_VELO  # R^T applied to row vectors
        points = np.c_[velo, np.zeros(len(velo))].astype(np.float32)
        return Frame(sequence=self.name, index=index, name=f"{index:06d}",
                     image=(rgb * 255).round().astype(np.uint8), points_velo=points, calib=self.calib,
                     timestamp_s=0.1 * index, T_world_velo=self.poses_world_velo[index],
                     gt_depth_m=depth)


def band_mask(sequence: CorridorSequence):
    """A 3D-Mask stand-in: true depth where the seen point is 0.05-2.0 m above the ground."""

    def mask_fn(frame: Frame, calib: Calibration) -> np.ndarray:
        _, depth = sequence.render(frame.index, calib)
        v = np.arange(calib.height, dtype=np.float64)[:, None]
        y_cam = (v - calib.K[1, 2]) / calib.K[1, 1] * depth  # camera y (down) of each pixel's point
        height_above_ground = CAMERA_HEIGHT_M - y_cam
        band = (height_above_ground > 0.05) & (height_above_ground < 2.0)
        return np.where(band, depth, 0.0).astype(np.float32)

    return mask_fn


def relative_pose(P_source: np.ndarray, P_target: np.ndarray) -> np.ndarray:
    """T_source_target = inv(P_source) @ P_target (camera-to-world P)."""
    return invert_T(P_source) @ P_target
