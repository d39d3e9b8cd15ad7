"""Load trained runs, check them against a task, evaluate them in batch and summarise the results."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ditjax import checkpoint as ckpt_lib
from ditjax.errors import InputError


class MismatchError(InputError, ValueError):
    """A checkpoint's cameras, image size or dimensions do not match the task it is evaluated on."""


@dataclasses.dataclass
class LoadedRun:
    path: Path
    cfg: object           # PolicyConfig
    params: dict
    meta: dict
    stats: dict           # {"proprio": NormStats, "actions": NormStats}


def config_from_meta(meta: dict):
    from ditjax.policy import PolicyConfig
    fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    raw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in meta["policy_config"].items() if k in fields}
    return PolicyConfig(**raw)


def load_run(path, *, use_ema: bool = True) -> LoadedRun:
    """A run folder or checkpoint folder -> config, params (EMA if saved and asked), meta and statistics."""
    import ditjax
    from ditjax.data.normalize import stats_from_dict
    meta = ckpt_lib.load_meta(path)
    cfg = config_from_meta(meta)
    policy = ditjax.make_policy(cfg)
    template = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    arrays = ckpt_lib.load_arrays(path)
    name = "ema" if use_ema and "ema" in meta.get("trees", []) else "params"
    params = ckpt_lib.unflatten_like(template, arrays, name, where=str(ckpt_lib.resolve(path)))
    params = jax.tree_util.tree_map(jnp.asarray, params)
    return LoadedRun(Path(path), cfg, params, meta, stats_from_dict(meta["stats"]))


def check_compatible(cfg, env, where: str = "checkpoint") -> None:
    """Raise MismatchError naming every way the policy config and the env disagree."""
    problems = []
    known = env.camera_names
    missing = [c for c in cfg.cameras if c not in known]
    if missing:
        problems.append(f"cameras {missing} do not exist in task {env.name} (it has {known})")
    if tuple(cfg.image_size) != tuple(env.image_size):
        problems.append(f"image size {tuple(cfg.image_size)} != the task's {tuple(env.image_size)}")
    if cfg.action_dim != env.action_dim:
        problems.append(f"action dimension {cfg.action_dim} != the task's {env.action_dim}")
    if cfg.proprio_dim != env.proprio_dim:
        problems.append(f"proprio dimension {cfg.proprio_dim} != the task's {env.proprio_dim}")
    if problems:
        raise MismatchError(f"{where} does not fit task {env.name}: " + "; ".join(problems))


def check_same_config(runs: list[LoadedRun], text_encoder: str | None = None) -> None:
    """Runs evaluated together share one compiled program and one instruction table: their policy configs must
    be equal and, for a language-conditioned config, so must the instruction encoders they were trained with
    (unless `text_encoder` overrides them all)."""
    first = runs[0]
    for r in runs[1:]:
        if r.cfg != first.cfg:
            diff = [f.name for f in dataclasses.fields(first.cfg) if getattr(first.cfg, f.name) != getattr(r.cfg, f.name)]
            raise MismatchError(f"{r.path} and {first.path} have different policy configs ({diff}); evaluate them "
                                f"in separate calls")
        if first.cfg.goal_dim and text_encoder is None and r.meta.get("text_encoder") != first.meta.get("text_encoder"):
            raise MismatchError(
                f"{r.path} was trained with instruction encoder {r.meta.get('text_encoder') or 'hashed (built-in)'} "
                f"and {first.path} with {first.meta.get('text_encoder') or 'hashed (built-in)'}; one table of "
                "instruction embeddings would be wrong for one of them: evaluate them in separate calls (or pass "
                "--text-encoder to use one encoder for both)")


def stack_params(runs: list[LoadedRun]):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[r.params for r in runs])


def stack_stats(runs: list[LoadedRun]):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *[r.stats for r in runs])


def wilson_interval(successes: float, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion (partial credit counts fractionally)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarize(success_SB: np.ndarray, names: list[str]) -> dict:
    """Per-seed success with Wilson intervals, and mean +- standard error across seeds."""
    per_seed = []
    for name, s in zip(names, success_SB):
        lo, hi = wilson_interval(float(s.sum()), s.size)
        per_seed.append({"run": name, "success": float(s.mean()), "episodes": int(s.size), "wilson95": [lo, hi]})
    mean, sem = _mean_sem([r["success"] for r in per_seed])
    return {"per_seed": per_seed, "mean": mean, "sem": sem}


def _mean_sem(values) -> tuple[float, float]:
    """Mean and standard error across runs (nan with one run)."""
    v = np.asarray(values, np.float64)
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else float("nan")


def _mean_row(n_runs: int, mean: float, sem: float) -> str:
    """The `mean over N seed(s) | X% +- Y` cells of a summary table."""
    return f"mean over {n_runs} seed(s) | {100 * mean:.1f}%" + (f" +- {100 * sem:.1f}" if math.isfinite(sem) else "")


def task_average(summaries: dict) -> dict:
    """Each run's success averaged over tasks ({task: summarize(...)}, the same runs in each), with mean +-
    standard error across runs of those averages."""
    tasks = list(summaries)
    per_run = np.array([[r["success"] for r in summaries[t]["per_seed"]] for t in tasks]).mean(axis=0)
    names = [r["run"] for r in summaries[tasks[0]]["per_seed"]]
    mean, sem = _mean_sem(per_run)
    return {"tasks": tasks, "per_seed": [{"run": n, "success": float(v)} for n, v in zip(names, per_run)],
            "mean": mean, "sem": sem}


def format_task_average(summaries: dict) -> str:
    avg = task_average(summaries)
    label = f"average over {len(avg['tasks'])} tasks"
    lines = [f"| {label} | run | success |", "| --- | --- | --- |"]
    lines += [f"| | {r['run']} | {100 * r['success']:.1f}% |" for r in avg["per_seed"]]
    lines.append(f"| | {_mean_row(len(avg['per_seed']), avg['mean'], avg['sem'])} |")
    return "\n".join(lines)


def stage_rates(stage_SB: np.ndarray, n_stages: int) -> np.ndarray:
    """f32[S, n_stages]: the fraction of each run's episodes whose highest reward level reached k, for k = 1..n
    (`rollout`'s stage; ACT reports its sim tasks' sub-steps this way)."""
    s = np.asarray(stage_SB)
    return (s[:, :, None] >= np.arange(1, n_stages + 1)).mean(axis=1).astype(np.float32)


def format_stages(names: tuple, rates_SK: np.ndarray, runs: list[str]) -> str:
    """One line per run: each stage's name and the share of episodes that reached it."""
    return "\n".join(f"stages reached, {run}: " + " | ".join(f"{n} {100 * r:.1f}%" for n, r in zip(names, rates))
                     for run, rates in zip(runs, rates_SK))


def success_by_instruction(success_SB: np.ndarray, instruction_SB: np.ndarray, n: int) -> list[dict]:
    """Per instruction index: its episode count and each run's success over those episodes (None for none)."""
    s, ins = np.asarray(success_SB, np.float64), np.asarray(instruction_SB)
    rows = []
    for i in range(n):
        hit = ins[0] == i  # the episodes (and so their instructions) are the same for every run
        rows.append({"episodes": int(hit.sum()),
                     "success": [float(r[hit].mean()) if hit.any() else None for r in s]})
    return rows


def success_by_step(success_step_SB: np.ndarray, success_SB: np.ndarray, steps: int) -> np.ndarray:
    """f32[S, steps + 1]: each run's mean over episodes of the success held within t control steps (`rollout`'s
    success_step, -1 for none, and success). For 0/1 success, the fraction of episodes that had succeeded;
    with partial credit, each episode counts its final credit from the step it was reached. Its last column
    is the success rate."""
    s, credit = np.asarray(success_step_SB), np.asarray(success_SB, np.float64)
    t = np.arange(steps + 1)
    held = (s[:, :, None] >= 0) & (s[:, :, None] <= t)
    return (held * credit[:, :, None]).mean(axis=1).astype(np.float32)


def plot_success_by_step(path, curves_ST: np.ndarray, names: list[str], *, title: str = "") -> Path | None:
    """The success-by-step curves as a PNG (one line per run; OpenCV, written atomically); None without cv2."""
    try:
        import cv2  # noqa: F401
    except ImportError:
        return None
    from ditjax.metrics_log import plot_curves
    t = np.arange(curves_ST.shape[1], dtype=np.float64)
    labels = [(Path(n).name or n)[:18] for n in names]
    labels = labels if len(set(labels)) == len(labels) else [f"run {i}" for i in range(len(names))]
    series = {lab: np.stack([t, 100.0 * c], axis=1) for lab, c in zip(labels, curves_ST)}
    if len(series) == 1:
        series = {"": next(iter(series.values()))}
    plot_curves(series, path, title=title, y_range=(0.0, 100.0))
    return Path(path)


def format_table(task: str, summary: dict) -> str:
    lines = ["| task | run | success | 95% Wilson | episodes |", "| --- | --- | --- | --- | --- |"]
    for r in summary["per_seed"]:
        lo, hi = r["wilson95"]
        lines.append(f"| {task} | {r['run']} | {100 * r['success']:.1f}% | [{100 * lo:.1f}, {100 * hi:.1f}] "
                     f"| {r['episodes']} |")
    lines.append(f"| {task} | {_mean_row(len(summary['per_seed']), summary['mean'], summary['sem'])} | | |")
    return "\n".join(lines)


class VideoError(RuntimeError):
    """This OpenCV build has none of the video encoders `write_video` tries."""


# (fourcc, suffix), in order of preference: MPEG-4 part 2 and H.264 in an MP4 (both play in browsers and
# players; which one a build has depends on its FFmpeg), then Motion JPEG in an AVI, which OpenCV writes itself.
VIDEO_CODECS = (("mp4v", ".mp4"), ("avc1", ".mp4"), ("MJPG", ".avi"))


def _open_video(path: Path, fps: float, size: tuple[int, int]):
    """(writer, its temporary file, the final path) for the first codec this OpenCV build can open."""
    import cv2
    for fourcc, suffix in VIDEO_CODECS:
        final = path.with_suffix(suffix)
        tmp = final.with_name(f".{final.stem}.tmp{suffix}")
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), fps, size)
        if writer.isOpened():
            return writer, tmp, final
        writer.release()
        tmp.unlink(missing_ok=True)
    raise VideoError(f"{path}: this OpenCV build ({cv2.__version__}) opens none of the video codecs "
                     f"{[c for c, _ in VIDEO_CODECS]}; install opencv-python-headless from PyPI, whose FFmpeg has them")


def write_video(path, frames: dict, text: str = "", fps: float = 50.0, *, status: list[str] | None = None) -> Path:
    """Cameras side by side with the instruction printed on them, as MP4 (OpenCV), written atomically.

    status: one short label per frame printed at the band's right (e.g. the step and "success" once it holds;
    `episode_status` makes them), green when it contains "success". Where this OpenCV build has no MP4 encoder
    the video is a Motion-JPEG .avi instead: the path returned is the file written. Raises VideoError when no
    codec opens."""
    import cv2
    cams = list(frames)
    t = frames[cams[0]].shape[0]
    if t == 0:
        raise ValueError(f"{path}: no frames to write")
    h = max(frames[c].shape[1] for c in cams)
    scale = max(1, 240 // h)
    path = Path(path)
    writer = None
    font = cv2.FONT_HERSHEY_SIMPLEX
    for i in range(t):
        tiles = []
        for c in cams:
            img = cv2.resize(np.asarray(frames[c][i]), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
            cv2.putText(img, c, (4, 14), font, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
            tiles.append(img)
        row = np.concatenate(tiles, axis=1)
        if text or status:
            if i == 0:  # the frame size is fixed: a second line for the status if the longest would overlap
                widest = max((cv2.getTextSize(lab, font, 0.45, 1)[0][0] for lab in status or ()), default=0)
                two_lines = cv2.getTextSize(text, font, 0.45, 1)[0][0] + widest + 16 > row.shape[1]
            band = np.zeros((40 if two_lines else 22, row.shape[1], 3), np.uint8)
            cv2.putText(band, text, (4, 15), font, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
            if status:
                label = status[i]
                w = cv2.getTextSize(label, font, 0.45, 1)[0][0]
                colour = (80, 220, 80) if "success" in label else (200, 200, 200)
                x, y = (4, 33) if two_lines else (row.shape[1] - w - 4, 15)
                cv2.putText(band, label, (x, y), font, 0.45, colour, 1, cv2.LINE_AA)
            row = np.concatenate([row, band], axis=0)
        if writer is None:
            writer, tmp, path = _open_video(path, fps, (row.shape[1], row.shape[0]))
        writer.write(row)
    writer.release()
    os.replace(tmp, path)
    return path


def episode_status(n_frames: int, success_step: int, stage: float, stages: tuple, success: float = 1.0) -> list[str]:
    """Per-frame video labels: the step, "success" from the step it was reached (frame i shows the observation
    after i steps; partial credit reads "credit 50%"), and on an episode's last frame, unless it fully
    succeeded, the highest stage it reached."""
    word = "success" if success >= 1.0 or success_step < 0 else f"credit {100 * success:.0f}%"
    labels = [f"step {i}" + (f" {word}" if 0 <= success_step <= i else "") for i in range(n_frames)]
    if n_frames and success_step >= n_frames:  # reached on the last step, after the last frame
        labels[-1] += f" ({word} at step {success_step})"
    if (success_step < 0 or success < 1.0) and n_frames:
        k = int(stage)
        reached = stages[k - 1] if 0 < k <= len(stages) else "nothing"
        labels[-1] += f" failed, reached: {reached}" if success_step < 0 else f", reached: {reached}"
    return labels


def write_rollout_mcap(path, env, task, images, proprio_TP, action_TA, length, success, instruction) -> None:
    """One evaluated episode as an MCAP episode (the dataset format), viewable in Foxglove."""
    from ditjax.data.episode import Episode, write_episode
    length = max(int(length), 1)
    write_episode(path, Episode(images={c: np.asarray(v[:length]) for c, v in images.items()},
                                proprio=np.asarray(proprio_TP[:length], np.float32),
                                actions=np.asarray(action_TA[:length], np.float32), task=task,
                                instruction=instruction, fps=float(env.fps), robot=env.robot, success=success,
                                extra={"source": "ditjax evaluate.py rollout"}))


def goal_table_for(cfg, env, text_encoder: str | None):
    """Instruction embeddings of the env's instructions (None for policies without a goal input)."""
    if not cfg.goal_dim:
        return None
    from ditjax.text import load_text_encoder
    table = load_text_encoder(text_encoder or "hashed").encode(list(env.instructions))
    if table.shape[1] != cfg.goal_dim:
        raise MismatchError(f"text encoder gives {table.shape[1]}-D embeddings, the policy expects {cfg.goal_dim}")
    return jnp.asarray(table)


PERIODIC_SEED = 10_000  # train.py's periodic evaluations: the episodes of evaluate.py --seed 10000


def make_periodic_eval(policy, meta: dict, *, task: str, episodes: int, goal_table=None,
                       compiler_options: dict | None = None, **rollout_kw):
    """`(params, step) -> {"success", "progress", "reached/<stage>" for each of the task's stages}` for train.py's
    periodic evaluation (the same rollout as evaluate.py): the shares show which sub-step a policy is learning.
    `compiler_options`: XLA options for the rollout program only (`ditjax.rollout.CUBLAS_GEMMS`, as
    `evaluate.py --cublas-gemms`)."""
    import envs
    from ditjax.data.normalize import stats_from_dict
    from ditjax.rollout import rollout
    cfg = policy.cfg
    env = envs.make(task, cameras=cfg.cameras, image_size=cfg.image_size)
    check_compatible(cfg, env)
    stats = stats_from_dict(meta["stats"])
    if cfg.goal_dim and goal_table is None:
        goal_table = goal_table_for(cfg, env, meta.get("text_encoder"))
    fn = jax.jit(lambda p, k: rollout(policy, p, env, k, stats=stats, goal_table=goal_table, **rollout_kw),
                 compiler_options=compiler_options)
    # Every evaluation plays the same episodes (common random numbers): the curve's changes from one step to
    # the next, and the choice of the best checkpoint, are then the policy's, not the draw's. PERIODIC_SEED
    # keeps them apart from evaluate.py's --seed 0 episodes.
    keys = jax.random.split(jax.random.PRNGKey(PERIODIC_SEED), episodes)

    def evaluate(params, step):
        del step  # the same episodes at every step
        out = jax.device_get(fn(params, keys))
        reached = stage_rates(np.asarray(out["stage"])[None], len(env.stages))[0]
        return {"success": float(np.mean(out["success"])), "progress": float(np.mean(out["progress"])),
                **{f"reached/{name}": float(r) for name, r in zip(env.stages, reached)}}

    return evaluate


# ----------------------------------------------------------------------------------------------- device memory

# evaluate.py's worlds per call without --worlds: all episodes, up to this many per device. A 3-camera
# `dit_release` rollout at 224x224 holds about 7.3 MB a world (7.50 GiB at 1,024 worlds, XLA's memory analysis;
# the allocator's peak 7.53 GiB; H200, 2026-12-25), so 4,096 fit an H100's 80 GB; larger programs also take
# long to compile (32,768 worlds had not compiled after 280 s there), and 4,096 worlds already run physics at
# 2.1x the rate of 1,024.
DEFAULT_WORLDS_PER_DEVICE = 4096

# evaluate.py keeps a compiled rollout under this share of the device's allocator limit (fragmentation, the
# other buffers of the process)
MEMORY_MARGIN = 0.9


def compiled_bytes(compiled) -> int | None:
    """Bytes one call of a compiled program holds on each device at its peak: arguments, outputs and
    temporaries, less the outputs that alias arguments (XLA's memory analysis); None where there is none."""
    m = compiled.memory_analysis()
    if m is None:
        return None
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes)


def device_memory_limit(device) -> int | None:
    """The allocator's limit in bytes on `device` (a GPU's); None where the device reports none (the CPU)."""
    stats = device.memory_stats()
    return int(stats["bytes_limit"]) if stats and "bytes_limit" in stats else None


def worlds_that_fit(measured: list[tuple[int, int]], fixed: int, limit: int, margin: float = MEMORY_MARGIN) -> int:
    """Worlds per device whose rollout should fit in `margin * limit` bytes, from the (worlds per device, bytes)
    of the programs compiled so far. From one, the bytes beyond `fixed` (parameters, statistics) are taken to
    grow in proportion to the worlds; from two or more, along the line through the last two, so a part that
    does not grow with the worlds (the scene, the renderer's tables) counts once. 0 where not even one fits."""
    (w2, n2) = measured[-1]
    if len(measured) > 1 and measured[-2][0] != w2 and (measured[-2][1] - n2) / (measured[-2][0] - w2) > 0:
        w1, n1 = measured[-2]
        per_world = (n1 - n2) / (w1 - w2)
        base = n2 - per_world * w2
    else:
        per_world, base = max(n2 - fixed, 1) / w2, fixed
    return max(int((margin * limit - base) // per_world), 0)


def save_json(path, obj) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)
