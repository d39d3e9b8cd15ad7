"""ACT / ALOHA HDF5 episodes -> ditjax episodes, so that the data ACT was trained on (its scripted sim
demonstrations, or real ALOHA recordings) trains a DiT policy here.

The layout read, one file per episode (`episode_<i>.hdf5`, as ACT's `record_sim_episodes.py` and the ALOHA
recorder write them):
- root attributes: `sim` (bool) and, optionally, `compress` (bool);
- `/observations/qpos` [T, P]: the proprio (ALOHA: 14, both arms' joints and normalised grippers);
- `/action` [T, A]: the actions (ALOHA: 14, in the same convention);
- `/observations/images/<camera>`: uint8 [T, H, W, 3] RGB, or with `compress` each frame's JPEG bytes,
  zero-padded to the longest, [T, max_bytes], with their lengths in `/compress_len` [cameras, T], a row per
  colour camera in the image group's (name) order. Those JPEGs were encoded from RGB arrays by OpenCV (which
  takes them as BGR), so their red and blue are swapped; decoding swaps them back. Depth cameras (`*_depth`)
  are skipped.
ACT records at 50 Hz. Episodes carry no success flag, so `success` is what the caller says (default 1).
h5py reads the files; it is optional (`pip install h5py`), needed only here.
"""

from __future__ import annotations

import pathlib

import numpy as np

from ditjax.data import codec as codec_lib
from ditjax.data.episode import Episode, EpisodeError
from ditjax.data.ros2 import natural_key

ACT_FPS = 50.0


def _h5py():
    try:
        import h5py
    except ImportError as err:
        raise ImportError(f"reading ACT/ALOHA HDF5 episodes needs h5py ({err}): pip install h5py") from err
    return h5py


def act_episode_files(sources) -> list[pathlib.Path]:
    """The .hdf5 files named, and those inside named folders, each folder in natural order (episode_2 before
    episode_10)."""
    files = []
    for src in sources:
        src = pathlib.Path(src)
        if src.is_dir():
            found = sorted(src.glob("*.hdf5"), key=natural_key)
            if not found:
                raise EpisodeError(f"{src}: no .hdf5 files in this folder")
            files += found
        elif src.is_file():
            files.append(src)
        else:
            raise EpisodeError(f"{src}: no such file or folder")
    return files


def _dataset(root, key: str, path) -> np.ndarray:
    if key not in root:
        raise EpisodeError(f"{path}: no {key} dataset; an ACT episode has /observations/qpos, /action and "
                           "/observations/images/<camera>")
    return np.asarray(root[key][()])


def _frames(root, cam: str, index: int, compressed: bool, lengths, path, image_size) -> np.ndarray:
    """One camera's frames, read (and resized to image_size) a frame at a time, so that only the resized
    stack is held in memory: a real ALOHA episode is 4 cameras x 1,000+ frames at 480x640."""
    data = root[f"/observations/images/{cam}"]
    if not compressed:
        if data.ndim != 4 or data.shape[-1] != 3 or data.dtype != np.uint8:
            raise EpisodeError(f"{path}: camera {cam}: expected uint8 [T, H, W, 3] frames, got {data.dtype} "
                               f"{list(data.shape)} (a compressed file needs the root attribute compress=True)")
    elif data.ndim != 2 or data.dtype != np.uint8:
        raise EpisodeError(f"{path}: camera {cam}: compressed frames must be uint8 [T, bytes], got {data.dtype} "
                           f"{list(data.shape)}")
    frames, shapes = [], set()
    for t in range(data.shape[0]):
        rgb = np.asarray(data[t])
        if compressed:
            n = int(lengths[index, t]) if lengths is not None else len(rgb)
            rgb = codec_lib.decode(rgb[:n].tobytes())
            if rgb is None:
                raise EpisodeError(f"{path}: camera {cam} frame {t}: the JPEG bytes do not decode")
            rgb = rgb[..., ::-1]   # OpenCV encoded the RGB array as if it were BGR
        shapes.add(rgb.shape)
        frames.append(rgb if image_size is None else codec_lib.resize(rgb, image_size))
    if len(shapes) != 1:
        raise EpisodeError(f"{path}: camera {cam}: frames change size")
    return np.stack(frames)


def read_act_episode(path, *, cameras=None, image_size=None, fps: float = ACT_FPS, task: str = "",
                     instruction: str = "", robot: str = "aloha", success: float = 1.0) -> Episode:
    """One ACT/ALOHA HDF5 episode as an `Episode`.

    cameras: None for every colour camera, or {name in the file: name in the episode} to pick and rename
    (e.g. {"top": "cam_high"}). image_size=(H, W) resizes the frames (area averaging when shrinking)."""
    h5py = _h5py()
    path = pathlib.Path(path)
    try:
        root = h5py.File(path, "r")
    except OSError as err:
        raise EpisodeError(f"{path}: not a readable HDF5 file ({err})") from None
    with root:
        qpos = _dataset(root, "/observations/qpos", path)
        action = _dataset(root, "/action", path)
        if qpos.ndim != 2 or action.ndim != 2:  # before any frame is decoded
            raise EpisodeError(f"{path}: qpos and action must be [T, D], got {list(qpos.shape)} and "
                               f"{list(action.shape)}")
        if "/observations/images" not in root:
            raise EpisodeError(f"{path}: no /observations/images group")
        in_file = list(root["/observations/images"].keys())
        colour = [c for c in in_file if not c.endswith("_depth")]
        chosen = {c: c for c in colour} if cameras is None else dict(cameras)
        missing = [c for c in chosen if c not in colour]
        if missing:
            raise EpisodeError(f"{path}: no camera {missing}; the file has {colour}")
        if len(set(chosen.values())) != len(chosen):
            raise EpisodeError(f"{path}: two cameras renamed to one name: {chosen}")
        compressed = bool(root.attrs.get("compress", False))
        lengths = np.asarray(root["/compress_len"][()]) if compressed and "/compress_len" in root else None
        if lengths is not None and lengths.shape[0] != len(colour):
            raise EpisodeError(f"{path}: /compress_len has {lengths.shape[0]} rows for {len(colour)} colour cameras")
        images = {new: _frames(root, cam, colour.index(cam), compressed, lengths, path, image_size)
                  for cam, new in chosen.items()}
        sim = bool(root.attrs.get("sim", False))
    steps = {"qpos": len(qpos), "action": len(action), **{f"camera {c}": len(v) for c, v in images.items()}}
    if len(set(steps.values())) != 1:
        raise EpisodeError(f"{path}: streams of different lengths {steps}")
    return Episode(images=images, proprio=qpos.astype(np.float32), actions=action.astype(np.float32), task=task,
                   instruction=instruction, fps=float(fps), robot=robot, success=float(success),
                   extra={"source": "act_hdf5", "file": str(path), "sim": sim, "compressed": compressed,
                          "cameras": dict(chosen)})
