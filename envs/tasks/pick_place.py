"""Language-grounded pick and place (the paper's ALOHA "pick place", a simulated proxy).

Two objects (corn, eggplant) and two receptacles (bowl, plate) are laid out on one half of the
table (left or right, at random) in a jittered 2 x 2 grid; the instruction names one object and
one receptacle, and only that object resting, released, inside that receptacle is a success.
"""

import itertools

import jax
import jax.numpy as jnp

from envs import aloha

OBJECTS = ("corn", "eggplant")
RECEPTACLES = ("bowl", "plate")
OBJECT_HALF_Z = (0.022, 0.02)          # resting centre heights (box half-heights in the MJCF)
TEMPLATES = (
    "pick up the {obj} and place it in the {rec}",
    "put the {obj} in the {rec}",
    "move the {obj} into the {rec}",
)
# Grid cells on one side of the table (|x|, y); every item lands in its own cell with +-JITTER.
# The cells span ACT's transfer-cube range (|x| in [0, 0.2], y in [0.4, 0.6]), reachable by the
# arm on that side.
CELLS = ((0.05, 0.4), (0.05, 0.6), (0.2, 0.4), (0.2, 0.6))
JITTER = 0.015
BOWL_INNER = 0.045     # half-width of the bowl's floor inside its rim (square)
PLATE_INNER = 0.05     # radius of the plate's usable area
REST_TOL = 0.012       # an object counts as resting when its centre is within this of its rest height


def instruction_index(template: int, obj: int, rec: int) -> int:
    """Index into `PickPlace.instructions` of (template, object, receptacle)."""
    return (template * len(OBJECTS) + obj) * len(RECEPTACLES) + rec


def decode_instruction(index):
    """Instruction index -> (object index, receptacle index)."""
    return (index // len(RECEPTACLES)) % len(OBJECTS), index % len(RECEPTACLES)


class PickPlace(aloha.AlohaEnv):
    """Reward stages: 1 a gripper touches the named object, 2 ... and it is off the table, 3 it is
    held above the named receptacle, 4 it rests released inside the named receptacle (= success).
    The other object anywhere, the named one in the other receptacle: no credit."""

    name = "aloha_pick_place"
    stages = ("object touched", "lifted", "above receptacle", "placed")
    xml = "aloha_pick_place.xml"
    horizon = 300
    instructions = tuple(t.format(obj=o, rec=r) for t, o, r in itertools.product(TEMPLATES, OBJECTS, RECEPTACLES))

    def __init__(self, **kw):
        super().__init__(**kw)
        self.object_adr = tuple(self.qpos_adr(f"{o}_joint") for o in OBJECTS)
        self.object_geoms = tuple([self.geom_id(o)] for o in OBJECTS)
        self.pads = [self.geom_id(f"{a}/{p}") for a in aloha.ARMS for p in ("left_pad", "right_pad")]
        self.receptacle_mocap = tuple(int(self.mj_model.body(r).mocapid[0]) for r in RECEPTACLES)

    # -------------------------------------------------------------- accessors
    def object_pos(self, data, index):
        """Centre of object `index` (traced int allowed)."""
        both = jnp.stack([data.qpos[a:a + 3] for a in self.object_adr])
        return both[index]

    def receptacle_pos(self, data, index):
        return data.mocap_pos[jnp.asarray(self.receptacle_mocap)][index]

    def target(self, data):
        """(named object index, named receptacle index) as int32, read from data.userdata."""
        return data.userdata[0].astype(jnp.int32), data.userdata[1].astype(jnp.int32)

    # -------------------------------------------------------------- hooks
    def _reset_data(self, key, data):
        key_side, key_perm, key_jit, key_instr = jax.random.split(key, 4)
        side = jnp.where(jax.random.bernoulli(key_side), 1.0, -1.0)        # +1: right half
        cells = jnp.asarray(CELLS)[jax.random.permutation(key_perm, len(CELLS))]
        xy = cells + jax.random.uniform(key_jit, (4, 2), minval=-JITTER, maxval=JITTER)
        xy = xy.at[:, 0].multiply(side)
        unit = jnp.array([1.0, 0.0, 0.0, 0.0])
        objects = jnp.concatenate([jnp.concatenate([xy[i], jnp.array([OBJECT_HALF_Z[i]]), unit])
                                   for i in range(len(OBJECTS))])
        instruction = jax.random.randint(key_instr, (), 0, len(self.instructions))
        obj, rec = decode_instruction(instruction)
        data = self.robot_reset(data, objects)
        rec_pos = jnp.concatenate([xy[2:], jnp.zeros((2, 1))], axis=1)
        mocap = data.mocap_pos.at[jnp.asarray(self.receptacle_mocap)].set(rec_pos)
        data = data.replace(mocap_pos=mocap, userdata=jnp.stack([obj, rec]).astype(data.userdata.dtype))
        return data, instruction

    def _evaluate(self, data):
        obj, rec = self.target(data)
        pos = self.object_pos(data, obj)
        goal = self.receptacle_pos(data, rec)
        rest_z = jnp.asarray(OBJECT_HALF_Z)[obj]
        dxy = pos[:2] - goal[:2]
        inside = jnp.where(rec == 0, jnp.max(jnp.abs(dxy)) < BOWL_INNER, jnp.linalg.norm(dxy) < PLATE_INNER)
        touched = jnp.stack([self.touching(data, g, self.pads) for g in self.object_geoms])[obj]
        lifted = pos[2] > rest_z + REST_TOL
        resting = jnp.abs(pos[2] - rest_z) < REST_TOL
        success = inside & resting & ~touched
        reward = jnp.select([success, touched & lifted & inside, touched & lifted, touched], [4.0, 3.0, 2.0, 1.0], 0.0)
        reach = jnp.exp(-jnp.minimum(jnp.linalg.norm(self.ee_pos(data, "left") - pos),
                                     jnp.linalg.norm(self.ee_pos(data, "right") - pos)) / 0.05)
        lift = jnp.clip((pos[2] - rest_z) / 0.06, 0.0, 1.0)
        carry = jnp.exp(-jnp.linalg.norm(dxy) / 0.05)
        lower = 1.0 - lift
        shaped = jnp.select([reward == 0, reward == 1, reward == 2, reward == 3], [reach, lift, carry, lower], 0.0)
        progress = jnp.where(success, 1.0, jnp.minimum(1.0, (reward + 0.9 * shaped) / 4.0))
        return reward, success, progress
