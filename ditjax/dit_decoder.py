"""Decoder blocks of the DiT noise network: the adaLN-Zero block (paper Sec. 3.2) and the ablations of Table 3.

Every kind has the same interface: `block_init(key, kind, d, ffn)` and
`block_apply(params, kind, x_BTD, t_emb_BD, enc_BND, *, heads, rate, key, train) -> x_BTD`, where block i
receives encoder layer i's output `enc_BND` and the time embedding.

Parameter names follow `_DiTDecoder` of SudeepDasari/dit-policy (`self_attn`, `linear1`, `linear2`, `norm1`,
`norm2`, `attn_mod1`..`mlp_mod2` with `scale`/`shift` linears). Our `self_attn/{q,k,v}` are the three row blocks
of torch's packed `self_attn.in_proj_weight` / `in_proj_bias` (transposed); `self_attn/out` is `self_attn.out_proj`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ditjax import nn

DECODERS = ("adaln_zero", "adaln_nonzero", "cross_attn", "in_context")


# ----------------------------------------------------------------------------------------------- shared pieces

def split_keys(key, n: int):
    """n PRNG keys, or n Nones when no key is given (eval mode)."""
    return [None] * n if key is None else list(jax.random.split(key, n))


def xavier_dense_init(key, d_in: int, d_out: int, *, fans=None, bias: str = "zeros"):
    """Linear layer with torch's xavier_uniform_ weight; bias zeros or torch's default uniform."""
    kw, kb = jax.random.split(key)
    fan_in, fan_out = fans if fans is not None else (d_in, d_out)
    p = {"w": nn.xavier_uniform(kw, (d_in, d_out), fan_in, fan_out)}
    p["b"] = jnp.zeros((d_out,), jnp.float32) if bias == "zeros" else nn.torch_uniform(kb, (d_out,), d_in)
    return p


def mha_init(key, d: int):
    """nn.MultiheadAttention after xavier reset: the packed [3d, d] in_proj has fans (d, 3d); biases zero."""
    kq, kk, kv, ko = jax.random.split(key, 4)
    return {"q": xavier_dense_init(kq, d, d, fans=(d, 3 * d)), "k": xavier_dense_init(kk, d, d, fans=(d, 3 * d)),
            "v": xavier_dense_init(kv, d, d, fans=(d, 3 * d)), "out": xavier_dense_init(ko, d, d)}


def ffn_init(key, d: int, ffn: int):
    k1, k2 = jax.random.split(key)
    return {"linear1": xavier_dense_init(k1, d, ffn, bias="torch"),
            "linear2": xavier_dense_init(k2, ffn, d, bias="torch")}


def ffn(params, x, *, rate, keys, train):
    """linear2(dropout(gelu_tanh(linear1(x)))) followed by the residual-branch dropout; uses two keys."""
    h = nn.dropout(nn.gelu_tanh(nn.dense(params["linear1"], x)), rate, key=keys[0], train=train)
    return nn.dropout(nn.dense(params["linear2"], h), rate, key=keys[1], train=train)


def post_norm_block(params, x, *, heads, rate, key, train, qk_pos=None, mask=None):
    """DETR-style post-norm self-attention block (the reference's `_SelfAttnEncoder`).

    qk_pos is added to queries and keys only, as the reference does with its sinusoidal table.
    """
    k_attn, k_d1, k_d2, k_d3 = split_keys(key, 4)
    qk = x if qk_pos is None else x + qk_pos
    a = nn.attention(params["self_attn"], qk, qk, x, heads=heads, mask=mask, dropout_rate=rate, key=k_attn,
                     train=train)
    x = nn.layer_norm(params["norm1"], x + nn.dropout(a, rate, key=k_d1, train=train))
    return nn.layer_norm(params["norm2"], x + ffn(params, x, rate=rate, keys=(k_d2, k_d3), train=train))


def post_norm_block_init(key, d: int, ffn_dim: int):
    ka, kf = jax.random.split(key)
    return {"self_attn": mha_init(ka, d), **ffn_init(kf, d, ffn_dim),
            "norm1": nn.layer_norm_init(d), "norm2": nn.layer_norm_init(d)}


# ----------------------------------------------------------------------------------------------- adaLN blocks

def _shift_scale_init(key, d):
    ks, kh = jax.random.split(key)
    return {"scale": xavier_dense_init(ks, d, d), "shift": xavier_dense_init(kh, d, d)}


def _gate_init(key, d, zero: bool):
    if zero:  # adaLN-Zero: the residual branch starts switched off, so the block is the identity at init
        return {"scale": nn.dense_init(key, d, d, init="zeros")}
    return {"scale": xavier_dense_init(key, d, d)}


def _adaln_init(key, d, ffn_dim, zero: bool):
    ka, kf, k1, k2, k3, k4 = jax.random.split(key, 6)
    return {"self_attn": mha_init(ka, d), **ffn_init(kf, d, ffn_dim),
            "norm1": nn.layer_norm_init(d), "norm2": nn.layer_norm_init(d),
            "attn_mod1": _shift_scale_init(k1, d), "attn_mod2": _gate_init(k2, d, zero),
            "mlp_mod1": _shift_scale_init(k3, d), "mlp_mod2": _gate_init(k4, d, zero)}


# The six conditioning linears of an adaLN block, in the order `adaln_modulation` returns them.
MODULATIONS = (("attn_mod1", "shift"), ("attn_mod1", "scale"), ("attn_mod2", "scale"),
               ("mlp_mod1", "shift"), ("mlp_mod1", "scale"), ("mlp_mod2", "scale"))


def adaln_condition(t_emb_BD, enc_BND):
    """Paper Sec. 3.2: block i is conditioned on tokenmean(e^(i)) + t, through a SiLU, as the reference."""
    return jax.nn.silu(enc_BND.mean(axis=1) + t_emb_BD)


def adaln_modulation(params, c_BD):
    """The block's six modulation vectors [..., d] from its condition, as one fused matmul.

    Returns (attn shift, attn scale, attn gate, mlp shift, mlp scale, mlp gate). They depend on the timestep
    and the encoder only, so DDIM sampling computes them for all K steps before its loop.
    """
    return tuple(nn.dense_fused([params[a][b] for a, b in MODULATIONS], c_BD))


def adaln_body(params, x, mods, *, heads, rate, key, train):
    """The adaLN block given its modulation vectors (each [B, d]). The reference modulates as
    x * scale(c) + shift(c) (no "1 +"); the zero-initialised gates keep the block the identity at init."""
    a_shift, a_scale, a_gate, m_shift, m_scale, m_gate = (m[:, None] for m in mods)
    k_attn, k_d1, k_d2, k_d3 = split_keys(key, 4)
    h = nn.layer_norm(params["norm1"], x) * a_scale + a_shift
    h = nn.attention(params["self_attn"], h, heads=heads, dropout_rate=rate, key=k_attn, train=train)
    x = x + nn.dropout(h, rate, key=k_d1, train=train) * a_gate
    h = nn.layer_norm(params["norm2"], x) * m_scale + m_shift
    return x + ffn(params, h, rate=rate, keys=(k_d2, k_d3), train=train) * m_gate


def _adaln_apply(params, x, t_emb, enc, *, heads, rate, key, train):
    mods = adaln_modulation(params, adaln_condition(t_emb, enc))
    return adaln_body(params, x, mods, heads=heads, rate=rate, key=key, train=train)


# ----------------------------------------------------------------------------------------------- ablations

def _memory(t_emb_BD, enc_BND):
    """Conditioning memory for the attention ablations: encoder tokens plus the time embedding as one token."""
    return jnp.concatenate([enc_BND, t_emb_BD[:, None].astype(enc_BND.dtype)], axis=1)


def _cross_attn_init(key, d, ffn_dim):
    ka, kc, kf = jax.random.split(key, 3)
    return {"self_attn": mha_init(ka, d), "cross_attn": mha_init(kc, d), **ffn_init(kf, d, ffn_dim),
            "norm1": nn.layer_norm_init(d), "norm2": nn.layer_norm_init(d), "norm3": nn.layer_norm_init(d)}


def _cross_attn_apply(params, x, t_emb, enc, *, heads, rate, key, train):
    """Standard post-norm transformer decoder block (DETR / ACT) cross-attending to encoder layer i."""
    k_sa, k_ca, k_d1, k_d2, k_d3, k_d4 = split_keys(key, 6)
    mem = _memory(t_emb, enc)
    a = nn.attention(params["self_attn"], x, heads=heads, dropout_rate=rate, key=k_sa, train=train)
    x = nn.layer_norm(params["norm1"], x + nn.dropout(a, rate, key=k_d1, train=train))
    a = nn.attention(params["cross_attn"], x, mem, heads=heads, dropout_rate=rate, key=k_ca, train=train)
    x = nn.layer_norm(params["norm2"], x + nn.dropout(a, rate, key=k_d2, train=train))
    return nn.layer_norm(params["norm3"], x + ffn(params, x, rate=rate, keys=(k_d3, k_d4), train=train))


def _in_context_apply(params, x, t_emb, enc, *, heads, rate, key, train):
    """Memory tokens prepended to the action tokens; action tokens attend to all memory and causally to actions.

    Only the action part is carried to the next block, which prepends its own encoder layer's memory.
    """
    mem = _memory(t_emb, enc)
    m, t = mem.shape[1], x.shape[1]
    row = jnp.arange(m + t)[:, None]
    col = jnp.arange(m + t)[None, :]
    mask = (col < m) | ((row >= m) & (col <= row))  # memory rows see memory only; their outputs are dropped
    seq = post_norm_block(params, jnp.concatenate([mem, x], axis=1), heads=heads, rate=rate, key=key,
                          train=train, mask=mask)
    return seq[:, m:]


# ----------------------------------------------------------------------------------------------- dispatch

def block_init(key, kind: str, d: int, ffn_dim: int):
    if kind == "adaln_zero":
        return _adaln_init(key, d, ffn_dim, zero=True)
    if kind == "adaln_nonzero":
        return _adaln_init(key, d, ffn_dim, zero=False)
    if kind == "cross_attn":
        return _cross_attn_init(key, d, ffn_dim)
    if kind == "in_context":
        return post_norm_block_init(key, d, ffn_dim)
    raise ValueError(f"decoder {kind!r} is unknown; expected one of {DECODERS}")


def block_apply(params, kind: str, x_BTD, t_emb_BD, enc_BND, *, heads: int, rate: float, key=None,
                train: bool = False):
    fn = {"adaln_zero": _adaln_apply, "adaln_nonzero": _adaln_apply, "cross_attn": _cross_attn_apply,
          "in_context": _in_context_apply}.get(kind)
    if fn is None:
        raise ValueError(f"decoder {kind!r} is unknown; expected one of {DECODERS}")
    return fn(params, x_BTD, t_emb_BD, enc_BND, heads=heads, rate=rate, key=key, train=train)
