"""Closed-loop rollout: an expert-replaying policy reproduces the expert; seeds stack; mismatches are named."""

import dataclasses
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ditjax
import envs
from ditjax import evaluation as ev
from ditjax.rollout import jit_over_devices, rollout, rollout_seeds
from envs import experts

TASK = "aloha_transfer_cube"
N = 4


class _Cfg(NamedTuple):
    cameras: tuple
    chunk: int
    action_dim: int
    goal_dim: int | None = None


def replay_policy(chunk: int, action_dim: int):
    """A 'policy' whose params are per-world action tracks; it returns the track from the current step on."""
    def sample(params, obs, key, *, steps=None):
        del key, steps
        track_BTA = params["track"]
        start = obs["step"]
        return jax.vmap(lambda tr, s: jax.lax.dynamic_slice_in_dim(tr, s, chunk, axis=0))(track_BTA, start)
    return ditjax.Policy(cfg=_Cfg((), chunk, action_dim), init=None, loss=None, sample=sample)


@pytest.fixture(scope="module")
def env():
    return envs.make(TASK, cameras=())


@pytest.fixture(scope="module")
def expert_run(env):
    keys = jax.random.split(jax.random.PRNGKey(7), N)
    traj, success = experts.run_episodes(env, keys)  # resets from split(key)[0], as rollout does
    return keys, np.asarray(traj["actions"]), np.asarray(success), np.asarray(traj["reward"]), traj["instruction"]


def test_replaying_the_expert_reproduces_its_success(env, expert_run, ensemble="none", query_every=8):
    """Chunked execution of 16-step chunks queried every 8 steps replays the expert's actions exactly,
    and the time to success is the step after which the expert's reward first reached the task's 4."""
    keys, actions_BTA, success, reward_BT, instruction_B = expert_run
    chunk = 16
    pad = np.repeat(actions_BTA[:, -1:], chunk, axis=1)
    policy = replay_policy(chunk, env.action_dim)
    out = jax.jit(lambda p, k: rollout(policy, p, env, k, query_every=query_every, ensemble=ensemble))(
        {"track": jnp.asarray(np.concatenate([actions_BTA, pad], axis=1))}, keys)
    np.testing.assert_array_equal(np.asarray(out["success"]), success)
    assert success.mean() > 0.5  # the comparison is only meaningful if the expert succeeds
    assert np.all(np.asarray(out["length"]) == env.horizon)
    assert not np.any(np.asarray(out["diverged"]))
    reached = reward_BT >= 4.0
    expected = np.where(reached.any(axis=1), reached.argmax(axis=1) + 1, -1)
    np.testing.assert_array_equal(np.asarray(out["success_step"]), expected)
    np.testing.assert_array_equal(np.asarray(out["stage"]), reward_BT.max(axis=1))  # highest level reached
    np.testing.assert_array_equal(np.asarray(out["instruction"]), np.asarray(instruction_B))  # same resets
    assert len(env.stages) == 4 and np.all((np.asarray(out["stage"]) == len(env.stages)) == (success > 0))
    assert np.all((expected > 0) == (success > 0))


@pytest.fixture(scope="module")
def tiny():
    cam_env = envs.make(TASK, cameras=("cam_high",), image_size=(32, 32))
    cfg = ditjax.PolicyConfig.preset("tiny", cameras=("cam_high",), image_size=(32, 32),
                                     proprio_dim=cam_env.proprio_dim, action_dim=cam_env.action_dim, chunk=8,
                                     sample_steps=2)
    return cam_env, ditjax.make_policy(cfg)


def test_stacked_seeds_equal_separate_calls(tiny):
    env, policy = tiny
    def trained_like(seed):  # at init adaLN-Zero outputs exactly 0 for every seed; perturb so seeds differ
        p = policy.init(jax.random.PRNGKey(seed))
        leaves, tree = jax.tree_util.tree_flatten(p)
        keys = jax.random.split(jax.random.PRNGKey(100 + seed), len(leaves))
        return jax.tree_util.tree_unflatten(tree, [x + 0.05 * jax.random.normal(k, x.shape) for x, k in
                                                   zip(leaves, keys)])

    p0, p1 = trained_like(0), trained_like(1)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    kw = dict(steps=6, query_every=2)
    single = jax.jit(lambda p, k: rollout(policy, p, env, k, frames=2, **kw))  # frames of both worlds
    stacked = jax.jit(lambda p, k: rollout_seeds(policy, p, env, k, frames=2, **kw))
    both = stacked(jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), p0, p1), keys)
    separate = [single(p, keys) for p in (p0, p1)]
    for i, one in enumerate(separate):
        for k in ("success", "length", "diverged"):
            np.testing.assert_array_equal(np.asarray(both[k][i]), np.asarray(one[k]))
        # progress is a distance-based float: batching over seeds may change its last bits
        np.testing.assert_allclose(np.asarray(both["progress"][i]), np.asarray(one["progress"]), rtol=1e-5)
        # vmapping over params turns convolutions into grouped ones (another summation order); float32
        # round-off then passes through 3 queries x 2 denoising steps and the closed loop: 4e-5 measured
        np.testing.assert_allclose(np.asarray(both["frames"]["action"][i]), np.asarray(one["frames"]["action"]),
                                   rtol=1e-4, atol=2e-4)
    assert both["frames"]["images"]["cam_high"].shape == (2, 6, 2, 32, 32, 3)
    # different seeds act differently
    assert not np.allclose(np.asarray(both["frames"]["action"][0]), np.asarray(both["frames"]["action"][1]))
    # An episode depends only on its own key: world 0's key, moved to the second row beside another partner,
    # acts as it did in the first row (reset and policy noise are drawn per world, not for the batch or from
    # the first key). Same batch shape, so the compiled rollout is reused.
    moved = np.asarray(single(p0, jnp.stack([jax.random.PRNGKey(5), keys[0]]))["frames"]["action"])
    first = np.asarray(separate[0]["frames"]["action"])
    np.testing.assert_allclose(moved[:, 1], first[:, 0], rtol=1e-4, atol=2e-4)
    assert not np.allclose(moved[:, 0], first[:, 1])  # the new partner really is another episode


def test_noise_per_row_key_ignores_the_rest_of_the_batch():
    from ditjax import diffusion
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    x, k_steps = diffusion.initial_noise(keys, 3, (5, 2))
    assert x.shape == (3, 5, 2) and k_steps.shape == (2,)
    for i in range(3):
        np.testing.assert_array_equal(np.asarray(x[i]), np.asarray(diffusion.initial_noise(keys[i:i + 1], 1, (5, 2))[0][0]))
    assert not np.allclose(np.asarray(x[0]), np.asarray(x[1]))
    one, _ = diffusion.initial_noise(keys[0], 3, (5, 2))  # one key: the batch's noise as before
    assert one.shape == (3, 5, 2)
    typed = jax.random.split(jax.random.key(4), 3)
    assert diffusion.initial_noise(typed, 3, (5, 2))[0].shape == (3, 5, 2)
    with pytest.raises(ValueError, match="2 keys for a batch of 3"):
        diffusion.initial_noise(keys[:2], 3, (5, 2))


def test_mismatched_checkpoint_is_named(tiny):
    env, policy = tiny
    cfg = policy.cfg
    ev.check_compatible(cfg, env)
    with pytest.raises(ev.MismatchError, match="image size"):
        ev.check_compatible(dataclasses.replace(cfg, image_size=(64, 64)), env)
    with pytest.raises(ev.MismatchError, match="action dimension 7"):
        ev.check_compatible(dataclasses.replace(cfg, action_dim=7), env)
    with pytest.raises(ev.MismatchError, match="cam_top"):
        ev.check_compatible(dataclasses.replace(cfg, cameras=("cam_top",)), env)


def test_runs_evaluated_together_share_config_and_instruction_encoder(tiny):
    """One compiled program and one instruction table serve all runs: a different config, or (for a
    language-conditioned one) a different instruction encoder, is refused unless --text-encoder overrides it."""
    cfg = tiny[1].cfg
    lang = dataclasses.replace(cfg, goal_dim=768)

    def run(c, encoder):
        return ev.LoadedRun(path=Path(f"runs/{encoder}"), cfg=c, params={}, meta={"text_encoder": encoder}, stats={})
    ev.check_same_config([run(cfg, None), run(cfg, "bert")])          # no instructions read: encoders don't matter
    ev.check_same_config([run(lang, "bert"), run(lang, "bert")])
    with pytest.raises(ev.MismatchError, match=r"different policy configs \(\['goal_dim'\]\)"):
        ev.check_same_config([run(cfg, None), run(lang, None)])
    with pytest.raises(ev.MismatchError, match="instruction encoder bert and runs/None with hashed"):
        ev.check_same_config([run(lang, None), run(lang, "bert")])
    ev.check_same_config([run(lang, None), run(lang, "bert")], text_encoder="bert")


def test_bad_rollout_arguments(tiny):
    env, policy = tiny
    keys = jax.random.split(jax.random.PRNGKey(0), 1)
    with pytest.raises(ValueError, match="ensemble"):
        rollout(policy, None, env, keys, ensemble="mean")
    with pytest.raises(ValueError, match="query_every"):
        rollout(policy, None, env, keys, query_every=100)


def test_sample_options_reach_every_query(env):
    seen = []

    def sample(params, obs, key, *, steps=None, fused=False):
        seen.append(fused)
        return jnp.zeros((obs["proprio"].shape[0], 8, env.action_dim))
    policy = ditjax.Policy(cfg=_Cfg((), 8, env.action_dim), init=None, loss=None, sample=sample)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    jax.eval_shape(lambda k: rollout(policy, None, env, k, steps=4, sample_options={"fused": True}), keys)
    assert seen and all(f is True for f in seen)
    with pytest.raises(TypeError, match="unexpected keyword"):
        jax.eval_shape(lambda k: rollout(policy, None, env, k, steps=4, sample_options={"fuse": True}), keys)


def test_wilson_interval_and_summary():
    lo, hi = ev.wilson_interval(45, 50)
    assert 0.78 < lo < 0.79 and 0.95 < hi < 0.96  # textbook values for 45/50: [0.786, 0.957]
    assert ev.wilson_interval(0, 10)[0] < 1e-12 and ev.wilson_interval(10, 10)[1] > 1 - 1e-12
    s = ev.summarize(np.array([[1, 1, 0, 1], [1, 0, 0, 0]], np.float32), ["a", "b"])
    assert s["per_seed"][0]["success"] == 0.75 and abs(s["mean"] - 0.5) < 1e-9
    assert abs(s["sem"] - np.std([0.75, 0.25], ddof=1) / np.sqrt(2)) < 1e-9
    assert "mean over 2 seed(s)" in ev.format_table("t", s)
    other = ev.summarize(np.array([[1, 1, 1, 1], [0, 0, 0, 0]], np.float32), ["a", "b"])
    avg = ev.task_average({"t": s, "u": other})  # each run's mean over tasks, then across runs
    assert [r["success"] for r in avg["per_seed"]] == [0.875, 0.125] and abs(avg["mean"] - 0.5) < 1e-9
    assert abs(avg["sem"] - np.std([0.875, 0.125], ddof=1) / np.sqrt(2)) < 1e-9


def test_success_by_step_counts_episodes_succeeded_so_far(tmp_path):
    # run 0: never, at step 3, at reset, at step 5; run 1: two at step 1, two never
    steps_SB = np.array([[-1, 3, 0, 5], [1, 1, -1, -1]])
    success_SB = (steps_SB >= 0).astype(np.float32)
    curves = ev.success_by_step(steps_SB, success_SB, 5)
    np.testing.assert_allclose(curves[0], [0.25, 0.25, 0.25, 0.5, 0.5, 0.75])
    np.testing.assert_allclose(curves[1], [0.0, 0.5, 0.5, 0.5, 0.5, 0.5])
    assert np.all(np.diff(curves, axis=1) >= 0)  # nothing un-succeeds
    np.testing.assert_allclose(curves[:, -1], success_SB.mean(axis=1))  # the last column is the success rate
    partial = ev.success_by_step(np.array([[2, -1]]), np.array([[0.5, 0.0]]), 3)  # credit counts from its step
    np.testing.assert_allclose(partial[0], [0.0, 0.0, 0.25, 0.25])
    labels = ev.episode_status(4, 2, 4.0, ("touch", "lift", "carry", "place"))
    assert labels == ["step 0", "step 1", "step 2 success", "step 3 success"]
    assert ev.episode_status(3, -1, 2.0, ("touch", "lift", "carry"))[-1] == "step 2 failed, reached: lift"
    assert ev.episode_status(3, 3, 3.0, ("a", "b", "c"))[-1] == "step 2 (success at step 3)"
    assert ev.episode_status(3, 1, 2.0, ("a", "b", "c"), success=0.5) == [
        "step 0", "step 1 credit 50%", "step 2 credit 50%, reached: b"]  # partial credit is not "success"
    by_instr = ev.success_by_instruction(np.array([[1, 0, 1, 1], [0, 0, 1, 0]]), np.array([[0, 0, 1, 1]] * 2), 3)
    assert by_instr == [{"episodes": 2, "success": [0.5, 0.0]}, {"episodes": 2, "success": [1.0, 0.5]},
                        {"episodes": 0, "success": [None, None]}]
    rates = ev.stage_rates(np.array([[0, 1, 4, 2], [4, 4, 3, 0]]), 4)
    np.testing.assert_allclose(rates, [[0.75, 0.5, 0.25, 0.25], [0.75, 0.75, 0.75, 0.5]])
    assert "lift 50.0%" in ev.format_stages(("touch", "lift", "carry", "place"), rates, ["a", "b"]).splitlines()[0]
    path = ev.plot_success_by_step(tmp_path / "s.png", curves, ["runs/a", "runs/b"], title="t")
    import cv2
    img = cv2.imread(str(path))
    assert img.shape == (480, 800, 3) and img.std() > 10  # drawn, not blank


class _ScheduleEnv:
    """A physics-free env: world w's latched success after step t is credit_WT[w, t], and it diverges at step
    diverge_W[w]. The policy tells each world its index w through the action."""
    cameras, instructions, stages, horizon = (), ("",), ("half", "whole"), 8

    def __init__(self, credit_WT, diverge_W):
        self.credit_WT, self.diverge_W = jnp.asarray(credit_WT, jnp.float32), jnp.asarray(diverge_W, jnp.int32)

    def reset(self, key):
        del key
        return envs.core.EnvState(
            data={}, obs={"images": {}, "proprio": jnp.zeros(1)}, reward=jnp.float32(0), done=jnp.array(False),
            success=jnp.float32(0), metrics={"progress": jnp.float32(0), "stage": jnp.float32(0)},
            info={"step": jnp.int32(0), "diverged": jnp.array(False), "instruction": jnp.int32(0)})

    def observe(self, state):
        return state

    def step(self, state, action, render=False):
        w, t = action[0].astype(jnp.int32), state.info["step"] + 1
        diverged = state.info["diverged"] | (t == self.diverge_W[w])
        ok = ~diverged
        success = jnp.where(ok, jnp.maximum(state.success, self.credit_WT[w, t]), 0.0)
        stage = jnp.where(ok, jnp.maximum(state.metrics["stage"], 2 * success), 0.0)
        return state.replace(reward=2 * success, done=(t >= self.horizon) | diverged, success=success,
                             metrics={"progress": success, "stage": stage},
                             info=dict(state.info, step=t, diverged=diverged))


def test_time_to_success_is_when_the_final_credit_was_reached():
    credit = np.zeros((3, 10))
    credit[0, 3:], credit[0, 6:] = 0.5, 1.0  # half credit at step 3, whole at 6
    credit[1, 2:] = 1.0  # succeeds at 2, then diverges at 5: loses success, stage and progress
    credit[2, 4:] = 0.5  # half credit only, from step 4
    env = _ScheduleEnv(credit, [99, 5, 99])
    world_index = jnp.broadcast_to(jnp.arange(3.0)[:, None, None], (3, 4, 1))
    policy = ditjax.Policy(cfg=_Cfg((), 4, 1), init=None, loss=None,
                           sample=lambda p, obs, key, steps=None: world_index)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    for query_every in (1, 3):
        out = rollout(policy, None, env, keys, query_every=query_every, ensemble="none")
        out = {k: np.asarray(v) for k, v in out.items()}
        np.testing.assert_array_equal(out["success"], [1.0, 0.0, 0.5])
        np.testing.assert_array_equal(out["success_step"], [6, -1, 4])
        np.testing.assert_array_equal(out["stage"], [2.0, 0.0, 1.0])
        np.testing.assert_array_equal(out["progress"], [1.0, 0.0, 0.5])
        np.testing.assert_array_equal(out["diverged"], [False, True, False])
        np.testing.assert_array_equal(out["length"], [8, 5, 8])
        curve = ev.success_by_step(out["success_step"][None], out["success"][None], 8)[0]
        assert curve[-1] == pytest.approx(out["success"].mean()) and curve[5] == pytest.approx(0.5 / 3)


def test_rendering_only_at_queries_matches_rendering_every_step(tiny):
    """The rollout steps physics without cameras and renders when the policy looks: an image-driven policy
    must act exactly as in a plain loop that renders after every step."""
    env, _ = tiny
    chunk, q, steps = 4, 2, 6

    def sample(params, obs, key, *, steps=None):
        del params, key, steps
        brightness_B = obs["images"]["cam_high"].astype(jnp.float32).mean(axis=(1, 2, 3)) / 255.0
        base_BA = obs["proprio"] + 0.2 * brightness_B[:, None]
        return (base_BA[:, None] + 0.05 * jnp.arange(chunk)[None, :, None] *
                brightness_B[:, None, None]).astype(jnp.float32)

    policy = ditjax.Policy(cfg=_Cfg(("cam_high",), chunk, env.action_dim), init=None, loss=None, sample=sample)
    keys = jax.random.split(jax.random.PRNGKey(11), 2)
    out = jax.jit(lambda k: rollout(policy, None, env, k, steps=steps, query_every=q, ensemble="none",
                                    frames=2))(keys)

    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))  # renders every step
    state = reset(jax.vmap(lambda k: jax.random.split(k, 2)[0])(keys))
    for t in range(steps):
        np.testing.assert_array_equal(np.asarray(out["frames"]["images"]["cam_high"][t]),
                                      np.asarray(state.obs["images"]["cam_high"]))
        if t % q == 0:
            plan = sample(None, {"images": state.obs["images"], "proprio": state.obs["proprio"]}, None)
        action = plan[:, t % q]
        np.testing.assert_allclose(np.asarray(out["frames"]["action"][t]), np.asarray(action), atol=1e-6)
        state = step(state, action)
    moved = np.abs(np.asarray(out["frames"]["action"][1:] - out["frames"]["action"][:-1])).max()
    assert moved > 1e-3  # the images changed what the policy did between queries


SHARDED_SCRIPT = '''
import os, sys, json
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
sys.path.insert(0, sys.argv[1])
import jax, jax.numpy as jnp, numpy as np
import ditjax, envs
from ditjax.rollout import rollout, jit_over_devices
from tests.test_rollout import _Cfg
assert len(jax.devices()) == 4, jax.devices()
env = envs.make("aloha_transfer_cube", cameras=())

def sample(params, obs, key, *, steps=None):  # a proprio-driven policy: worlds act differently
    return (obs["proprio"][:, None] + 0.05 * jnp.sin(jnp.arange(8.0))[None, :, None]).astype(jnp.float32)

policy = ditjax.Policy(cfg=_Cfg((), 8, env.action_dim), init=None, loss=None, sample=sample)
keys = jax.random.split(jax.random.PRNGKey(5), 8)
fn = lambda p, k: rollout(policy, p, env, k, steps=12, query_every=4, frames=8)
out = {}
for n in (1, 4):
    res = jit_over_devices(fn, 2, devices=jax.devices()[:n])(None, keys)
    out[n] = {"progress": np.asarray(res["progress"]).tolist(), "length": np.asarray(res["length"]).tolist(),
              "proprio": np.asarray(res["frames"]["proprio"][-1]).tolist(),
              "proprio0": np.asarray(res["frames"]["proprio"][0]).tolist(),
              "devices": len(res["progress"].sharding.device_set)}
print("RESULT" + json.dumps(out))
'''


def test_jit_over_devices_hands_its_compiler_options_to_xla():
    """The options reach XLA for this program only: an unknown one is refused by name, `CUBLAS_GEMMS` (a GPU
    option, which the CPU ignores) gives the same numbers, and a plain jit elsewhere is unaffected."""
    from ditjax.rollout import CUBLAS_GEMMS
    x = jnp.arange(12.0).reshape(3, 4)
    fn = lambda a, k: jnp.tanh(a @ a.T) + k
    plain = jit_over_devices(fn, 2)(x, 1.0)
    np.testing.assert_array_equal(jit_over_devices(fn, 2, compiler_options=CUBLAS_GEMMS)(x, 1.0), plain)
    with pytest.raises(Exception, match="xla_no_such_option"):
        jit_over_devices(fn, 2, compiler_options={"xla_no_such_option": True})(x, 1.0)
    np.testing.assert_array_equal(jax.jit(fn)(x, 1.0), plain)


def test_gemm_options_take_cublas_gemms_only_for_many_worlds_on_a_gpu():
    """`"auto"` (evaluate.py's and train.py's default) switches Triton GEMMs off on a GPU from
    `CUBLAS_MIN_WORLDS` worlds per device, where cuBLAS's GELU epilogue was measured faster, and never on the
    CPU; `"on"` / `"off"` force it; any other mode is refused by name."""
    from ditjax.rollout import CUBLAS_GEMMS, CUBLAS_MIN_WORLDS, gemm_options
    n = CUBLAS_MIN_WORLDS
    assert gemm_options("auto", n, "gpu") == CUBLAS_GEMMS and gemm_options("auto", 4 * n, "cuda") == CUBLAS_GEMMS
    assert gemm_options("auto", n - 1, "gpu") is None and gemm_options("auto", 1, "gpu") is None
    assert gemm_options("auto", 4 * n, "cpu") is None and gemm_options("auto", 4 * n, "tpu") is None
    assert gemm_options("on", 1, "cpu") == CUBLAS_GEMMS and gemm_options("off", 4 * n, "gpu") is None
    assert gemm_options("auto", 4 * n) is (CUBLAS_GEMMS if jax.default_backend() == "gpu" else None)
    with pytest.raises(ValueError, match="'yes'"):
        gemm_options("yes", n, "gpu")


def test_worlds_split_over_four_simulated_devices_match_one(tmp_path):
    """`jit_over_devices` shards the worlds (issue 10's sharded evaluation); results equal one device's."""
    import os
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    script = tmp_path / "sharded.py"
    script.write_text(SHARDED_SCRIPT)
    proc = subprocess.run([sys.executable, str(script), str(root)], capture_output=True, text=True, cwd=root,
                          env=dict(os.environ, JAX_PLATFORMS="cpu"), timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    import json
    out = json.loads([l for l in proc.stdout.splitlines() if l.startswith("RESULT")][-1][len("RESULT"):])
    one, four = out["1"], out["4"]
    assert one["devices"] == 1 and four["devices"] == 4
    assert one["length"] == four["length"] == [12] * 8
    np.testing.assert_allclose(four["proprio"], one["proprio"], atol=1e-5)
    np.testing.assert_allclose(four["progress"], one["progress"], atol=1e-6)
    moved = np.abs(np.asarray(one["proprio"]) - np.asarray(one["proprio0"])).max()
    assert moved > 1e-3  # the arms really moved, so the comparison covers the physics


def test_video_colours_frames_and_codec_fallback(tmp_path, monkeypatch):
    """A red top camera and a blue bottom-right pixel block come back in those colours (RGB in, OpenCV's BGR
    handled), one video frame per step; a build without MP4 encoders writes a Motion-JPEG .avi; a build with
    none fails with VideoError and leaves no temporary file."""
    import cv2
    t = 5
    red = np.zeros((t, 24, 32, 3), np.uint8)
    red[..., 0] = 255
    blue = np.zeros((t, 24, 32, 3), np.uint8)
    blue[..., 2] = 255
    frames = {"cam_a": red, "cam_b": blue}

    def read(path):
        cap = cv2.VideoCapture(str(path))
        out = []
        while True:
            ok, img = cap.read()
            if not ok:
                return np.stack(out)
            out.append(img[..., ::-1])   # BGR -> RGB

    path = ev.write_video(tmp_path / "v.mp4", frames, "pick it up", fps=10)
    video = read(path)
    assert path.suffix == ".mp4" and video.shape[0] == t
    scale = 240 // 24
    left, right = video[0, 40:, : 32 * scale], video[0, 40:200, 32 * scale:]
    assert np.all(np.abs(np.median(left.reshape(-1, 3), 0) - [255, 0, 0]) < 30)
    assert np.all(np.abs(np.median(right.reshape(-1, 3), 0) - [0, 0, 255]) < 30)
    monkeypatch.setattr(ev, "VIDEO_CODECS", (("ZZZZ", ".mp4"), ("MJPG", ".avi")))
    path = ev.write_video(tmp_path / "w.mp4", frames, fps=10)
    assert path == tmp_path / "w.avi" and read(path).shape[0] == t
    monkeypatch.setattr(ev, "VIDEO_CODECS", (("ZZZZ", ".mp4"),))
    with pytest.raises(ev.VideoError, match="none of the video codecs"):
        ev.write_video(tmp_path / "x.mp4", frames, fps=10)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4", "w.avi"]
    with pytest.raises(ValueError, match="no frames"):
        ev.write_video(tmp_path / "y.mp4", {"cam_a": red[:0]})
