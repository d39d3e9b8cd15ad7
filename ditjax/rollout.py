"""Closed-loop evaluation: render, tokenize, denoise, ensemble and step physics as one `lax.scan`.

`rollout` runs a batch of worlds (one key each) for `steps` control steps. The policy is queried every
`query_every` steps on the whole batch at once, with a key per world (`policy.sample` takes [B, 2] keys), so
an episode's reset and sampling noise come from its own key whatever batch it runs in. Between queries the
executed action comes from either the newest chunk (`ensemble="none"`, chunked execution) or ACT's temporal
ensembling (`ensemble="exp"`).

Temporal ensembling (Zhao et al. 2023, ACT sec. 3.3): the action for time tau averages every chunk that
covers tau, weighted exp(-m * i) with i = 0 for the oldest chunk. Chunks are issued every q steps, so a
chunk issued at time s has weight proportional to exp(-m * s / q) whatever the oldest one is (the common
factor cancels in the normalisation). The weighted means can therefore be accumulated per future offset in
an [H, A] buffer: each new chunk is added with weight 1, and every elapsed step shifts the buffer by one and
multiplies the older chunks' weights by exp(m / q) (kept as log weights, so any m stays finite). This is
O(H * A) state per world instead of ACT's O(H^2 * A) table.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from ditjax.data.normalize import normalize, unnormalize
from ditjax.policy import PolicyConfig, inference_params

ENSEMBLES = ("exp", "none")

# XLA compiler options for a rollout (or any large-batch sampling program) on a GPU: no Triton GEMM fusions.
# XLA's Triton GEMM pass runs before its cuBLAS GEMM pass and wraps each dot, with its bias add, in a fusion, so
# the cuBLAS pass never sees the MLP's `dot -> bias -> tanh-GELU` and the GELU stays a separate read and write
# of the [worlds x 100, 2048] hidden. Without the fusions cuBLAS takes the GELU as a BIAS_GELU epilogue. H100,
# 2026-12-25, `dit_release`, 3 cameras: one 1,024-world query 185.3 -> 165.7 ms; the whole 1,024-world rollout
# 4,927 -> 5,398 env steps/s at q = 1 and 34,927 -> 37,473 at q = 10 (MJX physics alone 5.01 -> 5.20 ms a
# step); `policy.sample` at batch 64 18.17 -> 17.02 ms, at batch 1 5.97 -> 7.80 ms (Triton's fusions suit
# small GEMMs). CPU and other backends ignore the option.
CUBLAS_GEMMS = {"xla_gpu_enable_triton_gemm": False}
# `gemm_options("auto", worlds)` takes CUBLAS_GEMMS from this many worlds per device (measured faster at 64 and
# 1,024, slower at 1; the crossing between 1 and 64 is not measured)
CUBLAS_MIN_WORLDS = 64
GEMM_MODES = ("auto", "on", "off")


def gemm_options(mode: str, worlds_per_device: int, platform: str | None = None) -> dict | None:
    """The compiler options of a rollout program over `worlds_per_device` worlds on each device: `"on"` gives
    `CUBLAS_GEMMS`, `"off"` None (XLA's default), `"auto"` CUBLAS_GEMMS on a GPU with at least
    `CUBLAS_MIN_WORLDS` worlds per device, else None. `platform` defaults to JAX's default backend."""
    if mode not in GEMM_MODES:
        raise ValueError(f"GEMM mode {mode!r}: expected one of {GEMM_MODES}")
    if mode == "auto":
        platform = jax.default_backend() if platform is None else platform
        mode = "on" if platform in ("gpu", "cuda", "rocm") and worlds_per_device >= CUBLAS_MIN_WORLDS else "off"
    return CUBLAS_GEMMS if mode == "on" else None


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Ensemble:
    """Running temporal-ensembling buffer of one world, per future offset j = 0..H-1: the weighted mean of the
    chunks' predictions for time now + j, and the log of their total weight (-inf where no chunk covers it).
    Log weights keep any m exact: the oldest chunk's weight relative to the newest, exp(m * (H - 1) / q),
    passes float32's range at m * (H - 1) / q > 88 (m = 0.9 at H = 100), where plain sums turn to inf/NaN."""
    mean_HA: jax.Array     # weighted mean of the predicted actions for time now + j
    logw_H: jax.Array      # log of the sum of their weights


def ensemble_init(chunk: int, action_dim: int) -> Ensemble:
    return Ensemble(mean_HA=jnp.zeros((chunk, action_dim), jnp.float32),
                    logw_H=jnp.full((chunk,), -jnp.inf, jnp.float32))


def ensemble_add(ens: Ensemble, chunk_HA) -> Ensemble:
    """Add a chunk predicted now (its entry j is the action for now + j) with relative weight 1."""
    logw = jnp.logaddexp(ens.logw_H, 0.0)
    share = jnp.exp(-logw)[:, None]  # the new chunk's share of the total weight at each offset
    return Ensemble(ens.mean_HA + share * (chunk_HA.astype(jnp.float32) - ens.mean_HA), logw)


def ensemble_action(ens: Ensemble):
    """The ensembled action for now (0 where no chunk covers now)."""
    return ens.mean_HA[0]


def ensemble_advance(ens: Ensemble, m: float) -> Ensemble:
    """Move one step forward: drop offset 0, shift, and raise older chunks' relative weight by exp(m).

    Pass m / query_every when chunks arrive every query_every steps (see the module docstring).
    """
    mean = jnp.concatenate([ens.mean_HA[1:], jnp.zeros_like(ens.mean_HA[:1])])
    logw = jnp.concatenate([ens.logw_H[1:] + m, jnp.full((1,), -jnp.inf, jnp.float32)])
    return Ensemble(mean, logw)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Carry:
    env_state: Any
    ens: Ensemble          # batched over worlds
    chunk_BHA: jax.Array   # newest un-normalised chunk (for chunked execution)
    since_query: jax.Array # int32[]: steps since the newest chunk was predicted
    done_B: jax.Array
    success_B: jax.Array
    progress_B: jax.Array
    length_B: jax.Array
    success_step_B: jax.Array  # int32[B]: steps taken when success last changed; -1 while it is 0
    diverged_B: jax.Array
    key: jax.Array         # [B, 2]: each world's policy key (its sampling noise depends on nothing else)


def _where_tree(mask_B, new, old):
    def pick(n, o):
        m = mask_B.reshape(mask_B.shape + (1,) * (n.ndim - mask_B.ndim))
        return jnp.where(m, n, o)
    return jax.tree_util.tree_map(pick, new, old)


def rollout(policy, params, env, keys, *, steps: int | None = None, query_every: int = 1, ensemble: str = "exp",
            ensemble_m: float = 0.01, stats: dict | None = None, goal_table=None, frames: int = 0,
            sample_steps: int | None = None, sample_options: dict | None = None):
    """Run `len(keys)` episodes of `env` under `policy`; returns a dict of per-episode results.

    stats: {"proprio": NormStats, "actions": NormStats} from the checkpoint (None: identity).
    goal_table: f32[n_instructions, G] instruction embeddings, indexed by `state.info["instruction"]`.
    frames: record the first `frames` worlds, returned as "frames": {"images": {cam: u8[T, F, H, W, 3]},
        "proprio": f32[T, F, P], "action": f32[T, F, A]} (observation before, and action executed at, each step).
    Results: success f32[B] (kept from the step an episode ends), progress f32[B] (max over the episode),
    length int32[B], success_step int32[B] (time to success: the control steps taken when the success an
    episode ends with was reached, i.e. when it last changed; 0 at reset, -1 without success), stage f32[B]
    (the highest reward level reached, `env.stages` names them), instruction int32[B] (the episode's index
    into `env.instructions`), diverged bool[B] (its success, progress and stage are 0), and "frames" if asked.
    sample_options: extra keywords for every `policy.sample` call (e.g. {"fused": True}, a speed option).
    """
    if ensemble not in ENSEMBLES:
        raise ValueError(f"ensemble={ensemble!r}: expected one of {ENSEMBLES}")
    if query_every < 1:
        raise ValueError(f"query_every={query_every}: must be >= 1")
    cfg = policy.cfg
    if query_every > cfg.chunk:
        raise ValueError(f"query_every={query_every} exceeds the policy's chunk of {cfg.chunk} actions")
    steps = env.horizon if steps is None else steps
    if isinstance(cfg, PolicyConfig):  # bf16 copies made once, not at every query inside the scan
        params = inference_params(cfg, params)
    n = keys.shape[0]
    k_reset, k_pol = jax.vmap(lambda k: jax.random.split(k, 2))(keys).transpose(1, 0, 2)
    state0 = jax.vmap(env.reset)(k_reset)

    def observe(state):
        obs = {"images": {c: state.obs["images"][c] for c in cfg.cameras}, "proprio": state.obs["proprio"],
               "step": state.info["step"]}  # policies ignore it; replay/scripted test policies use it
        if stats is not None:
            obs["proprio"] = normalize(stats["proprio"], obs["proprio"])
        if cfg.goal_dim:
            if goal_table is None:
                raise ValueError("this policy is language-conditioned (goal_dim set): pass goal_table")
            obs["goal"] = jnp.asarray(goal_table)[state.info["instruction"]]
        return obs

    def query(carry: Carry, t):
        key = jax.vmap(jax.random.fold_in, in_axes=(0, None))(carry.key, t)  # a key per world (see `rollout`)
        # Steps run without cameras; the worlds are rendered only here, when the policy looks.
        env_state = jax.vmap(env.observe)(carry.env_state)
        carry = dataclasses.replace(carry, env_state=env_state)
        chunk = policy.sample(params, observe(env_state), key, steps=sample_steps, **(sample_options or {}))
        if stats is not None:
            chunk = unnormalize(stats["actions"], chunk)
        ens = jax.vmap(ensemble_add)(carry.ens, chunk) if ensemble == "exp" else carry.ens
        return dataclasses.replace(carry, ens=ens, chunk_BHA=chunk.astype(jnp.float32),
                                   since_query=jnp.zeros((), jnp.int32))

    def body(carry: Carry, t):
        carry = jax.lax.cond(t % query_every == 0, query, lambda c, _: c, carry, t)
        if ensemble == "exp":
            action = jax.vmap(ensemble_action)(carry.ens)
        else:
            action = carry.chunk_BHA[:, carry.since_query]
        new_state = jax.vmap(lambda st, a: env.step(st, a, render=False))(carry.env_state, action)
        live = ~carry.done_B
        env_state = _where_tree(live, new_state, carry.env_state)
        success = jnp.where(live, new_state.success, carry.success_B)
        progress = jnp.where(live, jnp.maximum(carry.progress_B, new_state.metrics["progress"]), carry.progress_B)
        diverged = carry.diverged_B | (live & new_state.info["diverged"])
        progress = jnp.where(diverged, 0.0, progress)  # like success and stage: a diverged world's is void
        length = carry.length_B + live.astype(jnp.int32)
        # Steps taken when the success the episode holds now was reached, i.e. when it last changed (partial
        # credit: when the final level was reached, not the first credit); -1 without success (a world that
        # diverges after succeeding loses both).
        success_step = jnp.where(live & (success != carry.success_B), length, carry.success_step_B)
        success_step = jnp.where(success > 0, success_step, -1)
        done = carry.done_B | new_state.done
        ens = jax.vmap(lambda e: ensemble_advance(e, ensemble_m / query_every))(carry.ens) if ensemble == "exp" else carry.ens
        out = {}
        if frames:
            # At a query step the recorded worlds were just rendered for the policy: reuse those images.
            def fresh():
                return {c: carry.env_state.obs["images"][c][:frames] for c in env.cameras}

            def render():
                return jax.vmap(env.render_images)(jax.tree_util.tree_map(lambda x: x[:frames],
                                                                          carry.env_state.data))
            images = fresh() if query_every == 1 else jax.lax.cond(t % query_every == 0, fresh, render)
            out = {"images": images,
                   "proprio": carry.env_state.obs["proprio"][:frames], "action": action[:frames]}
        carry = Carry(env_state, ens, carry.chunk_BHA, carry.since_query + 1, done, success, progress, length,
                      success_step, diverged, carry.key)
        return carry, out

    carry0 = Carry(
        env_state=state0,
        ens=jax.vmap(lambda _: ensemble_init(cfg.chunk, cfg.action_dim))(jnp.arange(n)),
        chunk_BHA=jnp.zeros((n, cfg.chunk, cfg.action_dim), jnp.float32),
        since_query=jnp.zeros((), jnp.int32),
        done_B=jnp.zeros((n,), bool), success_B=state0.success.astype(jnp.float32),
        progress_B=state0.metrics["progress"].astype(jnp.float32), length_B=jnp.zeros((n,), jnp.int32),
        success_step_B=jnp.where(state0.success > 0, 0, -1).astype(jnp.int32),
        diverged_B=state0.info["diverged"], key=k_pol)
    carry, recorded = jax.lax.scan(body, carry0, jnp.arange(steps))
    result = {"success": carry.success_B, "progress": carry.progress_B, "length": carry.length_B,
              "success_step": carry.success_step_B, "stage": carry.env_state.metrics["stage"],
              "instruction": state0.info["instruction"].astype(jnp.int32), "diverged": carry.diverged_B}
    if frames:
        result["frames"] = recorded
    return result


def rollout_seeds(policy, params_stack, env, keys, *, stats_stack=None, **kwargs):
    """`rollout` vmapped over a stack of parameter sets (several training seeds of one config).

    params_stack: params with a leading seed axis S; stats_stack: statistics with the same leading axis (or
    None); keys: [B, 2] (the same episodes for every seed) or [S, B, 2]. Every result gains a leading S axis,
    and one compilation serves all seeds.
    """
    n_seeds = jax.tree_util.tree_leaves(params_stack)[0].shape[0]
    keys_SB = keys if keys.ndim == 3 else jnp.broadcast_to(keys, (n_seeds,) + keys.shape)
    if stats_stack is None:
        return jax.vmap(lambda p, k: rollout(policy, p, env, k, **kwargs))(params_stack, keys_SB)
    return jax.vmap(lambda p, s, k: rollout(policy, p, env, k, stats=s, **kwargs))(params_stack, stats_stack, keys_SB)


def jit_over_devices(fn, n_args: int, *, keys_arg: int = -1, devices=None, compiler_options: dict | None = None):
    """`jax.jit(fn)` with the worlds split across devices: argument `keys_arg` (the per-world keys, worlds on
    its leading axis, which must divide by the device count) is sharded, every other argument replicated.

    Worlds never interact, so XLA partitions the whole rollout (physics, rendering, policy) by world with no
    communication until the results are gathered. One device: a plain `jax.jit`. `compiler_options` (XLA
    debug options, e.g. `CUBLAS_GEMMS`) apply to this program only.
    """
    devices = jax.local_devices() if devices is None else list(devices)
    if len(devices) == 1:
        return jax.jit(fn, compiler_options=compiler_options)
    mesh = Mesh(np.asarray(devices), ("worlds",))
    shardings = [NamedSharding(mesh, P())] * n_args
    shardings[keys_arg] = NamedSharding(mesh, P("worlds"))
    return jax.jit(fn, in_shardings=tuple(shardings), compiler_options=compiler_options)
