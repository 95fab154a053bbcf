"""A tiny ray-cast world for the sensor tests (laser, mask, odometry, local map).

Independent of fusionmapping.data.synth on purpose: the tests of the preprocessing stages should
not fail because the scene generator changed, and the generator is tested against these stages
separately. Open3D's RaycastingScene gives exact LiDAR ranges, planar-laser ranges, camera depth
and the id of the surface every ray hit.

World: z up, ground at z = 0, the LiDAR 1.73 m above it (KITTI). Camera 2 sits at KITTI's
offset from the LiDAR.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d

from fusionmapping.data.types import Calibration, Frame, Sequence
from fusionmapping.geometry import invert_T, make_T

LIDAR_HEIGHT_M = 1.73
K_KITTI = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
# velo (x fwd, y left, z up) -> camera (x right, y down, z fwd), KITTI-like lever arm
R_CAM_VELO = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_CAM2_VELO = make_T(R_CAM_VELO, np.array([0.06, -0.08, -0.27]))


def kitti_calib(width: int = 1241, height: int = 376) -> Calibration:
    K = K_KITTI.copy()
    K[0] *= width / 1241.0
    K[1] *= height / 376.0
    return Calibration(K=K, T_cam2_velo=T_CAM2_VELO.copy(), image_size=(width, height))


class World:
    """Boxes on a ground plane; ``ids`` are geometry ids (ground = 0)."""

    def __init__(self, boxes: list[tuple[tuple[float, float, float], tuple[float, float, float], float]],
                 ground_size_m: float = 400.0):
        self.scene = o3d.t.geometry.RaycastingScene()
        g = o3d.geometry.TriangleMesh.create_box(ground_size_m, ground_size_m, 0.1)
        g.translate((-ground_size_m / 2, -ground_size_m / 2, -0.1))
        self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(g))
        for size, centre, yaw in boxes:
            b = o3d.geometry.TriangleMesh.create_box(*size)
            b.translate((-size[0] / 2, -size[1] / 2, 0.0))
            b.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0, 0, yaw)), center=(0, 0, 0))
            b.translate(centre)
            self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(b))

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rays = np.concatenate([np.broadcast_to(origins, dirs.shape), dirs], axis=-1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        ids = ans["geometry_ids"].numpy().astype(np.int64)
        ids = np.where(np.isfinite(t), ids, -1)
        return t, ids

    def lidar(self, T_world_velo: np.ndarray, *, beams: int = 64, azimuths: int = 1800,
              max_range_m: float = 80.0, noise_m: float = 0.0, seed: int = 0) -> np.ndarray:
        """(N, 4) float32 HDL-64-like scan in the LiDAR frame (x, y, z, 0)."""
        el = np.deg2rad(np.linspace(2.0, -24.8, beams))
        az = np.deg2rad(np.linspace(-180.0, 180.0, azimuths, endpoint=False))
        E, A = np.meshgrid(el, az, indexing="ij")
        d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
        R, o = T_world_velo[:3, :3], T_world_velo[:3, 3]
        t, _ = self.cast(o, d @ R.T)
        if noise_m:
            t = t + np.random.default_rng(seed).normal(0.0, noise_m, t.shape)
        ok = np.isfinite(t) & (t < max_range_m)
        p = d[ok] * t[ok, None]
        return np.c_[p, np.zeros(len(p))].astype(np.float32)

    def planar(self, T_world_velo: np.ndarray, plane_z_velo_m: float, angles_rad: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal ranges and hit ids of a planar scanner at ``plane_z_velo_m`` (inf / -1 = no return)."""
        d = np.stack([np.cos(angles_rad), np.sin(angles_rad), np.zeros_like(angles_rad)], -1)
        R = T_world_velo[:3, :3]
        o = T_world_velo[:3, 3] + R @ np.array([0.0, 0.0, plane_z_velo_m])
        t, ids = self.cast(o, d @ R.T)
        return t, ids

    def camera(self, T_world_cam: np.ndarray, calib: Calibration) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) z-depth (0 = none) and surface ids (-1 = sky), pixel (u, v) centred at integers."""
        W, H = calib.width, calib.height
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        d_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(calib.K).T   # z = 1
        R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
        t, ids = self.cast(o, (d_cam.reshape(-1, 3) @ R.T))
        depth = np.where(np.isfinite(t), t, 0.0).reshape(H, W).astype(np.float32)   # t = z since d_z = 1
        return depth, ids.reshape(H, W)


def street(seed: int = 0, n_boxes: int = 250, length_m: float = 200.0) -> World:
    """A street along +x: two building rows, parked 'cars' and posts at random."""
    rng = np.random.default_rng(seed)
    boxes = [((length_m + 100, 0.5, 8.0), (length_m / 2 - 20, -10.0, 0.0), 0.0),
             ((length_m + 100, 0.5, 8.0), (length_m / 2 - 20, 10.0, 0.0), 0.0)]
    for _ in range(n_boxes):
        size = (rng.uniform(0.4, 4.0), rng.uniform(0.4, 2.5), rng.uniform(1.0, 4.0))
        centre = (rng.uniform(-20, length_m), rng.choice([-1, 1]) * rng.uniform(3.5, 8.5), 0.0)
        boxes.append((size, centre, rng.uniform(0, np.pi)))
    return World(boxes)


def velo_pose(x: float, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """LiDAR pose in the world of :func:`street` (sensor 1.73 m above the ground)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return make_T(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array([x, y, LIDAR_HEIGHT_M]))


class MemorySequence(Sequence):
    """An in-memory sequence of LiDAR scans (no images on disk): odometry and local-map tests."""

    layout = "kitti_odometry"

    def __init__(self, scans: list[np.ndarray], poses_world_velo: np.ndarray | None, name: str = "mem"):
        self.name = name
        self.root = Path("/nonexistent/memory")
        self.calib = kitti_calib()
        self._scans = scans
        self._poses = None if poses_world_velo is None else invert_T(poses_world_velo[0])[None] @ poses_world_velo

    def __len__(self) -> int:
        return len(self._scans)

    def load_points(self, index: int) -> np.ndarray:
        return self._scans[index]

    def load_frame(self, index: int) -> Frame:
        return Frame(sequence=self.name, index=index, name=f"{index:06d}",
                     image=np.zeros((self.calib.height, self.calib.width, 3), np.uint8),
                     points_velo=self._scans[index], calib=self.calib, timestamp_s=0.1 * index,
                     T_world_velo=None if self._poses is None else self._poses[index])

    @property
    def poses_world_velo(self):
        return None if self._poses is None else self._poses.copy()

    @property
    def is_synthetic(self) -> bool:
        return True
