"""The synthetic scene generator (fusionmapping.data.synth): layout, determinism, and that its
ground truth is consistent across sensors (camera depth, LiDAR, planar laser, poses, images).

Sequences here are small (a few frames, half-size images, fewer LiDAR columns) to stay fast.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusionmapping.data import synth
from fusionmapping.data import synth_scene as ss
from fusionmapping.errors import ConfigError, DataError
from fusionmapping.geometry import backproject, invert_T, make_T, project, transform_points

FRAMES = 5
SMALL = dict(image_width=620, image_height=188, lidar_columns=1042)


def _gen(tmp: Path, workers: int = 2, **kw) -> Path:
    cfg = synth.SynthConfig(**{"num_frames": FRAMES, **SMALL, **kw})
    return synth.generate(cfg, tmp, workers=workers)


@pytest.fixture(scope="module")
def urban(tmp_path_factory) -> Path:
    return _gen(tmp_path_factory.mktemp("urban"), scene="urban", seed=3)


@pytest.fixture(scope="module")
def indoor(tmp_path_factory) -> Path:
    return _gen(tmp_path_factory.mktemp("indoor"), scene="indoor", seed=3)


# ---- helpers: read the files back without the project's reader -------------------------------


@dataclasses.dataclass
class Seq:
    root: Path
    seq: Path
    K: np.ndarray
    T_cam2_velo: np.ndarray
    poses_world_velo: np.ndarray
    meta: dict

    def depth(self, i):
        return cv2.imread(str(self.seq / "depth_2" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / 256.0

    def surface(self, i):
        return cv2.imread(str(self.seq / "surface_2" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.int64) - 1

    def image(self, i):
        return cv2.imread(str(self.seq / "image_2" / f"{i:06d}.png"), cv2.IMREAD_COLOR)

    def points(self, i):
        return np.fromfile(self.seq / "velodyne" / f"{i:06d}.bin", dtype="<f4").reshape(-1, 4)

    def laser(self, i):
        return np.fromfile(self.seq / "laser_2d" / f"{i:06d}.bin", dtype="<f4").reshape(-1, 3)


def _read(root: Path, sid: str = "00") -> Seq:
    seq = root / "sequences" / sid
    rows = {}
    for line in (seq / "calib.txt").read_text().splitlines():
        key, vals = line.split(":")
        rows[key] = np.array(vals.split(), float)
    P2 = rows["P2"].reshape(3, 4)
    K = P2[:, :3]
    Tr = np.vstack([rows["Tr"].reshape(3, 4), [0, 0, 0, 1]])
    T_cam2_velo = make_T(np.eye(3), np.linalg.solve(K, P2[:, 3])) @ Tr
    p = np.loadtxt(root / "poses" / f"{sid}.txt").reshape(-1, 3, 4)
    cam0 = np.concatenate([p, np.tile([[[0.0, 0, 0, 1]]], (len(p), 1, 1))], 1)
    poses = invert_T(Tr) @ cam0 @ Tr  # world = first LiDAR pose
    return Seq(root, seq, K, T_cam2_velo, poses, json.loads((seq / "synth.json").read_text()))


def _project(s: Seq, pts_velo: np.ndarray, shape):
    uv, z, ok = project(s.K, transform_points(s.T_cam2_velo, pts_velo.astype(np.float64)))
    H, W = shape
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    return uv, z, ok


def _hash_tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# ---- layout ----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["urban", "indoor"])
def test_layout_counts_and_metadata(name, request):
    root = request.getfixturevalue(name)
    seq = root / "sequences" / "00"
    for folder, ext, in (("image_2", "png"), ("velodyne", "bin"), ("depth_2", "png"),
                         ("surface_2", "png"), ("laser_2d", "bin")):
        names = sorted(p.name for p in (seq / folder).iterdir())
        assert names == [f"{i:06d}.{ext}" for i in range(FRAMES)], folder
    calib_keys = [line.split(":")[0] for line in (seq / "calib.txt").read_text().splitlines()]
    assert calib_keys == ["P0", "P1", "P2", "P3", "Tr"]
    assert all(len(line.split(":")[1].split()) == 12 for line in (seq / "calib.txt").read_text().splitlines())
    times = np.loadtxt(seq / "times.txt")
    np.testing.assert_allclose(times, np.arange(FRAMES) * 0.1, atol=1e-9)
    assert np.loadtxt(root / "poses" / "00.txt").shape == (FRAMES, 12)
    # nothing half-written left behind
    assert [p.name for p in (root / "sequences").iterdir()] == ["00"]
    assert [p.name for p in (root / "poses").iterdir()] == ["00.txt"]

    s = _read(root)
    m = s.meta
    pre = synth.PRESETS[name]
    assert (m["scene"], m["seed"], m["num_frames"], m["generator_version"]) == (name, 3, FRAMES, synth.generator_version(name))
    assert m["lidar_height_m"] == pre.lidar_height_m and m["laser_height_m"] == 1.2
    assert m["laser_plane_z_velo_m"] == pytest.approx(1.2 - pre.lidar_height_m)
    assert m["laser_fov_deg"] == 360.0 and m["laser_resolution_deg"] == 0.25
    assert m["lidar"]["beams"] == (64 if name == "urban" else 16)
    assert len(m["surface_kinds"]) == m["scene_info"]["num_surfaces"]
    # Camera 2 height above the ground from the calibration and the poses' level platform.
    T_velo_cam2 = invert_T(s.T_cam2_velo)
    assert pre.lidar_height_m + T_velo_cam2[2, 3] == pytest.approx(m["camera_height_m"], abs=1e-6)
    assert abs(m["camera_height_m"] - pre.camera_height_m) < 0.01
    # KITTI-like intrinsics, scaled to the image size
    img = s.image(0)
    assert img.shape == (SMALL["image_height"], SMALL["image_width"], 3)
    assert s.K[0, 0] == pytest.approx(718.856 * 620 / 1241)
    # Tr: x forward -> z, y left -> -x, z up -> -y (up to the rig's fraction of a degree)
    R = s.T_cam2_velo[:3, :3]
    np.testing.assert_allclose(R, [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=0.02)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_reader_loads_the_output(urban):
    from fusionmapping.data import open_sequence

    seq = open_sequence(urban, "00")
    assert len(seq) == FRAMES and seq.is_synthetic
    assert seq.synth_meta["scene"] == "urban"
    s = _read(urban)
    np.testing.assert_allclose(seq.poses_world_velo, s.poses_world_velo, atol=1e-6)
    f = seq[2]
    assert f.image.shape == (188, 620, 3)
    np.testing.assert_allclose(f.gt_depth_m, s.depth(2), atol=1e-6)
    assert np.array_equal(f.gt_surface_id, s.surface(2))
    assert f.gt_laser is not None and f.gt_laser.source == "native"
    assert f.gt_laser.plane_z_velo_m == pytest.approx(1.2 - 1.73)
    np.testing.assert_allclose(f.calib.T_cam2_velo, s.T_cam2_velo, atol=1e-9)
    np.testing.assert_array_equal(f.points_velo, s.points(2))


# ---- determinism -----------------------------------------------------------------------------


def test_same_seed_same_bytes_different_seed_different_bytes(urban, tmp_path):
    again = _gen(tmp_path / "again", scene="urban", seed=3)
    assert _hash_tree(again) == _hash_tree(urban)
    other = _gen(tmp_path / "other", scene="urban", seed=4, num_frames=2)
    a, b = _hash_tree(urban), _hash_tree(other)
    for key in ("sequences/00/image_2/000000.png", "sequences/00/velodyne/000001.bin",
                "sequences/00/depth_2/000000.png", "sequences/00/laser_2d/000000.bin"):
        assert a[key] != b[key], key


@pytest.fixture
def parallel(monkeypatch):
    """Worker processes even for tiny sequences."""
    monkeypatch.setattr(synth, "_PARALLEL_MIN_WORK", 0)


def test_bytes_do_not_depend_on_the_number_of_processes(urban, tmp_path, parallel, monkeypatch):
    real = synth.Renderer.render

    def slow(self, *a, **k):  # this process only: the worker surely gets frames on a busy machine
        time.sleep(0.4)
        return real(self, *a, **k)

    monkeypatch.setattr(synth.Renderer, "render", slow)
    cfg = synth.SynthConfig(**{"num_frames": FRAMES, **SMALL, "scene": "urban", "seed": 3})
    root, st = synth.generate_with_stats(cfg, tmp_path, workers=2)
    assert st.processes == 2 and sum(st.frames_per_process) == FRAMES
    assert min(st.frames_per_process) >= 1, st.frames_per_process  # both rendered frames
    assert _hash_tree(root) == _hash_tree(urban)  # urban: 5 small frames, one process
    assert not list((root / "sequences").glob(".*"))  # no job file or temporary folders left
    assert not (root / "sequences" / "00" / synth._JOB_FILE).exists()
    assert st.frames_s > 0 and st.total_s >= st.setup_s + st.frames_s
    assert st.frames_per_s == pytest.approx(FRAMES / st.frames_s)


def dying_render_task(job_path: str, i: int):
    """A worker task that takes its process down (a crash, an OOM kill) before writing anything."""
    os._exit(3)


def test_a_failing_worker_has_its_frames_rendered_by_the_parent(urban, tmp_path, parallel, monkeypatch, caplog):
    from fusionmapping.data import synth_frames

    monkeypatch.setattr(synth_frames, "render_task", dying_render_task)
    cfg = synth.SynthConfig(**{"num_frames": FRAMES, **SMALL, "scene": "urban", "seed": 3})
    with caplog.at_level("WARNING", logger="fusionmapping.data.synth"):
        root, st = synth.generate_with_stats(cfg, tmp_path, workers=2)
    assert st.frames_per_process == (FRAMES, 0)
    assert "a frame worker failed (BrokenProcessPool" in caplog.text and "unfinished frames here" in caplog.text
    assert _hash_tree(root) == _hash_tree(urban)


def test_without_worker_processes_one_process_renders_everything(urban, tmp_path, parallel, monkeypatch, caplog):
    import multiprocessing.context

    def no_processes(*a, **k):
        raise OSError("process limit reached")

    monkeypatch.setattr(multiprocessing.context.SpawnProcess, "start", no_processes)
    cfg = synth.SynthConfig(**{"num_frames": FRAMES, **SMALL, "scene": "urban", "seed": 3})
    with caplog.at_level("WARNING", logger="fusionmapping.data.synth"):
        root, st = synth.generate_with_stats(cfg, tmp_path, workers=2)
    assert st.frames_per_process == (FRAMES,) and "process limit reached" in caplog.text
    assert _hash_tree(root) == _hash_tree(urban)


def test_adaptive_camera_sampling_matches_one_ray_per_pixel(urban, tmp_path):
    exact = _read(_gen(tmp_path, scene="urban", seed=3, camera_sampling="exact"))
    fast = _read(urban)
    for i in (0, FRAMES - 1):
        de, da = exact.depth(i), fast.depth(i)
        differ = np.abs(de - da) > 0.01
        assert differ.mean() < 0.005, differ.mean()  # only sub-2-pixel features may be missed
        assert (exact.surface(i) != fast.surface(i)).mean() < 0.005
        assert np.abs(exact.image(i).astype(int) - fast.image(i)).mean() < 0.5
    assert exact.meta["camera"]["sampling"] == "exact" and fast.meta["camera"]["sampling"] == "adaptive"


# ---- cross-sensor consistency ------------------------------------------------------------------


def _inverse_depth_at(depth: np.ndarray, surf: np.ndarray, uv: np.ndarray):
    """Bilinear interpolation of 1/depth (exact on planes) where the 4 neighbours see one surface."""
    u0 = np.floor(uv[:, 0]).astype(int)
    v0 = np.floor(uv[:, 1]).astype(int)
    H, W = depth.shape
    u0 = np.clip(u0, 0, W - 2)
    v0 = np.clip(v0, 0, H - 2)
    fu, fv = uv[:, 0] - u0, uv[:, 1] - v0
    d = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]], 1)
    s = np.stack([surf[v0, u0], surf[v0, u0 + 1], surf[v0 + 1, u0], surf[v0 + 1, u0 + 1]], 1)
    same = (s == s[:, :1]).all(1) & (d > 0).all(1) & (s[:, 0] >= 0)
    w = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], 1)
    inv = (w / np.where(d > 0, d, 1.0)).sum(1)
    return np.where(same, 1.0 / inv, np.nan), s[:, 0]


@pytest.mark.parametrize("name", ["urban", "indoor"])
def test_depth_image_agrees_with_lidar(name, request):
    s = _read(request.getfixturevalue(name))
    noise = s.meta["lidar"]["range_noise_std_m"]
    for i in (0, FRAMES - 1):
        depth, surf = s.depth(i), s.surface(i)
        pts = s.points(i)
        uv, z, ok = _project(s, pts[:, :3], depth.shape)
        ok &= z > 1.0
        d_img, _ = _inverse_depth_at(depth, surf, uv[ok])
        good = np.isfinite(d_img)
        assert good.sum() > 1000
        err = np.abs(d_img[good] - z[ok][good])
        # LiDAR range noise is N(0, noise); depth PNGs quantise to 1/256 m.
        assert np.median(err) < 1.5 * noise, np.median(err)
        assert (err < 4 * noise + 0.01).mean() > 0.9, (err < 4 * noise + 0.01).mean()
        # The LiDAR never sees through the surfaces the camera sees (up to edges and noise).
        assert (d_img[good] < z[ok][good] - 0.3).mean() < 0.05


@pytest.mark.parametrize("name", ["urban", "indoor"])
def test_planar_laser_agrees_with_camera_and_lidar(name, request):
    s = _read(request.getfixturevalue(name))
    plane_z = s.meta["laser_plane_z_velo_m"]
    kinds = s.meta["surface_kinds"]
    for i in (0, FRAMES - 1):
        las = s.laser(i)
        nb = int(round(360 / 0.25))
        assert las.shape == (nb, 3)
        np.testing.assert_allclose(las[:, 0], -np.pi + (np.arange(nb) + 0.5) * np.deg2rad(0.25), atol=1e-6)
        hit = np.isfinite(las[:, 1])
        assert hit.mean() > (0.5 if name == "urban" else 0.99)
        assert np.all(las[~hit, 2] == -1) and np.all(las[hit, 2] >= 0)
        a, r = las[hit, 0].astype(np.float64), las[hit, 1].astype(np.float64)
        lp = np.stack([r * np.cos(a), r * np.sin(a), np.full(len(r), plane_z)], 1)

        # (a) laser points in the camera's view lie on the surfaces the camera sees there,
        # unless something nearer the (lower or higher) camera hides them.
        depth, surf = s.depth(i), s.surface(i)
        uv, z, ok = _project(s, lp, depth.shape)
        d_img, sid = _inverse_depth_at(depth, surf, uv[ok])
        good = np.isfinite(d_img)
        assert good.sum() > 50
        on = np.abs(d_img[good] - z[ok][good]) < 0.03
        assert on.mean() > 0.7, on.mean()
        assert (d_img[good] > z[ok][good] + 0.1).mean() < 0.03  # never behind the laser's surface
        assert (sid[good][on] == las[hit, 2][ok][good][on]).mean() > 0.95
        assert all(kinds[k] != "sky" for k in las[hit, 2].astype(int))

        # (b) LiDAR returns within 4 cm of the laser plane: the laser, at that height and the
        # same azimuth, never sees farther than them, and mostly returns exactly there (it may
        # return nearer: something the descending LiDAR beam passed over).
        pts = s.points(i).astype(np.float64)
        band = pts[np.abs(pts[:, 2] - plane_z) < 0.04]
        band = band[np.hypot(band[:, 0], band[:, 1]) < s.meta["laser_max_range_m"] - 1.0]
        assert len(band) > 30
        r_p = np.hypot(band[:, 0], band[:, 1])
        b = np.floor((np.arctan2(band[:, 1], band[:, 0]) + np.pi) / np.deg2rad(0.25)).astype(int) % nb
        r_l = np.stack([las[(b + k) % nb, 1] for k in (-1, 0, 1)], 1).astype(np.float64)
        tol = r_p * np.deg2rad(0.5) + 0.08  # one bin of chord, noise, slanted surfaces
        nearest = np.nanmin(np.where(np.isfinite(r_l), r_l, np.inf), 1)
        assert (nearest <= r_p + tol).mean() > 0.97
        same = (np.abs(r_l - r_p[:, None]) < tol[:, None]).any(1)
        assert same.mean() > 0.75, same.mean()


@pytest.mark.parametrize("name", ["urban", "indoor"])
def test_photometric_warp_with_gt_depth_and_poses(name, request):
    """Texture is anchored to the world: warping frame 1 into frame 0 with the ground-truth
    depth and poses reproduces frame 0 (up to noise, occlusions and mip blending)."""
    s = _read(request.getfixturevalue(name))
    j = 1 if name == "urban" else FRAMES - 1  # about 1 m and 0.4 m apart
    P = s.poses_world_velo @ invert_T(s.T_cam2_velo)  # world <- cam2
    I0, I1 = s.image(0).astype(np.float32), s.image(j).astype(np.float32)
    d0 = s.depth(0)
    T10 = invert_T(P[j]) @ P[0]
    X = transform_points(T10, backproject(s.K, d0).reshape(-1, 3))
    uv, _, ok = project(s.K, X)
    H, W = d0.shape
    mx, my = uv[:, 0].reshape(H, W).astype(np.float32), uv[:, 1].reshape(H, W).astype(np.float32)
    warped = cv2.remap(I1, mx, my, cv2.INTER_LINEAR)
    valid = (d0 > 0) & ok.reshape(H, W) & (mx > 1) & (mx < W - 2) & (my > 1) & (my < H - 2)
    assert valid.mean() > 0.5
    err = np.abs(warped - I0).mean(-1)[valid]
    base = np.abs(I1 - I0).mean(-1)[valid]
    assert np.median(err) < 3.0, np.median(err)
    assert err.mean() < 0.35 * base.mean(), (err.mean(), base.mean())


@pytest.mark.parametrize("name", ["urban", "indoor"])
def test_images_are_textured_not_flat(name, request):
    s = _read(request.getfixturevalue(name))
    img = s.image(0)
    gray = cv2.GaussianBlur(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32), (0, 0), 1.0)
    g = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1))
    surf = s.surface(0)
    # Inside single surfaces (away from their borders) there is texture, not flat colour.
    inner = cv2.erode((surf >= 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    same = np.ones_like(inner)
    for dy, dx in ((-2, 0), (2, 0), (0, -2), (0, 2)):
        same &= np.roll(surf, (dy, dx), (0, 1)) == surf
    inner &= same
    assert inner.mean() > 0.3
    assert np.median(g[inner]) > 2.0, np.median(g[inner])
    assert (g[inner] > 8.0).mean() > 0.05
    # Every large surface shows its own variation (world-anchored textures, shading).
    ids, counts = np.unique(surf[inner], return_counts=True)
    for sid in ids[counts > 2000]:
        assert gray[inner & (surf == sid)].std() > 1.5, (sid, s.meta["surface_kinds"][sid])
    # Sensor noise: two renders of the same pose differ only by noise; here just check the noise
    # exists (pixel-to-pixel high-frequency energy on a flat-ish patch is above quantisation).
    hf = np.abs(np.diff(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32), axis=1))
    assert np.median(hf[inner[:, 1:]]) >= 1.0


# ---- trajectories ------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_urban_path_is_smooth_level_and_turns(seed):
    scene = ss.build_urban(np.random.default_rng([seed, 0x5C3E]), 60, 0.1)
    P = scene.poses_world_base
    np.testing.assert_allclose(P[:, 2, 3], 0.0, atol=1e-12)  # on the ground
    np.testing.assert_allclose(P[:, 2, :3], [[0, 0, 1]] * 60, atol=1e-12)  # level: no roll/pitch
    step = np.linalg.norm(np.diff(P[:, :2, 3], axis=0), axis=1)
    assert 0.6 < step.min() and step.max() < 1.15  # about 10 m/s at 10 Hz
    assert np.abs(np.diff(step)).max() < 0.05  # smooth speed
    yaw = np.unwrap(np.arctan2(P[:, 1, 0], P[:, 0, 0]))
    dyaw = np.diff(yaw)
    assert np.abs(dyaw).max() < np.deg2rad(3.0)  # no jumps
    assert np.abs(np.diff(dyaw)).max() < np.deg2rad(0.6)  # smooth yaw rate (clothoid entries)
    assert np.rad2deg(np.abs(yaw - yaw[0]).max()) > 15  # the default 60 frames include a turn


def test_indoor_path_stays_in_the_corridor_and_loops():
    scene = ss.build_indoor(np.random.default_rng([0, 0x5C3E]), 1200, 0.1)
    P = scene.poses_world_base
    step = np.linalg.norm(np.diff(P[:, :2, 3], axis=0), axis=1)
    assert 0.04 < step.min() and step.max() < 0.105  # about 1 m/s, slower in corners
    yaw = np.arctan2(P[:, 1, 0], P[:, 0, 0])
    assert np.rad2deg(np.abs(np.diff(np.unwrap(yaw))).max()) < 6.0
    total = np.unwrap(yaw)[-1] - np.unwrap(yaw)[0]
    assert total > np.deg2rad(300)  # goes round the loop
    # the robot never comes closer than 25 cm to any wall or furniture at LiDAR height
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(scene.mesh.vertices), o3d.core.Tensor(scene.mesh.triangles))
    q = np.c_[P[:, :2, 3], np.full(len(P), 0.5)].astype(np.float32)
    dist = rs.compute_distance(o3d.core.Tensor(q)).numpy()
    assert dist.min() > 0.25, dist.min()


# ---- robustness --------------------------------------------------------------------------------


@pytest.mark.parametrize("workers", [1, 2])
def test_interrupted_run_leaves_nothing_that_looks_complete(tmp_path, monkeypatch, workers):
    from fusionmapping.data import synth_frames

    if workers > 1:  # a worker process renders too; it is stopped before the folder is removed
        monkeypatch.setattr(synth, "_PARALLEL_MIN_WORK", 0)
    pools = []
    real_render = synth_frames.FramePool.render

    def render_once_started(self, *a, **k):   # the worker has started before this process renders
        deadline = time.monotonic() + 120
        while not self.pids and time.monotonic() < deadline:
            time.sleep(0.05)
        pools.append(self)
        return real_render(self, *a, **k)

    monkeypatch.setattr(synth_frames.FramePool, "render", render_once_started)
    calls = {"n": 0}
    real = synth.Renderer.render

    def flaky(self, *a, **k):  # in this process only: the worker renders normally
        calls["n"] += 1
        if calls["n"] == (3 if workers == 1 else 1):
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(synth.Renderer, "render", flaky)
    with pytest.raises(KeyboardInterrupt):
        _gen(tmp_path, scene="indoor", seed=0, workers=workers)
    assert list((tmp_path / "sequences").iterdir()) == []
    assert list((tmp_path / "poses").iterdir()) == []
    assert len(pools) == (workers > 1)
    for pool in pools:                    # the worker processes are gone (stopped and reaped)
        assert pool.pids
        for pid in pool.pids:
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)


def test_regenerating_replaces_a_synthetic_sequence_but_never_real_data(tmp_path):
    root = _gen(tmp_path, scene="indoor", seed=0, num_frames=2)
    _gen(tmp_path, scene="indoor", seed=1, num_frames=3)
    assert json.loads((root / "sequences/00/synth.json").read_text())["seed"] == 1
    assert len(list((root / "sequences/00/image_2").iterdir())) == 3
    assert sorted(p.name for p in (root / "sequences").iterdir()) == ["00"]
    real = tmp_path / "sequences" / "07"
    (real / "velodyne").mkdir(parents=True)
    (real / "calib.txt").write_text("P0: 1\n")
    with pytest.raises(DataError, match="not a synthetic sequence"):
        _gen(tmp_path, scene="indoor", seed=0, num_frames=1, sequence_id="07")
    assert (real / "calib.txt").read_text() == "P0: 1\n"


@pytest.mark.parametrize("kw, match", [
    ({"num_frames": 0}, "at least 1"),
    ({"scene": "forest"}, "unknown scene"),
    ({"sequence_id": "../x"}, "sequence id"),
    ({"seed": -1}, "non-negative"),
    ({"laser_resolution_deg": 0.7}, "divide 360"),
])
def test_bad_config(kw, match, tmp_path):
    with pytest.raises(ConfigError, match=match):
        synth.generate(synth.SynthConfig(**kw), tmp_path)
    assert not (tmp_path / "sequences").exists()


def test_cli(tmp_path, capsys):
    from fusionmapping.cli import main

    out = tmp_path / "data"
    rc = main(["synth", "--scene", "indoor", "--frames", "2", "--seed", "5", "--out", str(out),
               "--sequence-id", "s1", "--width", "320", "--height", "96", "--lidar-columns", "360"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert str(out.absolute() / "sequences" / "s1") in printed and "--data-root" in printed
    assert re.search(r"[\d.]+ frames/s written \([\d.]+ s frame loop, 1 process\); [\d.]+ frames/s overall", printed)
    assert len(list((out / "sequences/s1/velodyne").iterdir())) == 2

    assert main(["synth", "--frames", "0", "--out", str(out)]) == 2
    assert "at least 1" in capsys.readouterr().err
    assert main(["synth", "--workers", "0", "--out", str(out)]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["synth", "--frames", "1", "--out", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and str(blocker) in err
    with pytest.raises(SystemExit) as e:  # tyro rejects a scene that is not a choice
        main(["synth", "--scene", "forest", "--out", str(out)])
    assert e.value.code != 0
    with pytest.raises(SystemExit) as e:
        main(["synth", "--help"])
    assert e.value.code == 0


@pytest.mark.slow
def test_default_sequence_is_generated_once_and_reused(tmp_path, monkeypatch):
    monkeypatch.setenv("FM_CACHE_DIR", str(tmp_path / "cache"))
    root, sid = synth.default_sequence("indoor", seed=0, num_frames=2)
    assert sid == "00" and root.parent == tmp_path / "cache" / "synth"
    assert root.name == f"indoor_s0_n2_v{synth.generator_version('indoor')}"
    stamp = (root / "sequences/00/synth.json").stat().st_mtime_ns
    root2, _ = synth.default_sequence("indoor", seed=0, num_frames=2)
    assert root2 == root and (root / "sequences/00/synth.json").stat().st_mtime_ns == stamp
    assert [p.name for p in root.parent.iterdir()] == [root.name]  # no temporary folders left
    # A broken cache entry is set aside and regenerated.
    os.remove(root / "sequences/00/synth.json")
    root3, _ = synth.default_sequence("indoor", seed=0, num_frames=2)
    assert (root3 / "sequences/00/synth.json").is_file()
    assert [p.name for p in root.parent.iterdir()] == [root.name]
