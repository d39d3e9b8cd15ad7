"""Extra ALOHA tasks (aloha_pick_place, aloha_pen_uncap, aloha_sushi_cut): jit/vmap, reset layout, MJX vs
MuJoCo C, NaN isolation, the success rules (language grounding, the cap's detent, the cuts' partial credit)
and the experts' success."""

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import aloha
from envs.tasks import pen_uncap, pick_place, sushi_cut
from envs.tasks.pen_uncap import PenUncap
from envs.tasks.pick_place import PickPlace
from envs.tasks.sushi_cut import SushiCut
from tests.isolated import expert_rollout
from tests.simcheck import OUTCOME, QPOS, QVEL, assert_aloha_matches_c, assert_nan_isolated

BATCH = 4
SETTLE_STEPS = 10
MJX_VS_C_ATOL = 1e-4        # float32 MJX vs float64 C over 50 control steps (as tests/test_envs.py)
# On a 2-core CPU one 50-world chunk of expert rollouts (CPU_MAX_BATCH) plus its compile fills the
# time budget of this file, so CI runs 50 seeds, and 20 of sushi cut's 800-step episodes (50 took
# 2.8 min against 1.2 for pick-place's); DITJAX_EXPERT_SEEDS=200 runs the full check (measured:
# 200/200 for pick-place and pen-uncap; sushi cut 200/200 with all three cuts, 4.2 min in CPU chunks of
# 10 worlds).
EXPERT_SEEDS = os.environ.get("DITJAX_EXPERT_SEEDS")
CI_SEEDS = {"aloha_sushi_cut": 20}
MIN_SUCCESS = 0.9
TASKS = {"aloha_pick_place": PickPlace, "aloha_pen_uncap": PenUncap, "aloha_sushi_cut": SushiCut}
_BUILT = {}


def _build(name):
    """Env + batched reset/step compiled once per task and shared by every test of this module."""
    if name in _BUILT:
        return _BUILT[name]
    env = TASKS[name](cameras=())
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    state0 = reset(jax.random.split(jax.random.PRNGKey(0), BATCH))
    hold = jax.vmap(aloha.qpos_to_proprio)(state0.data.qpos)
    state = state0
    for _ in range(SETTLE_STEPS):
        state = step(state, hold)
    _BUILT[name] = {"env": env, "reset": reset, "step": step, "state0": state0, "settled": state, "hold": hold}
    return _BUILT[name]


@pytest.fixture(scope="module", params=tuple(TASKS))
def task(request):
    return _build(request.param)


@pytest.fixture(scope="module")
def pp():
    return _build("aloha_pick_place")


@pytest.fixture(scope="module")
def pen():
    return _build("aloha_pen_uncap")


@pytest.fixture(scope="module")
def sushi():
    return _build("aloha_sushi_cut")


def test_instructions_name_one_object_and_one_receptacle():
    env_cls = PickPlace
    assert len(env_cls.instructions) == len(pick_place.TEMPLATES) * 4
    for t in range(len(pick_place.TEMPLATES)):
        for o, obj in enumerate(pick_place.OBJECTS):
            for r, rec in enumerate(pick_place.RECEPTACLES):
                i = pick_place.instruction_index(t, o, r)
                text = env_cls.instructions[i]
                assert obj in text and rec in text
                assert all(x not in text for x in pick_place.OBJECTS + pick_place.RECEPTACLES if x not in (obj, rec))
                assert tuple(int(v) for v in pick_place.decode_instruction(i)) == (o, r)


def test_reset_and_step_shapes_finite(task):
    env, state0, state = task["env"], task["state0"], task["settled"]
    assert env.action_dim == env.proprio_dim == 14 and env.robot == "aloha" and env.cameras == ()
    for s in (state0, state):
        assert s.obs["proprio"].shape == (BATCH, 14) and s.obs["proprio"].dtype == jnp.float32
        assert s.reward.shape == s.done.shape == s.success.shape == s.metrics["progress"].shape == (BATCH,)
        assert s.data.qpos.shape == (BATCH, env.mj_model.nq)
        assert np.all(np.isfinite(np.asarray(s.data.qpos))) and np.all(np.isfinite(np.asarray(s.data.qvel)))
        assert np.all((np.asarray(s.success) >= 0) & (np.asarray(s.success) <= 1))
        instr = np.asarray(s.info["instruction"])
        assert np.all((instr >= 0) & (instr < len(env.instructions)))
    np.testing.assert_array_equal(np.asarray(state.info["step"]), SETTLE_STEPS)
    assert not np.any(np.asarray(state.done)) and not np.any(np.asarray(state.success))
    # Objects were spawned resting on the table: settling barely moves them.
    np.testing.assert_allclose(np.asarray(state.data.qpos[:, 16:]), np.asarray(state0.data.qpos[:, 16:]), atol=3e-3)


def test_reset_layout_is_random_and_matches_instruction(pp):
    env, reset = pp["env"], pp["reset"]
    sides, instr = [], []
    for seed in range(3):
        s = reset(jax.random.split(jax.random.PRNGKey(10 + seed), BATCH))
        assert np.all(np.asarray(s.success) == 0) and np.all(np.asarray(s.metrics["progress"]) == 0)
        objs = np.stack([np.asarray(jax.vmap(env.object_pos, (0, None))(s.data, i)) for i in range(2)], 1)
        recs = np.stack([np.asarray(jax.vmap(env.receptacle_pos, (0, None))(s.data, i)) for i in range(2)], 1)
        items = np.concatenate([objs, recs], 1)[..., :2]                   # [B, 4, 2]
        x_sign = np.sign(items[..., 0])
        assert np.all(x_sign == x_sign[:, :1]), "all items lie on one half of the table"
        gaps = np.linalg.norm(items[:, :, None] - items[:, None], axis=-1) + 10 * np.eye(4)
        assert gaps.min() > 0.1, "every item has its own cell"
        np.testing.assert_allclose(objs[..., 2], np.broadcast_to(pick_place.OBJECT_HALF_Z, (BATCH, 2)), atol=1e-6)
        obj, rec = pick_place.decode_instruction(np.asarray(s.info["instruction"]))
        np.testing.assert_array_equal(np.asarray(s.data.userdata), np.stack([obj, rec], 1))
        sides.append(x_sign[:, 0])
        instr.append(np.asarray(s.info["instruction"]))
    assert len(np.unique(np.concatenate(sides))) == 2 and len(np.unique(np.concatenate(instr))) > 3


def _place(state, env, which, where, steps_fn, hold):
    """Moves object `which[b]` to rest at the centre of receptacle `where[b]`, then steps 3 times."""
    qpos = state.data.qpos
    for b in range(BATCH):
        adr = env.object_adr[int(which[b])]
        rec = np.asarray(env.receptacle_pos(jax.tree_util.tree_map(lambda x: x[b], state.data), int(where[b])))
        z = pick_place.OBJECT_HALF_Z[int(which[b])]
        qpos = qpos.at[b, adr:adr + 7].set(jnp.array([rec[0], rec[1], z, 1.0, 0.0, 0.0, 0.0]))
    s = state.replace(data=state.data.replace(qpos=qpos, qvel=jnp.zeros_like(state.data.qvel)))
    for _ in range(3):
        s = steps_fn(s, hold)
    return s


def test_success_rule_is_language_grounded(pp):
    """Named object in named receptacle: 1. Wrong object in named receptacle, or named object in the
    other receptacle: 0."""
    env, state, step, hold = pp["env"], pp["settled"], pp["step"], pp["hold"]
    obj, rec = (np.asarray(v) for v in pick_place.decode_instruction(np.asarray(state.info["instruction"])))
    right = _place(state, env, obj, rec, step, hold)
    np.testing.assert_array_equal(np.asarray(right.success), 1.0)
    np.testing.assert_allclose(np.asarray(right.metrics["progress"]), 1.0)
    wrong_object = _place(state, env, 1 - obj, rec, step, hold)
    np.testing.assert_array_equal(np.asarray(wrong_object.success), 0.0)
    wrong_receptacle = _place(state, env, obj, 1 - rec, step, hold)
    np.testing.assert_array_equal(np.asarray(wrong_receptacle.success), 0.0)
    assert np.all(np.asarray(wrong_object.metrics["progress"]) < 0.5)


def test_mjx_step_matches_mujoco_c(task):
    assert_aloha_matches_c(task, batch=BATCH, atol=MJX_VS_C_ATOL)


def test_nan_in_one_world_is_isolated(task):
    assert_nan_isolated(task["step"], task["settled"], task["hold"], bad=2, batch=BATCH, fields=(QPOS, QVEL) + OUTCOME)


def test_pen_reset_range_and_detent(pen):
    """The cap stays on under a pull below the detent force and slides off under one above it."""
    env, reset, step, hold, state = pen["env"], pen["reset"], pen["step"], pen["hold"], pen["settled"]
    s = reset(jax.random.split(jax.random.PRNGKey(7), BATCH))
    xy = np.asarray(s.data.qpos[:, env.pen_adr:env.pen_adr + 2])
    assert np.all((xy[:, 0] >= pen_uncap.PEN_X[0]) & (xy[:, 0] <= pen_uncap.PEN_X[1]))
    assert np.all((xy[:, 1] >= pen_uncap.PEN_Y[0]) & (xy[:, 1] <= pen_uncap.PEN_Y[1])) and np.ptp(xy[:, 0]) > 0
    assert np.all(np.asarray(s.data.qpos[:, env.cap_adr]) == 0)
    pen_body = env.mj_model.body("pen").id
    # Opposite forces on cap (-x) and barrel (+x): the pen stays put, the joint alone resists.
    for force, separates in ((0.5, False), (4.0, True)):
        xfrc = jnp.zeros_like(state.data.xfrc_applied)
        xfrc = xfrc.at[:, env.cap_body, 0].set(-force).at[:, pen_body, 0].set(force)
        s = state.replace(data=state.data.replace(xfrc_applied=xfrc))
        for _ in range(25):
            s = step(s, hold)
        slide = np.asarray(s.data.qpos[:, env.cap_adr])
        if separates:
            assert np.all(slide > pen_uncap.SEPARATED) and np.all(np.asarray(s.success) == 1), slide
            np.testing.assert_allclose(np.asarray(s.metrics["progress"]), 1.0)
        else:
            assert np.all(slide < 3e-3) and np.all(np.asarray(s.success) == 0), slide
    # The cap's world position follows the slide.
    np.testing.assert_allclose(np.asarray(jax.vmap(env.cap_pos)(s.data)), np.asarray(s.data.xpos[:, env.cap_body]),
                               atol=1e-4)


def test_sushi_reset_ranges(sushi):
    """Board, cup and roll spawn in their ranges, the knife hangs in the cup turned with it, no latch is set."""
    env, reset = sushi["env"], sushi["reset"]
    s = reset(jax.random.split(jax.random.PRNGKey(7), BATCH))
    board = np.asarray(s.data.mocap_pos[:, env.board_mocap])
    cup = np.asarray(s.data.mocap_pos[:, env.cup_mocap])
    roll = np.asarray(s.data.qpos[:, env.roll_adr:env.roll_adr + 3])
    knife = np.asarray(s.data.qpos[:, env.knife_adr:env.knife_adr + 7])
    for pos, (xr, yr) in ((board, (sushi_cut.BOARD_X, sushi_cut.BOARD_Y)), (cup, (sushi_cut.CUP_X, sushi_cut.CUP_Y)),
                          (roll, (sushi_cut.ROLL_X, sushi_cut.ROLL_Y))):
        assert np.all((pos[:, 0] >= xr[0]) & (pos[:, 0] <= xr[1]) & (pos[:, 1] >= yr[0]) & (pos[:, 1] <= yr[1]))
        assert np.ptp(pos[:, 0]) > 0
    np.testing.assert_allclose(knife[:, :3], np.concatenate([cup[:, :2], np.full((BATCH, 1), sushi_cut.KNIFE_Z)], 1),
                               atol=1e-6)
    np.testing.assert_allclose(knife[:, 3:], np.asarray(s.data.mocap_quat[:, env.cup_mocap]), atol=1e-6)
    np.testing.assert_allclose(roll[:, 2], sushi_cut.ROLL_R, atol=1e-6)
    assert not np.any(np.asarray(jax.vmap(env.roll_on_board)(s.data)))
    assert np.all(np.asarray(s.data.userdata) == 0)


def _knife_at(env, state, edge_B3):
    """`state` with the knife at rest, upright, its blade across the roll and its edge centre at `edge_B3`."""
    axis = jax.vmap(env.roll_axis)(state.data)
    quat = jax.vmap(sushi_cut.yaw_quat)(jnp.arctan2(axis[:, 1], axis[:, 0]))
    centre = edge_B3 - jnp.array([0.0, 0.0, sushi_cut.BLADE_BOTTOM])
    a = env.knife_adr
    qpos = state.data.qpos.at[:, a:a + 3].set(centre).at[:, a + 3:a + 7].set(quat)
    return state.replace(data=state.data.replace(qpos=qpos, qvel=jnp.zeros_like(state.data.qvel)))


def test_sushi_cuts_earn_partial_credit(sushi):
    """1/3 per mark the blade comes down through from above; sliding along the roll inside it cuts nothing;
    cuts stay counted after the knife has left."""
    env, step, hold, state = sushi["env"], sushi["step"], sushi["hold"], sushi["settled"]
    board = state.data.mocap_pos[:, env.board_mocap]
    a = env.roll_adr
    rest = jnp.concatenate([board[:, :2], jnp.full((BATCH, 1), sushi_cut.BOARD_TOP + sushi_cut.ROLL_R),
                            jnp.tile(jnp.array([[1.0, 0.0, 0.0, 0.0]]), (BATCH, 1))], 1)
    s = state.replace(data=state.data.replace(qpos=state.data.qpos.at[:, a:a + 7].set(rest)))
    for _ in range(3):
        s = step(s, hold)
    assert np.all(np.asarray(jax.vmap(env.roll_on_board)(s.data))) and np.all(np.asarray(s.success) == 0)
    above, through, away = sushi_cut.ROLL_R + 0.01, -sushi_cut.ROLL_R + 0.005, (0.2, 0.05)
    m0, m1, m2 = sushi_cut.MARKS
    moves = [  # per world: (along the roll's axis, height of the edge above the axis), one control step each
        [(0.02, above), (0.02, through), (m1, through), (m1, through), (m2, through), (m2, through)],
        [(m0, above), (m0, through)] + [away] * 4,
        [(m0, above), (m0, through), (m2, above), (m2, through)] + [away] * 2,
        [(m, h) for m in sushi_cut.MARKS for h in (above, through)],
    ]
    for k in range(len(moves[0])):
        roll = s.data.qpos[:, a:a + 3]
        axis = jax.vmap(env.roll_axis)(s.data)
        along = jnp.array([w[k][0] for w in moves])[:, None]
        height = jnp.array([w[k][1] for w in moves])[:, None]
        s = step(_knife_at(env, s, roll + along * axis + height * jnp.array([0.0, 0.0, 1.0])), hold)
    np.testing.assert_allclose(np.asarray(s.success), [0.0, 1 / 3, 2 / 3, 1.0], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(jax.vmap(env.cuts)(s.data)), [[0, 0, 0], [1, 0, 0], [1, 0, 1], [1, 1, 1]])
    np.testing.assert_array_equal(np.asarray(s.reward), [1.0, 2.0, 3.0, 4.0])      # on the board + cuts
    assert float(s.metrics["progress"][3]) == 1.0 and np.all(np.asarray(s.metrics["progress"][:3]) < 1.0)
    s = step(_knife_at(env, s, s.data.qpos[:, a:a + 3] + jnp.array([0.2, 0.0, 0.1])), hold)
    np.testing.assert_allclose(np.asarray(s.success), [0.0, 1 / 3, 2 / 3, 1.0], atol=1e-6)


@pytest.mark.parametrize("name", tuple(TASKS))
def test_expert_success(name):
    env = _build(name)["env"]
    n_seeds = int(EXPERT_SEEDS) if EXPERT_SEEDS else CI_SEEDS.get(name, 50)
    t0 = time.time()
    traj, success = expert_rollout(name, n_seeds, seed=2024)  # in a child watched for the XLA:CPU hang
    rate = float(np.mean(success == 1))          # full successes (sushi cut scores partial credit)
    print(f"{env.name}: scripted expert success {rate:.3f} over {n_seeds} seeds in {time.time() - t0:.0f} s "
          f"(failed seeds: {np.nonzero(success < 1)[0].tolist()})")
    assert not np.any(np.asarray(traj["diverged"]))
    assert rate >= MIN_SUCCESS, f"{env.name} expert success {rate:.3f} < {MIN_SUCCESS}"
    acts = np.asarray(traj["actions"])
    assert np.all(np.isfinite(acts)) and acts[..., [6, 13]].min() >= 0 and acts[..., [6, 13]].max() <= 1
    # env.stages names every reward level: a full success reaches the last one
    np.testing.assert_array_equal(np.asarray(traj["reward"])[success == 1].max(1), len(env.stages))
    if name == "aloha_pick_place":
        # Both arms serve as the acting arm across seeds (the scene side is random), one at a time.
        moved = np.abs(acts[:, :, [0, 7]] - acts[:, :1, [0, 7]]).max(axis=1) > 0.1      # [B, 2] waist moved
        assert moved[:, 0].any() and moved[:, 1].any() and not np.any(moved.all(axis=1))
    elif name == "aloha_sushi_cut":
        # Every credit was earned: roll on the board, knife out of the cup, re-grasped, three cuts.
        np.testing.assert_array_equal(np.asarray(traj["reward"])[success == 1].max(1), sushi_cut.N_CREDITS)
        # The cutting arm still reaches over the board at the end, the other is back at its start pose;
        # each arm is the cutting arm in some seeds (the expert picks which arm fetches the knife).
        reaching = np.abs(acts[:, -1, [1, 8]] - acts[:, 0, [1, 8]]) > 0.2          # shoulders
        assert np.all(reaching.sum(1)[success == 1] == 1) and reaching[:, 0].any() and reaching[:, 1].any()
    else:
        # The cap comes off only after the left gripper holds it on the lifted pen (stage 3 first).
        reward = np.asarray(traj["reward"])
        ok = success == 1
        assert np.all((reward[ok] >= 3).argmax(1) < (reward[ok] >= 4).argmax(1))
    prog = np.asarray(traj["progress"])
    assert prog.min() >= 0 and prog.max() <= 1
    np.testing.assert_allclose(prog[success == 1, -1], 1.0)
