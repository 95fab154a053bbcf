"""Training samples for F_est: a target frame, its neighbours, the 3D-Mask and relative poses.

A :class:`DepthDataset` wraps any :class:`~fusionmapping.data.types.Sequence` plus camera-2
poses (from LiDAR odometry or ground truth). Sample ``i`` is target frame ``t = targets[i]`` (the
frames whose neighbours are all in ``frames``; without the LiDAR term, static ones are dropped)
with sources the frames numbered ``t - 1`` and ``t + 1`` (:meth:`Sequence.neighbours`: by frame
number, so a folder with gaps in its frame numbers has no sample across a gap):

* images resized to the network resolution (area interpolation), RGB float in [0, 1];
* ``K`` of the resized image (:meth:`Calibration.scaled`);
* ``T_source_target = inv(P_source) @ P_target`` for camera-to-world poses P, i.e. the
  transform taking target-camera points into each source camera (what the warp needs);
* the 3D-Mask drawn directly at network resolution (laser scan -> :func:`build_mask` with the
  scaled calibration), metres, 0 = unmasked;
* for a network with the laser prior, the laser-only depth of that mask at network resolution
  (:func:`~fusionmapping.data.laser_prior.laser_only_depth`, the ground at the platform's height);
* optionally a sparse LiDAR depth image at network resolution (for the optional LiDAR term);
* ``photometric``: whether the platform moved enough between the target and each source for the
  photometric loss (Monodepth2 leaves static frames out of training; here a static target still
  serves the LiDAR term when there is one, and is left out otherwise).

From a pack (:mod:`fusionmapping.train.pack`) the image, the 3D-Mask and the sparse LiDAR depth are
read as packed instead of built; the prior, the poses and the neighbour rule are the same code.

Augmentation happens on whole batches (:mod:`fusionmapping.train.augment`). :class:`MixedDepthDataset`
concatenates the datasets of several training sources (:mod:`fusionmapping.train.sources`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields
from typing import Callable, Literal

import numpy as np
import torch
from torch import Tensor

from ..data.laser import GroundPlane, laser_config_for
from ..data.laser_prior import laser_only_depth
from ..data.readable import FrameSkips
from ..data.types import Calibration, Frame, Sequence, describe_gaps, sequence_neighbours
from ..errors import DataError
from ..geometry import invert_T, project, transform_points
from ..models.inputs import resize_image, to_unit_float
from .byte_cache import ByteLRU, ByteLRUView
from .pack import PackSequence, mask_settings

logger = logging.getLogger(__name__)

LaserSource = Literal["extracted", "native"]
DEFAULT_CACHE_BYTES = 64 * 2**20
"""Frame cache of a :class:`DepthDataset` (bytes per process): ~35 targets with their sources at
192 x 640, full within the first steps of a run, so memory is flat from then on."""
MaskFn = Callable[[Frame, Calibration], np.ndarray]
"""(frame, calibration at network resolution) -> (H, W) float32 3D-Mask depth in metres."""


@dataclass
class DepthBatch:
    """A batch of training samples (or one sample when the leading B is absent)."""

    image: Tensor
    """(B, 3, H, W) float32 target image, RGB in [0, 1]."""
    sources: Tensor
    """(B, S, 3, H, W) float32 source images (frames t-1, t+1)."""
    K: Tensor
    """(B, 3, 3) float32 intrinsics at H x W."""
    T_source_target: Tensor
    """(B, S, 4, 4) float32 target camera -> source camera."""
    index: Tensor
    """(B,) int64 target frame index in the sequence."""
    mask_depth_m: Tensor | None = None
    """(B, 1, H, W) float32 3D-Mask depth (metres, 0 = unmasked); None when not requested."""
    lidar_depth_m: Tensor | None = None
    """(B, 1, H, W) float32 sparse LiDAR depth (0 = no point), when requested."""
    prior_depth_m: Tensor | None = None
    """(B, 1, H, W) float32 laser-only depth of the 3D-Mask (metres), when requested."""
    photometric: Tensor | None = None
    """(B,) bool: the platform moved between the target and every source (the photometric loss
    applies); None: every sample."""
    network_image: Tensor | None = None
    """(B, 3, H, W) float32 what the network sees, when it differs from ``image`` (colour
    augmentation: the loss compares the un-augmented images, as in Monodepth2)."""

    def to(self, device: torch.device | str) -> "DepthBatch":
        return DepthBatch(**{f.name: (None if getattr(self, f.name) is None
                                      else getattr(self, f.name).to(device, non_blocking=True))
                             for f in fields(self)})

    @property
    def batch_size(self) -> int:
        return int(self.image.shape[0])


def collate_depth(samples: list[DepthBatch]) -> DepthBatch:
    """Stack single samples (no leading B) into a :class:`DepthBatch`."""
    out = {}
    for f in fields(DepthBatch):
        values = [getattr(s, f.name) for s in samples]
        out[f.name] = None if any(v is None for v in values) else torch.stack(values)
    return DepthBatch(**out)


def sparse_lidar_depth(points_velo: np.ndarray, calib: Calibration) -> np.ndarray:
    """(H, W) float32 camera-2 z-depth of the LiDAR points at ``calib``'s resolution (nearest
    point per pixel, 0 = none)."""
    W, H = calib.width, calib.height
    cam = transform_points(calib.T_cam2_velo, np.asarray(points_velo)[:, :3].astype(np.float64))
    uv, z, valid = project(calib.K, cam, min_depth_m=0.1)
    u = np.round(uv[:, 0]).astype(np.int64)
    v = np.round(uv[:, 1]).astype(np.int64)
    ok = valid & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    depth = np.full(H * W, np.inf, dtype=np.float32)
    np.minimum.at(depth, v[ok] * W + u[ok], z[ok].astype(np.float32))
    depth[np.isinf(depth)] = 0.0
    return depth.reshape(H, W)


class LaserMask:
    """The default mask function: 2D laser scan of the frame -> 3D-Mask at network resolution.

    ``source="extracted"`` slices the Velodyne scan at the laser plane (works for KITTI and
    synthetic data alike); ``"native"`` uses the frame's own planar scan (synthetic only). A real
    planar laser's scan (a bag's LaserScan) is L_t under either (:func:`~fusionmapping.data.laser.own_laser_scan`).
    """

    def __init__(self, *, source: LaserSource = "extracted", laser_config=None, mask_config=None):
        from ..data.mask import MaskConfig

        self.source = source
        self.laser_config = laser_config
        self.mask_config = mask_config if mask_config is not None else MaskConfig()

    def __call__(self, frame: Frame, calib: Calibration) -> np.ndarray:
        from ..data.laser import LaserConfig, extract_laser_scan, own_laser_scan
        from ..data.mask import build_mask

        scan = own_laser_scan(frame, self.source)
        if scan is None and self.source == "native":
            raise DataError(None, f"frame {frame.index} of sequence {frame.sequence!r} has no native "
                                  "planar laser scan (only synthetic sequences do); use --laser extracted")
        if scan is None:
            scan = extract_laser_scan(frame.points_velo, self.laser_config or LaserConfig())
        return build_mask(scan, calib, self.mask_config).depth_m.astype(np.float32)


class DepthDataset(torch.utils.data.Dataset):
    """Self-supervision samples over one sequence (see the module docstring).

    Args:
        sequence: frames to read, or a :class:`~fusionmapping.train.pack.PackSequence` (the samples
            ``fusionmapping pack`` built from a sequence with this code, at this resolution).
        poses_world_cam2: (N, 4, 4) camera-2-to-world poses, one per frame.
        height, width: network resolution.
        mask_fn: builds the 3D-Mask at network resolution; default :class:`LaserMask`.
        source_offsets: neighbours used as sources, in frame numbers (Monodepth2: -1, +1); a target
            whose neighbour is not in the folder (a gap in the frame numbers) is left out
            (``num_gapped``).
        with_mask: build the 3D-Mask (not needed by the ``none`` variant).
        with_lidar: also return the sparse LiDAR depth image.
        prior_ground: also return the laser-only depth of the 3D-Mask on this ground plane
            (:class:`~fusionmapping.data.laser.GroundPlane`, LiDAR frame); None: no prior. Needs
            ``with_mask``.
        limit: use only the first ``limit`` frames of the sequence (None: all).
        frames: the frames training may use (None: all); a target needs itself and its sources
            among them, so an evaluation-only frame is never even a source.
        min_motion_m: a target is ``photometric`` when the camera moved at least this far (metres)
            towards each source; targets below it are kept for the LiDAR term only, or left out
            when there is none.
        cache_bytes: keep the tensors of recently used frames in memory up to this many bytes
            (each frame serves as target and as source; 0 disables the cache): a bound on memory
            whatever the resolution or the number of frames (:mod:`fusionmapping.train.byte_cache`;
            one cache per process, so per DataLoader worker; the sources of a
            :class:`MixedDepthDataset` share one). A 192 x 640 target frame costs
            1.8 MB, a source frame 0.37 MB.
    """

    def __init__(self, sequence: Sequence, poses_world_cam2: np.ndarray, *, height: int, width: int,
                 mask_fn: MaskFn | None = None, source_offsets: tuple[int, ...] = (-1, 1),
                 with_mask: bool = True, with_lidar: bool = False, prior_ground: GroundPlane | None = None,
                 limit: int | None = None, frames: np.ndarray | None = None, min_motion_m: float = 0.0,
                 cache_bytes: int = DEFAULT_CACHE_BYTES):
        poses = np.asarray(poses_world_cam2, dtype=np.float64)
        n = len(sequence)
        if poses.shape != (len(sequence), 4, 4):
            raise DataError(getattr(sequence, "root", None),
                            f"need one camera pose per frame: {len(sequence)} frames but poses of shape "
                            f"{poses.shape}")
        if limit is not None:
            n = min(n, int(limit))
        lo, hi = -min(min(source_offsets), 0), max(max(source_offsets), 0)
        self.source_offsets = tuple(source_offsets)
        if n - lo - hi < 1:
            raise DataError(getattr(sequence, "root", None),
                            f"sequence {sequence.name!r} has {n} frames; self-supervision needs at least "
                            f"{lo + hi + 1} (a target and its neighbours {list(source_offsets)})")
        self.sequence = sequence
        self.poses_world_cam2 = poses
        self.height, self.width = int(height), int(width)
        if mask_fn is None:
            mask_fn = LaserMask(laser_config=laser_config_for(sequence))
        self.mask_fn = mask_fn
        self.pack = sequence if isinstance(sequence, PackSequence) else None
        if self.pack is not None:   # a pack serves its own resolution and the 3D-Mask it was packed with
            if with_mask and not isinstance(mask_fn, LaserMask):
                raise ValueError("a pack holds the 3D-Mask of the laser it was packed with; a custom mask_fn cannot apply")
            self.pack.check_compatible(height=self.height, width=self.width, mask=mask_settings(
                mask_fn.source, mask_fn.laser_config or laser_config_for(sequence), mask_fn.mask_config)
                if with_mask else None)
        self.with_mask = with_mask
        self.with_lidar = with_lidar
        if prior_ground is not None and not with_mask:
            raise ValueError("the laser prior is built from the 3D-Mask: prior_ground needs with_mask")
        self.prior_ground = prior_ground
        # sources by frame number (the one neighbour rule), -1 where not in the folder or past `limit`
        sources = np.stack([sequence_neighbours(sequence, o)[:n] for o in self.source_offsets], axis=1)
        sources[sources >= n] = -1
        targets = np.arange(n)
        has_all = np.all(sources >= 0, axis=1)
        in_range = (targets >= lo) & (targets < n - hi)
        self.num_gapped = int((in_range & ~has_all).sum())   # targets left out: a neighbour is not in the folder
        ids = getattr(sequence, "frame_ids", np.arange(len(sequence)))[:n]
        if not has_all.any():
            raise DataError(getattr(sequence, "data_dir", None) or getattr(sequence, "root", None),
                            f"sequence {sequence.name!r}: no frame has its neighbours {list(source_offsets)} "
                            f"in the folder (frame numbers {ids[0]}..{ids[-1]}, {n} frames; "
                            f"{describe_gaps(ids) or 'independent snapshots'}); "
                            "self-supervision needs consecutive frames")
        if self.num_gapped:
            logger.warning("sequence %s: %d target frame(s) left out of self-supervision: a neighbour's frame number "
                           "is not in the folder (%s)", sequence.name, self.num_gapped, describe_gaps(ids))
        targets = targets[has_all]
        if frames is not None:
            allowed = np.zeros(len(sequence), dtype=bool)
            allowed[np.asarray(frames, dtype=np.int64)] = True
            targets = targets[allowed[targets] & np.all(allowed[sources[targets]], axis=1)]
        # camera travel (m) from each target to its nearest-travelled source
        motion = np.min([np.linalg.norm(poses[sources[targets, k], :3, 3] - poses[targets, :3, 3], axis=1)
                         for k in range(len(self.source_offsets))], axis=0) if len(targets) else np.zeros(0)
        moving = motion >= min_motion_m
        self.num_static = int((~moving).sum())
        if not with_lidar:
            targets, moving = targets[moving], moving[moving]
        if len(targets) == 0:
            raise DataError(getattr(sequence, "root", None),
                            f"sequence {sequence.name!r}: no training sample left (every target lacks a usable "
                            f"neighbour or stands still, < {min_motion_m} m)")
        self.targets = targets
        self.sources = sources   # (n, S) int64 index of each frame's sources (-1: not in the folder)
        self.moving = moving
        self.cache: ByteLRU[_FrameTensors] | ByteLRUView[_FrameTensors] = ByteLRU(cache_bytes, _FrameTensors.nbytes)
        self.skips = FrameSkips("train", sequence.name)
        """Frames found unreadable when a sample read them (this process), one warning line each."""

    def __len__(self) -> int:
        return len(self.targets)

    def _frame_tensors(self, index: int, *, is_target: bool) -> "_FrameTensors":
        cached = self.cache.get(index)
        if cached is not None and (cached.is_target or not is_target):
            return cached
        try:
            image, calib, mask, lidar = self._read(index, is_target)
        except DataError as e:
            if self.pack is not None:     # a damaged pack is refused as a whole (it names its file)
                raise
            self.skips.add(index, e)
            raise _Unreadable(index) from None
        out = _FrameTensors(image=image, K=torch.from_numpy(calib.K.astype(np.float32)))
        if is_target:
            out.is_target = True
            if self.with_mask:
                out.mask = torch.from_numpy(mask).reshape(1, self.height, self.width)
            if self.prior_ground is not None:
                out.prior = torch.from_numpy(laser_only_depth(out.mask[0].numpy(), calib, self.prior_ground))[None]
            if self.with_lidar:
                out.lidar = torch.from_numpy(lidar)[None]
        self.cache.put(index, out)
        return out

    def _read(self, index: int, is_target: bool) -> tuple[Tensor, Calibration, np.ndarray | None, np.ndarray | None]:
        """``((3, H, W) uint8 image, calibration at H x W, (H, W) float32 3D-Mask or None, (H, W)
        float32 sparse LiDAR depth or None)`` of frame ``index``; mask and LiDAR depth only for a
        target that needs them. From a pack, the arrays ``fusionmapping pack`` built with this same code."""
        want_mask, want_lidar = is_target and self.with_mask, is_target and self.with_lidar
        if self.pack is not None:
            s = self.pack.read(index, mask=want_mask, lidar=want_lidar)
            return torch.from_numpy(s.image).permute(2, 0, 1).contiguous(), s.calib, s.mask_depth_m, s.lidar_depth_m
        frame = self.sequence[index]
        calib = frame.calib.scaled(self.width, self.height)
        return (resize_image(frame.image, self.height, self.width), calib,
                self.mask_fn(frame, calib) if want_mask else None,
                sparse_lidar_depth(frame.points_velo, calib) if want_lidar else None)

    def __getitem__(self, i: int) -> DepthBatch:
        """Sample ``i``. A sample one of whose frames cannot be read (an image damaged inside: the
        source opened with a ``stat`` per file, :func:`~fusionmapping.train.sources.development_frames`)
        is replaced by the next sample whose frames all read, the frame skipped with one warning
        line (:attr:`skips`): the replacement depends only on which frames are unreadable, so a
        resumed run still sees the batches of an uninterrupted one."""
        bad = set(self.skips.indices)
        for k in range(len(self)):
            j = (i + k) % len(self)
            t = int(self.targets[j])
            if t in bad or any(int(s) in bad for s in self.sources[t]):
                continue
            try:
                return self._sample(j)
            except _Unreadable as e:
                bad.add(e.index)
        raise DataError(getattr(self.sequence, "root", None), f"sequence {self.sequence.name!r}: no readable training "
                                                              f"sample left ({self.skips.summary()})")

    def _sample(self, i: int) -> DepthBatch:
        t = int(self.targets[i])
        target = self._frame_tensors(t, is_target=True)
        src = [int(j) for j in self.sources[t]]
        sources = torch.stack([to_unit_float(self._frame_tensors(j, is_target=False).image) for j in src])
        P_t = self.poses_world_cam2[t]
        T = np.stack([invert_T(self.poses_world_cam2[j]) @ P_t for j in src])  # T_f_t
        return DepthBatch(image=to_unit_float(target.image), sources=sources, K=target.K,
                          T_source_target=torch.from_numpy(T.astype(np.float32)),
                          mask_depth_m=target.mask, index=torch.tensor(t, dtype=torch.int64),
                          lidar_depth_m=target.lidar, prior_depth_m=target.prior, photometric=torch.tensor(bool(self.moving[i])))


class MixedDepthDataset(torch.utils.data.ConcatDataset):
    """The samples of several :class:`DepthDataset` (one per training source), in order, with
    the sampling probability of each (None: all equally likely)."""

    def __init__(self, datasets: list[DepthDataset], probabilities: np.ndarray | None = None):
        super().__init__(datasets)
        self.parts = datasets
        self.probabilities = probabilities
        # one frame cache for all parts: the run's memory bound is one budget, not one per source
        shared = ByteLRU(max(d.cache.max_bytes for d in datasets), _FrameTensors.nbytes)
        for k, d in enumerate(datasets):
            d.cache = shared.view(k)


class _Unreadable(Exception):
    """Frame ``index`` could not be read (already recorded in :attr:`DepthDataset.skips`)."""

    def __init__(self, index: int):
        super().__init__(index)
        self.index = index


@dataclass
class _FrameTensors:
    image: Tensor
    K: Tensor
    mask: Tensor | None = None
    lidar: Tensor | None = None
    prior: Tensor | None = None
    is_target: bool = False

    def nbytes(self) -> int:
        """Bytes of the tensors held."""
        return sum(t.element_size() * t.numel() for t in (self.image, self.K, self.mask, self.lidar, self.prior)
                   if t is not None)
