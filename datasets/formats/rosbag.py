"""ROS bags: a ROS 1 ``.bag`` file or a ROS 2 bag folder (``metadata.yaml`` beside its
``.db3`` or ``.mcap`` files), read through ``rosbags`` (pure Python, no ROS install).

Topics are found by message type: the camera's ``sensor_msgs/Image`` or
``sensor_msgs/CompressedImage``, the IMU's ``sensor_msgs/Imu``, and a ground truth from
``geometry_msgs/PoseStamped``, ``TransformStamped``, ``PoseWithCovarianceStamped`` or
``nav_msgs/Odometry`` (``geometry_msgs/PointStamped``, EuRoC's Leica, is kept as a
positions-only extra), else ``/tf`` (TUM RGB-D's bags): the one child frame that moves, or
the one named ``--gt-topic /tf:CHILD``. Where a bag holds several of a kind, the published layouts' names
choose (EuRoC's ``/cam0/image_raw``, TUM RGB-D's ``/camera/rgb/image_color``) or the user
names one (``--image-topic``, ``--imu-topic``, ``--gt-topic``); otherwise one line names
the bag and the candidates.

Times are the messages' header stamps (the sensors' clocks, as EuRoC's data.csv files
hold them), never the bag's record times. The ground truth is the body's (the IMU's)
where the bag has an IMU, as EuRoC's is, and the camera's where it has none.

The calibration: ``--calib`` (a Kalibr camchain or a EuRoC sensor.yaml), else the
published one for EuRoC's and TUM RGB-D's bags, else the bag's ``sensor_msgs/CameraInfo``
(intrinsics only: no camera-IMU transform). Frames stream: the camera's messages are read
one at a time in the bag's order, never the bag whole.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mono_slam.datasets.camera import (
    CameraSensor,
    PinholeEquidistant,
    PinholeRadtan,
    check_intrinsics,
    frame_rate_hz,
    read_calibration,
)
from mono_slam.datasets.errors import DatasetError, ImageError, InputError, MissingPathError
from mono_slam.datasets.formats.euroc import EUROC_CAM0, EUROC_bTc0
from mono_slam.datasets.formats.tum import KINECTS, kinect_of
from mono_slam.datasets.sequence import CameraStream, ImuData, Sequence, SequenceOptions, StreamedCameraStream
from mono_slam.datasets.trajectory import Trajectory

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
IMU_TYPES = ("sensor_msgs/msg/Imu",)
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TransformStamped",
              "geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry")  # fmt: skip
POINT_TYPES = ("geometry_msgs/msg/PointStamped",)
TF_TYPES = ("tf2_msgs/msg/TFMessage",)  # /tf: used where no pose topic is, or named as /tf or /tf:CHILD_FRAME
MOVING_M = 0.01  # a /tf child frame whose path is longer than this moves (a mocap body, not a mount)
INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
# the published layouts' topics, chosen when a bag holds several of a kind
KNOWN_IMAGE_TOPICS = ("/cam0/image_raw", "/camera/rgb/image_color")
KNOWN_IMU_TOPICS = ("/imu0",)
EUROC_RATE_HZ = 20.0


def is_bag(path: Path) -> bool:
    """A ROS 1 bag file, or a ROS 2 bag folder."""
    return (path.is_file() and path.suffix == ".bag") or (path.is_dir() and (path / "metadata.yaml").is_file())


def open_reader(bag: Path) -> Any:
    """An opened ``rosbags`` reader of ``bag``; one line naming the bag if it cannot be read."""
    from rosbags.highlevel import AnyReader

    reader = AnyReader([bag])
    try:
        reader.open()
    except Exception as e:  # rosbags raises its own ReaderError, and struct/KeyError on garbage
        raise DatasetError(bag, f"cannot be read as a ROS bag (truncated or not a bag?): {e}") from None
    return reader


def stamp_ns(msg: Any) -> int:
    """A message's header stamp in integer nanoseconds."""
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def messages(reader: Any, bag: Path, connection: Any) -> Iterator[Any]:
    """The deserialised messages of one connection, in the bag's order; a message that does
    not deserialise (a truncated bag) is one line naming the bag and the topic."""
    stream = reader.messages(connections=[connection])
    k = 0
    while True:
        try:
            _, _, raw = next(stream)
            msg = reader.deserialize(raw, connection.msgtype)
        except StopIteration:
            return
        except Exception as e:
            what = f"topic {connection.topic}: message {k} cannot be read (truncated bag?): {e}"
            raise DatasetError(bag, what) from None
        yield msg
        k += 1


def pick_topic(bag: Path, connections: list[Any], kind: str, types: tuple[str, ...], wanted: str | None,
               known: tuple[str, ...] = ()) -> Any | None:  # fmt: skip
    """The connection of ``kind`` (``image``, ``imu``, ``gt``): the one named ``wanted``,
    the only one of its types, or a published layout's; None if the bag has none."""
    if wanted is not None:
        named = [c for c in connections if c.topic == wanted]
        if not named:
            raise DatasetError(bag, f"no topic {wanted} (--{kind}-topic); the bag's topics: "
                               f"{', '.join(sorted({c.topic for c in connections}))}")  # fmt: skip
        if named[0].msgtype not in types:
            raise DatasetError(bag, f"topic {wanted} holds {named[0].msgtype}, not a {kind} message "
                               f"({', '.join(t.replace('/msg/', '/') for t in types)})")  # fmt: skip
        return named[0]
    candidates = {c.topic: c for c in connections if c.msgtype in types}
    if len(candidates) <= 1:
        return next(iter(candidates.values()), None)
    for topic in known:
        if topic in candidates:
            return candidates[topic]
    raise DatasetError(bag, f"{len(candidates)} {kind} topics ({', '.join(sorted(candidates))}): "
                       f"name one with --{kind}-topic")  # fmt: skip


def check_increasing(bag: Path, topic: str, stamps: np.ndarray) -> None:
    bad = np.flatnonzero(np.diff(stamps) <= 0) if stamps.size > 1 else np.zeros(0, int)
    if bad.size:
        k = int(bad[0]) + 1
        raise DatasetError(bag, f"topic {topic}: header stamps do not increase at message {k} "
                           f"({stamps[k - 1]} then {stamps[k]} ns)")  # fmt: skip


# --------------------------------------------------------------------------- the camera
def image_to_grey(msg: Any, msgtype: str) -> np.ndarray | None:
    """An Image or CompressedImage message as 8-bit grey (colour converted as OpenCV reads
    a colour file), or None if it does not decode."""
    if msgtype.endswith("CompressedImage"):
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            return None
    else:
        enc = str(msg.encoding).lower()
        channels = {"mono8": 1, "8uc1": 1, "bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4, "8uc3": 3}.get(enc)
        if channels is None:
            raise ValueError(f"encoding {msg.encoding!r} is not 8-bit (mono8, bgr8, rgb8, bgra8 or rgba8)")
        data = np.frombuffer(bytes(msg.data), np.uint8)
        rows = data[: int(msg.height) * int(msg.step)].reshape(int(msg.height), int(msg.step))
        img = rows[:, : int(msg.width) * channels].reshape(int(msg.height), int(msg.width), channels)
        if enc.startswith("rgb"):
            img = img[..., [2, 1, 0, 3][:channels]]
        img = img[..., 0] if channels == 1 else np.ascontiguousarray(img)
    if img.dtype != np.uint8:
        return None
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(img)


@dataclasses.dataclass
class BagCameraStream(StreamedCameraStream):
    """A camera topic of a bag, its frames decoded one at a time in the bag's order."""

    topic: str = ""
    msgtype: str = ""

    def frames_from_start(self) -> Iterator[np.ndarray | ImageError]:
        reader = open_reader(self.folder)
        try:
            connection = next(c for c in reader.connections if c.topic == self.topic)
            for k, msg in enumerate(messages(reader, self.folder, connection)):
                try:
                    img = image_to_grey(msg, self.msgtype)
                except ValueError as e:
                    yield ImageError(self.folder, f"topic {self.topic}: message {k}: {e}")
                    continue
                yield (
                    img
                    if img is not None
                    else ImageError(self.folder, f"topic {self.topic}: message {k} does not decode as an 8-bit image")
                )
        finally:
            reader.close()


def info_calibration(bag: Path, msg: Any, rate_hz: float) -> CameraSensor:
    """A ``sensor_msgs/CameraInfo``: ``k`` (3x3), ``d`` with ``plumb_bob`` / ``radtan`` or
    ``equidistant``; no camera-IMU transform (identity)."""
    K = np.asarray(msg.k, float).reshape(3, 3)
    d = [float(x) for x in msg.d]
    w, h = int(msg.width), int(msg.height)
    check_intrinsics(bag, "CameraInfo k", K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h)
    model = str(msg.distortion_model)
    if model == "equidistant" and len(d) == 4:
        lens: Any = PinholeEquidistant(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h, tuple(d))
    elif model in ("plumb_bob", "radtan", "") and len(d) in (0, 4, 5):
        lens = PinholeRadtan(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h, tuple((d + [0.0] * 5)[:5]))
    else:
        raise DatasetError(bag, f"CameraInfo distortion model {model!r} with {len(d)} coefficients is not supported "
                           "(plumb_bob or equidistant); give --calib")  # fmt: skip
    return CameraSensor(lens, rate_hz, np.eye(4), bag)


# --------------------------------------------------------------------------- the sequence
class RosBag(Sequence):
    format = "rosbag"
    label = "ROS bag"
    expects = "a ROS 1 .bag file or a ROS 2 bag folder (metadata.yaml)"
    priority = -1

    def __init__(self, root: Path, camera: CameraStream | DatasetError | None, imu: ImuData | None,
                 groundtruth: Trajectory | None,
                 positions: tuple[np.ndarray, np.ndarray] | None, topics: dict[str, str],
                 calib_from: str) -> None:  # fmt: skip
        self.root, self._camera, self._imu, self._gt = root, camera, imu, groundtruth
        self._positions, self.topics, self._calib_from = positions, topics, calib_from

    @classmethod
    def detect(cls, path: Path) -> bool:
        return is_bag(path)

    @classmethod
    def open(cls, path: Path, options: SequenceOptions) -> RosBag:
        bag = path.resolve()
        if options.groundtruth:
            raise MissingPathError(path, "a bag carries its own ground truth (no --gt; --gt-topic names its topic)")
        reader = open_reader(bag)
        try:
            return cls._read(bag, reader, options)
        finally:
            reader.close()

    @classmethod
    def _read(cls, bag: Path, reader: Any, options: SequenceOptions) -> RosBag:
        conns = list(reader.connections)
        image = pick_topic(bag, conns, "image", IMAGE_TYPES, options.image_topic, KNOWN_IMAGE_TOPICS)
        imu_conn = pick_topic(bag, conns, "imu", IMU_TYPES, options.imu_topic, KNOWN_IMU_TOPICS)
        gt_topic, _, tf_child = (options.gt_topic or "").partition(":")
        if gt_topic:
            gt_conn = pick_topic(bag, conns, "gt", POSE_TYPES + POINT_TYPES + TF_TYPES, gt_topic)
        else:  # poses first, then points, then /tf (which most bags carry beside their ground truth)
            gt_conn = (pick_topic(bag, conns, "gt", POSE_TYPES, None) or pick_topic(bag, conns, "gt", POINT_TYPES, None)
                       or pick_topic(bag, conns, "gt", TF_TYPES, None, ("/tf",)))  # fmt: skip
        topics = {k: c.topic for k, c in (("image", image), ("imu", imu_conn), ("gt", gt_conn)) if c is not None}
        imu = read_imu(bag, reader, imu_conn) if imu_conn is not None else None
        camera: CameraStream | DatasetError | None = None
        calib_from = "no camera"
        if image is not None:
            stamps = np.fromiter((stamp_ns(m) for m in messages(reader, bag, image)), np.int64)
            check_increasing(bag, image.topic, stamps)
            if stamps.size == 0:
                raise DatasetError(bag, f"topic {image.topic} holds no messages")
            try:
                sensor, calib_from = calibration(bag, reader, conns, image.topic, stamps, options, imu is not None)
            except DatasetError as e:  # raised when the camera is asked for: a ground truth alone needs none
                camera = e
            else:
                stamps = sensor.on_imu_clock(stamps)
                names = [f"{k:06d}" for k in range(stamps.size)]
                camera = BagCameraStream(
                    bag,
                    bag / image.topic.strip("/"),
                    sensor,
                    stamps,
                    names,
                    np.ones(stamps.size, bool),
                    topic=image.topic,
                    msgtype=image.msgtype,
                )
        gt, positions = None, None
        if gt_conn is not None and gt_conn.msgtype in TF_TYPES:
            gt = read_tf(bag, reader, gt_conn, tf_child or None)
            topics["gt"] = f"{gt_conn.topic}:{gt.frame}>{tf_child or gt.child}"
            gt = dataclasses.replace(gt, frame="world", child="body" if imu is not None else "cam0")
        elif gt_conn is not None:
            gt, positions = read_groundtruth(bag, reader, gt_conn, "body" if imu is not None else "cam0")
        return cls(bag, camera, imu, gt, positions, topics, calib_from)

    @property
    def name(self) -> str:
        return self.root.stem if self.root.suffix == ".bag" else self.root.name

    @property
    def camera(self) -> CameraStream | None:
        """The camera topic's stream; the bag's frames without a calibration are the one line
        that says so, raised here, when they are needed."""
        if isinstance(self._camera, DatasetError):
            raise self._camera
        return self._camera

    @property
    def imu(self) -> ImuData | None:
        return self._imu

    def why_no_imu(self) -> str:
        return f"the bag {self.root} has no sensor_msgs/Imu topic"

    @property
    def bTc_from(self) -> str:
        return self._calib_from

    def groundtruth_body(self) -> Trajectory | None:
        if self._gt is None or self._gt.child != "body":
            return super().groundtruth_body()
        return self._gt

    def groundtruth_cam0(self) -> Trajectory | None:
        if self._gt is None or self._gt.child == "cam0":
            return self._gt
        return self._gt.transformed(xTy=self.bTc, child="cam0")

    def describe(self) -> dict[str, Any]:
        info = super().describe()
        info["topics"] = dict(self.topics)
        info["calibration"] = self._calib_from
        if self._positions is not None:
            t, p = self._positions
            info["groundtruth_positions"] = {"kind": "positions only", "samples": int(t.size),
                                             **self.groundtruth_timing(t, p)}  # fmt: skip
        return info


def calibration(bag: Path, reader: Any, conns: list[Any], topic: str, stamps: np.ndarray, options: SequenceOptions,
                has_imu: bool) -> tuple[CameraSensor, str]:  # fmt: skip
    """The camera's calibration and where it came from (module docstring)."""
    rate = frame_rate_hz(stamps, EUROC_RATE_HZ)
    if options.calib:
        return read_calibration(options.calib, rate), str(options.calib)
    names = {c.topic for c in conns}
    if topic == "/cam0/image_raw" and "/imu0" in names:
        return CameraSensor(EUROC_CAM0, EUROC_RATE_HZ, EUROC_bTc0, bag), "EuRoC's published cam0 calibration"
    kinect = kinect_of(bag.name)
    if topic.startswith("/camera/rgb") and kinect is not None:
        return CameraSensor(KINECTS[kinect], rate, np.eye(4), bag), f"TUM RGB-D's published {kinect} calibration"
    namespace = topic.rsplit("/", 1)[0]
    infos = [c for c in conns if c.msgtype in INFO_TYPES and c.topic.rsplit("/", 1)[0] == namespace]
    if infos:
        first = next(messages(reader, bag, infos[0]), None)
        if first is not None:
            unknown = "; camera-IMU transform unknown: identity" if has_imu else ""
            note = f"{infos[0].topic} (intrinsics only{unknown})"
            return info_calibration(bag, first, rate), note
    raise DatasetError(bag, f"no calibration for {topic} (no CameraInfo beside it): give --calib camchain.yaml")


def read_imu(bag: Path, reader: Any, connection: Any) -> ImuData:
    t, gyro, accel = [], [], []
    for m in messages(reader, bag, connection):
        t.append(stamp_ns(m))
        gyro.append((m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z))
        accel.append((m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z))
    stamps = np.asarray(t, np.int64)
    check_increasing(bag, connection.topic, stamps)
    try:
        return ImuData(stamps, np.asarray(gyro, float).reshape(-1, 3), np.asarray(accel, float).reshape(-1, 3))
    except InputError as e:
        raise DatasetError(bag, f"topic {connection.topic}: {e}") from None


def _pose_of(msg: Any, msgtype: str) -> tuple[Any, Any]:
    if msgtype.endswith("TransformStamped"):
        return msg.transform.translation, msg.transform.rotation
    pose = msg.pose.pose if msgtype.endswith(("Odometry", "PoseWithCovarianceStamped")) else msg.pose
    return pose.position, pose.orientation


def read_groundtruth(bag: Path, reader: Any, connection: Any,
                     child: str) -> tuple[Trajectory | None, tuple[np.ndarray, np.ndarray] | None]:  # fmt: skip
    """A pose topic as a trajectory of ``child`` in the world; a point topic as positions only."""
    t, p, q = [], [], []
    for m in messages(reader, bag, connection):
        t.append(stamp_ns(m))
        if connection.msgtype in POINT_TYPES:
            p.append((m.point.x, m.point.y, m.point.z))
            continue
        pos, rot = _pose_of(m, connection.msgtype)
        p.append((pos.x, pos.y, pos.z))
        q.append((rot.x, rot.y, rot.z, rot.w))
    stamps = np.asarray(t, np.int64)
    check_increasing(bag, connection.topic, stamps)
    positions = np.asarray(p, float).reshape(-1, 3)
    if connection.msgtype in POINT_TYPES:
        return None, (stamps, positions)
    quats = np.asarray(q, float).reshape(-1, 4)
    norms = np.linalg.norm(quats, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        k = int(np.flatnonzero(np.abs(norms - 1.0) > 1e-3)[0])
        raise DatasetError(bag, f"topic {connection.topic}: message {k}'s orientation is not a unit quaternion")
    return Trajectory(stamps, positions, quats / norms[:, None], "world", child), None


# --------------------------------------------------------------------------- writing
def write_bag(seq: Sequence, out: Path, ros: int = 1, compressed: bool = False, image_topic: str = "/cam0/image_raw",
              imu_topic: str = "/imu0", gt_topic: str = "/groundtruth") -> Path:  # fmt: skip
    """Write ``seq`` as a ROS 1 bag file (``ros=1``) or a ROS 2 bag folder (``ros=2``): its
    frames (``sensor_msgs/Image`` mono8 as decoded, or ``CompressedImage`` holding the image
    files' own bytes), its IMU and its ground truth (``PoseStamped``: the body's where there is
    an IMU, else the camera's, as :class:`RosBag` reads them back), all with header stamps
    equal to the sequence's times. Used to test that a bag reads as its folder does, and to
    hand a folder to tools that take bags."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    T = store.types
    serialize = store.serialize_ros1 if ros == 1 else store.serialize_cdr
    header_type: Any = T["std_msgs/msg/Header"]
    header_fields = {f.name for f in dataclasses.fields(header_type)}  # ROS 1's has seq, ROS 2's not

    def header(t_ns: int, frame: str) -> Any:
        stamp = T["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)
        return T["std_msgs/msg/Header"](**({"seq": 0} if "seq" in header_fields else {}), stamp=stamp, frame_id=frame)

    def vector(v: np.ndarray) -> Any:
        return T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    items: list[tuple[int, str, int]] = []
    cam, imu = seq.camera, seq.imu
    gt = seq.groundtruth_body() if imu is not None else seq.groundtruth_cam0()
    if cam is not None:
        items += [(int(t), "image", k) for k, t in enumerate(cam.timestamps) if cam.on_disk[k]]
    if imu is not None:
        items += [(int(t), "imu", k) for k, t in enumerate(imu.timestamps_ns)]
    if gt is not None:
        items += [(int(t), "gt", k) for k, t in enumerate(gt.timestamps_ns)]
    items.sort()
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    writer = Writer1(out) if ros == 1 else Writer2(out, version=9)
    with writer:
        conns = {}
        for kind, topic, msgtype in (("image", image_topic, image_type), ("imu", imu_topic, "sensor_msgs/msg/Imu"),
                                     ("gt", gt_topic, "geometry_msgs/msg/PoseStamped")):  # fmt: skip
            if any(i[1] == kind for i in items):
                conns[kind] = writer.add_connection(topic, msgtype, typestore=store)
        eye9 = np.zeros(9)
        for t, kind, k in items:
            if kind == "image":
                assert cam is not None
                if compressed:
                    path = cam.image_path(k)
                    msg = T[image_type](header=header(t, "cam0"), format=path.suffix.lstrip(".") or "png",
                                        data=np.frombuffer(path.read_bytes(), np.uint8))  # fmt: skip
                else:
                    img = cam.image(k)
                    msg = T[image_type](header=header(t, "cam0"), height=img.shape[0], width=img.shape[1],
                                        encoding="mono8", is_bigendian=0, step=img.shape[1],
                                        data=np.ascontiguousarray(img).reshape(-1))  # fmt: skip
            elif kind == "imu":
                assert imu is not None
                msg = T["sensor_msgs/msg/Imu"](
                    header=header(t, "imu0"), orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                    orientation_covariance=np.r_[-1.0, np.zeros(8)], angular_velocity=vector(imu.gyro[k]),
                    angular_velocity_covariance=eye9, linear_acceleration=vector(imu.accel[k]),
                    linear_acceleration_covariance=eye9,
                )  # fmt: skip
            else:
                assert gt is not None
                p, q = gt.positions[k], gt.quaternions[k]
                pose = T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                                  w=float(q[3])),
                )  # fmt: skip
                msg = T["geometry_msgs/msg/PoseStamped"](header=header(t, "world"), pose=pose)
            writer.write(conns[kind], t, serialize(msg, msg.__msgtype__))
    return out


def read_tf(bag: Path, reader: Any, connection: Any, child: str | None) -> Trajectory:
    """A ``/tf`` topic's transforms of one child frame as a trajectory (``frame``: its
    parent, ``child``: its name): the child named, or the only one that moves."""
    series: dict[tuple[str, str], list[tuple[int, tuple[float, ...]]]] = {}
    for m in messages(reader, bag, connection):
        for tf in m.transforms:
            tr, rot = tf.transform.translation, tf.transform.rotation
            series.setdefault((str(tf.header.frame_id), str(tf.child_frame_id)), []).append(
                (stamp_ns(tf), (tr.x, tr.y, tr.z, rot.x, rot.y, rot.z, rot.w))
            )
    if child is not None:
        keys = [k for k in series if k[1].strip("/") == child.strip("/")]
        if not keys:
            raise DatasetError(bag, f"{connection.topic} has no child frame {child} (it has "
                               f"{', '.join(sorted(k[1] for k in series))})")  # fmt: skip
    else:

        def path(rows: list[tuple[int, tuple[float, ...]]]) -> float:
            p = np.asarray([r[1][:3] for r in rows])
            return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0

        keys = [k for k, rows in series.items() if path(rows) > MOVING_M]
        if len(keys) != 1:
            moving = ", ".join(f"{a}>{b}" for a, b in keys) or "none"
            raise DatasetError(bag, f"{connection.topic}: {len(keys)} child frames move ({moving}): name the ground "
                               f"truth's with --gt-topic {connection.topic}:CHILD")  # fmt: skip
    (parent, name), rows = keys[0], sorted(dict(series[keys[0]]).items())  # one transform per stamp, in time order
    values = np.asarray([r[1] for r in rows], float)
    quats = values[:, 3:] / np.linalg.norm(values[:, 3:], axis=1, keepdims=True)
    return Trajectory(np.asarray([r[0] for r in rows], np.int64), values[:, :3], quats, parent or "world", name)
