"""The transform tree of a bag (``/tf_static`` and ``/tf``), and lookups in it.

Edges are ``T_parent_child`` (4x4, float64), as tf stores them: a point in the child frame maps
to the parent frame by ``p_parent = T_parent_child @ p_child``. A static edge holds at all times;
a dynamic edge holds the samples of ``/tf`` (odometry ``odom -> base_link``, localisation ``map ->
odom``) and is interpolated between them (translation linearly, rotation by slerp), never
extrapolated beyond ``max_extrapolation_ns``. A lookup walks the tree either way along its edges,
so ``lookup("base_link", "camera")`` works whether tf stores ``base_link -> camera`` or the reverse.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

WORLD_FRAMES = ("map", "odom")
"""Frames whose transform to the base frame, where tf has it, is the platform's pose (REP-105:
``map`` is the globally consistent frame, ``odom`` the locally smooth one)."""


@dataclass
class DynamicEdge:
    """The samples of one ``/tf`` edge, in time order."""

    stamps_ns: np.ndarray
    """(n,) int64 header stamps."""
    T: np.ndarray
    """(n, 4, 4) float64 ``T_parent_child`` at each stamp."""

    def at(self, t_ns: int, max_extrapolation_ns: int) -> np.ndarray | None:
        """``T_parent_child`` at ``t_ns`` (interpolated), or None outside the samples by more than
        ``max_extrapolation_ns`` (then the nearest sample is used within that margin)."""
        T, ok = self.at_many(np.array([t_ns], np.int64), max_extrapolation_ns)
        return T[0] if ok[0] else None

    def at_many(self, t_ns: np.ndarray, max_extrapolation_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """``(T (n, 4, 4), ok (n,) bool)`` at each of ``t_ns``: interpolated between the samples
        around it (translation linearly, rotation by slerp: ``R_a exp(w log(R_a^T R_b))``), the
        nearest sample within ``max_extrapolation_ns`` outside them; ``ok`` False (identity) beyond."""
        from scipy.spatial.transform import Rotation

        s, t = self.stamps_ns, np.asarray(t_ns, np.int64)
        out = np.tile(np.eye(4), (len(t), 1, 1))
        if len(s) == 0:
            return out, np.zeros(len(t), bool)
        ok = (t >= s[0] - max_extrapolation_ns) & (t <= s[-1] + max_extrapolation_ns)
        j = np.clip(np.searchsorted(s, t), 1, max(len(s) - 1, 1))
        a, b = np.maximum(j - 1, 0), np.minimum(j, len(s) - 1)
        span = (s[b] - s[a]).astype(np.float64)
        w = np.clip(np.divide((t - s[a]).astype(np.float64), span, out=np.zeros(len(t)), where=span > 0), 0.0, 1.0)
        Ra, Rb = Rotation.from_matrix(self.T[a, :3, :3]), Rotation.from_matrix(self.T[b, :3, :3])
        rot = Ra * Rotation.from_rotvec((Ra.inv() * Rb).as_rotvec() * w[:, None])
        out[:, :3, :3] = rot.as_matrix()
        out[:, :3, 3] = (1.0 - w)[:, None] * self.T[a, :3, 3] + w[:, None] * self.T[b, :3, 3]
        return out, ok


@dataclass
class TransformTree:
    """Static and dynamic edges, keyed ``(parent, child)``."""

    static: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    dynamic: dict[tuple[str, str], DynamicEdge] = field(default_factory=dict)

    @property
    def frames(self) -> set[str]:
        return {f for edge in (*self.static, *self.dynamic) for f in edge}

    def _neighbours(self, frame: str, *, static_only: bool) -> list[tuple[str, str, str, bool]]:
        """(next frame, parent, child, forward) for the edges at ``frame``."""
        out = []
        edges = list(self.static) + ([] if static_only else list(self.dynamic))
        for parent, child in edges:
            if parent == frame:
                out.append((child, parent, child, True))
            elif child == frame:
                out.append((parent, parent, child, False))
        return out

    def path(self, target: str, source: str, *, static_only: bool = False) -> list[tuple[str, str, bool]] | None:
        """The edges ``(parent, child, forward)`` from ``target`` to ``source`` (breadth first), or None."""
        if target == source:
            return []
        seen = {target}
        todo: deque[tuple[str, list]] = deque([(target, [])])
        while todo:
            frame, edges = todo.popleft()
            for nxt, parent, child, fwd in self._neighbours(frame, static_only=static_only):
                if nxt in seen:
                    continue
                way = edges + [(parent, child, fwd)]
                if nxt == source:
                    return way
                seen.add(nxt)
                todo.append((nxt, way))
        return None

    def is_static_path(self, target: str, source: str) -> bool:
        return self.path(target, source, static_only=True) is not None

    def lookup_many(self, target: str, source: str, t_ns: np.ndarray, *,
                    max_extrapolation_ns: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
        """``(T_target_source (n, 4, 4), ok (n,) bool)`` at each stamp (one path, vectorised), or
        None when tf does not connect the frames; ``ok`` False where a dynamic edge has no sample near."""
        way = self.path(target, source)
        if way is None:
            return None
        t = np.asarray(t_ns, np.int64)
        T = np.tile(np.eye(4), (len(t), 1, 1))
        ok = np.ones(len(t), bool)
        for parent, child, fwd in way:
            if (parent, child) in self.static:
                E = np.broadcast_to(self.static[(parent, child)], T.shape)
            else:
                E, good = self.dynamic[(parent, child)].at_many(t, max_extrapolation_ns)
                ok &= good
            T = T @ (E if fwd else np.linalg.inv(E))
        return T, ok

    def lookup(self, target: str, source: str, t_ns: int | None = None, *,
               max_extrapolation_ns: int = 0) -> np.ndarray | None:
        """``T_target_source`` (4, 4) float64, or None when tf does not connect the two frames (or a
        dynamic edge on the way has no sample near ``t_ns``; ``t_ns`` None uses static edges only)."""
        way = self.path(target, source, static_only=t_ns is None)
        if way is None:
            return None
        T = np.eye(4)
        for parent, child, fwd in way:
            if (parent, child) in self.static:
                E = self.static[(parent, child)]
            else:
                E = self.dynamic[(parent, child)].at(int(t_ns), max_extrapolation_ns)
                if E is None:
                    return None
            T = T @ (E if fwd else np.linalg.inv(E))
        return T

    _pending: dict[tuple[str, str], tuple[list[int], list[np.ndarray]]] = field(default_factory=dict)

    def add(self, parent: str, child: str, stamp_ns: int, T: np.ndarray, *, static: bool) -> None:
        """Record one transform (a later static one for the same edge replaces the earlier); dynamic
        samples are collected and become edges in :meth:`finish`."""
        if static:
            self.static[(parent, child)] = np.asarray(T, dtype=np.float64)
        else:
            stamps, mats = self._pending.setdefault((parent, child), ([], []))
            stamps.append(int(stamp_ns))
            mats.append(np.asarray(T, dtype=np.float64))

    def finish(self) -> None:
        """Turn the collected ``/tf`` samples into edges, sorted by stamp (bags store them in arrival order)."""
        for key, (stamps, mats) in self._pending.items():
            s = np.asarray(stamps, np.int64)
            order = np.argsort(s, kind="stable")
            self.dynamic[key] = DynamicEdge(s[order], np.stack(mats)[order])
        self._pending.clear()

    # ---- storage in the index cache ---------------------------------------------------------

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat arrays for ``np.savez`` (:meth:`from_arrays` reads them back)."""
        s_names = np.array([f"{p}\n{c}" for p, c in self.static], dtype=str)
        s_T = np.stack(list(self.static.values())) if self.static else np.zeros((0, 4, 4))
        d_keys = list(self.dynamic)
        d_names = np.array([f"{p}\n{c}" for p, c in d_keys], dtype=str)
        d_len = np.array([len(self.dynamic[k].stamps_ns) for k in d_keys], dtype=np.int64)
        d_stamps = np.concatenate([self.dynamic[k].stamps_ns for k in d_keys]) if d_keys else np.zeros(0, np.int64)
        d_T = np.concatenate([self.dynamic[k].T for k in d_keys]) if d_keys else np.zeros((0, 4, 4))
        return {"tf_static_names": s_names, "tf_static_T": s_T, "tf_dynamic_names": d_names,
                "tf_dynamic_len": d_len, "tf_dynamic_stamps": d_stamps, "tf_dynamic_T": d_T}

    @classmethod
    def from_arrays(cls, a) -> "TransformTree":
        tree = cls()
        for name, T in zip(a["tf_static_names"], a["tf_static_T"]):
            p, c = str(name).split("\n")
            tree.static[(p, c)] = np.asarray(T, dtype=np.float64)
        start = 0
        for name, n in zip(a["tf_dynamic_names"], a["tf_dynamic_len"]):
            p, c = str(name).split("\n")
            stop = start + int(n)
            tree.dynamic[(p, c)] = DynamicEdge(np.asarray(a["tf_dynamic_stamps"][start:stop], np.int64),
                                               np.asarray(a["tf_dynamic_T"][start:stop], np.float64))
            start = stop
        return tree
