"""Writers for tiny KITTI-layout folders (odometry, raw, object, synthetic extras) used by the
reader tests. Calibration numbers are KITTI's own (odometry sequences 00 and 03, raw 2011_09_26).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

# KITTI odometry calib.txt of sequence 00 (also 01, 02): 1241x376 images.
SEQ00_CALIB = """\
P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
"""
SEQ00_SIZE = (1241, 376)

# KITTI odometry calib.txt of sequence 03 (recorded 2011_09_26, drive 0067): 1242x375 images.
SEQ03_CALIB = """\
P0: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 0.000000000000e+00 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 -3.875744000000e+02 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 4.485728000000e+01 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 2.163791000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 2.745884000000e-03
P3: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 -3.395242000000e+02 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 2.199936000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 2.729905000000e-03
Tr: 2.347736981471e-04 -9.999441545438e-01 -1.056347781105e-02 -2.796816941295e-03 1.044940741659e-02 1.056535364138e-02 -9.998895741176e-01 -7.510879138296e-02 9.999453885620e-01 1.243653783865e-04 1.045130299567e-02 -2.721327964059e-01
"""
SEQ03_SIZE = (1242, 375)

# KITTI raw 2011_09_26 (the day of ../shared/kitti-real/raw), the entries the reader needs.
RAW_CAM_TO_CAM = """\
calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_rect_00: 1.242000e+03 3.750000e+02
R_rect_00: 9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 7.402527e-03 4.351614e-03 9.999631e-01
P_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_02: 9.998817e-01 1.511453e-02 -2.841595e-03 -1.511724e-02 9.998853e-01 -9.338510e-04 2.827154e-03 9.766976e-04 9.999955e-01
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
"""
RAW_VELO_TO_CAM = """\
calib_time: 15-Mar-2012 11:37:16
R: 7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 7.523790e-03 1.480755e-02
T: -4.069766e-03 -7.631618e-02 -2.717806e-01
delta_f: 0.000000e+00 0.000000e+00
delta_c: 0.000000e+00 0.000000e+00
"""
RAW_IMU_TO_VELO = """\
calib_time: 25-May-2012 16:47:16
R: 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00
T: -8.086759e-01 3.195559e-01 -7.997231e-01
"""

# KITTI object calib files: 000000 (1224x370, another day) and 000001 (2011_09_26, 1242x375).
OBJECT_CALIB_A = """\
P0: 7.070493000000e+02 0.000000000000e+00 6.040814000000e+02 0.000000000000e+00 0.000000000000e+00 7.070493000000e+02 1.805066000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.070493000000e+02 0.000000000000e+00 6.040814000000e+02 -3.797842000000e+02 0.000000000000e+00 7.070493000000e+02 1.805066000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.070493000000e+02 0.000000000000e+00 6.040814000000e+02 4.575831000000e+01 0.000000000000e+00 7.070493000000e+02 1.805066000000e+02 -3.454157000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.981016000000e-03
P3: 7.070493000000e+02 0.000000000000e+00 6.040814000000e+02 -3.341081000000e+02 0.000000000000e+00 7.070493000000e+02 1.805066000000e+02 2.330660000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.201153000000e-03
R0_rect: 9.999128000000e-01 1.009263000000e-02 -8.511932000000e-03 -1.012729000000e-02 9.999406000000e-01 -4.037671000000e-03 8.470675000000e-03 4.123522000000e-03 9.999556000000e-01
Tr_velo_to_cam: 6.927964000000e-03 -9.999722000000e-01 -2.757829000000e-03 -2.457729000000e-02 -1.162982000000e-03 2.749836000000e-03 -9.999955000000e-01 -6.127237000000e-02 9.999753000000e-01 6.931141000000e-03 -1.143899000000e-03 -3.321029000000e-01
Tr_imu_to_velo: 9.999976000000e-01 7.553071000000e-04 -2.035826000000e-03 -8.086759000000e-01 -7.854027000000e-04 9.998898000000e-01 -1.482298000000e-02 3.195559000000e-01 2.024406000000e-03 1.482454000000e-02 9.998881000000e-01 -7.997231000000e-01
"""
OBJECT_CALIB_B = """\
P0: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 0.000000000000e+00 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 -3.875744000000e+02 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 4.485728000000e+01 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 2.163791000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 2.745884000000e-03
P3: 7.215377000000e+02 0.000000000000e+00 6.095593000000e+02 -3.395242000000e+02 0.000000000000e+00 7.215377000000e+02 1.728540000000e+02 2.199936000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 2.729905000000e-03
R0_rect: 9.999239000000e-01 9.837760000000e-03 -7.445048000000e-03 -9.869795000000e-03 9.999421000000e-01 -4.278459000000e-03 7.402527000000e-03 4.351614000000e-03 9.999631000000e-01
Tr_velo_to_cam: 7.533745000000e-03 -9.999714000000e-01 -6.166020000000e-04 -4.069766000000e-03 1.480249000000e-02 7.280733000000e-04 -9.998902000000e-01 -7.631618000000e-02 9.998621000000e-01 7.523790000000e-03 1.480755000000e-02 -2.717806000000e-01
Tr_imu_to_velo: 9.999976000000e-01 7.553071000000e-04 -2.035826000000e-03 -8.086759000000e-01 -7.854027000000e-04 9.998898000000e-01 -1.482298000000e-02 3.195559000000e-01 2.024406000000e-03 1.482454000000e-02 9.998881000000e-01 -7.997231000000e-01
"""


def write_png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = rgb[..., ::-1] if rgb.ndim == 3 else rgb
    assert cv2.imwrite(str(path), np.ascontiguousarray(img))


def frame_image(i: int, size: tuple[int, int]) -> np.ndarray:
    """A small RGB image that differs per frame and per channel (so channel order is testable)."""
    w, h = size
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = 200  # red
    img[..., 1] = (np.arange(w)[None, :] * 3 + i) % 256
    img[..., 2] = 10 + i
    return img


def frame_points(i: int, n: int = 50) -> np.ndarray:
    rng = np.random.default_rng(i)
    pts = rng.uniform([-20, -20, -2, 0], [20, 20, 2, 1], size=(n, 4)).astype(np.float32)
    return pts


def write_odometry(
    root: Path,
    seq: str = "00",
    n: int = 3,
    *,
    size: tuple[int, int] = (64, 24),
    calib: str = SEQ00_CALIB,
    times: bool = True,
    poses_cam0: np.ndarray | None = None,
) -> Path:
    """``root/sequences/<seq>/`` with ``n`` frames; returns the sequence folder."""
    d = root / "sequences" / seq
    (d / "velodyne").mkdir(parents=True, exist_ok=True)
    (d / "calib.txt").write_text(calib)
    if times:
        (d / "times.txt").write_text("".join(f"{0.1036 * i:.6e}\n" for i in range(n)))
    for i in range(n):
        write_png(d / "image_2" / f"{i:06d}.png", frame_image(i, size))
        frame_points(i).tofile(d / "velodyne" / f"{i:06d}.bin")
    if poses_cam0 is not None:
        (root / "poses").mkdir(exist_ok=True)
        (root / "poses" / f"{seq}.txt").write_text(
            "".join(" ".join(f"{v:.12e}" for v in P[:3].reshape(-1)) + "\n" for P in poses_cam0)
        )
    return d


def write_raw(
    root: Path,
    date: str = "2011_09_26",
    drive: str = "2011_09_26_drive_0001_sync",
    n: int = 3,
    *,
    size: tuple[int, int] = (64, 24),
    timestamps: list[str] | None = None,
    oxts: np.ndarray | None = None,
) -> Path:
    """``root/<date>/<drive>/`` with ``n`` frames; returns the drive folder."""
    dd = root / date
    d = dd / drive
    (d / "velodyne_points" / "data").mkdir(parents=True, exist_ok=True)
    (dd / "calib_cam_to_cam.txt").write_text(RAW_CAM_TO_CAM)
    (dd / "calib_velo_to_cam.txt").write_text(RAW_VELO_TO_CAM)
    (dd / "calib_imu_to_velo.txt").write_text(RAW_IMU_TO_VELO)
    for i in range(n):
        write_png(d / "image_02" / "data" / f"{i:010d}.png", frame_image(i, size))
        frame_points(i).tofile(d / "velodyne_points" / "data" / f"{i:010d}.bin")
    if timestamps is not None:
        (d / "velodyne_points" / "timestamps.txt").write_text("\n".join(timestamps) + "\n")
    if oxts is not None:
        (d / "oxts" / "data").mkdir(parents=True)
        for i, packet in enumerate(oxts):
            vals = list(packet) + [0.0] * (30 - len(packet))
            (d / "oxts" / "data" / f"{i:010d}.txt").write_text(" ".join(f"{v:.12f}" for v in vals) + "\n")
    return d


def write_object(root: Path, *, sizes=((61, 18), (62, 19))) -> Path:
    """``root/training/`` with one frame per calibration (000000: day A, 000001: 2011_09_26)."""
    d = root / "training"
    (d / "velodyne").mkdir(parents=True)
    (d / "calib").mkdir()
    for i, (calib, size) in enumerate(zip((OBJECT_CALIB_A, OBJECT_CALIB_B), sizes)):
        write_png(d / "image_2" / f"{i:06d}.png", frame_image(i, size))
        frame_points(i).tofile(d / "velodyne" / f"{i:06d}.bin")
        (d / "calib" / f"{i:06d}.txt").write_text(calib)
    return d


def write_synth_extras(seq_dir: Path, n: int, size: tuple[int, int], *, plane_z: float = -0.53, bins: int = 8) -> dict:
    """depth_2/, surface_2/, laser_2d/ and synth.json in the documented format; returns the
    ground truth written, per frame: {"depth_m", "surface_id", "laser"}."""
    w, h = size
    truth = {}
    for i in range(n):
        depth = np.zeros((h, w), np.float32)
        depth[h // 2 :, :] = 5.0 + 0.25 * i + np.arange(w)[None, :] / 64.0  # exact in 1/256 steps
        surface = np.full((h, w), -1, np.int32)
        surface[h // 2 :, :] = 3
        surface[h // 2 :, : w // 4] = 7
        angles = (np.arange(bins, dtype=np.float32) + 0.5) * (2 * np.pi / bins) - np.pi
        ranges = np.full(bins, np.inf, np.float32)
        ranges[::2] = 4.0 + i + np.arange(0, bins, 2, dtype=np.float32)
        ids = np.where(np.isfinite(ranges), 3, -1).astype(np.float32)
        write_png(seq_dir / "depth_2" / f"{i:06d}.png", np.round(depth * 256).astype(np.uint16))
        write_png(seq_dir / "surface_2" / f"{i:06d}.png", (surface + 1).astype(np.uint16))
        (seq_dir / "laser_2d").mkdir(exist_ok=True)
        np.stack([angles, ranges, ids], axis=1).astype(np.float32).tofile(seq_dir / "laser_2d" / f"{i:06d}.bin")
        truth[i] = {"depth_m": depth, "surface_id": surface, "angles": angles, "ranges": ranges, "ids": ids}
    meta = {
        "scene": "urban", "seed": 0, "num_frames": n, "lidar_height_m": 1.73, "camera_height_m": 1.65,
        "laser_height_m": 1.2, "laser_plane_z_velo_m": plane_z, "laser_resolution_deg": 360.0 / bins,
        "laser_fov_deg": 360.0, "lidar": {"beams": 64}, "generator_version": "test",
    }
    (seq_dir / "synth.json").write_text(json.dumps(meta))
    return truth


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """(size, mtime_ns) of everything under ``root``: proves nothing was written there."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}
