"""Closed-loop throughput: env steps per second for batched MJX rollouts, with and without render and policy.

    python benchmarks/rollout.py [--task aloha_transfer_cube] [--worlds 1 64 1024 4096] [--steps 20]
                                 [--preset dit_release] [--image-size 224] [--out benchmarks/rollout.md]

Modes: physics only; physics + render (3 cameras every step); physics + render + policy queried every step
and every 10 steps (`ditjax.rollout`, temporal ensembling). Baseline: the same episode as a sequential loop
(MuJoCo C `mj_step`, one world, images from our renderer at batch 1, the jitted policy at batch 1).
Reports steps/s (after compilation), the policy's FLOPs per query (XLA cost analysis), and the fraction of
the card's measured bf16 matmul rate the policy work represents.
"""

from __future__ import annotations

import argparse
import sys
import time
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import device_name, jax_bf16_matmul_tflops, markdown_table  # noqa: E402

CAMS = ("cam_high", "cam_low", "cam_right_wrist")


def _timed(fn, *args):
    out = fn(*args)
    import jax
    jax.block_until_ready(out)  # compile + first run
    t0 = time.perf_counter()
    out = fn(*args)
    jax.block_until_ready(out)
    return time.perf_counter() - t0


def physics_only(task, n, steps):
    import jax
    import envs
    env = envs.make(task, cameras=())
    act = jax.numpy.zeros((n, env.action_dim))

    def run(keys):
        s = jax.vmap(env.reset)(keys)
        a = act + s.obs["proprio"]  # hold the initial pose
        s, _ = jax.lax.scan(lambda s, _: (jax.vmap(env.step)(s, a), None), s, None, length=steps)
        return s.success

    keys = jax.random.split(jax.random.PRNGKey(0), n)
    return _timed(jax.jit(run), keys)


def physics_render(task, n, steps, size):
    import jax
    import envs
    env = envs.make(task, cameras=CAMS, image_size=(size, size))

    def run(keys):
        s = jax.vmap(env.reset)(keys)
        a = s.obs["proprio"]
        def body(s, _):
            s = jax.vmap(env.step)(s, a)
            return s, s.obs["images"][CAMS[0]][:, 0, 0, 0].astype(jax.numpy.float32).sum()
        s, chk = jax.lax.scan(body, s, None, length=steps)
        return chk

    keys = jax.random.split(jax.random.PRNGKey(0), n)
    return _timed(jax.jit(run), keys)


def with_policy(task, n, steps, size, preset, query_every, dtype):
    import jax
    import envs
    import ditjax
    from ditjax.rollout import rollout
    env = envs.make(task, cameras=CAMS, image_size=(size, size))
    cfg = ditjax.PolicyConfig.preset(preset, cameras=CAMS, image_size=(size, size), proprio_dim=env.proprio_dim,
                                     action_dim=env.action_dim, chunk=100, compute_dtype=dtype)
    policy = ditjax.make_policy(cfg)
    params = policy.init(jax.random.PRNGKey(0))
    fn = jax.jit(lambda p, k: rollout(policy, p, env, k, steps=steps, query_every=query_every)["success"])
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    return _timed(fn, params, keys)


def policy_flops(preset, size, dtype):
    import jax
    import ditjax
    cfg = ditjax.PolicyConfig.preset(preset, cameras=CAMS, image_size=(size, size), proprio_dim=14, action_dim=14,
                                     chunk=100, compute_dtype=dtype)
    policy = ditjax.make_policy(cfg)
    params = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    obs = {"images": {c: jax.ShapeDtypeStruct((1, size, size, 3), np.uint8) for c in CAMS},
           "proprio": jax.ShapeDtypeStruct((1, 14), np.float32)}
    cost = jax.jit(policy.sample).lower(params, obs, jax.random.PRNGKey(0)).cost_analysis()  # pre-optimisation
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost["flops"]) if cost and "flops" in cost else float("nan")


def sequential(task, steps, size, preset, dtype):
    """One world: MuJoCo C physics, our renderer at batch 1, the jitted policy every step."""
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx
    import envs
    import ditjax
    from envs.render import make_renderer
    env = envs.make(task, cameras=())
    cfg = ditjax.PolicyConfig.preset(preset, cameras=CAMS, image_size=(size, size), proprio_dim=env.proprio_dim,
                                     action_dim=env.action_dim, chunk=100, compute_dtype=dtype)
    policy = ditjax.make_policy(cfg)
    params = policy.init(jax.random.PRNGKey(0))
    renderer = make_renderer(env.mj_model, CAMS, size, size)
    fields = ("cam_xpos", "cam_xmat", "geom_xpos", "geom_xmat", "xmat", "xpos", "light_xpos", "light_xdir")
    render = jax.jit(lambda arrays: renderer(types.SimpleNamespace(**arrays)))
    sample = jax.jit(policy.sample)
    m = env.mj_model
    d = mujoco.MjData(m)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    mjx.get_data_into(d, m, state.data)
    n_sub = env.n_substeps

    def one_step(t):
        rgb = render({f: getattr(d, f) for f in fields}).rgb  # the C data's poses, rendered on the device
        obs = {"images": {c: rgb[i][None] for i, c in enumerate(CAMS)},
               "proprio": jnp.asarray(state.obs["proprio"])[None]}
        chunk = np.asarray(sample(params, obs, jax.random.PRNGKey(t)))
        d.ctrl[:] = np.asarray(env._ctrl(jnp.asarray(chunk[0, 0])))
        for _ in range(n_sub):
            mujoco.mj_step(m, d)

    one_step(0)  # compile
    t0 = time.perf_counter()
    for t in range(steps):
        one_step(t)
    return time.perf_counter() - t0


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="aloha_transfer_cube")
    p.add_argument("--worlds", type=int, nargs="+", default=[1, 64, 1024, 4096])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--preset", default="dit_release")
    p.add_argument("--dtype", default="bfloat16")
    p.add_argument("--policy-max-worlds", type=int, default=4096)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    peak = jax_bf16_matmul_tflops()
    flops = policy_flops(a.preset, a.image_size, a.dtype)
    rows = []

    def add(mode, n, dt, q=None):
        sps = n * a.steps / dt
        row = {"mode": mode, "worlds": n, "steps_s": sps, "ms_per_step": dt / a.steps * 1e3}
        if q:
            row["policy_tflops"] = sps / q * flops / 1e12
            row["frac_bf16_peak"] = row["policy_tflops"] / peak
        rows.append(row)
        print(row, flush=True)

    for n in a.worlds:
        add("physics", n, physics_only(a.task, n, a.steps))
        add(f"physics+render ({len(CAMS)} cams)", n, physics_render(a.task, n, a.steps, a.image_size))
        if n <= a.policy_max_worlds:
            for q in (1, 10):
                add(f"physics+render+policy q={q}", n,
                    with_policy(a.task, n, a.steps, a.image_size, a.preset, q, a.dtype), q)
    seq = sequential(a.task, a.steps, a.image_size, a.preset, a.dtype)
    add("sequential C loop + policy q=1", 1, seq, 1)
    base = rows[-1]["steps_s"]
    for r in rows:
        r["x_sequential"] = r["steps_s"] / base
    text = (f"Device: {device_name()}; task {a.task}; {a.preset} ({a.dtype}), {len(CAMS)} cameras at "
            f"{a.image_size}x{a.image_size}; {a.steps} control steps timed after compilation; policy "
            f"{flops / 1e9:.1f} GFLOP per query per world (XLA cost analysis, batch 1); bf16 matmul peak "
            f"{peak:.0f} TFLOP/s measured\n\n")
    text += markdown_table(rows, [("mode", "mode"), ("worlds", "worlds"), ("steps_s", "env steps/s"),
                                  ("ms_per_step", "ms per control step"), ("policy_tflops", "policy TFLOP/s"),
                                  ("frac_bf16_peak", "fraction of bf16 peak"), ("x_sequential", "x sequential")])
    print(text)
    if a.out:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
