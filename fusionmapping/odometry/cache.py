"""The on-disk cache of kiss-icp runs: ``cache_dir()/odometry/<layout>-<name>-<key>.npz``.

A run is keyed (:func:`cache_key`) by what its poses depend on: the resolved scan folder, every
scan file's name, size and mtime, the calibration, the odometry config and the kiss-icp version.
Nothing is ever written inside a data root. A cache file that fails any check (unreadable, wrong
key, wrong shape, non-finite or non-rigid poses) is logged and ignored, so the run is redone.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..io import atomic_write, cache_dir

if TYPE_CHECKING:
    from ..data.types import Sequence
    from .kiss import OdometryConfig

logger = logging.getLogger("fusionmapping.odometry.kiss")

CACHE_VERSION = 1
"""Format of the cache files; a file of another version is recomputed."""


def cache_key(sequence: Sequence, config: OdometryConfig) -> str | None:
    """sha256 of what the poses depend on, or None for a sequence without scan files on disk.

    Inputs: the resolved scan folder, frame count, every scan file's name, size and mtime, the
    calibration, the config, the kiss-icp version and, where the frame numbers have gaps, the
    runs of consecutive frames (registered separately).
    """
    files = getattr(sequence, "scan_files", None)
    identity = getattr(sequence, "cache_identity", None)   # a bag: its files, topics and sync tolerance
    if not files and not identity:
        return None
    import kiss_icp

    kiss_version = getattr(kiss_icp, "__version__", "?")
    h = hashlib.sha256()
    head = {
        "cache_version": CACHE_VERSION,
        "kiss_icp": kiss_version,
        "layout": sequence.layout,
        "name": sequence.name,
        "scan_dir": str(Path(files[0]).resolve().parent) if files else identity,
        "num_frames": len(sequence),
        "synthetic": bool(sequence.is_synthetic),
        "config": {k: v for k, v in asdict(config.resolved(sequence)).items() if k != "preset"},
        "T_cam2_velo": np.round(sequence.calib.T_cam2_velo, 12).tolist(),
    }
    runs = sequence.consecutive_runs() if hasattr(sequence, "consecutive_runs") else []
    if len(runs) > 1:   # gaps in the frame numbers: kiss-icp runs per run (keys without gaps unchanged)
        head["runs"] = runs
    h.update(json.dumps(head, sort_keys=True).encode())
    for f in files or ():
        st = Path(f).stat()
        h.update(f"{Path(f).name}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def cache_path_for(sequence: Sequence, key: str) -> Path:
    """Where the run of ``sequence`` with cache key ``key`` is stored."""
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{sequence.layout}-{sequence.name}")[:80]
    return cache_dir() / "odometry" / f"{safe}-{key[:16]}.npz"


def _rigid_ok(T: np.ndarray, tol: float = 1e-5) -> bool:
    R = T[:, :3, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max() <= tol
    bottom = np.allclose(T[:, 3], [0.0, 0.0, 0.0, 1.0])
    return bool(ortho and bottom and np.all(np.linalg.det(R) > 0))


def read_cache(path: Path, key: str, n: int) -> tuple[np.ndarray, np.ndarray, list[tuple[int, str]]] | None:
    """(poses_world_velo, frame_time_s, skipped scans) from a cache file, or None (logged) if it
    is not valid."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            stored_key = str(z["key"])
            poses = np.array(z["poses_world_velo"], dtype=np.float64)
            times = np.array(z["frame_time_s"], dtype=np.float64)
            version = int(z["cache_version"])
            skipped = [(int(i), str(r)) for i, r in json.loads(str(z["skipped"]))] if "skipped" in z.files else []
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as e:
        logger.warning("odometry cache %s is unreadable (%s); recomputing", path, e)
        return None
    problem = None
    if version != CACHE_VERSION:
        problem = f"cache version {version}, expected {CACHE_VERSION}"
    elif stored_key != key:
        problem = "stored key does not match the sequence and config"
    elif poses.shape != (n, 4, 4) or times.shape != (n,):
        problem = f"holds {poses.shape} poses / {times.shape} times for a {n}-frame sequence"
    elif not (np.isfinite(poses).all() and np.isfinite(times).all()):
        problem = "non-finite values"
    elif not _rigid_ok(poses):
        problem = "poses are not rigid transforms"
    elif not np.allclose(poses[0], np.eye(4), atol=1e-9):
        problem = "first pose is not the identity"
    if problem:
        logger.warning("odometry cache %s is invalid (%s); recomputing", path, problem)
        return None
    return poses, times, skipped


def write_cache(path: Path, key: str, poses: np.ndarray, times: np.ndarray,
                 config: OdometryConfig, skipped: list[tuple[int, str]] = ()) -> None:
    with atomic_write(path, "wb") as f:
        np.savez(f, key=np.array(key), poses_world_velo=poses, frame_time_s=times,
                 cache_version=np.array(CACHE_VERSION), config=np.array(json.dumps(asdict(config))),
                 skipped=np.array(json.dumps([list(x) for x in skipped])))
