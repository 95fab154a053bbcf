"""Writing a sequence into a ROS bag through rosbags (ROS 1, ROS 2 sqlite3 / MCAP, a lone MCAP).

What the bag reader's tests and ``fusionmapping bench``'s bag rows read back: :class:`BagContent`
is what a recording holds (camera frames, clouds, scans, camera_info, tf); :func:`write_bag`
writes it in one of :data:`FORMATS`; :func:`sequence_content` fills it from an opened
:class:`~fusionmapping.data.types.Sequence` (a real KITTI drive, or a synthetic one with its
native planar scan as a LaserScan), with tf_static built from the sequence's calibration:
``base_link -> velodyne`` (:data:`T_BASE_VELO`), ``-> camera_optical``, ``-> laser`` and
``-> base_footprint`` (the platform's ground plane). Images are raw ``rgb8`` (or PNG
``CompressedImage``), clouds ``x, y, z, intensity`` float32, stamps 10 Hz from :data:`T0_NS`.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

FORMATS = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap")
"""``ros1`` a .bag file; ``ros2-*`` a ROS 2 bag folder; ``mcap`` a lone .mcap file."""

T0_NS = 1_317_000_000_000_000_000
"""Stamp of the first frame (a date in 2011, as KITTI's)."""


@dataclass
class BagContent:
    image_topic: str = "/camera/image_raw"
    camera_info_topic: str | None = "/camera/camera_info"
    cloud_topic: str | None = "/velodyne_points"
    scan_topic: str | None = None
    camera_frame: str = "camera_optical"
    lidar_frame: str = "velodyne"
    laser_frame: str = "laser"
    images: list[tuple[int, np.ndarray]] = field(default_factory=list)
    """(stamp ns, (H, W, 3) uint8 RGB)."""
    compressed: bool = False
    """Write images as sensor_msgs/CompressedImage (PNG) instead of raw rgb8."""
    K: np.ndarray | None = None
    P: np.ndarray | None = None
    image_size: tuple[int, int] = (0, 0)
    clouds: list[tuple[int, np.ndarray]] = field(default_factory=list)
    """(stamp ns, (N, 4) float32 x, y, z, intensity)."""
    scans: list[tuple[int, np.ndarray, np.ndarray]] = field(default_factory=list)
    """(stamp ns, (B,) angles rad ascending evenly spaced, (B,) ranges m; inf = no return)."""
    scan_range: tuple[float, float] = (0.05, 100.0)
    tf_static: list[tuple[str, str, np.ndarray]] = field(default_factory=list)
    """(parent, child, T_parent_child)."""
    tf: list[tuple[int, str, str, np.ndarray]] = field(default_factory=list)
    extra: list[tuple[str, str]] = field(default_factory=list)
    """(topic, kind) of extra topics: kind ``image`` / ``cloud`` / ``scan`` / ``camera_info`` (one message each)."""


def _store(fmt: str):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:   # ROS 1's store lacks it; its definition is one line
        from rosbags.typesys import get_types_from_msg

        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


class _Msgs:
    """Message builders for one typestore (ROS 1 names K/P/D and has header.seq)."""

    def __init__(self, ts, ros1: bool):
        self.ts, self.ros1 = ts, ros1
        self.T = ts.types

    def header(self, t_ns: int, frame: str):
        T = self.T
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t_ns // 10**9), nanosec=int(t_ns % 10**9))
        if self.ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def image(self, t_ns, frame, rgb, compressed):
        T = self.T
        if compressed:
            import cv2

            ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
            assert ok
            return "sensor_msgs/msg/CompressedImage", T["sensor_msgs/msg/CompressedImage"](
                header=self.header(t_ns, frame), format="png", data=buf.reshape(-1).astype(np.uint8))
        h, w = rgb.shape[:2]
        return "sensor_msgs/msg/Image", T["sensor_msgs/msg/Image"](
            header=self.header(t_ns, frame), height=h, width=w, encoding="rgb8", is_bigendian=0, step=w * 3,
            data=np.ascontiguousarray(rgb).reshape(-1))

    def camera_info(self, t_ns, frame, K, P, size):
        T = self.T
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        k = np.asarray(K, np.float64).reshape(-1)
        p = np.asarray(P, np.float64).reshape(-1)
        r = np.eye(3).reshape(-1)
        fields = dict(header=self.header(t_ns, frame), height=size[1], width=size[0], distortion_model="plumb_bob",
                      binning_x=0, binning_y=0, roi=roi)
        if self.ros1:
            fields.update(D=np.zeros(5), K=k, R=r, P=p)
        else:
            fields.update(d=np.zeros(5), k=k, r=r, p=p)
        return "sensor_msgs/msg/CameraInfo", T["sensor_msgs/msg/CameraInfo"](**fields)

    def cloud(self, t_ns, frame, pts):
        T = self.T
        pts = np.ascontiguousarray(pts, dtype=np.float32)
        PF = T["sensor_msgs/msg/PointField"]
        fields = [PF(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(("x", "y", "z", "intensity"))]
        return "sensor_msgs/msg/PointCloud2", T["sensor_msgs/msg/PointCloud2"](
            header=self.header(t_ns, frame), height=1, width=len(pts), fields=fields, is_bigendian=False,
            point_step=16, row_step=16 * len(pts), data=pts.view(np.uint8).reshape(-1), is_dense=True)

    def scan(self, t_ns, frame, angles, ranges, rng):
        T = self.T
        inc = float(angles[1] - angles[0]) if len(angles) > 1 else 0.0
        return "sensor_msgs/msg/LaserScan", T["sensor_msgs/msg/LaserScan"](
            header=self.header(t_ns, frame), angle_min=float(angles[0]), angle_max=float(angles[-1]),
            angle_increment=inc, time_increment=0.0, scan_time=0.1, range_min=float(rng[0]), range_max=float(rng[1]),
            ranges=np.asarray(ranges, np.float32), intensities=np.zeros(0, np.float32))

    def tf(self, items):
        T = self.T
        out = []
        for t_ns, parent, child, M in items:
            q = Rotation.from_matrix(np.asarray(M)[:3, :3]).as_quat()
            tr = T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=float(M[0, 3]), y=float(M[1, 3]), z=float(M[2, 3])),
                rotation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
            out.append(T["geometry_msgs/msg/TransformStamped"](header=self.header(t_ns, parent), child_frame_id=child,
                                                               transform=tr))
        return "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](transforms=out)


def _messages(c: BagContent, m: _Msgs) -> list[tuple[str, int, str, object]]:
    """(topic, log time ns, msgtype, message), in time order."""
    out: list[tuple[str, int, str, object]] = []
    t_first = min([t for t, _ in c.images] + [T0_NS])
    if c.tf_static:
        out.append(("/tf_static", t_first, *m.tf([(t_first, p, ch, T) for p, ch, T in c.tf_static])))
    for t, p, ch, T in c.tf:
        out.append(("/tf", t, *m.tf([(t, p, ch, T)])))
    for t, rgb in c.images:
        out.append((c.image_topic, t, *m.image(t, c.camera_frame, rgb, c.compressed)))
        if c.camera_info_topic:
            out.append((c.camera_info_topic, t, *m.camera_info(t, c.camera_frame, c.K, c.P, c.image_size)))
    for t, pts in c.clouds:
        out.append((c.cloud_topic, t, *m.cloud(t, c.lidar_frame, pts)))
    for t, a, r in c.scans:
        out.append((c.scan_topic, t, *m.scan(t, c.laser_frame, a, r, c.scan_range)))
    for topic, kind in c.extra:
        t = t_first
        if kind == "image":
            out.append((topic, t, *m.image(t, c.camera_frame, c.images[0][1], False)))
        elif kind == "cloud":
            out.append((topic, t, *m.cloud(t, c.lidar_frame, np.zeros((1, 4), np.float32))))
        elif kind == "scan":
            out.append((topic, t, *m.scan(t, c.laser_frame, np.array([0.0, 0.1]), np.array([1.0, 1.0]), c.scan_range)))
        elif kind == "camera_info":
            out.append((topic, t, *m.camera_info(t, c.camera_frame, c.K, c.P, c.image_size)))
    out.sort(key=lambda x: x[1])
    return out


def write_bag(path: Path, content: BagContent, fmt: str) -> Path:
    """Write ``content`` as ``fmt`` at ``path`` (a .bag / .mcap file, or a ROS 2 folder); returns it."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    path = Path(path)
    ts = _store(fmt)
    m = _Msgs(ts, fmt == "ros1")
    msgs = _messages(content, m)
    folder = path.parent / f".{path.name}.rosbag2" if fmt == "mcap" else path   # a lone MCAP: written as a folder first
    if fmt == "ros1":
        writer = Writer1(path)
    else:
        plugin = StoragePlugin.SQLITE3 if fmt == "ros2-sqlite3" else StoragePlugin.MCAP
        writer = Writer2(folder, version=9, storage_plugin=plugin)
    conns: dict[tuple[str, str], object] = {}
    with writer:
        for topic, t, msgtype, msg in msgs:
            key = (topic, msgtype)
            if key not in conns:
                conns[key] = writer.add_connection(topic, msgtype, typestore=ts)
            data = ts.serialize_ros1(msg, msgtype) if fmt == "ros1" else ts.serialize_cdr(msg, msgtype)
            writer.write(conns[key], t, data)
    if fmt == "mcap":   # the lone storage file, without the folder's metadata.yaml
        inner = next(folder.glob("*.mcap"))
        shutil.move(str(inner), str(path))
        shutil.rmtree(folder)
    return path


def ground_frame(z_m: float, slope: tuple[float, float]) -> np.ndarray:
    """T_velo_footprint of the plane ``z = z_m + sx x + sy y``: origin under the sensor, z along its normal."""
    n = np.array([-slope[0], -slope[1], 1.0])
    n /= np.linalg.norm(n)
    x = np.cross([0.0, 1.0, 0.0], n)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(n, x), n], axis=1)
    T[:3, 3] = [0.0, 0.0, z_m]
    return T


T_BASE_VELO = np.array([[1.0, 0.0, 0.0, 0.81], [0.0, 1.0, 0.0, -0.32], [0.0, 0.0, 1.0, 0.80], [0, 0, 0, 1.0]])
"""base_link -> velodyne of the test bags: KITTI's IMU-to-Velodyne offset (calib_imu_to_velo.txt, inverted, rounded)."""


def sequence_content(seq, frames, *, lidar: bool = True, scan: bool = False, compressed: bool = False,
                     ground_z_m: float, ground_slope: tuple[float, float] = (0.0, 0.0),
                     dt_ns: int = 100_000_000, T_base_velo: np.ndarray = T_BASE_VELO,
                     odom: bool = False) -> BagContent:
    """A recording of ``frames`` of an opened sequence: images, camera_info (K, P2), PointCloud2
    (``lidar``) and the native planar scan as a LaserScan (``scan``), at 10 Hz, with tf_static
    base_link -> velodyne / camera_optical / laser / base_footprint from the calibration
    (``ground_z_m`` and ``ground_slope``: the ground plane in the sequence's LiDAR frame), and with
    ``odom`` the sequence's poses as tf ``odom -> base_link``."""
    c = BagContent(cloud_topic="/velodyne_points" if lidar else None, scan_topic="/scan" if scan else None,
                   compressed=compressed)
    calib = seq.calib
    c.K = calib.K
    c.P = calib.P2 if calib.P2 is not None else np.c_[calib.K, np.zeros(3)]
    c.image_size = calib.image_size
    T_base_cam = T_base_velo @ calib.T_velo_cam2
    c.tf_static = [("base_link", "velodyne", T_base_velo), ("base_link", "camera_optical", T_base_cam),
                   ("base_link", "base_footprint", T_base_velo @ ground_frame(ground_z_m, ground_slope))]
    poses = seq.poses_world_velo if odom else None
    T_velo_base = np.linalg.inv(T_base_velo)
    plane_z = None
    for j, i in enumerate(frames):
        f = seq[i]
        t = T0_NS + j * dt_ns
        c.images.append((t, f.image))
        if poses is not None:
            c.tf.append((t, "odom", "base_link", poses[i] @ T_velo_base))
        if lidar:
            c.clouds.append((t, f.points_velo))
        if scan:
            g = f.gt_laser
            plane_z = g.plane_z_velo_m
            c.scans.append((t, g.angles_rad.astype(np.float64), g.ranges_m))
    if scan:
        T_velo_laser = np.eye(4)
        T_velo_laser[2, 3] = plane_z
        c.tf_static.append(("base_link", "laser", T_base_velo @ T_velo_laser))
    return c
