"""The packed sample store: one training source's frames at one network resolution, read back.

Decoding three full-size PNGs and a Velodyne scan and building the 3D-Mask and the sparse LiDAR
depth costs 70-80 ms per sample; a pack stores the result of that work once
(``fusionmapping pack``, :mod:`fusionmapping.train.pack_write`) so that a sample is three small
image decodes. A pack folder (format :data:`PACK_FORMAT`)::

    pack.json          manifest: format version, resolution, source spec, fingerprint of the source
                       files, the options the samples were built with, one record per shard
    index.npz          arrays of the whole sequence (frame numbers, timestamps, camera poses) and of
                       the packed frames (calibration), and the table of source files the fingerprint covers
    shard-00000.zip    the packed frames in ascending index order, ``shard_frames`` per shard; for frame
    shard-00001.zip    index i (position in the source sequence, 7 digits) the members
    ...                  i.jpg or i.png   (H, W, 3) image at network resolution (JPEG at the stated
                                          quality, or PNG), resized from the source with the training resize
                         i.mask.npy       (H, W) float32 3D-Mask depth, metres, 0 = unmasked (deflated)
                         i.depth.png      (H, W) uint16 sparse LiDAR depth, metres * 256 as KITTI stores
                                          depth (:mod:`fusionmapping.data.kitti_depth`; 0 = no point,
                                          at most 65535 / 256 = 255.996 m)

A :class:`PackSequence` stands for the source sequence in training: the same length, frame numbers,
layout and name (so the evaluation-only rules and the neighbour rule, :meth:`Sequence.neighbours`,
give what they give on the raw files), with only the packed frames readable, as training samples
rather than frames (:meth:`PackSequence.read`). The laser-only prior is not stored: it is a pure
function of the 3D-Mask, the calibration and the platform's ground plane
(:func:`~fusionmapping.data.laser_prior.laser_only_depth`), so the dataset computes it from the
stored mask exactly as from a freshly built one.

Where the source files are on this machine, opening a pack checks that the frames it was packed
from are unchanged (size and modification time, then the content's sha256 where those differ); a
pack that travelled without its source is used as packed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..data.kitti_depth import depth_from_png_values
from ..data.types import Calibration, Frame, Sequence
from ..errors import ConfigError, DataError

logger = logging.getLogger(__name__)

PACK_FORMAT = 1
"""Version of the pack layout this code writes and reads (``pack.json``'s ``format_version``)."""
MANIFEST = "pack.json"
INDEX = "index.npz"
POSE_KINDS = ("odometry", "gt")


def shard_name(k: int) -> str:
    return f"shard-{k:05d}.zip"


def member_names(index: int, image_format: str) -> tuple[str, str, str]:
    """``(image, mask, depth)`` member names of frame ``index`` in its shard."""
    stem = f"{index:07d}"
    return f"{stem}.{'jpg' if image_format == 'jpeg' else 'png'}", f"{stem}.mask.npy", f"{stem}.depth.png"


def mask_settings(laser: str, laser_config, mask_config) -> dict[str, Any]:
    """The JSON form of the settings a 3D-Mask is drawn with (stored in, and checked against, a pack)."""
    return json.loads(json.dumps({"laser": laser, "laser_config": dataclasses.asdict(laser_config),
                                  "mask_config": dataclasses.asdict(mask_config)}))


def file_sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@dataclass
class PackedSample:
    """One packed frame at network resolution."""

    image: np.ndarray
    """(H, W, 3) uint8 RGB."""
    calib: Calibration
    """The frame's calibration scaled to H x W (as :meth:`Calibration.scaled` gives for the raw frame)."""
    mask_depth_m: np.ndarray | None = None
    """(H, W) float32 3D-Mask depth (metres, 0 = unmasked), when asked for."""
    lidar_depth_m: np.ndarray | None = None
    """(H, W) float32 sparse LiDAR depth (metres, 0 = no point; 1/256 m steps), when asked for."""


def read_manifest(folder: Path) -> dict[str, Any]:
    """``pack.json`` of ``folder``, checked for this code's format version; DataError otherwise."""
    path = Path(folder) / MANIFEST
    if not Path(folder).is_dir():
        raise DataError(folder, "pack folder not found")
    if not path.is_file():
        raise DataError(path, "not found: the folder is not a pack (fusionmapping pack writes one)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise DataError(path, f"cannot read the pack manifest ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("kind") != "fusionmapping-pack":
        raise DataError(path, "is not a fusionmapping pack manifest")
    version = manifest.get("format_version")
    if version != PACK_FORMAT:
        raise DataError(path, f"pack format version {version}, this version reads version {PACK_FORMAT}: "
                              f"pack the source again (fusionmapping pack --source {manifest.get('source', 'SPEC')} ...)")
    missing = [k for k in _MANIFEST_FIELDS if k not in manifest]
    if missing:
        raise DataError(path, f"the pack manifest lacks {', '.join(missing)}: pack the source again")
    return manifest


_MANIFEST_FIELDS = ("source", "source_root", "sequence", "layout", "is_continuous", "height", "width", "image_format",
                    "mask", "shards", "complete")


class PackSequence(Sequence):
    """A pack opened for training: the source sequence's bookkeeping, the packed frames' samples.

    ``len``, :attr:`frame_ids`, ``layout``, ``name``, ``is_continuous`` and ``synth_meta`` are the
    source's; frames that were not packed (outside the packed range, evaluation only, unreadable
    when packed) fail :meth:`check_frame`. Shards are opened lazily, once per process (a DataLoader
    worker opens its own), and checked against the sizes in the manifest when the pack is opened.
    """

    def __init__(self, folder: Path, *, check_source: bool = True):
        self.root = self.data_dir = Path(folder)
        self.manifest_path = self.root / MANIFEST
        m = read_manifest(self.root)
        if not m.get("complete"):
            done = sum(1 for s in m.get("shards", []) if s.get("sha256"))
            raise DataError(self.manifest_path, f"packing did not finish ({done} of {len(m.get('shards', []))} shards "
                                                "written): run the same fusionmapping pack command again to resume it")
        self.manifest = m
        self.height, self.width = int(m["height"]), int(m["width"])
        self.layout = m["layout"]
        self.name = m["sequence"]
        self.is_continuous = bool(m["is_continuous"])
        self.synth_meta = m.get("synth_meta")
        self.image_format = m["image_format"]
        index_path = self.root / INDEX
        try:
            with np.load(index_path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, zlib.error, EOFError) as e:
            raise DataError(index_path, f"cannot read the pack index ({e}); pack the source again") from None
        if m.get("index_sha256") and file_sha256(index_path) != m["index_sha256"]:
            raise DataError(index_path, "does not match the manifest (changed or truncated since packing); "
                                        "pack the source again")
        self._ids = arrays["frame_ids"].astype(np.int64)
        self._timestamps = arrays["timestamps_s"].astype(np.float64)
        self._poses = {k: arrays[f"poses_{k}_world_cam2"] for k in POSE_KINDS if f"poses_{k}_world_cam2" in arrays}
        self.packed = arrays["packed"].astype(np.int64)
        """(F,) int64 indices of the packed frames, ascending."""
        self.range_frames = arrays["range_frames"].astype(np.int64)
        """(R,) int64 indices of the frames the packing source's range covered."""
        self._K, self._T, self._size = arrays["K"], arrays["T_cam2_velo"], arrays["image_size"]
        self._source_files = (arrays["src_path"], arrays["src_size"], arrays["src_mtime_ns"], arrays["src_sha256"])
        self.calib = Calibration(K=arrays["seq_K"], T_cam2_velo=arrays["seq_T_cam2_velo"],
                                 image_size=tuple(int(v) for v in arrays["seq_image_size"]))
        self._slot = np.full(len(self._ids), -1, dtype=np.int64)       # index -> position among the packed
        self._slot[self.packed] = np.arange(len(self.packed))
        self._shard_of = np.full(len(self._ids), -1, dtype=np.int64)
        self._unreadable = {int(i): str(r) for i, r in m.get("unreadable", [])}
        for k, shard in enumerate(m["shards"]):
            self._shard_of[np.asarray(shard["frames"], dtype=np.int64)] = k
            self._check_shard_file(k)
        self._zips: dict[int, zipfile.ZipFile] = {}
        self._pid = os.getpid()
        if check_source:
            self.check_source_unchanged()

    # -- the Sequence bookkeeping ----------------------------------------------------------

    def __len__(self) -> int:
        return len(self._ids)

    @property
    def frame_ids(self) -> np.ndarray:
        return self._ids.copy()

    @property
    def timestamps_s(self) -> np.ndarray:
        return self._timestamps.copy()

    def __repr__(self) -> str:
        return f"PackSequence({str(self.root)!r}, {self.name!r}, {self.height}x{self.width}, frames={len(self.packed)})"

    def load_frame(self, index: int) -> Frame:
        raise ConfigError(f"{self.root}: a pack holds training samples for train-depth at {self.height}x{self.width}, "
                          f"not frames (no Velodyne scan, no full-size image); use the source it was packed from "
                          f"({self.manifest['source']}) here")

    def check_frame(self, index: int) -> None:
        """DataError (naming the pack) unless frame ``index`` was packed."""
        if self._slot[index] >= 0:
            return
        why = self._unreadable.get(int(index))
        if why is not None:
            raise DataError(self.manifest_path, f"frame {index} was unreadable when packed ({why})")
        raise DataError(self.manifest_path, f"frame {index} is not in the pack (packed: {len(self.packed)} frames of "
                                            f"{self.manifest['source']})")

    def restrict(self, frames: np.ndarray, *, explicit: bool) -> np.ndarray:
        """The frames of ``frames`` (indices of the source sequence) that the packing source's range
        covered: an explicit range reaching beyond it is refused (ConfigError naming the pack)."""
        frames = np.asarray(frames, dtype=np.int64)
        inside = np.isin(frames, self.range_frames)
        if explicit and not inside.all():
            out = frames[~inside]
            raise ConfigError(f"{self.manifest_path}: frames {out[0]}-{out[-1]} are not in the pack (it holds frames "
                              f"{self.range_frames[0]}-{self.range_frames[-1]} of {self.manifest['source']})")
        return frames[inside]

    def camera_poses(self, kind: str) -> np.ndarray:
        """(N, 4, 4) float64 camera-2-to-world poses the pack stored (``odometry``: kiss-icp, ``gt``)."""
        if kind not in self._poses:
            hint = ("the source had no ground-truth poses; use --poses odometry" if kind == "gt" else
                    "it was packed with --no-odometry; use --poses gt or pack again")
            raise DataError(self.manifest_path, f"the pack holds no {kind} poses ({hint})")
        return self._poses[kind].astype(np.float64, copy=True)

    def check_compatible(self, *, height: int, width: int, mask: dict[str, Any] | None) -> None:
        """Refuse (DataError naming ``pack.json``) a run whose resolution or 3D-Mask settings
        (``{"laser": ..., "laser_config": ..., "mask_config": ...}`` in JSON form; None: no mask
        needed) differ from those the pack was built with."""
        if (height, width) != (self.height, self.width):
            raise DataError(self.manifest_path, f"the pack is at {self.height}x{self.width} but this run asks for "
                                                f"{height}x{width}: pack the source at that resolution "
                                                f"(fusionmapping pack --height {height} --width {width} ...)")
        if mask is not None:
            packed = self.manifest["mask"]
            differ = [k for k in ("laser", "laser_config", "mask_config") if packed.get(k) != mask.get(k)]
            if differ:
                raise DataError(self.manifest_path, "the pack's 3D-Mask was built with other settings than this run's ("
                                + "; ".join(f"{k}: packed {packed.get(k)!r}, now {mask.get(k)!r}" for k in differ)
                                + "): pack the source again with these settings")

    # -- the source's fingerprint ----------------------------------------------------------

    def check_source_unchanged(self) -> None:
        """Where the packing source is on this machine, refuse (DataError naming the file) a source
        file that changed since packing: missing, another size, or another content (a file whose
        modification time alone differs, e.g. copied, is hashed and passes when the content is the
        same). A source folder that is not here (the pack travelled) is not checked."""
        src_root = Path(self.manifest["source_root"])
        if not src_root.is_dir():
            logger.info("pack %s: its source %s is not on this machine; used as packed", self.root, src_root)
            return
        paths, sizes, mtimes, digests = self._source_files
        for rel, size, mtime, digest in zip(paths, sizes, mtimes, digests):
            path = src_root / str(rel)
            try:
                st = path.stat()
            except OSError:
                raise DataError(path, f"missing: the pack {self.root} was made from it; pack the source again") from None
            if st.st_size != int(size):
                raise DataError(path, f"changed since it was packed into {self.root} ({st.st_size} bytes, packed from "
                                      f"{int(size)}): pack the source again")
            if st.st_mtime_ns != int(mtime) and file_sha256(path) != str(digest):
                raise DataError(path, f"changed since it was packed into {self.root} (other content): pack the source again")

    # -- samples ---------------------------------------------------------------------------

    def _check_shard_file(self, k: int) -> None:
        record = self.manifest["shards"][k]
        path = self.root / record["file"]
        try:
            size = path.stat().st_size
        except OSError:
            raise DataError(path, f"shard missing from the pack ({len(record['frames'])} frames): pack the source "
                                  "again") from None
        if size != int(record["bytes"]):
            raise DataError(path, f"truncated or changed shard: {size} bytes, the manifest says {record['bytes']}; "
                                  "pack the source again")

    def _zip(self, k: int) -> zipfile.ZipFile:
        if self._pid != os.getpid():          # a forked DataLoader worker: never share a file offset
            self._zips, self._pid = {}, os.getpid()
        z = self._zips.get(k)
        if z is None:
            path = self.root / self.manifest["shards"][k]["file"]
            try:
                z = zipfile.ZipFile(path)
            except (OSError, zipfile.BadZipFile) as e:
                raise DataError(path, f"cannot read the shard ({e}): pack the source again") from None
            self._zips[k] = z
        return z

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_zips"] = {}
        return state

    def read(self, index: int, *, mask: bool = True, lidar: bool = True) -> PackedSample:
        """The packed sample of frame ``index`` (DataError naming the shard when it cannot be read)."""
        import cv2

        self.check_frame(index)
        k, slot = int(self._shard_of[index]), int(self._slot[index])
        z = self._zip(k)
        names = member_names(index, self.image_format)
        H, W = self.height, self.width
        try:
            image = cv2.imdecode(np.frombuffer(z.read(names[0]), np.uint8), cv2.IMREAD_COLOR)
            if image is None or image.shape != (H, W, 3):
                raise ValueError(f"image {names[0]} does not decode to {W}x{H} RGB")
            out = PackedSample(image=cv2.cvtColor(image, cv2.COLOR_BGR2RGB), calib=self._calibration(slot))
            if mask:
                m = np.load(io.BytesIO(z.read(names[1])), allow_pickle=False)
                if m.shape != (H, W) or m.dtype != np.float32:
                    raise ValueError(f"{names[1]} is {m.dtype} {m.shape}, not float32 {(H, W)}")
                out.mask_depth_m = m
            if lidar:
                d = cv2.imdecode(np.frombuffer(z.read(names[2]), np.uint8), cv2.IMREAD_UNCHANGED)
                if d is None or d.shape != (H, W) or d.dtype != np.uint16:
                    raise ValueError(f"{names[2]} does not decode to a {W}x{H} uint16 image")
                out.lidar_depth_m = depth_from_png_values(d)
        except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
            raise DataError(self.root / self.manifest["shards"][k]["file"],
                            f"frame {index}: {e}; the shard is damaged: pack the source again") from None
        return out

    def _calibration(self, slot: int) -> Calibration:
        base = Calibration(K=self._K[slot].astype(np.float64), T_cam2_velo=self._T[slot].astype(np.float64),
                           image_size=(int(self._size[slot, 0]), int(self._size[slot, 1])))
        return base.scaled(self.width, self.height)


def open_pack(folder: Path, *, check_source: bool = True) -> PackSequence:
    """Open the pack at ``folder`` (:class:`PackSequence`); DataError naming the file otherwise."""
    return PackSequence(Path(folder), check_source=check_source)
