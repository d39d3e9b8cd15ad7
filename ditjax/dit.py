"""The DiT-Block noise network eps_theta(x_k, k, obs tokens): an observation encoder and an action decoder.

Structure and sizes follow `_DiTNoiseNet` in SudeepDasari/dit-policy (data4robotics/models/diffusion.py):
encoder of L post-norm self-attention blocks returning every layer's output; decoder of L blocks where block i
is conditioned on encoder layer i (adaLN-Zero by default, ablations in `dit_decoder`); sinusoidal time
embedding + SiLU MLP; action tokens = MLP(noisy chunk) + learned positions; adaLN final layer.

`cfg` is a `ditjax.PolicyConfig` (fields used: d_model, heads, ffn_dim, enc_layers, dec_layers, dropout,
obs_pos, decoder, time_dim, action_dim, chunk).

Param map, our path -> reference key (under `noise_net.`), where not the same name:
  dec_pos [chunk, d]                  -> dec_pos [chunk, 1, d]
  enc_pos [N, d] (obs_pos="learned")  -> none (the release adds a fixed sinusoidal table to queries/keys)
  time_net/fc1, time_net/fc2          -> time_net.out_net.0, time_net.out_net.2
                                         (time_net.w, a frozen frequency vector, is recomputed, not stored)
  ac_proj/fc1, ac_proj/fc2            -> ac_proj.0, ac_proj.2
  encoder/i/..., decoder/i/...        -> encoder.layers.i..., decoder.layers.i...
  .../self_attn/{q,k,v}               -> .../self_attn.in_proj_weight rows [0:d], [d:2d], [2d:3d] (transposed)
  .../self_attn/out                   -> .../self_attn.out_proj
  .../norm*/scale                     -> .../norm*.weight
  eps_out/adaLN_modulation            -> eps_out.adaLN_modulation.1 (output halves: shift, then scale)
  eps_out/linear                      -> eps_out.linear
Dense weights are [in, out] (torch's transposed).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ditjax import fused_decoder, nn
from ditjax.dit_decoder import (DECODERS, MODULATIONS, adaln_body, adaln_condition, adaln_modulation, block_apply,
                                block_init, post_norm_block, post_norm_block_init, split_keys)

OBS_POS = ("sinusoidal", "learned")


# ----------------------------------------------------------------------------------------------- time embedding

def time_frequencies(time_dim: int):
    """The reference's `_TimeNetwork.w`: exp(-i * ln(10000) / (half - 1)), i < half = time_dim / 2."""
    half = time_dim // 2
    return jnp.exp(-jnp.arange(half, dtype=jnp.float32) * (math.log(10000.0) / (half - 1)))


def time_features(t_B, time_dim: int):
    """Sinusoidal features [B, time_dim] = [cos(t w), sin(t w)], cos first as the reference."""
    x = t_B.astype(jnp.float32)[:, None] * time_frequencies(time_dim)[None]
    return jnp.concatenate([jnp.cos(x), jnp.sin(x)], axis=-1)


def time_embedding(params, t_B, time_dim: int, dtype=jnp.float32):
    """time_features -> Linear -> SiLU -> Linear (reference `_TimeNetwork`)."""
    feats = time_features(t_B, time_dim).astype(dtype)
    return nn.dense(params["fc2"], jax.nn.silu(nn.dense(params["fc1"], feats)))


# ----------------------------------------------------------------------------------------------- final layer

def final_layer_init(key, d: int, out_dim: int, *, zero: bool = True):
    km, kl = jax.random.split(key)
    # The reference's x * scale(c) + shift(c) has no "1 +", so zeroing the modulation as well would make every
    # gradient of this layer except the output bias exactly zero forever. We zero the output projection instead:
    # the network still outputs exactly 0 at init and all weights train. (The reference never calls
    # eps_out.reset_parameters(), so it runs with torch's default init; zero=False reproduces that.)
    return {"adaLN_modulation": nn.dense_init(km, d, 2 * d, init="torch"),
            "linear": nn.dense_init(kl, d, out_dim, init="zeros" if zero else "torch")}


def final_modulation(params, cond_BD):
    """(shift, scale) of the output head from its condition (any leading axes)."""
    return tuple(jnp.split(nn.dense(params["adaLN_modulation"], jax.nn.silu(cond_BD)), 2, axis=-1))


def final_apply(params, x_BTD, shift_BD, scale_BD):
    return nn.dense(params["linear"], x_BTD * scale_BD[:, None] + shift_BD[:, None])


def final_layer(params, x_BTD, cond_BD):
    """adaLN output head; like the reference it applies no LayerNorm before the modulation."""
    return final_apply(params, x_BTD, *final_modulation(params, cond_BD))


# ----------------------------------------------------------------------------------------------- network

def check_config(cfg) -> None:
    """Raise ValueError for network hyper-parameters that cannot work together."""
    if cfg.decoder not in DECODERS:
        raise ValueError(f"PolicyConfig.decoder={cfg.decoder!r} is unknown; expected one of {DECODERS}")
    if cfg.obs_pos not in OBS_POS:
        raise ValueError(f"PolicyConfig.obs_pos={cfg.obs_pos!r} is unknown; expected one of {OBS_POS}")
    if cfg.d_model % cfg.heads or cfg.d_model % 2:
        raise ValueError(f"PolicyConfig.d_model={cfg.d_model} must be even and divisible by heads={cfg.heads}")
    if cfg.enc_layers != cfg.dec_layers:
        raise ValueError(f"PolicyConfig: decoder block i conditions on encoder layer i, so dec_layers "
                         f"({cfg.dec_layers}) must equal enc_layers ({cfg.enc_layers})")
    if cfg.enc_layers < 1:
        raise ValueError(f"PolicyConfig.enc_layers must be >= 1, got {cfg.enc_layers}")
    if cfg.time_dim < 4 or cfg.time_dim % 2:
        raise ValueError(f"PolicyConfig.time_dim must be even and >= 4, got {cfg.time_dim}")


def init(key, cfg, n_obs_tokens: int):
    """Noise-network params for `n_obs_tokens` observation tokens of width cfg.d_model."""
    check_config(cfg)
    d, a = cfg.d_model, cfg.action_dim
    k_pos, k_enc_pos, k_time, k_ac, k_enc, k_dec, k_out = jax.random.split(key, 7)
    kt1, kt2 = jax.random.split(k_time)
    ka1, ka2 = jax.random.split(k_ac)
    # dec_pos is xavier_uniform_ on a [chunk, 1, d] tensor in the reference: torch's fans are (d, chunk * d).
    lim = math.sqrt(6.0 / (d + cfg.chunk * d))
    params = {
        "dec_pos": jax.random.uniform(k_pos, (cfg.chunk, d), jnp.float32, -lim, lim),
        "time_net": {"fc1": nn.dense_init(kt1, cfg.time_dim, d, init="torch"),
                     "fc2": nn.dense_init(kt2, d, d, init="torch")},
        "ac_proj": {"fc1": nn.dense_init(ka1, a, a, init="torch"), "fc2": nn.dense_init(ka2, a, d, init="torch")},
        "encoder": nn.init_each(lambda k: post_norm_block_init(k, d, cfg.ffn_dim),
                                jax.random.split(k_enc, cfg.enc_layers)),
        "decoder": nn.init_each(lambda k: block_init(k, cfg.decoder, d, cfg.ffn_dim),
                                jax.random.split(k_dec, cfg.dec_layers)),
        "eps_out": final_layer_init(k_out, d, a, zero=cfg.decoder != "adaln_nonzero"),
    }
    if cfg.obs_pos == "learned":  # paper Sec. 3.2: learned positional encodings added to the input tokens
        params["enc_pos"] = nn.learned_positions_init(k_enc_pos, n_obs_tokens, d)["pos"]
    return params


def encode(params, tokens_BND, cfg, *, key=None, train: bool = False):
    """Observation tokens [B, N, d] -> list of every encoder layer's output, each [B, N, d]."""
    n = tokens_BND.shape[1]
    x, qk_pos = tokens_BND, None
    if "enc_pos" in params:
        x = nn.learned_positions({"pos": params["enc_pos"]}, x)
    else:  # the release: a fixed sin/cos table added to queries and keys of every layer, never to values
        qk_pos = nn.sinusoidal_table(n, cfg.d_model).astype(x.dtype)
    outputs = []
    for p, k in zip(params["encoder"], split_keys(key, len(params["encoder"]))):
        x = post_norm_block(p, x, heads=cfg.heads, rate=cfg.dropout, key=k, train=train, qk_pos=qk_pos)
        outputs.append(x)
    return outputs


def _action_tokens(params, noisy_BTA, dtype):
    h = nn.dense(params["ac_proj"]["fc1"], noisy_BTA.astype(dtype))
    return nn.dense(params["ac_proj"]["fc2"], nn.gelu_tanh(h)) + params["dec_pos"].astype(dtype)


def decode(params, noisy_BTA, t_B, enc, cfg, *, key=None, train: bool = False):
    """Predicted noise [B, chunk, A] for noisy actions at integer timesteps t_B, given `encode`'s output."""
    dtype = enc[-1].dtype
    t_emb = time_embedding(params["time_net"], t_B, cfg.time_dim, dtype)
    x = _action_tokens(params, noisy_BTA, dtype)
    for p, enc_i, k in zip(params["decoder"], enc, split_keys(key, len(params["decoder"]))):
        x = block_apply(p, cfg.decoder, x, t_emb, enc_i, heads=cfg.heads, rate=cfg.dropout, key=k, train=train)
    return final_layer(params["eps_out"], x, enc[-1].mean(axis=1) + t_emb)


# ----------------------------------------------------------------------------------------------- sampling plan
# At sampling time every adaLN modulation depends only on the encoder output (fixed for the call) and the
# timestep (one of K known values), so it can be computed for all K steps before the denoising loop; each step
# then runs only the blocks' attention/MLP bodies. Same numbers as `decode`, fewer (and wider) matmuls.

PLANNED_DECODERS = ("adaln_zero", "adaln_nonzero")


def decode_plan(params, enc, ts_K, cfg):
    """The timestep/encoder part of `decode` for timesteps ts_K int32[K], packed as one array [K, B, M, d]:
    per block its six modulation vectors (`MODULATIONS` order), then the output head's shift and scale
    (M = 6 * blocks + 2). One array, so a sampling loop slices one operand per step instead of M."""
    if cfg.decoder not in PLANNED_DECODERS:
        raise ValueError(f"decode_plan needs an adaLN decoder ({PLANNED_DECODERS}), got {cfg.decoder!r}")
    dtype = enc[-1].dtype
    t_emb_K1D = time_embedding(params["time_net"], ts_K, cfg.time_dim, dtype)[:, None]
    vecs = [m for p, enc_i in zip(params["decoder"], enc) for m in adaln_modulation(p, adaln_condition(t_emb_K1D,
                                                                                                        enc_i))]
    vecs += list(final_modulation(params["eps_out"], enc[-1].mean(axis=1) + t_emb_K1D))
    return jnp.stack([v.astype(dtype) for v in vecs], axis=2)


def decode_planned(params, noisy_BTA, plan_k, cfg, *, fused: bool = False):
    """`decode` at one sampling step, given that step's slice [B, M, d] of `decode_plan`; eval mode.

    fused=True runs each block as four Pallas kernels (`fused_decoder.adaln_block`) on tokens padded to a
    power of two; same numbers up to float round-off."""
    n = len(MODULATIONS)
    x = _action_tokens(params, noisy_BTA, plan_k.dtype)
    if fused:
        t = x.shape[1]
        x = jnp.pad(x, ((0, 0), (0, fused_decoder.padded_tokens(t) - t), (0, 0)))
        for i, p in enumerate(params["decoder"]):
            x = fused_decoder.adaln_block(p, x, plan_k, n * i, heads=cfg.heads, t_valid=t)
        return final_apply(params["eps_out"], x[:, :t], plan_k[:, -2], plan_k[:, -1])
    for i, p in enumerate(params["decoder"]):
        mods = tuple(plan_k[:, n * i + j] for j in range(n))
        x = adaln_body(p, x, mods, heads=cfg.heads, rate=0.0, key=None, train=False)
    return final_apply(params["eps_out"], x, plan_k[:, -2], plan_k[:, -1])
