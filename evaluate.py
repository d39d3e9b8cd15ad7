"""Evaluate trained runs in closed loop on MJX: every episode and every training seed in one compiled program.

    python evaluate.py --checkpoint runs/a runs/b runs/c --task aloha_transfer_cube --episodes 1000 --seed 0

Prints a success table (per run with a 95% Wilson interval over episodes, and mean +- standard error across
runs), writes `report.json`, `success_by_step.png`, MP4 videos of a few episodes and, with --mcap, the rollouts
as MCAP episodes. Several tasks (`--task A B`) are evaluated one after another (one program each), with a
report folder per task and each run's average over the tasks.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", nargs="+", required=True, type=Path, help="run or checkpoint folders (one config)")
    p.add_argument("--task", nargs="+", default=None,
                   help="task name(s) (default: the task the first run was trained on)")
    p.add_argument("--episodes", type=int, default=100, help="episodes per run")
    p.add_argument("--seed", type=int, default=0, help="environment seed (episodes are shared across runs)")
    p.add_argument("--worlds", type=int, default=None,
                   help="worlds simulated per compiled call (default: all episodes at once, up to "
                        "ditjax.evaluation.DEFAULT_WORLDS_PER_DEVICE = 4,096 per device, fewer where the compiled "
                        "rollout would not fit the device's memory); lower it on CPU")
    p.add_argument("--devices", type=int, default=None,
                   help="split the worlds across this many local devices (default: all of them)")
    p.add_argument("--steps", type=int, default=None, help="control steps per episode (default: task horizon)")
    p.add_argument("--query-every", type=int, default=1, help="query the policy every N control steps")
    p.add_argument("--ensemble", choices=("exp", "none"), default="exp",
                   help="'exp': ACT temporal ensembling; 'none': execute the newest chunk")
    p.add_argument("--ensemble-m", type=float, default=0.01, help="temporal ensembling weight exp(-m * i)")
    p.add_argument("--ddim-steps", type=int, default=None, help="denoising steps (default: the config's)")
    p.add_argument("--no-ema", action="store_true", help="use raw params even where an EMA was saved")
    p.add_argument("--cublas-gemms", choices=("auto", "on", "off"), nargs="?", const="on", default="auto",
                   help="GPU: compile the rollout without XLA's Triton GEMM fusions, so cuBLAS folds the MLP's "
                        "GELU into its GEMM (ditjax.rollout.CUBLAS_GEMMS; 1,024 worlds 10%% more env steps/s on an "
                        "H100). 'auto' (default): on from 64 worlds per device; the bare flag means 'on'")
    p.add_argument("--videos", type=int, default=2, help="episodes to save as MP4 (0: none)")
    p.add_argument("--mcap", action="store_true", help="also write the video episodes as MCAP files")
    p.add_argument("--text-encoder", default=None, help="override the runs' instruction encoder")
    p.add_argument("--out", type=Path, default=None,
                   help="report folder (default: FIRST_RUN/eval_<task>; with several tasks OUT/<task>)")
    p.add_argument("--compile-cache", default=None, metavar="DIR|off",
                   help="persistent XLA compilation cache (default: $DITJAX_COMPILE_CACHE or ~/.cache/ditjax/xla)")
    args = p.parse_args(argv)
    for flag, value, least in (("--episodes", args.episodes, 1), ("--worlds", args.worlds, 1),
                               ("--steps", args.steps, 1), ("--query-every", args.query_every, 1),
                               ("--ddim-steps", args.ddim_steps, 1), ("--videos", args.videos, 0),
                               ("--devices", args.devices, 1)):
        if value is not None and value < least:
            p.error(f"{flag} {value}: must be at least {least}")
    return args


def main(argv=None):
    args = parse_args(argv)
    from ditjax import compile_cache, xla_cpu
    xla_cpu.set_cpu_flags()  # before any backend starts: the XLA:CPU hang workaround and fusion setting
    compile_cache.enable(args.compile_cache)
    import jax

    import envs
    from ditjax import evaluation as ev

    runs = [ev.load_run(p, use_ema=not args.no_ema) for p in args.checkpoint]
    ev.check_same_config(runs, args.text_encoder)
    tasks = args.task or [runs[0].meta.get("task")]
    if tasks == [None]:
        raise SystemExit("--task is required: the checkpoint does not record the task it was trained on")
    if len(set(tasks)) != len(tasks):
        raise SystemExit(f"--task {' '.join(tasks)}: a task is named twice")
    cfg = runs[0].cfg
    for task in tasks:  # every task and run checked before anything compiles
        probe = envs.make(task, cameras=(), image_size=cfg.image_size)  # no renderer
        for r in runs:
            ev.check_compatible(r.cfg, probe, where=str(r.path))
    devices = jax.local_devices()
    if args.devices is not None:
        if args.devices > len(devices):  # at least 1: parse_args
            raise SystemExit(f"--devices {args.devices}: this process sees {len(devices)} device(s)")
        devices = devices[:args.devices]
    names = [str(r.path) for r in runs]
    params, stats = ev.stack_params(runs), ev.stack_stats(runs)  # one stack for every task
    summaries = {}
    for task in tasks:
        if args.out is None:
            out_dir = Path(names[0]) / f"eval_{task}"
        else:
            out_dir = args.out if len(tasks) == 1 else args.out / task
        summaries[task] = _evaluate_task(args, runs, params, stats, names, task, devices, out_dir)
    if len(tasks) > 1:
        print(ev.format_task_average(summaries))
        path = args.out / "tasks.json" if args.out else Path(names[0]) / "eval_tasks.json"
        ev.save_json(path, {"tasks": tasks, "runs": names, "summaries": summaries,
                            "average": ev.task_average(summaries)})
        print(f"all tasks: {path}")
    return 0


def _evaluate_task(args, runs, params, stats, names, task, devices, out_dir) -> dict:
    """One task's episodes for every run (one compiled program over the stacked `params`, `stats`); writes its
    report folder; returns the summary."""
    import jax
    import numpy as np
    from tqdm import tqdm

    import envs
    from ditjax import evaluation as ev
    from ditjax.policy import make_policy
    from ditjax.rollout import gemm_options, jit_over_devices, rollout_seeds

    cfg = runs[0].cfg
    env = envs.make(task, cameras=cfg.cameras, image_size=cfg.image_size)
    policy = make_policy(cfg)
    goal_table = ev.goal_table_for(cfg, env, args.text_encoder or runs[0].meta.get("text_encoder"))
    worlds = min(args.worlds or ev.DEFAULT_WORLDS_PER_DEVICE * len(devices), args.episodes)
    worlds = -(-worlds // len(devices)) * len(devices)  # every device gets the same number of worlds
    steps = min(args.steps or env.horizon, env.horizon)
    if args.steps and args.steps > env.horizon:  # every episode has ended by then: later steps change nothing
        print(f"--steps {args.steps}: {task} ends after {env.horizon} steps; running {env.horizon}")
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)

    def compile_for(worlds: int):
        """(the rollout compiled for `worlds` worlds per call, its GEMM options, the videos it records)."""
        # Videos come from the first compiled call; worlds may exceed the episodes (rounded up to the devices).
        n_video = min(args.videos, args.episodes, worlds)
        gemms = gemm_options(args.cublas_gemms, worlds // len(devices))  # None: XLA's default GEMMs
        run_fn = jit_over_devices(lambda p, s, k: rollout_seeds(
            policy, p, env, k, stats_stack=s, steps=steps, query_every=args.query_every, ensemble=args.ensemble,
            ensemble_m=args.ensemble_m, goal_table=goal_table, frames=n_video, sample_steps=args.ddim_steps),
            n_args=3, devices=devices, compiler_options=gemms)
        print(f"compiling the rollout of {worlds} worlds x {len(runs)} run(s) on {jax.devices()[0].device_kind} ...")
        compiled = run_fn.lower(params, stats, jax.numpy.resize(keys, (worlds,) + keys.shape[1:])).compile()
        return compiled, gemms, n_video

    out_dir.mkdir(parents=True, exist_ok=True)  # an earlier report here no longer stands, even if this crashes
    ev.save_json(out_dir / "report.json", {"task": task, "episodes": args.episodes, "episodes_done": 0,
                                           "complete": False, "seed": args.seed, "runs": names})
    t0 = time.perf_counter()
    measured = []  # (worlds per device, bytes) of each compiled rollout
    while True:  # each pass that does not fit the device's memory recompiles for strictly fewer worlds
        compiled, gemms, n_video = compile_for(worlds)
        fit = _worlds_in_memory(args, compiled, params, stats, worlds, devices, measured)
        if fit == worlds:
            break
        worlds = fit
    compile_s = time.perf_counter() - t0  # timed apart from the episodes
    if n_video < args.videos:
        print(f"videos: {n_video} (the first compiled call's episodes; raise --worlds or --episodes for more)")
    chunks = [keys[i:i + worlds] for i in range(0, args.episodes, worlds)]
    if len(chunks[-1]) < worlds:  # pad the last call to the compiled batch size, drop the extra results
        pad = worlds - len(chunks[-1])
        chunks[-1] = jax.numpy.concatenate([chunks[-1], jax.numpy.resize(keys, (pad,) + keys.shape[1:])])
    results, first_frames = [], None

    def report_of(done: int, wall: float) -> tuple[dict, dict]:
        """(results, report) of the first `done` episodes (all of them once every call has returned)."""
        res = {k: np.concatenate([r[k] for r in results], axis=1)[:, :done] for k in results[0]}
        return res, {
            "task": task, "episodes": args.episodes, "episodes_done": done, "complete": done == args.episodes,
            "seed": args.seed, "runs": names, "query_every": args.query_every, "ensemble": args.ensemble,
            "ensemble_m": args.ensemble_m, "steps": steps, "worlds_per_call": worlds, "compile_s": compile_s,
            "wall_s": wall,
            "env_steps_per_s": len(runs) * len(results) * worlds * steps / wall,  # padded worlds ran too
            "summary": ev.summarize(res["success"], names), "progress_mean": res["progress"].mean(axis=1).tolist(),
            "diverged": res["diverged"].sum(axis=1).tolist(), "length_mean": res["length"].mean(axis=1).tolist(),
            "success_step_median": [float(np.median(s[s >= 0])) if np.any(s >= 0) else None
                                    for s in res["success_step"]],
            "stages": {"names": list(env.stages),
                       "reached": ev.stage_rates(res["stage"], len(env.stages)).tolist()},
            "instructions": list(env.instructions),
            "per_instruction": ev.success_by_instruction(res["success"], res["instruction"], len(env.instructions)),
            "per_episode": {k: res[k].tolist() for k in ("success", "success_step", "stage", "progress", "length",
                                                         "instruction", "diverged")},
            "device": str(jax.devices()[0].device_kind), "devices": len(devices),
            "cublas_gemms": gemms is not None, "cublas_gemms_mode": args.cublas_gemms}

    t0 = time.perf_counter()
    bar = tqdm(total=args.episodes, desc=f"eval {task} x {len(runs)} run(s)", unit="ep")
    for i, k in enumerate(chunks):
        out = jax.device_get(compiled(params, stats, k))
        if i == 0 and n_video:
            first_frames = out.pop("frames")
        out.pop("frames", None)
        results.append(out)
        done = min((i + 1) * worlds, args.episodes)
        if done < args.episodes:  # a crash or kill later keeps the episodes done so far ("complete": false)
            ev.save_json(out_dir / "report.json", report_of(done, time.perf_counter() - t0)[1])
        bar.update(min(worlds, args.episodes - i * worlds))
    bar.close()
    res, report = report_of(args.episodes, time.perf_counter() - t0)
    summary = report["summary"]
    ev.save_json(out_dir / "report.json", report)
    print(ev.format_table(task, summary))
    print(ev.format_stages(env.stages, np.array(report["stages"]["reached"]), names))
    if len(env.instructions) > 1:
        for text, row in zip(env.instructions, report["per_instruction"]):
            rates = ", ".join("-" if r is None else f"{100 * r:.1f}%" for r in row["success"])
            print(f"  {rates} over {row['episodes']} episode(s): {text}")
    print(f"{report['env_steps_per_s']:.0f} env steps/s on {report['device']} (compilation {compile_s:.1f} s, "
          f"not counted); diverged episodes per run: {report['diverged']}")
    curves = ev.success_by_step(res["success_step"], res["success"], steps)
    plot = ev.plot_success_by_step(out_dir / "success_by_step.png", curves, names,
                                   title=f"{task}: % of episodes succeeded by control step")
    if plot is not None:
        print(f"success by step: {plot}")
    if first_frames is not None:
        for s in range(len(runs)):
            for e in range(n_video):
                instruction = env.instructions[int(res["instruction"][s, e])]
                images = {c: first_frames["images"][c][s, :, e] for c in first_frames["images"]}
                status = ev.episode_status(len(next(iter(images.values()))), int(res["success_step"][s, e]),
                                           float(res["stage"][s, e]), env.stages, float(res["success"][s, e]))
                try:
                    path = ev.write_video(out_dir / f"run{s}_episode{e}.mp4", images, instruction, fps=env.fps,
                                          status=status)
                    print(f"video: {path}")
                except ev.VideoError as err:   # the report is written; the MCAP files need no encoder
                    print(f"video not written: {err}", file=sys.stderr)
                if args.mcap:
                    length = int(res["length"][s, e])
                    ev.write_rollout_mcap(out_dir / f"run{s}_episode{e}.mcap", env, task, images,
                                          first_frames["proprio"][s, :, e], first_frames["action"][s, :, e],
                                          length, float(res["success"][s, e]), instruction)
    print(f"report: {out_dir / 'report.json'}")
    return summary


def _worlds_in_memory(args, compiled, params, stats, worlds: int, devices, measured: list) -> int:
    """`worlds` where the compiled rollout fits the device's memory (or the device reports no limit, as the
    CPU), else fewer: the count XLA's memory analysis of the programs compiled so far (`measured`, appended
    to) predicts to fit. With --worlds given, a warning naming that count (and `worlds`, as asked); without,
    the caller recompiles for it."""
    from ditjax import evaluation as ev
    from ditjax.data.dataset import device_bytes
    need, limit = ev.compiled_bytes(compiled), ev.device_memory_limit(devices[0])
    if need is None or limit is None or need <= ev.MEMORY_MARGIN * limit:
        return worlds
    n_dev = len(devices)
    measured.append((worlds // n_dev, need))
    per_device = min(ev.worlds_that_fit(measured, device_bytes((params, stats)), limit), worlds // n_dev - 1)
    what = (f"the rollout of {worlds // n_dev} worlds per device needs {need / 2**30:.2f} GiB on each, over "
            f"{ev.MEMORY_MARGIN:.0%} of the {limit / 2**30:.2f} GiB a device holds")
    if per_device < 1:
        raise SystemExit(f"{what}, and not even one world fits: use smaller images, fewer cameras or runs, or a "
                         "larger device")
    if args.worlds is not None:  # as asked: the analysis is a prediction, the allocator has the last word
        print(f"warning: --worlds {args.worlds}: {what}; --worlds {per_device * n_dev} should fit (XLA's memory "
              "analysis). Running as asked", file=sys.stderr)
        return worlds
    print(f"{what}: compiling for {per_device * n_dev} worlds per call")
    return per_device * n_dev


if __name__ == "__main__":
    from ditjax.errors import run_main
    sys.exit(run_main(main))
