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
rendered by two processes (:mod:`fusionmapping.data.synth_frames`): frame ``i`` depends only on
the renderer and ``(seed, i)``, so the bytes do not depend on which process rendered it
(``generate(..., workers=1)`` writes the same files).
A sequence is written into a hidden temporary folder and renamed into place at the end, so an
interrupted run never leaves a sequence that looks complete.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import shutil
import sys
import tempfile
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
from .synth_frames import FRAME_FOLDERS, FrameJob, FramePool, render_frames
from .synth_render import Renderer

log = logging.getLogger(__name__)

GENERATOR_VERSION = 3
"""Bumped whenever the bytes written for a given config change (cache key of default_sequence)."""
SCENE_REVISIONS: dict[str, int] = {"urban": 0, "indoor": 1}
"""Bumped when only one scene's bytes change (indoor 1: corridor fixtures, beams, bulkheads), so
the other scene's sequences and caches stay valid; see :func:`generator_version`."""


def generator_version(scene: str) -> int | str:
    """What synth.json's ``generator_version`` holds for ``scene``: ``GENERATOR_VERSION``, with
    the scene's revision appended when it has one (``3`` for urban, ``"3.1"`` for indoor at
    revision 1). Also the version in default_sequence's cache folder name."""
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
    boundaries, plane intersection in between (fewer rays; depth stays exact on planes, only
    features narrower than 2 px can be missed)."""
    png_compression: int = 1
    """zlib level of surface_2, 0-9 (1: fast; higher levels trade write time for size)."""
    image_png_compression: int = 0
    """zlib level of image_2, 0-9. 0 (stored): the sensor noise leaves little to compress, and
    compressed files are slower to write and to read."""
    depth_png_compression: int = 0
    """zlib level of depth_2, 0-9. 0 (stored): fastest to write and read; higher levels give
    smaller files and slower frames."""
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
# Writing
# --------------------------------------------------------------------------------------------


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


# Worker processes pay for their start (Python, numpy, OpenCV and Open3D imports) and are used
# only for sequences with at least this much work: frames x (pixels + LiDAR rays).
_PARALLEL_MIN_WORK = 8 * (KITTI_WIDTH * KITTI_HEIGHT + 64 * 2083)


def generate_with_stats(config: SynthConfig, out_root: str | Path, *, workers: int = 2) -> tuple[Path, GenerateStats]:
    """:func:`generate`, also returning where the time went.

    Frames are rendered by up to ``workers`` processes (this one and ``workers - 1`` worker
    processes, :class:`~fusionmapping.data.synth_frames.FramePool`; fewer when the sequence is
    small or there are fewer CPUs). The scene and renderer are built once, here; the workers
    start while it is being built. Frame ``i`` is rendered from the same renderer state with a
    generator seeded by ``(seed, i)``, so the bytes do not depend on which process rendered it,
    nor on ``workers``. A frame whose worker fails is rendered here.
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
    pool: FramePool | None = None
    try:
        for sub in FRAME_FOLDERS:
            (tmp / sub).mkdir()
        n_proc = _process_count(config, workers)
        if n_proc > 1:
            pool = FramePool.launch(n_proc - 1)  # they start and import while the scene is built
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

        job = FrameJob(renderer, poses_world_velo, int(config.seed), config.num_frames, str(tmp),
                       (config.image_png_compression, config.depth_png_compression, config.png_compression))
        t_setup = time.perf_counter()
        if pool is None:
            counts = [len(render_frames(job, range(config.num_frames), encode_threads=2))]
        else:
            job_file = tmp / _JOB_FILE
            mine, theirs = pool.render(job, job_file)
            job_file.unlink()
            counts = [len(mine)] + theirs
        t_frames = time.perf_counter()
        for sub in FRAME_FOLDERS:  # never publish a sequence with a frame missing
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
        _close(pool)
        shutil.rmtree(tmp, ignore_errors=True)
        raise DataError(getattr(e, "filename", None) or out_root, f"writing the sequence failed: {e.strerror or e}") from None
    except BaseException:
        _close(pool)  # before removing tmp: a worker must not write into it afterwards
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _close(pool)
    stats = GenerateStats(num_frames=config.num_frames, processes=len(counts), frames_per_process=tuple(counts),
                          setup_s=t_setup - t0, frames_s=t_frames - t_setup, total_s=time.perf_counter() - t0,
                          workers_ready_s=tuple(t - t_setup for t in pool.ready_at) if pool else ())
    log.info("wrote %s (%d frames) in %.2f s: setup %.2f s, frames %.2f s (%.1f frames/s; frames per process %s, "
             "workers ready at %s s)", target, config.num_frames, stats.total_s, stats.setup_s, stats.frames_s,
             stats.frames_per_s, counts, [round(t, 2) for t in stats.workers_ready_s])
    return out_root, stats


def _close(pool: FramePool | None) -> None:
    if pool is not None:
        pool.close()


_JOB_FILE = ".frame-job.pickle"
"""The frame job as the workers read it, inside the temporary sequence folder."""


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
