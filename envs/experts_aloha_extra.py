"""Scripted experts for the extra ALOHA tasks, built on `envs.experts` (waypoints + DLS IK).

    expert = make_pick_place_expert(env)
    traj, success = experts.run_episodes(env, keys, expert=expert)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from envs import aloha, experts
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


# ----------------------------------------------------------------------------------------------
# Sushi cut: waypoints anchored to one of several live points each.

@dataclasses.dataclass(frozen=True)
class AnchoredPlan:
    """`experts.Plan` with several live anchors per arm; each waypoint weighs them (`rel`)."""

    times: jax.Array   # f32[2, K]
    pos: jax.Array     # f32[2, K, 3] offset from the weighted anchors
    rel: jax.Array     # f32[2, K, M] weight of each anchor (one-hot: world, knife, mark 0-2)
    pitch: jax.Array   # f32[2, K]
    roll: jax.Array    # f32[2, K]
    grip: jax.Array    # f32[2, K]
    q: jax.Array       # f32[2, 6] last IK solution
    anchor: jax.Array  # f32[2, M, 3] anchors in use (live until `freeze`, then held)
    freeze: jax.Array  # f32[2, M]
    t: jax.Array       # int32[]

    def replace(self, **kw) -> "AnchoredPlan":
        return dataclasses.replace(self, **kw)


jax.tree_util.register_dataclass(
    AnchoredPlan, data_fields=["times", "pos", "rel", "pitch", "roll", "grip", "q", "anchor", "freeze", "t"],
    meta_fields=[])


def _make_anchored(env, build, anchor) -> experts.Expert:
    """Like `experts._make`, with `anchor(state) -> f32[2, M, 3]` and `build` returning freeze f32[2, M]."""

    def init(key, state):
        left, right, freeze = build(key, state)
        arr = experts._stack((left, right), env.horizon)
        return AnchoredPlan(times=arr["t"], pos=arr["pos"], rel=arr["rel"], pitch=arr["pitch"], roll=arr["roll"],
                            grip=arr["grip"], q=experts._arm_q(state), anchor=anchor(state),
                            freeze=jnp.asarray(freeze, jnp.float32), t=jnp.int32(0))

    def act(plan, state):
        t = plan.t.astype(jnp.float32) + 1.0
        anchors = jnp.where((t < plan.freeze)[..., None], anchor(state), plan.anchor)
        qs, grips = [], []
        for i, arm in enumerate(aloha.ARMS):
            times = plan.times[i]
            k = jnp.clip(jnp.sum(times <= t) - 1, 0, times.shape[0] - 2)
            f = jnp.clip((t - times[k]) / jnp.maximum(times[k + 1] - times[k], 1e-6), 0.0, 1.0)
            p0 = plan.pos[i, k] + plan.rel[i, k] @ anchors[i]
            p1 = plan.pos[i, k + 1] + plan.rel[i, k + 1] @ anchors[i]
            lerp = lambda x: (1 - f) * x[i, k] + f * x[i, k + 1]
            pos = (1 - f) * p0 + f * p1
            kin = env.kinematics[arm]
            qs.append(kin.ik(plan.q[i], pos, experts._target_rot(kin, pos, lerp(plan.pitch), lerp(plan.roll))))
            grips.append(lerp(plan.grip))
        action = jnp.concatenate([qs[0], grips[0][None], qs[1], grips[1][None]]).astype(jnp.float32)
        return action, plan.replace(q=jnp.stack(qs), anchor=anchors, t=plan.t + 1)

    return experts.Expert(init=init, act=act)


def _wrap_half(a):
    """Angle modulo pi, in [-pi/2, pi/2) (a parallel gripper is symmetric under a half turn)."""
    return (a + jnp.pi / 2) % jnp.pi - jnp.pi / 2


class _Track:
    """One arm's waypoints, built in order; `add(active, wp)` keeps the arm where it is when inactive."""

    def __init__(self, first):
        self.wps = [first]

    @property
    def last(self):
        return self.wps[-1]

    def add(self, active, wp):
        hold = self.last
        self.wps.append({k: jnp.where(active, jnp.asarray(wp[k], jnp.float32), jnp.asarray(hold[k], jnp.float32))
                         for k in hold})


def make_sushi_cut_expert(env) -> experts.Expert:
    """Place the roll on the board, take the knife out of the cup with arm A, hand it to arm B, which
    grips the handle from the side, level, and cuts the three marks.

    Randomised per episode: which arm is A (left or right), which arm places the roll (A before
    fetching the knife, or B, before or while A fetches it), the cut order, timing, grasp points on
    the roll and the handle, approach / carry / lift heights, the hand-over point and the drop and
    cut heights. A holds the knife and the roll with its fingers pointing down (pitch 90 deg), so its
    wrist roll can turn them to any yaw: the knife is handed over turned square to B, and the roll is
    laid across B's blade.
    """
    from envs.tasks import sushi_cut as task

    n_anchor = 2 + task.N_MARKS
    hot = jnp.eye(n_anchor)
    world, knife_anchor = hot[0], hot[1]
    down, level = jnp.pi / 2, 0.0
    bases = [jnp.asarray(env.kinematics[a].base_pos) for a in aloha.ARMS]

    def yaw_of(arm, pos):
        """Yaw of the vertical plane of arm `arm` (traced 0/1) through `pos` (its gripper's natural yaw)."""
        base = jnp.where(arm == 1, bases[1], bases[0])
        return jnp.arctan2(pos[1] - base[1], pos[0] - base[0])

    def build(key, state):
        keys = iter(jax.random.split(key, 32))
        u = lambda lo, hi, shape=(): _uniform(next(keys), lo, hi, shape)
        data = state.data
        starts = _start(env, state)
        roll, _ = env.roll_pose(data)
        axis = env.roll_axis(data)
        roll_yaw = jnp.arctan2(axis[1], axis[0])
        knife, kquat = env.knife_pose(data)
        krot = aloha.quat_to_mat(kquat)
        knife_yaw = jnp.arctan2(krot[1, 0], krot[0, 0])
        board = env.board_pos(data)

        # ---- strategy
        arm_a = jax.random.bernoulli(next(keys)).astype(jnp.int32)     # 0 left, 1 right fetches the knife
        arm_b = 1 - arm_a
        placer_is_a = jax.random.bernoulli(next(keys), 1.0 / 3.0)
        parallel = jax.random.bernoulli(next(keys)) & ~placer_is_a      # B places the roll meanwhile
        order = jax.random.permutation(next(keys), task.N_MARKS)

        # ---- timing: roll (R), knife out of the cup (K), hand-over (H), cuts (C)
        jitter = lambda n: u(0.85, 1.15, (n,))
        d_r = jnp.array([55.0, 22, 12, 22, 45, 20, 10, 20]) * jitter(8)
        d_k = jnp.array([55.0, 22, 12, 35]) * jitter(4)
        d_h = jnp.array([45.0, 22, 12, 8, 10, 20]) * jitter(6)
        d_c = jnp.array([30.0, 22, 4, 16]) * u(0.85, 1.15, (task.N_MARKS, 4))
        d_end = 25.0

        def phase_starts():
            r_end = jnp.sum(d_r)
            k0 = jnp.where(parallel, 0.0, r_end)       # A sets off at once, or once the roll is down
            return k0, jnp.maximum(r_end, k0 + jnp.sum(d_k))

        _, h0 = phase_starts()
        scale = jnp.minimum(1.0, (env.horizon - 20.0) / (h0 + jnp.sum(d_h) + jnp.sum(d_c) + d_end))
        d_r, d_k, d_h, d_c = d_r * scale, d_k * scale, d_h * scale, d_c * scale
        k0, h0 = phase_starts()
        t_r = jnp.cumsum(d_r)
        t_k = k0 + jnp.cumsum(d_k)
        t_h = h0 + jnp.cumsum(d_h)
        c0 = t_h[-1]

        # ---- geometry
        place = board + jnp.stack([u(-0.015, 0.015), u(-0.008, 0.008), task.BOARD_TOP + task.ROLL_R])
        yaw_cut = yaw_of(arm_b, place)                 # B's blade faces along this: the roll lies along it
        along = u(-0.012, 0.012)                       # roll grasp point along its axis
        roll_z = u(0.008, 0.013)                       # ... and above its axis
        approach_r, carry, drop = u(0.05, 0.08), u(0.07, 0.1), u(0.002, 0.006)
        grip_a = u(0.018, 0.026)                       # A's top-down grasp, up the handle from its centre
        approach_k, lift = u(0.05, 0.07), u(0.065, 0.075)
        hand = jnp.stack([u(-0.03, 0.03), u(0.47, 0.53), u(0.17, 0.19)])   # knife centre at the hand-over
        yaw_hand = yaw_of(arm_b, hand)
        point_b = jnp.stack([jnp.cos(yaw_hand), jnp.sin(yaw_hand), 0.0])
        grip_b = jnp.stack([0.0, 0.0, u(-0.036, -0.028)])                  # B's side grasp on the handle
        pre_b, in_b = u(0.07, 0.1), u(-0.004, 0.004)
        above = u(0.028, 0.04)
        depth = -task.ROLL_R + u(0.004, 0.006)
        cut_axis = jnp.stack([jnp.cos(yaw_cut), jnp.sin(yaw_cut), 0.0])
        cut_jit = u(-0.0015, 0.0015, (task.N_MARKS,))
        up = jnp.array([0.0, 0.0, 1.0])

        tracks = []
        for i in range(2):
            is_a = arm_a == i
            is_p = jnp.where(placer_is_a, is_a, ~is_a)
            start, p0, r0 = starts[i]
            tr = _Track(_wp(0.0, start, p0, r0, CLOSED, world))
            # Roll onto the board (fingers down; the wrist roll turns it from its yaw to yaw_cut).
            r_pick = _wrap_half(yaw_of(i, roll) - roll_yaw)
            r_place = _wrap_half(yaw_of(i, place) - yaw_cut)
            turn = (yaw_of(i, place) - r_place) - (yaw_of(i, roll) - r_pick)   # the roll turns with the gripper
            grasp = roll + along * axis + roll_z * up
            held = place + along * jnp.stack([jnp.cos(roll_yaw + turn), jnp.sin(roll_yaw + turn), 0.0]) + roll_z * up
            home = place + 0.07 * up - 0.06 * jnp.stack([jnp.cos(yaw_of(i, place)), jnp.sin(yaw_of(i, place)), 0.0])
            for t, pos, r, g in [(t_r[0], grasp + approach_r * up, r_pick, OPEN), (t_r[1], grasp, r_pick, OPEN),
                                 (t_r[2], grasp, r_pick, CLOSED), (t_r[3], grasp + carry * up, r_pick, CLOSED),
                                 (t_r[4], held + carry * up, r_place, CLOSED),
                                 (t_r[5], held + drop * up, r_place, CLOSED),
                                 (t_r[6], held + drop * up, r_place, OPEN), (t_r[7], home, r_place, OPEN)]:
                tr.add(is_p, _wp(t, pos, down, r, g, world))
            # Knife out of the cup (A, fingers down and across the handle's flat sides). The open fingers
            # slide onto the handle horizontally, along the blade's normal from the arm's side: coming
            # down over the handle would need the wrist higher than the far arm reaches.
            kg = knife + grip_a * up
            r_knife = _wrap_half(yaw_of(i, kg) - knife_yaw)
            side = jnp.where(krot[:, 0] @ (bases[i] - knife) > 0, 1.0, -1.0)
            pre_k = kg + side * approach_k * krot[:, 0] + 0.006 * up
            tr.add(is_a, dict(tr.last, t=jnp.maximum(tr.last["t"], k0)))
            for t, pos, g in [(t_k[0], pre_k, OPEN), (t_k[1], kg, OPEN), (t_k[2], kg, CLOSED),
                              (t_k[3], kg + lift * up, CLOSED)]:
                tr.add(is_a, _wp(t, pos, down, r_knife, g, world))
            # Hand-over: A brings the knife, turned square to B, to `hand`; B closes on the live handle;
            # A lets go and moves up. Then B cuts (anchored to the live marks) and A goes back home.
            ee_hand = hand + grip_a * up
            r_hand = _wrap_half(yaw_of(i, ee_hand) - yaw_hand)
            hold_a = _wp(t_h[0], ee_hand, down, r_hand, CLOSED, world)
            role_a = [dict(tr.last, t=h0), hold_a, dict(hold_a, t=t_h[3]), dict(hold_a, t=t_h[4], grip=OPEN),
                      _wp(t_h[5], ee_hand + 0.06 * up, down, r_hand, OPEN, world),
                      _wp(t_h[5] + 45.0 * scale, start, p0, r0, CLOSED, world)]
            pre = grip_b - pre_b * point_b
            into = grip_b + in_b * point_b
            role_b = [dict(tr.last, t=h0), _wp(t_h[0], pre, level, 0.0, OPEN, knife_anchor),
                      _wp(t_h[1], into, level, 0.0, OPEN, knife_anchor),
                      _wp(t_h[2], into, level, 0.0, CLOSED, knife_anchor),
                      _wp(t_h[5], into, level, 0.0, CLOSED, knife_anchor)]
            t_cut = c0
            for j in range(task.N_MARKS):
                mark = hot[2 + order[j]]
                off = cut_jit[j] * cut_axis
                for step, z in enumerate((above, depth, depth, above)):
                    t_cut = t_cut + d_c[j, step]
                    role_b.append(_wp(t_cut, off + z * up, level, 0.0, CLOSED, mark))
            role_b.append(_wp(t_cut + d_end * scale, off + 0.07 * up, level, 0.0, CLOSED, mark))
            role_a += [dict(role_a[-1])] * (len(role_b) - len(role_a))
            for wa, wb in zip(role_a, role_b):
                tr.add(True, {k: jnp.where(is_a, jnp.asarray(wa[k], jnp.float32), jnp.asarray(wb[k], jnp.float32))
                              for k in wa})
            tracks.append(tr.wps)
        # B's knife anchor is held once it has closed. The marks' anchors (a mark plus B's grip offset,
        # gripper minus blade edge) stay live: the knife creeps down in B's grip (soft friction), and the
        # cuts stop short of the board, which could otherwise push the blade up in the grip and drag the
        # target down after it.
        freeze = jnp.concatenate([jnp.full(1, env.horizon + 10.0), t_h[2][None],
                                  jnp.full(task.N_MARKS, env.horizon + 10.0)])
        return tracks[0], tracks[1], jnp.stack([freeze, freeze])

    def anchor(state):
        data = state.data
        knife, _ = env.knife_pose(data)
        marks = env.mark_pos(data)
        edge = env.blade_edge(data)
        out = []
        for ee, _ in experts._current_ee(env, state):
            out.append(jnp.concatenate([jnp.zeros((1, 3)), knife[None], marks + (ee - edge)], axis=0))
        return jnp.stack(out)

    return _make_anchored(env, build, anchor)
