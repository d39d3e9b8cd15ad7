"""Pen uncap (the paper's ALOHA "pen uncap", a simulated proxy): the right arm picks the pen and
brings it to the left arm, which pulls the cap off against a friction detent."""

import jax
import jax.numpy as jnp

from envs import aloha

PEN_X, PEN_Y = (0.05, 0.15), (0.45, 0.55)
PEN_Z = 0.013             # centre height resting on the table (barrel and cap are 26 mm tall)
CAP_OFFSET = -0.06        # cap centre in the pen frame when capped
SEPARATED = 0.03          # cap slide (m) at which the cap has cleared the nib


class PenUncap(aloha.AlohaEnv):
    """Reward stages: 1 right gripper touches the barrel, 2 ... and the pen is off the table,
    3 the left gripper touches the cap of the lifted pen, 4 the cap is off (= success)."""

    name = "aloha_pen_uncap"
    stages = ("barrel touched", "pen lifted", "cap held", "uncapped")
    xml = "aloha_pen_uncap.xml"
    horizon = 350
    instructions = (
        "uncap the pen",
        "pick up the pen with the right arm and pull the cap off with the left arm",
        "take the cap off the green pen",
    )

    def __init__(self, **kw):
        super().__init__(**kw)
        self.pen_adr = self.qpos_adr("pen_joint")
        self.cap_adr = self.qpos_adr("cap_slide")
        self.cap_body = self.mj_model.body("cap").id
        self.barrel_geom = [self.geom_id("barrel")]
        self.cap_geom = [self.geom_id("cap")]
        self.table_geom = [self.geom_id("table")]
        self.left_pads = [self.geom_id("left/left_pad"), self.geom_id("left/right_pad")]
        self.right_pads = [self.geom_id("right/left_pad"), self.geom_id("right/right_pad")]

    def pen_pose(self, data):
        return data.qpos[self.pen_adr:self.pen_adr + 3], data.qpos[self.pen_adr + 3:self.pen_adr + 7]

    def cap_slide(self, data):
        return data.qpos[self.cap_adr]

    def cap_pos(self, data):
        """World position of the cap's centre (from the pen pose and the slide, no kinematics)."""
        pos, quat = self.pen_pose(data)
        axis = aloha.quat_to_mat(quat)[:, 0]
        return pos + axis * (CAP_OFFSET - self.cap_slide(data))

    def _reset_data(self, key, data):
        key_xy, key_instr = jax.random.split(key)
        xy = jax.random.uniform(key_xy, (2,), minval=jnp.array([PEN_X[0], PEN_Y[0]]),
                                maxval=jnp.array([PEN_X[1], PEN_Y[1]]))
        objects = jnp.concatenate([xy, jnp.array([PEN_Z, 1.0, 0.0, 0.0, 0.0, 0.0])])
        instruction = jax.random.randint(key_instr, (), 0, len(self.instructions))
        return self.robot_reset(data, objects), instruction

    def _evaluate(self, data):
        right = self.touching(data, self.barrel_geom, self.right_pads)
        left = self.touching(data, self.cap_geom, self.left_pads)
        on_table = self.touching(data, self.barrel_geom + self.cap_geom, self.table_geom)
        slide = self.cap_slide(data)
        off = slide > SEPARATED
        lifted = right & ~on_table
        reward = jnp.select([off, lifted & left, lifted, right], [4.0, 3.0, 2.0, 1.0], 0.0)
        pen, _ = self.pen_pose(data)
        cap = self.cap_pos(data)
        reach_right = jnp.exp(-jnp.linalg.norm(self.ee_pos(data, "right") - pen) / 0.05)
        lift = jnp.clip((pen[2] - PEN_Z) / 0.1, 0.0, 1.0)
        reach_left = jnp.exp(-jnp.linalg.norm(self.ee_pos(data, "left") - cap) / 0.05)
        pull = jnp.clip(slide / SEPARATED, 0.0, 1.0)
        shaped = jnp.select([reward == 0, reward == 1, reward == 2, reward == 3],
                            [reach_right, lift, reach_left, pull], 0.0)
        progress = jnp.where(off, 1.0, jnp.minimum(1.0, (reward + 0.9 * shaped) / 4.0))
        return reward, off, progress
