"""Background precompute: an LRU cache of finished frames and worker threads that fill it.

The page never waits on the model. The app tells the :class:`Precomputer` which frames it
wants, most urgent first (the current frame, then the ones playback will show next); worker
threads take the first wanted key that is neither cached nor being computed, compute it, put
the result (or the error) in the cache and call ``on_done``. A new wish list replaces the old
one, so scrubbing abandons the stale look-ahead instead of queueing behind it.

Results are whatever ``compute(key)`` returns; the viewer's is :class:`fm_viewer.frames.FrameBundle`.
A failure is cached as a :class:`Failure` (so a broken frame is not retried 10 times a second)
and cleared by :meth:`Precomputer.retry`.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Generic, Hashable, Iterable, TypeVar

import fusionmapping as fm

logger = logging.getLogger(__name__)

K = TypeVar("K", bound=Hashable)


@dataclass(frozen=True)
class Failure:
    """A computation that raised; cached in place of its result."""

    message: str
    """One line for the page: ``frame 12 (ef2): <what went wrong>``."""
    detail: str
    """The traceback, for the log."""


class LRUCache(Generic[K]):
    """Thread-safe LRU cache bounded by total bytes and entry count.

    Sizes come from ``sizeof(value)`` (default: ``value.nbytes`` if it has one, else 1 byte).
    """

    def __init__(self, max_bytes: int, max_items: int = 100_000,
                 sizeof: Callable[[Any], int] | None = None) -> None:
        if max_bytes <= 0 or max_items <= 0:
            raise ValueError("cache limits must be positive")
        self.max_bytes = int(max_bytes)
        self.max_items = int(max_items)
        self._sizeof = sizeof or (lambda v: int(getattr(v, "nbytes", 1)))
        self._data: collections.OrderedDict[K, tuple[Any, int]] = collections.OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0
        self.evictions = 0

    def get(self, key: K) -> Any | None:
        with self._lock:
            item = self._data.get(key)
            if item is None:
                self.misses += 1
                return None
            self._data.move_to_end(key)
            self.hits += 1
            return item[0]

    def peek(self, key: K) -> Any | None:
        """Like :meth:`get` but does not count or refresh recency."""
        with self._lock:
            item = self._data.get(key)
            return None if item is None else item[0]

    def __contains__(self, key: object) -> bool:
        with self._lock:
            return key in self._data

    def put(self, key: K, value: Any, *, protect: Iterable[K] = ()) -> list[K]:
        """Insert ``value``; evict least-recently-used entries (not those in ``protect``) to fit.

        Returns the evicted keys. A value larger than the whole budget is still stored (alone).
        """
        size = max(1, int(self._sizeof(value)))
        keep = set(protect) | {key}
        evicted: list[K] = []
        with self._lock:
            old = self._data.pop(key, None)
            if old is not None:
                self._bytes -= old[1]
            self._data[key] = (value, size)
            self._bytes += size
            for k in list(self._data):
                if self._bytes <= self.max_bytes and len(self._data) <= self.max_items:
                    break
                if k in keep:
                    continue
                _, s = self._data.pop(k)
                self._bytes -= s
                evicted.append(k)
                self.evictions += 1
        return evicted

    def discard(self, key: K) -> None:
        with self._lock:
            old = self._data.pop(key, None)
            if old is not None:
                self._bytes -= old[1]

    def clear(self, predicate: Callable[[K, Any], bool] | None = None) -> int:
        """Drop every entry (or those for which ``predicate(key, value)`` is true)."""
        with self._lock:
            keys = [k for k, (v, _) in self._data.items() if predicate is None or predicate(k, v)]
            for k in keys:
                self._bytes -= self._data.pop(k)[1]
            return len(keys)

    def keys(self) -> list[K]:
        with self._lock:
            return list(self._data)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._data)


class Precomputer(Generic[K]):
    """Worker threads that compute wanted keys ahead of need into an :class:`LRUCache`."""

    def __init__(
        self,
        compute: Callable[[K], Any],
        cache: LRUCache[K],
        *,
        num_workers: int = 1,
        on_done: Callable[[K, Any], None] | None = None,
        describe: Callable[[K], str] = str,
        name: str = "fm-precompute",
    ) -> None:
        self._compute = compute
        self.cache = cache
        self._on_done = on_done
        self._describe = describe
        self._wanted: list[K] = []
        self._in_flight: set[K] = set()
        self._cond = threading.Condition()
        self._stop = False
        self._paused = False
        self.compute_ms: collections.deque[float] = collections.deque(maxlen=256)
        self._sizes: collections.deque[int] = collections.deque(maxlen=64)
        self.computed = 0
        self.failed = 0
        self._threads = [
            threading.Thread(target=self._run, name=f"{name}-{i}", daemon=True) for i in range(max(1, num_workers))
        ]
        for t in self._threads:
            t.start()

    # -- the app's side
    def want(self, keys: Iterable[K]) -> None:
        """Replace the wish list (most urgent first)."""
        keys = list(dict.fromkeys(keys))
        with self._cond:
            self._wanted = keys
            self._cond.notify_all()

    def get(self, key: K) -> Any | None:
        """The finished result or :class:`Failure` for ``key``, or None if not computed yet."""
        return self.cache.get(key)

    def ready(self, key: K) -> bool:
        return key in self.cache

    def busy(self) -> bool:
        with self._cond:
            return bool(self._in_flight) or any(k not in self.cache for k in self._wanted)

    def wait_for(self, key: K, timeout_s: float) -> Any | None:
        """Block until ``key`` is cached (or the timeout); used by the benchmark and tests."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while key not in self.cache:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.1))
        return self.cache.peek(key)

    def retry(self, predicate: Callable[[K], bool] | None = None) -> None:
        """Forget cached failures (optionally only those whose key matches) so they recompute."""
        self.cache.clear(lambda k, v: isinstance(v, Failure) and (predicate is None or predicate(k)))
        with self._cond:
            self._cond.notify_all()

    def invalidate(self, predicate: Callable[[K, Any], bool]) -> int:
        """Drop cached results for which ``predicate(key, result)`` holds (e.g. frames computed
        before the poses were known)."""
        n = self.cache.clear(predicate)
        with self._cond:
            self._cond.notify_all()
        return n

    def pause(self, paused: bool = True) -> None:
        with self._cond:
            self._paused = paused
            self._cond.notify_all()

    def stop(self, timeout_s: float = 5.0) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout_s)

    def stats(self) -> dict[str, float]:
        ms = sorted(self.compute_ms)
        return {
            "cached": len(self.cache),
            "cache_mb": self.cache.nbytes / 1e6,
            "computed": self.computed,
            "failed": self.failed,
            "compute_ms_median": ms[len(ms) // 2] if ms else float("nan"),
        }

    # -- the workers' side
    def horizon(self) -> int:
        """How many wanted keys fit in the cache budget (at the mean result size so far).

        Only these are computed and protected from eviction: computing a key that evicts a
        more urgent one would make the workers chase their own tail forever.
        """
        if not self._sizes:
            return max(1, len(self._wanted))
        mean = sum(self._sizes) / len(self._sizes)
        return max(1, min(self.cache.max_items, int(self.cache.max_bytes // max(1.0, mean))) - 1)

    def _next_key(self) -> K | None:
        for k in self._wanted[: self.horizon()]:
            if k not in self._in_flight and k not in self.cache:
                return k
        return None

    def _run(self) -> None:
        while True:
            with self._cond:
                key = None
                while not self._stop:
                    if not self._paused:
                        key = self._next_key()
                        if key is not None:
                            break
                    self._cond.wait(0.5)
                if self._stop:
                    return
                self._in_flight.add(key)
            t0 = time.perf_counter()
            try:
                result = self._compute(key)
                self.computed += 1
            except Exception as e:  # noqa: BLE001 - any failure is shown in the page, never fatal
                detail = traceback.format_exc()
                msg = f"{self._describe(key)}: {fm.one_line(e)}"
                if isinstance(e, fm.FusionMappingError):   # expected (a bad file, a missing checkpoint): one line
                    logger.warning("%s", msg)
                else:
                    logger.error("precompute failed for %s\n%s", self._describe(key), detail)
                result = Failure(message=msg, detail=detail)
                self.failed += 1
            dt_ms = (time.perf_counter() - t0) * 1e3
            self.compute_ms.append(dt_ms)
            if not isinstance(result, Failure):
                with contextlib.suppress(Exception):
                    self._sizes.append(int(self.cache._sizeof(result)))
            with self._cond:
                # Keep what is wanted now (within the budget); evict what is not.
                self.cache.put(key, result, protect=self._wanted[: self.horizon()])
                self._in_flight.discard(key)
                self._cond.notify_all()
            if self._on_done is not None:
                try:
                    self._on_done(key, result)
                except Exception:  # noqa: BLE001
                    logger.exception("on_done callback failed for %s", self._describe(key))

