"""Issue 6, on a GPU: does evaluate.py's memory check (XLA's memory analysis of the compiled rollout against
the allocator's limit) hold where the limit is real?

    python benchmarks/memory_check.py [--episodes N] [--steps 20] [--query-every 10] [--out DIR]

Saves an untrained `dit_release` checkpoint (3 cameras, 224x224; the weights do not change the memory) and
runs `evaluate.py` on it without --worlds and without its default cap (`DEFAULT_WORLDS_PER_DEVICE`), so every
episode is asked for in one call. The default N is 1.25x the worlds that should fit (7.5 GiB per 1,024 worlds,
H200, 2026-12-25): about 12,000 on an H100, 21,000 on an H200. Every rollout compiled
on the way is logged with the bytes the analysis gives it; after the run, the allocator's peak is read. The
check holds where the program that ran was predicted to fit (under `MEMORY_MARGIN` of the limit), ran
without running out of memory, and peaked near its prediction.
Writes DIR/memory_check.md and DIR/memory_check.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--query-every", type=int, default=10)
    p.add_argument("--task", default="aloha_transfer_cube")
    p.add_argument("--out", type=Path, default=Path("runs/memory_check"))
    a = p.parse_args(argv)
    import jax
    import ditjax
    import envs
    import evaluate
    from ditjax import evaluation as ev
    from ditjax import train as T
    from ditjax.data.normalize import NormStats, stats_to_dict

    env = envs.make(a.task, cameras=())
    cams = ("cam_high", "cam_left_wrist", "cam_right_wrist")
    cfg = ditjax.PolicyConfig.preset("dit_release", cameras=cams, image_size=(224, 224),
                                     proprio_dim=env.proprio_dim, action_dim=env.action_dim, chunk=100,
                                     compute_dtype="bfloat16")
    state = T.init_state(ditjax.make_policy(cfg), T.TrainConfig(steps=1), jax.random.PRNGKey(0))
    stats = {k: NormStats(mean=np.zeros(d, np.float32), std=np.ones(d, np.float32),
                          min=-np.ones(d, np.float32), max=np.ones(d, np.float32))
             for k, d in (("proprio", env.proprio_dim), ("actions", env.action_dim))}
    run = a.out / "run"
    T.save_state(run, state, {"policy_config": dataclasses.asdict(cfg), "stats": stats_to_dict(stats),
                              "task": a.task, "instructions": list(env.instructions), "text_encoder": None})
    del state

    seen = []  # the analysed bytes of every compiled rollout, in order (evaluate.py's log names their worlds)
    real = ev.compiled_bytes

    def spy(compiled):
        seen.append(real(compiled))
        return seen[-1]

    ev.compiled_bytes = spy
    limit = ev.device_memory_limit(jax.devices()[0])
    if a.episodes is None:
        a.episodes = int(1.25 * ev.MEMORY_MARGIN * limit / (7.5 * 2 ** 30 / 1024)) if limit else 2
    ev.DEFAULT_WORLDS_PER_DEVICE = a.episodes  # all at once: the memory check, not the cap, has to act
    status, error = "ok", None
    try:
        rc = evaluate.main(["--checkpoint", str(run), "--episodes", str(a.episodes), "--steps", str(a.steps),
                            "--query-every", str(a.query_every), "--videos", "0", "--devices", "1",
                            "--out", str(a.out / "eval")])
    except Exception as e:  # an out-of-memory at run time is the failure this script looks for
        status, error, rc = "error", f"{type(e).__name__}: {str(e)[:400]}", None
    peak = (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use")
    report_path = a.out / "eval" / "report.json"
    worlds = json.loads(report_path.read_text())["worlds_per_call"] if report_path.exists() else None
    result = {"device": jax.devices()[0].device_kind, "episodes": a.episodes, "steps": a.steps,
              "query_every": a.query_every, "limit_gib": limit / 2 ** 30 if limit else None,
              "margin": ev.MEMORY_MARGIN, "compiled_gib": [b / 2 ** 30 if b else None for b in seen],
              "worlds_per_call": worlds, "peak_gib": peak / 2 ** 30 if peak else None, "status": status,
              "error": error, "rc": rc}
    if seen and seen[-1] and peak:
        result["peak_over_prediction"] = peak / seen[-1]
    a.out.mkdir(parents=True, exist_ok=True)
    ev.save_json(a.out / "memory_check.json", result)
    lines = [f"# evaluate.py's memory check on {result['device']}", "",
             f"{a.episodes} episodes of {a.task}, {a.steps} steps, query every {a.query_every}, no --worlds; "
             f"allocator limit {result['limit_gib']} GiB, margin {ev.MEMORY_MARGIN}", "",
             "| compiled program | XLA memory analysis GiB |", "| --- | --- |"]
    lines += [f"| {i + 1} | {g:.2f} |" if g else f"| {i + 1} | - |" for i, g in enumerate(result["compiled_gib"])]
    lines += ["", f"ran with {worlds} worlds per call: {status}" + (f" ({error})" if error else ""),
              f"allocator peak {result['peak_gib']} GiB; peak / last prediction "
              f"{result.get('peak_over_prediction')}"]
    (a.out / "memory_check.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0 if status == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
