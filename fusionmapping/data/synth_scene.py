"""The synthetic scenes (urban street, indoor corridors) and the platform's path through them.

Each builder lays out one scene's objects as meshes (:mod:`fusionmapping.data.synth_mesh`, with the
materials of :mod:`fusionmapping.data.synth_textures`) and drives a trajectory along it; the
renderer in :mod:`fusionmapping.data.synth_render` ray-casts that one mesh for the camera, the 3D
LiDAR and the planar laser alike, so every sensor sees the same geometry.

World frame of a scene: z up, ground plane ``z = 0``. The platform moves in the plane with no
roll or pitch (the ground is flat), so the height of every sensor above the ground is exact.

Everything here is deterministic given the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from .synth_mesh import MeshBuilder, SceneMesh

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

# --------------------------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------------------------


@dataclass
class Path2D:
    """A planar curve sampled by arc length (heading is continuous, not wrapped)."""

    s: np.ndarray
    """(M,) arc length (m), uniform spacing."""
    xy: np.ndarray
    """(M, 2) positions (m)."""
    heading: np.ndarray
    """(M,) tangent direction (rad, CCW from +x)."""
    curvature: np.ndarray
    """(M,) signed curvature (1/m, positive = turning left)."""

    @staticmethod
    def from_curvature(kappa: np.ndarray, ds: float, s0: float = 0.0, xy0=(0.0, 0.0), heading0: float = 0.0) -> "Path2D":
        kappa = np.asarray(kappa, float)
        heading = heading0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
        c, s = np.cos(heading), np.sin(heading)
        x = xy0[0] + np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * ds)])
        y = xy0[1] + np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * ds)])
        return Path2D(s=s0 + np.arange(len(kappa)) * ds, xy=np.stack([x, y], 1), heading=heading, curvature=kappa)

    def at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Positions (..., 2) and headings (...) at arc lengths ``s`` (linear interpolation)."""
        s = np.asarray(s, float)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, self.heading)
        return np.stack([x, y], -1), h

    def offset(self, s: np.ndarray, lateral_m: float) -> np.ndarray:
        """Points ``lateral_m`` to the left of the curve (negative: right), (..., 2)."""
        p, h = self.at(s)
        return p + lateral_m * np.stack([-np.sin(h), np.cos(h)], -1)

    def curvature_at(self, s: np.ndarray | float) -> np.ndarray:
        return np.interp(np.asarray(s, float), self.s, self.curvature)


def integrate_speed(speed_at: Callable[[float, float], float], s0: float, num_frames: int, dt: float) -> np.ndarray:
    """Arc length of each frame for a speed profile v(s, t) (midpoint rule; deterministic)."""
    out = np.empty(num_frames)
    s = s0
    for i in range(num_frames):
        out[i] = s
        t = i * dt
        v_mid = speed_at(s + 0.5 * dt * speed_at(s, t), t + 0.5 * dt)
        s += v_mid * dt
    return out


# --------------------------------------------------------------------------------------------
# Scenes
# --------------------------------------------------------------------------------------------


@dataclass
class Scene:
    """A scene's mesh and the platform trajectory through it."""

    mesh: SceneMesh
    poses_world_base: np.ndarray
    """(N, 4, 4) float64 platform poses (ground footprint: z = 0, level, x forward)."""
    lighting: str
    """``sun`` (urban) or ``indoor``."""
    info: dict = field(default_factory=dict)
    """Scene facts for synth.json (path length, turn count, object counts)."""


def _pose(xy, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = xy[0], xy[1]
    return T


# ---- urban -----------------------------------------------------------------------------------

ROAD_HALF_M = 5.5
"""Half width of the carriageway (two 3.5 m lanes plus two 2 m parking strips)."""
LANE_OFFSET_M = -1.75
"""The ego vehicle drives the centre of the right lane."""
KERB_M = 0.12
"""Kerb (and sidewalk) height above the road."""
FACADE_MATERIALS = ("plaster", "brick", "concrete_panel", "plaster", "brick")
"""Facade materials a building draws from (plaster and brick twice as likely)."""


def _urban_centreline(rng: np.random.Generator, back_m: float, ahead_m: float, ds: float = 0.1) -> tuple[Path2D, int]:
    """Straights joined by clothoid-entered arcs; the heading stays within +-80 deg of the
    start so the street never folds back onto itself. Returns the path and its turn count."""
    segments: list[tuple[float, float, float]] = []  # (length, kappa_start, kappa_end)
    total = 0.0
    first = back_m + rng.uniform(6.0, 16.0)
    segments.append((first, 0.0, 0.0))
    total += first
    heading = 0.0
    turns = 0
    limit = np.deg2rad(80.0)
    while total < back_m + ahead_m:
        if heading > np.deg2rad(15):
            sign = -1.0
        elif heading < -np.deg2rad(15):
            sign = 1.0
        else:
            sign = float(rng.choice([-1.0, 1.0]))
        angle = rng.uniform(np.deg2rad(40), np.deg2rad(85))
        angle = min(angle, limit - sign * heading)
        radius = rng.uniform(30.0, 48.0)
        ramp = 10.0
        kappa = sign / radius
        arc = max(angle * radius - ramp, 2.0)
        segments += [(ramp, 0.0, kappa), (arc, kappa, kappa), (ramp, kappa, 0.0)]
        heading += sign * (arc + ramp) / radius
        turns += 1
        straight = rng.uniform(20.0, 55.0)
        segments.append((straight, 0.0, 0.0))
        total += 2 * ramp + arc + straight
    kap = []
    for length, k0, k1 in segments:
        n = max(int(round(length / ds)), 1)
        kap.append(np.linspace(k0, k1, n, endpoint=False))
    kappa = np.concatenate(kap)
    return Path2D.from_curvature(kappa, ds, s0=-back_m), turns


def _min_dist_to_path(tree, pts: np.ndarray) -> np.ndarray:
    d, _ = tree.query(np.asarray(pts).reshape(-1, 2))
    return d


@dataclass
class _Street:
    """What the parts of an urban scene are laid out along: the path (arc length ``s_lo`` to
    ``s_hi``), a kd-tree of its points, each side's sidewalk width (side -1 right, +1 left), the
    mesh being built and the object counts for synth.json."""

    path: Path2D
    tree: cKDTree
    b: MeshBuilder
    sidewalk_w: dict[int, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=lambda: {"buildings": 0, "cars": 0, "trees": 0, "poles": 0,
                                                             "signs": 0, "fences": 0})

    @property
    def s_lo(self) -> float:
        return float(self.path.s[0])

    @property
    def s_hi(self) -> float:
        return float(self.path.s[-1])

    def clear_of_road(self, pts: np.ndarray, margin: float) -> bool:
        """Every point of ``pts`` (N, 2) lies at least ``margin`` from the path."""
        return bool(_min_dist_to_path(self.tree, pts).min() >= margin)


def build_urban(rng: np.random.Generator, num_frames: int, dt: float, *, speed_mps: float = 10.0) -> Scene:
    """A street along a smooth path with turns: road, lane markings, kerbs, sidewalks, facades
    (varied, with gaps), parked cars, street lamps, traffic signs, trees, fences. The parts are
    laid out in this order from one generator, so a scene is its seed."""
    from scipy.spatial import cKDTree

    # Drive distance (a little generous: the speed profile is <= 1.1 * speed_mps).
    drive_m = num_frames * dt * speed_mps * 1.15 + 5.0
    back_m, ahead_m = 70.0, drive_m + 140.0
    path, turns = _urban_centreline(rng, back_m, ahead_m)
    street = _Street(path, cKDTree(path.xy[::5]), MeshBuilder())
    _road(street, rng)
    _buildings(street, rng)
    _back_row(street, rng)
    _parked_cars(street, rng)
    _street_furniture(street, rng)
    mesh = street.b.build()

    # -- trajectory --------------------------------------------------------------------------------
    phase = rng.uniform(0, 2 * np.pi)
    wavelength = rng.uniform(90.0, 160.0)

    def speed(s: float, t: float) -> float:
        k = abs(float(path.curvature_at(s + 4.0)))  # look ahead: slow into the bends
        return speed_mps * (1.0 + 0.06 * np.sin(2 * np.pi * s / wavelength + phase)) / (1.0 + 6.0 * k)

    s_frames = integrate_speed(speed, 0.0, num_frames, dt)
    xy = path.offset(s_frames, LANE_OFFSET_M)
    yaw = path.at(s_frames)[1]
    poses = np.stack([_pose(p, y) for p, y in zip(xy, yaw)])
    info = {"path_length_m": float(s_frames[-1] - s_frames[0]), "turns_in_scene": turns, **street.counts,
            "num_triangles": mesh.num_triangles, "num_surfaces": len(mesh.surfaces)}
    return Scene(mesh=mesh, poses_world_base=poses, lighting="sun", info=info)


def _road(street: _Street, rng: np.random.Generator) -> None:
    """Road surface, lane markings, kerbs, sidewalks and verges (ribbons along the path), the ground."""
    b, path, s_lo, s_hi, sidewalk_w = street.b, street.path, street.s_lo, street.s_hi, street.sidewalk_w
    st = np.arange(s_lo, s_hi, 1.0)

    def line(d: float, z: float) -> np.ndarray:
        return np.c_[path.offset(st, d), np.full(len(st), z)]

    road = b.surface("road")
    b.strip(line(-ROAD_HALF_M, 0.0), line(ROAD_HALF_M, 0.0), "asphalt", road)
    sidewalk_w.update({side: rng.uniform(2.5, 4.0) for side in (-1, 1)})
    for side in (-1, 1):
        kerb = b.surface("kerb")
        b.strip(line(side * ROAD_HALF_M, 0.0), line(side * ROAD_HALF_M, KERB_M), "kerb", kerb)
        walk = b.surface("sidewalk")
        d0, d1 = side * ROAD_HALF_M, side * (ROAD_HALF_M + sidewalk_w[side])
        b.strip(line(d0, KERB_M), line(d1, KERB_M), "paving", walk)
        verge = b.surface("terrain")
        b.strip(line(d1, KERB_M), line(side * (ROAD_HALF_M + sidewalk_w[side] + 12.0), KERB_M), "grass", verge)
    ground = b.surface("terrain")
    lo, hi = path.xy.min(0) - 200.0, path.xy.max(0) + 200.0
    b.add([[lo[0], lo[1], -0.01], [hi[0], lo[1], -0.01], [hi[0], hi[1], -0.01], [lo[0], hi[1], -0.01]],
          [[0, 1, 2], [0, 2, 3]], "dirt", ground)

    marking = b.surface("lane_marking")
    for d in (-3.5, 3.5):  # solid edge lines between the lanes and the parking strips
        b.strip(line(d - 0.06, 0.004), line(d + 0.06, 0.004), "lane_marking", marking)
    dash0 = s_lo + rng.uniform(0, 9.0)
    for s0 in np.arange(dash0, s_hi - 3.0, 9.0):  # 3 m dashes, 6 m gaps on the centre line
        ss = np.linspace(s0, s0 + 3.0, 4)
        left = np.c_[path.offset(ss, -0.07), np.full(4, 0.004)]
        right = np.c_[path.offset(ss, 0.07), np.full(4, 0.004)]
        b.strip(left, right, "lane_marking", marking)


def _buildings(street: _Street, rng: np.random.Generator) -> None:
    """The street's facades: blocks of varied size, material and relief, with gaps (alleys, fences)."""
    b, path, s_lo, s_hi, sidewalk_w, counts, clear_of_road = (
        street.b, street.path, street.s_lo, street.s_hi, street.sidewalk_w, street.counts, street.clear_of_road)
    for side in (-1, 1):
        s = s_lo + rng.uniform(0, 5)
        while s < s_hi - 5:
            length = rng.uniform(8.0, 24.0)
            kappa = float(path.curvature_at(s + length / 2))
            if abs(kappa) > 1e-3:
                length = min(length, rng.uniform(7.0, 12.0))
            # Frontage runs along an offset curve: on the outside of a bend it is longer than
            # the centre line, on the inside shorter. Step the centre-line arc accordingly.
            along = 1.0 / max(0.3, 1.0 - kappa * side * (ROAD_HALF_M + sidewalk_w[side] + 2.0))
            if rng.random() < 0.2:  # a gap: alley, yard or fence
                gap = rng.uniform(3.0, 10.0)
                if rng.random() < 0.5:
                    sm = s + gap / 2
                    h = path.at(np.array([sm]))[1][0]
                    d = side * (ROAD_HALF_M + sidewalk_w[side] + rng.uniform(0.3, 1.5))
                    c = path.offset(np.array([sm]), d)[0]
                    fh = rng.uniform(0.9, 1.9)
                    fence = b.surface("fence", tint=rng.uniform(0.8, 1.1, 3))
                    b.box(c, h, (gap * 0.9, 0.2, fh), KERB_M, "concrete", fence, (rng.uniform(0, 9), 0))
                    counts["fences"] += 1
                s += gap * along
                continue
            sm = s + length / 2
            h = path.at(np.array([sm]))[1][0]
            setback = rng.uniform(0.0, 3.5)
            depth = rng.uniform(8.0, 14.0)
            height = rng.uniform(6.0, 22.0)
            d_front = ROAD_HALF_M + sidewalk_w[side] + setback
            centre = path.offset(np.array([sm]), side * (d_front + depth / 2))[0]
            # Push the block outwards until its front corners clear the sidewalk everywhere.
            nrm = side * np.array([-np.sin(h), np.cos(h)])
            tng = np.array([np.cos(h), np.sin(h)])
            for _ in range(20):
                front = centre - nrm * depth / 2
                corners = np.stack([front + tng * length / 2 * k for k in (-1.0, -0.5, 0.0, 0.5, 1.0)] +
                                   [centre + tng * length / 2 * k + nrm * depth / 2 for k in (-1.0, 1.0)])
                if clear_of_road(corners, ROAD_HALF_M + sidewalk_w[side] - 0.01):
                    break
                centre = centre + nrm * 0.5
            else:
                s += length * along
                continue
            mat = FACADE_MATERIALS[rng.integers(len(FACADE_MATERIALS))]
            tint = rng.uniform(0.75, 1.1, 3) if mat != "brick" else rng.uniform(0.85, 1.05, 3)
            bid = b.surface("building", tint=tint)
            uv = (rng.uniform(0, 3.0), 0.0)
            b.box(centre, h, (length, depth, height), 0.0, mat, bid, uv)
            if rng.random() < 0.45:  # shop fronts on the ground floor: a plinth that sticks out
                f = b.surface("building", tint=rng.uniform(0.7, 1.2, 3))
                sp = centre - nrm * (depth / 2 - 0.15)
                b.box(sp, h, (length * 0.95, 0.7, 3.0), 0.0, "shopfront", f, (rng.uniform(0, 3), 0))
            plinth = rng.random() < 0.45
            if plinth:  # shop fronts on the ground floor: a plinth that sticks out
                f = b.surface("building", tint=rng.uniform(0.7, 1.2, 3))
                sp = centre - nrm * (depth / 2 - 0.15)
                b.box(sp, h, (length * 0.95, 0.7, 3.0), 0.0, "shopfront", f, (rng.uniform(0, 3), 0))
            front_c = centre - nrm * depth / 2
            if rng.random() < 0.75:
                # Pilasters between the window bays (the facade texture repeats every 3 m along u,
                # u = p . a_u + b_u with a_u = +-tangent on the front face): relief along the street.
                sigma = float(np.sign(tng @ np.array([-nrm[1], nrm[0]]))) or 1.0
                u0 = float(front_c @ (sigma * tng)) + uv[0]
                pw, pd = rng.uniform(0.3, 0.5), rng.uniform(0.12, 0.3)
                z0 = 3.0 if plinth else 0.0
                for k in range(int(np.floor((u0 - length / 2) / 3.0)) - 1, int(np.ceil((u0 + length / 2) / 3.0)) + 2):
                    x = (3.0 * k - u0) * sigma  # position along the tangent
                    if abs(x) > length / 2 - pw / 2:
                        continue
                    b.box(front_c + tng * x - nrm * pd / 2, h, (pw, pd, height - z0), z0, mat, bid, uv)
            if rng.random() < 0.5:  # string courses at every storey
                for zc in np.arange(3.0, height - 0.5, 3.0):
                    b.box(front_c - nrm * 0.06, h, (length, 0.12, 0.16), zc - 0.16, "concrete", bid)
            if rng.random() < 0.4:  # protruding bays on the upper floors
                for _ in range(int(rng.integers(1, 3))):
                    w = rng.uniform(2.0, 4.0)
                    off = rng.uniform(-length / 2 + w / 2, length / 2 - w / 2) if length > w + 0.5 else 0.0
                    bay = centre - nrm * (depth / 2 + 0.4) + tng * off
                    b.box(bay, h, (w, 0.9, height - 3.5), 3.2, mat, bid, uv)
            if setback > 1.3 and rng.random() < 0.5:  # a hedge in the front yard
                hedge = b.surface("hedge", tint=rng.uniform(0.8, 1.1, 3))
                b.box(front_c - nrm * (setback * 0.5), h, (length * rng.uniform(0.6, 0.95), 0.7, rng.uniform(0.8, 1.6)),
                      KERB_M, "foliage", hedge)
            counts["buildings"] += 1
            s += (length + (rng.uniform(0.0, 0.8) if rng.random() < 0.5 else 0.0)) * along


def _back_row(street: _Street, rng: np.random.Generator) -> None:
    """A second row of blocks behind the street (skyline, far structure)."""
    b, path, s_lo, s_hi, sidewalk_w, counts, clear_of_road = (
        street.b, street.path, street.s_lo, street.s_hi, street.sidewalk_w, street.counts, street.clear_of_road)
    for side in (-1, 1):
        s = s_lo + rng.uniform(0, 10)
        while s < s_hi:
            length, depth, height = rng.uniform(15.0, 35.0), rng.uniform(10.0, 20.0), rng.uniform(8.0, 32.0)
            d = ROAD_HALF_M + sidewalk_w[side] + rng.uniform(24.0, 34.0)
            sm = s + length / 2
            h = float(path.at(np.array([sm]))[1][0])
            centre = path.offset(np.array([sm]), side * (d + depth / 2))[0]
            nrm = side * np.array([-np.sin(h), np.cos(h)])
            tng = np.array([np.cos(h), np.sin(h)])
            corners = np.stack([centre + tng * length / 2 * i + nrm * depth / 2 * j for i in (-1, 0, 1) for j in (-1, 1)])
            if clear_of_road(corners, ROAD_HALF_M + sidewalk_w[side] + 15.0):
                mat = FACADE_MATERIALS[rng.integers(len(FACADE_MATERIALS))]
                b.box(centre, h, (length, depth, height), 0.0, mat, b.surface("building", tint=rng.uniform(0.7, 1.1, 3)),
                      (rng.uniform(0, 3.0), 0.0))
                counts["buildings"] += 1
            s += length + rng.uniform(0.0, 6.0)


def _parked_cars(street: _Street, rng: np.random.Generator) -> None:
    """Cars parked along both kerbs."""
    b, path, s_lo, s_hi, counts = street.b, street.path, street.s_lo, street.s_hi, street.counts
    car_colours = np.array([[0.9, 0.9, 0.92], [0.12, 0.12, 0.14], [0.55, 0.57, 0.6], [0.7, 0.1, 0.1],
                            [0.1, 0.2, 0.55], [0.2, 0.35, 0.25], [0.85, 0.75, 0.5]])
    for side in (-1, 1):
        for s0 in np.arange(s_lo + 3.0, s_hi - 3.0, 6.2):
            if rng.random() > 0.6:
                continue
            length = rng.uniform(3.9, 4.9)
            width = rng.uniform(1.7, 1.9)
            height = rng.uniform(1.4, 1.6)
            sm = s0 + rng.uniform(-0.5, 0.5)
            c = path.offset(np.array([sm]), side * (ROAD_HALF_M - 1.05))[0]
            h = path.at(np.array([sm]))[1][0] + (np.pi if side > 0 else 0.0) + rng.normal(0, 0.03)
            _car(b, rng, c, h, length, width, height, car_colours[rng.integers(len(car_colours))])
            counts["cars"] += 1


def _street_furniture(street: _Street, rng: np.random.Generator) -> None:
    """Street lamps, traffic signs, trees and sidewalk furniture, kept apart from each other."""
    b, path, s_lo, s_hi, sidewalk_w, counts = street.b, street.path, street.s_lo, street.s_hi, street.sidewalk_w, street.counts
    occupied: list[np.ndarray] = []

    def free(p: np.ndarray, r: float) -> bool:
        return all(np.linalg.norm(p - q) > r for q in occupied[-40:])

    for side in (-1, 1):
        for s0 in np.arange(s_lo + rng.uniform(0, 20), s_hi, rng.uniform(24.0, 34.0)):
            c = path.offset(np.array([s0]), side * (ROAD_HALF_M + 0.5))[0]
            h = path.at(np.array([s0]))[1][0]
            pid = b.surface("pole")
            height = rng.uniform(6.0, 8.0)
            b.cylinder(c, rng.uniform(0.08, 0.12), KERB_M, height, "metal", pid)
            arm = c - side * 0.9 * np.array([-np.sin(h), np.cos(h)])
            b.box(arm, h + np.pi / 2, (1.8, 0.1, 0.1), KERB_M + height - 0.1, "metal", pid)
            head = c - side * 1.7 * np.array([-np.sin(h), np.cos(h)])
            b.box(head, h, (0.6, 0.3, 0.18), KERB_M + height - 0.3, "metal", pid)
            occupied.append(c)
            counts["poles"] += 1
        for s0 in np.arange(s_lo + rng.uniform(0, 30), s_hi, rng.uniform(35.0, 55.0)):
            c = path.offset(np.array([s0]), side * (ROAD_HALF_M + 0.35))[0]
            if not free(c, 2.0):
                continue
            h = path.at(np.array([s0]))[1][0]
            sid = b.surface("sign", tint=rng.uniform(0.9, 1.05, 3))
            pole_h = rng.uniform(2.0, 2.5)
            b.cylinder(c, 0.035, KERB_M, pole_h + 0.4, "metal", sid, segments=8)
            # The plate's front face has normal -tangent: it faces the traffic of the right lane.
            face_yaw = h + np.pi / 2
            plate_c = np.asarray(c) - np.array([np.cos(h), np.sin(h)]) * 0.06
            zc = KERB_M + pole_h
            b.box(plate_c, face_yaw, (0.7, 0.03, 0.7), zc - 0.35, "sign", sid,
                  (_plate_u_offset(plate_c, face_yaw, 0.75), 0.375 - zc))
            occupied.append(c)
            counts["signs"] += 1
        s0 = s_lo + rng.uniform(0, 10)
        while s0 < s_hi:
            if rng.random() < 0.7:
                c = path.offset(np.array([s0]), side * (ROAD_HALF_M + sidewalk_w[side] - 0.9))[0]
                if free(c, 2.5):
                    _tree(b, rng, c)
                    occupied.append(c)
                    counts["trees"] += 1
            s0 += rng.uniform(6.0, 13.0)
        # street furniture on the sidewalk: bollard rows, utility cabinets, bins, benches
        s0 = s_lo + rng.uniform(0, 8)
        while s0 < s_hi:
            kind = rng.choice(["bollards", "cabinet", "bin", "bench"], p=[0.3, 0.25, 0.25, 0.2])
            h = float(path.at(np.array([s0]))[1][0])
            if kind == "bollards":
                fid = b.surface("bollard")
                for sb in np.arange(s0, s0 + rng.uniform(5.0, 14.0), rng.uniform(1.4, 2.4)):
                    c = path.offset(np.array([sb]), side * (ROAD_HALF_M + 0.3))[0]
                    if free(c, 0.8):
                        b.cylinder(c, 0.08, KERB_M, 0.9, "metal", fid, segments=8)
                counts["furniture"] = counts.get("furniture", 0) + 1
            else:
                c = path.offset(np.array([s0]), side * (ROAD_HALF_M + rng.uniform(0.5, sidewalk_w[side] - 0.5)))[0]
                if free(c, 1.5):
                    fid = b.surface(str(kind), tint=rng.uniform(0.6, 1.2, 3))
                    if kind == "cabinet":
                        b.box(c, h, (rng.uniform(0.5, 0.9), 0.4, rng.uniform(1.0, 1.5)), KERB_M, "metal", fid)
                    elif kind == "bin":
                        b.cylinder(c, 0.3, KERB_M, 1.0, "metal", fid, segments=10)
                    else:
                        b.box(c, h, (1.8, 0.5, 0.45), KERB_M, "wood", fid)
                        b.box(c + side * 0.22 * np.array([-np.sin(h), np.cos(h)]), h, (1.8, 0.06, 0.5), KERB_M + 0.45,
                              "wood", fid)
                    occupied.append(c)
                    counts["furniture"] = counts.get("furniture", 0) + 1
            s0 += rng.uniform(6.0, 18.0)


def _plate_u_offset(centre_xy, yaw: float, tile_m: float) -> float:
    """u offset that puts the middle of a sign plate at the middle of its texture tile.
    The plate's large faces have normal (-sin yaw, cos yaw), so their u axis is -(cos, sin)."""
    au = -np.array([np.cos(yaw), np.sin(yaw)])
    return float(tile_m / 2 - np.asarray(centre_xy) @ au)


def _car(b: MeshBuilder, rng: np.random.Generator, c, yaw: float, length: float, width: float,
         height: float, colour) -> None:
    cid = b.surface("car", tint=np.clip(np.asarray(colour) * rng.uniform(0.9, 1.1), 0.02, 1.2))
    L, H = length, height
    body_top = rng.uniform(0.85, 0.95)
    r = 0.33  # wheel radius
    body = np.array([[-L / 2, 0.25], [L / 2, 0.25], [L / 2, body_top - 0.15], [L / 2 - 0.25, body_top],
                     [-L / 2 + 0.1, body_top], [-L / 2, body_top - 0.1]])
    b.prism(body, width / 2, c, yaw, 0.0, "car_paint", cid)
    cab_rear = -L / 2 + rng.uniform(0.35, 0.8)
    cab_front = L / 2 - rng.uniform(1.0, 1.3)
    cab = np.array([[cab_rear, body_top], [cab_front, body_top], [cab_front - 0.65, H],
                    [cab_rear + 0.4, H]])
    b.prism(cab, width / 2 - 0.08, c, yaw, 0.0, "car_glass", cid)
    roof = np.array([[cab_rear + 0.45, H - 0.06], [cab_front - 0.7, H - 0.06], [cab_front - 0.72, H + 0.02],
                     [cab_rear + 0.47, H + 0.02]])
    b.prism(roof, width / 2 - 0.1, c, yaw, 0.0, "car_paint", cid)
    cs, sn = np.cos(yaw), np.sin(yaw)
    for fx in (-L / 2 + 0.8, L / 2 - 0.85):
        for fy in (-width / 2 + 0.12, width / 2 - 0.12):
            wc = np.array([c[0] + cs * fx - sn * fy, c[1] + sn * fx + cs * fy])
            _wheel(b, wc, yaw, r, 0.22, cid)


def _wheel(b: MeshBuilder, centre_xy, yaw: float, radius: float, width: float, surface: int, segments: int = 10) -> None:
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    px, pz = radius * np.cos(a), radius + radius * np.sin(a)
    profile = np.stack([px, pz], 1)
    b.prism(profile, width / 2, centre_xy, yaw, 0.0, "rubber", surface)


def _tree(b: MeshBuilder, rng: np.random.Generator, c) -> None:
    tid = b.surface("tree", tint=rng.uniform(0.85, 1.15, 3))
    trunk_h = rng.uniform(1.8, 3.0)
    b.cylinder(c, rng.uniform(0.12, 0.25), KERB_M, trunk_h + 0.6, "bark", tid, segments=8)
    rx = rng.uniform(1.4, 2.8)
    rz = rx * rng.uniform(0.8, 1.4)
    b.blob(rng, (c[0], c[1], KERB_M + trunk_h + rz * 0.85), (rx, rx * rng.uniform(0.85, 1.15), rz), "foliage", tid)


# ---- indoor ----------------------------------------------------------------------------------

WALL_T = 0.12
DOOR_W, DOOR_H = 0.9, 2.1


def _wall(b: MeshBuilder, rng, a0: float, a1: float, c: float, ceiling: float, doors: list[float],
          sid: int, side_into: float, axis: int) -> list[tuple[float, float]]:
    """Wall along ``axis`` (0: x, 1: y) at fixed other coordinate ``c``, with door openings
    (a frame, a lintel, and a door leaf either closed or swung open)."""

    def put(lo_a, hi_a, z0, z1, material, surf, inset=0.0):
        t = WALL_T / 2 + inset
        if axis == 0:
            b.aabb((lo_a, c - t, z0), (hi_a, c + t, z1), material, surf)
        else:
            b.aabb((c - t, lo_a, z0), (c + t, hi_a, z1), material, surf)

    cuts = sorted(doors)
    pos = a0
    for dc in cuts:
        lo, hi = dc - DOOR_W / 2, dc + DOOR_W / 2
        if lo - pos > 0.01:
            put(pos, lo, 0.0, ceiling, "wall_paint", sid)
        put(lo, hi, DOOR_H, ceiling, "wall_paint", sid)  # lintel
        fid = b.surface("door_frame")
        put(lo - 0.06, lo, 0.0, DOOR_H + 0.06, "door_frame", fid, inset=0.02)
        put(hi, hi + 0.06, 0.0, DOOR_H + 0.06, "door_frame", fid, inset=0.02)
        put(lo, hi, DOOR_H, DOOR_H + 0.06, "door_frame", fid, inset=0.02)
        did = b.surface("door", tint=rng.uniform(0.7, 1.15, 3))
        if rng.random() < 0.4:  # closed, slightly recessed
            t = 0.02
            if axis == 0:
                b.aabb((lo, c - t, 0.01), (hi, c + t, DOOR_H - 0.01), "wood", did)
            else:
                b.aabb((c - t, lo, 0.01), (c + t, hi, DOOR_H - 0.01), "wood", did)
        else:  # swung open about the hinge at ``lo``
            ang = rng.uniform(np.deg2rad(60), np.deg2rad(105))
            hinge_a = lo + 0.02
            w = DOOR_W - 0.04
            if axis == 0:
                dx, dy = np.cos(ang), side_into * np.sin(ang)
                cx, cy = hinge_a + dx * w / 2, c + dy * w / 2
                yaw = np.arctan2(dy, dx)
            else:
                dx, dy = side_into * np.sin(ang), np.cos(ang)
                cx, cy = c + dx * w / 2, hinge_a + dy * w / 2
                yaw = np.arctan2(dy, dx)
            b.box((cx, cy), yaw, (w, 0.04, DOOR_H - 0.02), 0.01, "wood", did)
        pos = hi
    if a1 - pos > 0.01:
        put(pos, a1, 0.0, ceiling, "wall_paint", sid)
    return [(d - DOOR_W / 2 - 0.1, d + DOOR_W / 2 + 0.1) for d in cuts]


def _door_positions(rng, a0: float, a1: float, spacing=(3.0, 6.0), margin: float = 1.0) -> list[float]:
    out = []
    a = a0 + margin + rng.uniform(0.3, 2.0)
    while a < a1 - margin:
        out.append(float(a))
        a += rng.uniform(*spacing)
    return out


def _furniture(b: MeshBuilder, rng, lo_xy, hi_xy, count: int) -> int:
    """Random furniture (tables, shelves, cabinets, sofas, chairs, plants) in a room rectangle."""
    placed = 0
    for _ in range(count):
        kind = rng.choice(["table", "shelf", "cabinet", "sofa", "chair", "plant", "boxes"])
        x = rng.uniform(lo_xy[0] + 0.6, hi_xy[0] - 0.6)
        y = rng.uniform(lo_xy[1] + 0.6, hi_xy[1] - 0.6)
        yaw = float(rng.choice([0.0, np.pi / 2])) + rng.normal(0, 0.05)
        _furniture_item(b, rng, kind, (x, y), yaw)
        placed += 1
    return placed


def _furniture_item(b: MeshBuilder, rng, kind: str, c, yaw: float) -> None:
    cs, sn = np.cos(yaw), np.sin(yaw)

    def local(dx, dy):
        return (c[0] + cs * dx - sn * dy, c[1] + sn * dx + cs * dy)

    sid = b.surface(kind, tint=rng.uniform(0.6, 1.2, 3))
    if kind == "table":
        L, W, H = rng.uniform(1.0, 1.8), rng.uniform(0.6, 0.9), 0.74
        b.box(c, yaw, (L, W, 0.04), H - 0.04, "wood", sid)
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.box(local(sx * (L / 2 - 0.05), sy * (W / 2 - 0.05)), yaw, (0.05, 0.05, H - 0.04), 0.0, "metal", sid)
    elif kind == "shelf":
        L, W, H = rng.uniform(0.8, 1.6), 0.35, rng.uniform(1.6, 2.1)
        for sy in (-1, 1):
            b.box(local(0, sy * (L / 2 - 0.01)), yaw + np.pi / 2, (0.02, W, H), 0.0, "wood", sid)
        for z in np.linspace(0.05, H - 0.02, 5):
            b.box(c, yaw + np.pi / 2, (L, W, 0.02), z, "wood", sid)
        for z in np.linspace(0.07, H - 0.4, 4):  # books
            b.box(local(0, rng.uniform(-0.2, 0.2) * L), yaw + np.pi / 2, (L * 0.5, W * 0.8, 0.25), z, "poster", sid)
    elif kind == "cabinet":
        b.box(c, yaw, (rng.uniform(0.5, 1.2), 0.5, rng.uniform(0.8, 1.9)), 0.0, "metal", sid)
    elif kind == "sofa":
        L = rng.uniform(1.6, 2.2)
        b.box(c, yaw, (L, 0.85, 0.42), 0.0, "fabric", sid)
        b.box(local(0, -0.35), yaw, (L, 0.18, 0.85), 0.0, "fabric", sid)
    elif kind == "chair":
        b.box(c, yaw, (0.45, 0.45, 0.04), 0.44, "wood", sid)
        b.box(local(0, -0.2), yaw, (0.45, 0.04, 0.5), 0.48, "wood", sid)
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.box(local(sx * 0.19, sy * 0.19), yaw, (0.03, 0.03, 0.44), 0.0, "metal", sid)
    elif kind == "plant":
        b.cylinder(c, 0.22, 0.0, 0.45, "concrete", sid)
        b.blob(rng, (c[0], c[1], 0.45 + 0.45), (0.4, 0.4, 0.55), "foliage", sid, jitter=0.25)
    else:  # a stack of boxes
        z = 0.0
        for _ in range(int(rng.integers(1, 4))):
            h = rng.uniform(0.3, 0.6)
            b.box(local(rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1)), yaw + rng.normal(0, 0.2),
                  (rng.uniform(0.4, 0.8), rng.uniform(0.4, 0.8), h), z, "wood", sid)
            z += h


_WALL_FIXTURES = ("pilaster", "radiator", "notice_board", "wall_cabinet", "wall_shelf", "bench", "desk",
                  "lockers", "cabinet", "plant", "boxes", "chair")
_WALL_FIXTURE_P = (0.24, 0.10, 0.12, 0.11, 0.07, 0.08, 0.07, 0.05, 0.05, 0.04, 0.04, 0.03)
_FIXTURE_LENGTH_M = {"pilaster": (0.3, 0.5), "radiator": (0.8, 1.8), "notice_board": (0.6, 1.4),
                     "wall_cabinet": (0.4, 1.0), "wall_shelf": (0.8, 1.6), "bench": (1.2, 2.0), "desk": (1.0, 1.6)}
"""Length along the wall (m) of each fixture kind; lockers come in 0.45 m units, furniture takes 0.8 m."""
_CABINET_TINTS = np.array([[1.45, 0.42, 0.38], [0.55, 1.1, 0.65], [1.4, 1.4, 1.36], [1.0, 1.0, 1.0]])


def _wall_fixture(b: MeshBuilder, rng, kind: str, a: float, face: float, toward: float, axis: int,
                  ceiling: float, doors: list[float], a_min: float, a_max: float) -> float:
    """One fixture against a corridor wall, starting at ``a`` along the wall (``axis`` 0: x,
    1: y) whose corridor-side face is at ``face``, the corridor lying in direction ``toward``
    (+-1). Returns its length along the wall, or 0.0 if it would block a door (nothing built).

    Horizontal faces stay clear of the band around the planar laser (1.1-1.3 m), so the laser
    extracted from the 3D scan sees the same surfaces as the simulated one. Desk and bench tops
    (below the LiDAR) and cabinet undersides (above it) lie inside the odometry's height crop."""
    def put(lo_a, hi_a, d0, d1, z0, z1, material, sid, uv=(0.0, 0.0)):
        e0, e1 = sorted((face + toward * d0, face + toward * d1))
        if axis == 0:
            b.aabb((lo_a, e0, z0), (hi_a, e1, z1), material, sid, uv)
        else:
            b.aabb((e0, lo_a, z0), (e1, hi_a, z1), material, sid, uv)

    if kind == "lockers":
        w = 0.45 * int(rng.integers(2, 6))
    elif kind in _FIXTURE_LENGTH_M:
        w = float(rng.uniform(*_FIXTURE_LENGTH_M[kind]))
    else:
        w = 0.8
    lo, hi = a, a + w
    if hi > a_max or lo < a_min or any(lo - 0.15 < d + DOOR_W / 2 and d - DOOR_W / 2 < hi + 0.15 for d in doors):
        return 0.0
    if kind in ("cabinet", "plant", "boxes", "chair"):  # free-standing, 35 cm out from the wall
        mid = 0.5 * (lo + hi)
        xy = (mid, face + toward * 0.35) if axis == 0 else (face + toward * 0.35, mid)
        _furniture_item(b, rng, kind, xy, 0.0 if axis == 0 else np.pi / 2)
        return float(w)
    grey = rng.uniform(0.85, 1.1) * np.ones(3)
    if kind in ("pilaster", "radiator", "wall_shelf", "bench", "desk"):  # plain concrete, paint, wood
        tint = grey * rng.uniform(0.95, 1.05, 3)
    elif kind == "wall_cabinet":  # a red fire-hose, a green first-aid or a white or grey cabinet
        tint = _CABINET_TINTS[int(rng.integers(len(_CABINET_TINTS)))] * grey
    else:
        tint = rng.uniform(0.7, 1.15, 3)
    sid = b.surface(kind, tint=tint)
    if kind == "pilaster":
        put(lo, hi, 0.0, rng.uniform(0.12, 0.3), 0.0, ceiling, "concrete", sid)
    elif kind == "radiator":  # seen by the lower beams
        put(lo, hi, 0.0, rng.uniform(0.08, 0.14), 0.15, rng.uniform(0.6, 0.9), "metal", sid)
    elif kind == "notice_board":  # a wooden frame with the pinned-up sheets 5 mm proud of it
        z0 = rng.uniform(0.9, 1.0)
        hgt = rng.uniform(0.5, 0.9)
        put(lo, hi, 0.0, 0.03, z0, z0 + hgt, "wood", sid)
        put(lo + 0.04, hi - 0.04, 0.0, 0.035, z0 + 0.04, z0 + hgt - 0.04, "poster", sid, (rng.uniform(0, 1), -z0))
    elif kind == "wall_cabinet":  # fire-hose, first-aid or electrical cabinet
        z0 = rng.uniform(0.9, 1.0)
        put(lo, hi, 0.0, rng.uniform(0.18, 0.35), z0, min(z0 + rng.uniform(0.4, 0.8), ceiling - 0.3),
            str(rng.choice(["metal", "wood"])), sid)
    elif kind == "wall_shelf":  # a board on two brackets with boxes and files on it
        z = rng.uniform(1.55, 1.9)  # brackets 20 cm below: clear of the laser band
        dep = rng.uniform(0.25, 0.32)
        put(lo, hi, 0.0, dep, z, z + 0.03, "wood", sid)
        for e in (lo + 0.1, hi - 0.13):
            put(e, e + 0.03, 0.0, dep - 0.03, z - 0.2, z, "metal", sid)
        x = lo + rng.uniform(0.0, 0.2)
        while x < hi - 0.25:
            bw = rng.uniform(0.15, 0.4)
            put(x, min(x + bw, hi), 0.02, dep - rng.uniform(0.02, 0.08), z + 0.03, z + 0.03 + rng.uniform(0.15, 0.35),
                "poster", sid, (rng.uniform(0, 1), 0.0))
            x += bw + rng.uniform(0.05, 0.3)
    elif kind == "bench":  # a seat on two end supports
        dep = rng.uniform(0.38, 0.45)
        put(lo, hi, 0.02, dep, 0.40, 0.46, "wood", sid)
        for e in (lo + 0.05, hi - 0.1):
            put(e, e + 0.05, 0.04, dep - 0.02, 0.0, 0.40, "metal", sid)
    elif kind == "desk":  # a desk top on two side panels, against the wall
        dep, top = rng.uniform(0.55, 0.7), rng.uniform(0.72, 0.84)
        put(lo, hi, 0.0, dep, top - 0.04, top, "wood", sid)
        for e in (lo, hi - 0.04):
            put(e, e + 0.04, 0.0, dep, 0.0, top - 0.04, "wood", sid)
    else:  # a bank of lockers on a plinth
        hgt = rng.uniform(1.7, 1.95)
        put(lo, hi, 0.0, 0.45, 0.1, hgt, "metal", sid)
        put(lo + 0.02, hi - 0.02, 0.0, 0.42, 0.0, 0.1, "rubber", sid)
    return float(w)


def build_indoor(rng: np.random.Generator, num_frames: int, dt: float, *, speed_mps: float = 1.0) -> Scene:
    """One floor of a building: a corridor loop around a block of rooms, rooms outside it, a
    pillared hall on one side; doors (open and closed) with frames, furnished rooms; along the
    corridors pilasters, radiators, notice boards, wall cabinets and shelves, benches, desks and
    lockers, downstand beams and service bulkheads under the ceiling. The robot drives around
    the loop (repeating it for long sequences)."""
    c = rng.uniform(2.4, 3.0)  # corridor width
    Lx = rng.uniform(26.0, 36.0)  # outer corridor boundary [0, Lx] x [0, Ly]
    Ly = rng.uniform(16.0, 22.0)
    hall = rng.uniform(5.0, 8.0)  # extra width of the top corridor (the hall)
    room_d = rng.uniform(4.0, 6.0)  # depth of the outer rooms
    ceiling = rng.uniform(2.7, 3.1)
    b = MeshBuilder()
    X0, X1, Y0, Y1 = -room_d, Lx + room_d, -room_d, Ly + hall + room_d
    floor = b.surface("floor")
    b.add([[X0, Y0, 0], [X1, Y0, 0], [X1, Y1, 0], [X0, Y1, 0]], [[0, 1, 2], [0, 2, 3]], "floor", floor)
    ceil = b.surface("ceiling")
    b.add([[X0, Y0, ceiling], [X1, Y0, ceiling], [X1, Y1, ceiling], [X0, Y1, ceiling]], [[0, 2, 1], [0, 3, 2]], "ceiling", ceil)
    counts = {"doors": 0, "pillars": 0, "furniture": 0, "rooms": 0}

    # exterior walls
    for (lo, hi) in [((X0 - WALL_T, Y0 - WALL_T, 0), (X1 + WALL_T, Y0, ceiling)),
                     ((X0 - WALL_T, Y1, 0), (X1 + WALL_T, Y1 + WALL_T, ceiling)),
                     ((X0 - WALL_T, Y0, 0), (X0, Y1, ceiling)), ((X1, Y0, 0), (X1 + WALL_T, Y1, ceiling))]:
        b.aabb(lo, hi, "wall_paint", b.surface("wall"))

    # Inner block [c, Lx - c] x [c, Ly - c], its walls have doors into inner rooms.
    ix0, ix1, iy0, iy1 = c, Lx - c, c, Ly - c
    Ytop = Ly + hall  # outer boundary of the hall
    door_sets = []
    # bottom inner wall (y = iy0), doors open into +y (inner rooms)
    for (a0, a1, cc, axis, into, outer) in [
        (ix0, ix1, iy0, 0, +1, False), (ix0, ix1, iy1, 0, -1, False),
        (iy0, iy1, ix0, 1, +1, False), (iy0, iy1, ix1, 1, -1, False),
        (0.0, Lx, 0.0, 0, -1, True), (0.0, Lx, Ytop, 0, +1, True),
        (0.0, Ytop, 0.0, 1, -1, True), (0.0, Ytop, Lx, 1, +1, True),
    ]:
        doors = _door_positions(rng, a0, a1)
        sid = b.surface("wall")
        _wall(b, rng, a0, a1, cc, ceiling, doors, sid, into, axis)
        counts["doors"] += len(doors)
        door_sets.append((a0, a1, cc, axis, into, outer, doors))
        # partition walls between the doors (rooms), perpendicular to this wall
        depth = (iy1 - iy0) / 2 if (not outer and axis == 0) else ((ix1 - ix0) / 2 if not outer else room_d)
        if not outer and axis == 1:
            depth = min(depth, (iy1 - iy0) / 2)
        for k in range(len(doors) - 1):
            m = 0.5 * (doors[k] + doors[k + 1])
            if axis == 0:
                b.aabb((m - WALL_T / 2, min(cc, cc + into * depth), 0), (m + WALL_T / 2, max(cc, cc + into * depth), ceiling),
                       "wall_paint", b.surface("wall"))
            else:
                b.aabb((min(cc, cc + into * depth), m - WALL_T / 2, 0), (max(cc, cc + into * depth), m + WALL_T / 2, ceiling),
                       "wall_paint", b.surface("wall"))
            counts["rooms"] += 1
        # furniture in the rooms behind this wall
        for k, dpos in enumerate(doors):
            lo_a = doors[k - 1] if k > 0 else a0
            hi_a = doors[k + 1] if k + 1 < len(doors) else a1
            lo_a, hi_a = 0.5 * (lo_a + dpos) if k > 0 else a0, 0.5 * (hi_a + dpos) if k + 1 < len(doors) else a1
            d0, d1 = sorted((cc + into * 0.3, cc + into * (depth - 0.3)))
            if hi_a - lo_a < 1.5 or d1 - d0 < 1.5:
                continue
            lo_xy, hi_xy = ((lo_a, d0), (hi_a, d1)) if axis == 0 else ((d0, lo_a), (d1, hi_a))
            counts["furniture"] += _furniture(b, rng, lo_xy, hi_xy, int(rng.integers(1, 4)))
    # inner spine wall splitting the inner block along x
    b.aabb((ix0, (iy0 + iy1) / 2 - WALL_T / 2, 0), (ix1, (iy0 + iy1) / 2 + WALL_T / 2, ceiling), "wall_paint", b.surface("wall"))

    # Fixtures along the corridor walls, at irregular spacing and never across a door: pilasters,
    # radiators, notice boards, wall cabinets and shelves, benches, desks, lockers, furniture.
    # Besides furnishing the corridor, they give LiDAR odometry structure to hold on to: the
    # walls a 16-beam LiDAR sees (floor and ceiling are cut before registration) do not fix
    # the height, so the fixtures add horizontal faces (tops, undersides) and faces across
    # the corridor at irregular places.
    for (a0, a1, cc, axis, into, outer, doors) in door_sets:
        toward = -into
        face = cc + toward * (WALL_T / 2)
        a = a0 + rng.uniform(1.0, 2.5)
        while a < a1 - 1.5:
            kind = rng.choice(_WALL_FIXTURES, p=_WALL_FIXTURE_P)
            w = _wall_fixture(b, rng, str(kind), a, face, toward, axis, ceiling, doors, a0 + 1.0, a1 - 1.0)
            if w > 0:
                counts["pillars" if kind == "pilaster" else "furniture"] += 1
            a += w + rng.uniform(0.5, 2.2)

    # ceiling beams across the corridors (downstand beams, irregularly spaced), service bulkheads
    # along one wall of each corridor in sections, and lamps along the corridor centre
    corridors = [((0.0, 0.0), (Lx, c), 0), ((0.0, Ly - c), (Lx, Ytop), 0),
                 ((0.0, c), (c, Ly - c), 1), ((Lx - c, c), (Lx, Ly - c), 1)]
    for lo, hi, axis in corridors:
        a0, a1 = (lo[axis], hi[axis])
        a = a0 + rng.uniform(1.0, 3.0)
        while a < a1 - 0.5:
            depth, bw = rng.uniform(0.45, 0.7), rng.uniform(0.2, 0.4)
            bid = b.surface("beam")
            if axis == 0:
                b.aabb((a - bw / 2, lo[1], ceiling - depth), (a + bw / 2, hi[1], ceiling), "concrete", bid)
            else:
                b.aabb((lo[0], a - bw / 2, ceiling - depth), (hi[0], a + bw / 2, ceiling), "concrete", bid)
            a += rng.uniform(2.0, 4.5)
        side_lo = bool(rng.random() < 0.5)  # bulkheads against the low-coordinate wall or the other
        wall_c = lo[1 - axis] if side_lo else hi[1 - axis]
        inward = 1.0 if side_lo else -1.0
        a = a0 + c + rng.uniform(0.0, 2.0)  # not across the junctions at the corridor ends
        while a < a1 - c - 1.0:
            length = min(rng.uniform(2.0, 6.0), a1 - c - a)
            width, depth = rng.uniform(0.35, 0.6), rng.uniform(0.35, 0.55)
            e0, e1 = sorted((wall_c + inward * WALL_T / 2, wall_c + inward * (WALL_T / 2 + width)))
            kid = b.surface("bulkhead")
            if axis == 0:
                b.aabb((a, e0, ceiling - depth), (a + length, e1, ceiling), "wall_paint", kid)
            else:
                b.aabb((e0, a, ceiling - depth), (e1, a + length, ceiling), "wall_paint", kid)
            a += length + rng.uniform(1.0, 4.0)
        mid = 0.5 * (lo[1 - axis] + hi[1 - axis])  # lamps along the corridor centre
        for a in np.arange(a0 + rng.uniform(0.5, 2.0), a1 - 0.5, rng.uniform(2.0, 3.0)):
            lid = b.surface("lamp")
            if axis == 0:
                b.aabb((a - 0.6, mid - 0.15, ceiling - 0.08), (a + 0.6, mid + 0.15, ceiling - 0.02), "door_frame", lid)
            else:
                b.aabb((mid - 0.15, a - 0.6, ceiling - 0.08), (mid + 0.15, a + 0.6, ceiling - 0.02), "door_frame", lid)

    # the hall: free-standing pillars and benches in the widened top corridor
    yp = Ly + hall * rng.uniform(0.45, 0.65)
    for x in np.arange(rng.uniform(2.0, 4.0), Lx - 1.5, rng.uniform(3.5, 5.0)):
        pid = b.surface("pillar")
        if rng.random() < 0.5:
            b.cylinder((x, yp), 0.3, 0.0, ceiling, "concrete", pid, segments=12)
        else:
            b.box((x, yp), 0.0, (0.5, 0.5, ceiling), 0.0, "concrete", pid)
        counts["pillars"] += 1
        if rng.random() < 0.4:
            _furniture_item(b, rng, rng.choice(["sofa", "plant", "table"]), (x + 1.6, yp + rng.uniform(-0.8, 0.8)), 0.0)
            counts["furniture"] += 1
    mesh = b.build()

    # -- trajectory: the corridor loop's centre line, corners rounded, counter-clockwise --------
    r = min(c / 2 - 0.05, 1.0)
    side_x, side_y = Lx - c - 2 * r, Ly - c - 2 * r
    ds = 0.01
    n_arc = int(round(np.pi / 2 * r / ds))
    corner = np.full(n_arc, (np.pi / 2) / (n_arc * ds))  # exactly a quarter turn
    kap = np.concatenate([np.zeros(int(round(side_x / 2 / ds)))] +
                         [np.r_[corner, np.zeros(int(round(L / ds)))] for L in (side_y, side_x, side_y)] +
                         [corner, np.zeros(int(round(side_x / 2 / ds)) + 1)])
    win = int(round(1.0 / ds))  # smooth curvature over 1 m: continuous heading rate
    kap = np.convolve(kap, np.ones(win) / win, mode="same")
    # Start in the middle of the hall side (pillars, benches: the most structure), heading -x.
    path = Path2D.from_curvature(kap, ds, xy0=(Lx / 2, Ly - c / 2), heading0=np.pi)
    # Close the loop exactly (the discretised side lengths leave a few millimetres).
    path.xy -= np.outer(path.s / path.s[-1], path.xy[-1] - path.xy[0])
    perimeter = float(path.s[-1])

    def speed(s: float, t: float) -> float:
        k = abs(float(path.curvature_at((s + 0.3) % perimeter)))
        return speed_mps / (1.0 + 0.8 * k)

    s_frames = integrate_speed(speed, 0.0, num_frames, dt)
    laps = np.floor(s_frames / perimeter)
    xy, yaw = path.at(s_frames % perimeter)
    yaw = yaw + 2 * np.pi * laps
    poses = np.stack([_pose(p, y) for p, y in zip(xy, yaw)])
    info = {"path_length_m": float(s_frames[-1]), "corridor_width_m": float(c), "ceiling_m": float(ceiling),
            **counts, "num_triangles": mesh.num_triangles, "num_surfaces": len(mesh.surfaces)}
    return Scene(mesh=mesh, poses_world_base=poses, lighting="indoor", info=info)
