"""ACT's `sim_transfer_cube`: the right arm picks up the cube and hands it to the left arm."""

import jax
import jax.numpy as jnp

from envs import aloha

# ACT utils.sample_box_pose: x in [0, 0.2], y in [0.4, 0.6]; we spawn the cube resting on the table.
CUBE_X = (0.0, 0.2)
CUBE_Y = (0.4, 0.6)
CUBE_HALF = 0.02


class TransferCube(aloha.AlohaEnv):
    """Reward (ACT): 1 right gripper touches the cube, 2 ... and the cube is off the table,
    3 left gripper touches it, 4 left gripper touches it and it is off the table (= success)."""

    name = "aloha_transfer_cube"
    stages = ("right touches", "lifted", "left touches", "transferred")
    xml = "aloha_transfer_cube.xml"
    instructions = (
        "transfer the red cube from the right gripper to the left gripper",
        "pick up the red cube with the right arm and hand it over to the left arm",
    )

    def __init__(self, **kw):
        super().__init__(**kw)
        self.cube_adr = self.qpos_adr("red_box_joint")
        self.cube_geom = [self.geom_id("red_box")]
        self.table_geom = [self.geom_id("table")]
        self.left_pads = [self.geom_id("left/left_pad"), self.geom_id("left/right_pad")]
        self.right_pads = [self.geom_id("right/left_pad"), self.geom_id("right/right_pad")]

    def cube_pos(self, data):
        return data.qpos[self.cube_adr:self.cube_adr + 3]

    def _reset_data(self, key, data):
        key_xy, key_instr = jax.random.split(key)
        lo, hi = jnp.array([CUBE_X[0], CUBE_Y[0]]), jnp.array([CUBE_X[1], CUBE_Y[1]])
        xy = jax.random.uniform(key_xy, (2,), minval=lo, maxval=hi)
        cube = jnp.concatenate([xy, jnp.array([CUBE_HALF, 1.0, 0.0, 0.0, 0.0])])
        instruction = jax.random.randint(key_instr, (), 0, len(self.instructions))
        return self.robot_reset(data, cube), instruction

    def _evaluate(self, data):
        left = self.touching(data, self.cube_geom, self.left_pads)
        right = self.touching(data, self.cube_geom, self.right_pads)
        table = self.touching(data, self.cube_geom, self.table_geom)
        reward = jnp.select([left & ~table, left, right & ~table, right], [4.0, 3.0, 2.0, 1.0], 0.0)
        # Dense progress: stage plus a shaped term towards the next stage, scaled to [0, 1].
        cube = self.cube_pos(data)
        reach_right = jnp.exp(-jnp.linalg.norm(self.ee_pos(data, "right") - cube) / 0.05)
        reach_left = jnp.exp(-jnp.linalg.norm(self.ee_pos(data, "left") - cube) / 0.05)
        lift = jnp.clip((cube[2] - CUBE_HALF) / 0.1, 0.0, 1.0)
        shaped = jnp.select([reward == 0, reward == 1, reward == 2, reward == 3],
                            [reach_right, lift, reach_left, lift], 0.0)
        progress = jnp.minimum(1.0, (reward + 0.9 * shaped) / 4.0)
        return reward, left & ~table, progress


class TransferCubeActContacts(TransferCube):
    """`aloha_transfer_cube` with contacts closer to ACT's scene (`aloha.act_like_contacts`): both grippers also
    collide with the table, with each other and with the cube (not only the pads). Same task logic, spawn,
    expert and success rule."""

    name = "aloha_transfer_cube_act_contacts"
    contacts = "act"
    objects = ("red_box",)
    expert_task = "aloha_transfer_cube"
