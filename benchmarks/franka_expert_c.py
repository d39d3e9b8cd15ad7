"""The Franka scripted experts driving MuJoCo C physics: a fast CPU stand-in for the MJX success test.

    python benchmarks/franka_expert_c.py [--task franka_wipe franka_toast] [--seeds 200]

`pytest -m slow tests/test_franka.py` runs each expert on 200 MJX worlds, seconds on a GPU but hours on two
CPU cores. Here the same jitted expert (batched over the worlds) picks each action from the worlds' joint
positions, the same DLS controller turns it into joint targets, and MuJoCo C (float64) steps each world;
the final state is scored by the task's own `_evaluate`. Seeds are the test's (`split(PRNGKey(2024), N)`).
MuJoCo C and MJX agree to float round-off per step (tests/test_franka.py) but contact-rich episodes can
drift apart, so this is a proxy: the MJX test stays the measurement of record.

The expert reads only `state.data.qpos` (hand pose by forward kinematics, object poses from free joints),
which is all the stand-in state carries.
"""

from __future__ import annotations

import argparse
import sys
import time
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run(task: str, n_seeds: int) -> np.ndarray:
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx
    import envs
    from envs import experts_franka, franka
    env = envs.make(task, cameras=())
    expert = experts_franka.make_franka_expert(env)
    keys = jax.random.split(jax.random.PRNGKey(2024), n_seeds)
    k_reset, k_plan = jax.vmap(jax.random.split)(keys).transpose(1, 0, 2)  # as envs.experts.run_episodes
    state = jax.jit(jax.vmap(env.reset))(k_reset)
    plan = jax.jit(jax.vmap(expert.init))(k_plan, state)
    act = jax.jit(jax.vmap(lambda p, q: expert.act(p, types.SimpleNamespace(data=types.SimpleNamespace(qpos=q)))))
    ctrl = jax.jit(jax.vmap(lambda q, c, a: franka.twist_to_ctrl(env.kinematics, q[:7], c, a, env.control_dt)))
    m = env.mj_model
    worlds = []
    for q0, c0 in zip(np.asarray(state.data.qpos, np.float64), np.asarray(state.data.ctrl, np.float64)):
        d = mujoco.MjData(m)
        d.qpos[:], d.ctrl[:] = q0, c0
        mujoco.mj_forward(m, d)
        worlds.append(d)
    for _ in range(env.horizon):
        q = jnp.asarray(np.stack([d.qpos for d in worlds]), jnp.float32)
        action, plan = act(plan, q)
        c = np.asarray(ctrl(q, jnp.asarray(np.stack([d.ctrl for d in worlds]), jnp.float32), action), np.float64)
        for d, c_i in zip(worlds, c):
            d.ctrl[:] = c_i
            for _ in range(env.n_substeps):
                mujoco.mj_step(m, d)
    evaluate = jax.jit(env._evaluate)
    return np.array([float(evaluate(mjx.put_data(m, d))[1]) for d in worlds])


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--task", nargs="+", default=["franka_wipe", "franka_toast"])
    p.add_argument("--seeds", type=int, default=200)
    a = p.parse_args()
    for task in a.task:
        t0 = time.perf_counter()
        success = run(task, a.seeds)
        print(f"{task}: {int((success == 1).sum())}/{a.seeds} full successes with MuJoCo C physics, mean credit "
              f"{success.mean():.3f}, {time.perf_counter() - t0:.0f} s; failed seeds: "
              f"{np.nonzero(success < 1)[0].tolist()}")


if __name__ == "__main__":
    main()
