"""Diffusion Policy, CNN variant (Chi et al. 2023): a conditional 1-D temporal U-Net noise network.

Layout follows `ConditionalUnet1D` of real-stanford/diffusion_policy: for each level a pair of conditional
residual blocks (Conv1d -> GroupNorm(8) -> Mish, twice, FiLM scale and bias from the global condition between
them) then a stride-2 conv downsample (none at the deepest level); two residual blocks in the middle; on the
way up the skip is concatenated, two residual blocks, transposed-conv upsample; then Conv1dBlock + 1x1 conv.
The global condition is [diffusion-step embedding (sinusoidal + Linear-Mish-Linear) ; observation features].
Activations are [B, T, C] (time-major, channels last), so 1-D conv weights are [k, c_in, c_out].
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ditjax import diffusion, nn, policy
from ditjax.baselines import obs as obs_lib
from ditjax.policy import Policy

GROUPS = 8  # DP's n_groups


# ----------------------------------------------------------------------------------------------- 1-D layers

def conv1d_init(key, kernel: int, c_in: int, c_out: int) -> nn.Params:
    """PyTorch-default initialised Conv1d: w [k, c_in, c_out], b [c_out]."""
    kw, kb = jax.random.split(key)
    fan_in = kernel * c_in
    return {"w": nn.torch_uniform(kw, (kernel, c_in, c_out), fan_in), "b": nn.torch_uniform(kb, (c_out,), fan_in)}


def conv1d(params: nn.Params, x_BTC, *, stride: int = 1, padding: int | None = None):
    """1-D convolution over time; padding defaults to k // 2 (DP's 'same' padding for odd kernels)."""
    k = params["w"].shape[0]
    p = k // 2 if padding is None else padding
    y = jax.lax.conv_general_dilated(x_BTC, params["w"].astype(x_BTC.dtype), window_strides=(stride,),
                                     padding=((p, p),), dimension_numbers=("NWC", "WIO", "NWC"))
    return y + params["b"].astype(x_BTC.dtype)


def conv_transpose1d_init(key, kernel: int, c_in: int, c_out: int) -> nn.Params:
    """ConvTranspose1d params, w [k, c_in, c_out]; PyTorch computes its fan-in from the output channels."""
    kw, kb = jax.random.split(key)
    fan_in = kernel * c_out
    return {"w": nn.torch_uniform(kw, (kernel, c_in, c_out), fan_in), "b": nn.torch_uniform(kb, (c_out,), fan_in)}


def conv_transpose1d(params: nn.Params, x_BTC, *, stride: int = 2, padding: int = 1):
    """PyTorch ConvTranspose1d semantics: y[i*stride - padding + j] += x[i] w[j]; length (T-1)*s - 2p + k."""
    k = params["w"].shape[0]
    # A transposed conv is a stride-1 correlation of the stride-dilated input with the flipped kernel.
    y = jax.lax.conv_general_dilated(x_BTC, params["w"][::-1].astype(x_BTC.dtype), window_strides=(1,),
                                     padding=((k - 1 - padding, k - 1 - padding),), lhs_dilation=(stride,),
                                     dimension_numbers=("NWC", "WIO", "NWC"))
    return y + params["b"].astype(x_BTC.dtype)


def mish(x):
    return x * jnp.tanh(jax.nn.softplus(x))


def group_norm1d(params: nn.Params, x_BTC, *, groups: int = GROUPS):
    return nn.group_norm(params, x_BTC[:, None], groups=groups)[:, 0]


def step_embedding(t_B, dim: int):
    """DP's SinusoidalPosEmb: [sin(t f), cos(t f)] with f = exp(-log(1e4) * i / (dim/2 - 1))."""
    half = dim // 2
    freq = jnp.exp(-math.log(10000.0) * jnp.arange(half, dtype=jnp.float32) / (half - 1))
    arg = t_B.astype(jnp.float32)[:, None] * freq[None]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


# ----------------------------------------------------------------------------------------------- blocks

def conv_block_init(key, c_in: int, c_out: int, kernel: int) -> nn.Params:
    return {"conv": conv1d_init(key, kernel, c_in, c_out), "gn": nn.group_norm_init(c_out)}


def conv_block(params: nn.Params, x_BTC):
    """Conv1d -> GroupNorm -> Mish."""
    return mish(group_norm1d(params["gn"], conv1d(params["conv"], x_BTC)))


def res_block_init(key, c_in: int, c_out: int, cond_dim: int, kernel: int) -> nn.Params:
    if c_out % GROUPS:
        raise ValueError(f"dp_unet: U-Net width {c_out} must be divisible by GroupNorm's {GROUPS} groups")
    k1, k2, kf, kr = jax.random.split(key, 4)
    params = {"block1": conv_block_init(k1, c_in, c_out, kernel),
              "block2": conv_block_init(k2, c_out, c_out, kernel),
              "film": nn.dense_init(kf, cond_dim, 2 * c_out, init="torch")}
    if c_in != c_out:
        params["residual"] = conv1d_init(kr, 1, c_in, c_out)
    return params


def res_block(params: nn.Params, x_BTC, cond_BG):
    """Conditional residual block: FiLM (per-channel scale and bias from Mish(cond)) after the first conv."""
    h = conv_block(params["block1"], x_BTC)
    film = nn.dense(params["film"], mish(cond_BG))
    c = h.shape[-1]
    scale, bias = film[:, None, :c], film[:, None, c:]
    h = conv_block(params["block2"], scale * h + bias)
    skip = conv1d(params["residual"], x_BTC) if "residual" in params else x_BTC
    return h + skip


# ----------------------------------------------------------------------------------------------- U-Net

def init(key, *, action_dim: int, global_cond_dim: int, dims=(256, 512, 1024), kernel: int = 5,
         step_dim: int = 128) -> nn.Params:
    """Conditional U-Net params; `dims` are the widths of the levels (DP's down_dims)."""
    if kernel % 2 == 0:
        raise ValueError(f"dp_unet: kernel size must be odd to keep the chunk length, got {kernel}")
    if len(dims) < 1:
        raise ValueError("dp_unet: need at least one U-Net level in unet_dims")
    keys = iter(jax.random.split(key, 4 * len(dims) + 8))
    cond_dim = step_dim + global_cond_dim
    all_dims = [action_dim, *dims]
    in_out = list(zip(all_dims[:-1], all_dims[1:]))
    params = {"step_encoder": {"fc1": nn.dense_init(next(keys), step_dim, 4 * step_dim, init="torch"),
                               "fc2": nn.dense_init(next(keys), 4 * step_dim, step_dim, init="torch")}}
    down = []
    for i, (d_in, d_out) in enumerate(in_out):
        level = {"res1": res_block_init(next(keys), d_in, d_out, cond_dim, kernel),
                 "res2": res_block_init(next(keys), d_out, d_out, cond_dim, kernel)}
        if i < len(in_out) - 1:
            level["downsample"] = conv1d_init(next(keys), 3, d_out, d_out)
        down.append(level)
    params["down"] = down
    params["mid"] = [res_block_init(next(keys), dims[-1], dims[-1], cond_dim, kernel) for _ in range(2)]
    up = []
    for d_in, d_out in reversed(in_out[1:]):
        up.append({"res1": res_block_init(next(keys), 2 * d_out, d_in, cond_dim, kernel),
                   "res2": res_block_init(next(keys), d_in, d_in, cond_dim, kernel),
                   "upsample": conv_transpose1d_init(next(keys), 4, d_in, d_in)})
    params["up"] = up
    params["final"] = {"block": conv_block_init(next(keys), dims[0], dims[0], kernel),
                       "out": conv1d_init(next(keys), 1, dims[0], action_dim)}
    return params


def length_multiple(params: nn.Params) -> int:
    """The chunk length must be a multiple of this (one factor 2 per downsample)."""
    return 2 ** sum("downsample" in level for level in params["down"])


def apply(params: nn.Params, x_BTA, t_B, cond_BG):
    """Predicted noise [B, T, A] for noisy actions x [B, T, A] at integer diffusion steps t [B]."""
    b, t_len, _ = x_BTA.shape
    # Two stride-2 downsamples need T divisible by 4 (for the default 3 levels); pad the tail with zeros
    # and crop the output, so any chunk works (chunk=100 needs no padding: 100 -> 50 -> 25).
    mult = length_multiple(params)
    pad = -t_len % mult
    x = jnp.pad(x_BTA, ((0, 0), (0, pad), (0, 0))) if pad else x_BTA
    step_dim = params["step_encoder"]["fc1"]["w"].shape[0]
    temb = step_embedding(t_B, step_dim).astype(x.dtype)
    temb = nn.dense(params["step_encoder"]["fc2"], mish(nn.dense(params["step_encoder"]["fc1"], temb)))
    cond = jnp.concatenate([temb, cond_BG.astype(x.dtype)], axis=-1)

    skips = []
    for level in params["down"]:
        x = res_block(level["res2"], res_block(level["res1"], x, cond), cond)
        skips.append(x)
        if "downsample" in level:
            x = conv1d(level["downsample"], x, stride=2, padding=1)
    for block in params["mid"]:
        x = res_block(block, x, cond)
    for level in params["up"]:
        x = jnp.concatenate([x, skips.pop()], axis=-1)
        x = res_block(level["res2"], res_block(level["res1"], x, cond), cond)
        x = conv_transpose1d(level["upsample"], x, stride=2, padding=1)
    x = conv1d(params["final"]["out"], conv_block(params["final"]["block"], x))
    return x[:, :t_len]


# ----------------------------------------------------------------------------------------------- policy

def step_dim(cfg) -> int:
    # DP's image configs use diffusion_step_embed_dim=128; not a PolicyConfig field (yet).
    return int(getattr(cfg, "unet_step_dim", 128))


def global_cond_dim(cfg) -> int:
    """[per-camera 64-D keypoint features ; proprio ; goal?], DP's obs_as_global_cond vector."""
    return len(cfg.cameras) * obs_lib.DP_FEATURE_DIM + cfg.proprio_dim + (cfg.goal_dim or 0)


def check_config(cfg) -> None:
    obs_lib.check_config(cfg)
    dims = tuple(cfg.unet_dims)
    if not dims or any(not isinstance(c, int) or c < GROUPS or c % GROUPS for c in dims):
        raise ValueError(f"dp_unet: PolicyConfig.unet_dims={cfg.unet_dims} must be non-empty widths divisible by "
                         f"{GROUPS} (GroupNorm groups), e.g. (256, 512, 1024)")
    if cfg.unet_kernel < 1 or cfg.unet_kernel % 2 == 0:
        raise ValueError(f"dp_unet: PolicyConfig.unet_kernel must be a positive odd int, got {cfg.unet_kernel}")
    if step_dim(cfg) < 4 or step_dim(cfg) % 2:
        raise ValueError(f"dp_unet: the diffusion step embedding width must be even and >= 4, got {step_dim(cfg)}")


def policy_init(key, cfg) -> nn.Params:
    check_config(cfg)
    k_obs, k_net = jax.random.split(key)
    return {**obs_lib.dp_features_init(k_obs, cfg),
            "noise_net": init(k_net, action_dim=cfg.action_dim, global_cond_dim=global_cond_dim(cfg),
                              dims=tuple(cfg.unet_dims), kernel=cfg.unet_kernel, step_dim=step_dim(cfg))}


def global_cond(params, cfg, obs, dtype, *, key=None, train=False):
    """The U-Net's observation condition [B, global_cond_dim(cfg)]."""
    feats_BCF = obs_lib.dp_features(params, cfg, obs, dtype)
    parts = [feats_BCF.reshape(feats_BCF.shape[0], -1)]
    if cfg.proprio_dim:
        parts.append(obs_lib.proprio(cfg, obs, dtype, key=key, train=train))
    if cfg.goal_dim is not None:
        parts.append(obs["goal"].astype(dtype))
    return jnp.concatenate(parts, axis=-1)


def diffusion_policy(cfg, init_fn, condition, predict) -> Policy:
    """A Diffusion Policy variant behind the Policy interface: cosine DDPM training, DDIM sampling.

    condition(params, obs, dtype, *, key, train) -> the observation condition, computed once per call;
    predict(params, x_t, t_B, cond, *, key, train) -> the predicted noise [B, chunk, A].
    The caller checks its config first.
    """
    schedule = diffusion.cosine_schedule(cfg.train_timesteps)
    dtype = policy.compute_dtype(cfg)

    def loss_fn(params, batch, key, *, train: bool = True):
        mask = obs_lib.check_batch(cfg, batch)
        k_t, k_noise, k_cond, k_net = jax.random.split(key, 4)
        # Padded steps hold the last valid action (as the DiT policy): the convolutions / attention then never
        # read caller-chosen padding values, so masked steps get exactly zero gradient.
        actions = policy.hold_padding(batch["actions"].astype(jnp.float32), mask)
        t = jax.random.randint(k_t, (actions.shape[0],), 0, cfg.train_timesteps)
        noise = jax.random.normal(k_noise, actions.shape, jnp.float32)
        x_t = diffusion.q_sample(schedule, actions, t, noise)
        p = policy.inference_params(cfg, params)
        cond = condition(p, batch, dtype, key=k_cond, train=train)
        eps = predict(p, x_t.astype(dtype), t, cond, key=k_net, train=train)
        loss = diffusion.masked_mse(eps, noise, mask)
        return loss, {"loss": loss, "valid_fraction": mask.mean()}

    def sample_fn(params, obs, key, *, steps=None):
        n = policy.check_obs(cfg, obs, "obs")
        steps = cfg.sample_steps if steps is None else int(steps)
        p = policy.inference_params(cfg, params)
        cond = condition(p, obs, dtype, key=None, train=False)  # once per call, reused by every denoising step
        x_T, k_steps = diffusion.initial_noise(key, n, (cfg.chunk, cfg.action_dim))  # key: one, or one per row

        def eps_fn(x_t, t_B, _key):
            return predict(p, x_t.astype(dtype), t_B, cond, key=None, train=False).astype(jnp.float32)

        return diffusion.ddim_sample(eps_fn, schedule, x_T, k_steps, steps=steps)

    return Policy(cfg, lambda key: init_fn(key, cfg), loss_fn, sample_fn)


def make(cfg) -> Policy:
    """Diffusion Policy (U-Net) behind the Policy interface."""
    check_config(cfg)
    return diffusion_policy(
        cfg, policy_init,
        lambda p, obs, dtype, *, key, train: global_cond(p, cfg, obs, dtype, key=key, train=train),
        lambda p, x_t, t_B, cond, *, key, train: apply(p["noise_net"], x_t, t_B, cond))
