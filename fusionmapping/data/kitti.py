"""Low-level KITTI file readers shared by the odometry, raw and object layouts.

Every function here either returns a well-formed array or raises :class:`DataError` naming the
file and what is wrong with it (the loaders of C9 in the reference notes fail with ``KeyError``,
silently drop bytes, or return misaligned lists; these do not). Nothing here ever writes.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np

from ..errors import DataError
from ..geometry import make_T
from .types import Calibration, Frame, Sequence

log = logging.getLogger(__name__)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"IEND\xaeB`\x82"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

SEQUENCE_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
"""Sequence ids are folder names: letters, digits, ``_ . -``; no separators, no leading dot."""

_warned_once: set[str] = set()


def warn_once(key: str, message: str) -> None:
    """Log ``message`` as a warning the first time ``key`` is seen in this process."""
    if key not in _warned_once:
        _warned_once.add(key)
        log.warning(message)


# --------------------------------------------------------------------------------------------
# Paths: sequence ids and the data-root fence
# --------------------------------------------------------------------------------------------


def validate_sequence_id(sequence: str) -> str:
    """Return ``sequence`` if it is a plain folder name, else raise :class:`DataError`.

    Rejects separators, ``..``, absolute paths, leading dots and control characters, so an id
    can never name anything but a child folder.
    """
    if not isinstance(sequence, str) or not SEQUENCE_ID_RE.fullmatch(sequence) or ".." in sequence:
        raise DataError(
            None,
            f"invalid sequence id {sequence!r}: ids are folder names made of letters, digits, "
            "'_', '.' and '-' (for example 05, 2011_09_26_drive_0001_sync, object); "
            "paths and '..' are not allowed",
        )
    return sequence


def ensure_inside(root: Path, path: Path) -> Path:
    """``path``, provided its own components keep it inside ``root`` (an absolute, resolved path).

    The check is on the name, not on where links lead: ``..`` or an absolute part that leaves
    ``root`` is refused, while a symlink the user put inside the data root (``sequences/05 ->
    /mnt/disk2/05``, a frame linked to another disk) is followed wherever it points. Sequence ids
    are checked the same way beforehand (:func:`validate_sequence_id`); frame names come from
    folder listings and cannot hold separators.
    """
    normal = Path(os.path.normpath(path))
    if not normal.is_absolute() or not normal.is_relative_to(root):
        raise DataError(path, f"leaves the data root {root} by its own name ('..' or an absolute path); "
                              "refusing to open it")
    return path


def list_files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """Regular files in ``folder`` with one of ``suffixes``, sorted by name (hidden files skipped)."""
    out = []
    with os.scandir(folder) as it:
        for entry in it:
            if entry.name.startswith("."):
                continue
            if os.path.splitext(entry.name)[1].lower() in suffixes and entry.is_file():
                out.append(Path(entry.path))
    out.sort(key=lambda p: p.name)
    return out


def check_matching_stems(images: list[Path], scans: list[Path], image_dir: Path, scan_dir: Path) -> None:
    """Raise :class:`DataError` naming the first missing file unless every image has a scan of
    the same stem and vice versa."""
    si = {p.stem: p for p in images}
    ss = {p.stem: p for p in scans}
    if si.keys() == ss.keys():
        return
    counts = f"image and scan counts disagree ({len(images)} images in {image_dir}, {len(scans)} scans in {scan_dir})"
    no_scan = sorted(si.keys() - ss.keys())
    no_image = sorted(ss.keys() - si.keys())
    if no_scan:
        stem = no_scan[0]
        more = f"; {len(no_scan) - 1} more images without a scan" if len(no_scan) > 1 else ""
        raise DataError(scan_dir / f"{stem}.bin", f"not found, but {si[stem].name} exists: {counts}{more}")
    stem = no_image[0]
    suffix = images[0].suffix if images else ".png"
    more = f"; {len(no_image) - 1} more scans without an image" if len(no_image) > 1 else ""
    raise DataError(image_dir / f"{stem}{suffix}", f"not found, but {ss[stem].name} exists: {counts}{more}")


# --------------------------------------------------------------------------------------------
# Text files: calibration, poses, times
# --------------------------------------------------------------------------------------------


def read_key_values(path: Path) -> dict[str, np.ndarray | str]:
    """Parse a KITTI ``key: values`` file.

    Numeric values become float64 arrays; non-numeric ones (``calib_time: 09-Jan-2012 ...``)
    stay strings. Blank lines are skipped (kiss-icp turns them into a bogus ``''`` key).
    """
    if not path.is_file():
        raise DataError(path, "calibration file not found")
    out: dict[str, np.ndarray | str] = {}
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise DataError(path, f"cannot read: {e.strerror or e}") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise DataError(path, f"line {lineno} is not 'key: values': {line[:60]!r}")
        key = key.strip()
        try:
            out[key] = np.array([float(x) for x in value.split()], dtype=np.float64)
        except ValueError:
            out[key] = value.strip()
    return out


def calib_matrix(calib: dict, key: str, shape: tuple[int, ...], path: Path, hint: str = "") -> np.ndarray:
    """``calib[key]`` reshaped to ``shape``, or a :class:`DataError` saying what is missing."""
    if key not in calib:
        raise DataError(path, f"no '{key}' entry{hint}")
    value = calib[key]
    n = int(np.prod(shape))
    if isinstance(value, str) or value.size != n:
        got = "text" if isinstance(value, str) else f"{value.size} numbers"
        raise DataError(path, f"'{key}' should have {n} numbers, found {got}")
    if not np.all(np.isfinite(value)):
        raise DataError(path, f"'{key}' contains non-finite numbers")
    return value.reshape(shape)


def split_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a rectified projection ``P = K [I | t]`` into ``K`` (3, 3) and ``T_camX_rect0`` (4, 4).

    KITTI's P1-P3 share cam0's rectified orientation and differ by a translation, ``t = K^-1 P[:, 3]``
    (for P2 about 6 cm to the left of cam0, x = +0.06 m).
    """
    K = np.array(P[:, :3], dtype=np.float64)
    t = np.linalg.solve(K, P[:, 3])
    return K, make_T(np.eye(3), t)


def homogeneous(Rt: np.ndarray) -> np.ndarray:
    """(3, 4) [R | t] or (3, 3) R -> (4, 4)."""
    T = np.eye(4)
    T[: Rt.shape[0], : Rt.shape[1]] = Rt
    return T


def frame_numbers(files: list[Path]) -> np.ndarray | None:
    """(N,) int64 frame numbers from file stems (``0000000025.bin`` -> 25), or None when a stem is
    not a number or the numbers do not ascend with the (name-sorted) files."""
    try:
        ids = np.array([int(p.stem) for p in files], dtype=np.int64)
    except ValueError:
        return None
    if len(ids) > 1 and not np.all(np.diff(ids) > 0):
        return None
    return ids


def lines_for_frames(values: np.ndarray, frame_ids: np.ndarray | None, path: Path, what: str,
                     expected: int) -> np.ndarray:
    """The rows of a per-frame file (timestamps, poses) that belong to the sequence's frames.

    The rule: **line i is frame i**, so a folder holding frames 5, 25, 45 of a drive, with the
    drive's whole ``timestamps.txt``, gets lines 5, 25 and 45. A file with exactly one line per
    frame file present is taken line by line (the layout of a folder whose files were cut to
    match; logged once when the frame numbers do not start at 0 or have gaps). Anything else is a
    :class:`DataError` naming the file.
    """
    n = len(values)
    if frame_ids is None or len(frame_ids) == 0:
        if n != expected:
            raise DataError(path, f"{n} {what} but the sequence has {expected} frames")
        return values
    ids = np.asarray(frame_ids, dtype=np.int64)
    if n > int(ids[-1]):
        return values[ids]
    if n == len(ids):
        warn_once(f"{path}:lines", f"{path}: {n} {what} for frames {ids[0]}..{ids[-1]} ({n} files): taken as "
                                   "one line per frame file (a drive's whole file has line i for frame i)")
        return values
    raise DataError(path, f"{n} {what}, but frame {int(ids[-1])} needs line {int(ids[-1]) + 1} "
                          f"(line i is frame i) and the folder has {len(ids)} frames")


def read_poses_txt(path: Path, expected: int | None = None, frame_ids: np.ndarray | None = None) -> np.ndarray:
    """(N, 4, 4) float64 poses from a KITTI poses file (12 numbers per line, row-major 3x4); with
    ``frame_ids``, the lines of those frames (:func:`lines_for_frames`)."""
    rows = []
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise DataError(path, f"cannot read: {e.strerror or e}") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = [float(x) for x in line.split()]
        except ValueError:
            raise DataError(path, f"line {lineno}: not numbers: {line[:60]!r}") from None
        if len(vals) != 12:
            raise DataError(path, f"line {lineno}: expected 12 numbers (a 3x4 pose), found {len(vals)}")
        rows.append(vals)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if rows:
        poses[:, :3, :4] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    if not np.all(np.isfinite(poses)):
        raise DataError(path, "contains non-finite numbers")
    if expected is not None:
        poses = lines_for_frames(poses, frame_ids, path, "poses", expected)
    return poses


def read_times_txt(path: Path, expected: int, frame_ids: np.ndarray | None = None) -> np.ndarray:
    """(N,) float64 seconds since the first frame from a KITTI odometry ``times.txt`` (one number
    per line; with ``frame_ids``, the lines of those frames: :func:`lines_for_frames`)."""
    vals = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals.append(float(line.split()[0]))
        except ValueError:
            raise DataError(path, f"line {lineno}: not a number: {line[:60]!r}") from None
    t = lines_for_frames(np.asarray(vals, dtype=np.float64), frame_ids, path, "timestamps", expected)
    return t - t[0] if len(t) else t


def read_datetime_timestamps(path: Path, expected: int, frame_ids: np.ndarray | None = None) -> np.ndarray:
    """(N,) float64 seconds since the first frame from a KITTI raw ``timestamps.txt`` (with
    ``frame_ids``, the lines of those frames: line i is frame i, :func:`lines_for_frames`).

    Lines look like ``2011-09-26 13:02:25.964389445`` (nanoseconds; parsed exactly with
    ``datetime64[ns]``, which Python's ``datetime`` cannot do).
    """
    stamps = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        try:
            stamps.append(np.datetime64(line.replace(" ", "T"), "ns"))
        except ValueError:
            raise DataError(path, f"line {lineno}: not a 'YYYY-MM-DD hh:mm:ss.fffffffff' timestamp: {line[:40]!r}") from None
    ns = np.asarray(stamps, dtype="datetime64[ns]").astype(np.int64)
    ns = lines_for_frames(ns, frame_ids, path, "timestamps", expected)
    if not len(ns):
        return np.zeros(0)
    return (ns - ns[0]).astype(np.float64) * 1e-9


# --------------------------------------------------------------------------------------------
# Binary files: scans, images
# --------------------------------------------------------------------------------------------


def check_bin_size(path: Path, size: int, row_bytes: int = 16, what: str = "float32 x, y, z, reflectance") -> None:
    if size == 0:
        raise DataError(path, "empty scan file (0 bytes)")
    if size % row_bytes:
        raise DataError(
            path,
            f"truncated or corrupt: {size} bytes is not a multiple of {row_bytes} "
            f"({what}); {size % row_bytes} trailing bytes",
        )


def read_velodyne_bin(path: Path) -> np.ndarray:
    """(N, 4) float32 Velodyne scan (x, y, z m; reflectance); rows with non-finite values removed."""
    problem = scan_problem(path)
    if problem is not None:
        raise problem
    try:
        pts = np.fromfile(path, dtype="<f4")
    except OSError as e:
        raise DataError(path, f"cannot read: {e.strerror or e}") from None
    if len(pts) % 4:  # shrank since the size check
        raise DataError(path, f"truncated or corrupt: {len(pts) * 4} bytes is not a multiple of 16 "
                              "(float32 x, y, z, reflectance)")
    pts = pts.reshape(-1, 4)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        dropped = int((~finite).sum())
        log.debug("%s: dropped %d non-finite points of %d", path, dropped, len(pts))
        pts = pts[finite]
    return np.ascontiguousarray(pts, dtype=np.float32)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image: from the PNG IHDR chunk (24 bytes, no decoding), else decoded."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except FileNotFoundError:
        raise DataError(path, "image not found") from None
    if path.suffix.lower() == ".png":
        if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
            raise DataError(path, "corrupt PNG: no PNG signature / IHDR header")
        w = int.from_bytes(head[16:20], "big")
        h = int.from_bytes(head[20:24], "big")
        if w <= 0 or h <= 0:
            raise DataError(path, f"corrupt PNG: header says {w}x{h}")
        return w, h
    img = read_image_rgb(path)
    return int(img.shape[1]), int(img.shape[0])


def _check_png_complete(path: Path) -> None:
    """Refuse a PNG without its signature or final IEND chunk before handing it to libpng
    (which would otherwise print 'libpng error' on stderr and return nothing)."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(max(0, size - 12))
            tail = f.read(12)
    except FileNotFoundError:
        raise DataError(path, "image not found") from None
    if size == 0:
        raise DataError(path, "empty image file (0 bytes)")
    if head != PNG_SIGNATURE:
        raise DataError(path, "corrupt PNG: the file does not start with the PNG signature")
    if not tail.endswith(PNG_IEND):
        raise DataError(path, f"corrupt PNG: truncated ({size} bytes, no IEND chunk at the end)")


def _imread(path: Path, flags: int) -> np.ndarray:
    import cv2

    if path.suffix.lower() == ".png":
        _check_png_complete(path)
    elif not path.is_file():
        raise DataError(path, "image not found")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise DataError(path, "corrupt image: OpenCV could not decode it")
    return img


def read_image_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB image (greyscale is expanded to three channels)."""
    import cv2

    img = _imread(path, cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[..., ::-1])


def read_png_uint16(path: Path) -> np.ndarray:
    """(H, W) uint16 single-channel PNG (depth, surface ids)."""
    import cv2

    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2 or img.dtype != np.uint16:
        raise DataError(path, f"expected a single-channel 16-bit PNG, found {img.dtype} with shape {img.shape}")
    return img


# --------------------------------------------------------------------------------------------
# The common shape of the three KITTI readers
# --------------------------------------------------------------------------------------------



class KittiSequence(Sequence):
    """What the odometry, raw and object readers share: file lists, lazy frame loading.

    ``__init__`` of a subclass lists files and reads calibration, timestamps and poses (all
    text); images and scans are read per frame on demand. Attributes beyond :class:`Sequence`:

    - ``data_dir``: the sequence folder;
    - ``image_files`` / ``scan_files``: one per frame, same stems;
    - ``timestamps_source``: where ``timestamps_s`` came from (a file, or ``"assumed 10 Hz"``);
    - ``poses_source``: the poses file, or ``None``;
    - ``poses_problem``: why there are no poses (one line), where a poses source was looked for;
    - ``is_continuous``: ``False`` when frames are independent snapshots (object benchmark), so
      nothing should chain them with odometry or merge them into a local map;
    - ``synth_meta``: the parsed ``synth.json`` of a synthetic sequence, else ``None``.
    """

    layout: str
    data_dir: Path
    image_files: list[Path]
    scan_files: list[Path]
    timestamps_source: str
    poses_source: Path | None = None
    poses_problem: str | None = None
    is_continuous: bool = True
    synth_meta: dict | None = None
    size_image: Path | None = None
    """The image the sequence's image size was read from (the first readable one)."""

    _timestamps: np.ndarray
    _poses: np.ndarray | None = None
    _frame_ids: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.scan_files)

    @property
    def frame_ids(self) -> np.ndarray:
        """(N,) int64 frame numbers from the scan files' names (their indices where the names are
        not ascending numbers, with a warning: nothing can tell which frames are neighbours then)."""
        if self._frame_ids is None or len(self._frame_ids) != len(self.scan_files):
            ids = frame_numbers(self.scan_files)
            if ids is None:
                warn_once(f"{self.data_dir}:ids", f"{self.data_dir}: frame file names are not ascending numbers; "
                                                  "frames are taken as consecutive in name order")
                ids = np.arange(len(self.scan_files), dtype=np.int64)
            self._frame_ids = ids
        return self._frame_ids.copy()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.data_dir)!r}, frames={len(self)})"

    @property
    def timestamps_s(self) -> np.ndarray:
        return self._timestamps.copy()

    @property
    def poses_world_velo(self) -> np.ndarray | None:
        return None if self._poses is None else self._poses.copy()

    @property
    def is_synthetic(self) -> bool:
        return self.synth_meta is not None

    def frame_name(self, index: int) -> str:
        return self.scan_files[index].stem

    def calib_for(self, index: int) -> Calibration:
        """Calibration of frame ``index`` (the same for every frame except in the object layout)."""
        return self.calib

    def _open(self, path: Path) -> Path:
        return ensure_inside(self.root, path)

    def load_points(self, index: int) -> np.ndarray:
        return read_velodyne_bin(self._open(self.scan_files[index]))

    def load_image(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of frame ``index`` (without reading the scan)."""
        path = self.image_files[index]
        img = read_image_rgb(self._open(path))
        calib = self.calib_for(index)
        if (img.shape[1], img.shape[0]) != calib.image_size:
            raise DataError(
                path,
                f"image is {img.shape[1]}x{img.shape[0]} but the sequence's images are "
                f"{calib.width}x{calib.height}" + (f" (from {self.size_image.name})" if self.size_image else ""),
            )
        return img

    def check_frame(self, index: int) -> None:
        """Raise :class:`DataError` (naming the file) if frame ``index`` cannot be read, judged
        without decoding: the scan's size, the image's PNG signature, header, final IEND chunk and
        size, and (object layout) its calibration file. A frame whose pixels are damaged behind an
        intact header passes here and fails in :meth:`load_frame`."""
        problem = scan_problem(self._open(self.scan_files[index]))
        if problem is not None:
            raise problem
        path = self._open(self.image_files[index])
        if path.suffix.lower() == ".png":
            _check_png_complete(path)
        size = image_size(path)
        calib = self.calib_for(index)
        if size != calib.image_size:
            raise DataError(path, f"image is {size[0]}x{size[1]} but the sequence's images are "
                                  f"{calib.width}x{calib.height}")

    def check_frame_files(self, index: int) -> None:
        """:meth:`check_frame` judged from one ``stat`` per file, opening none: the scan's size
        (missing, empty, not a multiple of 16 bytes) and the image's presence and size (missing,
        empty). A truncated or corrupt image passes here and fails when it is read."""
        problem = scan_problem(self._open(self.scan_files[index]))
        if problem is not None:
            raise problem
        path = self._open(self.image_files[index])
        try:
            size = os.stat(path).st_size
        except FileNotFoundError:
            raise DataError(path, "image not found") from None
        except OSError as e:
            raise DataError(path, f"cannot read: {e.strerror or e}") from None
        if size == 0:
            raise DataError(path, "empty image file (0 bytes)")

    def _frame_extras(self, index: int) -> dict:
        """Subclass hook: extra Frame fields (ground truth of synthetic sequences)."""
        return {}

    def load_frame(self, index: int) -> Frame:
        n = len(self)
        if not 0 <= index < n:
            raise IndexError(f"frame {index} out of range for sequence {self.name!r} with {n} frames")
        return Frame(
            sequence=self.name,
            index=index,
            name=self.frame_name(index),
            image=self.load_image(index),
            points_velo=self.load_points(index),
            calib=self.calib_for(index),
            timestamp_s=float(self._timestamps[index]),
            T_world_velo=None if self._poses is None else self._poses[index].copy(),
            **self._frame_extras(index),
        )


def scan_problem(path: Path) -> DataError | None:
    """Why the scan ``path`` cannot be read, judged from one ``stat`` (missing, empty, size not
    a multiple of 16 bytes), as the :class:`DataError` reading it would raise; None when it
    looks readable."""
    try:
        check_bin_size(path, path.stat().st_size)
    except FileNotFoundError:
        return DataError(path, "scan file not found")
    except OSError as e:
        return DataError(path, f"cannot read: {e.strerror or e}")
    except DataError as e:
        return e
    return None


def first_readable_image(images: list[Path], image_dir: Path) -> Path:
    """The first image whose header can be read (the sequence's image size comes from it).

    A sequence whose first image is corrupt still opens (that frame alone is unreadable); one
    with no readable image at all is refused, naming the first image's problem.
    """
    first_error = None
    for p in images:
        try:
            image_size(p)
            return p
        except DataError as e:
            first_error = first_error or e
    raise DataError(image_dir, f"no readable image among its {len(images)} images (first: {first_error})")


def list_frames(data_dir: Path, image_dir: Path, scan_dir: Path) -> tuple[list[Path], list[Path]]:
    """Image and scan files of a sequence, checked to exist and pair up by stem.

    Every ``.bin`` is also checked for a size that is a non-zero multiple of 16 bytes (one
    ``stat`` per file, no reading). A bad scan costs only its own frame: it is logged here and
    reported when that frame is read (see :func:`fusionmapping.data.readable_frames`); a
    sequence in which no scan passes is refused.
    """
    for folder, what in ((scan_dir, "scan"), (image_dir, "image")):
        if not folder.is_dir():
            raise DataError(folder, f"{what} folder not found (expected inside {data_dir})")
    scans = list_files(scan_dir, (".bin",))
    if not scans:
        raise DataError(scan_dir, "velodyne folder is empty: no .bin scans")
    images = list_files(image_dir, IMAGE_SUFFIXES)
    if not images:
        raise DataError(image_dir, "image folder is empty: no .png images")
    check_matching_stems(images, scans, image_dir, scan_dir)
    problems = [str(e) for e in map(scan_problem, scans) if e is not None]
    if len(problems) == len(scans):
        raise DataError(scan_dir, f"no readable scan among its {len(scans)} scans (first: {problems[0]})")
    if problems:
        warn_once(f"{scan_dir}:{len(problems)}", f"{scan_dir}: {len(problems)} of {len(scans)} scans cannot be read; "
                  f"those frames will be skipped (first: {problems[0]})")
    return images, scans
