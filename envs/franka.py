"""The single-arm Franka (Panda-like) robot: MJCF loading, kinematics, and the Cartesian velocity
controller that turns the task's twist action into joint targets inside `step`.

Layout: qpos[:7] arm joints, qpos[7:9] finger slides (0 closed .. 0.04 open, each), then the task's
objects. Action (7-D, DROID's space): end-effector linear velocity (m/s, world frame, each component
clipped to +-MAX_LIN_VEL), angular velocity (rad/s, world frame, clipped to +-MAX_ANG_VEL) and a
gripper command in [0, 1] (DROID's convention: 0 open, 1 closed). Proprio (17-D): 7 joint angles,
end-effector position (3), orientation as the first two columns of its rotation matrix (6, the
continuous "6-D" representation), gripper closure in [0, 1] (same convention as the command).
Control at 20 Hz: 10 physics steps of 5 ms.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import core

ROBOT = "franka"
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 8))
LINK_BODIES = tuple(f"link{i}" for i in range(1, 8))
# Panda "ready" pose (menagerie's home keyframe): the hand points straight down, fingers along world x.
HOME_Q = np.array([0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853], np.float32)
FINGER_OPEN = 0.04                     # finger slide (m) when fully open
MAX_LIN_VEL = 0.5                      # m/s per component
MAX_ANG_VEL = 1.5                      # rad/s per component
# Panda joint speed limits (rad/s), from Franka's datasheet.
MAX_JOINT_VEL = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61], np.float32)
# End-effector workspace box (m): a twist that would leave it is cut at the boundary (like DROID's
# safety box); z_min keeps the finger tips at the table surface.
WORKSPACE_LO = np.array([0.2, -0.5, 0.012], np.float32)
WORKSPACE_HI = np.array([0.8, 0.5, 0.65], np.float32)
DLS_DAMPING = 0.05                     # damped least squares lambda (m or rad)
NULLSPACE_GAIN = 0.5                   # 1/s, pull of the redundant DoF towards HOME_Q
TARGET_LEAD = 0.05                     # rad: joint targets never run further than this ahead of q
ACTION_DIM = 7
PROPRIO_DIM = 17
CONTROL_DT = 0.05
# The hand pointing down with the fingers closing along world x: rotation of the home pose.
DOWN_ROT = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], np.float32)


def _quat_to_mat(q):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quat_to_mat(q):
    """Unit quaternion (w, x, y, z) -> rotation matrix."""
    return _quat_to_mat(q)


def rot_z(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_error(rot, target_rot):
    """Small-angle rotation vector (world frame) taking `rot` to `target_rot`."""
    return 0.5 * jnp.sum(jnp.cross(rot.T, target_rot.T), axis=0)


def yaw_quat(yaw):
    """Quaternion (w, x, y, z) of a rotation by `yaw` about world z."""
    return jnp.stack([jnp.cos(0.5 * yaw), 0.0 * yaw, 0.0 * yaw, jnp.sin(0.5 * yaw)])


@dataclasses.dataclass(frozen=True)
class ArmKinematics:
    """The 7-joint serial chain read from the MjModel (so it always matches the MJCF)."""

    base_pos: tuple
    base_quat: tuple
    body_pos: tuple    # 7 x (3,) link offsets in their parents
    body_quat: tuple   # 7 x (4,)
    hand_pos: tuple    # hand body in link7
    hand_quat: tuple
    ee_pos: tuple      # TCP site in the hand
    lower: tuple
    upper: tuple

    @classmethod
    def from_model(cls, m: mujoco.MjModel) -> "ArmKinematics":
        bodies = [m.body(b) for b in LINK_BODIES]
        base = m.body(int(bodies[0].parentid[0]))
        if base.parentid[0] != 0:
            raise ValueError("the arm base (link0) must be a child of the world body")
        for j in JOINT_NAMES:
            if not np.allclose(m.joint(j).axis, [0, 0, 1]):
                raise ValueError(f"{j} must turn about its body's z axis (Panda convention)")
        hand, site = m.body("hand"), m.site("ee")
        as_t = lambda a: tuple(float(v) for v in a)
        return cls(
            base_pos=as_t(base.pos), base_quat=as_t(base.quat),
            body_pos=tuple(as_t(b.pos) for b in bodies), body_quat=tuple(as_t(b.quat) for b in bodies),
            hand_pos=as_t(hand.pos), hand_quat=as_t(hand.quat), ee_pos=as_t(site.pos),
            lower=as_t([m.joint(j).range[0] for j in JOINT_NAMES]),
            upper=as_t([m.joint(j).range[1] for j in JOINT_NAMES]),
        )

    def fk_jac(self, q_7):
        """Joint angles -> (TCP position f32[3], hand rotation f32[3,3], geometric Jacobian f32[6,7]).

        Jacobian rows: linear velocity (3) then angular velocity (3) of the TCP, world frame.
        """
        rot = _quat_to_mat(jnp.array(self.base_quat))
        pos = jnp.array(self.base_pos)
        axes, origins = [], []
        for i in range(7):
            pos = pos + rot @ jnp.array(self.body_pos[i])
            rot = rot @ _quat_to_mat(jnp.array(self.body_quat[i]))
            axes.append(rot[:, 2])
            origins.append(pos)
            c, s = jnp.cos(q_7[i]), jnp.sin(q_7[i])
            rot = rot @ jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pos = pos + rot @ jnp.array(self.hand_pos)
        rot = rot @ _quat_to_mat(jnp.array(self.hand_quat))
        ee = pos + rot @ jnp.array(self.ee_pos)
        axes, origins = jnp.stack(axes), jnp.stack(origins)
        jac = jnp.concatenate([jnp.cross(axes, ee - origins).T, axes.T], axis=0)
        return ee, rot, jac

    def fk(self, q_7):
        """Joint angles -> (TCP position, hand rotation)."""
        ee, rot, _ = self.fk_jac(q_7)
        return ee, rot


def gripper_closure(finger_qpos_2):
    """Finger slides (m) -> closure in [0, 1] (0 open, 1 closed)."""
    return jnp.clip(1.0 - jnp.mean(finger_qpos_2) / FINGER_OPEN, 0.0, 1.0)


def clip_action(action_7):
    """The action as executed: twist clipped per component, gripper command clipped to [0, 1]."""
    action_7 = jnp.nan_to_num(jnp.asarray(action_7, jnp.float32))
    lin = jnp.clip(action_7[:3], -MAX_LIN_VEL, MAX_LIN_VEL)
    ang = jnp.clip(action_7[3:6], -MAX_ANG_VEL, MAX_ANG_VEL)
    return jnp.concatenate([lin, ang, jnp.clip(action_7[6:7], 0.0, 1.0)])


def twist_to_ctrl(kin: ArmKinematics, qpos_arm_7, ctrl_prev_9, action_7, dt=CONTROL_DT):
    """Cartesian velocity action -> the 9 actuator targets (7 joints, 2 fingers).

    Damped least squares on the arm Jacobian: dq = J^T (J J^T + lambda^2 I)^-1 twist, plus a
    null-space pull towards HOME_Q for the 7th DoF, scaled down as a whole to the joint speed
    limits. Joint targets integrate dq from the previous targets (so a zero twist holds still and
    the servo's tracking lag does not accumulate as drift) and never lead q by more than
    TARGET_LEAD, which bounds the force of a commanded motion that is blocked by contact.
    """
    action_7 = clip_action(action_7)
    q = qpos_arm_7
    ee, _, jac = kin.fk_jac(q)
    lin = action_7[:3]
    # Cut the linear velocity at the workspace box boundary.
    nxt = jnp.clip(ee + lin * dt, jnp.asarray(WORKSPACE_LO), jnp.asarray(WORKSPACE_HI))
    lin = jnp.clip((nxt - ee) / dt, -MAX_LIN_VEL, MAX_LIN_VEL)
    twist = jnp.concatenate([lin, action_7[3:6]])
    jjt = jac @ jac.T + DLS_DAMPING ** 2 * jnp.eye(6)
    pinv = jac.T @ jnp.linalg.solve(jjt, jnp.eye(6))            # 7 x 6
    dq = pinv @ twist
    null = jnp.eye(7) - pinv @ jac
    dq = dq + null @ (NULLSPACE_GAIN * (jnp.asarray(HOME_Q) - q))
    scale = jnp.minimum(1.0, jnp.min(jnp.asarray(MAX_JOINT_VEL) / (jnp.abs(dq) + 1e-9)))
    dq = dq * scale
    lo, hi = jnp.array(kin.lower) + 0.01, jnp.array(kin.upper) - 0.01
    target = jnp.clip(ctrl_prev_9[:7] + dq * dt, q - TARGET_LEAD, q + TARGET_LEAD)
    target = jnp.clip(target, lo, hi)
    finger = FINGER_OPEN * (1.0 - action_7[6])
    return jnp.concatenate([target, jnp.stack([finger, finger])])


def rot6d(rot):
    """First two columns of a rotation matrix, concatenated (the continuous 6-D representation)."""
    return jnp.concatenate([rot[:, 0], rot[:, 1]])


class FrankaEnv(core.Env):
    """Franka tasks: 7-D Cartesian velocity + gripper actions, 17-D proprio, 20 Hz control.

    `step(state, action)` runs the DLS controller on the state's current joint angles and hands the
    resulting joint targets to `core.Env.step`, which keeps its NaN isolation and bookkeeping.
    """

    robot = ROBOT
    action_dim = ACTION_DIM
    proprio_dim = PROPRIO_DIM
    control_dt = CONTROL_DT
    xml: str = ""
    default_cameras = ("cam_ext", "cam_wrist")
    home_noise = 0.05       # rad, uniform joint noise around HOME_Q at reset

    def __init__(self, **kw):
        super().__init__(core.load_model(self.xml), **kw)
        m = self.mj_model
        self.kinematics = ArmKinematics.from_model(m)
        self.ee_site = m.site("ee").id
        self.pad_geoms = [m.geom("left_pad").id, m.geom("right_pad").id]
        self.table_geom = [m.geom("table").id]

    # ------------------------------------------------------------------ helpers for tasks
    def grasping(self, data, geoms) -> jax.Array:
        """Both finger pads touch one of `geoms`."""
        return (self.touching(data, self.pad_geoms[:1], geoms) & self.touching(data, self.pad_geoms[1:], geoms))

    def ee_pose(self, data):
        """(TCP position f32[3], hand rotation f32[3,3]) from the arm's joint angles."""
        return self.kinematics.fk(data.qpos[:7])

    def robot_reset(self, key, data, object_qpos):
        """Arm near HOME_Q (uniform joint noise), gripper open, holding still; objects at `object_qpos`."""
        q = jnp.asarray(HOME_Q) + jax.random.uniform(key, (7,), minval=-self.home_noise, maxval=self.home_noise)
        fingers = jnp.full((2,), FINGER_OPEN)
        qpos = jnp.concatenate([q, fingers, object_qpos])
        return data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel), ctrl=jnp.concatenate([q, fingers]))

    # ------------------------------------------------------------------ Env hooks
    def joint_targets(self, data, action):
        """The actuator targets the controller sends for `action` from `data` (used by `step`)."""
        return twist_to_ctrl(self.kinematics, data.qpos[:7], data.ctrl, action, self.control_dt)

    def _extra_metrics(self, data) -> dict:
        """Task metrics beyond progress/stage (str -> f32[]); the same keys at reset and step."""
        return {}

    def reset(self, key) -> core.EnvState:
        state = super().reset(key)
        extra = {k: jnp.zeros_like(v) for k, v in self._extra_metrics(state.data).items()}
        return state.replace(metrics=dict(state.metrics, **extra))

    def step(self, state: core.EnvState, action, render: bool = True) -> core.EnvState:
        ctrl = self.joint_targets(state.data, action)  # clip_action maps a NaN to 0: pass it on to the base step,
        ctrl = jnp.where(jnp.all(jnp.isfinite(jnp.asarray(action))), ctrl, jnp.nan)  # which ends the episode
        new = super().step(state, ctrl, render)
        ok = ~new.info["diverged"]
        extra = {k: jnp.where(ok, v, 0.0).astype(jnp.float32) for k, v in self._extra_metrics(new.data).items()}
        return new.replace(metrics=dict(new.metrics, **extra))

    def _ctrl(self, ctrl_9):
        # `step` passes the DLS controller's joint targets, so the base step applies them as they are.
        return ctrl_9

    def _proprio(self, data):
        ee, rot = self.ee_pose(data)
        return jnp.concatenate([data.qpos[:7], ee, rot6d(rot), gripper_closure(data.qpos[7:9])[None]])
