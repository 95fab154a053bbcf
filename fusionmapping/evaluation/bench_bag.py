"""``fusionmapping bench`` rows of the bag reader: a frame read from a bag against the folder, and
opening a 1,000-frame bag once it is indexed.

The bench's frame and its two neighbours are written into a ROS 1 bag and an MCAP file
(:mod:`fusionmapping.data.bag_write`: raw rgb8 images, float32 PointCloud2, tf_static) in a
temporary folder; ``frame_read_folder`` reads the frame from the sequence's own files (PNG decode +
scan), ``frame_read_bag_ros1`` / ``frame_read_bag_mcap`` from the bags (seek by log time,
deserialise, decode), ``frame_read_bag_mcap_png`` from an MCAP whose images are PNG
(``CompressedImage``, decoded as the folder's PNGs are), each a whole
:class:`~fusionmapping.data.types.Frame`. ``bag_open_1000``
opens a bag of 1,000 camera frames (the frame's image at a quarter of its size, 2,000-point clouds,
tf at every frame) with its index in the cache: what opening a long recording costs after the
first time.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from ..data.bag import open_bag
from ..data.bag_write import T0_NS, sequence_content, write_bag
from ..data.laser import laser_config_for
from .bench import BenchContext

OPEN_FRAMES = 1000


def _workdir(ctx: BenchContext) -> Path:
    tmp = ctx.memo("bag_tmp", lambda: tempfile.TemporaryDirectory(prefix="fm-bench-bag-"))
    return Path(tmp.name)


def _bag(ctx: BenchContext, fmt: str, compressed: bool = False) -> tuple[object, int]:
    """(opened bag of frames i-1..i+1, the bench frame's index in it); ``compressed``: PNG CompressedImage."""
    def make():
        seq, i = ctx.sequence, ctx.frame_index
        frames = [j for j in (i - 1, i, i + 1) if 0 <= j < len(seq)]
        g = laser_config_for(seq)
        scan = ctx.frame().gt_laser is not None
        content = sequence_content(seq, frames, lidar=len(ctx.frame().points_velo) > 0, scan=scan, compressed=compressed,
                                   ground_z_m=float(g.ground_z_velo_m or 0.0), ground_slope=g.ground_slope_velo)
        name = ("frames_png" if compressed else "frames") + (".bag" if fmt == "ros1" else ".mcap")
        path = write_bag(_workdir(ctx) / name, content, fmt)
        return open_bag(path), frames.index(i)
    return ctx.memo(f"bag_{fmt}_{compressed}", make)


def _read_folder(ctx: BenchContext):
    seq, i = ctx.sequence, ctx.frame_index
    return lambda: seq.load_frame(i)


def _read_bag(fmt: str, compressed: bool = False):
    def setup(ctx: BenchContext):
        bag, k = _bag(ctx, fmt, compressed)
        return lambda: bag.load_frame(k)
    return setup


def _open_long(ctx: BenchContext):
    import cv2

    f = ctx.frame()
    small = cv2.resize(f.image, (max(1, f.image.shape[1] // 4), max(1, f.image.shape[0] // 4)), interpolation=cv2.INTER_AREA)
    seq = ctx.sequence
    content = sequence_content(seq, [ctx.frame_index], lidar=len(f.points_velo) > 0, ground_z_m=-1.0)
    content.K = content.K.copy()
    content.K[:2] /= 4.0
    content.P = np.c_[content.K, np.zeros(3)]
    content.image_size = (small.shape[1], small.shape[0])
    cloud = f.points_velo[:2000]
    content.images = [(T0_NS + k * 100_000_000, small) for k in range(OPEN_FRAMES)]
    content.clouds = [(T0_NS + k * 100_000_000, cloud) for k in range(OPEN_FRAMES)] if len(cloud) else []
    base = content.tf_static[0][2]
    content.tf = [(T0_NS + k * 100_000_000, "odom", "base_link", base) for k in range(OPEN_FRAMES)]
    path = write_bag(_workdir(ctx) / "long.mcap", content, "mcap")
    open_bag(path)   # the first opening indexes the bag (cached); the timed ones read the index
    return lambda: len(open_bag(path))


def bench_stages() -> list[dict]:
    """Rows of this module (:func:`fusionmapping.evaluation.bench.register_stage` keyword arguments)."""
    return [
        dict(name="frame_read_folder", setup=_read_folder, unit="frame",
             description="Sequence.load_frame from the sequence's own files (image decode + scan): the reference "
                         "of the bag rows"),
        dict(name="frame_read_bag_ros1", setup=_read_bag("ros1"), unit="frame",
             description="the same frame from a ROS 1 bag (raw rgb8 image, PointCloud2): seek, deserialise, decode"),
        dict(name="frame_read_bag_mcap", setup=_read_bag("mcap"), unit="frame",
             description="the same from an MCAP file"),
        dict(name="frame_read_bag_mcap_png", setup=_read_bag("mcap", compressed=True), unit="frame",
             description="the same from an MCAP file whose images are PNG CompressedImage (decoded as the folder's are)"),
        dict(name="bag_open_1000", setup=_open_long, unit="open", max_repeats=5,
             description=f"open a {OPEN_FRAMES}-frame MCAP bag whose index is cached (topics, tf, sync, poses)"),
    ]
