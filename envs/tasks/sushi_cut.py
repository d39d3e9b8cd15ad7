"""Sushi cut (the paper's long-horizon ALOHA task, Sec. "Task Setups"), a geometric proxy.

The robot places a maki roll on a cutting board, takes a knife out of a cup with one hand, re-grasps it
with the other hand and cuts the roll at three marks into four pieces. Nothing deforms or splits here:
the roll is a rigid capsule with three marked rings, the blade has no contact with it and passes through
it, and a cut is scored from the geometry. Mark k counts as cut once, while the roll rests on the board,
the blade (upright, its plane across the roll's axis, spanning the roll's width) has come down from above
the roll to below its axis (by half a radius) within `CUT_TOL` of the mark along the axis. Each cut is
latched in `data.userdata` (with a per-mark "came from above" flag, so that sliding the blade along the
axis inside the roll cuts nothing), so a cut stays earned whatever happens afterwards. The rule does
not ask who holds the knife: the hand-over earns reward, not success.

Credit, as the paper's partial credit for the fraction of cuts: success = (marks cut) / 3, latched.
Reward: 0-6, one point each for the roll resting on the board (now), the knife out of the cup in one
hand (latched), the knife re-grasped by the other hand alone (latched), and each cut (latched).
`progress` adds a shaped term towards each missing point. Horizon: 800 control steps (16 s at 50 Hz;
the paper's episodes run about 2 min on the real robot).
"""

import jax
import jax.numpy as jnp

from envs import aloha

ROLL_R = 0.018                              # capsule radius (its cylinder is 13 cm long, 16.6 cm with the caps)
MARKS = (-0.04, 0.0, 0.04)                  # along the roll's axis, from its centre: four equal pieces
BOARD_HALF, BOARD_TOP = (0.11, 0.05), 0.012
CUP_RIM = 0.062
HANDLE_HALF = (0.011, 0.011, 0.05)
BLADE_HALF = (0.0015, 0.035, 0.025)
BLADE_BOTTOM = -(HANDLE_HALF[2] + 2 * BLADE_HALF[2])  # blade edge in the knife frame (origin: handle centre)
KNIFE_Z = CUP_RIM + HANDLE_HALF[2]          # knife centre height hanging in the cup
# Reset ranges (board and cup centres, roll centre on the table, yaws in rad).
BOARD_X, BOARD_Y = (-0.03, 0.03), (0.48, 0.52)
ROLL_X, ROLL_Y, ROLL_YAW = (-0.05, 0.05), (0.33, 0.37), (-0.35, 0.35)
CUP_X, CUP_Y, CUP_YAW = (-0.05, 0.05), (0.63, 0.67), (-0.5, 0.5)
# Cut rule.
CUT_TOL = 0.006                             # blade within this of the mark along the roll's axis
LATERAL_TOL = BLADE_HALF[1] - ROLL_R - 0.002  # blade centre off the axis by less: it spans the roll
CUT_DEPTH = 0.5 * ROLL_R                    # blade edge this far below the roll's axis
ABOVE = ROLL_R + 0.002                      # blade edge this far above the axis: above the roll
ALIGN_COS = 0.9                             # blade upright and across the axis within ~25 deg
ON_BOARD_TOL = 0.006
OUT_OF_CUP = CUP_RIM + 0.005                # blade edge above the rim: the knife is out of the cup
# userdata layout.
U_CUT, U_ARMED, U_FIRST, U_REGRASP = 0, 3, 6, 7
N_MARKS = len(MARKS)
N_CREDITS = 3 + N_MARKS
TEMPLATES = (
    "cut the {food} into four pieces",
    "put the {food} on the cutting board and cut it at the three marks",
    "place the {food} on the board, take the knife from the cup, pass it to the other hand and slice the {food}",
    "slice the {food} on the cutting board with the knife",
)
FOODS = ("sushi roll", "maki roll", "sushi")


def yaw_quat(yaw):
    """Unit quaternion (w, x, y, z) of a turn by `yaw` about z."""
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


class SushiCut(aloha.AlohaEnv):
    """Reward 0-6 (see the module docstring); success = marks cut / 3."""

    name = "aloha_sushi_cut"
    stages = tuple(f"{k} of {N_CREDITS} credits" for k in range(1, N_CREDITS + 1))  # reward: credits held
    xml = "aloha_sushi_cut.xml"
    horizon = 800
    cpu_max_batch = 10     # expert rollouts on CPU in chunks of 10 worlds (see envs/experts.py)
    instructions = tuple(t.format(food=f) for t in TEMPLATES for f in FOODS)

    def __init__(self, **kw):
        super().__init__(**kw)
        self.roll_adr = self.qpos_adr("roll_joint")
        self.knife_adr = self.qpos_adr("knife_joint")
        self.board_mocap = int(self.mj_model.body("board").mocapid[0])
        self.cup_mocap = int(self.mj_model.body("cup").mocapid[0])
        self.handle_geom = [self.geom_id("knife_handle")]
        self.roll_geom = [self.geom_id("roll")]
        self.pads = {a: [self.geom_id(f"{a}/left_pad"), self.geom_id(f"{a}/right_pad")] for a in aloha.ARMS}

    # ------------------------------------------------------------------ state readers
    def roll_pose(self, data):
        return data.qpos[self.roll_adr:self.roll_adr + 3], data.qpos[self.roll_adr + 3:self.roll_adr + 7]

    def knife_pose(self, data):
        return data.qpos[self.knife_adr:self.knife_adr + 3], data.qpos[self.knife_adr + 3:self.knife_adr + 7]

    def board_pos(self, data):
        return data.mocap_pos[self.board_mocap]

    def cup_pose(self, data):
        return data.mocap_pos[self.cup_mocap], data.mocap_quat[self.cup_mocap]

    def roll_axis(self, data):
        """Unit horizontal direction of the roll's axis (its local x)."""
        _, quat = self.roll_pose(data)
        a = aloha.quat_to_mat(quat)[:, 0] * jnp.array([1.0, 1.0, 0.0])
        return a / jnp.maximum(jnp.linalg.norm(a), 1e-6)

    def mark_pos(self, data):
        """f32[3, 3]: the marks' points on the roll's axis (world)."""
        pos, _ = self.roll_pose(data)
        return pos + jnp.asarray(MARKS)[:, None] * self.roll_axis(data)

    def blade_edge(self, data):
        """Centre of the blade's cutting edge (world)."""
        pos, quat = self.knife_pose(data)
        return pos + aloha.quat_to_mat(quat)[:, 2] * BLADE_BOTTOM

    def cuts(self, data):
        """f32[3]: latched cut flags (1 once the mark has been cut)."""
        return data.userdata[U_CUT:U_CUT + N_MARKS]

    def roll_on_board(self, data):
        """The roll rests on the board (its centre over the board, at its resting height)."""
        pos, _ = self.roll_pose(data)
        rel = pos - self.board_pos(data)
        return ((jnp.abs(rel[0]) < BOARD_HALF[0]) & (jnp.abs(rel[1]) < BOARD_HALF[1])
                & (jnp.abs(pos[2] - BOARD_TOP - ROLL_R) < ON_BOARD_TOL))

    def latches(self, data):
        """userdata after this step: the previous latches updated by the current geometry."""
        u = data.userdata
        roll, _ = self.roll_pose(data)
        axis = self.roll_axis(data)
        across = jnp.array([-axis[1], axis[0], 0.0])
        _, kquat = self.knife_pose(data)
        krot = aloha.quat_to_mat(kquat)
        d = self.blade_edge(data) - roll
        along, lateral, depth = d @ axis, d @ across, d[2]
        aligned = (krot[2, 2] > ALIGN_COS) & (jnp.abs(krot[:, 0] @ axis) > ALIGN_COS)
        window = ((jnp.abs(along - jnp.asarray(MARKS)) < CUT_TOL) & (jnp.abs(lateral) < LATERAL_TOL)
                  & aligned & self.roll_on_board(data))
        armed = window & ((depth > ABOVE) | (u[U_ARMED:U_ARMED + N_MARKS] > 0))
        cut = (u[U_CUT:U_CUT + N_MARKS] > 0) | (armed & (depth < -CUT_DEPTH))
        # Hand-over: the first arm to hold the knife alone out of the cup, then the other arm alone.
        held = jnp.stack([self.touching(data, self.handle_geom, self.pads[a]) for a in aloha.ARMS])
        out = self.blade_edge(data)[2] > OUT_OF_CUP
        first = u[U_FIRST]
        alone = out & (held[0] != held[1])
        first = jnp.where((first == 0) & alone, jnp.where(held[0], 1.0, 2.0), first)
        by_first = jnp.where(first == 1, held[0], held[1])
        by_other = jnp.where(first == 1, held[1], held[0])
        regrasp = (u[U_REGRASP] > 0) | ((first > 0) & out & by_other & ~by_first)
        return jnp.concatenate([cut.astype(u.dtype), armed.astype(u.dtype),
                                jnp.stack([first, regrasp.astype(first.dtype)]).astype(u.dtype)])

    # ------------------------------------------------------------------ Env hooks
    def _reset_data(self, key, data):
        k_board, k_roll, k_roll_yaw, k_cup, k_cup_yaw, k_instr = jax.random.split(key, 6)
        lo_hi = lambda k, a, b: jax.random.uniform(k, (2,), minval=jnp.array([a[0], b[0]]),
                                                   maxval=jnp.array([a[1], b[1]]))
        board = lo_hi(k_board, BOARD_X, BOARD_Y)
        roll = lo_hi(k_roll, ROLL_X, ROLL_Y)
        roll_yaw = jax.random.uniform(k_roll_yaw, (), minval=ROLL_YAW[0], maxval=ROLL_YAW[1])
        cup = lo_hi(k_cup, CUP_X, CUP_Y)
        cup_yaw = jax.random.uniform(k_cup_yaw, (), minval=CUP_YAW[0], maxval=CUP_YAW[1])
        objects = jnp.zeros(self.mj_model.nq - 16)
        objects = objects.at[self.roll_adr - 16:self.roll_adr - 9].set(
            jnp.concatenate([roll, jnp.array([ROLL_R]), yaw_quat(roll_yaw)]))
        objects = objects.at[self.knife_adr - 16:self.knife_adr - 9].set(
            jnp.concatenate([cup, jnp.array([KNIFE_Z]), yaw_quat(cup_yaw)]))
        data = self.robot_reset(data, objects)
        mocap_pos = data.mocap_pos.at[self.board_mocap].set(jnp.concatenate([board, jnp.zeros(1)]))
        mocap_pos = mocap_pos.at[self.cup_mocap].set(jnp.concatenate([cup, jnp.zeros(1)]))
        mocap_quat = data.mocap_quat.at[self.cup_mocap].set(yaw_quat(cup_yaw))
        data = data.replace(mocap_pos=mocap_pos, mocap_quat=mocap_quat, userdata=jnp.zeros_like(data.userdata))
        instruction = jax.random.randint(k_instr, (), 0, len(self.instructions))
        return data, instruction

    def step(self, state, action, render: bool = True):
        """The base step, then this step's latches written to `data.userdata`."""
        new = super().step(state, action, render)
        # `_evaluate` scored the new physics with the previous latches; store the updated ones.
        u = jnp.where(new.info["diverged"], new.data.userdata, self.latches(new.data))
        return new.replace(data=new.data.replace(userdata=u))

    def _evaluate(self, data):
        u = self.latches(data)
        cuts = u[U_CUT:U_CUT + N_MARKS]
        n_cuts = jnp.sum(cuts)
        on_board = self.roll_on_board(data)
        knife_out = u[U_FIRST] > 0
        regrasp = u[U_REGRASP] > 0
        reward = (on_board.astype(jnp.float32) + knife_out.astype(jnp.float32) + regrasp.astype(jnp.float32)
                  + n_cuts)
        # Shaping towards each missing credit.
        roll, _ = self.roll_pose(data)
        board = self.board_pos(data)
        ee = jnp.stack([self.ee_pos(data, a) for a in aloha.ARMS])
        handle, _ = self.knife_pose(data)
        place = jnp.exp(-jnp.linalg.norm(roll[:2] - board[:2]) / 0.1)
        reach = jnp.exp(-jnp.min(jnp.linalg.norm(ee - handle, axis=1)) / 0.05)
        rest = KNIFE_Z + BLADE_BOTTOM
        lift = jnp.clip((self.blade_edge(data)[2] - rest) / (OUT_OF_CUP - rest), 0.0, 1.0)
        first_arm = jnp.clip(u[U_FIRST].astype(jnp.int32) - 1, 0, 1)
        other_reach = jnp.exp(-jnp.linalg.norm(ee[1 - first_arm] - handle) / 0.05)
        edge = self.blade_edge(data)
        next_mark = jnp.argmin(cuts)
        to_mark = jnp.exp(-jnp.linalg.norm(edge - self.mark_pos(data)[next_mark]) / 0.05)
        shaped = (jnp.where(on_board, 1.0, 0.9 * place)
                  + jnp.where(knife_out, 1.0, 0.9 * (0.5 * reach + 0.5 * lift))
                  + jnp.where(regrasp, 1.0, jnp.where(knife_out, 0.9 * other_reach, 0.0))
                  + n_cuts + jnp.where(n_cuts < N_MARKS, 0.9 * to_mark * regrasp, 0.0))
        done_all = n_cuts >= N_MARKS
        progress = jnp.where(done_all, 1.0, jnp.minimum(shaped / N_CREDITS, 0.99))
        return reward.astype(jnp.float32), n_cuts / N_MARKS, progress
