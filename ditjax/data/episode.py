"""One demonstration episode <-> one MCAP file.

Layout of an episode file (format version 1), every message JSON-encoded with a jsonschema schema so that
Foxglove can display it without plugins:

- ``/camera/<name>``: ``foxglove.CompressedImage`` ({timestamp, frame_id, data (base64), format}), JPEG by
  default (``image_codec="png"`` for lossless), one message per control step.
- ``/proprio`` and ``/action``: ``ditjax.FloatArray`` ({timestamp, data: [float, ...]}), one per step. Values
  are float32 written as their exact decimal repr, so they round-trip bit for bit.
- log time = publish time = ``round(step * 1e9 / fps)`` integer nanoseconds (the control rate).
- one metadata record named ``"ditjax"`` with string values: task, instruction, fps, robot, success,
  num_steps, proprio_dim, action_dim, cameras (JSON list), image_shapes (JSON {cam: [H, W]}),
  image_codec, extra (JSON), format_version.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import pathlib
import re
import uuid

import numpy as np

from ditjax.data import codec as codec_lib
from ditjax.errors import InputError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

FORMAT_VERSION = 1
METADATA_NAME = "ditjax"
CAMERA_TOPIC_PREFIX = "/camera/"
PROPRIO_TOPIC = "/proprio"
ACTION_TOPIC = "/action"
IMAGE_CODECS = ("jpeg", "png")

_CAMERA_NAME_RE = re.compile(r"^[A-Za-z0-9_]+$")

# Foxglove's published JSON schema for foxglove.CompressedImage (bytes fields are base64 strings in JSON).
_IMAGE_SCHEMA = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
        },
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}
_ARRAY_SCHEMA = {
    "title": "ditjax.FloatArray",
    "description": "A float32 vector for one control step",
    "type": "object",
    "properties": {
        "timestamp": _IMAGE_SCHEMA["properties"]["timestamp"],
        "data": {"type": "array", "items": {"type": "number"}},
    },
}


class EpisodeError(InputError, ValueError):
    """An episode file or Episode object is malformed; the message names the file and the problem."""


@dataclasses.dataclass
class Episode:
    """One demonstration: T control steps of images, proprioception and actions, plus metadata."""

    images: dict[str, np.ndarray]  # camera name -> uint8[T, H, W, 3]
    proprio: np.ndarray  # float32[T, P]
    actions: np.ndarray  # float32[T, A]
    task: str
    instruction: str
    fps: float
    robot: str
    success: float  # in [0, 1]
    extra: dict = dataclasses.field(default_factory=dict)  # JSON-serialisable metadata

    @property
    def num_steps(self) -> int:
        return int(np.shape(self.proprio)[0])

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.images)


@dataclasses.dataclass(frozen=True)
class EpisodeInfo:
    """What an episode file declares, read from its metadata and summary without decoding images."""

    path: str
    task: str
    instruction: str
    fps: float
    robot: str
    success: float
    num_steps: int
    proprio_dim: int
    action_dim: int
    cameras: tuple[str, ...]
    image_shapes: dict  # camera -> (H, W)
    image_codec: str
    extra: dict
    topic_counts: dict  # topic -> number of messages (from the MCAP statistics record)


def episode_paths(data_dir) -> list[pathlib.Path]:
    """Episode files of a dataset folder, in name order (``episode_000000.mcap``, ...)."""
    data_dir = pathlib.Path(data_dir)
    if not data_dir.is_dir():
        raise FileNotFoundError(f"dataset folder {str(data_dir)!r} does not exist or is not a folder")
    return sorted(p for p in data_dir.glob("*.mcap") if p.is_file())


def episode_path(data_dir, index: int) -> pathlib.Path:
    """The conventional file name of episode ``index`` in ``data_dir``."""
    return pathlib.Path(data_dir) / f"episode_{index:06d}.mcap"


def step_times_ns(num_steps: int, fps: float) -> np.ndarray:
    """Integer-nanosecond log times of each control step."""
    return np.round(np.arange(num_steps) * (1e9 / fps)).astype(np.int64)


# ----------------------------------------------------------------------------------------------- writing


def _checked_arrays(episode: Episode, where: str):
    """Validates an Episode before writing; returns (proprio f32, actions f32, images)."""
    proprio = np.asarray(episode.proprio)
    actions = np.asarray(episode.actions)
    for name, x in (("proprio", proprio), ("actions", actions)):
        if x.ndim != 2:
            raise EpisodeError(f"{where}: {name} must be [T, dim], got shape {x.shape}")
        if not np.issubdtype(x.dtype, np.number):
            raise EpisodeError(f"{where}: {name} must be numeric, got dtype {x.dtype}")
        if not np.all(np.isfinite(x)):
            raise EpisodeError(f"{where}: {name} contains NaN or Inf at steps "
                               f"{np.nonzero(~np.isfinite(x).all(1))[0][:10].tolist()}")
    num_steps = proprio.shape[0]
    if num_steps < 1:
        raise EpisodeError(f"{where}: an episode needs at least one step, got T=0")
    if actions.shape[0] != num_steps:
        raise EpisodeError(f"{where}: proprio has {num_steps} steps but actions has {actions.shape[0]}")
    images = {}
    for cam, img in episode.images.items():
        if not isinstance(cam, str) or not _CAMERA_NAME_RE.match(cam):
            raise EpisodeError(f"{where}: camera name {cam!r} must be non-empty letters, digits or '_'")
        img = np.asarray(img)
        if img.dtype != np.uint8 or img.ndim != 4 or img.shape[-1] != 3:
            raise EpisodeError(f"{where}: images[{cam!r}] must be uint8[T, H, W, 3], got {img.dtype}{list(img.shape)}")
        if img.shape[0] != num_steps:
            raise EpisodeError(f"{where}: images[{cam!r}] has {img.shape[0]} frames but the episode has "
                               f"{num_steps} steps")
        images[cam] = img
    if not (np.isfinite(episode.fps) and episode.fps > 0):
        raise EpisodeError(f"{where}: fps must be a positive number, got {episode.fps!r}")
    if not 0.0 <= float(episode.success) <= 1.0:
        raise EpisodeError(f"{where}: success must be in [0, 1], got {episode.success!r}")
    try:
        json.dumps(episode.extra)
    except (TypeError, ValueError) as e:
        raise EpisodeError(f"{where}: extra must be JSON-serialisable ({e})") from None
    return proprio.astype(np.float32), actions.astype(np.float32), images


def _encode_image(rgb_HW3: np.ndarray, codec: str, jpeg_quality: int) -> bytes:
    try:
        return codec_lib.encode(rgb_HW3, codec, jpeg_quality)
    except codec_lib.CodecError as e:
        raise EpisodeError(str(e)) from None


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


def write_episode(path, episode: Episode, *, jpeg_quality: int = 95, image_codec: str = "jpeg") -> None:
    """Writes ``episode`` to the MCAP file ``path`` atomically (temporary file, then os.replace)."""
    path = pathlib.Path(path)
    if image_codec not in IMAGE_CODECS:
        raise ValueError(f"image_codec must be one of {IMAGE_CODECS}, got {image_codec!r}")
    if not 1 <= int(jpeg_quality) <= 100:
        raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
    proprio, actions, images = _checked_arrays(episode, str(path))
    times = step_times_ns(proprio.shape[0], float(episode.fps))
    metadata = {
        "format_version": str(FORMAT_VERSION),
        "task": str(episode.task),
        "instruction": str(episode.instruction),
        "fps": repr(float(episode.fps)),
        "robot": str(episode.robot),
        "success": repr(float(episode.success)),
        "num_steps": str(proprio.shape[0]),
        "proprio_dim": str(proprio.shape[1]),
        "action_dim": str(actions.shape[1]),
        "cameras": json.dumps(list(images)),
        "image_shapes": json.dumps({cam: list(img.shape[1:3]) for cam, img in images.items()}),
        "image_codec": image_codec,
        "extra": json.dumps(episode.extra),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as f:
            writer = Writer(f, compression=CompressionType.ZSTD)
            writer.start(profile="", library="ditjax")
            image_schema = writer.register_schema(
                "foxglove.CompressedImage", "jsonschema", json.dumps(_IMAGE_SCHEMA).encode())
            array_schema = writer.register_schema("ditjax.FloatArray", "jsonschema", json.dumps(_ARRAY_SCHEMA).encode())
            cam_channels = {cam: writer.register_channel(CAMERA_TOPIC_PREFIX + cam, "json", image_schema)
                            for cam in images}
            proprio_channel = writer.register_channel(PROPRIO_TOPIC, "json", array_schema)
            action_channel = writer.register_channel(ACTION_TOPIC, "json", array_schema)
            for t, t_ns in enumerate(times.tolist()):
                stamp = _stamp(t_ns)
                for cam, img in images.items():
                    msg = {"timestamp": stamp, "frame_id": cam, "format": image_codec,
                           "data": base64.b64encode(_encode_image(img[t], image_codec, jpeg_quality)).decode("ascii")}
                    writer.add_message(cam_channels[cam], t_ns, json.dumps(msg).encode(), t_ns, sequence=t)
                for channel, x in ((proprio_channel, proprio), (action_channel, actions)):
                    msg = {"timestamp": stamp, "data": [float(v) for v in x[t]]}
                    writer.add_message(channel, t_ns, json.dumps(msg).encode(), t_ns, sequence=t)
            writer.add_metadata(METADATA_NAME, metadata)
            writer.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


# ----------------------------------------------------------------------------------------------- reading


def _open_reader(f, path):
    try:
        reader = make_reader(f)
        summary = reader.get_summary()
        metas = [m for m in reader.iter_metadata() if m.name == METADATA_NAME]
    except EpisodeError:
        raise
    except Exception as e:  # mcap raises assorted errors (struct.error, McapError, EOFError) on bad bytes
        raise EpisodeError(f"{path}: not a readable MCAP file, it is corrupt or truncated "
                           f"({type(e).__name__}: {e})") from None
    if not metas:
        raise EpisodeError(f"{path}: no {METADATA_NAME!r} metadata record; this MCAP file was not written by "
                           "ditjax.data.write_episode (use `python -m ditjax.data import-ros2` for ROS 2 bags)")
    return reader, summary, dict(metas[-1].metadata)


def _parse_metadata(meta: dict, path) -> dict:
    def get(key, parse):
        if key not in meta:
            raise EpisodeError(f"{path}: metadata record lacks the key {key!r}")
        try:
            return parse(meta[key])
        except (ValueError, TypeError) as e:
            raise EpisodeError(f"{path}: metadata {key!r}={meta[key]!r} is malformed ({e})") from None

    version = get("format_version", int)
    if version != FORMAT_VERSION:
        raise EpisodeError(f"{path}: episode format version {version}, this ditjax reads version {FORMAT_VERSION}")
    out = {
        "task": get("task", str), "instruction": get("instruction", str), "fps": get("fps", float),
        "robot": get("robot", str), "success": get("success", float), "num_steps": get("num_steps", int),
        "proprio_dim": get("proprio_dim", int), "action_dim": get("action_dim", int),
        "cameras": tuple(get("cameras", json.loads)),
        "image_shapes": {k: tuple(v) for k, v in get("image_shapes", json.loads).items()},
        "image_codec": get("image_codec", str), "extra": get("extra", json.loads),
    }
    if set(out["image_shapes"]) != set(out["cameras"]):
        raise EpisodeError(f"{path}: metadata image_shapes {sorted(out['image_shapes'])} do not match cameras "
                           f"{list(out['cameras'])}")
    return out


def read_episode_info(path) -> EpisodeInfo:
    """Metadata and per-topic message counts of an episode file, without decoding any message."""
    path = pathlib.Path(path)
    with _open_file(path) as f:
        _, summary, meta = _open_reader(f, path)
    info = _parse_metadata(meta, path)
    counts = {}
    if summary is not None and summary.statistics is not None:
        for channel_id, n in summary.statistics.channel_message_counts.items():
            if channel_id in summary.channels:
                counts[summary.channels[channel_id].topic] = int(n)
    return EpisodeInfo(path=str(path), topic_counts=counts, **info)


def _open_file(path: pathlib.Path):
    if not path.is_file():
        raise EpisodeError(f"{path}: episode file does not exist")
    return open(path, "rb")


def _decode_image(data_b64: str, path, cam: str, t: int) -> np.ndarray:
    try:
        buf = np.frombuffer(base64.b64decode(data_b64, validate=True), np.uint8)
    except (ValueError, TypeError) as e:
        raise EpisodeError(f"{path}: /camera/{cam} step {t}: image data is not valid base64 ({e})") from None
    rgb = codec_lib.decode(buf.tobytes())
    if rgb is None:
        raise EpisodeError(f"{path}: /camera/{cam} step {t}: image bytes do not decode (corrupt JPEG/PNG)")
    return rgb


def read_episode(path, *, cameras=None) -> Episode:
    """Reads an episode file (all cameras, or only ``cameras``); raises EpisodeError naming the file."""
    path = pathlib.Path(path)
    with _open_file(path) as f:
        reader, _, meta = _open_reader(f, path)
        info = _parse_metadata(meta, path)
        wanted = info["cameras"] if cameras is None else tuple(cameras)
        missing = [c for c in wanted if c not in info["cameras"]]
        if missing:
            raise EpisodeError(f"{path}: cameras {missing} requested but the episode has {list(info['cameras'])}")
        T = info["num_steps"]
        topics = {CAMERA_TOPIC_PREFIX + c: c for c in wanted}
        frames = {c: [] for c in wanted}
        vectors = {PROPRIO_TOPIC: [], ACTION_TOPIC: []}
        times = {topic: [] for topic in (*topics, *vectors)}
        topic = "?"
        try:
            for _, channel, message in reader.iter_messages(topics=list(times)):
                topic = channel.topic
                times[topic].append(message.log_time)
                try:
                    msg = json.loads(message.data)
                except ValueError as e:
                    raise EpisodeError(f"{path}: {topic} message {len(times[topic]) - 1} is not valid JSON ({e})") from None
                if topic in vectors:
                    vectors[topic].append(msg["data"])
                else:
                    cam = topics[topic]
                    frames[cam].append(_decode_image(msg["data"], path, cam, len(frames[cam])))
        except EpisodeError:
            raise
        except (KeyError, TypeError) as e:
            raise EpisodeError(f"{path}: a {topic} message lacks the field {e} or has the wrong type") from None
        except Exception as e:
            raise EpisodeError(f"{path}: reading messages failed, the file is corrupt or truncated "
                               f"({type(e).__name__}: {e})") from None
    for topic, ts in times.items():
        if len(ts) == 0:
            raise EpisodeError(f"{path}: topic {topic} is missing (no messages); expected {T}")
        if len(ts) != T:
            raise EpisodeError(f"{path}: topic {topic} has {len(ts)} messages but metadata says {T} steps")
    ref = times[PROPRIO_TOPIC]
    for topic, ts in times.items():
        if ts != ref:
            raise EpisodeError(f"{path}: log times of {topic} differ from those of {PROPRIO_TOPIC}")
    arrays = {}
    for topic, dim_key in ((PROPRIO_TOPIC, "proprio_dim"), (ACTION_TOPIC, "action_dim")):
        try:
            x = np.asarray(vectors[topic], dtype=np.float32)
        except (ValueError, TypeError):
            raise EpisodeError(f"{path}: {topic} messages have inconsistent lengths") from None
        if x.shape != (T, info[dim_key]):
            raise EpisodeError(f"{path}: {topic} has shape {list(x.shape)}, metadata says [{T}, {info[dim_key]}]")
        arrays[topic] = x
    images = {}
    for cam in wanted:
        hw = info["image_shapes"][cam]
        bad = [t for t, im in enumerate(frames[cam]) if im.shape[:2] != hw]
        if bad:
            raise EpisodeError(f"{path}: /camera/{cam} step {bad[0]} is {frames[cam][bad[0]].shape[:2]}, metadata "
                               f"says {hw}")
        images[cam] = np.stack(frames[cam])
    return Episode(images=images, proprio=arrays[PROPRIO_TOPIC], actions=arrays[ACTION_TOPIC], task=info["task"],
                   instruction=info["instruction"], fps=info["fps"], robot=info["robot"], success=info["success"],
                   extra=info["extra"])
