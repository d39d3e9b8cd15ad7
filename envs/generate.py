"""Scripted-expert demonstrations -> MCAP episodes.

    python -m envs.generate --task aloha_transfer_cube --episodes 50 --out data/aloha_transfer_cube \
        [--cameras cam_high cam_low cam_left_wrist cam_right_wrist] [--image-size 128 128] [--seed 0]

The expert runs on a whole chunk of episodes in one jitted, vmapped scan (`envs.experts.run_episodes`);
only successful episodes are written (`ditjax.data.write_episode`), and chunks are run until
`--episodes` successes are on disk.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import numpy as np
from tqdm import tqdm

import envs
from envs import experts

# Host memory for one chunk's images (uint8 frames of every camera and step).
_CHUNK_IMAGE_BYTES = 2 << 30


def _chunk_size(env, episodes: int) -> int:
    h, w = env.image_size
    per_episode = env.horizon * len(env.cameras) * h * w * 3
    if per_episode == 0:
        return episodes
    return int(max(1, min(episodes, _CHUNK_IMAGE_BYTES // per_episode)))


def generate(task: str, episodes: int, out: str, *, cameras=None, image_size=(128, 128),
             seed: int = 0, chunk: int | None = None, max_attempts_factor: float = 3.0) -> dict:
    """Writes `episodes` successful expert episodes of `task` to `out`; returns a summary dict."""
    from ditjax.data import Episode, episode_path, write_episode

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    env = envs.make(task, cameras=None if cameras is None else tuple(cameras), image_size=tuple(image_size))
    os.makedirs(out, exist_ok=True)
    existing = [f for f in os.listdir(out) if f.endswith(".mcap")]
    if existing:
        raise FileExistsError(f"{out!r} already holds {len(existing)} episode files; choose an empty folder")
    chunk = chunk or _chunk_size(env, episodes)
    max_attempts = int(np.ceil(episodes * max_attempts_factor))
    key = jax.random.PRNGKey(seed)
    written, attempted, round_ = 0, 0, 0
    bar = tqdm(total=episodes, desc=f"{task} episodes", unit="ep")
    while written < episodes and attempted < max_attempts:
        n = min(chunk, max_attempts - attempted)
        keys = jax.random.split(jax.random.fold_in(key, round_), chunk)   # fixed shape: one compile
        traj, success = experts.run_episodes(env, keys)
        traj, success = jax.device_get((traj, success))
        for b in range(n):
            if written >= episodes:
                break
            attempted += 1
            if success[b] < 1.0:
                continue
            episode = Episode(
                images={cam: np.asarray(traj["images"][cam][b]) for cam in env.cameras},
                proprio=np.asarray(traj["proprio"][b], np.float32),
                actions=np.asarray(traj["actions"][b], np.float32),
                task=task, instruction=env.instructions[int(traj["instruction"][b])],
                fps=float(env.fps), robot=env.robot, success=1.0,
                extra={"generator": "envs.experts", "seed": seed, "round": round_, "index_in_round": b,
                       "max_reward": float(np.max(traj["reward"][b]))},
            )
            write_episode(episode_path(out, written), episode)
            written += 1
            bar.update(1)
        round_ += 1
        bar.set_postfix(success_rate=f"{written / max(attempted, 1):.3f}")
    bar.close()
    if written < episodes:
        raise RuntimeError(f"only {written} of {episodes} requested episodes succeeded after {attempted} "
                           f"attempts; the expert for {task} is failing, check the env")
    return {"task": task, "written": written, "attempted": attempted, "success_rate": written / attempted}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True, choices=envs.TASKS)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--out", required=True, help="dataset folder (must not hold episodes yet)")
    parser.add_argument("--cameras", nargs="*", default=None,
                        help="cameras to record (default: all the task's; the flag alone: state-only episodes)")
    parser.add_argument("--image-size", nargs=2, type=int, default=(128, 128), metavar=("H", "W"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--chunk", type=int, default=None, help="episodes per batched call (default: by memory)")
    args = parser.parse_args(argv)
    summary = generate(args.task, args.episodes, args.out,
                       cameras=None if args.cameras is None else tuple(args.cameras),
                       image_size=tuple(args.image_size), seed=args.seed, chunk=args.chunk)
    print(f"wrote {summary['written']} episodes to {args.out} "
          f"(expert success {summary['success_rate']:.3f} over {summary['attempted']} attempts)")
    return 0


if __name__ == "__main__":
    from ditjax.errors import run_main
    sys.exit(run_main(main))
