"""Scripted experts for the extra ALOHA tasks, built on `envs.experts` (waypoints + DLS IK).

    expert = make_pick_place_expert(env)
    traj, success = experts.run_episodes(env, keys, expert=expert)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import experts
from envs.experts import CLOSED, OPEN, _make, _schedule, _start, _uniform, _wp


def _select_track(use_a, track_a, track_b):
    """Waypoint-wise choice between two equally long tracks (traced condition)."""
    return [{k: jnp.where(use_a, a[k], b[k]) for k in a} for a, b in zip(track_a, track_b)]


def make_pick_place_expert(env) -> experts.Expert:
    """The arm on the objects' side picks the named object and drops it in the named receptacle.

    Randomised per episode: timing, approach and carry heights, gripper pitch, grasp and drop
    offsets; which arm acts follows the (random) side of the table the scene is laid out on.
    """
    from envs.tasks import pick_place as task

    def build(key, state):
        keys = jax.random.split(key, 10)
        starts = _start(env, state)
        obj, rec = env.target(state.data)
        pos = env.object_pos(state.data, obj)
        goal = env.receptacle_pos(state.data, rec)
        rest_z = jnp.asarray(task.OBJECT_HALF_Z)[obj]
        rot = (jnp.deg2rad(_uniform(keys[0], 50.0, 70.0)), 0.0)
        approach = _uniform(keys[1], 0.05, 0.09)
        grasp = jnp.stack([_uniform(keys[2], -0.006, 0.006), 0.0, _uniform(keys[3], 0.004, 0.01)])
        carry = _uniform(keys[4], 0.07, 0.11)
        drop_xy = _uniform(keys[5], -0.012, 0.012, (2,))
        drop_z = _uniform(keys[6], 0.004, 0.01)
        ts = _schedule(keys[7], [70, 30, 20, 25, 45, 25, 12, 20], limit=env.horizon - 15.0)
        place = jnp.concatenate([goal[:2] + drop_xy, jnp.array([rest_z])]) + grasp
        tracks = []
        for start, p0, r0 in starts:
            active = [
                _wp(ts[0], start, p0, r0, CLOSED),
                _wp(ts[1], pos + grasp + jnp.array([0.0, 0.0, approach]), *rot, OPEN),   # above object
                _wp(ts[2], pos + grasp, *rot, OPEN),                                     # down
                _wp(ts[3], pos + grasp, *rot, CLOSED),                                   # close
                _wp(ts[4], pos + grasp + jnp.array([0.0, 0.0, carry]), *rot, CLOSED),    # lift
                _wp(ts[5], place + jnp.array([0.0, 0.0, carry]), *rot, CLOSED),          # above receptacle
                _wp(ts[6], place + jnp.array([0.0, 0.0, drop_z]), *rot, CLOSED),         # lower
                _wp(ts[7], place + jnp.array([0.0, 0.0, drop_z]), *rot, OPEN),           # release
                _wp(ts[8], place + jnp.array([0.0, 0.0, carry]), *rot, OPEN),            # retreat
            ]
            idle = [_wp(t, start, p0, r0, CLOSED) for t in ts]
            tracks.append((active, idle))
        right_acts = pos[0] > 0.0
        left = _select_track(right_acts, tracks[0][1], tracks[0][0])
        right = _select_track(right_acts, tracks[1][0], tracks[1][1])
        return left, right, jnp.zeros(2)

    def anchor(state):
        return jnp.zeros((2, 3))

    return _make(env, build, anchor)


def make_pen_uncap_expert(env) -> experts.Expert:
    """Right arm picks the pen near its centre of mass and holds it up; the left arm, horizontal,
    closes on the live cap position and pulls it off along -x.

    Randomised per episode: timing, pitch, grasp point, meeting point, the left gripper's roll
    (fingers on the cap's sides or top/bottom) and the pull length.
    """
    from envs.tasks import pen_uncap as task

    def build(key, state):
        keys = jax.random.split(key, 12)
        (left_start, left_p0, left_r0), (right_start, right_p0, right_r0) = _start(env, state)
        pen, _ = env.pen_pose(state.data)
        rot_r = (jnp.deg2rad(_uniform(keys[0], 50.0, 70.0)), 0.0)
        approach = _uniform(keys[1], 0.05, 0.09)
        # Pen + cap centre of mass lies 15 mm towards the cap from the barrel centre.
        grasp = jnp.stack([_uniform(keys[2], -0.012, 0.0), 0.0, _uniform(keys[3], 0.003, 0.007)])
        meet = jnp.stack([_uniform(keys[4], 0.05, 0.1), pen[1], _uniform(keys[5], 0.18, 0.25)])
        roll_l = jnp.where(jax.random.bernoulli(keys[6]), jnp.pi / 2, 0.0)
        rot_l = (0.0, roll_l)
        left_in = jnp.stack([_uniform(keys[7], -0.008, 0.0), 0.0, 0.0])
        pull = _uniform(keys[8], 0.07, 0.1)
        ts = _schedule(keys[9], [70, 30, 20, 25, 45, 30, 30, 15, 40, 20], limit=env.horizon - 15.0)
        right = [
            _wp(ts[0], right_start, right_p0, right_r0, CLOSED),
            _wp(ts[1], pen + grasp + jnp.array([0.0, 0.0, approach]), *rot_r, OPEN),    # above pen
            _wp(ts[2], pen + grasp, *rot_r, OPEN),                                      # down
            _wp(ts[3], pen + grasp, *rot_r, CLOSED),                                    # close
            _wp(ts[4], pen + grasp + jnp.array([0.0, 0.0, 0.08]), *rot_r, CLOSED),      # lift
            _wp(ts[5], meet, *rot_r, CLOSED),                                           # present
            _wp(ts[10], meet, *rot_r, CLOSED),
        ]
        left = [
            _wp(0.0, left_start, left_p0, left_r0, CLOSED),
            _wp(ts[6], jnp.array([-0.12, 0.0, 0.0]), *rot_l, OPEN, rel=1.0),          # in front of cap
            _wp(ts[7], left_in, *rot_l, OPEN, rel=1.0),                                # around cap
            _wp(ts[8], left_in, *rot_l, CLOSED, rel=1.0),                              # close
            _wp(ts[9], left_in - jnp.array([pull, 0.0, 0.0]), *rot_l, CLOSED, rel=1.0),  # pull off
            _wp(ts[10], left_in - jnp.array([pull, 0.0, -0.02]), *rot_l, CLOSED, rel=1.0),
        ]
        return left, right, jnp.stack([ts[8], 0.0])      # left follows the cap until it closes

    def anchor(state):
        return jnp.stack([env.cap_pos(state.data), jnp.zeros(3)])

    return _make(env, build, anchor)
