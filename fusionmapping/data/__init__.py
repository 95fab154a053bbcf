"""Sequence readers: one typed interface over KITTI odometry, KITTI raw and KITTI object layouts,
and ROS 1 / ROS 2 bags and MCAP files (:mod:`fusionmapping.data.bag`).

>>> seq = open_sequence("/data/kitti", "05")          # KITTI odometry (or a synthetic sequence)
>>> seq = open_sequence("/data/raw", "2011_09_26_drive_0001_sync")
>>> seq = open_sequence("/data/object", "object")    # training/ frames, per-frame calibration
>>> seq = open_sequence("run1.mcap", bag=BagOptions(laser_topic="/scan"))   # a bag is one sequence
>>> frame = seq[0]; points = seq.load_points(10)     # lazy: read on demand
>>> ok, skipped = readable_frames(seq)                # a bad frame costs only itself

See :mod:`fusionmapping.data.detect` for the detection rules and
:mod:`fusionmapping.data.kitti` for the checks behind every :class:`~fusionmapping.errors.DataError`.
"""

from .bag import BagSequence, open_bag
from .bag_index import BagOptions
from .detect import available_sequences, describe, open_sequence
from .kitti import KittiSequence, read_velodyne_bin
from .kitti_object import KittiObjectSequence
from .kitti_odometry import KittiOdometrySequence, cam0_poses_to_velo
from .kitti_raw import KittiRawSequence
from .readable import FrameSkips, frame_problem, readable_frames
from .types import Calibration, Frame, LaserScan, LocalMap, Mask3D, Sequence

__all__ = [
    "BagOptions",
    "BagSequence",
    "Calibration",
    "Frame",
    "FrameSkips",
    "KittiObjectSequence",
    "KittiOdometrySequence",
    "KittiRawSequence",
    "KittiSequence",
    "LaserScan",
    "LocalMap",
    "Mask3D",
    "Sequence",
    "available_sequences",
    "cam0_poses_to_velo",
    "describe",
    "frame_problem",
    "open_bag",
    "open_sequence",
    "read_velodyne_bin",
    "readable_frames",
]
