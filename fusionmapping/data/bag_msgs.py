"""Decoding of the ROS messages a bag sequence reads, once ``rosbags`` has deserialised them.

``rosbags`` turns the bytes of a message into an object with the message's fields; what it does not
do is turn those fields into arrays: pixels by ``encoding`` (``sensor_msgs/Image``) or by codec
(``sensor_msgs/CompressedImage``), points by ``fields`` (``sensor_msgs/PointCloud2``), beams by
``angle_min``/``angle_increment`` (``sensor_msgs/LaserScan``). That is done here, for ROS 1 and
ROS 2 messages alike (ROS 1 names the camera matrix ``K``, ROS 2 ``k``). Every function either
returns a well-formed array or raises :class:`ValueError` saying what is wrong; the bag reader
turns that into a :class:`~fusionmapping.errors.DataError` naming the bag and the topic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
SCAN_TYPE = "sensor_msgs/msg/LaserScan"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPE = "tf2_msgs/msg/TFMessage"

_RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3, "mono16": 1, "16UC1": 1}
"""Image encodings read, and their channel counts (``8UC3`` is taken as BGR, as OpenCV writes it)."""

# sensor_msgs/PointField datatypes -> numpy
_POINT_FIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def stamp_ns(msg) -> int:
    """The message's ``header.stamp`` in integer nanoseconds (0 where it has none)."""
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return 0
    sec = getattr(stamp, "sec", getattr(stamp, "secs", 0))
    nsec = getattr(stamp, "nanosec", getattr(stamp, "nsecs", 0))
    return int(sec) * 1_000_000_000 + int(nsec)


def frame_id(msg) -> str:
    """``header.frame_id`` without a leading ``/`` (ROS 1 tf names may carry one)."""
    return str(getattr(getattr(msg, "header", None), "frame_id", "") or "").lstrip("/")


def _as_bytes(data) -> np.ndarray:
    """(n,) uint8 view of a message's byte array (rosbags gives numpy arrays; bytes also work)."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    return np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)


def _field(msg, *names):
    """The first of ``names`` the message has (ROS 1 ``K`` / ROS 2 ``k``)."""
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise ValueError(f"message has none of the fields {', '.join(names)}")


def decode_image(msg, msgtype: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8, mono16,
    8UC1/3, 16UC1; rows may be padded to ``step``) or ``sensor_msgs/CompressedImage`` (whatever
    OpenCV decodes: png, jpeg). Grey is repeated into three channels; 16-bit grey is scaled to 8."""
    import cv2

    if msgtype == "sensor_msgs/msg/CompressedImage":
        buf = _as_bytes(msg.data)
        if buf.size == 0:
            raise ValueError("compressed image with no data")
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"compressed image ({msg.format or 'unknown format'}) OpenCV cannot decode")
        return np.ascontiguousarray(img[..., ::-1])
    enc = str(msg.encoding)
    if enc not in _RAW_CHANNELS:
        raise ValueError(f"image encoding {enc!r} is not read (read: {', '.join(_RAW_CHANNELS)})")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    ch = _RAW_CHANNELS[enc]
    wide = enc in ("mono16", "16UC1")
    bpp = ch * (2 if wide else 1)
    data = _as_bytes(msg.data)
    if h <= 0 or w <= 0 or step < w * bpp or data.size < (h - 1) * step + w * bpp:
        raise ValueError(f"image {w}x{h} {enc} with step {step} needs {h * step} bytes, has {data.size}")
    rows = np.lib.stride_tricks.as_strided(data, shape=(h, w * bpp), strides=(step, 1))
    if wide:
        grey = rows.copy().view(">u2" if msg.is_bigendian else "<u2").reshape(h, w)
        top = max(int(grey.max()), 1)
        return np.repeat((grey.astype(np.float32) * (255.0 / top)).astype(np.uint8)[..., None], 3, axis=2)
    px = rows.reshape(h, w, ch)
    if ch == 1:
        return np.repeat(px, 3, axis=2)
    if enc in ("bgr8", "bgra8", "8UC3"):
        return np.ascontiguousarray(px[..., 2::-1])
    return np.ascontiguousarray(px[..., :3])


def image_size_of(msg, msgtype: str) -> tuple[int, int]:
    """(width, height) of an image message: from its fields for a raw image, decoded for a compressed one."""
    if msgtype == "sensor_msgs/msg/Image":
        return int(msg.width), int(msg.height)
    img = decode_image(msg, msgtype)
    return int(img.shape[1]), int(img.shape[0])


def decode_cloud(msg) -> np.ndarray:
    """(N, 4) float32 points x, y, z (m) and intensity of a ``sensor_msgs/PointCloud2`` in its own
    frame; intensity 0 where the cloud has no ``intensity`` (or ``reflectance``) field; rows with
    a non-finite coordinate removed (as the KITTI reader does)."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        raise ValueError(f"PointCloud2 without field(s) {', '.join(missing)} (has {', '.join(fields) or 'none'})")
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for name in ("x", "y", "z", "intensity", "reflectance"):
        f = fields.get(name)
        if f is None or (name == "reflectance" and "intensity" in names):
            continue
        if int(f.datatype) not in _POINT_FIELD_DTYPES:
            raise ValueError(f"PointCloud2 field {name!r} has datatype {f.datatype}, not a number type")
        names.append("intensity" if name == "reflectance" else name)
        formats.append(order + _POINT_FIELD_DTYPES[int(f.datatype)])
        offsets.append(int(f.offset))
    step = int(msg.point_step)
    n = int(msg.width) * int(msg.height)
    data = _as_bytes(msg.data)
    row_step = int(msg.row_step) or int(msg.width) * step
    if step <= 0 or max(offsets) >= step or data.size < (int(msg.height) - 1) * row_step + int(msg.width) * step:
        raise ValueError(f"PointCloud2 of {n} points with point_step {step} and row_step {row_step} "
                         f"has only {data.size} bytes")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    if row_step == int(msg.width) * step:
        rec = data[: n * step].view(dtype)
    else:   # padded rows: one row at a time
        rec = np.concatenate([data[r * row_step: r * row_step + int(msg.width) * step].view(dtype)
                              for r in range(int(msg.height))])
    out = np.empty((n, 4), dtype=np.float32)
    out[:, 0], out[:, 1], out[:, 2] = rec["x"], rec["y"], rec["z"]
    out[:, 3] = rec["intensity"] if "intensity" in names else 0.0
    finite = np.isfinite(out[:, :3]).all(axis=1)
    return out if finite.all() else np.ascontiguousarray(out[finite])


@dataclass(frozen=True)
class PlanarScan:
    """A ``sensor_msgs/LaserScan`` in its own frame, with ROS's validity rules applied."""

    angles_rad: np.ndarray
    """(B,) float64 beam azimuths ``angle_min + i * angle_increment``, counter-clockwise about the
    laser frame's +z from its +x."""
    ranges_m: np.ndarray
    """(B,) float32 ranges; ``inf`` for every beam without a valid return: NaN, +-inf, or outside
    ``[range_min, range_max]`` (REP-117: -inf too close, +inf no return, NaN an erroneous reading)."""


def decode_scan(msg) -> PlanarScan:
    """:class:`PlanarScan` of a ``sensor_msgs/LaserScan``."""
    ranges = np.asarray(msg.ranges, dtype=np.float32).reshape(-1)
    inc = float(msg.angle_increment)
    if len(ranges) and not np.isfinite(inc):
        raise ValueError(f"LaserScan with angle_increment {inc}")
    angles = float(msg.angle_min) + inc * np.arange(len(ranges), dtype=np.float64)
    lo, hi = float(msg.range_min), float(msg.range_max)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(ranges) & (ranges >= lo) & (ranges <= hi) & (ranges > 0)
    return PlanarScan(angles_rad=angles, ranges_m=np.where(ok, ranges, np.float32(np.inf)).astype(np.float32))


@dataclass(frozen=True)
class CameraModel:
    """What a ``sensor_msgs/CameraInfo`` says about the image topic it belongs to."""

    K: np.ndarray
    """(3, 3) float64 camera matrix (pixels)."""
    P: np.ndarray
    """(3, 4) float64 projection matrix."""
    D: np.ndarray
    """(n,) float64 distortion coefficients (the reader uses the image as it is: a rectified topic)."""
    image_size: tuple[int, int]
    """(width, height) pixels."""
    frame_id: str
    """The optical frame the image is in (OpenCV axes: x right, y down, z forward)."""


def decode_camera_info(msg) -> CameraModel:
    """:class:`CameraModel` of a ``sensor_msgs/CameraInfo``; a ValueError for one without a usable K."""
    K = np.asarray(_field(msg, "k", "K"), dtype=np.float64).reshape(-1)
    if K.size != 9 or not np.isfinite(K).all() or K[0] <= 0 or K[4] <= 0:
        raise ValueError(f"CameraInfo with an unusable K {K.tolist()} (fx, fy must be positive)")
    P = np.asarray(_field(msg, "p", "P"), dtype=np.float64).reshape(-1)
    P = P.reshape(3, 4) if P.size == 12 and P[0] > 0 else np.c_[K.reshape(3, 3), np.zeros(3)]
    D = np.asarray(_field(msg, "d", "D"), dtype=np.float64).reshape(-1)
    return CameraModel(K=K.reshape(3, 3), P=P, D=D, image_size=(int(msg.width), int(msg.height)),
                       frame_id=frame_id(msg))


def decode_transforms(msg) -> list[tuple[str, str, int, np.ndarray]]:
    """``[(parent, child, stamp_ns, T_parent_child (4, 4) float64), ...]`` of a ``tf2_msgs/TFMessage``."""
    from scipy.spatial.transform import Rotation

    out = []
    for ts in msg.transforms:
        q = ts.transform.rotation
        t = ts.transform.translation
        quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
        if not np.isfinite(quat).all() or np.linalg.norm(quat) < 1e-9:
            raise ValueError(f"transform {ts.header.frame_id} -> {ts.child_frame_id} has quaternion {quat.tolist()}")
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(quat / np.linalg.norm(quat)).as_matrix()
        T[:3, 3] = [t.x, t.y, t.z]
        out.append((frame_id(ts), str(ts.child_frame_id).lstrip("/"), stamp_ns(ts), T))
    return out
