"""Import ROS 2 bag recordings (MCAP storage) as Episodes.

Supported message types, decoded by a small CDR (XCDR1, little or big endian) codec below so no ROS install
is needed: ``sensor_msgs/msg/CompressedImage`` (JPEG/PNG), ``sensor_msgs/msg/Image`` (rgb8, bgr8, rgba8,
bgra8) and ``sensor_msgs/msg/JointState``. Streams are resampled to the control rate by zero-order hold: at
each control tick, every stream contributes its latest message at or before the tick (by MCAP log time).
The ticks run from the moment every mapped stream has produced a message to the last message of the
stream that ends first, so no value is extrapolated.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re
import struct

import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from ditjax.data import codec as codec_lib
from ditjax.data.episode import Episode, EpisodeError

COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE = "sensor_msgs/msg/Image"
JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_FIELDS = ("position", "velocity", "effort")

# Message definitions as ROS 2 stores them in a bag's schema records (ros2msg encoding).
_HEADER_DEF = "builtin_interfaces/Time stamp\nstring frame_id\n"
_TIME_DEF = "int32 sec\nuint32 nanosec\n"
_DEPENDENCIES = ("=" * 80 + "\nMSG: std_msgs/Header\n" + _HEADER_DEF
                 + "=" * 80 + "\nMSG: builtin_interfaces/Time\n" + _TIME_DEF)
MSG_DEFINITIONS = {
    COMPRESSED_IMAGE: "std_msgs/Header header\nstring format\nuint8[] data\n" + _DEPENDENCIES,
    IMAGE: ("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
            "uint32 step\nuint8[] data\n" + _DEPENDENCIES),
    JOINT_STATE: ("std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
                  "float64[] effort\n" + _DEPENDENCIES),
}


# ----------------------------------------------------------------------------------------------- CDR codec


class _CdrReader:
    """Reads XCDR1 primitives; alignment is relative to the end of the 4-byte encapsulation header."""

    def __init__(self, data: bytes):
        if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
            raise ValueError("not a plain CDR message (bad encapsulation header)")
        self.endian = "<" if data[1] == 1 else ">"
        self.data, self.pos = memoryview(data)[4:], 0

    def _take(self, fmt: str, size: int):
        self.pos += -self.pos % size
        value = struct.unpack_from(self.endian + fmt, self.data, self.pos)[0]
        self.pos += size
        return value

    def u8(self):
        return self._take("B", 1)

    def i32(self):
        return self._take("i", 4)

    def u32(self):
        return self._take("I", 4)

    def string(self) -> str:
        n = self.u32()  # includes the terminating NUL
        raw = bytes(self.data[self.pos:self.pos + n])
        if len(raw) != n:
            raise ValueError("string runs past the end of the message")
        self.pos += n
        return raw[:-1].decode("utf-8") if n else ""

    def bytes_seq(self) -> bytes:
        n = self.u32()
        raw = bytes(self.data[self.pos:self.pos + n])
        if len(raw) != n:
            raise ValueError("byte sequence runs past the end of the message")
        self.pos += n
        return raw

    def f64_seq(self) -> np.ndarray:
        n = self.u32()
        if n == 0:
            return np.zeros(0)
        self.pos += -self.pos % 8
        out = np.frombuffer(self.data, dtype=self.endian + "f8", count=n, offset=self.pos).astype(np.float64)
        self.pos += 8 * n
        return out

    def header(self):
        sec, nanosec = self.i32(), self.u32()
        return sec * 1_000_000_000 + nanosec, self.string()


class _CdrWriter:
    """Writes little-endian XCDR1."""

    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def _put(self, fmt: str, size: int, value):
        self.buf += b"\x00" * (-(len(self.buf) - 4) % size)
        self.buf += struct.pack("<" + fmt, value)

    def u8(self, v):
        self._put("B", 1, v)

    def i32(self, v):
        self._put("i", 4, v)

    def u32(self, v):
        self._put("I", 4, v)

    def string(self, s: str):
        raw = s.encode("utf-8") + b"\x00"
        self.u32(len(raw))
        self.buf += raw

    def bytes_seq(self, b: bytes):
        self.u32(len(b))
        self.buf += b

    def f64_seq(self, x):
        x = np.asarray(x, "<f8")
        self.u32(len(x))
        if len(x):
            self.buf += b"\x00" * (-(len(self.buf) - 4) % 8)
            self.buf += x.tobytes()

    def header(self, stamp_ns: int, frame_id: str):
        self.i32(int(stamp_ns // 1_000_000_000))
        self.u32(int(stamp_ns % 1_000_000_000))
        self.string(frame_id)


def encode_compressed_image(stamp_ns: int, frame_id: str, fmt: str, data: bytes) -> bytes:
    w = _CdrWriter()
    w.header(stamp_ns, frame_id)
    w.string(fmt)
    w.bytes_seq(data)
    return bytes(w.buf)


def encode_image(stamp_ns: int, frame_id: str, pixels_HW3: np.ndarray, encoding: str = "rgb8") -> bytes:
    h, w_, c = pixels_HW3.shape
    w = _CdrWriter()
    w.header(stamp_ns, frame_id)
    w.u32(h)
    w.u32(w_)
    w.string(encoding)
    w.u8(0)
    w.u32(w_ * c)
    w.bytes_seq(np.ascontiguousarray(pixels_HW3, np.uint8).tobytes())
    return bytes(w.buf)


def encode_joint_state(stamp_ns: int, names, position=(), velocity=(), effort=()) -> bytes:
    w = _CdrWriter()
    w.header(stamp_ns, "")
    w.u32(len(names))
    for n in names:
        w.string(n)
    for x in (position, velocity, effort):
        w.f64_seq(x)
    return bytes(w.buf)


def decode_compressed_image(data: bytes) -> dict:
    r = _CdrReader(data)
    stamp, frame_id = r.header()
    return {"stamp_ns": stamp, "frame_id": frame_id, "format": r.string(), "data": r.bytes_seq()}


def decode_image(data: bytes) -> dict:
    r = _CdrReader(data)
    stamp, frame_id = r.header()
    out = {"stamp_ns": stamp, "frame_id": frame_id, "height": r.u32(), "width": r.u32(), "encoding": r.string()}
    out["is_bigendian"], out["step"], out["data"] = r.u8(), r.u32(), r.bytes_seq()
    return out


def decode_joint_state(data: bytes) -> dict:
    r = _CdrReader(data)
    stamp, frame_id = r.header()
    names = [r.string() for _ in range(r.u32())]
    return {"stamp_ns": stamp, "frame_id": frame_id, "name": names, "position": r.f64_seq(),
            "velocity": r.f64_seq(), "effort": r.f64_seq()}


def image_to_rgb(schema_name: str, data: bytes) -> np.ndarray:
    """uint8[H, W, 3] RGB pixels of a CDR CompressedImage or Image message."""
    if schema_name == COMPRESSED_IMAGE:
        msg = decode_compressed_image(data)
        rgb = codec_lib.decode(bytes(msg["data"]))
        if rgb is None:
            raise ValueError(f"compressed image (format {msg['format']!r}) does not decode")
        return rgb
    msg = decode_image(data)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(msg["encoding"])
    if channels is None:
        raise ValueError(f"Image encoding {msg['encoding']!r} is not supported (use rgb8, bgr8, rgba8 or bgra8)")
    h, w, step = msg["height"], msg["width"], msg["step"]
    if step < w * channels or len(msg["data"]) < h * step:
        raise ValueError(f"Image data of {len(msg['data'])} bytes is too short for {h}x{w} {msg['encoding']}")
    px = np.frombuffer(msg["data"], np.uint8, count=h * step).reshape(h, step)[:, :w * channels]
    px = px.reshape(h, w, channels)[..., :3]
    return px[..., ::-1] if msg["encoding"].startswith("bgr") else px


# ----------------------------------------------------------------------------------------------- import


@dataclasses.dataclass(frozen=True)
class TopicMap:
    """Which bag topics become which Episode streams."""

    cameras: dict  # camera name -> CompressedImage or Image topic
    proprio: str  # JointState topic
    action: str  # JointState topic
    proprio_field: str = "position"  # one of JOINT_FIELDS
    action_field: str = "position"
    proprio_joints: tuple | None = None  # joint names to keep, in order; None keeps the message's order
    action_joints: tuple | None = None

    @classmethod
    def parse(cls, entries, proprio_joints=None, action_joints=None) -> "TopicMap":
        """From CLI entries ``NAME=TOPIC`` (a camera), ``proprio=TOPIC[:FIELD]``, ``action=TOPIC[:FIELD]``."""
        cameras, streams = {}, {}
        for entry in entries:
            name, sep, topic = entry.partition("=")
            if not sep or not name or not topic:
                raise ValueError(f"--map entry {entry!r} must look like NAME=TOPIC (e.g. cam_high=/cam_high/image_raw)")
            if name in ("proprio", "action"):
                topic, _, field = topic.partition(":")
                streams[name] = (topic, field or "position")
            else:
                cameras[name] = topic
        for name in ("proprio", "action"):
            if name not in streams:
                raise ValueError(f"--map needs {name}=TOPIC[:FIELD] (a sensor_msgs/JointState topic)")
        return cls(cameras=cameras, proprio=streams["proprio"][0], proprio_field=streams["proprio"][1],
                   action=streams["action"][0], action_field=streams["action"][1],
                   proprio_joints=tuple(proprio_joints) if proprio_joints else None,
                   action_joints=tuple(action_joints) if action_joints else None)


def natural_key(path: pathlib.Path) -> list:
    """Sort key of file names with their numbers compared as numbers (rec_2 before rec_10)."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", path.name)]


def bag_files(bag) -> list[pathlib.Path]:
    """The MCAP files of a bag: the file itself, or the *.mcap files of a bag folder in split order (numbers in
    names compared as numbers: `rec_2.mcap` before `rec_10.mcap`, as ROS 2 numbers its splits)."""
    bag = pathlib.Path(bag)
    files = sorted(bag.glob("*.mcap"), key=natural_key) if bag.is_dir() else [bag]
    if not files or not all(f.is_file() for f in files):
        raise EpisodeError(f"{bag}: no ROS 2 bag MCAP file found there")
    return files


def _joint_vector(msg: dict, field: str, joints, where: str) -> np.ndarray:
    values = msg[field]
    if joints is None:
        if len(values) == 0:
            raise EpisodeError(f"{where}: JointState has no {field!r} values")
        return values
    index = {n: i for i, n in enumerate(msg["name"])}
    missing = [j for j in joints if j not in index]
    if missing or len(values) != len(msg["name"]):
        raise EpisodeError(f"{where}: JointState lacks joints {missing} or {field!r} values "
                           f"(names: {msg['name']}, {len(values)} values)")
    return values[[index[j] for j in joints]]


def _iter_bag(files, topics):
    for f in files:
        with open(f, "rb") as stream:
            try:
                for schema, channel, message in make_reader(stream).iter_messages(topics=topics):
                    yield f, schema, channel, message
            except EpisodeError:
                raise
            except Exception as e:
                raise EpisodeError(f"{f}: cannot read bag ({type(e).__name__}: {e})") from None


def import_bag(bag, topic_map: TopicMap, *, fps: float, task: str = "", instruction: str = "", robot: str = "",
               success: float = 1.0, image_size=None) -> Episode:
    """One ROS 2 bag (file or folder) -> one Episode resampled to ``fps`` (zero-order hold on log time).

    ``image_size=(H, W)`` resizes frames while importing (INTER_AREA), which bounds memory for long bags.
    """
    files = bag_files(bag)
    where = str(bag)
    vec_topics = {"proprio": topic_map.proprio, "action": topic_map.action}
    times = {t: [] for t in (*topic_map.cameras.values(), *vec_topics.values())}
    vectors = {t: [] for t in vec_topics.values()}
    types = {}
    for key in vec_topics:
        if getattr(topic_map, f"{key}_field") not in JOINT_FIELDS:
            raise EpisodeError(f"{where}: {key} field {getattr(topic_map, f'{key}_field')!r} must be one of "
                               f"{JOINT_FIELDS}")
    # Pass 1: log times of every stream, and the (small) joint vectors.
    for f, schema, channel, message in _iter_bag(files, list(times)):
        name = schema.name if schema is not None else ""
        types[channel.topic] = name
        times[channel.topic].append(message.log_time)
        if channel.topic in vectors:
            if name != JOINT_STATE:
                raise EpisodeError(f"{f}: topic {channel.topic} has type {name!r}, expected {JOINT_STATE}")
            try:
                msg = decode_joint_state(message.data)
            except (ValueError, struct.error) as e:
                raise EpisodeError(f"{f}: {channel.topic}: undecodable JointState ({e})") from None
            vectors[channel.topic].append(msg)
    for topic, ts in times.items():
        if not ts:
            raise EpisodeError(f"{where}: topic {topic} is missing or empty; the bag has no messages on it")
        if np.any(np.diff(ts) < 0):
            raise EpisodeError(f"{where}: messages of {topic} are out of time order")
    for cam, topic in topic_map.cameras.items():
        if types[topic] not in (COMPRESSED_IMAGE, IMAGE):
            raise EpisodeError(f"{where}: camera {cam} topic {topic} has type {types[topic]!r}, expected "
                               f"{COMPRESSED_IMAGE} or {IMAGE}")
    start = max(ts[0] for ts in times.values())
    end = min(ts[-1] for ts in times.values())
    if end < start:
        raise EpisodeError(f"{where}: the mapped topics do not overlap in time (one ends before another starts)")
    ticks = start + np.round(np.arange(int((end - start) * fps / 1e9) + 1) * (1e9 / fps)).astype(np.int64)
    ticks = ticks[ticks <= end]
    # Zero-order hold: the latest sample at or before each tick.
    pick = {t: np.searchsorted(np.asarray(ts, np.int64), ticks, side="right") - 1 for t, ts in times.items()}

    arrays = {}
    for key, topic in vec_topics.items():
        field, joints = getattr(topic_map, f"{key}_field"), getattr(topic_map, f"{key}_joints")
        rows = [_joint_vector(vectors[topic][i], field, joints, f"{where}: {topic}") for i in pick[topic]]
        if len({len(r) for r in rows}) != 1:
            raise EpisodeError(f"{where}: {topic} {field} vectors change length; pass joint names to select them")
        arrays[key] = np.asarray(rows, np.float32)

    # Pass 2: decode only the image messages that some tick uses.
    images = {}
    for cam, topic in topic_map.cameras.items():
        wanted = {}
        for tick, i in enumerate(pick[topic].tolist()):
            wanted.setdefault(i, []).append(tick)
        frames = [None] * len(ticks)
        count = 0
        for f, schema, channel, message in _iter_bag(files, [topic]):
            ticks_here = wanted.get(count)
            count += 1
            if ticks_here is None:
                continue
            try:
                rgb = image_to_rgb(schema.name, message.data)
            except (ValueError, struct.error) as e:
                raise EpisodeError(f"{f}: {topic} message {count - 1}: {e}") from None
            if image_size is not None:
                rgb = codec_lib.resize(rgb, image_size)
            for tick in ticks_here:
                frames[tick] = rgb
        shapes = {fr.shape for fr in frames}
        if len(shapes) != 1:
            raise EpisodeError(f"{where}: camera {cam} ({topic}) frames change size {sorted(shapes)}; pass an image size")
        images[cam] = np.stack(frames)
    return Episode(images=images, proprio=arrays["proprio"], actions=arrays["action"], task=task,
                   instruction=instruction, fps=float(fps), robot=robot, success=float(success),
                   extra={"source": "ros2", "bag": where, "start_time_ns": int(start), "topics": {
                       "cameras": dict(topic_map.cameras), "proprio": topic_map.proprio, "action": topic_map.action}})


def register_ros2_channels(writer: Writer, topics: dict) -> dict:
    """Registers ``{topic: msg type}`` as ROS 2 CDR channels of a started ``mcap`` Writer; -> {topic: id}."""
    schema_ids = {}
    out = {}
    for topic, msg_type in topics.items():
        if msg_type not in schema_ids:
            schema_ids[msg_type] = writer.register_schema(msg_type, "ros2msg", MSG_DEFINITIONS[msg_type].encode())
        out[topic] = writer.register_channel(topic, "cdr", schema_ids[msg_type])
    return out
