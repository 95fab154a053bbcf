"""Opening a bag, choosing its topics and indexing it once (cached in the user cache).

A bag is a ROS 1 ``.bag``, a ROS 2 bag folder (``metadata.yaml`` beside sqlite3 ``.db3`` or
``.mcap`` files) or a lone ``.mcap`` file; ``rosbags`` reads all of them (:func:`open_reader`).

Topics (:func:`choose_topics`): one image topic (``sensor_msgs/Image`` or ``CompressedImage``),
one ``CameraInfo``, one ``LaserScan`` and one ``PointCloud2``. A flag names a topic; without it,
a type the bag holds on exactly one topic is taken, several are refused in one line listing
them (a CameraInfo is then first sought beside the image topic, ``<ns>/camera_info``). The laser
and the LiDAR may be absent; an image topic and its CameraInfo may not.

The index (:func:`build_index`, :class:`BagIndex`) is one pass over the chosen topics and tf:
per message its log time (where the bag stores it: what the reader seeks by) and its header stamp
(what frames are synchronised by), the first CameraInfo, and the whole transform tree. It is
cached in ``cache_dir()/bags/`` keyed by the bag's files (name, size, mtime) and the topics; a
later open reads only that file.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError, OutputError
from ..io import atomic_write, cache_dir
from .bag_msgs import (
    CAMERA_INFO_TYPE,
    CLOUD_TYPE,
    IMAGE_TYPES,
    SCAN_TYPE,
    TF_TYPE,
    CameraModel,
    decode_camera_info,
    decode_transforms,
    frame_id,
    stamp_ns,
)
from .bag_tf import TransformTree

log = logging.getLogger(__name__)

INDEX_VERSION = 1
"""Format of the cached index; a file of another version is rebuilt."""

NO_TOPIC = "none"
"""A topic flag set to this leaves the sensor out (``--lidar-topic none``)."""


@dataclass(frozen=True)
class BagOptions:
    """How a bag becomes a sequence: topics, calibration, synchronisation (the ``--image-topic``,
    ``--bag-calib``, ... flags of every command; None = auto-detect)."""

    image_topic: str | None = None
    """Camera topic (sensor_msgs/Image or CompressedImage); frames are its messages."""
    camera_info_topic: str | None = None
    """CameraInfo of that camera (intrinsics, image size, optical frame)."""
    laser_topic: str | None = None
    """Planar laser (sensor_msgs/LaserScan): L_t; ``none``: slice the 3D scan instead."""
    lidar_topic: str | None = None
    """3D LiDAR (sensor_msgs/PointCloud2): Map_t, LiDAR metrics, kiss-icp; ``none``: leave it out."""
    base_frame: str | None = None
    """The platform's base frame; default: base_link, else base_footprint, else base (as tf has them)."""
    calib_file: Path | None = None
    """A YAML/JSON calibration file (``fusionmapping.data.bag_calib``) overriding camera_info and tf."""
    sync_tolerance_s: float = 0.05
    """A scan belongs to a camera frame when their header stamps differ by at most this (seconds);
    a frame without one is unreadable (skipped with one warning line)."""
    kitti_lidar: bool = False
    """The LiDAR is KITTI's HDL-64E as KITTI ships its scans: kiss-icp applies KITTI's
    vertical-angle correction, as it does for KITTI folders (a KITTI drive written to a bag)."""


@dataclass
class TopicStamps:
    """The messages of one chosen topic, in the bag's order."""

    topic: str
    msgtype: str
    log_ns: np.ndarray
    """(n,) int64 time each message was logged (the bag's own clock; the reader seeks by it)."""
    stamp_ns: np.ndarray
    """(n,) int64 header stamps (the log time where a header stamp is zero)."""
    frame_id: str = ""
    """``header.frame_id`` of the first message."""


@dataclass
class BagIndex:
    """Everything a bag sequence needs before it reads a frame."""

    path: Path
    key: str
    image: TopicStamps
    laser: TopicStamps | None
    lidar: TopicStamps | None
    camera_info_topic: str | None
    camera: CameraModel | None
    tf: TransformTree = field(default_factory=TransformTree)
    other_topics: dict[str, str] = field(default_factory=dict)
    """Every topic of the bag -> its type (for messages that list them)."""


def bag_files(path: Path) -> list[Path]:
    """The files of a bag: itself, or a ROS 2 folder's files (sorted)."""
    if path.is_dir():
        return sorted(p for p in path.iterdir() if p.is_file())
    return [path]


def is_bag_path(path: Path) -> bool:
    """A ROS 1 ``.bag``, a ``.mcap`` / ``.db3`` file, or a ROS 2 bag folder (``metadata.yaml``)."""
    path = Path(path)
    if path.is_file():
        return path.suffix.lower() in (".bag", ".mcap", ".db3")
    return path.is_dir() and (path / "metadata.yaml").is_file()


def bag_name(path: Path) -> str:
    """The sequence name of a bag: its file or folder stem, made a valid id."""
    stem = path.stem if path.is_file() else path.name
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", stem).lstrip(".") or "bag"


def open_reader(path: Path):
    """An open ``rosbags.highlevel.AnyReader`` for the bag, or a one-line DataError naming it
    (missing, unindexed or truncated ROS 1 bag, broken metadata.yaml, unreadable MCAP)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE)
    try:
        reader = AnyReader([path], default_typestore=store)
        reader.open()
    except FileNotFoundError:
        raise DataError(path, "bag not found") from None
    except Exception as e:  # noqa: BLE001 - rosbags raises many types for a damaged file; one line names it
        raise DataError(path, f"not a readable bag ({type(e).__name__}: {e}); {repair_hint(path)}") from None
    return reader


def repair_hint(path: Path) -> str:
    """How a bag cut short (a recorder killed mid-write) is usually repaired, by its storage."""
    if path.suffix == ".bag":
        return "a ROS 1 bag cut short can be repaired with `rosbag reindex`"
    if path.suffix == ".mcap" or any(f.suffix == ".mcap" for f in bag_files(path)):
        return "an MCAP file cut short can be repaired with `mcap recover`"
    return "a ROS 2 bag cut short can be repaired with `ros2 bag reindex` (sqlite3: `.recover`)"


def topics_by_type(reader) -> dict[str, str]:
    """topic -> message type of every topic in the bag."""
    return {t: (info.msgtype or "?") for t, info in sorted(reader.topics.items())}


def _pick(path: Path, topics: dict[str, str], types: tuple[str, ...], flag: str, what: str, wanted: str | None,
          *, required: bool, prefer: tuple[str, ...] = ()) -> str | None:
    """The topic ``wanted`` names (checked to exist and be of ``types``), else the one topic of
    those types, else None (not required) or a one-line DataError listing the candidates."""
    short = " or ".join(t.replace("/msg/", "/") for t in types)
    if wanted is not None:
        if wanted == NO_TOPIC and not required:
            return None
        if wanted not in topics:
            raise DataError(path, f"{flag} {wanted}: no such topic (the bag has {', '.join(topics) or 'no topics'})")
        if topics[wanted] not in types:
            raise DataError(path, f"{flag} {wanted}: topic {wanted} is {topics[wanted]}, not {short}")
        return wanted
    found = [t for t, ty in topics.items() if ty in types]
    for p in prefer:
        if p in found:
            return p
    if len(found) == 1:
        return found[0]
    if len(found) > 1:
        raise DataError(path, f"several {what} topics ({', '.join(found)}): choose one with {flag}")
    if required:
        raise DataError(path, f"no {what} topic ({short}) in the bag (its topics: "
                              f"{', '.join(f'{t} [{ty}]' for t, ty in topics.items()) or 'none'})")
    return None


def choose_topics(path: Path, topics: dict[str, str], options: BagOptions) -> dict[str, str | None]:
    """``{"image", "camera_info", "laser", "lidar"} -> topic`` (None: absent) for ``options``."""
    image = _pick(path, topics, IMAGE_TYPES, "--image-topic", "camera image", options.image_topic, required=True)
    # the CameraInfo beside the image (/cam/image_raw -> /cam/camera_info; .../image_raw/compressed -> the same)
    parts = image.strip("/").split("/")
    beside = tuple("/" + "/".join(parts[:k] + ["camera_info"]) for k in range(len(parts) - 1, -1, -1))
    info = _pick(path, topics, (CAMERA_INFO_TYPE,), "--camera-info-topic", "CameraInfo", options.camera_info_topic,
                 required=False, prefer=beside)
    laser = _pick(path, topics, (SCAN_TYPE,), "--laser-topic", "LaserScan", options.laser_topic, required=False)
    lidar = _pick(path, topics, (CLOUD_TYPE,), "--lidar-topic", "PointCloud2", options.lidar_topic, required=False)
    return {"image": image, "camera_info": info, "laser": laser, "lidar": lidar}


def index_key(path: Path, chosen: dict[str, str | None]) -> str:
    """sha256 of what the index depends on: the bag's resolved path, each file's name, size and
    mtime, the chosen topics and the index format."""
    h = hashlib.sha256()
    h.update(json.dumps({"version": INDEX_VERSION, "path": str(path.resolve()), "topics": chosen},
                        sort_keys=True).encode())
    for f in bag_files(path):
        st = f.stat()
        h.update(f"{f.name}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def index_cache_path(path: Path, key: str) -> Path:
    return cache_dir() / "bags" / f"{bag_name(path)[:60]}-{key[:16]}.npz"


def build_index(reader, path: Path, chosen: dict[str, str | None], key: str) -> BagIndex:
    """One pass over the chosen topics, camera_info and tf (every message deserialised once):
    a message that cannot be deserialised, or a bag that ends inside a message, is a one-line
    DataError naming the bag and the topic."""
    topics = topics_by_type(reader)
    wanted = {t for t in chosen.values() if t} | {t for t, ty in topics.items() if ty == TF_TYPE}
    conns = [c for c in reader.connections if c.topic in wanted]
    stamps: dict[str, tuple[list[int], list[int], str]] = {t: ([], [], "") for t in chosen.values() if t}
    camera: CameraModel | None = None
    tree = TransformTree()
    topic = None
    try:
        for conn, log_ns, raw in reader.messages(connections=conns):
            topic = conn.topic
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype == TF_TYPE:
                static = topic.rstrip("/").endswith("tf_static")
                for parent, child, t, T in decode_transforms(msg):
                    tree.add(parent, child, t, T, static=static)
                continue
            if topic == chosen["camera_info"]:
                if camera is None:
                    camera = decode_camera_info(msg)
                continue
            logs, heads, fid = stamps[topic]
            logs.append(int(log_ns))
            s = stamp_ns(msg)
            heads.append(s if s > 0 else int(log_ns))
            if not fid:
                stamps[topic] = (logs, heads, frame_id(msg))
    except DataError:
        raise
    except Exception as e:  # noqa: BLE001 - a damaged bag fails inside rosbags in many ways
        where = f" (topic {topic})" if topic else ""
        raise DataError(path, f"cannot be read to the end{where}: {type(e).__name__}: {e}; the bag may be "
                              f"truncated ({repair_hint(path)})") from None
    tree.finish()

    def stamped(role: str) -> TopicStamps | None:
        t = chosen[role]
        if not t:
            return None
        logs, heads, fid = stamps[t]
        return TopicStamps(t, topics[t], np.asarray(logs, np.int64), np.asarray(heads, np.int64), fid)

    image = stamped("image")
    if len(image.log_ns) == 0:
        raise DataError(path, f"topic {image.topic}: no messages")
    return BagIndex(path=path, key=key, image=image, laser=stamped("laser"), lidar=stamped("lidar"),
                    camera_info_topic=chosen["camera_info"], camera=camera, tf=tree, other_topics=topics)


def save_index(index: BagIndex, where: Path) -> None:
    """Write the index as one ``.npz`` (arrays + a JSON head), atomically."""
    head = {"version": INDEX_VERSION, "key": index.key, "path": str(index.path),
            "camera_info_topic": index.camera_info_topic, "other_topics": index.other_topics,
            "camera": None if index.camera is None else {
                "K": index.camera.K.tolist(), "P": index.camera.P.tolist(), "D": index.camera.D.tolist(),
                "image_size": list(index.camera.image_size), "frame_id": index.camera.frame_id}}
    arrays: dict[str, np.ndarray] = dict(index.tf.to_arrays())
    for role in ("image", "laser", "lidar"):
        ts: TopicStamps | None = getattr(index, role)
        if ts is not None:
            head[role] = {"topic": ts.topic, "msgtype": ts.msgtype, "frame_id": ts.frame_id}
            arrays[f"{role}_log_ns"], arrays[f"{role}_stamp_ns"] = ts.log_ns, ts.stamp_ns
    arrays["head"] = np.array(json.dumps(head))

    with atomic_write(where, "wb") as f:
        np.savez(f, **arrays)


def load_index(where: Path, key: str, path: Path) -> BagIndex | None:
    """The cached index at ``where`` if it is intact and of ``key``, else None (logged)."""
    if not where.is_file():
        return None
    try:
        with np.load(where, allow_pickle=False) as a:
            head = json.loads(str(a["head"]))
            if head.get("version") != INDEX_VERSION or head.get("key") != key:
                return None
            roles = {}
            for role in ("image", "laser", "lidar"):
                h = head.get(role)
                roles[role] = None if h is None else TopicStamps(
                    h["topic"], h["msgtype"], np.asarray(a[f"{role}_log_ns"], np.int64),
                    np.asarray(a[f"{role}_stamp_ns"], np.int64), h.get("frame_id", ""))
            cam = head.get("camera")
            camera = None if cam is None else CameraModel(
                K=np.asarray(cam["K"], np.float64), P=np.asarray(cam["P"], np.float64),
                D=np.asarray(cam["D"], np.float64), image_size=tuple(cam["image_size"]), frame_id=cam["frame_id"])
            tree = TransformTree.from_arrays(a)
    except Exception as e:  # noqa: BLE001 - a damaged cache file is rebuilt, never fatal
        log.warning("bag index %s cannot be read (%s: %s); indexing the bag again", where, type(e).__name__, e)
        return None
    return BagIndex(path=path, key=key, image=roles["image"], laser=roles["laser"], lidar=roles["lidar"],
                    camera_info_topic=head.get("camera_info_topic"), camera=camera, tf=tree,
                    other_topics=head.get("other_topics", {}))


def index_bag(path: Path, options: BagOptions) -> tuple[object, BagIndex]:
    """``(open reader, index)`` of a bag: topics chosen for ``options``, the index read from the
    cache or built (and cached; a cache that cannot be written is logged, not fatal)."""
    reader = open_reader(path)
    try:
        chosen = choose_topics(path, topics_by_type(reader), options)
        key = index_key(path, chosen)
        where = index_cache_path(path, key)
        index = load_index(where, key, path)
        if index is None:
            log.info("indexing bag %s (topics %s); cached in %s", path, asdict_topics(chosen), where)
            index = build_index(reader, path, chosen, key)
            try:
                save_index(index, where)
            except (OSError, OutputError) as e:
                log.warning("bag index: could not write the cache %s (%s)", where, e)
    except BaseException:
        reader.close()
        raise
    return reader, index


def asdict_topics(chosen: dict[str, str | None]) -> str:
    return ", ".join(f"{k} {v}" for k, v in chosen.items() if v)


def options_dict(options: BagOptions) -> dict:
    """The options as JSON-ready values (for ``info``)."""
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(options).items()}
