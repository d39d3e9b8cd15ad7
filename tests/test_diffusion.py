"""Cosine schedule, forward process, masked loss and DDIM against their closed forms (diffusers semantics)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ditjax import diffusion


@pytest.fixture(scope="module")
def sched():
    return diffusion.cosine_schedule(100)


def _alpha_bar(s):
    return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2


@pytest.mark.parametrize("T", [100, 1000])
def test_cosine_schedule_matches_closed_form(T):
    s = diffusion.cosine_schedule(T)
    want = np.array([min(1 - _alpha_bar((i + 1) / T) / _alpha_bar(i / T), 0.999) for i in range(T)])
    np.testing.assert_allclose(np.asarray(s.betas), want, rtol=1e-6, atol=1e-9)
    assert float(s.betas[-1]) == pytest.approx(0.999)      # alpha_bar(1) = 0, so the last beta is clipped
    assert np.all(np.asarray(s.betas) <= np.float32(0.999))
    np.testing.assert_allclose(np.asarray(s.alphas), 1 - want, rtol=1e-6, atol=1e-7)  # float32 1 - beta
    np.testing.assert_allclose(np.asarray(s.alphas_cumprod), np.cumprod(1 - want), rtol=1e-5, atol=1e-9)
    # away from the clipped end the product telescopes back to alpha_bar(t+1) / alpha_bar(0)
    i = T // 2
    assert float(s.alphas_cumprod[i]) == pytest.approx(_alpha_bar((i + 1) / T) / _alpha_bar(0), rel=1e-5)
    assert np.all(np.diff(np.asarray(s.alphas_cumprod)) < 0)
    assert s.betas.dtype == jnp.float32 and s.num_timesteps == T


def test_schedule_is_a_pytree(sched):
    leaves = jax.tree_util.tree_leaves(sched)
    assert len(leaves) == 3
    doubled = jax.jit(lambda s: jax.tree_util.tree_map(lambda x: 2 * x, s))(sched)
    assert isinstance(doubled, diffusion.Schedule)
    np.testing.assert_allclose(np.asarray(doubled.betas), 2 * np.asarray(sched.betas))


def test_ddim_timesteps_leading_spacing():
    assert diffusion.ddim_timesteps(100, 10).tolist() == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert diffusion.ddim_timesteps(100, 8).tolist() == [84, 72, 60, 48, 36, 24, 12, 0]   # the release's 8 steps
    assert diffusion.ddim_timesteps(100, 100).tolist() == list(range(99, -1, -1))
    with pytest.raises(ValueError, match="steps must be in"):
        diffusion.ddim_timesteps(100, 101)
    with pytest.raises(ValueError, match="steps must be in"):
        diffusion.ddim_timesteps(100, 0)


def test_q_sample_formula(sched):
    rng = np.random.default_rng(0)
    x0, noise = rng.normal(size=(3, 5, 2)).astype(np.float32), rng.normal(size=(3, 5, 2)).astype(np.float32)
    t = np.array([0, 42, 99])
    ab = np.asarray(sched.alphas_cumprod)[t][:, None, None]
    want = np.sqrt(ab) * x0 + np.sqrt(1 - ab) * noise
    for fn in (diffusion.q_sample, jax.jit(diffusion.q_sample)):
        np.testing.assert_allclose(np.asarray(fn(sched, x0, t, noise)), want, rtol=1e-5, atol=1e-6)


def test_masked_mse_ignores_padding_and_normalises_by_valid_elements():
    rng = np.random.default_rng(1)
    target = rng.normal(size=(2, 6, 3)).astype(np.float32)
    pred = target + 1.0                                     # error 1 everywhere -> mse 1 on any valid subset
    mask = np.array([[1, 1, 1, 0, 0, 0], [1, 1, 1, 1, 1, 0]], np.float32)
    assert float(diffusion.masked_mse(pred, target, mask)) == pytest.approx(1.0)
    junk = pred.copy()
    junk[mask == 0] = 1e6                                   # padded predictions must not matter
    assert float(diffusion.masked_mse(junk, target, mask)) == pytest.approx(1.0)
    sq = (rng.normal(size=pred.shape) ** 2).astype(np.float32)
    manual = (sq * mask[..., None]).sum() / (mask.sum() * 3)
    got = jax.jit(diffusion.masked_mse)(target + np.sqrt(sq), target, mask.astype(bool))
    assert float(got) == pytest.approx(float(manual), rel=1e-5)
    assert float(diffusion.masked_mse(pred, target, np.zeros_like(mask))) == 0.0


def _np_ddim_step(ac, x_t, eps, t, t_prev):
    """diffusers DDIMScheduler.step with eta=0, epsilon prediction, clip_sample=True, set_alpha_to_one=True."""
    a_t = ac[t]
    a_prev = ac[t_prev] if t_prev >= 0 else 1.0
    x0 = (x_t - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t)
    x0 = np.clip(x0, -1.0, 1.0)
    return np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev - 0.0 ** 2) * eps


@pytest.mark.parametrize("t,t_prev", [(90, 80), (10, 0), (0, -10), (99, 87)])
def test_ddim_step_matches_hand_computation(sched, t, t_prev):
    rng = np.random.default_rng(t)
    x_t = (2 * rng.normal(size=(2, 4, 3))).astype(np.float32)   # large enough that clipping is exercised
    eps = rng.normal(size=x_t.shape).astype(np.float32)
    want = _np_ddim_step(np.asarray(sched.alphas_cumprod, np.float64), x_t, eps, t, t_prev)
    got = diffusion.ddim_step(sched, x_t, eps, t, t_prev)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5)
    got_jit = jax.jit(diffusion.ddim_step)(sched, x_t, eps, jnp.int32(t), jnp.int32(t_prev))
    np.testing.assert_allclose(np.asarray(got_jit), np.asarray(got), rtol=1e-6, atol=1e-6)


def test_last_ddim_step_with_true_noise_recovers_x0(sched):
    rng = np.random.default_rng(2)
    x0 = rng.uniform(-0.9, 0.9, size=(2, 5, 3)).astype(np.float32)
    eps = rng.normal(size=x0.shape).astype(np.float32)
    x_t = diffusion.q_sample(sched, x0, jnp.full((2,), 30), eps)
    np.testing.assert_allclose(np.asarray(diffusion.ddim_step(sched, x_t, eps, 30, -1)), x0, atol=1e-5)


def _oracle(sched, x0):
    """The exact noise predictor for a single data point x0."""
    def eps_fn(x, t_B, key):
        ab = sched.alphas_cumprod[t_B][:, None, None]
        return (x - jnp.sqrt(ab) * x0) / jnp.sqrt(1 - ab)
    return eps_fn


def test_ddim_sample_is_deterministic_and_matches_a_python_loop(sched):
    x0 = jnp.asarray(np.random.default_rng(3).uniform(-0.8, 0.8, size=(2, 5, 3)), jnp.float32)
    x_T = jax.random.normal(jax.random.PRNGKey(0), x0.shape)

    def nudged(x, t_B, key):  # a deliberately imperfect model, so every step matters
        return _oracle(sched, x0)(x, t_B, key) + 0.1 * jnp.sin(3.0 * x)

    sample = jax.jit(lambda x, k: diffusion.ddim_sample(nudged, sched, x, k, steps=10))
    a, b = sample(x_T, jax.random.PRNGKey(1)), sample(x_T, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    x = x_T
    ts = diffusion.ddim_timesteps(100, 10)
    for t in ts:
        x = diffusion.ddim_step(sched, x, nudged(x, jnp.full((2,), t), None), int(t), int(t) - 10)
    np.testing.assert_allclose(np.asarray(a), np.asarray(x), rtol=1e-5, atol=1e-5)
    eager = diffusion.ddim_sample(nudged, sched, x_T, jax.random.PRNGKey(1), steps=10)
    np.testing.assert_allclose(np.asarray(eager), np.asarray(a), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("steps", [1, 8, 10])
def test_ddim_sample_with_oracle_returns_the_data_point(sched, steps):
    x0 = jnp.asarray(np.random.default_rng(4).uniform(-0.9, 0.9, size=(3, 4, 2)), jnp.float32)
    x_T = jax.random.normal(jax.random.PRNGKey(5), x0.shape)
    got = diffusion.ddim_sample(_oracle(sched, x0), sched, x_T, jax.random.PRNGKey(0), steps=steps)
    np.testing.assert_allclose(np.asarray(got), np.asarray(x0), atol=1e-4)
