"""Training data: a memory-mapped cache of decoded episodes, batch sampling, deterministic order, prefetch.

Cache folder contents (all written by ``build_cache``):
    images_<camera>.npy  uint8[N, H, W, 3] at training resolution (np.lib.format memory maps)
    proprio.npy          float32[N, P]           actions.npy   float32[N, A]
    episode_starts.npy   int64[E + 1]  (episode e owns steps starts[e] .. starts[e+1]-1)
    instruction_ids.npy  int32[N]      (index into manifest["instructions"])
    manifest.json        source files (name, size, mtime), image size, cameras, skipped files, stats
The manifest is written last, atomically: a folder with a manifest is a complete cache. It is reused while the
source files and arguments match, and rebuilt otherwise.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import dataclasses
import functools
import json
import os
import pathlib
import queue
import threading
import uuid
import warnings

import numpy as np

from ditjax.data import codec as codec_lib
from ditjax.data.episode import EpisodeError, episode_paths, read_episode, read_episode_info
from ditjax.data.normalize import MODES, NormStats, compute_stats, normalize, stats_from_dict, stats_to_dict

CACHE_VERSION = 1
MANIFEST = "manifest.json"


def _image_size(image_size) -> tuple[int, int]:
    if isinstance(image_size, int):
        return (image_size, image_size)
    h, w = image_size
    return (int(h), int(w))


def _source_key(paths) -> list:
    return [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in paths]


def _atomic_save(path: pathlib.Path, array: np.ndarray):
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as f:  # a file object: np.save would otherwise append ".npy" to the name
            np.save(f, array, allow_pickle=False)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _resize(frames_THWC: np.ndarray, hw) -> np.ndarray:
    if frames_THWC.shape[1:3] == tuple(hw):
        return frames_THWC
    return np.stack([codec_lib.resize(f, hw) for f in frames_THWC])


def _warn_skipped(skipped):
    if skipped:
        listing = "\n  ".join(f"{name}: {why}" for name, why in skipped)
        warnings.warn(f"skipped {len(skipped)} bad episode(s):\n  {listing}", stacklevel=3)


def _read_resized(path, cams, hw):
    """One episode, its images at the cache's size; an EpisodeError is returned rather than raised."""
    try:
        ep = read_episode(path, cameras=cams)
    except EpisodeError as e:
        return e
    return dataclasses.replace(ep, images={c: _resize(ep.images[c], hw) for c in cams})


def _read_in_order(infos, cams, hw, workers: int):
    """Yields (info, episode or EpisodeError) in the order of ``infos``, decoding up to ``workers`` episodes at
    once in threads (image decoding and decompression release the GIL). At most ``workers`` decoded episodes
    wait at a time, so memory stays bounded by the episode size, not the dataset's."""
    workers = max(1, workers)
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ditjax-cache")
    try:
        pending = collections.deque()
        for info in infos:
            pending.append((info, pool.submit(_read_resized, info.path, cams, hw)))
            if len(pending) >= workers:
                info0, fut = pending.popleft()
                yield info0, fut.result()
        while pending:
            info0, fut = pending.popleft()
            yield info0, fut.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def default_cache_workers() -> int:
    return max(1, min(8, os.cpu_count() or 1))


@contextlib.contextmanager
def _build_lock(cache_dir: pathlib.Path):
    """An exclusive lock on ``cache_dir`` (POSIX ``flock``): two processes building one cache take turns, so
    the second finds the first's cache or rebuilds it whole, never interleaving their files."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    with open(cache_dir / ".build.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def build_cache(data_dir, cache_dir, image_size, cameras=None, skip_bad: bool = False,
                workers: int | None = None) -> pathlib.Path:
    """Decodes every episode of ``data_dir`` once into ``cache_dir`` (reused if up to date); -> cache_dir.

    ``workers`` episodes are decoded at a time (default: up to 8, one per CPU); the cache is the same for any
    number. Builds of one cache folder by several processes take turns (a file lock)."""
    data_dir, cache_dir = pathlib.Path(data_dir), pathlib.Path(cache_dir)
    if not episode_paths(data_dir):
        raise FileNotFoundError(f"no episode files (*.mcap) in {str(data_dir)!r}")
    with _build_lock(cache_dir):
        return _build_cache(data_dir, cache_dir, image_size, cameras, skip_bad, workers)


def _build_cache(data_dir, cache_dir, image_size, cameras, skip_bad, workers) -> pathlib.Path:
    workers = default_cache_workers() if workers is None else int(workers)
    data_dir, cache_dir = pathlib.Path(data_dir), pathlib.Path(cache_dir)
    hw = _image_size(image_size)
    paths = episode_paths(data_dir)
    if not paths:
        raise FileNotFoundError(f"no episode files (*.mcap) in {str(data_dir)!r}")
    key = {"version": CACHE_VERSION, "sources": _source_key(paths), "image_size": list(hw),
           "cameras": None if cameras is None else list(cameras)}
    manifest_path = cache_dir / MANIFEST
    if manifest_path.is_file():
        try:
            manifest = json.loads(manifest_path.read_text())
        except ValueError:
            manifest = {}
        if manifest.get("key") == key:
            if manifest["skipped"] and not skip_bad:
                raise EpisodeError("bad episodes in the dataset (pass skip_bad=True to train without them):\n  "
                                   + "\n  ".join(f"{n}: {w}" for n, w in manifest["skipped"]))
            _warn_skipped(manifest["skipped"])
            return cache_dir

    # Pass 1: headers only, to size the arrays and fix cameras and dims.
    skipped, infos = [], []
    for p in paths:
        try:
            infos.append(read_episode_info(p))
        except EpisodeError as e:
            if not skip_bad:
                raise
            skipped.append((p.name, str(e)))
    if not infos:
        raise EpisodeError(f"no readable episode in {str(data_dir)!r}")
    cams = tuple(infos[0].cameras if cameras is None else cameras)
    first = infos[0]
    good = []
    for info in infos:
        problem = None
        if not set(cams) <= set(info.cameras):
            problem = f"has cameras {list(info.cameras)}, the dataset uses {list(cams)}"
        elif (info.proprio_dim, info.action_dim) != (first.proprio_dim, first.action_dim):
            problem = (f"has proprio/action dims {info.proprio_dim}/{info.action_dim}, the first episode "
                       f"{pathlib.Path(first.path).name} has {first.proprio_dim}/{first.action_dim}")
        if problem is None:
            good.append(info)
        elif skip_bad:
            skipped.append((pathlib.Path(info.path).name, problem))
        else:
            raise EpisodeError(f"{info.path}: {problem}")
    capacity = sum(i.num_steps for i in good)

    cache_dir.mkdir(parents=True, exist_ok=True)
    if manifest_path.exists():
        manifest_path.unlink()  # the cache is invalid from here until the new manifest lands
    tag = uuid.uuid4().hex[:8]
    tmp_images = {c: cache_dir / f".images_{c}.npy.tmp-{tag}" for c in cams}
    reader = None
    try:
        images = {c: np.lib.format.open_memmap(tmp_images[c], mode="w+", dtype=np.uint8, shape=(capacity, *hw, 3))
                  for c in cams}
        proprio, actions, instr_ids, starts, instructions = [], [], [], [0], {}
        # Pass 2: decode, resize, write. A file that passed pass 1 can still fail here (bad JPEG, wrong counts).
        reader = _read_in_order(good, cams, hw, workers)  # closed in `finally`, which stops its threads
        for info, ep in reader:
            if isinstance(ep, EpisodeError):
                if not skip_bad:
                    raise ep
                skipped.append((pathlib.Path(info.path).name, str(ep)))
                continue
            lo, T = starts[-1], ep.num_steps
            for c in cams:
                images[c][lo:lo + T] = ep.images[c]
            proprio.append(ep.proprio)
            actions.append(ep.actions)
            instr_ids.append(np.full(T, instructions.setdefault(ep.instruction, len(instructions)), np.int32))
            starts.append(lo + T)
        if len(starts) == 1:
            raise EpisodeError(f"no readable episode in {str(data_dir)!r}")
        for c in cams:
            images[c].flush()
            del images[c]
            os.replace(tmp_images[c], cache_dir / f"images_{c}.npy")
    finally:
        if reader is not None:
            reader.close()
        for t in tmp_images.values():
            if t.exists():
                t.unlink()
    proprio, actions = np.concatenate(proprio), np.concatenate(actions)
    _atomic_save(cache_dir / "proprio.npy", proprio)
    _atomic_save(cache_dir / "actions.npy", actions)
    _atomic_save(cache_dir / "episode_starts.npy", np.asarray(starts, np.int64))
    _atomic_save(cache_dir / "instruction_ids.npy", np.concatenate(instr_ids))
    stats = {"proprio": compute_stats(proprio, "gaussian"), "actions": compute_stats(actions, "minmax")}
    manifest = {"key": key, "num_steps": int(starts[-1]), "num_episodes": len(starts) - 1, "cameras": list(cams),
                "image_size": list(hw), "proprio_dim": int(proprio.shape[1]), "action_dim": int(actions.shape[1]),
                "fps": first.fps, "robot": first.robot, "instructions": list(instructions),
                "skipped": skipped, "stats": stats_to_dict(stats)}
    tmp = cache_dir / f".{MANIFEST}.tmp-{tag}"
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, manifest_path)
    _warn_skipped(skipped)
    return cache_dir


class Dataset:
    """A cache folder opened for sampling (images stay memory-mapped; proprio/actions are held normalised)."""

    def __init__(self, cache_dir, chunk: int, stats: dict[str, NormStats] | None = None,
                 action_norm: str | None = None):
        self.cache_dir = pathlib.Path(cache_dir)
        manifest_path = self.cache_dir / MANIFEST
        if not manifest_path.is_file():
            raise FileNotFoundError(f"{manifest_path} missing: {str(self.cache_dir)!r} is not a complete cache "
                                    "(build it with build_cache)")
        if chunk < 1:
            raise ValueError(f"chunk (action horizon) must be >= 1, got {chunk}")
        self.manifest = json.loads(manifest_path.read_text())
        self.chunk = int(chunk)
        self.cameras = tuple(self.manifest["cameras"])
        self.image_size = tuple(self.manifest["image_size"])
        self.instructions = tuple(self.manifest["instructions"])
        self.fps = self.manifest["fps"]
        # Stats of a checkpoint can be passed in so fine-tuning keeps the original scaling.
        self.stats = stats if stats is not None else stats_from_dict(self.manifest["stats"])
        if action_norm is not None:   # e.g. ACT's mean / std instead of the reference's min / max
            if stats is not None:
                raise ValueError("pass either stats or action_norm: given statistics keep their own mode")
            if action_norm not in MODES:
                raise ValueError(f"action_norm must be one of {MODES}, got {action_norm!r}")
            self.stats = {**self.stats, "actions": dataclasses.replace(self.stats["actions"], mode=action_norm)}
        n = self.manifest["num_steps"]
        self.images = {c: np.load(self.cache_dir / f"images_{c}.npy", mmap_mode="r")[:n] for c in self.cameras}
        self.episode_starts = np.load(self.cache_dir / "episode_starts.npy")
        self.instruction_ids = np.load(self.cache_dir / "instruction_ids.npy")
        self.proprio = normalize(self.stats["proprio"], np.load(self.cache_dir / "proprio.npy"))
        self.actions = normalize(self.stats["actions"], np.load(self.cache_dir / "actions.npy"))
        self._check_arrays(n)
        self._episode_end = np.repeat(self.episode_starts[1:], np.diff(self.episode_starts))  # per step

    def _check_arrays(self, n: int) -> None:
        """Every array has the rows and shape the manifest says (a cache folder written over by another
        build, or an array replaced by hand, is refused rather than sampled with mixed shapes)."""
        m = self.manifest
        want = {**{f"images_{c}": (n, *self.image_size, 3) for c in self.cameras},
                "proprio": (n, m["proprio_dim"]), "actions": (n, m["action_dim"]), "instruction_ids": (n,),
                "episode_starts": (m["num_episodes"] + 1,)}
        got = {**{f"images_{c}": self.images[c].shape for c in self.cameras}, "proprio": self.proprio.shape,
               "actions": self.actions.shape, "instruction_ids": self.instruction_ids.shape,
               "episode_starts": self.episode_starts.shape}
        bad = [f"{k}.npy has shape {got[k]}, the manifest says {want[k]}" for k in want if tuple(got[k]) != want[k]]
        if not bad and (self.episode_starts[0] != 0 or self.episode_starts[-1] != n):
            bad.append(f"episode_starts.npy runs {self.episode_starts[0]}..{self.episode_starts[-1]}, not 0..{n}")
        if bad:
            raise EpisodeError(f"{self.cache_dir}: the cache does not match its manifest ({'; '.join(bad)}); "
                               "delete the folder to rebuild it")

    def __len__(self) -> int:
        return int(self.episode_starts[-1])

    @property
    def num_episodes(self) -> int:
        return len(self.episode_starts) - 1

    def sample(self, indices) -> dict:
        """Batch at steps ``indices``: images at t, proprio at t, action chunk t..t+chunk-1 with its mask."""
        idx_B = np.asarray(indices, np.int64)
        if idx_B.ndim != 1 or (idx_B.size and (idx_B.min() < 0 or idx_B.max() >= len(self))):
            raise IndexError(f"indices must be a 1-D array in [0, {len(self)}), got {indices!r}")
        steps_BH = idx_B[:, None] + np.arange(self.chunk)[None, :]
        end_B1 = self._episode_end[idx_B][:, None]
        mask_BH = steps_BH < end_B1
        # Past the episode end the target repeats the last action (as the reference does) and is masked out.
        steps_BH = np.minimum(steps_BH, end_B1 - 1)
        # Memory-mapped reads are fastest in ascending order.
        order = np.argsort(idx_B, kind="stable")
        inverse = np.empty_like(order)
        inverse[order] = np.arange(len(order))
        images = {c: np.asarray(m[idx_B[order]])[inverse] for c, m in self.images.items()}
        return {"images": images, "proprio": self.proprio[idx_B], "actions": self.actions[steps_BH],
                "action_mask": mask_BH, "instruction": self.instruction_ids[idx_B]}


# ----------------------------------------------------------------------------------------------- on device


def device_arrays(dataset: Dataset, goal_table=None) -> dict:
    """Every array `gather` reads, as numpy (the images read whole from their memory maps).

    With ``goal_table`` (float[num_instructions, D], e.g. the text encoder's embeddings) batches also get
    ``goal = goal_table[instruction]``, as train.py's host-side hook adds it.
    """
    arrays = {"images": {c: np.ascontiguousarray(m) for c, m in dataset.images.items()},
              "proprio": np.asarray(dataset.proprio, np.float32), "actions": np.asarray(dataset.actions, np.float32),
              "episode_end": dataset._episode_end.astype(np.int32),
              "instruction": dataset.instruction_ids.astype(np.int32)}
    if goal_table is not None:
        arrays["goal"] = np.asarray(goal_table, np.float32)
    return arrays


def device_bytes(arrays) -> int:
    """Bytes of every array in the pytree `arrays` (NumPy or JAX; a JAX array is not copied to the host)."""
    import jax
    return sum(int(x.nbytes) if hasattr(x, "nbytes") else int(np.asarray(x).nbytes)
               for x in jax.tree_util.tree_leaves(arrays))


def gather(arrays: dict, idx_B, chunk: int) -> dict:
    """`Dataset.sample` as a traceable function of `device_arrays`' output: the same batch for the same indices."""
    import jax.numpy as jnp

    idx_B = jnp.asarray(idx_B, jnp.int32)
    steps_BH = idx_B[:, None] + jnp.arange(chunk, dtype=jnp.int32)[None, :]
    end_B1 = arrays["episode_end"][idx_B][:, None]
    mask_BH = steps_BH < end_B1
    steps_BH = jnp.minimum(steps_BH, end_B1 - 1)
    instruction = arrays["instruction"][idx_B]
    batch = {"images": {c: m[idx_B] for c, m in arrays["images"].items()}, "proprio": arrays["proprio"][idx_B],
             "actions": arrays["actions"][steps_BH], "action_mask": mask_BH, "instruction": instruction}
    if "goal" in arrays:
        batch["goal"] = arrays["goal"][instruction]
    return batch


class IndexSource:
    """Stands in for a dataset in `iterate` when the data lives on the device: batches are just the indices."""

    def __init__(self, dataset: Dataset):
        self._n = len(dataset)

    def __len__(self) -> int:
        return self._n

    def sample(self, indices) -> np.ndarray:
        return np.asarray(indices, np.int32)


def load_dataset(data_dir, *, image_size, chunk: int, cameras=None, cache_dir=None, skip_bad: bool = False,
                 stats=None, action_norm: str | None = None) -> Dataset:
    """Builds (or reuses) the cache of ``data_dir`` and opens it; cache defaults to DATA_DIR/.ditjax_cache.
    action_norm: "minmax" (the default statistics) or "gaussian" for the actions, unless ``stats`` are given."""
    cache_dir = pathlib.Path(data_dir) / ".ditjax_cache" if cache_dir is None else cache_dir
    return Dataset(build_cache(data_dir, cache_dir, image_size, cameras=cameras, skip_bad=skip_bad), chunk, stats,
                   action_norm)


# ----------------------------------------------------------------------------------------------- order


@functools.lru_cache(maxsize=4)
def _permutation(seed: int, epoch: int, n: int) -> np.ndarray:
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    perm.setflags(write=False)
    return perm


def batch_indices(seed: int, step: int, batch_size: int, num_samples: int) -> np.ndarray:
    """Sample indices of training step ``step``: a pure function of its arguments.

    Steps walk through a fresh permutation of all samples per epoch (epoch e uses default_rng([seed, e])); a
    batch that crosses an epoch boundary takes the rest of one permutation and the start of the next.
    """
    if num_samples < 1 or batch_size < 1 or step < 0:
        raise ValueError(f"need num_samples >= 1, batch_size >= 1, step >= 0; got {num_samples}, {batch_size}, {step}")
    position, remaining, out = step * batch_size, batch_size, []
    while remaining:
        epoch, offset = divmod(position, num_samples)
        take = min(remaining, num_samples - offset)
        out.append(_permutation(int(seed), epoch, int(num_samples))[offset:offset + take])
        position, remaining = position + take, remaining - take
    return np.concatenate(out)


# ----------------------------------------------------------------------------------------------- prefetch


def _put(q: queue.Queue, stop: threading.Event, item) -> bool:
    """Puts ``item`` unless ``stop`` is set first; -> whether it was put."""
    while not stop.is_set():
        try:
            q.put(item, timeout=0.1)
            return True
        except queue.Full:
            continue
    return False


def _produce(q, stop, dataset, batch_size, seed, start_step, stop_at, to_device, transform):
    """Worker loop; it holds no reference to the iterator, so an abandoned iterator is collected and stops it."""
    import jax

    n_proc, proc = jax.process_count(), jax.process_index()
    local = batch_size // n_proc
    step = start_step
    try:
        while not stop.is_set() and (stop_at is None or step < stop_at):
            # Every process draws the same global batch order and loads only its own slice.
            idx = batch_indices(seed, step, batch_size, len(dataset))[proc * local:(proc + 1) * local]
            batch = dataset.sample(idx)
            if transform is not None:
                batch = transform(batch)
            if not _put(q, stop, (step, to_device(batch))):
                return
            step += 1
        _put(q, stop, (None, StopIteration()))
    except BaseException as e:  # re-raised in the consumer's thread
        _put(q, stop, (None, e))


class _Prefetcher:
    """Iterator over batches of steps start_step, start_step+1, ... produced by a background thread."""

    def __init__(self, dataset, batch_size, seed, start_step, sharding, prefetch, num_steps, transform=None):
        import jax  # only needed here; keeps the cache and sampler usable without initialising a backend

        n_proc = jax.process_count()
        if batch_size < 1 or batch_size % n_proc:
            raise ValueError(f"global batch_size {batch_size} must be positive and divide by the {n_proc} processes")
        if sharding is None:
            to_device = lambda batch: batch  # noqa: E731
        elif n_proc == 1:
            to_device = functools.partial(jax.device_put, device=sharding)
        else:
            to_device = functools.partial(jax.tree_util.tree_map,
                                          lambda x: jax.make_array_from_process_local_data(sharding, x))
        self.step = start_step  # step of the next batch returned
        self._queue = queue.Queue(maxsize=max(1, int(prefetch)))
        self._stop = threading.Event()
        stop_at = None if num_steps is None else start_step + num_steps
        self._thread = threading.Thread(
            target=_produce, name="ditjax-prefetch", daemon=True,
            args=(self._queue, self._stop, dataset, batch_size, seed, start_step, stop_at, to_device, transform))
        self._thread.start()

    def __iter__(self):
        return self

    def __next__(self):
        if self._stop.is_set() and self._queue.empty():
            raise StopIteration
        step, item = self._queue.get()
        if step is None:
            self._stop.set()
            if isinstance(item, StopIteration):
                raise StopIteration
            raise item
        self.step = step + 1
        return item

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        if hasattr(self, "_stop"):  # absent when __init__ refused its arguments
            self._stop.set()


def iterate(dataset: Dataset, batch_size: int, seed: int, start_step: int = 0, sharding=None, prefetch: int = 2,
            num_steps: int | None = None, transform=None) -> _Prefetcher:
    """Batches for steps start_step, start_step+1, ... (forever, or ``num_steps``), prepared in a thread.

    ``batch_size`` is global; with several processes each loads its slice. ``transform`` (a host-side
    ``batch -> batch`` on numpy arrays) runs in the thread too. With ``sharding`` (e.g.
    NamedSharding(mesh, P("data"))) batches arrive as device arrays laid out by it, copied to the device by
    the thread, so the copy overlaps the caller's work. Close it (or use it as a context manager) to stop
    the thread.
    """
    return _Prefetcher(dataset, batch_size, seed, start_step, sharding, prefetch, num_steps, transform)
