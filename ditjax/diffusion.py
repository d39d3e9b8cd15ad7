"""Cosine-schedule DDPM training and deterministic DDIM sampling, numerically matching the diffusers scheduler
the reference uses: `DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")`, stepped with eta=0.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Schedule:
    """Per-timestep noise schedule arrays, each float32[T]."""
    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array

    @property
    def num_timesteps(self) -> int:
        return int(self.betas.shape[0])


def cosine_schedule(num_timesteps: int = 100, *, max_beta: float = 0.999) -> Schedule:
    """Nichol & Dhariwal (2021) cosine schedule, as diffusers' `squaredcos_cap_v2` (betas_for_alpha_bar)."""
    if num_timesteps < 1:
        raise ValueError(f"cosine_schedule: num_timesteps must be >= 1, got {num_timesteps}")

    def alpha_bar(t):
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    # diffusers builds the betas in Python floats, then float32; alphas and the cumulative product are float32.
    betas = np.array([min(1 - alpha_bar((i + 1) / num_timesteps) / alpha_bar(i / num_timesteps), max_beta)
                      for i in range(num_timesteps)], dtype=np.float32)
    alphas = (np.float32(1.0) - betas).astype(np.float32)
    alphas_cumprod = np.cumprod(alphas, dtype=np.float32)
    return Schedule(jnp.asarray(betas), jnp.asarray(alphas), jnp.asarray(alphas_cumprod))


def _per_example(v_B, x):
    """Broadcast a per-example value [B] against x [B, ...]."""
    return v_B.reshape(v_B.shape + (1,) * (x.ndim - 1)).astype(x.dtype)


def q_sample(schedule: Schedule, x0, t_B, noise):
    """Forward process x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise (diffusers `add_noise`)."""
    abar = schedule.alphas_cumprod[t_B]
    return _per_example(jnp.sqrt(abar), x0) * x0 + _per_example(jnp.sqrt(1.0 - abar), x0) * noise


def masked_mse(pred_BTA, target_BTA, mask_BT):
    """Mean squared error over the valid (mask != 0) chunk steps only; zero if no step is valid.

    Normalised by the number of valid elements, so a padded tail neither adds to nor dilutes the loss.
    """
    mask = mask_BT.astype(jnp.float32)[..., None]
    sq = jnp.square(pred_BTA.astype(jnp.float32) - target_BTA.astype(jnp.float32))
    n_valid = mask.sum() * pred_BTA.shape[-1]
    return (sq * mask).sum() / jnp.maximum(n_valid, 1.0)


def ddim_timesteps(num_train_timesteps: int, num_steps: int) -> np.ndarray:
    """Descending DDIM timesteps, as diffusers `set_timesteps` with "leading" spacing and steps_offset=0."""
    if not 1 <= num_steps <= num_train_timesteps:
        raise ValueError(f"ddim_timesteps: steps must be in [1, {num_train_timesteps}] (the training "
                         f"timesteps), got {num_steps}; pass a smaller steps= to sample")
    ratio = num_train_timesteps // num_steps
    return (np.arange(0, num_steps) * ratio).round()[::-1].astype(np.int32)


def ddim_prev_timesteps(num_train_timesteps: int, num_steps: int) -> np.ndarray:
    """The timestep after each of `ddim_timesteps` (diffusers: t - T // K; the last one is negative)."""
    return (ddim_timesteps(num_train_timesteps, num_steps) - num_train_timesteps // num_steps).astype(np.int32)


def ddim_alpha_bars(schedule: Schedule, t, t_prev):
    """(alpha_bar at t, alpha_bar at t_prev), with alpha_bar = 1 where t_prev < 0 (set_alpha_to_one)."""
    abar = schedule.alphas_cumprod
    return abar[t], jnp.where(t_prev >= 0, abar[jnp.maximum(t_prev, 0)], 1.0)


def ddim_step(schedule: Schedule, x_t, eps, t, t_prev, *, clip: float | None = 1.0):
    """One deterministic (eta=0) DDIM update x_t -> x_{t_prev} from predicted noise `eps`.

    t, t_prev: scalar int timesteps (may be traced); a negative t_prev is the last step, with alpha_prev = 1
    (set_alpha_to_one). The predicted x0 is clipped to [-clip, clip] (clip_sample) but eps is not re-derived
    from it (diffusers' default use_clipped_model_output=False).
    """
    abar_t, abar_prev = ddim_alpha_bars(schedule, t, t_prev)
    x_t32, eps32 = x_t.astype(jnp.float32), eps.astype(jnp.float32)
    x0 = (x_t32 - jnp.sqrt(1.0 - abar_t) * eps32) / jnp.sqrt(abar_t)
    if clip is not None:
        x0 = jnp.clip(x0, -clip, clip)
    return (jnp.sqrt(abar_prev) * x0 + jnp.sqrt(1.0 - abar_prev) * eps32).astype(x_t.dtype)


def _per_row(key) -> bool:
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    return key.ndim == (1 if typed else 2)


def initial_noise(key, n: int, shape: tuple) -> tuple[jax.Array, jax.Array]:
    """(x_T ~ N(0, I) f32[n, *shape], a key for the sampler's steps).

    key: one key, or a key per row ([n, 2] raw, [n] typed): then row i's noise comes from key i alone, so an
    episode's sampling noise does not depend on which other rows share the batch (closed-loop rollouts pass a
    key per world). The steps' key is then row 0's; deterministic DDIM does not use it.
    """
    if _per_row(key):
        if key.shape[0] != n:
            raise ValueError(f"initial_noise: {key.shape[0]} keys for a batch of {n}")
        k_noise, k_steps = jax.vmap(jax.random.split, out_axes=1)(key)
        return jax.vmap(lambda k: jax.random.normal(k, shape, jnp.float32))(k_noise), k_steps[0]
    k_noise, k_steps = jax.random.split(key)
    return jax.random.normal(k_noise, (n,) + tuple(shape), jnp.float32), k_steps


def ddim_sample(eps_fn: Callable, schedule: Schedule, x_T, key, *, steps: int, clip: float | None = 1.0,
                per_step=None, unroll: int | bool = 1):
    """Run K DDIM steps from x_T as one `lax.scan` over descending timesteps with (x, key) as the carry.

    eps_fn(x_t, t_B int32[B], key) -> predicted noise like x_t; with `per_step` (a pytree whose leaves have a
    leading axis K, in the order of `ddim_timesteps`), eps_fn(x_t, t_B, key, per_step[k]) at step k.
    unroll: passed to `lax.scan` (True: a straight-line program, no device loop). Returns x_0.
    """
    T = schedule.num_timesteps
    ts, ts_prev = ddim_timesteps(T, steps), ddim_prev_timesteps(T, steps)
    batch = x_T.shape[0]

    def body(carry, xs):
        x, k = carry
        k, k_step = jax.random.split(k)
        t, t_prev, extra = xs
        t_B = jnp.full((batch,), t, jnp.int32)
        eps = eps_fn(x, t_B, k_step) if per_step is None else eps_fn(x, t_B, k_step, extra)
        return (ddim_step(schedule, x, eps, t, t_prev, clip=clip), k), None

    xs = (jnp.asarray(ts), jnp.asarray(ts_prev, jnp.int32), per_step)
    (x0, _), _ = jax.lax.scan(body, (x_T, key), xs, unroll=unroll)
    return x0
