"""``fusionmapping pack``: write one training source's frames at one network resolution into a pack.

::

    fusionmapping pack --source $FM_KITTI_REAL/odometry:04 --height 192 --width 640 --out packs/04
    fusionmapping train-depth --source pack:packs/04 --height 192 --width 640 ...

The frames packed are those training would use (:func:`~fusionmapping.train.sources.development_frames`:
the source's range, evaluation-only frames left out, unreadable ones left out with one warning
line each, as is a frame found unreadable only when packing reads it); each is built by the code
training uses on raw files (the area resize of
:func:`~fusionmapping.models.inputs.resize_image`, :class:`~fusionmapping.train.datasets.LaserMask`,
:func:`~fusionmapping.train.datasets.sparse_lidar_depth`), then stored as the format of
:mod:`fusionmapping.train.pack` describes. The camera poses of every frame (kiss-icp odometry,
cached, and the ground truth where the source has one) go into the index, so a pack trains where
kiss-icp is not installed.

Atomic and resumable per shard: each shard is written to a temporary file and renamed when
complete, and the manifest records it (size, sha256) after each one; running the same command
again keeps the shards that are complete and writes the rest (a killed packing, a damaged shard).
An output folder holding a pack of another source, resolution or setting is refused.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np

from ..data.kitti_depth import ANNOTATED_DEPTH_SCALE, depth_to_png_values
from ..errors import ConfigError, DataError
from ..io import atomic_write, atomic_write_json, check_output_dir
from .datasets import LaserSource
from .pack import (
    INDEX,
    MANIFEST,
    PACK_FORMAT,
    POSE_KINDS,
    file_sha256,
    mask_settings,
    member_names,
    shard_name,
)

logger = logging.getLogger(__name__)

_PLAN_KEYS = ("format_version", "source", "source_root", "sequence", "layout", "height", "width", "image_format",
              "jpeg_quality", "mask", "shard_frames", "fingerprint", "candidates", "poses")
"""Manifest fields that make a pack what it is: a rerun with all of them equal resumes it."""
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)   # fixed member times: the same frames give the same shard bytes


def _sparse_png_params() -> list[int]:
    """OpenCV's PNG options for a sparse depth image: no row filter (a filter predicting from the
    left or above turns each isolated point into two residuals; 11 % smaller on KITTI at 192 x 640),
    deflate level 9. Any PNG reader decodes it the same."""
    import cv2

    params = [cv2.IMWRITE_PNG_COMPRESSION, 9]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):          # OpenCV >= 4.11
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    return params


_SPARSE_PNG = _sparse_png_params()


@dataclass(frozen=True)
class PackConfig:
    """Pack one training source at one network resolution (a compact, versioned sample store)."""

    source: str
    """The source to pack, ``ROOT:SEQ[:A:B]`` (:mod:`fusionmapping.train.sources`; its weight is
    given when training, ``pack:DIR@W``)."""
    height: int
    """Network input height (pixels): the pack serves runs at this resolution only."""
    width: int
    """Network input width (pixels)."""
    out: Path
    """The pack folder to write (created; a partial pack of the same settings is resumed)."""
    image_format: Literal["jpeg", "png"] = "jpeg"
    """``jpeg`` (lossy, small, as Monodepth2 trains on) or ``png`` (lossless)."""
    jpeg_quality: int = 92
    """JPEG quality (1-100; Monodepth2 converted KITTI at 92). The manifest states the error it gave."""
    laser: LaserSource = "extracted"
    """2D laser the 3D-Mask is drawn from (as ``train-depth --laser``)."""
    odometry: bool = True
    """Store the kiss-icp camera poses (``--poses odometry``, computed once and cached); ground-truth
    poses are stored whenever the source has them."""
    shard_frames: int = 64
    """Frames per shard (the unit of atomic writing and of resuming)."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        if self.height < 8 or self.width < 8:
            raise ConfigError(f"--height/--width must be at least 8 pixels, got {self.height}x{self.width}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"--jpeg-quality must be in 1..100, got {self.jpeg_quality}")
        if self.shard_frames < 1:
            raise ConfigError(f"--shard-frames must be positive, got {self.shard_frames}")


@dataclass
class PackSummary:
    """What a packing run did."""

    folder: Path
    frames: int
    """Frames in the pack."""
    shards_written: int
    shards_kept: int
    """Shards a previous run had completed, kept as they were."""
    bytes: int
    """Size of the pack folder's files (manifest, index, shards)."""
    seconds: float
    image_error: dict[str, float]
    left_out: dict[str, int]


def source_files(sequence, frames: np.ndarray, laser: str) -> list[Path]:
    """The files the packed frames are built from, which the fingerprint covers: each frame's image
    and scan (and native planar scan with ``laser="native"``), the files beside the sequence's frame
    folders and one level up (calibration, timestamps, ``synth.json``; KITTI raw's date-level
    calibration) and the ground-truth poses (file, or folder of oxts packets)."""
    images, scans = getattr(sequence, "image_files", None), getattr(sequence, "scan_files", None)
    if images is None or scans is None:
        raise ConfigError(f"{sequence.root}: the pack command reads sequences in KITTI layout (image and scan "
                          "files per frame); this source has none")
    files: set[Path] = set()
    for i in frames:
        files.update((Path(images[i]), Path(scans[i])))
        if laser == "native" and hasattr(sequence, "_gt_path"):
            files.add(Path(sequence._gt_path("laser_2d", int(i), ".bin")))
    data_dir = Path(getattr(sequence, "data_dir", sequence.root))
    for d in (data_dir, data_dir.parent):
        files.update(p for p in d.iterdir() if p.is_file())
    poses = getattr(sequence, "poses_source", None)
    if poses is not None and Path(poses).is_file():
        files.add(Path(poses))
    elif poses is not None and Path(poses).is_dir():
        files.update(p for p in Path(poses).rglob("*") if p.is_file())
    return sorted(files)


def _fingerprint(files: list[Path], root: Path) -> tuple[dict[str, np.ndarray], str]:
    """The source-file table of the index (paths relative to ``root``, size, mtime, sha256) and
    the fingerprint: sha256 of the (path, size, content sha256) list (modification times left out,
    so a copied source keeps its fingerprint)."""
    rel, size, mtime, digest = [], [], [], []
    for p in files:
        st = p.stat()
        rel.append(str(p.relative_to(root)))
        size.append(st.st_size)
        mtime.append(st.st_mtime_ns)
        digest.append(file_sha256(p))
    table = {"src_path": np.array(rel, dtype=str), "src_size": np.array(size, dtype=np.int64),
             "src_mtime_ns": np.array(mtime, dtype=np.int64), "src_sha256": np.array(digest, dtype=str)}
    text = json.dumps([[r, s, d] for r, s, d in zip(rel, size, digest)])
    return table, hashlib.sha256(text.encode()).hexdigest()


def _encode(image_rgb: np.ndarray, fmt: str, quality: int) -> tuple[bytes, np.ndarray]:
    """``(encoded bytes, the RGB image they decode to)``."""
    import cv2

    bgr = np.ascontiguousarray(image_rgb[..., ::-1])
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 9]
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", bgr, params)
    if not ok:
        raise DataError(None, f"OpenCV could not encode a {image_rgb.shape} image as {fmt}")
    decoded = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return buf.tobytes(), decoded


def _member(name: str, deflate: bool) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=_ZIP_TIME)
    info.compress_type = zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED
    return info


def write_pack(config: PackConfig, report: Callable[[str], None] = logger.info) -> PackSummary:
    """Pack ``config.source`` into ``config.out`` (or finish a partial pack of the same settings)."""
    from tqdm import tqdm

    from ..data.laser import laser_config_for
    from ..data.readable import frame_problem
    from ..data.selection import parse_frames
    from ..data.splits import evaluation_only
    from .common import camera_poses
    from .datasets import LaserMask
    from .sources import development_frames, parse_source

    t0 = time.perf_counter()
    spec = parse_source(config.source)
    if spec.kind != "kitti":
        raise ConfigError(f"--source {config.source}: the pack command packs a sequence (ROOT:SEQ[:A:B]), not a {spec.kind}")
    if spec.weight != 1.0:
        raise ConfigError(f"--source {config.source}: a pack has no sampling weight; give it when training (pack:DIR@W)")
    out = check_output_dir(config.out, what="pack folder")
    sequence, frames, left_out = development_frames(spec)
    n = len(sequence)
    range_frames = np.asarray(parse_frames(spec.frames, n, option="--source"), dtype=np.int64)
    eval_only, _ = evaluation_only(sequence)
    kept_frames = set(frames.tolist())
    unreadable = [(int(i), frame_problem(sequence, int(i)) or "") for i in range_frames
                  if not eval_only[i] and int(i) not in kept_frames]

    poses: dict[str, np.ndarray] = {}
    if config.odometry:
        report(f"{sequence.name}: kiss-icp odometry (cached after the first run)")
        poses["odometry"] = camera_poses(sequence, "odometry")
    if sequence.poses_world_velo is not None:
        poses["gt"] = camera_poses(sequence, "gt")
    if not poses:
        raise ConfigError(f"source {spec}: has no ground-truth poses and --no-odometry stores none; a pack needs camera "
                          "poses for the photometric loss")

    laser_config = laser_config_for(sequence)
    mask_fn = LaserMask(source=config.laser, laser_config=laser_config)
    files = source_files(sequence, frames, config.laser)
    source_root = Path(os.path.commonpath([str(p) for p in files]))
    if source_root.is_file():
        source_root = source_root.parent
    table, fingerprint = _fingerprint(files, source_root)
    shard_lists = [frames[k:k + config.shard_frames] for k in range(0, len(frames), config.shard_frames)]
    manifest: dict[str, Any] = {
        "kind": "fusionmapping-pack", "format_version": PACK_FORMAT, "source": str(spec),
        "source_root": str(source_root), "sequence": sequence.name, "layout": sequence.layout,
        "is_continuous": bool(getattr(sequence, "is_continuous", True)),
        "synth_meta": getattr(sequence, "synth_meta", None),
        "height": config.height, "width": config.width, "image_format": config.image_format,
        "jpeg_quality": config.jpeg_quality if config.image_format == "jpeg" else None,
        "mask": mask_settings(config.laser, laser_config, mask_fn.mask_config),
        "depth_png_scale": ANNOTATED_DEPTH_SCALE, "shard_frames": config.shard_frames, "fingerprint": fingerprint,
        "candidates": [int(i) for i in frames], "num_frames": n, "poses": sorted(poses), "complete": False,
        "shards": [{"file": shard_name(k), "candidates": [int(i) for i in fs], "frames": None, "unreadable": None,
                    "bytes": None, "sha256": None} for k, fs in enumerate(shard_lists)],
    }
    manifest = json.loads(json.dumps(manifest))
    previous = _previous_manifest(out, manifest)
    writer = _ShardWriter(sequence, mask_fn, config)
    kept = written = 0
    bar = tqdm(total=len(frames), unit="frame", desc=f"pack {sequence.name}", disable=not config.progress)
    for k, shard in enumerate(manifest["shards"]):
        old = previous["shards"][k] if previous is not None else None
        if old is not None and _shard_intact(out, old):
            manifest["shards"][k] = old
            kept += 1
        else:
            manifest["shards"][k] = writer.write(out, shard)
            written += 1
            atomic_write_json(out / MANIFEST, manifest)          # this shard is done: a rerun keeps it
        bar.update(len(shard["candidates"]))
    bar.close()

    # the frames a shard could not read are left out as those the source's check found unreadable
    packed = np.array([i for s in manifest["shards"] for i in s["frames"]], dtype=np.int64)
    unreadable += [tuple(u) for s in manifest["shards"] for u in s["unreadable"]]
    if unreadable:
        left_out = left_out | {"unreadable": len(unreadable)}
    if len(packed) == 0:
        raise DataError(getattr(sequence, "data_dir", sequence.root), f"source {spec}: no readable frame to pack")
    calib_of = getattr(sequence, "calib_for", lambda i: sequence.calib)
    calibs = [calib_of(int(i)) for i in packed]
    index = {"frame_ids": np.asarray(sequence.frame_ids, dtype=np.int64),
             "timestamps_s": np.asarray(sequence.timestamps_s, dtype=np.float64),
             "packed": packed, "range_frames": range_frames,
             "K": np.stack([c.K for c in calibs]).astype(np.float64),
             "T_cam2_velo": np.stack([c.T_cam2_velo for c in calibs]).astype(np.float64),
             "image_size": np.array([c.image_size for c in calibs], dtype=np.int64),
             "seq_K": sequence.calib.K, "seq_T_cam2_velo": sequence.calib.T_cam2_velo,
             "seq_image_size": np.array(sequence.calib.image_size, dtype=np.int64), **table}
    index |= {f"poses_{k}_world_cam2": poses[k] for k in POSE_KINDS if k in poses}
    with atomic_write(out / INDEX) as f:
        np.savez_compressed(f, **index)
    errors = [s["image_error"] for s in manifest["shards"] if s["frames"]]
    manifest |= {
        "frames": packed.tolist(), "unreadable": [list(u) for u in unreadable], "left_out": left_out,
        "index_sha256": file_sha256(out / INDEX),
        "image_error": {"mean_abs": max(e["mean_abs"] for e in errors), "max_abs": max(e["max_abs"] for e in errors),
                        "unit": "0-255 per channel; mean_abs: the worst frame's mean, max_abs: the worst pixel"},
        "complete": True,
    }
    total = sum(s["bytes"] for s in manifest["shards"]) + (out / INDEX).stat().st_size
    manifest["bytes"] = total
    atomic_write_json(out / MANIFEST, manifest)
    total += (out / MANIFEST).stat().st_size
    return PackSummary(folder=out, frames=len(packed), shards_written=written, shards_kept=kept, bytes=total,
                       seconds=time.perf_counter() - t0, image_error=manifest["image_error"], left_out=left_out)


class _ShardWriter:
    """Builds the samples of a shard's frames with the code training uses on raw files and writes
    them as one zip (atomically). A frame that cannot be read (an image damaged inside; the source
    was opened from a ``stat`` per file) is left out with one warning line, as training skips it."""

    def __init__(self, sequence, mask_fn, config: PackConfig):
        from ..data.readable import FrameSkips

        self.sequence, self.mask_fn, self.config = sequence, mask_fn, config
        self.skips = FrameSkips("pack", sequence.name)
        self.calib_of = getattr(sequence, "calib_for", lambda i: sequence.calib)

    def write(self, out: Path, shard: dict[str, Any]) -> dict[str, Any]:
        """The shard's record, complete (packed frames, unreadable ones, size, sha256, image error)."""
        import cv2

        from ..models.inputs import resize_image
        from .datasets import sparse_lidar_depth

        config, H, W = self.config, self.config.height, self.config.width
        error = {"mean_abs": 0.0, "max_abs": 0.0}
        packed, unreadable = [], []
        with atomic_write(out / shard["file"]) as f, zipfile.ZipFile(f, "w") as z:
            for i in shard["candidates"]:
                try:
                    frame = self.sequence[i]
                except DataError as e:
                    self.skips.add(i, e)
                    unreadable.append([int(i), self.skips.skipped[-1][1]])
                    continue
                expected = self.calib_of(int(i))
                if not (np.array_equal(frame.calib.K, expected.K) and frame.calib.image_size == expected.image_size):
                    raise DataError(getattr(self.sequence, "data_dir", self.sequence.root),
                                    f"frame {i}: its calibration differs from the sequence's per-frame calibration")
                calib = frame.calib.scaled(W, H)
                image = resize_image(frame.image, H, W).permute(1, 2, 0).numpy()        # (H, W, 3) uint8 RGB
                encoded, decoded = _encode(image, config.image_format, config.jpeg_quality)
                diff = np.abs(decoded.astype(np.int16) - image.astype(np.int16))
                error = {"mean_abs": max(error["mean_abs"], float(diff.mean())),
                         "max_abs": max(error["max_abs"], float(diff.max()))}
                buf = io.BytesIO()
                np.save(buf, np.ascontiguousarray(self.mask_fn(frame, calib), dtype=np.float32), allow_pickle=False)
                ok, depth_png = cv2.imencode(".png", depth_to_png_values(sparse_lidar_depth(frame.points_velo, calib)),
                                             _SPARSE_PNG)
                if not ok:
                    raise DataError(out / shard["file"], f"frame {i}: OpenCV could not encode the sparse depth PNG")
                names = member_names(i, config.image_format)
                z.writestr(_member(names[0], False), encoded)
                z.writestr(_member(names[1], True), buf.getvalue())
                z.writestr(_member(names[2], False), depth_png.tobytes())
                packed.append(int(i))
        path = out / shard["file"]
        return shard | {"frames": packed, "unreadable": unreadable, "bytes": path.stat().st_size,
                        "sha256": file_sha256(path), "image_error": error}


def _previous_manifest(out: Path, manifest: dict[str, Any]) -> dict[str, Any] | None:
    """The manifest of the pack already in ``out`` when it has the same settings (it is resumed),
    None when there is none; ConfigError when ``out`` holds something else."""
    path = out / MANIFEST
    if not path.is_file():
        if out.is_dir() and any(p.name != INDEX and not p.name.startswith(".") for p in out.iterdir()):
            raise ConfigError(f"{out}: the folder holds other files and no pack manifest; choose an empty or new --out")
        return None
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: cannot read the manifest of the pack there ({e}); remove the folder or choose "
                          "another --out") from None
    differ = [k for k in _PLAN_KEYS if old.get(k) != manifest.get(k)]
    if differ:
        shown = "; ".join(f"{k}: {str(old.get(k))[:60]} there, {str(manifest.get(k))[:60]} now" for k in differ
                          if k != "candidates") + ("; the frames differ" if "candidates" in differ else "")
        raise ConfigError(f"{path}: the folder holds a pack of another source or settings ({shown}); remove it or "
                          "choose another --out")
    return old


def _shard_intact(out: Path, record: dict[str, Any]) -> bool:
    """Whether a shard a previous run recorded is there, whole (size and sha256 as recorded)."""
    path = out / record["file"]
    return (record.get("sha256") is not None and path.is_file() and path.stat().st_size == record["bytes"]
            and file_sha256(path) == record["sha256"])


def main(argv: list[str], prog: str = "fusionmapping pack") -> int:
    import tyro

    config = tyro.cli(PackConfig, args=argv, prog=prog)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    s = write_pack(config, report=print)
    print(f"packed {s.frames} frames of {config.source} at {config.height}x{config.width} into {s.folder}: "
          f"{s.bytes / 2**20:.2f} MiB ({s.shards_written} shards written, {s.shards_kept} kept) in {s.seconds:.1f} s; "
          f"image error {s.image_error['mean_abs']:.2f} mean, {s.image_error['max_abs']:.0f} max (0-255)")
    print(json.dumps({"pack": str(s.folder), "frames": s.frames, "bytes": s.bytes, "mib": round(s.bytes / 2**20, 3),
                      "shards_written": s.shards_written, "shards_kept": s.shards_kept, "seconds": round(s.seconds, 2),
                      "image_error": s.image_error, "left_out": s.left_out}))
    return 0
