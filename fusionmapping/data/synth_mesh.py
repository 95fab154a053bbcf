"""The triangle soup of a synthetic scene and the builder that assembles it from primitives.

Each triangle carries a material (:data:`fusionmapping.data.synth_textures.MATERIALS`), a surface
id (one per object: a building, a parked car, a wall segment) and a planar texture mapping; the
renderer ray-casts this one mesh for the camera, the 3D LiDAR and the planar laser alike.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .synth_textures import MAT

# --------------------------------------------------------------------------------------------
# Mesh building
# --------------------------------------------------------------------------------------------


@dataclass
class SurfaceInfo:
    kind: str
    """Object class: ``road``, ``building``, ``car``, ``wall``, ``door``, ... ."""
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Colour multiplier of this object's textures."""


@dataclass
class SceneMesh:
    """The triangle soup of one scene, with per-triangle material, surface and texture mapping."""

    vertices: np.ndarray
    """(V, 3) float32 world coordinates (m)."""
    triangles: np.ndarray
    """(T, 3) uint32 vertex indices."""
    tri_material: np.ndarray
    """(T,) int32 index into MATERIALS."""
    tri_surface: np.ndarray
    """(T,) int32 surface id (index into ``surfaces``)."""
    tri_uv: np.ndarray
    """(T, 8) float32 planar texture mapping: u_m = p . a_u + b_u, v_m = p . a_v + b_v,
    stored as (a_u[3], b_u, a_v[3], b_v)."""
    surfaces: list[SurfaceInfo]

    @property
    def num_triangles(self) -> int:
        return int(len(self.triangles))


class MeshBuilder:
    """Accumulates primitives; :meth:`build` returns the :class:`SceneMesh`."""

    def __init__(self) -> None:
        self._verts: list[np.ndarray] = []
        self._tris: list[np.ndarray] = []
        self._mat: list[np.ndarray] = []
        self._surf: list[np.ndarray] = []
        self._uvoff: list[np.ndarray] = []
        self._nv = 0
        self.surfaces: list[SurfaceInfo] = []

    def surface(self, kind: str, tint=(1.0, 1.0, 1.0)) -> int:
        self.surfaces.append(SurfaceInfo(kind, tuple(float(c) for c in tint)))
        return len(self.surfaces) - 1

    def add(self, verts: np.ndarray, tris: np.ndarray, material: str, surface: int,
            uv_offset: tuple[float, float] = (0.0, 0.0)) -> None:
        verts = np.asarray(verts, np.float64).reshape(-1, 3)
        tris = np.asarray(tris, np.int64).reshape(-1, 3)
        self._verts.append(verts)
        self._tris.append(tris + self._nv)
        self._mat.append(np.full(len(tris), MAT[material], np.int32))
        self._surf.append(np.full(len(tris), surface, np.int32))
        self._uvoff.append(np.tile(np.asarray(uv_offset, np.float64), (len(tris), 1)))
        self._nv += len(verts)

    # ---- primitives ------------------------------------------------------------------------

    def box(self, centre_xy, yaw: float, size, z0: float, material: str, surface: int,
            uv_offset=(0.0, 0.0)) -> None:
        """Box of ``size`` (length along yaw, width, height) standing on ``z0``."""
        lx, ly, lz = size
        x = np.array([-1, 1, 1, -1, -1, 1, 1, -1]) * lx / 2
        y = np.array([-1, -1, 1, 1, -1, -1, 1, 1]) * ly / 2
        z = np.array([0, 0, 0, 0, 1, 1, 1, 1]) * lz + z0
        c, s = np.cos(yaw), np.sin(yaw)
        V = np.stack([centre_xy[0] + c * x - s * y, centre_xy[1] + s * x + c * y, z], 1)
        F = [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
             [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]]
        self.add(V, F, material, surface, uv_offset)

    def aabb(self, lo, hi, material: str, surface: int, uv_offset=(0.0, 0.0)) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        c = (lo + hi) / 2
        self.box(c[:2], 0.0, hi - lo, lo[2], material, surface, uv_offset)

    def prism(self, profile_xz: np.ndarray, half_width: float, centre_xy, yaw: float, z0: float,
              material: str, surface: int) -> None:
        """Convex polygon in a vehicle's (x forward, z up) plane, extruded across y."""
        P = np.asarray(profile_xz, float)
        k = len(P)
        c, s = np.cos(yaw), np.sin(yaw)
        verts = []
        for yy in (-half_width, half_width):
            verts.append(np.stack([centre_xy[0] + c * P[:, 0] - s * yy, centre_xy[1] + s * P[:, 0] + c * yy,
                                   z0 + P[:, 1]], 1))
        V = np.concatenate(verts, 0)
        F = [[0, i, i + 1] for i in range(1, k - 1)] + [[k, k + i + 1, k + i] for i in range(1, k - 1)]
        for i in range(k):
            j = (i + 1) % k
            F += [[i, j, k + j], [i, k + j, k + i]]
        self.add(V, F, material, surface)

    def cylinder(self, centre_xy, radius: float, z0: float, height: float, material: str, surface: int,
                 segments: int = 10) -> None:
        a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
        ring = np.stack([centre_xy[0] + radius * np.cos(a), centre_xy[1] + radius * np.sin(a)], 1)
        V = np.concatenate([np.c_[ring, np.full(segments, z0)], np.c_[ring, np.full(segments, z0 + height)],
                            [[centre_xy[0], centre_xy[1], z0], [centre_xy[0], centre_xy[1], z0 + height]]], 0)
        F = []
        for i in range(segments):
            j = (i + 1) % segments
            F += [[i, j, segments + j], [i, segments + j, segments + i],
                  [2 * segments, j, i], [2 * segments + 1, segments + i, segments + j]]
        self.add(V, F, material, surface)

    def blob(self, rng: np.random.Generator, centre, radii, material: str, surface: int, jitter: float = 0.15) -> None:
        """A lumpy ellipsoid (tree crowns, bushes): a subdivided icosahedron with radial noise."""
        V, F = _icosphere(2)
        V = V * (1.0 + jitter * rng.uniform(-1, 1, (len(V), 1)))
        self.add(np.asarray(centre) + V * np.asarray(radii), F, material, surface)

    def strip(self, left: np.ndarray, right: np.ndarray, material: str, surface: int) -> None:
        """Quad strip between two (M, 3) polylines sampled at the same stations."""
        m = len(left)
        V = np.concatenate([left, right], 0)
        i = np.arange(m - 1)
        F = np.concatenate([np.stack([i, i + 1, m + i + 1], 1), np.stack([i, m + i + 1, m + i], 1)], 0)
        self.add(V, F, material, surface)

    # ---- result ----------------------------------------------------------------------------

    def build(self) -> SceneMesh:
        V = np.concatenate(self._verts, 0)
        F = np.concatenate(self._tris, 0)
        tri_uv = _planar_uv(V, F, np.concatenate(self._uvoff, 0))
        return SceneMesh(
            vertices=V.astype(np.float32),
            triangles=F.astype(np.uint32),
            tri_material=np.concatenate(self._mat),
            tri_surface=np.concatenate(self._surf),
            tri_uv=tri_uv,
            surfaces=list(self.surfaces),
        )


def _planar_uv(V: np.ndarray, F: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Per-triangle planar texture axes: horizontal faces map (x, y); other faces map
    (horizontal tangent, z), so facade textures keep their storeys level."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    horizontal = np.abs(n[:, 2]) > 0.7
    t = np.stack([-n[:, 1], n[:, 0], np.zeros(len(n))], 1)
    tn = np.linalg.norm(t, axis=1, keepdims=True)
    t = np.where(tn > 1e-6, t / np.maximum(tn, 1e-12), np.array([1.0, 0.0, 0.0]))
    au = np.where(horizontal[:, None], np.array([1.0, 0.0, 0.0]), t)
    av = np.where(horizontal[:, None], np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    return np.concatenate([au, offsets[:, :1], av, offsets[:, 1:2]], 1).astype(np.float32)


def _icosphere(subdiv: int) -> tuple[np.ndarray, np.ndarray]:
    V, F = _icosphere_cached(subdiv)
    return V.copy(), F.copy()


@functools.lru_cache(maxsize=4)
def _icosphere_cached(subdiv: int) -> tuple[np.ndarray, np.ndarray]:
    t = (1 + 5**0.5) / 2
    V = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
         [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    F = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11],
         [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    V = [np.array(v, float) / np.linalg.norm(v) for v in V]
    for _ in range(subdiv):
        cache: dict[tuple[int, int], int] = {}

        def mid(i: int, j: int) -> int:
            key = (min(i, j), max(i, j))
            if key not in cache:
                m = V[i] + V[j]
                V.append(m / np.linalg.norm(m))
                cache[key] = len(V) - 1
            return cache[key]

        F2 = []
        for a, b, c in F:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            F2 += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        F = F2
    return np.asarray(V), np.asarray(F)
