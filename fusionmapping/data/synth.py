"""Synthetic sequences in KITTI odometry layout: the project's embedded default dataset.

``fusionmapping synth --scene urban|indoor --frames N --seed S --out DIR`` writes
``DIR/sequences/<id>/`` (image_2, velodyne, calib.txt, times.txt, as KITTI) and
``DIR/poses/<id>.txt`` (KITTI cam0 poses), plus ground truth real KITTI lacks:

- ``depth_2/%06d.png``: uint16, z-depth of image_2 in metres x 256, 0 = no surface;
- ``surface_2/%06d.png``: uint16, surface id + 1 per pixel, 0 = sky;
- ``laser_2d/%06d.bin``: float32 (B, 3) angle_rad, horizontal range_m (inf = no return),
  surface id (-1 = none) of a simulated single-beam planar scanner in the laser plane;
- ``synth.json``: how it was made (scene, seed, sensor heights and specs, laser plane).

Camera, LiDAR and planar laser are ray-cast against the same meshes with Open3D's
``RaycastingScene`` (:mod:`fusionmapping.data.synth_scene` builds them). The camera casts rays at
even pixels and at surface boundaries and intersects the other pixels with the plane their
neighbours all hit (``camera_sampling="adaptive"``, about a third of the rays, depth exact on
planes; ``"exact"`` casts every pixel). The ground is the plane
z = 0 and the platform is kept level (no roll, no pitch), so the laser plane is exactly
horizontal in the LiDAR frame at ``laser_height_m - lidar_height_m`` and "ground height from the
platform" is exact. Scans are instantaneous (no motion skew); the scene is static.

Same config, same bytes: every random draw comes from generators seeded by ``seed`` (and the
frame index for per-frame noise), and nothing time- or host-dependent is written. Frames are
rendered by two processes (the scene and renderer are built once and sent to the second): frame
``i`` depends only on the renderer and ``(seed, i)``, so the bytes do not depend on which
process rendered it (``generate(..., workers=1)`` writes the same files).
A sequence is written into a hidden temporary folder and renamed into place at the end, so an
interrupted run never leaves a sequence that looks complete.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import contextlib
import dataclasses
import json
import logging
import os
import pickle
import re
import shutil
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import ConfigError, DataError
from ..geometry import invert_T, make_T
from ..io import atomic_write_bytes, cache_dir
from . import synth_scene as ss
from .laser import KITTI_GROUND_Z_VELO_M

log = logging.getLogger(__name__)

GENERATOR_VERSION = 3
"""Bumped whenever the bytes written for a given config change (cache key of default_sequence).
3 (2 was a development state): image_2 and depth_2 PNGs stored uncompressed (written 9x and
6x faster; depth_2 at level 1 uses the UP filter), OpenCV's exp for contact darkening and haze, boundary camera rays
starting at 0.9 x their samples' nearest depth. LiDAR and laser bytes as in 1; about 2 pixels
in 10^5 of image_2, depth_2 and surface_2 differ from 1 (urban, seed 0)."""
SCENE_REVISIONS: dict[str, int] = {"urban": 0, "indoor": 1}
"""Bumped when only one scene's bytes change (indoor 1: corridor fixtures, beams, bulkheads), so
the other scene's sequences and caches stay valid; see :func:`generator_version`."""


def generator_version(scene: str) -> int | str:
    """What synth.json's ``generator_version`` holds for ``scene``: ``GENERATOR_VERSION``, with
    the scene's revision appended when it has one (urban: ``2``, indoor: ``"2.1"`` while
    ``GENERATOR_VERSION`` is 2). Also the version in default_sequence's cache folder name."""
    rev = SCENE_REVISIONS.get(scene, 0)
    return GENERATOR_VERSION if rev == 0 else f"{GENERATOR_VERSION}.{rev}"

SceneName = Literal["urban", "indoor"]
SCENES: tuple[str, ...] = ("urban", "indoor")

# KITTI odometry sequence 00, camera 2 (rectified): intrinsics for a 1241 x 376 image.
KITTI_WIDTH, KITTI_HEIGHT = 1241, 376
KITTI_FX, KITTI_FY, KITTI_CX, KITTI_CY = 718.856, 718.856, 607.1928, 185.2157
# Rectified camera offsets from cam0 along its x axis (m): KITTI's stereo rig.
CAM_BASELINES_M = {"P0": 0.0, "P1": -0.54, "P2": 0.06, "P3": -0.47}
"""x translation t of ``P_i = K [I | t]``: cam2 sits 6 cm left of cam0, cam1 54 cm right."""
# KITTI odometry 00's velo->cam0 rotation (Tr), orthonormalised below: x fwd -> z, y left -> -x,
# z up -> -y, with the real rig's fraction-of-a-degree misalignment.
_KITTI_R_CAM0_VELO = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03],
])


@dataclass(frozen=True)
class LidarSpec:
    """A spinning multi-beam LiDAR."""

    model: str
    elevations_deg: tuple[float, ...]
    """Beam elevations, top beam first (degrees above the horizontal)."""
    columns: int
    """Azimuth steps per revolution."""
    max_range_m: float
    min_range_m: float

    @property
    def azimuth_resolution_deg(self) -> float:
        return 360.0 / self.columns


def _hdl64_elevations() -> tuple[float, ...]:
    # HDL-64E: an upper block of 32 lasers (+2 .. -8.33 deg, 1/3 deg apart) and a lower block of
    # 32 (-8.83 .. -24.8 deg, about 1/2 deg apart).
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.8, 32)
    return tuple(float(round(e, 4)) for e in np.r_[upper, lower])


HDL64 = LidarSpec("HDL-64E-like", _hdl64_elevations(), columns=2083, max_range_m=120.0, min_range_m=0.9)
VLP16 = LidarSpec("VLP-16-like", tuple(float(e) for e in np.linspace(15.0, -15.0, 16)), columns=1800,
                  max_range_m=100.0, min_range_m=0.4)


@dataclass(frozen=True)
class _Preset:
    lidar: LidarSpec
    lidar_height_m: float
    camera_height_m: float
    """Height of camera 0 above the ground (camera 2 is level with it up to the rig tilt)."""
    camera_forward_m: float
    """Camera 0 ahead of the LiDAR along its x axis."""
    speed_mps: float
    laser_max_range_m: float


PRESETS: dict[str, _Preset] = {
    # KITTI: cameras 1.65 m, Velodyne 1.73 m above the ground, cameras 0.27 m ahead of it.
    "urban": _Preset(HDL64, -KITTI_GROUND_Z_VELO_M, 1.65, 0.27, 10.0, 80.0),
    # A small wheeled robot: VLP-16 at 0.85 m, camera at 0.70 m, 1 m/s.
    "indoor": _Preset(VLP16, 0.85, 0.70, 0.15, 1.0, 30.0),
}


@dataclass(frozen=True)
class SynthConfig:
    """What to generate. Equal configs give byte-identical sequences."""

    scene: SceneName = "urban"
    """``urban``: a street (HDL-64E-like LiDAR, KITTI camera, 10 m/s); ``indoor``: corridors and
    rooms (VLP-16-like LiDAR, low camera, 1 m/s)."""
    num_frames: int = 60
    """Frames to write (10 Hz)."""
    seed: int = 0
    """Seed of everything random: the layout, the path, the textures and the sensor noise.
    The layout is sized to the drive, so (scene, seed, num_frames) together fix the world."""
    sequence_id: str = "00"
    """Folder name under ``sequences/`` (letters, digits, ``_`` and ``-``)."""
    image_width: int = KITTI_WIDTH
    """Image width (pixels); the KITTI intrinsics are scaled with it."""
    image_height: int = KITTI_HEIGHT
    """Image height (pixels); the KITTI intrinsics are scaled with it."""
    lidar_columns: int | None = None
    """Azimuth steps of the 3D LiDAR per revolution (None: 2083 urban, 1800 indoor)."""
    lidar_range_noise_m: float = 0.015
    """Standard deviation of the Gaussian LiDAR range noise (m)."""
    laser_height_m: float = 1.2
    """Height of the planar laser above the ground (m); the paper uses 1.2."""
    laser_resolution_deg: float = 0.25
    """Angular step of the planar laser (degrees); 360 / step bins."""
    laser_max_range_m: float | None = None
    """Planar laser range limit (None: 80 m urban, 30 m indoor). Its ranges are exact (no noise)."""
    image_noise_std: float = 1.5
    """Standard deviation of the additive sensor noise (8-bit levels)."""
    camera_sampling: Literal["adaptive", "exact"] = "adaptive"
    """``exact``: one camera ray per pixel. ``adaptive``: rays at even pixels and at surface
    boundaries, plane intersection in between (about 2x faster; depth stays exact on planes,
    only features narrower than 2 px can be missed)."""
    png_compression: int = 1
    """zlib level of surface_2, 0-9 (1: fast, files about 30% larger than 9)."""
    image_png_compression: int = 0
    """zlib level of image_2, 0-9. 0 (stored): the sensor noise leaves little to compress, and
    level 1 (Huffman only) halves the files (0.73 instead of 1.40 MB at 1241 x 376) at 9x the
    time to write (25 instead of 2.8 ms) and 5x the time to read (9.7 instead of 2.0 ms)."""
    depth_png_compression: int = 0
    """zlib level of depth_2, 0-9. 0 (stored): 0.93 MB at 1241 x 376, written in 1.3 ms and read
    in about 1 ms; level 1 makes it 0.15 MB but costs 8 ms more per frame (4% of the generator's
    time) and 3 ms more to read."""
    frame_rate_hz: float = 10.0
    """Camera and LiDAR rate."""

    def validate(self) -> None:
        """Raise :class:`ConfigError` for values that cannot work."""
        if self.scene not in SCENES:
            raise ConfigError(f"unknown scene {self.scene!r}; choose one of {', '.join(SCENES)}")
        if not isinstance(self.num_frames, (int, np.integer)) or self.num_frames < 1:
            raise ConfigError(f"--frames must be at least 1 (got {self.num_frames})")
        if self.num_frames > 100_000:
            raise ConfigError(f"--frames {self.num_frames} is more than 100000")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"--seed must be a non-negative integer (got {self.seed})")
        if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_\-]{0,63}", self.sequence_id or ""):
            raise ConfigError(f"sequence id {self.sequence_id!r} must be 1-64 letters, digits, '_' or '-'")
        if not (16 <= self.image_width <= 4096 and 16 <= self.image_height <= 4096):
            raise ConfigError(f"image size {self.image_width}x{self.image_height} outside 16..4096")
        if self.lidar_columns is not None and not 16 <= self.lidar_columns <= 8192:
            raise ConfigError(f"lidar_columns {self.lidar_columns} outside 16..8192")
        if not 0.0 <= self.lidar_range_noise_m <= 1.0:
            raise ConfigError(f"lidar_range_noise_m {self.lidar_range_noise_m} outside [0, 1]")
        if not 0.05 <= self.laser_height_m <= 3.0:
            raise ConfigError(f"laser_height_m {self.laser_height_m} outside [0.05, 3] m")
        bins = 360.0 / self.laser_resolution_deg if self.laser_resolution_deg > 0 else 0
        if not (0.01 <= self.laser_resolution_deg <= 10.0) or abs(bins - round(bins)) > 1e-6:
            raise ConfigError(f"laser_resolution_deg {self.laser_resolution_deg} must divide 360 (0.01..10)")
        if self.laser_max_range_m is not None and not 0.5 <= self.laser_max_range_m <= 500:
            raise ConfigError(f"laser_max_range_m {self.laser_max_range_m} outside [0.5, 500]")
        if not 0.0 <= self.image_noise_std <= 50:
            raise ConfigError(f"image_noise_std {self.image_noise_std} outside [0, 50]")
        if self.camera_sampling not in ("adaptive", "exact"):
            raise ConfigError(f"camera_sampling {self.camera_sampling!r} must be 'adaptive' or 'exact'")
        if not 0 <= self.png_compression <= 9:
            raise ConfigError(f"png_compression {self.png_compression} outside 0..9")
        if not 0 <= self.image_png_compression <= 9:
            raise ConfigError(f"image_png_compression {self.image_png_compression} outside 0..9")
        if not 0 <= self.depth_png_compression <= 9:
            raise ConfigError(f"depth_png_compression {self.depth_png_compression} outside 0..9")
        if not 0.5 <= self.frame_rate_hz <= 100:
            raise ConfigError(f"frame_rate_hz {self.frame_rate_hz} outside [0.5, 100]")

    @property
    def preset(self) -> _Preset:
        return PRESETS[self.scene]

    @property
    def lidar(self) -> LidarSpec:
        spec = self.preset.lidar
        if self.lidar_columns is not None:
            spec = dataclasses.replace(spec, columns=int(self.lidar_columns))
        return spec


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SynthCalib:
    """The rig of a synthetic sequence (what calib.txt says, plus the mounting heights)."""

    K: np.ndarray
    """(3, 3) rectified intrinsics shared by cameras 0-3."""
    P: dict[str, np.ndarray]
    """``P0`` .. ``P3``: (3, 4) rectified projection matrices (KITTI)."""
    T_cam0_velo: np.ndarray
    """(4, 4) KITTI ``Tr``."""
    T_cam2_velo: np.ndarray
    T_base_velo: np.ndarray
    """(4, 4) LiDAR in the platform frame (x forward, z up, origin on the ground)."""
    width: int
    height: int


def make_calib(config: SynthConfig) -> SynthCalib:
    pre = config.preset
    sx, sy = config.image_width / KITTI_WIDTH, config.image_height / KITTI_HEIGHT
    K = np.array([[KITTI_FX * sx, 0.0, KITTI_CX * sx], [0.0, KITTI_FY * sy, KITTI_CY * sy], [0.0, 0.0, 1.0]])
    U, _, Vt = np.linalg.svd(_KITTI_R_CAM0_VELO)
    R = U @ Vt  # nearest rotation
    cam0_in_velo = np.array([pre.camera_forward_m, 0.0, pre.camera_height_m - pre.lidar_height_m])
    T_cam0_velo = make_T(R, -R @ cam0_in_velo)
    P = {k: K @ np.c_[np.eye(3), [b, 0.0, 0.0]] for k, b in CAM_BASELINES_M.items()}
    T_cam2_cam0 = make_T(np.eye(3), np.linalg.solve(K, P["P2"][:, 3]))
    return SynthCalib(K=K, P=P, T_cam0_velo=T_cam0_velo, T_cam2_velo=T_cam2_cam0 @ T_cam0_velo,
                      T_base_velo=make_T(np.eye(3), [0.0, 0.0, pre.lidar_height_m]),
                      width=config.image_width, height=config.image_height)


def _kitti_row(M: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(M, np.float64)[:3, :4].reshape(-1))


def calib_text(calib: SynthCalib) -> str:
    lines = [f"{k}: {_kitti_row(calib.P[k])}" for k in ("P0", "P1", "P2", "P3")]
    lines.append(f"Tr: {_kitti_row(calib.T_cam0_velo)}")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------


@dataclass
class RenderedFrame:
    """Everything one frame writes (images in OpenCV's BGR order)."""

    image_bgr: np.ndarray
    """(H, W, 3) uint8."""
    depth_m: np.ndarray
    """(H, W) float32 z-depth of camera 2, 0 where no surface."""
    surface_id: np.ndarray
    """(H, W) int32, -1 = sky."""
    points: np.ndarray
    """(N, 4) float32 x, y, z (Velodyne frame, m), reflectance."""
    laser: np.ndarray
    """(B, 3) float32 angle_rad, range_m (inf = none), surface id (-1 = none)."""


class Renderer:
    """Ray-casts the camera, the 3D LiDAR and the planar laser against one scene.

    Built once per sequence: the RaycastingScene (BVH), the per-triangle shading tables, the
    LiDAR beam directions and the texture atlas are reused for every frame. Shading works on
    flat float32 strips with 1-D gathers (``np.take``) and OpenCV for the image-sized steps:
    this is the hot loop of the generator. Pickles (for worker processes) without its
    RaycastingScene, which is rebuilt from the mesh on unpickling. ``render`` keeps no state
    between frames.
    """

    def __init__(self, scene: ss.Scene, calib: SynthCalib, config: SynthConfig, rng: np.random.Generator):
        self.config = config
        self.calib = calib
        mesh = scene.mesh
        # Kept to rebuild the RaycastingScene in a worker process (see __getstate__).
        self._vertices = np.ascontiguousarray(mesh.vertices, np.float32)
        self._triangles = np.ascontiguousarray(mesh.triangles, np.uint32)
        self.cast_threads = 0
        """``nthreads`` of Open3D's cast_rays (0: its default; 1 when frames render in several processes)."""
        self._build_raycasting_scene()
        self.lighting = scene.lighting
        self.ceiling_m = float(scene.info.get("ceiling_m", 1e9))
        T = ss.TEXTURE_SIZE
        self.T = T
        atlas = ss.build_atlas(rng)
        # Atlases in BGR (what cv2.imencode wants), 8 bit: remapping uint8 is cheaper. A fourth,
        # unused channel (BGRx): OpenCV's bilinear remap of 4-channel uint8 images is about 1.5x
        # faster than of 3-channel ones, with the same values in the first three.
        def bgrx(rgb: np.ndarray) -> np.ndarray:
            import cv2

            u8 = rgb * np.float32(255)
            u8 += np.float32(0.5)
            return cv2.cvtColor(np.clip(u8, 0, 255, out=u8).astype(np.uint8), cv2.COLOR_RGB2BGRA)

        self.tex_sharp = bgrx(atlas.sharp)
        self.tex_soft = bgrx(atlas.blurred)
        self.tex_macro = atlas.macro.astype(np.float32)

        # Per-triangle tables (1-D, gathered per pixel). The planar mapping is u = p.a_u + b_u with
        # a_u horizontal, and v = (y or z) + b_v (see synth_scene._planar_uv).
        uv = mesh.tri_uv
        if np.any(np.abs(uv[:, 2]) > 1e-6) or np.any(np.abs(uv[:, 4]) > 1e-6):
            raise AssertionError("synth_scene mapping changed: a_u must be horizontal, a_v = y or z")
        self.tri_ax = np.ascontiguousarray(uv[:, 0])
        self.tri_ay = np.ascontiguousarray(uv[:, 1])
        self.tri_bu = np.ascontiguousarray(uv[:, 3])
        self.tri_vy = np.ascontiguousarray(uv[:, 5])  # 1 for horizontal faces (v = y), else 0 (v = z)
        self.tri_bv = np.ascontiguousarray(uv[:, 7])
        mat = mesh.tri_material
        self.tri_invtile = atlas.inv_tile_m[mat].astype(np.float32)
        self.tri_row = (atlas.row0[mat] - 0.5).astype(np.float32)
        self.tri_surf = mesh.tri_surface.astype(np.int32)
        tint = np.asarray([s.tint for s in mesh.surfaces], np.float32)[:, ::-1]  # BGR
        self.tri_tint = [np.ascontiguousarray(tint[self.tri_surf, c]) for c in range(3)]
        Vd = mesh.vertices.astype(np.float64)
        Fi = mesh.triangles.astype(np.int64)
        n = np.cross(Vd[Fi[:, 1]] - Vd[Fi[:, 0]], Vd[Fi[:, 2]] - Vd[Fi[:, 0]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        self.tri_n64 = n
        self.tri_c = np.einsum("ij,ij->i", n, Vd[Fi[:, 0]])  # plane n . p = c
        self.tri_nx, self.tri_ny, self.tri_nz = (np.ascontiguousarray(n[:, k].astype(np.float32)) for k in range(3))
        vert = (1.0 - np.abs(n[:, 2])).astype(np.float32)
        self.tri_ao = 0.32 * vert
        self.tri_ao_ceil = 0.18 * vert
        # Plane ids: triangles of one surface and material on one oriented plane share an id
        # (adaptive camera sampling interpolates only within one plane).
        key = np.c_[self.tri_surf, mat, np.round(n * 1e4), np.round(self.tri_c * 1e3)].astype(np.int64)
        order = np.lexsort(key.T[::-1])  # = np.unique(key, axis=0, return_inverse=True)[1], 8x faster
        first = np.r_[True, np.any(key[order[1:]] != key[order[:-1]], axis=1)]
        self.tri_plane = np.empty(len(key), np.int32)
        self.tri_plane[order] = np.cumsum(first) - 1
        surf_refl = rng.uniform(0.85, 1.15, len(mesh.surfaces)).astype(np.float32)
        mat_refl = np.asarray([m.reflectivity for m in ss.MATERIALS], np.float32)
        self.tri_refl = (mat_refl[mat] * surf_refl[self.tri_surf]).astype(np.float32)

        # Camera 2 rays: K^-1 [u, v, 1] through pixel centres at integer (u, v), as in
        # fusionmapping.geometry (Open3D's create_rays_pinhole would go through u + 0.5).
        # Their camera z is 1, so the ray parameter of a hit is its z-depth.
        W, H = calib.width, calib.height
        K = calib.K
        self.T_velo_cam2 = invert_T(calib.T_cam2_velo)
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        dcam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        self.cam_dirs = dcam.astype(np.float32).reshape(-1, 1, 3)
        self.cam_dirs_lr = np.ascontiguousarray(dcam.reshape(H, W, 3)[0::2, 0::2].astype(np.float32)).reshape(-1, 1, 3)
        self.inv_dnorm = (1.0 / np.linalg.norm(dcam, axis=1)).astype(np.float32)
        self.foot_scale = np.float32(T / K[0, 0])  # texels per metre-of-tile per metre of depth

        # Sky: the platform is level, so each pixel's elevation never changes.
        R_base_cam = (calib.T_base_velo @ self.T_velo_cam2)[:3, :3]
        db = np.einsum("ij,kj->ik", dcam, R_base_cam)  # dcam @ R_base_cam.T, without BLAS's overhead
        elev = np.arctan2(db[:, 2], np.hypot(db[:, 0], db[:, 1]))
        w = (np.clip(elev / np.deg2rad(35.0), 0.0, 1.0) ** 0.7)[:, None]
        horizon = np.array([0.90, 0.88, 0.86])  # BGR
        zenith = np.array([0.84, 0.56, 0.38])
        if self.lighting == "indoor":
            horizon = zenith = np.array([0.09, 0.08, 0.08])
        sky = horizon * (1 - w) + zenith * w
        sky *= 1 - 0.3 * np.clip(-elev / np.deg2rad(10.0), 0, 1)[:, None]
        sky255 = (sky * 255.0 + 0.5).astype(np.float32)  # +0.5: round when truncating to uint8
        self.sky255 = [np.ascontiguousarray(sky255[:, c]) for c in range(3)]
        self.horizon255 = (horizon * 255.0).astype(np.float32)
        self.haze_m = 450.0 if self.lighting == "sun" else 0.0

        # Lights (world frame, fixed: shading does not change with the viewpoint).
        if self.lighting == "sun":
            lights = [((0.45, -0.35, 0.82), 0.62)]
            self.ambient = np.float32(0.42)
        else:
            lights = [((0.3, 0.2, 0.93), 0.35), ((-0.55, 0.7, 0.45), 0.25)]
            self.ambient = np.float32(0.48)
        self.lights = [((np.asarray(d) / np.linalg.norm(d)).astype(np.float32), np.float32(k)) for d, k in lights]

        # 3D LiDAR: unit beam directions in the Velodyne frame, beam-major (top beam first),
        # azimuth from +x counter-clockwise.
        spec = config.lidar
        el = np.deg2rad(np.asarray(spec.elevations_deg))
        az = np.deg2rad(np.arange(spec.columns) * spec.azimuth_resolution_deg)
        E, A = np.meshgrid(el, az, indexing="ij")
        self.lidar_dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1)
        self.lidar_dirs = self.lidar_dirs.reshape(-1, 3).astype(np.float32)
        self.lidar_dirs_cols = [np.ascontiguousarray(self.lidar_dirs[:, k]) for k in range(3)]
        self.lidar_spec = spec

        # Planar laser: bin centres in [-pi, pi), CCW from +x, in the plane z_velo = plane_z.
        res = np.deg2rad(config.laser_resolution_deg)
        nb = int(round(360.0 / config.laser_resolution_deg))
        self.laser_angles = (-np.pi + (np.arange(nb) + 0.5) * res).astype(np.float32)
        self.laser_dirs = np.stack([np.cos(self.laser_angles), np.sin(self.laser_angles), np.zeros(nb, np.float32)],
                                   -1).astype(np.float32)
        self.laser_plane_z_velo = config.laser_height_m - config.preset.lidar_height_m
        self.laser_max = config.laser_max_range_m or config.preset.laser_max_range_m

        self.last_cast_fraction = 1.0
        """Camera rays cast for the last frame, as a fraction of its pixels (diagnostics)."""

        # Sensor noise: one seeded field; each frame reads a randomly shifted window of it.
        self.noise_pad = 64
        self.noise = None
        if config.image_noise_std > 0:
            self.noise = (rng.standard_normal((H + self.noise_pad, W + self.noise_pad, 3)) *
                          config.image_noise_std).astype(np.float32)

    # ---- pickling (frames rendered in a worker process) -----------------------------------

    def _build_raycasting_scene(self) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.rs = o3d.t.geometry.RaycastingScene()
        self.rs.add_triangles(o3d.core.Tensor(self._vertices), o3d.core.Tensor(self._triangles))

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        del state["rs"], state["_o3d"]  # an Embree scene does not pickle: rebuilt from the mesh
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._build_raycasting_scene()

    # ---- one ray cast ----------------------------------------------------------------------

    def _cast(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_hit, primitive id (0 where missed), hit mask) for (N, 6) float32 rays."""
        ans = self.rs.cast_rays(self._o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays)),
                                nthreads=self.cast_threads)
        t = ans["t_hit"].numpy().reshape(-1)
        hit = np.isfinite(t)
        prim = ans["primitive_ids"].numpy().reshape(-1).astype(np.int64)
        prim[~hit] = 0
        return t, prim, hit

    # ---- sensors ---------------------------------------------------------------------------

    def render(self, T_world_velo: np.ndarray, frame_rng: np.random.Generator) -> RenderedFrame:
        img, depth, surf = self._camera(T_world_velo @ self.T_velo_cam2, frame_rng)
        pts = self._lidar(T_world_velo, frame_rng)
        laser = self._laser(T_world_velo)
        return RenderedFrame(img, depth, surf, pts, laser)

    def _camera_hits(self, M: np.ndarray, dirs_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Primitive id and hit mask of every pixel (H*W,).

        ``exact``: one ray per pixel. ``adaptive``: rays at even (u, v) first; a pixel between
        samples that all hit the same plane of the same surface (or all miss) takes that plane,
        the rest (surface boundaries) get their own ray. Depth is then the exact intersection
        with the plane, so only features narrower than 2 px can be missed. A boundary pixel's
        ray starts at 0.9 x the nearest depth its samples hit (rays are 20% cheaper when they do
        not cross the space in front): a surface nearer than that at the pixel but at none of
        its samples is such a sub-2-px feature.
        """
        import cv2

        H, W = self.calib.height, self.calib.width

        def rays_for(idx: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
            r = np.empty((len(idx), 6), np.float32)
            r[:, 3:] = dirs_world[idx]
            r[:, :3] = M[:3, 3]
            if start is not None:  # origin moved along the ray (dirs have camera z = 1: t is depth)
                r[:, :3] += r[:, 3:] * start[:, None]
            return r

        if self.config.camera_sampling == "exact":
            _, prim, hit = self._cast(rays_for(np.arange(H * W)))
            self.last_cast_fraction = 1.0
            return prim, hit
        Hl, Wl = (H + 1) // 2, (W + 1) // 2
        t_lr, prim_lr, hit_lr = self._cast(cv2.transform(self.cam_dirs_lr, M).reshape(-1, 6))
        pid = np.take(self.tri_plane, prim_lr, mode="wrap")
        pid[~hit_lr] = -1
        pid = pid.reshape(Hl, Wl)
        eq_h = pid[:, :-1] == pid[:, 1:]
        eq_v = pid[:-1, :] == pid[1:, :]
        kc, kr = min(W // 2, Wl - 1), min(H // 2, Hl - 1)
        eq4 = eq_h[:-1, :] & eq_h[1:, :] & eq_v[:, :-1]
        # Pixels between samples that agree take the sample above-left of them (each sample's
        # 2 x 2 block); the others (and those past the last sample) need a ray.
        need = np.ones((H, W), bool)
        need[0::2, 0::2] = False
        need[0::2, 1::2][:, :kc] = ~eq_h[:, :kc]
        need[1::2, 0::2][:kr, :] = ~eq_v[:kr, :]
        need[1::2, 1::2][:kr, :kc] = ~eq4[:kr, :kc]
        need = np.flatnonzero(need)

        def blocks(a: np.ndarray) -> np.ndarray:
            a = a.reshape(Hl, 1, Wl, 1)
            return np.broadcast_to(a, (Hl, 2, Wl, 2)).reshape(2 * Hl, 2 * Wl)[:H, :W].reshape(-1)

        prim = blocks(prim_lr)
        hit = blocks(hit_lr)
        if len(need):
            # Nearest depth among each boundary pixel's samples (inf: none hit).
            tl = t_lr.reshape(Hl, Wl)
            near = np.full((H, W), np.inf, np.float32)
            near[0::2, 1::2][:, :kc] = np.minimum(tl[:, :kc], tl[:, 1:kc + 1])
            near[1::2, 0::2][:kr, :] = np.minimum(tl[:kr, :], tl[1:kr + 1, :])
            near[1::2, 1::2][:kr, :kc] = np.minimum(np.minimum(tl[:kr, :kc], tl[:kr, 1:kc + 1]),
                                                    np.minimum(tl[1:kr + 1, :kc], tl[1:kr + 1, 1:kc + 1]))
            start = near.reshape(-1)[need] * np.float32(0.9)
            start[~np.isfinite(start)] = 0.0
            _, prim_n, hit_n = self._cast(rays_for(need, start))
            prim[need] = prim_n
            hit[need] = hit_n
        self.last_cast_fraction = (Hl * Wl + len(need)) / (H * W)
        return prim, hit

    def _camera(self, T_world_cam: np.ndarray, rng: np.random.Generator):
        """Camera 2: (BGR uint8 image, z-depth (m, 0 = none), surface id (-1 = sky)).

        Per pixel: exact depth from the hit triangle's plane, world-anchored texture lookups
        (a sharp and a blurred tile blended by the pixel's footprint, times a large-scale
        brightness field), flat Lambertian shading, contact darkening, haze, sky and sensor noise.
        The per-pixel work runs over strips of ``_SHADE_STRIP_PX`` pixels so its temporaries
        stay in the CPU cache; every step is elementwise, so the result does not depend on the
        strip size.
        """
        import cv2

        H, W = self.calib.height, self.calib.width
        N = H * W
        T = self.T
        f32 = np.float32
        M = _ray_matrix(T_world_cam)
        dirs = cv2.transform(self.cam_dirs, M[3:, :3]).reshape(-1, 3)  # K^-1 [u, v, 1] in world
        prim, hit = self._camera_hits(M, dirs)
        DX, DY, DZ = (c.reshape(-1) for c in cv2.split(dirs.reshape(-1, 1, 3)))
        # Exact z-depth: intersection with the hit triangle's plane (n.p = c), per triangle
        # c - n.o computed in float64 (world coordinates are hundreds of metres).
        o = T_world_cam[:3, 3]
        h_tri = (self.tri_c - self.tri_n64 @ o).astype(f32)
        # Lambertian shading from fixed world lights. Normals are flat per triangle, so the
        # shade (and the tint) is a per-triangle constant: the side of each triangle's plane the
        # camera is on is the sign of c - n.o.
        facing = np.where(h_tri > 0, f32(-1.0), f32(1.0))
        shade = np.full(len(h_tri), self.ambient, f32)
        for L, k in self.lights:
            shade += k * np.maximum(facing * (self.tri_nx * L[0] + self.tri_ny * L[1] + self.tri_nz * L[2]), f32(0.0))
        tint_shade = [self.tri_tint[c] * shade for c in range(3)]
        ox, oy, oz = (f32(c) for c in o)
        indoor = self.lighting == "indoor"
        inv_macro = f32(1.0 / ss.MACRO_TILE_M)
        depth_all = np.empty(N, f32)
        surf_all = np.empty(N, np.int32)
        img = np.empty((H, W, 3), np.uint8)
        noise = None
        if self.noise is not None:  # a randomly shifted window of the seeded noise field
            oy_, ox_ = rng.integers(0, self.noise_pad, 2)
            noise = self.noise[oy_:oy_ + H, ox_:ox_ + W]

        def take(table: np.ndarray, p: np.ndarray) -> np.ndarray:
            return np.take(table, p, mode="wrap")  # indices are valid: 'wrap' only skips the checks

        rows = max(1, _SHADE_STRIP_PX // W)  # whole image rows per strip (for the noise window)
        for r0 in range(0, H, rows):
            r1 = min(H, r0 + rows)
            s0, s1 = r0 * W, r1 * W
            n = s1 - s0
            shape2d = _strip_shape(n)
            p = prim[s0:s1]
            dx, dy, dz = DX[s0:s1], DY[s0:s1], DZ[s0:s1]
            dn = take(self.tri_nx, p) * dx
            dn += take(self.tri_ny, p) * dy
            dn += take(self.tri_nz, p) * dz
            miss = ~hit[s0:s1]
            dn[miss] = 1.0
            depth = depth_all[s0:s1]
            np.divide(take(h_tri, p), dn, out=depth)
            miss |= ~(depth > 0)
            depth[miss] = 0.0
            surf = surf_all[s0:s1]
            np.take(self.tri_surf, p, out=surf, mode="wrap")
            surf[miss] = -1

            # World position of each hit -> world-anchored texture coordinates.
            px = dx * depth
            px += ox
            py = dy * depth
            py += oy
            pz = dz * depth
            pz += oz
            u_m = px * take(self.tri_ax, p)
            u_m += py * take(self.tri_ay, p)
            u_m += take(self.tri_bu, p)
            v_m = py - pz
            v_m *= take(self.tri_vy, p)
            v_m += pz
            v_m += take(self.tri_bv, p)
            inv_tile = take(self.tri_invtile, p)
            mapx = _texel(u_m * inv_tile, T, f32(0.5))
            mapy = _texel(v_m * inv_tile, T, take(self.tri_row, p))

            # Two-level mip map: blend to the blurred tile where a pixel covers several texels.
            cosv = np.abs(dn)
            cosv *= self.inv_dnorm[s0:s1]
            np.maximum(cosv, f32(0.05), out=cosv)
            foot = depth * inv_tile
            foot *= self.foot_scale
            foot /= cosv
            foot -= f32(1.0)
            foot *= f32(0.4)
            wsoft = np.clip(foot, f32(0.0), f32(1.0), out=foot).reshape(shape2d)
            sharp = _remap_1d(self.tex_sharp, mapx, mapy)
            soft = _remap_1d(self.tex_soft, mapx, mapy)
            mx = _texel(u_m * inv_macro, T, f32(0.5))
            my = _texel(v_m * inv_macro, T, f32(0.5))
            macro = _remap_1d(self.tex_macro, mx, my).reshape(-1)

            # contact darkening of walls near the floor (and ceiling)
            e = np.maximum(pz, f32(0.0))
            e *= f32(-2.0)
            cv2.exp(e, dst=e)  # OpenCV's float32 exp: 4x numpy's here
            e *= take(self.tri_ao, p)
            ao = f32(1.0) - e
            if indoor:
                e = f32(self.ceiling_m) - pz
                np.maximum(e, f32(0.0), out=e)
                e *= f32(-2.0)
                cv2.exp(e, dst=e)
                e *= take(self.tri_ao_ceil, p)
                ao -= e
            s = macro * ao
            if self.haze_m > 0:
                fog = depth * f32(-1.0 / self.haze_m)
                cv2.exp(fog, dst=fog)
                s *= fog
                keep = f32(1.0) - fog
            else:
                keep = np.zeros(n, f32)
            s[miss] = 0.0
            miss_idx = np.flatnonzero(miss)

            tex = cv2.cvtColor(cv2.blendLinear(sharp.reshape(shape2d + (4,)), soft.reshape(shape2d + (4,)),
                                               f32(1.0) - wsoft, wsoft), cv2.COLOR_BGRA2BGR)

            scale, add = [], []
            for c in range(3):
                sc = take(tint_shade[c], p)
                sc *= s
                scale.append(sc.reshape(shape2d))
                a = keep * self.horizon255[c]
                a += f32(0.5)  # +0.5: round when truncating to uint8
                a[miss_idx] = self.sky255[c][s0:s1][miss_idx]
                add.append(a.reshape(shape2d))
            strip = cv2.multiply(tex, cv2.merge(scale), dtype=cv2.CV_32F)
            cv2.add(strip, cv2.merge(add), dst=strip)
            strip = strip.reshape(r1 - r0, W, 3)
            if noise is not None:
                cv2.add(strip, noise[r0:r1], dst=strip)
            img[r0:r1] = np.clip(strip, 0.0, 255.0, out=strip).astype(np.uint8)
        return img, depth_all.reshape(H, W), surf_all.reshape(H, W)

    def _lidar(self, T_world_velo: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        import cv2

        rays = cv2.transform(self.lidar_dirs.reshape(-1, 1, 3), _ray_matrix(T_world_velo)).reshape(-1, 6)
        t, prim, hit = self._cast(rays)
        spec = self.lidar_spec
        ok = hit & (t >= spec.min_range_m) & (t <= spec.max_range_m)
        idx = np.flatnonzero(ok)
        r = t[idx] + (rng.standard_normal(len(idx), dtype=np.float32) * np.float32(self.config.lidar_range_noise_m))
        out = np.empty((len(idx), 4), np.float32)
        for k in range(3):  # column by column: 1-D gathers instead of row gathers
            out[:, k] = np.take(self.lidar_dirs_cols[k], idx, mode="wrap") * r
        pr = prim[idx]
        cos_inc = np.take(self.tri_nx, pr, mode="wrap") * np.take(rays[:, 3], idx, mode="wrap")
        cos_inc += np.take(self.tri_ny, pr, mode="wrap") * np.take(rays[:, 4], idx, mode="wrap")
        cos_inc += np.take(self.tri_nz, pr, mode="wrap") * np.take(rays[:, 5], idx, mode="wrap")
        np.abs(cos_inc, out=cos_inc)
        refl = np.take(self.tri_refl, pr, mode="wrap") * (np.float32(0.35) + np.float32(0.65) * cos_inc)
        refl += rng.standard_normal(len(idx), dtype=np.float32) * np.float32(0.02)
        out[:, 3] = np.clip(refl, 0.0, 1.0)
        return out

    def _laser(self, T_world_velo: np.ndarray) -> np.ndarray:
        R = T_world_velo[:3, :3]
        o = T_world_velo[:3, 3] + R @ np.array([0.0, 0.0, self.laser_plane_z_velo])
        rays = np.empty((len(self.laser_dirs), 6), np.float32)
        rays[:, :3] = o
        rays[:, 3:] = self.laser_dirs @ R.T.astype(np.float32)
        t, prim, hit = self._cast(rays)
        ok = hit & (t <= self.laser_max)
        rng_m = np.where(ok, t, np.float32(np.inf)).astype(np.float32)
        sid = np.where(ok, np.take(self.tri_surf, prim), -1).astype(np.float32)
        return np.stack([self.laser_angles, rng_m, sid], 1).astype(np.float32)


def _texel(t: np.ndarray, size: int, offset) -> np.ndarray:
    """Atlas pixel coordinate of tile coordinate ``t`` (float32, wrapped to one tile of ``size``
    texels) plus ``offset`` (the tile's row in the atlas, or 0.5 for a texel centre)."""
    out = t - np.floor(t)
    out *= np.float32(size)
    out += offset
    return out


def _remap_1d(tex: np.ndarray, mapx: np.ndarray, mapy: np.ndarray) -> np.ndarray:
    """Bilinear lookups of ``tex`` at 1-D float32 maps: (n, channels). cv2.remap wants 2-D maps
    under 32767 per side; it works per pixel, so the shape given to it does not matter."""
    import cv2

    n = len(mapx)
    head = n - n % 1024
    parts = []
    for a, b, shape in ((0, head, (head // 1024, 1024)), (head, n, (1, n - head))):
        if b > a:
            parts.append(cv2.remap(tex, mapx[a:b].reshape(shape), mapy[a:b].reshape(shape), cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE).reshape(b - a, -1))
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


_SHADE_STRIP_PX = 64 * 1024
"""Pixels shaded at a time: the strip's float32 temporaries stay in the CPU cache."""


def _strip_shape(n: int) -> tuple[int, int]:
    """A 2-D shape of ``n`` pixels for OpenCV's elementwise steps (rows of 1024 when possible)."""
    return (n // 1024, 1024) if n % 1024 == 0 else (1, n)


def _ray_matrix(T_world_sensor: np.ndarray) -> np.ndarray:
    """(6, 4) float32 for cv2.transform: sensor-frame directions -> (world origin, world direction)."""
    M = np.zeros((6, 4), np.float32)
    M[:3, 3] = T_world_sensor[:3, 3]
    M[3:, :3] = T_world_sensor[:3, :3]
    return M


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _encode_png(img: np.ndarray, level: int, kind: str) -> np.ndarray:
    """PNG bytes. Filter and zlib strategy per kind, measured here for speed at level 1: noisy
    colour images: SUB + Huffman only; depth: UP (8 ms, 0.15 MB at 1241 x 376; SUB: 8.7 ms,
    0.17 MB); piecewise-constant surface ids: UP + RLE.
    Level 0 (stored) uses no filter (libpng's default tries all five on every row, 6x slower)."""
    import cv2

    flt, strat = {
        "image": (cv2.IMWRITE_PNG_FILTER_SUB, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY),
        "depth": (cv2.IMWRITE_PNG_FILTER_UP, cv2.IMWRITE_PNG_STRATEGY_DEFAULT),
        "surface": (cv2.IMWRITE_PNG_FILTER_UP, cv2.IMWRITE_PNG_STRATEGY_RLE),
    }[kind]
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(level)]
    if level > 0:
        params += [cv2.IMWRITE_PNG_FILTER, flt, cv2.IMWRITE_PNG_STRATEGY, strat]
    else:
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    ok, buf = cv2.imencode(".png", img, params)
    if not ok:  # pragma: no cover - cv2 only fails on unsupported dtypes
        raise DataError(None, "PNG encoding failed")
    return buf  # a uint8 array: written as it is, without a copy


def _write_frame(seq_dir: Path, i: int, fr: RenderedFrame, levels: tuple[int, int, int]) -> None:
    """Write frame ``i``; ``levels``: zlib levels of the image, depth and surface PNGs."""
    name = f"{i:06d}"
    d256 = fr.depth_m * np.float32(256.0)
    depth16 = np.round(d256)
    depth16[~(d256 < 65535.5)] = 0  # beyond the uint16 range: no depth
    depth16 = depth16.astype(np.uint16)
    surf16 = (fr.surface_id + 1).astype(np.uint16)
    for folder, ext, data in (
        ("image_2", "png", _encode_png(fr.image_bgr, levels[0], "image")),
        ("depth_2", "png", _encode_png(depth16, levels[1], "depth")),
        ("surface_2", "png", _encode_png(surf16, levels[2], "surface")),
        ("velodyne", "bin", np.ascontiguousarray(fr.points, "<f4")),
        ("laser_2d", "bin", np.ascontiguousarray(fr.laser, "<f4")),
    ):
        with open(seq_dir / folder / f"{name}.{ext}", "wb") as f:
            f.write(data)


def _poses_text(poses_cam0: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9e}" for v in P[:3, :4].reshape(-1)) + "\n" for P in poses_cam0)


def synth_meta(config: SynthConfig, calib: SynthCalib, scene) -> dict:
    pre = config.preset
    spec = config.lidar
    cam2_height = float((calib.T_base_velo @ invert_T(calib.T_cam2_velo))[2, 3])
    laser_max = config.laser_max_range_m or pre.laser_max_range_m
    return {
        "generator": "fusionmapping.data.synth",
        "generator_version": generator_version(config.scene),
        "scene": config.scene,
        "seed": int(config.seed),
        "num_frames": int(config.num_frames),
        "sequence_id": config.sequence_id,
        "frame_rate_hz": float(config.frame_rate_hz),
        "lidar_height_m": pre.lidar_height_m,
        "camera_height_m": round(cam2_height, 6),
        "camera0_height_m": pre.camera_height_m,
        "laser_height_m": float(config.laser_height_m),
        "laser_plane_z_velo_m": round(float(config.laser_height_m - pre.lidar_height_m), 6),
        "ground_z_velo_m": -pre.lidar_height_m,
        "laser_resolution_deg": float(config.laser_resolution_deg),
        "laser_fov_deg": 360.0,
        "laser_num_bins": int(round(360.0 / config.laser_resolution_deg)),
        "laser_max_range_m": float(laser_max),
        "laser_range_noise_m": 0.0,
        "platform": ("level: no roll or pitch on flat ground (z = 0), so the laser plane is exactly "
                     "horizontal in the Velodyne frame and the ground is exactly at ground_z_velo_m"),
        "lidar": {
            "model": spec.model,
            "beams": len(spec.elevations_deg),
            "elevations_deg": list(spec.elevations_deg),
            "columns": spec.columns,
            "azimuth_resolution_deg": spec.azimuth_resolution_deg,
            "max_range_m": spec.max_range_m,
            "min_range_m": spec.min_range_m,
            "range_noise_std_m": float(config.lidar_range_noise_m),
            "point_order": "beam-major (top beam first), azimuth from +x counter-clockwise; misses dropped",
            "motion": "instantaneous scan at the frame time (no motion skew)",
            "reflectance": "material reflectivity x surface factor x (0.35 + 0.65 cos incidence) + N(0, 0.02), in [0, 1]",
        },
        "camera": {
            "width": calib.width, "height": calib.height,
            "fx": float(calib.K[0, 0]), "fy": float(calib.K[1, 1]), "cx": float(calib.K[0, 2]), "cy": float(calib.K[1, 2]),
            "pixel_centres": "integer (u, v), as fusionmapping.geometry",
            "sampling": config.camera_sampling,
            "noise_std_levels": float(config.image_noise_std),
        },
        "depth_png_scale": 256.0,
        "depth_max_m": 65535.0 / 256.0,
        "laser_2d_format": ("float32 (B, 3): angle_rad (bin centre, CCW from +x, [-pi, pi)), "
                            "horizontal range_m (inf = no return), surface id (-1 = none)"),
        "surface_2_format": "uint16 PNG: surface id + 1, 0 = sky / no surface",
        "surface_kinds": [s.kind for s in scene.mesh.surfaces],
        "scene_info": scene.info,
        "static_scene": True,
    }


def _check_out_root(out_root: Path) -> Path:
    out_root = Path(os.path.expanduser(str(out_root))).absolute()
    if out_root.exists() and not out_root.is_dir():
        raise DataError(out_root, "--out exists and is not a folder")
    try:
        (out_root / "sequences").mkdir(parents=True, exist_ok=True)
        (out_root / "poses").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DataError(out_root, f"cannot create the output folder: {e.strerror or e}") from None
    if not os.access(out_root / "sequences", os.W_OK | os.X_OK) or not os.access(out_root / "poses", os.W_OK | os.X_OK):
        raise DataError(out_root, "the output folder is not writable")
    return out_root


@dataclass(frozen=True)
class GenerateStats:
    """Where the time of one :func:`generate_with_stats` run went."""

    num_frames: int
    processes: int
    """Processes that rendered frames (this one and its workers)."""
    frames_per_process: tuple[int, ...]
    """Frames each process rendered, this process first."""
    setup_s: float
    """Scene and renderer construction, and sending the renderer to the workers (before the
    first frame)."""
    frames_s: float
    """The frame loop: from the first frame started to the last one written."""
    total_s: float
    """The whole call, publishing included."""
    workers_ready_s: tuple[float, ...] = ()
    """When each worker process was ready to render, in seconds after the frame loop started
    (negative: before; inf: never)."""

    @property
    def frames_per_s(self) -> float:
        """Frames written per second of the frame loop."""
        return self.num_frames / max(self.frames_s, 1e-9)


def generate(config: SynthConfig, out_root: str | Path, *, workers: int = 2) -> Path:
    """Write one synthetic sequence under ``out_root`` (the data root) and return the data root.

    ``out_root/sequences/<id>/`` is replaced if it holds an earlier synthetic sequence (it has a
    synth.json); anything else already there is never overwritten (:class:`DataError`).
    ``workers``: processes rendering frames (this one included); the bytes written do not
    depend on it. See :func:`generate_with_stats`.
    """
    return generate_with_stats(config, out_root, workers=workers)[0]


# Worker processes pay for their start (Python, numpy, OpenCV and Open3D imports: about 1.5 s of
# CPU) and are used only for sequences with at least this much work: frames x (pixels + LiDAR rays).
_PARALLEL_MIN_WORK = 8 * (KITTI_WIDTH * KITTI_HEIGHT + 64 * 2083)
_WAIT_FOR_WORKERS = False
"""Tests: wait until the workers are ready before rendering, so that they get frames."""
_WORKER_BOOT = "from fusionmapping.data.synth import _worker_main; _worker_main()"


def generate_with_stats(config: SynthConfig, out_root: str | Path, *, workers: int = 2) -> tuple[Path, GenerateStats]:
    """:func:`generate`, also returning where the time went.

    Frames are rendered by up to ``workers`` processes (this one and ``workers - 1`` started
    with the running Python; fewer when the sequence is small or there are fewer CPUs). The
    scene and renderer are built once, here, and sent to the workers, which start while it is
    being built. Each process claims the next unclaimed frame (an exclusively created file)
    and writes it. Frame ``i`` is rendered from the same renderer state with a generator seeded
    by ``(seed, i)``, so the bytes do not depend on which process rendered it, nor on
    ``workers``. A worker that fails has its unfinished frames rendered here.
    """
    config.validate()
    out_root = _check_out_root(Path(out_root))
    target = out_root / "sequences" / config.sequence_id
    if target.exists() and not (target / "synth.json").is_file():
        raise DataError(target, "exists and is not a synthetic sequence (no synth.json); refusing to overwrite it")

    t0 = time.perf_counter()
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{config.sequence_id}.tmp-", dir=out_root / "sequences"))
    except OSError as e:
        raise DataError(out_root, f"cannot write into the output folder: {e.strerror or e}") from None
    pool: _WorkerPool | None = None
    try:
        for sub in _FRAME_FOLDERS:
            (tmp / sub).mkdir()
        n_proc = _process_count(config, workers)
        if n_proc > 1:
            pool = _WorkerPool.launch(n_proc - 1)  # they import while the scene is built
            if pool is not None:
                (tmp / _CLAIMS).mkdir()
        calib = make_calib(config)
        dt = 1.0 / config.frame_rate_hz
        scene_rng = np.random.default_rng([int(config.seed), 0x5C3E])
        build = ss.build_urban if config.scene == "urban" else ss.build_indoor
        scene = build(scene_rng, config.num_frames, dt, speed_mps=config.preset.speed_mps)
        renderer = Renderer(scene, calib, config, np.random.default_rng([int(config.seed), 0x7E7]))
        log.info("scene %s seed %d: %d triangles, %d surfaces, built in %.2f s", config.scene, config.seed,
                 scene.mesh.num_triangles, len(scene.mesh.surfaces), time.perf_counter() - t0)

        poses_world_velo = scene.poses_world_base @ calib.T_base_velo
        T_velo_cam0 = invert_T(calib.T_cam0_velo)
        poses_world_cam0 = poses_world_velo @ T_velo_cam0
        poses_cam0 = invert_T(poses_world_cam0[0]) @ poses_world_cam0

        job = _FrameJob(renderer, poses_world_velo, int(config.seed), config.num_frames, str(tmp),
                        (config.image_png_compression, config.depth_png_compression, config.png_compression),
                        str(tmp / _CLAIMS) if pool else None)
        if pool is not None:
            pool.start(job)  # pickles the renderer for the workers (part of the set-up)
        t_setup = time.perf_counter()
        counts = [0]
        if pool is None:
            counts[0] = len(_render_frames(job, encode_threads=2))
        else:
            if _WAIT_FOR_WORKERS:
                pool.wait_ready()
            with _single_threaded(renderer):
                mine = _render_frames(job, encode_threads=1)
                theirs = sorted(set(range(config.num_frames)) - set(mine))
                done = pool.finish(expect=len(theirs))
                missing = [i for i in theirs if i not in done]
                if missing:
                    log.warning("a frame worker failed; rendering its %d unfinished frames here", len(missing))
                    _render_frames(dataclasses.replace(job, claims_dir=None), encode_threads=1, only=missing)
            counts = [len(mine) + len(missing)] + pool.counts()
            shutil.rmtree(tmp / _CLAIMS)
        t_frames = time.perf_counter()
        for sub in _FRAME_FOLDERS:  # never publish a sequence with a frame missing
            if len(os.listdir(tmp / sub)) != config.num_frames:
                raise AssertionError(f"{sub}: {len(os.listdir(tmp / sub))} files for {config.num_frames} frames")

        (tmp / "calib.txt").write_text(calib_text(calib))
        (tmp / "times.txt").write_text("".join(f"{i * dt:.6e}\n" for i in range(config.num_frames)))
        (tmp / "poses.txt").write_text(_poses_text(poses_cam0))
        meta = synth_meta(config, calib, scene)
        (tmp / "synth.json").write_text(json.dumps(meta, indent=2, sort_keys=True, default=_json_default) + "\n")

        # Publish: move an old synthetic sequence out of the way, write the poses, rename last.
        trash = None
        if target.exists():
            trash = Path(tempfile.mkdtemp(prefix=f".{config.sequence_id}.old-", dir=out_root / "sequences"))
            os.rename(target, trash / "seq")
        atomic_write_bytes(out_root / "poses" / f"{config.sequence_id}.txt", (tmp / "poses.txt").read_bytes())
        (tmp / "poses.txt").unlink()
        os.rename(tmp, target)
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
    except OSError as e:
        _close_pool(pool)
        shutil.rmtree(tmp, ignore_errors=True)
        raise DataError(getattr(e, "filename", None) or out_root, f"writing the sequence failed: {e.strerror or e}") from None
    except BaseException:
        _close_pool(pool)  # before removing tmp: a worker must not write into it afterwards
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _close_pool(pool)
    stats = GenerateStats(num_frames=config.num_frames, processes=len(counts), frames_per_process=tuple(counts),
                          setup_s=t_setup - t0, frames_s=t_frames - t_setup, total_s=time.perf_counter() - t0,
                          workers_ready_s=tuple(t - t_setup for t in pool.ready_at) if pool else ())
    log.info("wrote %s (%d frames) in %.2f s: setup %.2f s, frames %.2f s (%.1f frames/s; frames per process %s, "
             "workers ready at %s s)", target, config.num_frames, stats.total_s, stats.setup_s, stats.frames_s,
             stats.frames_per_s, counts, [round(t, 2) for t in stats.workers_ready_s])
    return out_root, stats


_FRAME_FOLDERS = ("image_2", "velodyne", "depth_2", "surface_2", "laser_2d")
_CLAIMS = ".claims"


def _process_count(config: SynthConfig, workers: int) -> int:
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    n = max(1, min(int(workers), cpus, config.num_frames))
    spec = config.lidar
    work = config.num_frames * (config.image_width * config.image_height + len(spec.elevations_deg) * spec.columns)
    if n > 1 and (work < _PARALLEL_MIN_WORK or not sys.executable):
        n = 1
    return n


@dataclass(frozen=True)
class _FrameJob:
    """What a process needs to render and write frames (pickled to the workers)."""

    renderer: Renderer
    poses_world_velo: np.ndarray
    seed: int
    num_frames: int
    seq_dir: str
    png_levels: tuple[int, int, int]
    """zlib levels of the image, depth and surface PNGs."""
    claims_dir: str | None
    """Frames are claimed by creating ``<claims_dir>/<i>`` exclusively; None: render them all."""


def _claim(claims_dir: str | None, i: int) -> bool:
    if claims_dir is None:
        return True
    try:
        os.close(os.open(os.path.join(claims_dir, str(i)), os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
    except FileExistsError:
        return False
    return True


def _render_frames(job: _FrameJob, *, encode_threads: int, only: list[int] | None = None,
                   on_written=None, stop=None) -> list[int]:
    """Render and write the frames this process claims (or ``only`` these); return them.

    PNG encoding and file writes (OpenCV and file I/O release the GIL) overlap the rendering
    of the next frame in ``encode_threads`` threads. ``stop()`` true: claim no more frames.
    """
    seq_dir = Path(job.seq_dir)
    mine: list[int] = []
    with cf.ThreadPoolExecutor(max_workers=max(1, encode_threads)) as pool:
        pending: collections.deque = collections.deque()

        def retire_one() -> None:
            i, fut = pending.popleft()
            fut.result()
            if on_written is not None:
                on_written(i)

        for i in (range(job.num_frames) if only is None else only):
            if stop is not None and stop():
                break
            if only is None and not _claim(job.claims_dir, i):
                continue
            mine.append(i)
            frame_rng = np.random.default_rng([job.seed, 0xF4A3E, i])
            fr = job.renderer.render(job.poses_world_velo[i], frame_rng)
            pending.append((i, pool.submit(_write_frame, seq_dir, i, fr, job.png_levels)))
            while len(pending) > max(1, encode_threads):
                retire_one()
        while pending:
            retire_one()
    return mine


@contextlib.contextmanager
def _single_threaded(renderer: Renderer):
    """One thread each for OpenCV and Open3D while frames render in several processes."""
    import cv2

    cv2_threads, cast_threads = cv2.getNumThreads(), renderer.cast_threads
    cv2.setNumThreads(1)
    renderer.cast_threads = 1
    try:
        yield
    finally:
        cv2.setNumThreads(cv2_threads)
        renderer.cast_threads = cast_threads


class _WorkerPool:
    """Worker processes rendering frames of one sequence (``python -c _WORKER_BOOT``).

    Protocol: the job is pickled to a worker's stdin; it answers ``ready`` once it has it,
    ``done <i>`` for each frame written, and exits when no frame is left to claim (or when
    this process is gone). A worker imports only what rendering needs (no Open3D GUI).
    """

    def __init__(self, n: int):
        import subprocess

        root = str(Path(__file__).resolve().parents[2])  # the folder holding fusionmapping/
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.done: list[list[int]] = [[] for _ in range(n)]
        self.ready = [threading.Event() for _ in range(n)]
        self.ready_at = [float("inf")] * n
        """time.perf_counter() of each worker's ``ready``."""
        self.threads: list[threading.Thread] = []
        self.procs: list = []
        try:
            for _ in range(n):
                # Own session: Ctrl-C reaches this process only, which stops the workers itself
                # (and a worker whose parent died stops claiming frames).
                self.procs.append(subprocess.Popen([sys.executable, "-c", _WORKER_BOOT], stdin=subprocess.PIPE,
                                                   stdout=subprocess.PIPE, env=env, start_new_session=True))
        except BaseException:
            self.close()
            raise

    @classmethod
    def launch(cls, n: int) -> "_WorkerPool | None":
        """Start ``n`` workers; None (and a warning) where processes cannot be started."""
        try:
            return cls(n)
        except OSError as e:
            log.warning("cannot start frame worker processes (%s); rendering in this one", e)
            return None

    def start(self, job: _FrameJob) -> None:
        payload = pickle.dumps(job, protocol=pickle.HIGHEST_PROTOCOL)
        for k, proc in enumerate(self.procs):
            for target, args in ((self._send, (proc, payload)), (self._listen, (k, proc))):
                th = threading.Thread(target=target, args=args, daemon=True)
                th.start()
                self.threads.append(th)

    @staticmethod
    def _send(proc, payload: bytes) -> None:
        try:
            proc.stdin.write(payload)
            proc.stdin.close()
        except (OSError, ValueError):
            pass  # the worker died: its frames are rendered by the parent

    def _listen(self, k: int, proc) -> None:
        try:
            for line in proc.stdout:
                word, _, arg = line.decode("ascii", "replace").partition(" ")
                if word.strip() == "ready":
                    self.ready_at[k] = time.perf_counter()
                    self.ready[k].set()
                elif word == "done":
                    self.done[k].append(int(arg))
        except (OSError, ValueError):
            pass
        finally:
            self.ready[k].set()

    def wait_ready(self) -> None:
        for ev in self.ready:
            ev.wait()

    def finish(self, expect: int) -> set[int]:
        """Wait for the workers; return the frames they wrote. ``expect``: frames they claimed
        (0: every frame was claimed here, so they are stopped at once: they can write nothing)."""
        if expect == 0:
            self.close()
        for proc in self.procs:
            proc.wait()
        for th in self.threads:
            th.join()
        for k, proc in enumerate(self.procs):
            if proc.returncode != 0 and expect:
                log.warning("frame worker %d exited with code %s", k + 1, proc.returncode)
        return {i for d in self.done for i in d}

    def counts(self) -> list[int]:
        """Frames each worker wrote."""
        return [len(d) for d in self.done]

    def close(self) -> None:
        """Stop the workers that still run (idempotent)."""
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
        for proc in self.procs:
            proc.wait()
        for th in self.threads:  # their pipes are at end of file now
            th.join(timeout=10)
        for proc in self.procs:
            for f in (proc.stdin, proc.stdout):
                try:
                    f.close()
                except (OSError, ValueError):
                    pass


def _close_pool(pool: _WorkerPool | None) -> None:
    if pool is not None:
        pool.close()


def _import_open3d_for_ray_casting() -> None:
    """Import Open3D without its visualisation package. Open3D's ``__init__`` imports
    ``open3d.visualization`` and with it dash and plotly (0.8 s of its 1.5 s); a frame worker
    only ray-casts, so it gets an empty placeholder for that one module."""
    if "open3d" in sys.modules:
        return
    import types

    sys.modules.setdefault("open3d.visualization", types.ModuleType("open3d.visualization"))
    import open3d  # noqa: F401


def _worker_main() -> None:
    """Entry point of a frame worker process (see :class:`_WorkerPool`)."""
    parent = os.getppid()
    try:
        # Load the heavy modules while the parent is still building the scene.
        _import_open3d_for_ray_casting()
        import cv2

        job: _FrameJob = pickle.load(sys.stdin.buffer)
        cv2.setNumThreads(1)
        job.renderer.cast_threads = 1
        out = sys.stdout.buffer
        out.write(b"ready\n")
        out.flush()

        def written(i: int) -> None:
            out.write(f"done {i}\n".encode())
            out.flush()

        _render_frames(job, encode_threads=1, on_written=written, stop=lambda: os.getppid() != parent)
    except KeyboardInterrupt:  # the parent reports interruptions
        os._exit(130)
    except BrokenPipeError:  # the parent went away
        os._exit(1)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# --------------------------------------------------------------------------------------------
# The embedded default
# --------------------------------------------------------------------------------------------

DEFAULT_SCENE: SceneName = "urban"
DEFAULT_SEED = 0
DEFAULT_FRAMES = 60


def default_sequence(scene: SceneName = DEFAULT_SCENE, *, seed: int = DEFAULT_SEED,
                     num_frames: int = DEFAULT_FRAMES) -> tuple[Path, str]:
    """The embedded default sequence: ``(data_root, sequence_id)``.

    Generated once into ``cache_dir()/synth/<scene>_s<seed>_n<frames>_v<version>/`` and reused
    afterwards. Several processes may call this at once: each generates into its own hidden
    temporary folder and renames it into place; the loser of the rename discards its copy.
    """
    config = SynthConfig(scene=scene, num_frames=num_frames, seed=seed, sequence_id="00")
    config.validate()
    base = cache_dir() / "synth"
    base.mkdir(parents=True, exist_ok=True)
    name = f"{scene}_s{seed}_n{num_frames}_v{generator_version(scene)}"
    root = base / name
    if _is_complete(root, config):
        return root, config.sequence_id
    _clean_stale(base)
    if root.exists():  # a folder someone edited or emptied: set it aside and regenerate
        aside = Path(tempfile.mkdtemp(prefix=f".{name}.broken-", dir=base))
        try:
            os.rename(root, aside / name)
        except OSError:
            pass  # another process moved it first
        shutil.rmtree(aside, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=base))
    try:
        generate(config, tmp)
        try:
            os.rename(tmp, root)
        except OSError:
            if not _is_complete(root, config):
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # another process got there first
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root, config.sequence_id


def _is_complete(root: Path, config: SynthConfig) -> bool:
    seq = root / "sequences" / config.sequence_id
    try:
        meta = json.loads((seq / "synth.json").read_text())
    except (OSError, ValueError):
        return False
    return (meta.get("num_frames") == config.num_frames
            and meta.get("generator_version") == generator_version(config.scene)
            and (root / "poses" / f"{config.sequence_id}.txt").is_file())


def _clean_stale(base: Path, max_age_s: float = 6 * 3600) -> None:
    """Remove temporary folders of runs that died long ago."""
    now = time.time()
    for p in base.glob(".*.tmp-*"):
        try:
            if now - p.stat().st_mtime > max_age_s:
                shutil.rmtree(p, ignore_errors=True)
        except OSError:
            pass
    for p in base.glob(".*.broken-*"):
        shutil.rmtree(p, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


@dataclass
class SynthArgs:
    """Generate a synthetic sequence in KITTI odometry layout (with dense depth, surface ids,
    a native planar 2D laser scan and ground-truth poses)."""

    out: Path
    """Data root to write into (``<out>/sequences/<id>/``, ``<out>/poses/<id>.txt``)."""
    scene: SceneName = "urban"
    """``urban`` (street, HDL-64E-like, 10 m/s) or ``indoor`` (corridors, VLP-16-like, 1 m/s)."""
    frames: int = DEFAULT_FRAMES
    """Number of frames (10 Hz)."""
    seed: int = 0
    """Seed of the layout, the path, the textures and the noise (same seed, same bytes)."""
    sequence_id: str = "00"
    """Sequence folder name under ``sequences/``."""
    width: int = KITTI_WIDTH
    """Image width in pixels (intrinsics scale with it)."""
    height: int = KITTI_HEIGHT
    """Image height in pixels (intrinsics scale with it)."""
    lidar_columns: int | None = None
    """3D LiDAR azimuth steps per revolution (default: 2083 urban, 1800 indoor)."""
    camera_sampling: Literal["adaptive", "exact"] = "adaptive"
    """``adaptive``: rays at even pixels and surface boundaries, exact plane depth in between
    (features under 2 px may be missed); ``exact``: one ray per pixel (slower)."""
    workers: int = 2
    """Processes rendering frames, this one included (the output does not depend on it; small
    sequences use one)."""


def main(argv: list[str] | None = None, prog: str = "fusionmapping synth") -> int:
    import tyro

    args = tyro.cli(SynthArgs, args=argv, prog=prog)
    config = SynthConfig(scene=args.scene, num_frames=args.frames, seed=args.seed, sequence_id=args.sequence_id,
                         image_width=args.width, image_height=args.height, lidar_columns=args.lidar_columns,
                         camera_sampling=args.camera_sampling)
    if args.workers < 1:
        raise ConfigError(f"--workers must be at least 1 (got {args.workers})")
    from ..io import check_output_dir

    # upper estimate per frame: RGB + two 16-bit PNGs uncompressed, a 64-beam scan, the planar scan
    per_frame = args.width * args.height * (3 + 2 + 2) + (args.lidar_columns or 2083) * 64 * 16 + 64_000
    check_output_dir(args.out, need_bytes=args.frames * per_frame, what="synthetic sequence folder")
    if Path(sys.argv[0] if sys.argv else "").name in ("fusionmapping", "cli.py"):
        # The `fusionmapping synth` process itself (not a caller of main() in its own process,
        # such as a test): it only ray-casts, so Open3D loads without its GUI (0.8 s sooner).
        _import_open3d_for_ray_casting()
    root, st = generate_with_stats(config, args.out, workers=args.workers)
    seq = root / "sequences" / config.sequence_id
    print(f"wrote synthetic {config.scene} sequence {config.sequence_id}: {config.num_frames} frames "
          f"(seed {config.seed}) in {st.total_s:.1f} s")
    print(f"  speed:     {st.frames_per_s:.1f} frames/s written ({st.frames_s:.2f} s frame loop, "
          f"{st.processes} process{'es' if st.processes > 1 else ''}); "
          f"{st.num_frames / st.total_s:.1f} frames/s overall ({st.setup_s:.2f} s scene and renderer set-up)")
    print(f"  sequence:  {seq}")
    print(f"  poses:     {root / 'poses' / (config.sequence_id + '.txt')}")
    print(f"  open with: --data-root {root} --sequence {config.sequence_id}")
    return 0
