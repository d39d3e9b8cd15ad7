"""ACT (Zhao et al. 2023) without the CVAE latent, as the DiT-Block Policy paper ran it (Sec. 5.1).

A DETR-style (Carion et al. 2020) encoder-decoder transformer: the encoder runs post-norm self-attention over
observation tokens (each camera's visual tokens projected to d_model, a proprio token, optionally a goal token);
the decoder turns `chunk` learned query embeddings into the action chunk through post-norm self-attention,
cross-attention to the encoder memory and a ReLU FFN, then a final LayerNorm and a linear action head.
As in DETR/ACT, positions (and the query embeddings) are added to attention queries and keys in every layer,
never to values; the decoder input itself starts at zero. Loss: L1 on the valid (unmasked) chunk steps.

Differences from the ACT release, on purpose: no CVAE (so no latent token); obs_pos "sinusoidal" is a 1-D sine
table over the whole token sequence rather than DETR's 2-D sine per camera map plus learned embeddings for the
extra tokens; the decoder output is its last layer (the release stacks every layer's output and reads index 0,
so only its first decoder layer ever trained: set dec_layers=1 to reproduce that function exactly).

Param names follow ACT's `detr/models/transformer.py` / `detr_vae.py` (`input_proj`, `input_proj_robot_state`,
`query_embed`, `encoder/i/{self_attn,linear1,linear2,norm1,norm2}`, `decoder/i/{self_attn,multihead_attn,...}`,
`decoder_norm`, `action_head`), so a converter can map torch keys one-to-one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ditjax import nn, policy, vision
from ditjax.baselines import obs as obs_lib
from ditjax.dit_decoder import ffn_init, mha_init, split_keys
from ditjax.policy import Policy

OBS_POS = ("learned", "sinusoidal")


def _ffn_relu(params, x, *, rate, keys, train):
    h = nn.dropout(jax.nn.relu(nn.dense(params["linear1"], x)), rate, key=keys[0], train=train)
    return nn.dense(params["linear2"], h)


# ----------------------------------------------------------------------------------------------- layers

def encoder_layer_init(key, d: int, ffn_dim: int) -> nn.Params:
    ka, kf = jax.random.split(key)
    return {"self_attn": mha_init(ka, d), **ffn_init(kf, d, ffn_dim),
            "norm1": nn.layer_norm_init(d), "norm2": nn.layer_norm_init(d)}


def encoder_layer(params, x_BND, pos_ND, *, heads, rate, key=None, train=False):
    """DETR TransformerEncoderLayer.forward_post."""
    k_attn, k_d1, k_ff, k_d2 = split_keys(key, 4)
    qk = x_BND + pos_ND
    a = nn.attention(params["self_attn"], qk, qk, x_BND, heads=heads, dropout_rate=rate, key=k_attn, train=train)
    x = nn.layer_norm(params["norm1"], x_BND + nn.dropout(a, rate, key=k_d1, train=train))
    f = _ffn_relu(params, x, rate=rate, keys=(k_ff,), train=train)
    return nn.layer_norm(params["norm2"], x + nn.dropout(f, rate, key=k_d2, train=train))


def decoder_layer_init(key, d: int, ffn_dim: int) -> nn.Params:
    ks, kc, kf = jax.random.split(key, 3)
    return {"self_attn": mha_init(ks, d), "multihead_attn": mha_init(kc, d), **ffn_init(kf, d, ffn_dim),
            "norm1": nn.layer_norm_init(d), "norm2": nn.layer_norm_init(d), "norm3": nn.layer_norm_init(d)}


def decoder_layer(params, tgt_BTD, query_pos_TD, memory_BND, pos_ND, *, heads, rate, key=None, train=False):
    """DETR TransformerDecoderLayer.forward_post."""
    k_sa, k_d1, k_ca, k_d2, k_ff, k_d3 = split_keys(key, 6)
    qk = tgt_BTD + query_pos_TD
    a = nn.attention(params["self_attn"], qk, qk, tgt_BTD, heads=heads, dropout_rate=rate, key=k_sa, train=train)
    x = nn.layer_norm(params["norm1"], tgt_BTD + nn.dropout(a, rate, key=k_d1, train=train))
    a = nn.attention(params["multihead_attn"], x + query_pos_TD, memory_BND + pos_ND, memory_BND, heads=heads,
                     dropout_rate=rate, key=k_ca, train=train)
    x = nn.layer_norm(params["norm2"], x + nn.dropout(a, rate, key=k_d2, train=train))
    f = _ffn_relu(params, x, rate=rate, keys=(k_ff,), train=train)
    return nn.layer_norm(params["norm3"], x + nn.dropout(f, rate, key=k_d3, train=train))


# ----------------------------------------------------------------------------------------------- network

def check_config(cfg) -> None:
    obs_lib.check_config(cfg)
    if cfg.obs_pos not in OBS_POS:
        raise ValueError(f"act: PolicyConfig.obs_pos={cfg.obs_pos!r} is unknown; expected one of {OBS_POS}")
    if cfg.d_model % cfg.heads or cfg.d_model % 2:
        raise ValueError(f"act: d_model={cfg.d_model} must be even and divisible by heads={cfg.heads}")
    if cfg.enc_layers < 1 or cfg.dec_layers < 1:
        raise ValueError(f"act: needs enc_layers >= 1 and dec_layers >= 1, got {cfg.enc_layers}, {cfg.dec_layers}")


def n_obs_tokens(cfg) -> int:
    """Encoder length: every camera's visual tokens, a proprio token (if any), a goal token if goal-conditioned."""
    n_img, _ = vision.token_shape(cfg.tokenizer, cfg.image_size)
    return len(cfg.cameras) * n_img + (cfg.proprio_dim > 0) + (cfg.goal_dim is not None)


def init(key, cfg) -> nn.Params:
    check_config(cfg)
    d = cfg.d_model
    _, width = vision.token_shape(cfg.tokenizer, cfg.image_size)
    k_tok, k_in, k_prop, k_goal, k_pos, k_enc, k_q, k_dec, k_head = jax.random.split(key, 9)
    params = {
        "tokenizers": obs_lib.tokenizers_init(k_tok, cfg),
        "input_proj": nn.dense_init(k_in, width, d, init="torch"),   # ACT's 1x1 conv, shared by the cameras
        "encoder": [encoder_layer_init(k, d, cfg.ffn_dim) for k in jax.random.split(k_enc, cfg.enc_layers)],
        "query_embed": jax.random.normal(k_q, (cfg.chunk, d), jnp.float32),  # nn.Embedding: N(0, 1)
        "decoder": [decoder_layer_init(k, d, cfg.ffn_dim) for k in jax.random.split(k_dec, cfg.dec_layers)],
        "decoder_norm": nn.layer_norm_init(d),
        "action_head": nn.dense_init(k_head, d, cfg.action_dim, init="torch"),
    }
    if cfg.proprio_dim:
        params["input_proj_robot_state"] = nn.dense_init(k_prop, cfg.proprio_dim, d, init="torch")
    if cfg.goal_dim is not None:
        params["input_proj_goal"] = nn.dense_init(k_goal, cfg.goal_dim, d, init="torch")
    if cfg.obs_pos == "learned":
        params["pos_embed"] = nn.learned_positions_init(k_pos, n_obs_tokens(cfg), d)["pos"]
    return params


def apply(params, cfg, obs, *, key=None, train: bool = False):
    """Predicted action chunk [B, chunk, A] (float32) for an obs dict."""
    dtype = policy.compute_dtype(cfg)
    p = policy.inference_params(cfg, params)
    k_prop, k_enc, k_dec = split_keys(key, 3)
    cams = obs_lib.camera_tokens(p["tokenizers"], cfg, obs, dtype)
    tokens = [nn.dense(p["input_proj"], jnp.concatenate(cams, axis=1))]
    if cfg.proprio_dim:
        prop = obs_lib.proprio(cfg, obs, dtype, key=k_prop, train=train)
        tokens.append(nn.dense(p["input_proj_robot_state"], prop)[:, None])
    if cfg.goal_dim is not None:
        tokens.append(nn.dense(p["input_proj_goal"], obs["goal"].astype(dtype))[:, None])
    x = jnp.concatenate(tokens, axis=1)
    pos = p["pos_embed"] if "pos_embed" in p else nn.sinusoidal_table(x.shape[1], cfg.d_model).astype(dtype)
    for layer, k in zip(p["encoder"], split_keys(k_enc, len(p["encoder"]))):
        x = encoder_layer(layer, x, pos, heads=cfg.heads, rate=cfg.dropout, key=k, train=train)
    query_pos = p["query_embed"]
    tgt = jnp.zeros((x.shape[0], *query_pos.shape), dtype)
    for layer, k in zip(p["decoder"], split_keys(k_dec, len(p["decoder"]))):
        tgt = decoder_layer(layer, tgt, query_pos, x, pos, heads=cfg.heads, rate=cfg.dropout, key=k, train=train)
    return nn.dense(p["action_head"], nn.layer_norm(p["decoder_norm"], tgt)).astype(jnp.float32)


def masked_l1(pred_BTA, target_BTA, mask_BT):
    """Mean absolute error over valid chunk steps only.

    Padded steps contribute nothing, not even to the count (the ACT release divides by all steps, which
    down-weights episodes' ends); this matches `diffusion.masked_mse`.
    """
    mask = mask_BT.astype(jnp.float32)[..., None]
    err = jnp.abs(pred_BTA.astype(jnp.float32) - target_BTA.astype(jnp.float32))
    return (err * mask).sum() / jnp.maximum(mask.sum() * pred_BTA.shape[-1], 1.0)


# ----------------------------------------------------------------------------------------------- policy

def make(cfg):
    """ACT behind the Policy interface; `sample` is deterministic (ignores its key and `steps`)."""
    check_config(cfg)

    def init_fn(key):
        return init(key, cfg)

    def loss_fn(params, batch, key, *, train: bool = True):
        mask = obs_lib.check_batch(cfg, batch)
        pred = apply(params, cfg, batch, key=key, train=train)
        loss = masked_l1(pred, batch["actions"], mask)
        return loss, {"loss": loss, "valid_fraction": mask.mean()}

    def sample_fn(params, obs, key=None, *, steps=None):
        del key, steps  # regression: one deterministic forward pass
        policy.check_obs(cfg, obs, "obs")
        return apply(params, cfg, obs, train=False)

    return Policy(cfg=cfg, init=init_fn, loss=loss_fn, sample=sample_fn)
