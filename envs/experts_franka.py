"""Batched scripted experts for the Franka tasks, acting in the task's own action space
(end-effector twist + gripper command).

Each expert interpolates end-effector waypoints (position, yaw of the downward-pointing hand,
gripper command) in time and tracks them with a feed-forward + proportional Cartesian velocity
law. Waypoints are randomised per episode from a key (phase durations, grasp points along the
object, approach heights, sweep start, lever push point), and the carry/place waypoints are given
for the held object and anchored to its live offset in the hand, so a grasp that slipped still
lands the object where it should. Pure JAX: `init`/`act` are jit/vmap-able.

    expert = make_franka_expert(env)
    plan = expert.init(key, state)
    action, plan = expert.act(plan, state)
    traj, success = envs.experts.run_episodes(env, keys, expert=expert)
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from envs import franka
from envs.experts import Expert

OPEN, CLOSED = 0.0, 1.0          # gripper command (DROID convention)
POS_GAIN = 6.0                   # 1/s, proportional gain on the end-effector position error
ROT_GAIN = 5.0                   # 1/s, on the orientation error
# The plan clock runs at full rate while the TCP is within LAG_OK of its target, at half rate up to
# LAG_SLOW, and waits beyond: a slow joint configuration delays the plan instead of closing the
# gripper in the air.
LAG_OK, LAG_SLOW = 0.015, 0.04


@dataclasses.dataclass(frozen=True)
class FrankaPlan:
    """Waypoint track of the hand and the live anchor to the held object."""

    times: jax.Array    # f32[K] control step of each waypoint (increasing)
    pos: jax.Array      # f32[K, 3] TCP target (world), or the held object's target where rel=1
    yaw: jax.Array      # f32[K] hand yaw (fingers' closing axis from world x), or the object's where rel=1
    grip: jax.Array     # f32[K] gripper command
    rel: jax.Array      # f32[K] weight of the hand-object anchor added to pos / yaw
    anchor: jax.Array   # f32[4] TCP minus object position (3) and hand minus object yaw (1)
    freeze: jax.Array   # f32[] step after which the anchor is held instead of following the state
    t: jax.Array        # f32[] plan clock (control steps; slows down while the hand lags its target)

    def replace(self, **kw) -> "FrankaPlan":
        return dataclasses.replace(self, **kw)


jax.tree_util.register_dataclass(
    FrankaPlan, data_fields=["times", "pos", "yaw", "grip", "rel", "anchor", "freeze", "t"], meta_fields=[])


def _wp(t, pos, yaw, grip, rel=0.0):
    return {"t": t, "pos": pos, "yaw": yaw, "grip": grip, "rel": rel}


def _uniform(key, lo, hi, shape=()):
    return jax.random.uniform(key, shape, minval=jnp.asarray(lo, jnp.float32), maxval=jnp.asarray(hi, jnp.float32))


def _schedule(key, durations, limit, jitter=(0.85, 1.15)):
    """Cumulative waypoint times from nominal phase durations, each scaled by a random factor,
    rescaled to end by `limit` steps."""
    scale = _uniform(key, jitter[0], jitter[1], (len(durations),))
    times = jnp.cumsum(jnp.asarray(durations, jnp.float32) * scale)
    times = times * jnp.minimum(1.0, limit / times[-1])
    return jnp.concatenate([jnp.zeros(1), times])


def hand_yaw(rot):
    """Yaw of the fingers' closing axis (the hand's y axis) about world z."""
    return jnp.arctan2(rot[1, 1], rot[0, 1])


def object_yaw(quat):
    """Yaw of an object's x axis about world z."""
    r = franka.quat_to_mat(quat)
    return jnp.arctan2(r[1, 0], r[0, 0])


def _wrap_half(a):
    """Wraps an angle to [-pi/2, pi/2): a parallel gripper is symmetric under a half turn."""
    return (a + 0.5 * jnp.pi) % jnp.pi - 0.5 * jnp.pi


def _interp(plan, t, anchor):
    times = plan.times
    i = jnp.clip(jnp.sum(times <= t) - 1, 0, times.shape[0] - 2)
    f = jnp.clip((t - times[i]) / jnp.maximum(times[i + 1] - times[i], 1e-6), 0.0, 1.0)
    at = lambda k: (plan.pos[k] + plan.rel[k] * anchor[:3], plan.yaw[k] + plan.rel[k] * anchor[3])
    (p0, y0), (p1, y1) = at(i), at(i + 1)
    return (1 - f) * p0 + f * p1, (1 - f) * y0 + f * y1, (1 - f) * plan.grip[i] + f * plan.grip[i + 1]


def _make(env, build: Callable, held: Callable) -> Expert:
    """Shared init/act around a task's waypoint builder.

    `build(key, state) -> (waypoints, freeze)`; `held(data) -> (position f32[3], yaw f32[])` of the
    object the hand carries, whose offset in the hand anchors the rel=1 waypoints until `freeze`.
    """
    dt = env.control_dt

    def live_anchor(state):
        ee, rot = env.ee_pose(state.data)
        pos, yaw = held(state.data)
        return jnp.concatenate([ee - pos, _wrap_half(hand_yaw(rot) - yaw)[None]])

    def init(key, state):
        wps, freeze = build(key, state)
        arr = {f: jnp.stack([jnp.asarray(w[f], jnp.float32) for w in wps]) for f in ("t", "pos", "yaw", "grip", "rel")}
        return FrankaPlan(times=arr["t"], pos=arr["pos"], yaw=arr["yaw"], grip=arr["grip"], rel=arr["rel"],
                          anchor=live_anchor(state), freeze=jnp.asarray(freeze, jnp.float32), t=jnp.float32(0.0))

    def act(plan, state):
        t = plan.t
        anchor = jnp.where(t < plan.freeze, live_anchor(state), plan.anchor)
        ee, rot = env.ee_pose(state.data)
        p_now, yaw_now, _ = _interp(plan, t, anchor)
        lag = jnp.linalg.norm(p_now - ee)
        rate = jnp.where(lag < LAG_OK, 1.0, jnp.where(lag < LAG_SLOW, 0.5, 0.0))
        # The target of this step is where the clock will actually be, and the feed-forward is the
        # target's motion at that rate: with a full-rate feed-forward on a stopped clock, a hand that
        # ran ahead of its target by 1/(POS_GAIN dt) steps' travel gets a zero command and the plan
        # never resumes (seen on fast approach segments).
        p_next, yaw_next, grip = _interp(plan, t + rate, anchor)
        lin = (p_next - p_now) / dt + POS_GAIN * (p_next - ee)
        target_rot = franka.rot_z(yaw_next) @ jnp.asarray(franka.DOWN_ROT)
        ang = (yaw_next - yaw_now) / dt * jnp.array([0.0, 0.0, 1.0]) + ROT_GAIN * franka.rotation_error(rot, target_rot)
        action = franka.clip_action(jnp.concatenate([lin, ang, grip[None]]))
        return action, plan.replace(anchor=anchor, t=plan.t + rate)

    return Expert(init=init, act=act)


# ----------------------------------------------------------------------------------------------
# Toasting: grasp the slice from above, carry it over the slot, lower it in, release, press the lever.

def _toast_expert(env) -> Expert:
    from envs.tasks import franka_toast as task

    def held(data):
        pos, quat = env.bread_pose(data)
        return pos, object_yaw(quat)

    def build(key, state):
        keys = jax.random.split(key, 8)
        ee0, rot0 = env.ee_pose(state.data)
        bread, quat = env.bread_pose(state.data)
        yaw = _wrap_half(object_yaw(quat))
        along = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw), 0.0])            # the slice's width axis
        grasp = (bread + _uniform(keys[0], -0.012, 0.012) * along
                 + jnp.array([0.0, 0.0, task.BREAD_HALF[2] - _uniform(keys[1], 0.013, 0.02)]))
        above = grasp + jnp.array([0.0, 0.0, _uniform(keys[2], 0.08, 0.13)])
        slot = env.toaster_pos(state.data)
        carry_h = task.TOASTER_TOP + task.BREAD_HALF[2] + _uniform(keys[3], 0.03, 0.06)
        inside = task.SLOT_FLOOR + task.BREAD_HALF[2] + 0.004
        lever, _ = env.lever_pos(state.data)
        press_xy = jnp.concatenate([_uniform(keys[4], -0.004, 0.004, (2,)), jnp.zeros(1)])
        touch = lever + press_xy + jnp.array([0.0, 0.0, 0.008 + 0.012])  # pad tips on the knob's top
        ts = _schedule(keys[5], [30, 20, 8, 18, 30, 20, 8, 12, 22, 20, 8], limit=env.horizon - 25.0)
        release_up = jnp.array([0.0, 0.0, _uniform(keys[6], 0.06, 0.09)])
        wps = [
            _wp(ts[0], ee0, hand_yaw(rot0), OPEN),
            _wp(ts[1], above, yaw, OPEN),                                          # above the slice
            _wp(ts[2], grasp, yaw, OPEN),                                          # down
            _wp(ts[3], grasp, yaw, CLOSED),                                        # close
            _wp(ts[4], grasp + jnp.array([0.0, 0.0, 0.13]), yaw, CLOSED),          # lift
            _wp(ts[5], slot.at[2].set(carry_h), 0.0, CLOSED, rel=1.0),             # slice over the slot
            _wp(ts[6], slot.at[2].set(inside), 0.0, CLOSED, rel=1.0),              # lower it in
            _wp(ts[7], slot.at[2].set(inside), 0.0, OPEN, rel=1.0),                # release
            _wp(ts[8], slot.at[2].set(inside) + release_up, 0.0, OPEN, rel=1.0),   # hand up
            _wp(ts[9], touch + jnp.array([0.0, 0.0, 0.06]), 0.0, CLOSED),          # above the lever
            _wp(ts[10], touch - jnp.array([0.0, 0.0, 0.065]), 0.0, CLOSED),        # press (past the stop)
            _wp(ts[11], touch - jnp.array([0.0, 0.0, 0.065]), 0.0, CLOSED),
        ]
        # The hand-slice offset is held from the start of the descent into the slot on: a slice
        # touching the walls or the floor must not drag its own target.
        return wps, ts[5]

    return _make(env, build, held)


# ----------------------------------------------------------------------------------------------
# Wiping: grasp the sponge, set it down behind the debris, sweep along +x into the dustpan.

def _wipe_expert(env) -> Expert:
    from envs.tasks import franka_wipe as task

    def held(data):
        pos, quat = env.sponge_pose(data)
        return pos, object_yaw(quat)

    def build(key, state):
        keys = jax.random.split(key, 8)
        ee0, rot0 = env.ee_pose(state.data)
        sponge, quat = env.sponge_pose(state.data)
        yaw = _wrap_half(object_yaw(quat))
        along = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw), 0.0])              # the sponge's long axis
        # Pads cover the sponge's top 2.4 cm, just clear of the debris' tops.
        grasp = sponge + _uniform(keys[0], -0.015, 0.015) * along + jnp.array([0.0, 0.0, task.SPONGE_HALF[2] - 0.012])
        above = grasp + jnp.array([0.0, 0.0, _uniform(keys[1], 0.07, 0.12)])
        debris = env.debris_pos(state.data)
        pan = env.dustpan_pos(state.data)
        lane = 0.5 * (debris[:, 1].max() + debris[:, 1].min()) + _uniform(keys[2], -0.004, 0.004)
        start_x = debris[:, 0].min() - task.SPONGE_HALF[0] - task.DEBRIS_HALF - _uniform(keys[3], 0.012, 0.03)
        end_x = pan[0] + _uniform(keys[4], -0.005, 0.01)
        low = task.SPONGE_HALF[2] - 0.003          # sponge centre slightly below resting: keeps contact
        hover = task.SPONGE_HALF[2] + _uniform(keys[5], 0.04, 0.07)
        ts = _schedule(keys[6], [30, 20, 8, 12, 30, 15, 50, 5, 10], limit=env.horizon - 20.0)
        wps = [
            _wp(ts[0], ee0, hand_yaw(rot0), OPEN),
            _wp(ts[1], above, yaw, OPEN),                                              # above the sponge
            _wp(ts[2], grasp, yaw, OPEN),                                              # down
            _wp(ts[3], grasp, yaw, CLOSED),                                            # close
            _wp(ts[4], grasp + jnp.array([0.0, 0.0, 0.06]), yaw, CLOSED),              # lift
            _wp(ts[5], jnp.stack([start_x, lane, hover]), 0.0, CLOSED, rel=1.0),       # behind the debris
            _wp(ts[6], jnp.stack([start_x, lane, low]), 0.0, CLOSED, rel=1.0),         # down on the table
            _wp(ts[7], jnp.stack([end_x, lane, low]), 0.0, CLOSED, rel=1.0),           # sweep
            _wp(ts[8], jnp.stack([end_x, lane, low]), 0.0, CLOSED, rel=1.0),
            _wp(ts[9], jnp.stack([end_x - 0.03, lane, hover]), 0.0, CLOSED, rel=1.0),  # lift clear
        ]
        return wps, ts[5]

    return _make(env, build, held)


FRANKA_EXPERTS = {"franka_toast": _toast_expert, "franka_wipe": _wipe_expert}


def make_franka_expert(env) -> Expert:
    """The scripted expert of a Franka task (`franka_toast`, `franka_wipe`)."""
    if env.name not in FRANKA_EXPERTS:
        raise ValueError(f"no Franka scripted expert for task {env.name!r}; available: {tuple(FRANKA_EXPERTS)}")
    return FRANKA_EXPERTS[env.name](env)
