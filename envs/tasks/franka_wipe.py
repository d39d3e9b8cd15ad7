"""Franka wiping (Dasari et al. 2024, Sec. 5.4): grasp the sponge and push all the debris into the
dustpan. The paper scores a trial successful only if all debris is wiped, so success is 0 or 1;
the fraction of debris in the dustpan is reported as metrics["debris_in"] and drives `progress`."""

import jax
import jax.numpy as jnp

from envs import franka

N_DEBRIS = 3
DEBRIS_HALF = 0.008
SPONGE_HALF = (0.02, 0.045, 0.02)
DUSTPAN_NOMINAL = (0.66, 0.0)                       # dustpan body pos in the MJCF
DUSTPAN_DX, DUSTPAN_DY = (-0.02, 0.02), (-0.1, 0.1)
DUSTPAN_HALF = (0.05, 0.07)                         # the region debris must end in (x, y)
DEBRIS_X = (0.43, 0.53)                             # debris spawn band in x...
DEBRIS_DY = 0.03                                    # ... and within this of the dustpan's centre line
SPONGE_X, SPONGE_ABS_Y, SPONGE_YAW = (0.40, 0.52), (0.2, 0.26), (-0.4, 0.4)


class FrankaWipe(franka.FrankaEnv):
    """Stages: 1 sponge grasped, 2 sponge grasped on the table, 3 all debris in the dustpan (success)."""

    name = "franka_wipe"
    stages = ("sponge grasped", "sponge on the table", "all debris in")
    xml = "franka_wipe.xml"
    horizon = 240           # 12 s at 20 Hz
    instructions = (
        "wipe the debris into the dustpan with the sponge",
        "use the sponge to push the crumbs into the dustpan",
        "grab the sponge and sweep the table into the dustpan",
        "clean the table by pushing the debris into the dustpan",
    )

    def __init__(self, **kw):
        super().__init__(**kw)
        self.sponge_adr = self.qpos_adr("sponge")
        self.dustpan_adr = self.qpos_adr("dustpan_x")
        self.debris_adr = [self.qpos_adr(f"debris_{i}") for i in range(N_DEBRIS)]
        self.sponge_geom = [self.geom_id("sponge")]

    # ------------------------------------------------------------------ state readers
    def sponge_pose(self, data):
        return data.qpos[self.sponge_adr:self.sponge_adr + 3], data.qpos[self.sponge_adr + 3:self.sponge_adr + 7]

    def debris_pos(self, data):
        """f32[N_DEBRIS, 3] debris centres."""
        return jnp.stack([data.qpos[a:a + 3] for a in self.debris_adr])

    def dustpan_pos(self, data):
        off = data.qpos[self.dustpan_adr:self.dustpan_adr + 2]
        return jnp.concatenate([jnp.asarray(DUSTPAN_NOMINAL) + off, jnp.zeros(1)])

    def debris_in(self, data):
        """bool[N_DEBRIS]: debris resting inside the dustpan region."""
        rel = self.debris_pos(data) - self.dustpan_pos(data)
        return ((jnp.abs(rel[:, 0]) < DUSTPAN_HALF[0]) & (jnp.abs(rel[:, 1]) < DUSTPAN_HALF[1])
                & (rel[:, 2] < 0.03))

    # ------------------------------------------------------------------ Env hooks
    def _reset_data(self, key, data):
        k_robot, k_pan, k_debris, k_sponge, k_side, k_yaw, k_instr = jax.random.split(key, 7)
        pan = jax.random.uniform(k_pan, (2,), minval=jnp.array([DUSTPAN_DX[0], DUSTPAN_DY[0]]),
                                 maxval=jnp.array([DUSTPAN_DX[1], DUSTPAN_DY[1]]))
        lane_y = DUSTPAN_NOMINAL[1] + pan[1]
        # Debris on a jittered grid along the lane (one per x slot) so no two spawn overlapping.
        slot = (DEBRIS_X[1] - DEBRIS_X[0]) / N_DEBRIS
        u = jax.random.uniform(k_debris, (N_DEBRIS, 2))
        dx = DEBRIS_X[0] + slot * (jnp.arange(N_DEBRIS) + 0.15 + 0.7 * u[:, 0])
        dy = lane_y + DEBRIS_DY * (2 * u[:, 1] - 1)
        debris = jnp.stack([dx, dy, jnp.full(N_DEBRIS, DEBRIS_HALF)], axis=1)
        debris = jnp.concatenate([debris, jnp.tile(jnp.array([[1.0, 0, 0, 0]]), (N_DEBRIS, 1))], axis=1)
        # Sponge beside the lane, on either side (a choice that makes the demonstrations multi-modal).
        su = jax.random.uniform(k_sponge, (2,))
        side = jnp.where(jax.random.bernoulli(k_side), 1.0, -1.0)
        sx = SPONGE_X[0] + (SPONGE_X[1] - SPONGE_X[0]) * su[0]
        sy = side * (SPONGE_ABS_Y[0] + (SPONGE_ABS_Y[1] - SPONGE_ABS_Y[0]) * su[1])
        yaw = jax.random.uniform(k_yaw, (), minval=SPONGE_YAW[0], maxval=SPONGE_YAW[1])
        sponge = jnp.concatenate([jnp.stack([sx, sy, SPONGE_HALF[2]]), franka.yaw_quat(yaw)])
        objects = jnp.concatenate([pan, sponge, debris.reshape(-1)])
        instruction = jax.random.randint(k_instr, (), 0, len(self.instructions))
        return self.robot_reset(k_robot, data, objects), instruction

    def _extra_metrics(self, data):
        return {"debris_in": jnp.mean(self.debris_in(data).astype(jnp.float32))}

    def _evaluate(self, data):
        inside = self.debris_in(data)
        sponge, _ = self.sponge_pose(data)
        grasped = self.grasping(data, self.sponge_geom)
        on_table = grasped & (sponge[2] < SPONGE_HALF[2] + 0.005)
        all_in = jnp.all(inside)
        reward = jnp.select([all_in, on_table, grasped], [3.0, 2.0, 1.0], 0.0)
        # Dense progress: grasp the sponge (reach), then bring the debris to the dustpan (distance).
        ee, _ = self.ee_pose(data)
        reach = jnp.exp(-jnp.linalg.norm(ee - sponge) / 0.05)
        dist = jnp.linalg.norm((self.debris_pos(data) - self.dustpan_pos(data))[:, :2], axis=1)
        push = jnp.mean(jnp.where(inside, 1.0, jnp.exp(-dist / 0.1)))
        progress = jnp.where(reward >= 1, (1.0 + 2.0 * push) / 3.0, 0.9 * reach / 3.0)
        progress = jnp.where(all_in, 1.0, jnp.minimum(progress, 0.99))
        return reward, all_in, progress
