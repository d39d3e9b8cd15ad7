"""ALOHA MJX envs: jit/vmap reset and step, reset ranges, agreement with MuJoCo C, NaN isolation."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs.tasks import REGISTRY
from ditjax.errors import ConfigError
from envs import aloha
from envs.tasks import insertion, transfer_cube
from tests.simcheck import OUTCOME, PROPRIO, QPOS, QVEL, assert_aloha_matches_c, assert_nan_isolated

ALOHA_TASKS = ("aloha_transfer_cube", "aloha_insertion")
BATCH = 8
SETTLE_STEPS = 10
# MJX runs in float32 and C MuJoCo in float64 with the same solver settings; over 50 control steps
# (200 physics steps) of a moving arm the trajectories may drift apart by float round-off only
# (measured on CPU: 3e-7).
MJX_VS_C_ATOL = 1e-4


@pytest.fixture(scope="module", params=ALOHA_TASKS)
def task(request):
    """One env per task with its batched reset/step compiled once and shared by every test."""
    env = envs.make(request.param, cameras=())
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    keys = jax.random.split(jax.random.PRNGKey(0), BATCH)
    state0 = reset(keys)
    hold = jnp.broadcast_to(jax.vmap(aloha.qpos_to_proprio)(state0.data.qpos), (BATCH, env.action_dim))
    state = state0
    for _ in range(SETTLE_STEPS):
        state = step(state, hold)
    return {"env": env, "reset": reset, "step": step, "state0": state0, "settled": state, "hold": hold}


def test_registry_and_errors():
    assert set(ALOHA_TASKS) <= set(envs.TASKS)
    with pytest.raises(ConfigError, match="unknown task"):   # an InputError and a ValueError
        envs.make("aloha_nope", cameras=())
    with pytest.raises(ConfigError, match="unknown camera"):
        envs.make("aloha_transfer_cube", cameras=("cam_nope",))
    for name, cls in REGISTRY.items():  # every task names its reward levels (evaluate.py reports them)
        assert len(cls.stages) >= 3 and all(isinstance(n, str) and n for n in cls.stages), name


def test_import_prints_nothing():
    """mujoco-mjx 4.x prints two "Failed to import warp" lines on import when Warp is absent; envs hides them."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "-c", "import envs; print('imported')"], cwd=root, capture_output=True,
                         text=True, timeout=120, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert out.returncode == 0, out.stderr
    assert out.stdout == "imported\n"


def test_static_attributes(task):
    env = task["env"]
    assert env.action_dim == env.proprio_dim == 14
    assert env.horizon == 400 and env.control_dt == pytest.approx(0.02) and env.fps == pytest.approx(50.0)
    assert env.n_substeps * env.mj_model.opt.timestep == pytest.approx(env.control_dt)
    assert env.robot == "aloha" and len(env.instructions) >= 1 and env.cameras == ()
    cams = {env.mj_model.camera(i).name for i in range(env.mj_model.ncam)}
    assert set(envs.ALL_CAMERAS) <= cams


def test_poses_after_a_step_match_its_qpos(task):
    """After `step`, body/geom/site/camera poses are those of the new qpos (mjx.step leaves them at the start
    of its last substep): C MuJoCo's kinematics of each world's qpos gives the same poses."""
    env, state = task["env"], task["step"](task["settled"], task["hold"] + 0.3)  # a moving step
    d = mujoco.MjData(env.mj_model)
    for w in range(2):
        d.qpos[:] = np.asarray(state.data.qpos[w], np.float64)
        mujoco.mj_kinematics(env.mj_model, d)
        mujoco.mj_camlight(env.mj_model, d)
        for field in ("xpos", "geom_xpos", "site_xpos", "cam_xpos"):
            np.testing.assert_allclose(np.asarray(getattr(state.data, field)[w]), getattr(d, field), atol=1e-5,
                                       err_msg=field)


def test_reset_and_step_shapes_finite(task):
    env, state0, state = task["env"], task["state0"], task["settled"]
    for s in (state0, state):
        assert s.obs["proprio"].shape == (BATCH, 14) and s.obs["proprio"].dtype == jnp.float32
        assert s.obs["images"] == {}
        assert s.reward.shape == s.done.shape == s.success.shape == (BATCH,)
        assert s.info["step"].dtype == jnp.int32 and s.info["diverged"].shape == (BATCH,)
        assert s.data.qpos.shape == (BATCH, env.mj_model.nq)
        assert np.all(np.isfinite(np.asarray(s.data.qpos))) and np.all(np.isfinite(np.asarray(s.data.qvel)))
        assert "progress" in s.metrics and s.metrics["progress"].shape == (BATCH,)
        assert np.all((np.asarray(s.success) >= 0) & (np.asarray(s.success) <= 1))
        assert np.all((0 <= np.asarray(s.info["instruction"])) & (np.asarray(s.info["instruction"]) < len(env.instructions)))
    np.testing.assert_array_equal(np.asarray(state.info["step"]), SETTLE_STEPS)
    assert not np.any(np.asarray(state.done)) and not np.any(np.asarray(state.info["diverged"]))
    # Holding the start pose keeps the arms where they are (servos hold against gravity).
    np.testing.assert_allclose(np.asarray(state.obs["proprio"]), np.asarray(state0.obs["proprio"]), atol=0.02)


def test_reset_ranges_and_zero_success(task):
    env, reset = task["env"], task["reset"]
    for seed in range(3):
        s = reset(jax.random.split(jax.random.PRNGKey(100 + seed), BATCH))
        assert np.all(np.asarray(s.success) == 0) and np.all(np.asarray(s.reward) == 0)
        assert np.all(np.asarray(s.metrics["progress"]) == 0) and not np.any(np.asarray(s.done))
        np.testing.assert_allclose(np.asarray(s.data.qpos[:, :16]), np.broadcast_to(aloha.START_ARM_POSE, (BATCH, 16)))
        if env.name == "aloha_transfer_cube":
            boxes = [(np.asarray(jax.vmap(env.cube_pos)(s.data)), transfer_cube.CUBE_X, transfer_cube.CUBE_Y)]
        else:
            peg = np.asarray(jax.vmap(env.peg_pose)(s.data)[0])
            sock = np.asarray(jax.vmap(env.socket_pose)(s.data)[0])
            boxes = [(peg, insertion.PEG_X, insertion.PEG_Y), (sock, insertion.SOCKET_X, insertion.SOCKET_Y)]
        for pos, (x0, x1), (y0, y1) in boxes:
            assert np.all((pos[:, 0] >= x0) & (pos[:, 0] <= x1)), pos
            assert np.all((pos[:, 1] >= y0) & (pos[:, 1] <= y1)), pos
            assert np.ptp(pos[:, 0]) > 0 and np.ptp(pos[:, 1]) > 0    # actually randomised


def test_objects_rest_on_table(task):
    state = task["settled"]
    adr = 16
    obj = np.asarray(state.data.qpos[:, adr:])
    # Spawned resting: after settling the objects have barely moved.
    np.testing.assert_allclose(obj, np.asarray(task["state0"].data.qpos[:, adr:]), atol=3e-3)


def test_mjx_step_matches_mujoco_c(task):
    """50 control steps of a moving arm from the same state: MJX vs mj_step agree within tolerance."""
    assert_aloha_matches_c(task, batch=BATCH, atol=MJX_VS_C_ATOL)


def test_nan_in_one_world_is_isolated(task):
    assert_nan_isolated(task["step"], task["settled"], task["hold"], bad=3, batch=BATCH,
                        fields=(QPOS, QVEL, PROPRIO) + OUTCOME)


def test_kinematics_match_mujoco():
    env = envs.make("aloha_transfer_cube", cameras=())
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    rng = np.random.default_rng(0)
    d.qpos[:16] = aloha.START_ARM_POSE + rng.uniform(-0.5, 0.5, 16) * np.array([1] * 6 + [0, 0] + [1] * 6 + [0, 0])
    mujoco.mj_forward(m, d)
    for arm, sl in (("left", slice(0, 6)), ("right", slice(8, 14))):
        pos, rot = env.kinematics[arm].fk(jnp.asarray(d.qpos[sl], jnp.float32))
        np.testing.assert_allclose(pos, d.site(f"{arm}/ee").xpos, atol=1e-5)
        np.testing.assert_allclose(rot, d.body(f"{arm}/gripper_link").xmat.reshape(3, 3), atol=1e-5)
        # IK recovers a reachable pose.
        q = env.kinematics[arm].ik(jnp.asarray(aloha.START_ARM_POSE[:6]), pos, rot, iters=60)
        pos2, rot2 = env.kinematics[arm].fk(q)
        np.testing.assert_allclose(pos2, pos, atol=1e-3)
        np.testing.assert_allclose(rot2, rot, atol=2e-2)


def test_gripper_mapping_round_trip():
    action = jnp.asarray(np.random.default_rng(1).uniform(0, 1, 14), jnp.float32)
    np.testing.assert_allclose(aloha.ctrl_to_action(aloha.action_to_ctrl(action)), action, atol=1e-6)
    ctrl = aloha.action_to_ctrl(action)
    assert float(ctrl[6]) == pytest.approx(-float(ctrl[7])) and float(ctrl[14]) == pytest.approx(-float(ctrl[15]))
    assert aloha.gripper_normalize(aloha.GRIPPER_OPEN) == pytest.approx(1.0)
    assert aloha.gripper_normalize(aloha.GRIPPER_CLOSE) == pytest.approx(0.0)


def _contacts_at_the_table(name):
    """The geom pairs MuJoCo C finds with the left gripper pushed 5 mm into the table (no stepping)."""
    m = envs.make(name, cameras=()).mj_model
    d = mujoco.MjData(m)
    d.qpos[:16] = aloha.START_ARM_POSE
    d.qpos[1], d.qpos[2], d.qpos[4] = 0.48, 0.3, 1.0      # shoulder, elbow, wrist: the left ee at z = -5 mm
    mujoco.mj_forward(m, d)
    assert d.site_xpos[m.site("left/ee").id][2] < 0.0
    return m, {frozenset((m.geom(c.geom1).name, m.geom(c.geom2).name)) for c in d.contact[:d.ncon]}


@pytest.mark.parametrize("base, variant", [("aloha_transfer_cube", "aloha_transfer_cube_act_contacts"),
                                           ("aloha_insertion", "aloha_insertion_act_contacts")])
def test_act_contacts_variant_keeps_the_task_and_adds_hand_contacts(base, variant):
    mb, listed = _contacts_at_the_table(base)
    mv, act = _contacts_at_the_table(variant)
    pad_table = {frozenset(("table", "left/left_pad")), frozenset(("table", "left/right_pad"))}
    assert not listed & pad_table and pad_table <= act       # the fingers stop at the table only in the variant
    pairs = lambda m: {frozenset((m.geom(int(a)).name, m.geom(int(b)).name)): (int(c), tuple(f)) for a, b, c, f in
                       zip(m.pair_geom1, m.pair_geom2, m.pair_dim, np.round(m.pair_friction, 6))}
    pb, pv = pairs(mb), pairs(mv)
    assert all(pv[k] == v for k, v in pb.items())             # every listed pair kept, with its settings
    cls, base_cls = REGISTRY[variant], REGISTRY[base]
    hands = {arm: [n for n in (mv.geom(i).name for i in range(mv.ngeom)) if n.startswith(arm + "/")]
             for arm in ("left", "right")}
    assert len(hands["left"]) == len(hands["right"]) == 5     # wrist box, two gripper boxes, two pads
    assert all(frozenset((a, b)) in pv for a in hands["left"] for b in hands["right"])
    for obj in cls.objects:                                   # each object meets both whole hands and the table
        assert all(frozenset((obj, g)) in pv for g in hands["left"] + hands["right"])
        assert frozenset((obj, "table")) in pv
    assert issubclass(cls, base_cls) and cls.expert_task == base and cls.stages == base_cls.stages
    # nothing else changed: same bodies, joints, actuators, geoms and options (the unnamed geoms are named)
    assert (mv.nbody, mv.njnt, mv.nu, mv.ngeom, mv.nq) == (mb.nbody, mb.njnt, mb.nu, mb.ngeom, mb.nq)
    assert mv.opt.timestep == mb.opt.timestep and np.array_equal(mv.geom_size, mb.geom_size)
    assert mv.npair > mb.npair


def test_unknown_contacts_setting_is_refused():
    class Bad(transfer_cube.TransferCube):
        contacts = "everything"
    with pytest.raises(ValueError, match="contacts='everything'"):
        Bad(cameras=())
