"""Scripted experts: each solves its task on >= 95% of 200 random seeds, in one batched rollout."""

import numpy as np
import pytest

import envs
from envs import aloha
from tests.isolated import expert_rollout

ALOHA_TASKS = ("aloha_transfer_cube", "aloha_insertion")
SEEDS = 200
MIN_SUCCESS = 0.95


@pytest.fixture(scope="module", params=ALOHA_TASKS)
def rollout(request):
    env = envs.make(request.param, cameras=())
    traj, success = expert_rollout(request.param, SEEDS, seed=2024)  # in a child watched for the XLA:CPU hang
    return env, traj, success


def test_expert_success_rate(rollout):
    env, traj, success = rollout
    rate = float(success.mean())
    print(f"{env.name}: scripted expert success {rate:.3f} over {SEEDS} seeds "
          f"(failed seeds: {np.nonzero(success < 1)[0].tolist()})")
    assert not np.any(traj["diverged"]), "no expert episode may diverge"
    assert rate >= MIN_SUCCESS, f"{env.name} expert success {rate:.3f} < {MIN_SUCCESS}"


def test_expert_trajectories_are_valid_and_varied(rollout):
    env, traj, success = rollout
    acts, prop = traj["actions"], traj["proprio"]
    assert acts.shape == (SEEDS, env.horizon, env.action_dim) and prop.shape == (SEEDS, env.horizon, env.proprio_dim)
    assert np.all(np.isfinite(acts)) and np.all(np.isfinite(prop))
    grip = acts[..., [6, 13]]
    assert grip.min() >= 0.0 and grip.max() <= 1.0
    lo, hi = env.mj_model.jnt_range[:16].T
    arm = np.r_[0:6, 8:14]
    joints = acts[..., np.r_[0:6, 7:13]]
    assert np.all(joints >= lo[arm] - 1e-5) and np.all(joints <= hi[arm] + 1e-5)
    # Commands are smooth (no wrist flips): per-step joint target changes stay small.
    assert np.abs(np.diff(joints, axis=1)).max() < 0.25
    # Randomised timing and grasps: demonstrations differ beyond the initial object pose.
    right_grip = acts[:, :, 13]
    closing = (np.maximum.accumulate(right_grip, axis=1) > 0.9) & (right_grip < 0.5)
    first_close = np.argmax(closing, axis=1)
    assert np.all(closing.any(axis=1))
    assert np.unique(first_close).size > 10
    # The first action continues the start pose (no jump at t=0).
    np.testing.assert_allclose(acts[:, 0, np.r_[0:6, 7:13]], np.tile(aloha.START_ARM_POSE[np.r_[0:6, 8:14]], (SEEDS, 1)),
                               atol=0.05)
    # Progress is a dense signal in [0, 1] that reaches 1 on successful episodes.
    assert traj["progress"].min() >= 0 and traj["progress"].max() <= 1
    np.testing.assert_allclose(traj["progress"][success == 1, -1], 1.0)
