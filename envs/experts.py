"""Batched scripted experts for the ALOHA tasks: end-effector waypoints + damped-least-squares IK.

Like ACT's scripted policies, each expert interpolates gripper waypoints in time; unlike them, the
waypoints are randomised per episode from a key (timing, approach height, grasp offsets, pitch,
meeting point), and later waypoints may be anchored to the live state (the cube's position for
the hand-over, the grasp offset of the held object for the insertion), which makes the expert
robust to objects shifting in the grasp. Everything is pure JAX: `init`/`act` are jit/vmap-able.

    expert = make_expert(env)
    plan = expert.init(key, state)
    action, plan = expert.act(plan, state)
    traj, success = run_episodes(env, keys)      # whole batch in one jitted lax.scan
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs import aloha

OPEN, CLOSED = 1.0, 0.0


@dataclasses.dataclass(frozen=True)
class Plan:
    """Per-arm waypoint tracks (arm 0 = left, 1 = right) and the IK warm start."""

    times: jax.Array   # f32[2, K] control step of each waypoint (increasing)
    pos: jax.Array     # f32[2, K, 3] end-effector position (world, or offset from the anchor)
    rel: jax.Array     # f32[2, K] weight of the live anchor added to `pos`
    pitch: jax.Array   # f32[2, K] gripper pitch below horizontal (rad)
    roll: jax.Array    # f32[2, K] gripper roll about its pointing axis (rad)
    grip: jax.Array    # f32[2, K] gripper opening in [0, 1]
    q: jax.Array       # f32[2, 6] last IK solution
    anchor: jax.Array  # f32[2, 3] anchor in use (live until `freeze`, then held)
    freeze: jax.Array  # f32[2] step after which the anchor stops following the state
    t: jax.Array       # int32[] control step

    def replace(self, **kw) -> "Plan":
        return dataclasses.replace(self, **kw)


jax.tree_util.register_dataclass(
    Plan, data_fields=["times", "pos", "rel", "pitch", "roll", "grip", "q", "anchor", "freeze", "t"], meta_fields=[])


@dataclasses.dataclass(frozen=True)
class Expert:
    """`init(key, state) -> Plan`; `act(plan, state) -> (action f32[14], plan)`."""

    init: Callable
    act: Callable


def _wp(t, pos, pitch, roll, grip, rel=0.0):
    return {"t": t, "pos": pos, "pitch": pitch, "roll": roll, "grip": grip, "rel": rel}


def _stack(tracks, horizon):
    """Two lists of waypoints -> padded arrays (the shorter track repeats its last waypoint)."""
    k = max(len(tr) for tr in tracks)
    out = {f: [] for f in ("t", "pos", "pitch", "roll", "grip", "rel")}
    for tr in tracks:
        tr = list(tr) + [dict(tr[-1], t=horizon + 1.0 + i) for i in range(k - len(tr))]
        for f in out:
            out[f].append(jnp.stack([jnp.asarray(w[f], jnp.float32) for w in tr]))
    return {f: jnp.stack(v) for f, v in out.items()}


def _schedule(key, durations, jitter=(0.85, 1.15), limit=390.0):
    """Cumulative waypoint times from nominal phase durations, each scaled by a random factor;
    rescaled if the sequence would end after `limit` steps."""
    scale = jax.random.uniform(key, (len(durations),), minval=jitter[0], maxval=jitter[1])
    d = jnp.asarray(durations, jnp.float32) * scale
    times = jnp.cumsum(d)
    times = times * jnp.minimum(1.0, limit / times[-1])
    return jnp.concatenate([jnp.zeros(1), times])


def _uniform(key, lo, hi, shape=()):
    return jax.random.uniform(key, shape, minval=jnp.asarray(lo, jnp.float32), maxval=jnp.asarray(hi, jnp.float32))


def _arm_q(state):
    qpos = state.data.qpos
    return jnp.stack([qpos[0:6], qpos[8:14]])


def _current_ee(env, state):
    q = _arm_q(state)
    return [env.kinematics[a].fk(q[i]) for i, a in enumerate(aloha.ARMS)]


def _start(env, state):
    """(position, pitch, roll) of both grippers now (Rz Ry Rx angles of their rotation)."""
    out = []
    for pos, rot in _current_ee(env, state):
        out.append((pos, -jnp.arcsin(jnp.clip(rot[2, 0], -1, 1)), jnp.arctan2(rot[2, 1], rot[2, 2])))
    return out


def _interp(plan, arm, t, anchor):
    times = plan.times[arm]
    i = jnp.clip(jnp.sum(times <= t) - 1, 0, times.shape[0] - 2)
    f = jnp.clip((t - times[i]) / jnp.maximum(times[i + 1] - times[i], 1e-6), 0.0, 1.0)
    p0 = plan.pos[arm, i] + plan.rel[arm, i] * anchor
    p1 = plan.pos[arm, i + 1] + plan.rel[arm, i + 1] * anchor
    lerp = lambda x: (1 - f) * x[arm, i] + f * x[arm, i + 1]
    return (1 - f) * p0 + f * p1, lerp(plan.pitch), lerp(plan.roll), lerp(plan.grip)


def _target_rot(kin, pos, pitch, roll):
    """Gripper orientation with the yaw of the arm's own vertical plane through `pos`.

    The ViperX joints after the waist all lie in that plane, so such a pose needs no wrist roll
    to correct yaw; demanding a world-fixed yaw instead drives the roll-pitch-roll wrist through
    its singularity (wrist_angle = 0), where the IK target flips by pi."""
    yaw = jnp.arctan2(pos[1] - kin.base_pos[1], pos[0] - kin.base_pos[0])
    return aloha.mat_from_euler_zyx(yaw, pitch, roll)


def _make(env, build: Callable, anchor: Callable) -> Expert:
    """Shared init/act around a task's waypoint builder and live-anchor function.

    `build(key, state) -> (left_track, right_track, freeze f32[2])`. The anchor follows the state
    until `freeze` and is then held: once an object is pushed against something (the pin) or
    carried by the anchored gripper itself, a live anchor would feed back into its own target.
    """

    def init(key, state):
        left, right, freeze = build(key, state)
        arr = _stack((left, right), env.horizon)
        return Plan(times=arr["t"], pos=arr["pos"], rel=arr["rel"], pitch=arr["pitch"], roll=arr["roll"],
                    grip=arr["grip"],
                    q=_arm_q(state), anchor=anchor(state), freeze=jnp.asarray(freeze, jnp.float32),
                    t=jnp.int32(0))

    def act(plan, state):
        t = plan.t.astype(jnp.float32) + 1.0      # target for the end of this control step
        anchors = jnp.where((t < plan.freeze)[:, None], anchor(state), plan.anchor)
        qs, grips = [], []
        for i, arm in enumerate(aloha.ARMS):
            kin = env.kinematics[arm]
            pos, pitch, roll, grip = _interp(plan, i, t, anchors[i])
            qs.append(kin.ik(plan.q[i], pos, _target_rot(kin, pos, pitch, roll)))
            grips.append(grip)
        action = jnp.concatenate([qs[0], grips[0][None], qs[1], grips[1][None]]).astype(jnp.float32)
        return action, plan.replace(q=jnp.stack(qs), anchor=anchors, t=plan.t + 1)

    return Expert(init=init, act=act)


# ----------------------------------------------------------------------------------------------
# Transfer cube (ACT PickAndTransferPolicy, re-timed and randomised).

def _transfer_cube_expert(env) -> Expert:
    def build(key, state):
        keys = jax.random.split(key, 8)
        (left_start, left_p0, left_r0), (right_start, right_p0, right_r0) = _start(env, state)
        cube = env.cube_pos(state.data)
        # Right gripper pitched down towards the cube; fingers close across the arm's plane.
        pitch = jnp.deg2rad(_uniform(keys[0], 50.0, 70.0))
        pick = (pitch, 0.0)
        approach = _uniform(keys[1], 0.05, 0.09)
        grasp = jnp.stack([_uniform(keys[2], -0.006, 0.006), 0.0, _uniform(keys[3], 0.004, 0.01)])
        meet = jnp.array([0.0, 0.5, 0.25]) + _uniform(keys[4], [-0.03, -0.04, -0.03], [0.03, 0.04, 0.03], (3,))
        # Left gripper horizontal, rolled 90 deg so its fingers close on the cube's top and bottom.
        meet_rot = (0.0, jnp.pi / 2)
        left_in = jnp.stack([_uniform(keys[5], -0.008, 0.002), 0.0, _uniform(keys[6], -0.003, 0.003)])
        # Phases: right above cube, down, close, lift, to meet | left to the cube, close, wait,
        # right opens, both retreat. The right gripper opens only once the left one has closed
        # (ACT opens it while the left closes, which can drop the cube).
        ts = _schedule(keys[7], [90, 40, 35, 30, 25, 12, 40, 30, 15, 20, 45])
        right = [
            _wp(ts[0], right_start, right_p0, right_r0, CLOSED),
            _wp(ts[1], cube + jnp.array([grasp[0], 0.0, approach]), *pick, OPEN),    # above cube
            _wp(ts[2], cube + grasp, *pick, OPEN),                                   # go down
            _wp(ts[3], cube + grasp, *pick, CLOSED),                                 # close
            _wp(ts[4], meet + jnp.array([0.05, 0.0, 0.0]), *pick, CLOSED),           # lift
            _wp(ts[5], meet, *pick, CLOSED),                                         # to meet point
            _wp(ts[9], meet, *pick, CLOSED),
            _wp(ts[10], meet, *pick, OPEN),                                          # release
            _wp(ts[11], meet + jnp.array([0.12, 0.0, 0.02]), *pick, OPEN),           # retreat
        ]
        left_pre = jnp.array([-0.1, 0.0, 0.0])
        left = [
            _wp(0.0, left_start, left_p0, left_r0, CLOSED),
            _wp(ts[6] * 0.6, meet + left_pre, *meet_rot, OPEN),                          # approach
            _wp(ts[6], meet + left_pre, *meet_rot, OPEN),
            _wp(ts[7], left_in, *meet_rot, OPEN, rel=1.0),                               # around cube
            _wp(ts[8], left_in, *meet_rot, CLOSED, rel=1.0),                             # close
            _wp(ts[10], left_in, *meet_rot, CLOSED, rel=1.0),
            _wp(ts[11], meet + jnp.array([-0.1, 0.0, 0.02]), *meet_rot, CLOSED),         # pull away
        ]
        return left, right, jnp.stack([ts[8], 0.0])      # left follows the cube until it closes

    def anchor(state):
        return jnp.stack([env.cube_pos(state.data), jnp.zeros(3)])

    return _make(env, build, anchor)


# ----------------------------------------------------------------------------------------------
# Insertion (ACT InsertionPolicy, with the meeting done in object coordinates).

def _insertion_expert(env) -> Expert:
    from envs.tasks import insertion as task

    def build(key, state):
        keys = jax.random.split(key, 12)
        (left_start, left_p0, left_r0), (right_start, right_p0, right_r0) = _start(env, state)
        peg, _ = env.peg_pose(state.data)
        socket, _ = env.socket_pose(state.data)
        pitch_l = jnp.deg2rad(_uniform(keys[0], 50.0, 70.0))
        pitch_r = jnp.deg2rad(_uniform(keys[1], 50.0, 70.0))
        rot_l, rot_r = (pitch_l, 0.0), (pitch_r, 0.0)
        approach_l = _uniform(keys[2], 0.05, 0.09)
        approach_r = _uniform(keys[3], 0.05, 0.09)
        # Grasps near the objects' centres (no gravity torque about the finger axis).
        grasp_l = jnp.stack([_uniform(keys[4], -0.006, 0.006), 0.0, _uniform(keys[5], 0.006, 0.012)])
        grasp_r = jnp.stack([_uniform(keys[6], -0.006, 0.006), 0.0, _uniform(keys[7], 0.012, 0.016)])
        # Meeting on the arms' mid-line (y = 0.5): there both grippers' natural yaws are 0 / pi,
        # so the peg and the socket point along the same axis.
        meet = jnp.array([0.0, 0.5, 0.15]) + _uniform(keys[8], [-0.03, -0.01, -0.02], [0.03, 0.01, 0.03], (3,))
        push = _uniform(keys[9], 0.002, 0.008)
        ts = _schedule(keys[10], [110, 45, 40, 60, 30, 50])
        # Object-frame targets: the socket centre and the peg centre; touching the pin needs the
        # peg's tip (centre - 0.06 x) at the pin's tip (socket centre + 0.04 x).
        reach = task.PEG_HALF[0] + task.PIN_TIP
        socket_final = meet - jnp.array([0.5 * reach, 0.0, 0.0])
        peg_final = socket_final + jnp.array([reach - push, 0.0, 0.0])
        left = [
            _wp(ts[0], left_start, left_p0, left_r0, CLOSED),
            _wp(ts[1], socket + grasp_l + jnp.array([0.0, 0.0, approach_l]), *rot_l, OPEN),
            _wp(ts[2], socket + grasp_l, *rot_l, OPEN),
            _wp(ts[3], socket + grasp_l, *rot_l, CLOSED),
            _wp(ts[4], socket_final - jnp.array([0.05, 0.0, 0.0]), *rot_l, CLOSED, rel=1.0),
            _wp(ts[5], socket_final, *rot_l, CLOSED, rel=1.0),
        ]
        right = [
            _wp(ts[0], right_start, right_p0, right_r0, CLOSED),
            _wp(ts[1], peg + grasp_r + jnp.array([0.0, 0.0, approach_r]), *rot_r, OPEN),
            _wp(ts[2], peg + grasp_r, *rot_r, OPEN),
            _wp(ts[3], peg + grasp_r, *rot_r, CLOSED),
            _wp(ts[4], peg_final + jnp.array([0.08, 0.0, 0.0]), *rot_r, CLOSED, rel=1.0),   # line up
            _wp(ts[5], peg_final + jnp.array([0.04, 0.0, 0.0]), *rot_r, CLOSED, rel=1.0),
            _wp(ts[6], peg_final, *rot_r, CLOSED, rel=1.0),                                # push in
        ]
        # Grasp offsets are held from the end of the line-up on, so the push is pure position
        # control and a peg stopped by the pin cannot drag its own target further in.
        return left, right, jnp.stack([ts[5], ts[5]])

    def anchor(state):
        # Live grasp offsets (gripper minus held object); with rel=1 the waypoint is then the
        # object's target position, whatever slip happened during the grasp and lift.
        (left_ee, _), (right_ee, _) = _current_ee(env, state)
        peg, _ = env.peg_pose(state.data)
        socket, _ = env.socket_pose(state.data)
        return jnp.stack([left_ee - socket, right_ee - peg])

    return _make(env, build, anchor)


def _extra_expert(module: str, maker: str):
    """Experts defined in other modules, imported on use (they build on this module's helpers)."""
    def make(env) -> Expert:
        import importlib
        return getattr(importlib.import_module(module), maker)(env)
    return make


_EXPERTS = {"aloha_transfer_cube": _transfer_cube_expert, "aloha_insertion": _insertion_expert,
            "aloha_pick_place": _extra_expert("envs.experts_aloha_extra", "make_pick_place_expert"),
            "aloha_pen_uncap": _extra_expert("envs.experts_aloha_extra", "make_pen_uncap_expert"),
            "aloha_sushi_cut": _extra_expert("envs.experts_aloha_extra", "make_sushi_cut_expert"),
            "franka_toast": _extra_expert("envs.experts_franka", "make_franka_expert"),
            "franka_wipe": _extra_expert("envs.experts_franka", "make_franka_expert")}


def make_expert(env) -> Expert:
    """The scripted expert of `env`'s task."""
    name = getattr(env, "expert_task", env.name)   # a task variant uses its base task's expert
    if name not in _EXPERTS:
        raise ValueError(f"no scripted expert for task {env.name!r}; available: {tuple(_EXPERTS)}")
    return _EXPERTS[name](env)


def _rollout_fn(env, expert):
    def one(key):
        key_reset, key_plan = jax.random.split(key)
        state = env.reset(key_reset)
        plan = expert.init(key_plan, state)

        def body(carry, _):
            state, plan = carry
            action, plan = expert.act(plan, state)
            out = {"images": state.obs["images"], "proprio": state.obs["proprio"], "actions": action}
            state = env.step(state, action)
            out.update(reward=state.reward, progress=state.metrics["progress"])
            return (state, plan), out

        (state, _), traj = jax.lax.scan(body, (state, plan), None, length=env.horizon)
        traj["diverged"] = state.info["diverged"]
        traj["instruction"] = state.info["instruction"]
        return traj, state.success

    return jax.jit(jax.vmap(one))


# XLA:CPU (jaxlib 0.10.2) was seen to stall, all worker threads idle, when this rollout ran 200
# worlds in one call while 50 ran fine; on CPU the batch is therefore cut into chunks of this size
# (padded, so one compiled shape serves every chunk). Accelerators take the whole batch at once.
# A task may ask for smaller CPU chunks (`cpu_max_batch`): aloha_sushi_cut stalled at 50 worlds
# (2 of 2 tries) and ran at 10 and 25 (XLA_FLAGS=--xla_cpu_multi_thread_eigen=false also avoids it).
CPU_MAX_BATCH = 50


def run_episodes(env, keys, expert: Expert | None = None, *, max_batch: int | None = None):
    """Runs the expert on `len(keys)` episodes in one jitted, vmapped lax.scan (per chunk).

    Returns (traj, success f32[B]); traj holds per-step "images" {cam: uint8[B,T,H,W,3]},
    "proprio" f32[B,T,P] and "actions" f32[B,T,A] (observation at t and the action taken at t),
    "reward"/"progress" f32[B,T] (after the action), and per-episode "diverged", "instruction".
    `max_batch` bounds the worlds per call (default: all, or on CPU the env's `cpu_max_batch` if it
    has one, else CPU_MAX_BATCH).
    """
    cache = env.__dict__.setdefault("_expert_rollouts", {})
    name = "default" if expert is None else id(expert)
    if name not in cache:
        cache[name] = _rollout_fn(env, expert if expert is not None else make_expert(env))
    fn = cache[name]
    n = keys.shape[0]
    if max_batch is None:
        max_batch = getattr(env, "cpu_max_batch", CPU_MAX_BATCH) if jax.default_backend() == "cpu" else n
    if n <= max_batch:
        return fn(keys)
    parts = []
    for start in range(0, n, max_batch):
        chunk = keys[start:start + max_batch]
        pad = max_batch - chunk.shape[0]
        if pad:
            chunk = jnp.concatenate([chunk, jnp.broadcast_to(chunk[-1:], (pad,) + chunk.shape[1:])])
        out = fn(chunk)
        parts.append(jax.tree_util.tree_map(lambda x: x[:max_batch - pad], out))
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *parts)
