"""Checks every MJX task shares in its tests: agreement with MuJoCo C, and a NaN kept inside its own world.

The ALOHA tasks (tests/test_envs.py, tests/test_aloha_tasks.py) and the Franka tasks (tests/test_franka.py)
run the same two checks on their own fixtures; the checks live here once.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# MJX state fields copied into MuJoCo C's MjData to start both from one world's state (empty ones are no-ops).
_COPIED = ("qpos", "qvel", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat", "userdata")


def mjdata_from_world(env, state, world):
    """A float64 MjData holding world `world` of a batched MJX env state."""
    d = mujoco.MjData(env.mj_model)
    for name in _COPIED:
        getattr(d, name)[:] = np.asarray(getattr(state.data, name)[world], np.float64)
    d.time = float(state.data.time[world])
    return d


def run_against_c(env, step, state, *, batch, action_at, ctrl_of, steps=50, world=0):
    """`steps` control steps in MJX (every world) and in MuJoCo C (world `world`) from the same state.

    action_at(k) -> the action of control step k (the same for every world); ctrl_of(action, d) -> the actuator
    targets C gets for it, from its MjData d before the step. Returns (MJX state, MjData) after the steps.
    """
    d = mjdata_from_world(env, state, world)
    s = state
    for k in range(steps):
        action = np.asarray(action_at(k), np.float32)
        s = step(s, jnp.broadcast_to(jnp.asarray(action), (batch, action.shape[-1])))
        d.ctrl[:] = np.asarray(ctrl_of(action, d), np.float64)
        for _ in range(env.n_substeps):
            mujoco.mj_step(env.mj_model, d)
    return s, d


def assert_matches_c(env, start, end, d, world, *, moving, atol):
    """MJX's `end` state equals MuJoCo C's `d` after the same steps from `start`, and the robot really moved.

    moving: how many leading qpos entries are the robot's (a comparison of a robot standing still is no test).
    """
    moved = np.abs(d.qpos[:moving] - np.asarray(start.data.qpos[world, :moving])).max()
    assert moved > 0.1, f"the comparison must exercise real motion (moved {moved:.3f})"
    err = np.abs(np.asarray(end.data.qpos[world], np.float64) - d.qpos)
    print(f"{env.name}: max |qpos_mjx - qpos_c| over the steps = {err.max():.2e}")
    assert err.max() < atol, err


def assert_aloha_matches_c(task, *, batch, atol, world=0):
    """An ALOHA task fixture (env, step, settled, hold): 50 control steps of both arms moving smoothly around the
    held pose, both grippers cycling, agree between MJX and MuJoCo C within atol."""
    env, state, base = task["env"], task["settled"], np.asarray(task["hold"][world])

    def action_at(k):
        action = base.copy()
        action[[0, 1, 2, 7, 8, 9]] += 0.3 * np.sin(0.1 * k) * np.array([1, 0.5, -0.5, -1, 0.5, -0.5])
        action[[6, 13]] = 0.5 + 0.5 * np.sin(0.2 * k)
        return action

    end, d = run_against_c(env, task["step"], state, batch=batch, action_at=action_at,
                           ctrl_of=lambda action, _d: env._ctrl(jnp.asarray(action)), world=world)
    assert_matches_c(env, state, end, d, world, moving=16, atol=atol)


def assert_nan_isolated(step, state, action, *, bad, batch, fields):
    """A NaN put into world `bad`'s qpos, or into its action, leaves every other world bit-identical and freezes
    `bad` as diverged.

    fields: (name, getter) pairs compared across the clean and the dirty run, e.g. ("qpos", lambda s: s.data.qpos).
    """
    dirty = state.replace(data=state.data.replace(qpos=state.data.qpos.at[bad, 2].set(np.nan)))
    _assert_isolated(step, state, dirty, action, action, bad=bad, batch=batch, fields=fields)
    _assert_isolated(step, state, state, action, jnp.asarray(action).at[bad, 0].set(np.nan), bad=bad, batch=batch,
                     fields=fields)


def _assert_isolated(step, state, dirty, action, dirty_action, *, bad, batch, fields):
    clean_s, dirty_s = state, dirty
    for _ in range(3):
        clean_s, dirty_s = step(clean_s, action), step(dirty_s, dirty_action)
    others = np.arange(batch) != bad
    for name, get in fields:
        np.testing.assert_array_equal(np.asarray(get(dirty_s))[others], np.asarray(get(clean_s))[others], err_msg=name)
    assert bool(dirty_s.info["diverged"][bad]) and bool(dirty_s.done[bad]) and float(dirty_s.success[bad]) == 0.0
    assert not np.any(np.asarray(dirty_s.info["diverged"])[others])
    # The diverged world is frozen at a sanitised state: no NaN left anywhere in it.
    for leaf in jax.tree_util.tree_leaves(dirty_s):
        leaf = np.asarray(leaf)
        if np.issubdtype(leaf.dtype, np.floating):
            assert np.all(np.isfinite(leaf[bad]))


QPOS = ("qpos", lambda s: s.data.qpos)
QVEL = ("qvel", lambda s: s.data.qvel)
CTRL = ("ctrl", lambda s: s.data.ctrl)
PROPRIO = ("proprio", lambda s: s.obs["proprio"])
OUTCOME = (("reward", lambda s: s.reward), ("success", lambda s: s.success), ("done", lambda s: s.done))
