"""Crash-safe file writes and the user cache.

Every artefact fusionmapping writes (checkpoints, odometry caches, synthetic frames, sessions)
goes through :func:`atomic_write`: data lands in a temporary file in the same folder and is
renamed over the target only when complete, so a kill -9 leaves either the old file or the new
one, never half of one.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

from .errors import OutputError


def cache_dir() -> Path:
    """The user cache: ``$FM_CACHE_DIR``, else ``$XDG_CACHE_HOME/fusionmapping``, else
    ``~/.cache/fusionmapping``. Never inside a data root."""
    env = os.environ.get("FM_CACHE_DIR")
    if env:
        root = Path(env)
    else:
        root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "fusionmapping"
    root.mkdir(parents=True, exist_ok=True)
    return root


def _nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (following links)."""
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_output_dir(folder: str | Path, *, need_bytes: int | None = None, what: str = "output folder") -> Path:
    """Check, before any work, that files can be written into ``folder``; returns it.

    ``folder`` must exist as a writable folder, or be creatable: its nearest existing ancestor
    is a writable folder (not a regular file). With ``need_bytes``, the file system must have
    that much free space. Nothing is created. Raises :class:`OutputError` (one line naming the
    path) otherwise. Writability is ``os.access`` plus the mount's read-only flag, so a
    read-only mount is refused even for root.
    """
    folder = Path(folder).expanduser()
    _check_writable(folder, folder, need_bytes, what)
    return folder


def check_output_file(path: str | Path, *, need_bytes: int | None = None, what: str = "output file") -> Path:
    """:func:`check_output_dir` for the folder of ``path`` (errors name ``path``), and ``path``
    is not a folder."""
    path = Path(path).expanduser()
    if path.is_dir():
        raise OutputError(path, f"is a folder; the {what} needs a file name")
    _check_writable(path.parent, path, need_bytes, what)
    return path


def _check_writable(folder: Path, named: Path, need_bytes: int | None, what: str) -> None:
    """The checks of :func:`check_output_dir` on ``folder``; errors name ``named``."""
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise OutputError(named, f"cannot create the {what}: {base} is a file, not a folder")
    st = os.statvfs(base)
    if st.f_flag & os.ST_RDONLY:
        raise OutputError(named, f"cannot write the {what}: {base} is on a read-only file system")
    if not os.access(base, os.W_OK | os.X_OK):
        raise OutputError(named, f"cannot write the {what}: {base} is not writable")
    free = st.f_bavail * st.f_frsize
    if need_bytes is not None and free < need_bytes:
        raise OutputError(named, f"not enough free space for the {what}: about {need_bytes / 1e6:.1f} MB "
                                 f"needed, {free / 1e6:.1f} MB free on {base}")


def _write_error(path: Path, e: OSError) -> OutputError:
    return OutputError(path, f"cannot write: {e.strerror or e}")


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator[Any]:
    """Open a temporary sibling of ``path`` for writing; rename it over ``path`` on success.

    On an exception the temporary file is removed and ``path`` is left untouched. A failure of
    the file system (read-only, disk full, a file where a folder should be) is raised as
    :class:`OutputError`, one line naming ``path``.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise _write_error(path, e) from None
    # mkstemp creates 0600; give the file the permissions a plain open() would (0666 & ~umask).
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OutputError:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    except OSError as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise _write_error(path, e) from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_write(path, "wb") as f:
        f.write(data)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    with atomic_write(path, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True, default=_json_default)
        f.write("\n")


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
