"""Rendering and writing a synthetic sequence's frames, in this process and in worker processes.

Frame ``i`` is rendered from one renderer state with a generator seeded by ``(seed, i)``, so its
bytes do not depend on which process renders it. Workers are a standard
:class:`concurrent.futures.ProcessPoolExecutor` (``spawn``: fresh interpreters, nothing forked
from a process that holds threads): the job (the renderer, the poses, the output folder) is
pickled once to a file, each worker reads it once, and every frame is submitted as a task.
This process renders too, taking frames from the end of the queue (those whose tasks it can
still cancel) while the workers take them from the front; a task that fails has its frame
rendered here.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import contextlib
import logging
import multiprocessing
import os
import pickle
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from ..errors import DataError

log = logging.getLogger("fusionmapping.data.synth")

FRAME_FOLDERS = ("image_2", "velodyne", "depth_2", "surface_2", "laser_2d")
"""One file per frame in each."""


@dataclass(frozen=True)
class FrameJob:
    """What a process needs to render and write frames."""

    renderer: Any
    """``fusionmapping.data.synth_render.Renderer`` of the sequence."""
    poses_world_velo: np.ndarray
    """(N, 4, 4) float64 LiDAR poses."""
    seed: int
    num_frames: int
    seq_dir: str
    """The (temporary) sequence folder the frames are written into."""
    png_levels: tuple[int, int, int]
    """zlib levels of the image, depth and surface PNGs."""


def encode_png(img: np.ndarray, level: int, kind: str) -> np.ndarray:
    """PNG bytes of ``img``. Filter and zlib strategy per kind, the fastest at level 1 for what each
    holds: noisy colour images: SUB + Huffman only; depth: UP; piecewise-constant surface ids: UP + RLE.
    Level 0 (stored) uses no filter (libpng's default tries all five on every row, which is slower)."""
    import cv2

    flt, strat = {
        "image": (cv2.IMWRITE_PNG_FILTER_SUB, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY),
        "depth": (cv2.IMWRITE_PNG_FILTER_UP, cv2.IMWRITE_PNG_STRATEGY_DEFAULT),
        "surface": (cv2.IMWRITE_PNG_FILTER_UP, cv2.IMWRITE_PNG_STRATEGY_RLE),
    }[kind]
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(level)]
    if level > 0:
        params += [cv2.IMWRITE_PNG_FILTER, flt, cv2.IMWRITE_PNG_STRATEGY, strat]
    else:
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    ok, buf = cv2.imencode(".png", img, params)
    if not ok:  # pragma: no cover - cv2 only fails on unsupported dtypes
        raise DataError(None, "PNG encoding failed")
    return buf  # a uint8 array: written as it is, without a copy


def write_frame(seq_dir: Path, i: int, fr: Any, levels: tuple[int, int, int]) -> None:
    """Write frame ``i`` (a ``RenderedFrame`` of ``synth.py``) into the five folders; ``levels``:
    zlib levels of the image, depth and surface PNGs."""
    name = f"{i:06d}"
    d256 = fr.depth_m * np.float32(256.0)
    depth16 = np.round(d256)
    depth16[~(d256 < 65535.5)] = 0  # beyond the uint16 range: no depth
    depth16 = depth16.astype(np.uint16)
    surf16 = (fr.surface_id + 1).astype(np.uint16)
    for folder, ext, data in (
        ("image_2", "png", encode_png(fr.image_bgr, levels[0], "image")),
        ("depth_2", "png", encode_png(depth16, levels[1], "depth")),
        ("surface_2", "png", encode_png(surf16, levels[2], "surface")),
        ("velodyne", "bin", np.ascontiguousarray(fr.points, "<f4")),
        ("laser_2d", "bin", np.ascontiguousarray(fr.laser, "<f4")),
    ):
        with open(seq_dir / folder / f"{name}.{ext}", "wb") as f:
            f.write(data)


def render_frames(job: FrameJob, frames: Iterable[int], *, encode_threads: int) -> list[int]:
    """Render and write ``frames`` (consumed lazily); return those written, in order.

    PNG encoding and file writes (OpenCV and file I/O release the GIL) overlap the rendering
    of the next frame in ``encode_threads`` threads.
    """
    seq_dir = Path(job.seq_dir)
    written: list[int] = []
    with cf.ThreadPoolExecutor(max_workers=max(1, encode_threads)) as pool:
        pending: collections.deque = collections.deque()

        def retire_one() -> None:
            i, fut = pending.popleft()
            fut.result()
            written.append(i)

        for i in frames:
            frame_rng = np.random.default_rng([job.seed, 0xF4A3E, i])
            fr = job.renderer.render(job.poses_world_velo[i], frame_rng)
            pending.append((i, pool.submit(write_frame, seq_dir, i, fr, job.png_levels)))
            while len(pending) > max(1, encode_threads):
                retire_one()
        while pending:
            retire_one()
    return written


@contextlib.contextmanager
def single_threaded(renderer: Any) -> Iterator[None]:
    """One thread each for OpenCV and Open3D while frames render in several processes."""
    import cv2

    cv2_threads, cast_threads = cv2.getNumThreads(), renderer.cast_threads
    cv2.setNumThreads(1)
    renderer.cast_threads = 1
    try:
        yield
    finally:
        cv2.setNumThreads(cv2_threads)
        renderer.cast_threads = cast_threads


# ---- worker processes ---------------------------------------------------------------------------

_job: tuple[str, FrameJob] | None = None
"""In a worker process: the job file read and its job (each worker reads it once)."""


def _worker_init() -> None:
    """Import what rendering needs while this process builds the scene; one thread per library."""
    import cv2
    import open3d  # noqa: F401 - the renderer's ray casting

    cv2.setNumThreads(1)


def _worker_pid() -> int:
    return os.getpid()


def render_task(job_path: str, i: int) -> tuple[int, int]:
    """Worker task: render and write frame ``i`` of the job in ``job_path``; (pid, i)."""
    global _job
    if _job is None or _job[0] != job_path:
        with open(job_path, "rb") as f:
            job: FrameJob = pickle.load(f)
        job.renderer.cast_threads = 1
        _job = (job_path, job)
    render_frames(_job[1], [i], encode_threads=1)
    return os.getpid(), i


class FramePool:
    """``n`` worker processes rendering frames of one sequence beside this process."""

    def __init__(self, n: int) -> None:
        self.size = n
        self.executor = cf.ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                                               initializer=_worker_init)
        self.ready_at: list[float] = []
        """time.perf_counter() when each worker had started and imported what it needs."""
        self.pids: set[int] = set()
        """Workers that have started."""
        try:
            for _ in range(n):      # one start-up task each: the processes start (and import) now
                fut = self.executor.submit(_worker_pid)
                fut.add_done_callback(self._ready)
        except BaseException:
            self.close()
            raise

    def _ready(self, fut: cf.Future) -> None:
        if not fut.cancelled() and fut.exception() is None:
            self.ready_at.append(time.perf_counter())
            self.pids.add(fut.result())

    @classmethod
    def launch(cls, n: int) -> "FramePool | None":
        """Start ``n`` workers; None (and a warning) where processes cannot be started."""
        try:
            return cls(n)
        except OSError as e:
            log.warning("cannot start frame worker processes (%s); rendering in this one", e)
            return None

    def render(self, job: FrameJob, job_path: Path) -> tuple[list[int], list[int]]:
        """Render every frame of ``job`` here and in the workers.

        Returns (frames rendered here, how many frames each worker rendered). The job is
        pickled to ``job_path`` for the workers.
        """
        with open(job_path, "wb") as f:
            pickle.dump(job, f, protocol=pickle.HIGHEST_PROTOCOL)
        tasks = {i: self.executor.submit(render_task, str(job_path), i) for i in range(job.num_frames)}

        def from_the_end() -> Iterator[int]:
            for i in reversed(range(job.num_frames)):
                if not tasks[i].cancel():      # a worker has it (or had it): the rest is theirs
                    return
                yield i

        with single_threaded(job.renderer):
            mine = render_frames(job, from_the_end(), encode_threads=1)
            per_worker: dict[int, int] = collections.Counter()
            failed = []
            for i, fut in tasks.items():
                if fut.cancelled():
                    continue
                try:
                    pid, _ = fut.result()
                    per_worker[pid] += 1
                except Exception as e:  # noqa: BLE001 - any worker failure: the frame is rendered here
                    failed.append((i, e))
            if failed:
                log.warning("a frame worker failed (%s); rendering its %d unfinished frames here",
                            f"{type(failed[0][1]).__name__}: {failed[0][1]}", len(failed))
                mine += render_frames(job, [i for i, _ in failed], encode_threads=1)
        counts = sorted(per_worker.values(), reverse=True)
        return mine, counts + [0] * (self.size - len(counts))

    def close(self) -> None:
        """Stop the workers (waits for a frame being written; idempotent)."""
        self.executor.shutdown(wait=True, cancel_futures=True)

