"""Trajectory accuracy: KITTI-style drift over fixed path lengths (the odometry devkit) and ATE.

Poses are (N, 4, 4) float64 ``T_world_velo``; lengths in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..geometry import invert_T

KITTI_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
"""The KITTI devkit's segment lengths."""
SHORT_LENGTHS_M = (5.0, 10.0, 20.0, 30.0, 40.0, 50.0)
"""Segment lengths for trajectories too short for KITTI's."""


def _angle_rad(R: np.ndarray) -> float:
    """Rotation angle of R, accurate near 0 (``arccos`` of the trace loses half the digits there)."""
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(math.atan2(0.5 * np.linalg.norm(v), 0.5 * (np.trace(R) - 1.0)))


def path_distances_m(poses: np.ndarray) -> np.ndarray:
    """(N,) cumulative distance travelled along the trajectory (KITTI devkit ``trajectoryDistances``)."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.r_[0.0, np.cumsum(steps)]


def default_segment_lengths(poses_gt: np.ndarray) -> tuple[float, ...]:
    """KITTI's 100..800 m when the trajectory is long enough, else the 5..50 m lengths that fit."""
    total = path_distances_m(poses_gt)[-1]
    if total > KITTI_LENGTHS_M[-1]:
        return KITTI_LENGTHS_M
    fit = tuple(L for L in SHORT_LENGTHS_M if L < total)
    if fit:
        return fit
    return (round(total / 2.0, 3),) if total > 0.5 else ()


@dataclass
class DriftErrors:
    """KITTI devkit drift over fixed path lengths (``evaluate_odometry.cpp``)."""

    trans_err_pct: float | None
    """Mean translational error over all segments, percent of the segment length."""
    rot_err_deg_per_m: float | None
    """Mean rotational error over all segments, degrees per metre."""
    lengths_m: tuple[float, ...] = ()
    """Segment lengths used."""
    num_segments: int = 0
    step_frames: int = 1
    """First frames were taken every ``step_frames`` frames (the devkit uses 10)."""
    per_length: dict = field(default_factory=dict)
    """length -> (trans %, rot deg/m, segments)."""


def _runs(n: int, runs: list[tuple[int, int]] | None) -> list[tuple[int, int]]:
    return [(0, n)] if not runs else [(int(a), int(b)) for a, b in runs]


def kitti_drift(poses_gt: np.ndarray, poses_est: np.ndarray, lengths_m: tuple[float, ...] | None = None,
                *, step_frames: int = 1, runs: list[tuple[int, int]] | None = None) -> DriftErrors:
    """Translational (%) and rotational (deg/m) drift, the KITTI devkit way.

    For every first frame (every ``step_frames``) and every length L: the last frame is the first
    whose path distance exceeds the first's by L; the error is
    ``inv(inv(E_f) E_l) @ (inv(G_f) G_l)``, its translation norm and rotation angle divided by L.
    ``runs``: index ranges (start, stop) of separately registered runs of consecutive frames
    (:attr:`OdometryResult.runs`); segments never span two runs, and the default lengths are
    those the longest run fits. None: one run.
    """
    if poses_gt.shape != poses_est.shape:
        raise ValueError(f"gt {poses_gt.shape} and estimate {poses_est.shape} differ")
    parts = _runs(len(poses_gt), runs)
    if lengths_m is None:
        longest = max(parts, key=lambda r: path_distances_m(poses_gt[r[0]:r[1]])[-1] if r[1] > r[0] else 0.0)
        lengths = default_segment_lengths(poses_gt[longest[0]:longest[1]])
    else:
        lengths = tuple(lengths_m)
    t_all, r_all = [], []
    per: dict = {}
    for L in lengths:
        t_l, r_l = [], []
        for a, b in parts:
            gt, est = poses_gt[a:b], poses_est[a:b]
            dist = path_distances_m(gt)
            for first in range(0, len(gt), step_frames):
                ahead = np.flatnonzero(dist > dist[first] + L)
                if len(ahead) == 0:
                    break
                last = int(ahead[0])
                d_gt = invert_T(gt[first]) @ gt[last]
                d_est = invert_T(est[first]) @ est[last]
                err = invert_T(d_est) @ d_gt
                t_l.append(np.linalg.norm(err[:3, 3]) / L)
                r_l.append(_angle_rad(err[:3, :3]) / L)
        if t_l:
            per[L] = (100.0 * float(np.mean(t_l)), math.degrees(float(np.mean(r_l))), len(t_l))
            t_all += t_l
            r_all += r_l
    if not t_all:
        return DriftErrors(None, None, lengths, 0, step_frames, per)
    return DriftErrors(100.0 * float(np.mean(t_all)), math.degrees(float(np.mean(r_all))),
                       lengths, len(t_all), step_frames, per)


def ate_m(poses_gt: np.ndarray, poses_est: np.ndarray, runs: list[tuple[int, int]] | None = None) -> float:
    """Absolute trajectory error (RMSE of positions, metres) after aligning the first poses (of
    each run of ``runs``, see :func:`kitti_drift`)."""
    d2 = []
    for a, b in _runs(len(poses_gt), runs):
        align = poses_gt[a] @ invert_T(poses_est[a])
        est = align[None] @ poses_est[a:b]
        d = est[:, :3, 3] - poses_gt[a:b, :3, 3]
        d2.append(np.sum(d * d, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(d2))))
