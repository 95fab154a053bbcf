"""A least-recently-used cache bounded by bytes, not by entries.

Training keeps recently decoded frames (each serves as a target and as a source of its
neighbours' samples). An entry count is no bound on memory: a frame's tensors take 0.4 MB at
96 x 320 and 1.8 MB at 192 x 640 (image, 3D-Mask, LiDAR depth, prior), and a DataLoader holds one
cache per worker process. :class:`ByteLRU` evicts the least recently used entries until the
values it holds total at most ``max_bytes``, so a run's memory stops growing once the cache is
full, whatever the resolution or the number of frames. Several datasets (the sources of one run)
share one budget through :meth:`ByteLRU.view`.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Generic, Hashable, TypeVar

V = TypeVar("V")


class ByteLRU(Generic[V]):
    """``key -> value``, at most ``max_bytes`` of values (``size(value)`` bytes each; 0 caches nothing).

    A value larger than the whole budget is not kept."""

    def __init__(self, max_bytes: int, size: Callable[[V], int]):
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self._size = size
        self._items: OrderedDict[Hashable, tuple[V, int]] = OrderedDict()
        self.nbytes = 0
        """Bytes of the values held now."""

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: Hashable) -> V | None:
        """The value of ``key`` (now the most recently used), or None."""
        item = self._items.get(key)
        if item is None:
            return None
        self._items.move_to_end(key)
        return item[0]

    def put(self, key: Hashable, value: V) -> None:
        """Keep ``value`` under ``key`` (replacing an older one), then evict the least recently
        used values until at most ``max_bytes`` are held."""
        nbytes = int(self._size(value))
        old = self._items.pop(key, None)
        if old is not None:
            self.nbytes -= old[1]
        if nbytes > self.max_bytes:
            return
        self._items[key] = (value, nbytes)
        self.nbytes += nbytes
        self.resize(self.max_bytes)

    def resize(self, max_bytes: int) -> None:
        """Change the budget, evicting the least recently used values down to it."""
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        while self.nbytes > self.max_bytes:
            _, (_, n) = self._items.popitem(last=False)
            self.nbytes -= n

    def clear(self) -> None:
        self._items.clear()
        self.nbytes = 0

    def view(self, prefix: Hashable) -> "ByteLRUView[V]":
        """The same cache and budget seen through keys ``(prefix, key)``: one per dataset of a
        run's several sources, so that together they hold at most ``max_bytes``."""
        return ByteLRUView(self, prefix)


class ByteLRUView(Generic[V]):
    """A :class:`ByteLRU` whose keys are prefixed (:meth:`ByteLRU.view`); budget and bytes are
    those of the whole shared cache."""

    def __init__(self, cache: ByteLRU[V], prefix: Hashable):
        self.shared, self.prefix = cache, prefix

    @property
    def max_bytes(self) -> int:
        return self.shared.max_bytes

    @property
    def nbytes(self) -> int:
        return self.shared.nbytes

    def get(self, key: Hashable) -> V | None:
        return self.shared.get((self.prefix, key))

    def put(self, key: Hashable, value: V) -> None:
        self.shared.put((self.prefix, key), value)

    def resize(self, max_bytes: int) -> None:
        self.shared.resize(max_bytes)
