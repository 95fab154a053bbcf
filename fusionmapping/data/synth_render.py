"""The synthetic sequence's renderer: camera image, z-depth and surface ids of camera 2, the
Velodyne scan and the planar laser scan of one pose, ray-cast against the scene's mesh (Open3D).

A :class:`Renderer` pickles without its ray-casting scene (rebuilt from the mesh when unpickled),
so worker processes get it whole (:mod:`fusionmapping.data.synth_frames`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..geometry import invert_T
from .synth_scene import Scene
from .synth_textures import MACRO_TILE_M, MATERIALS, TEXTURE_SIZE, build_atlas

if TYPE_CHECKING:
    from .synth import SynthCalib, SynthConfig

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

    def __init__(self, scene: Scene, calib: SynthCalib, config: SynthConfig, rng: np.random.Generator):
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
        T = TEXTURE_SIZE
        self.T = T
        atlas = build_atlas(rng)
        # Atlases in BGR (what cv2.imencode wants), 8 bit: remapping uint8 is cheaper. A fourth,
        # unused channel (BGRx): OpenCV's bilinear remap of 4-channel uint8 images is faster
        # than of 3-channel ones, with the same values in the first three.
        def bgrx(rgb: np.ndarray) -> np.ndarray:
            import cv2

            u8 = rgb * np.float32(255)
            u8 += np.float32(0.5)
            return cv2.cvtColor(np.clip(u8, 0, 255, out=u8).astype(np.uint8), cv2.COLOR_RGB2BGRA)

        self.tex_sharp = bgrx(atlas.sharp)
        self.tex_soft = bgrx(atlas.blurred)
        self.tex_macro = atlas.macro.astype(np.float32)

        # Per-triangle tables (1-D, gathered per pixel). The planar mapping is u = p.a_u + b_u with
        # a_u horizontal, and v = (y or z) + b_v (see synth_mesh._planar_uv).
        uv = mesh.tri_uv
        if np.any(np.abs(uv[:, 2]) > 1e-6) or np.any(np.abs(uv[:, 4]) > 1e-6):
            raise AssertionError("synth_mesh mapping changed: a_u must be horizontal, a_v = y or z")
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
        # tri_plane = np.unique(key, axis=0, return_inverse=True)[1], through lexsort (cheaper than unique's row sort)
        order = np.lexsort(key.T[::-1])
        first = np.r_[True, np.any(key[order[1:]] != key[order[:-1]], axis=1)]
        self.tri_plane = np.empty(len(key), np.int32)
        self.tri_plane[order] = np.cumsum(first) - 1
        surf_refl = rng.uniform(0.85, 1.15, len(mesh.surfaces)).astype(np.float32)
        mat_refl = np.asarray([m.reflectivity for m in MATERIALS], np.float32)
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
        ray starts at 0.9 x the nearest depth its samples hit (rays are cheaper when they do not
        cross the space in front): a surface nearer than that at the pixel but at none of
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
        inv_macro = f32(1.0 / MACRO_TILE_M)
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
            cv2.exp(e, dst=e)  # OpenCV's float32 exp: faster than numpy's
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
