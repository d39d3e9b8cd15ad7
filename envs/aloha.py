"""The bimanual ViperX-300 (ALOHA) robot: MJCF loading, action/proprio mapping, kinematics and IK.

Layout (ACT's): qpos[:8] left arm (6 joints, left finger, right finger), qpos[8:16] right arm, then
the task objects' free joints. Actions and proprio are 14-D: per arm 6 joint angles and the
gripper opening normalised to [0, 1] (0 closed, 1 open) with ACT's puppet-gripper constants.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

ARMS = ("left", "right")
JOINT_NAMES = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
ARM_BODIES = ("shoulder_link", "upper_arm_link", "upper_forearm_link", "lower_forearm_link",
              "wrist_link", "gripper_link")
# ACT constants.py: START_ARM_POSE, PUPPET_GRIPPER_POSITION_{OPEN,CLOSE} (finger slide, metres).
START_ARM_POSE = np.array([0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239] * 2, np.float32)
GRIPPER_OPEN = 0.05800
GRIPPER_CLOSE = 0.01844
ACTION_DIM = 14
ROBOT = "aloha"


GRIPPER_BODIES = ("wrist_link", "gripper_link", "left_finger_link", "right_finger_link")
PAD = dict(condim=4, friction=[1, 1, 0.01, 0.0001, 0.0001], solref=[0.01, 1])   # the task files' pad pairs
SLIDE = dict(friction=[1, 1, 0.005, 0.0001, 0.0001])                             # their object-table pairs


def gripper_geoms(spec: mujoco.MjSpec, arm: str) -> list[str]:
    """The names of `arm`'s wrist, gripper and finger geoms, naming the unnamed ones `<body>/geom<i>`."""
    names = []
    for body in GRIPPER_BODIES:
        for i, geom in enumerate(spec.body(f"{arm}/{body}").geoms):
            if not geom.name:
                geom.name = f"{arm}/{body}/geom{i}"
            names.append(geom.name)
    return names


def act_like_contacts(spec: mujoco.MjSpec, objects) -> int:
    """Adds the contacts that ACT's scenes have and the listed-pairs model leaves out, near the hands: both
    grippers (wrist, gripper and finger geoms) against the table, against each other and against every
    object geom in `objects`, and every object geom against the table. Pairs the task file already lists keep
    their settings; a new pair with a finger pad gets the pads' settings, the rest the table pairs'. The arm
    links above the wrist still pass through everything (ACT: they collide too). Returns the pairs added."""
    have = {frozenset((p.geomname1, p.geomname2)) for p in spec.pairs}
    listed = len(have)

    def add(a, b):
        if a == b or frozenset((a, b)) in have:
            return
        have.add(frozenset((a, b)))
        spec.add_pair(geomname1=a, geomname2=b, **(PAD if a.endswith("_pad") or b.endswith("_pad") else SLIDE))

    hands = {arm: gripper_geoms(spec, arm) for arm in ARMS}
    for g in hands["left"] + hands["right"]:
        add(g, "table")
    for a in hands["left"]:
        for b in hands["right"]:
            add(a, b)
    for obj in objects:
        add(obj, "table")
        for g in hands["left"] + hands["right"]:
            add(obj, g)
    return len(have) - listed


def gripper_normalize(finger_pos):
    """Finger slide position (m) -> opening in [0, 1] (ACT's PUPPET_GRIPPER_POSITION_NORMALIZE_FN)."""
    return (finger_pos - GRIPPER_CLOSE) / (GRIPPER_OPEN - GRIPPER_CLOSE)


def gripper_unnormalize(opening):
    """Opening in [0, 1] -> finger slide target (m)."""
    return opening * (GRIPPER_OPEN - GRIPPER_CLOSE) + GRIPPER_CLOSE


def action_to_ctrl(action_14):
    """14-D action -> the 16 actuator targets (each gripper drives its two fingers as [g, -g])."""
    out = []
    for a in (action_14[:7], action_14[7:]):
        g = gripper_unnormalize(a[6])
        out.append(jnp.concatenate([a[:6], jnp.stack([g, -g])]))
    return jnp.concatenate(out)


def qpos_to_proprio(qpos):
    """Robot part of qpos -> 14-D proprio (joint angles and normalised gripper opening per arm)."""
    left, right = qpos[:8], qpos[8:16]
    return jnp.concatenate([left[:6], gripper_normalize(left[6:7]), right[:6], gripper_normalize(right[6:7])])


def ctrl_to_action(ctrl_16):
    """Inverse of `action_to_ctrl` (reads the left finger's target)."""
    return jnp.concatenate([ctrl_16[:6], gripper_normalize(ctrl_16[6:7]),
                            ctrl_16[8:14], gripper_normalize(ctrl_16[14:15])])


# ----------------------------------------------------------------------------------------------
# Kinematics of one arm, read from the MjModel so it always matches the MJCF.

def _quat_to_mat(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _axis_angle_mat(axis, angle):
    axis = axis / jnp.linalg.norm(axis)
    k = jnp.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1 - jnp.cos(angle)) * (k @ k)


@dataclasses.dataclass(frozen=True)
class ArmKinematics:
    """Serial chain of one 6-DoF arm: body offsets, joint axes, limits and the end-effector site."""

    base_pos: tuple
    base_quat: tuple
    body_pos: tuple    # 6 x (3,) offsets of the joint bodies in their parents
    body_quat: tuple   # 6 x (4,)
    axes: tuple        # 6 x (3,) joint axes in the joint bodies
    lower: tuple
    upper: tuple
    ee_pos: tuple      # end-effector site in the gripper body

    @classmethod
    def from_model(cls, m: mujoco.MjModel, arm: str) -> "ArmKinematics":
        base = m.body(f"{arm}/base_link")
        if base.parentid[0] != 0:
            raise ValueError(f"{arm}/base_link must be a child of the world body")
        bodies = [m.body(f"{arm}/{b}") for b in ARM_BODIES]
        joints = [m.joint(f"{arm}/{j}") for j in JOINT_NAMES]
        site = m.site(f"{arm}/ee")
        as_t = lambda a: tuple(float(v) for v in a)
        return cls(
            base_pos=as_t(base.pos), base_quat=as_t(base.quat),
            body_pos=tuple(as_t(b.pos) for b in bodies), body_quat=tuple(as_t(b.quat) for b in bodies),
            axes=tuple(as_t(j.axis) for j in joints),
            lower=as_t([j.range[0] for j in joints]), upper=as_t([j.range[1] for j in joints]),
            ee_pos=as_t(site.pos),
        )

    def fk(self, q_6):
        """Joint angles -> (end-effector position f32[3], gripper rotation f32[3,3]) in the world."""
        rot = _quat_to_mat(jnp.array(self.base_quat))
        pos = jnp.array(self.base_pos)
        for i in range(6):
            pos = pos + rot @ jnp.array(self.body_pos[i])
            rot = rot @ _quat_to_mat(jnp.array(self.body_quat[i])) @ _axis_angle_mat(jnp.array(self.axes[i]), q_6[i])
        return pos + rot @ jnp.array(self.ee_pos), rot

    def ik(self, q_init_6, target_pos, target_rot, *, iters=10, damping=0.01, rot_weight=0.3,
           roll_weight=0.005):
        """Damped least squares on position + orientation error, warm-started at `q_init_6`.

        Orientation error is weighted by `rot_weight` (metres per radian). The wrist is
        roll-pitch-roll: where wrist_angle passes 0 the two rolls become one, and DLS would drift
        along their difference; a weak pull of forearm_roll towards 0 (`roll_weight`) fixes that
        free direction. Joint limits are enforced by clipping each step.
        """
        lo, hi = jnp.array(self.lower), jnp.array(self.upper)

        def residual(q):
            pos, rot = self.fk(q)
            # 0.5 * sum_i R_i x R*_i is the small-angle rotation taking R to R*.
            rot_err = 0.5 * jnp.sum(jnp.cross(rot.T, target_rot.T), axis=0)
            return jnp.concatenate([target_pos - pos, rot_weight * rot_err, -roll_weight * q[3:4]])

        def body(q, _):
            r = residual(q)
            jac = -jax.jacfwd(residual)(q)          # d(model output)/dq
            dq = jnp.linalg.solve(jac.T @ jac + damping ** 2 * jnp.eye(6), jac.T @ r)
            return jnp.clip(_fold_wrist(q + dq), lo, hi), None

        q, _ = jax.lax.scan(body, q_init_6, None, length=iters)
        return q


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _fold_wrist(q):
    """The forearm_roll / wrist_angle / wrist_rotate wrist is roll-pitch-roll, so (a, b, c) and
    (a - pi, -b, c + pi) are the same pose. Should forearm_roll ever come near its +-pi limit
    (where orientation control is stuck against the limits), the equivalent branch is taken."""
    a, b, c = q[3], q[4], q[5]
    flip = jnp.abs(a) > 0.9 * jnp.pi
    a2 = jnp.where(flip, _wrap(a - jnp.sign(a) * jnp.pi), a)
    b2 = jnp.where(flip, -b, b)
    c2 = jnp.where(flip, _wrap(c + jnp.sign(a) * jnp.pi), c)
    return q.at[3].set(a2).at[4].set(b2).at[5].set(c2)


def mat_from_euler_zyx(yaw, pitch, roll=0.0):
    """Rotation Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    ez, ey, ex = jnp.array([0.0, 0, 1]), jnp.array([0.0, 1, 0]), jnp.array([1.0, 0, 0])
    return _axis_angle_mat(ez, yaw) @ _axis_angle_mat(ey, pitch) @ _axis_angle_mat(ex, roll)


def mat_to_quat(r):
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0 branch chosen for stability."""
    tr = jnp.trace(r)
    cands = jnp.stack([
        jnp.array([1 + tr, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
        jnp.array([r[2, 1] - r[1, 2], 1 + r[0, 0] - r[1, 1] - r[2, 2], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]),
        jnp.array([r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 - r[0, 0] + r[1, 1] - r[2, 2], r[1, 2] + r[2, 1]]),
        jnp.array([r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 - r[0, 0] - r[1, 1] + r[2, 2]]),
    ])
    diag = jnp.array([tr, r[0, 0], r[1, 1], r[2, 2]])
    q = cands[jnp.argmax(diag)]
    q = q / jnp.linalg.norm(q)
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def quat_to_mat(q):
    return _quat_to_mat(q)


# ----------------------------------------------------------------------------------------------
# Robot-level part of every ALOHA task.

from envs import core  # noqa: E402  (core does not import this module)


class AlohaEnv(core.Env):
    """ALOHA tasks: 14-D absolute joint-target actions, 14-D proprio, 50 Hz control."""

    robot = ROBOT
    action_dim = ACTION_DIM
    proprio_dim = ACTION_DIM
    control_dt = 0.02      # ACT constants.DT
    horizon = 400          # ACT episode_len for both sim tasks
    xml: str = ""
    # "listed": only the task MJCF's <pair>s collide (ACT's task logic on a lighter contact model);
    # "act": also every gripper body against the table, the other gripper and every object (act_like_contacts)
    contacts: str = "listed"
    objects: tuple = ()    # the task's object geoms, for contacts="act"

    def __init__(self, **kw):
        if self.contacts not in ("listed", "act"):
            raise ValueError(f"{self.name}: contacts={self.contacts!r}; expected 'listed' or 'act'")
        edit = (lambda spec: act_like_contacts(spec, self.objects)) if self.contacts == "act" else None
        super().__init__(core.load_model(self.xml, edit), **kw)
        m = self.mj_model
        self.kinematics = {arm: ArmKinematics.from_model(m, arm) for arm in ARMS}
        self.ee_site = {arm: m.site(f"{arm}/ee").id for arm in ARMS}
        self.ctrl_lo = jnp.asarray(m.actuator_ctrlrange[:, 0], jnp.float32)
        self.ctrl_hi = jnp.asarray(m.actuator_ctrlrange[:, 1], jnp.float32)

    def ee_pos(self, data, arm: str):
        return data.site_xpos[self.ee_site[arm]]

    def robot_reset(self, data, object_qpos):
        """Arms at ACT's START_ARM_POSE holding still, objects at `object_qpos`."""
        qpos = jnp.concatenate([jnp.asarray(START_ARM_POSE), object_qpos])
        ctrl = jnp.asarray(START_ARM_POSE)
        return data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel), ctrl=ctrl)

    def _ctrl(self, action):
        return jnp.clip(action_to_ctrl(action), self.ctrl_lo, self.ctrl_hi)

    def _proprio(self, data):
        return qpos_to_proprio(data.qpos)
