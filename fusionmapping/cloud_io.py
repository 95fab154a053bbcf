"""Point clouds to files: KITTI Velodyne ``.bin`` and binary ``.ply``, written atomically."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import atomic_write


def _xyz(points: np.ndarray, dtype) -> np.ndarray:
    a = np.asarray(points, dtype=dtype)
    return a.reshape(-1, a.shape[-1])[:, :3] if a.size else np.zeros((0, 3), dtype)


def save_bin(path: str | Path, points: np.ndarray, intensity: np.ndarray | None = None) -> Path:
    """Write a cloud as a KITTI Velodyne ``.bin`` (float32 x, y, z, intensity), atomically.

    ``intensity`` (N,) defaults to 0 (pseudo-LiDAR has no reflectance).
    """
    p = _xyz(points, np.float32)
    inten = np.zeros(len(p), np.float32) if intensity is None else np.asarray(intensity, np.float32).reshape(-1)
    if len(inten) != len(p):
        raise ValueError(f"{len(p)} points but {len(inten)} intensities")
    data = np.concatenate([p, inten[:, None]], axis=1).astype("<f4")
    path = Path(path)
    with atomic_write(path, "wb") as f:
        f.write(data.tobytes())
    return path


def save_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Write a binary little-endian ``.ply`` (float x, y, z [+ uchar red, green, blue]), atomically.

    ``colors`` is (N, 3) uint8 or float in [0, 1].
    """
    p = _xyz(points, "<f4")
    n = len(p)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != (n, 3):
            raise ValueError(f"colors must be ({n}, 3), got {c.shape}")
        if np.issubdtype(c.dtype, np.floating):
            c = np.clip(np.round(c * 255.0), 0, 255)
        c = c.astype(np.uint8)
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
        rec["r"], rec["g"], rec["b"] = c[:, 0], c[:, 1], c[:, 2]
    else:
        rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    rec["x"], rec["y"], rec["z"] = p[:, 0], p[:, 1], p[:, 2]
    header.append("end_header")
    path = Path(path)
    with atomic_write(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rec.tobytes())
    return path


def read_bin(path: str | Path) -> np.ndarray:
    """(N, 4) float32 of a KITTI ``.bin`` written by :func:`save_bin` (round-trip helper)."""
    return np.fromfile(Path(path), dtype="<f4").reshape(-1, 4)
