"""Memory that stays flat over a long training run: glibc's allocator set up for it.

A training process frees and allocates arrays of the same few large sizes at every step (decoded
images of ~0.4-1.4 MB, scans of ~1-2 MB, the batch's tensors). glibc serves allocations above its
mmap threshold (128 KiB) with ``mmap`` and returns them on ``free``, but by default it raises that
threshold to the size of each such block freed, after which those blocks come from the heap and
its per-thread arenas, where freed memory is kept and fragments. Measured here
(``scripts/scale_check.py``: 500 steps over a 22k-frame list): RSS rose 13 % from step 50 to step
500 (787 -> 891 MiB) with glibc's defaults and 5 % (466 -> 491 MiB, the frame cache filling) with a
fixed threshold and two arenas, at the same speed. :func:`steady_malloc` sets those two.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys

logger = logging.getLogger(__name__)

M_MMAP_THRESHOLD = -3
"""glibc ``mallopt`` parameter: allocations at least this large are mmapped (setting it also
turns the dynamic raise off)."""
M_ARENA_MAX = -8
"""glibc ``mallopt`` parameter: the most malloc arenas (each thread otherwise may get its own)."""
MMAP_THRESHOLD_BYTES = 128 * 1024
"""glibc's own default threshold, kept fixed."""
ARENA_MAX = 2


def steady_malloc() -> bool:
    """Fix glibc's mmap threshold at :data:`MMAP_THRESHOLD_BYTES` and its arenas at
    :data:`ARENA_MAX` for this process and the DataLoader workers it forks, unless the
    environment sets them (``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_ARENA_MAX``: the user's choice
    wins). Returns whether glibc took the settings (False elsewhere than glibc/Linux: nothing
    changes)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = True
    if "MALLOC_MMAP_THRESHOLD_" not in os.environ:
        ok &= mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
    if "MALLOC_ARENA_MAX" not in os.environ:
        ok &= mallopt(M_ARENA_MAX, ARENA_MAX) == 1
    if not ok:
        logger.debug("glibc mallopt refused the training settings")
    return bool(ok)
