"""ACT's `sim_insertion`: the left arm picks up the socket, the right arm the peg, and the peg is
inserted into the socket until it touches the pin."""

import jax
import jax.numpy as jnp

from envs import aloha

# ACT utils.sample_insertion_pose; objects spawn resting on the table.
PEG_X, PEG_Y = (0.1, 0.2), (0.4, 0.6)
SOCKET_X, SOCKET_Y = (-0.2, -0.1), (0.4, 0.6)
PEG_HALF = (0.06, 0.01, 0.01)
SOCKET_Z = 0.022          # centre height when resting on its 2 mm bottom plate
PIN_TIP = 0.04            # pin's +x end, in the socket frame


class Insertion(aloha.AlohaEnv):
    """Reward (ACT): 1 both grippers touch their object, 2 ... and both are off the table,
    3 peg touches the socket with both off the table, 4 peg touches the pin (= success)."""

    name = "aloha_insertion"
    stages = ("both grasped", "both lifted", "peg at socket", "inserted")
    xml = "aloha_insertion.xml"
    instructions = (
        "insert the red peg into the blue socket",
        "pick up the socket with the left arm and the peg with the right arm and put the peg into the socket",
    )

    def __init__(self, **kw):
        super().__init__(**kw)
        self.peg_adr = self.qpos_adr("red_peg_joint")
        self.socket_adr = self.qpos_adr("blue_socket_joint")
        self.peg_geom = [self.geom_id("red_peg")]
        self.socket_geoms = [self.geom_id(f"socket-{i}") for i in range(1, 5)]
        self.pin_geom = [self.geom_id("pin")]
        self.table_geom = [self.geom_id("table")]
        self.left_pads = [self.geom_id("left/left_pad"), self.geom_id("left/right_pad")]
        self.right_pads = [self.geom_id("right/left_pad"), self.geom_id("right/right_pad")]

    def peg_pose(self, data):
        return data.qpos[self.peg_adr:self.peg_adr + 3], data.qpos[self.peg_adr + 3:self.peg_adr + 7]

    def socket_pose(self, data):
        return data.qpos[self.socket_adr:self.socket_adr + 3], data.qpos[self.socket_adr + 3:self.socket_adr + 7]

    def _reset_data(self, key, data):
        key_peg, key_socket, key_instr = jax.random.split(key, 3)
        peg_xy = jax.random.uniform(key_peg, (2,), minval=jnp.array([PEG_X[0], PEG_Y[0]]),
                                    maxval=jnp.array([PEG_X[1], PEG_Y[1]]))
        socket_xy = jax.random.uniform(key_socket, (2,), minval=jnp.array([SOCKET_X[0], SOCKET_Y[0]]),
                                       maxval=jnp.array([SOCKET_X[1], SOCKET_Y[1]]))
        unit = jnp.array([1.0, 0.0, 0.0, 0.0])
        objects = jnp.concatenate([peg_xy, jnp.array([PEG_HALF[2]]), unit, socket_xy, jnp.array([SOCKET_Z]), unit])
        instruction = jax.random.randint(key_instr, (), 0, len(self.instructions))
        return self.robot_reset(data, objects), instruction

    def _evaluate(self, data):
        left = self.touching(data, self.socket_geoms, self.left_pads)
        right = self.touching(data, self.peg_geom, self.right_pads)
        peg_table = self.touching(data, self.peg_geom, self.table_geom)
        socket_table = self.touching(data, self.socket_geoms, self.table_geom)
        peg_socket = self.touching(data, self.peg_geom, self.socket_geoms)
        pin = self.touching(data, self.peg_geom, self.pin_geom)
        lifted = ~peg_table & ~socket_table
        reward = jnp.select([pin, peg_socket & lifted, left & right & lifted, left & right],
                            [4.0, 3.0, 2.0, 1.0], 0.0)
        peg, peg_quat = self.peg_pose(data)
        socket, socket_quat = self.socket_pose(data)
        peg_tip = peg - aloha.quat_to_mat(peg_quat)[:, 0] * PEG_HALF[0]
        pin_tip = socket + aloha.quat_to_mat(socket_quat)[:, 0] * PIN_TIP
        reach = 0.5 * (jnp.exp(-jnp.linalg.norm(self.ee_pos(data, "left") - socket) / 0.05)
                       + jnp.exp(-jnp.linalg.norm(self.ee_pos(data, "right") - peg) / 0.05))
        lift = jnp.clip(jnp.minimum(peg[2] - PEG_HALF[2], socket[2] - SOCKET_Z) / 0.05, 0.0, 1.0)
        align = jnp.exp(-jnp.linalg.norm(peg_tip - pin_tip) / 0.05)
        shaped = jnp.select([reward == 0, reward == 1, reward == 2, reward == 3], [reach, lift, align, align], 0.0)
        progress = jnp.minimum(1.0, (reward + 0.9 * shaped) / 4.0)
        return reward, pin, progress


class InsertionActContacts(Insertion):
    """`aloha_insertion` with contacts closer to ACT's scene (`aloha.act_like_contacts`): both grippers also
    collide with the table, with each other, with the peg and with every socket plate, and every plate with
    the table. Same task logic, spawn, expert and success rule."""

    name = "aloha_insertion_act_contacts"
    contacts = "act"
    objects = ("red_peg", "socket-1", "socket-2", "socket-3", "socket-4")
    expert_task = "aloha_insertion"
