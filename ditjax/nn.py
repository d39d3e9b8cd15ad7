"""Functional neural-network primitives: each module is `init(key, ...) -> params` plus a pure apply function.

Params are nested dicts of arrays with readable names (`{"w": ..., "b": ...}`); static hyper-parameters
(strides, head counts, rates) are arguments of the apply function, never leaves of the params tree.
Layouts: dense weights are [in, out]; conv weights are HWIO and activations NHWC.
Norms compute their statistics in float32 and return the input dtype, so bf16 compute stays stable.
"""

from __future__ import annotations

import functools
import itertools
import math
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

Params = dict


# ----------------------------------------------------------------------------------------------- initialisers

def xavier_uniform(key, shape, fan_in, fan_out, dtype=jnp.float32):
    limit = math.sqrt(6.0 / (fan_in + fan_out))
    return jax.random.uniform(key, shape, dtype, -limit, limit)


def lecun_normal(key, shape, fan_in, dtype=jnp.float32):
    return jax.random.normal(key, shape, dtype) / math.sqrt(fan_in)


def torch_uniform(key, shape, fan_in, dtype=jnp.float32):
    """PyTorch's default Linear/Conv init (kaiming_uniform with a=sqrt(5)): U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / math.sqrt(fan_in)
    return jax.random.uniform(key, shape, dtype, -bound, bound)


# ----------------------------------------------------------------------------------------------- dense

def init_each(init_fn: Callable, keys) -> list:
    """[init_fn(k) for k in keys], as one vmapped trace: the same values (random draws are elementwise in the
    key), but one copy of the layer's init in the program instead of len(keys), which is most of what makes
    `policy.init` slow to compile (12 transformer blocks, one ResNet per camera)."""
    stacked = jax.vmap(init_fn)(keys)
    return [jax.tree_util.tree_map(lambda x, i=i: x[i], stacked) for i in range(keys.shape[0])]


def dense_init(key, d_in: int, d_out: int, *, bias: bool = True, init: str = "xavier") -> Params:
    """Linear layer params: w [d_in, d_out], b [d_out]. init: xavier | lecun | torch | zeros."""
    kw, kb = jax.random.split(key)
    if init == "xavier":
        w = xavier_uniform(kw, (d_in, d_out), d_in, d_out)
    elif init == "lecun":
        w = lecun_normal(kw, (d_in, d_out), d_in)
    elif init == "torch":
        w = torch_uniform(kw, (d_in, d_out), d_in)
    elif init == "zeros":
        w = jnp.zeros((d_in, d_out), jnp.float32)
    else:
        raise ValueError(f"dense_init: unknown init {init!r}; expected xavier, lecun, torch or zeros")
    params = {"w": w}
    if bias:
        params["b"] = torch_uniform(kb, (d_out,), d_in) if init == "torch" else jnp.zeros((d_out,), jnp.float32)
    return params


def dense(params: Params, x):
    y = x @ params["w"].astype(x.dtype)
    if "b" in params:
        y = y + params["b"].astype(x.dtype)
    return y


def dense_fused(params_list, x) -> list:
    """`[dense(p, x) for p in params_list]` computed as one matmul against the concatenated weights.

    One GEMM instead of n: fewer kernel launches (what bounds small-batch inference) and a wider, more
    efficient matmul in training. Layers without a bias contribute zeros to the concatenated bias.
    """
    if len(params_list) == 1:
        return [dense(params_list[0], x)]
    splits = list(itertools.accumulate(p["w"].shape[1] for p in params_list))[:-1]
    return jnp.split(dense_concat(params_list, x), splits, axis=-1)


def dense_concat(params_list, x):
    """`dense_fused`'s one matmul, unsplit: the layers' outputs side by side on the last axis."""
    w = jnp.concatenate([p["w"].astype(x.dtype) for p in params_list], axis=1)
    y = x @ w
    if any("b" in p for p in params_list):
        y = y + jnp.concatenate([p["b"].astype(x.dtype) if "b" in p else jnp.zeros(p["w"].shape[1], x.dtype)
                                 for p in params_list])
    return y


# ----------------------------------------------------------------------------------------------- convolutions

def conv_init(key, kernel: int, c_in: int, c_out: int, *, bias: bool = False, init: str = "kaiming") -> Params:
    """NHWC convolution params: w [k, k, c_in, c_out] (HWIO), optional b [c_out]."""
    kw, kb = jax.random.split(key)
    fan_in = kernel * kernel * c_in
    if init == "kaiming":  # He normal, fan_out mode as torchvision's ResNet
        w = jax.random.normal(kw, (kernel, kernel, c_in, c_out)) * math.sqrt(2.0 / (kernel * kernel * c_out))
    elif init == "lecun":
        w = lecun_normal(kw, (kernel, kernel, c_in, c_out), fan_in)
    elif init == "torch":
        w = torch_uniform(kw, (kernel, kernel, c_in, c_out), fan_in)
    else:
        raise ValueError(f"conv_init: unknown init {init!r}; expected kaiming, lecun or torch")
    params = {"w": w.astype(jnp.float32)}
    if bias:
        params["b"] = torch_uniform(kb, (c_out,), fan_in) if init == "torch" else jnp.zeros((c_out,), jnp.float32)
    return params


def _conv(x, w, stride: int, padding):
    if isinstance(padding, int):
        padding = ((padding, padding), (padding, padding))
    return jax.lax.conv_general_dilated(
        x, w, window_strides=(stride, stride), padding=padding,
        dimension_numbers=("NHWC", "HWIO", "NHWC"))


def conv(params: Params, x, *, stride: int = 1, padding="SAME"):
    """NHWC convolution; padding is 'SAME', 'VALID', an int (symmetric, PyTorch style) or explicit pairs."""
    y = _conv(x, params["w"].astype(x.dtype), stride, padding)
    if "b" in params:
        y = y + params["b"].astype(x.dtype)
    return y


def standardize_weight(w, eps: float = 1e-5):
    """Weight standardisation (Qiao et al. 2019): zero mean, unit variance per output channel over HWI.

    eps is added to the standard deviation, as BiT's and Octo's StdConv do, so their weights give their outputs
    (adding it to the variance instead differs once a channel's std nears sqrt(eps))."""
    w = w.astype(jnp.float32)
    w = w - w.mean(axis=(0, 1, 2), keepdims=True)
    return w / (jnp.std(w, axis=(0, 1, 2), keepdims=True) + eps)


def ws_conv(params: Params, x, *, stride: int = 1, padding="SAME", eps: float = 1e-5):
    """Weight-standardised NHWC convolution (as in BiT / Octo's ResNet-26)."""
    y = _conv(x, standardize_weight(params["w"], eps).astype(x.dtype), stride, padding)
    if "b" in params:
        y = y + params["b"].astype(x.dtype)
    return y


# ----------------------------------------------------------------------------------------------- normalisation

def layer_norm_init(d: int, *, affine: bool = True) -> Params:
    return {"scale": jnp.ones((d,), jnp.float32), "bias": jnp.zeros((d,), jnp.float32)} if affine else {}


def layer_norm(params: Params, x, *, eps: float = 1e-5):
    """LayerNorm over the last axis; params may be {} (no affine, as adaLN uses)."""
    x32 = x.astype(jnp.float32)
    mean = x32.mean(-1, keepdims=True)
    var = jnp.square(x32 - mean).mean(-1, keepdims=True)
    y = (x32 - mean) * jax.lax.rsqrt(var + eps)
    if "scale" in params:
        y = y * params["scale"] + params["bias"]
    return y.astype(x.dtype)


def group_norm_init(c: int) -> Params:
    return {"scale": jnp.ones((c,), jnp.float32), "bias": jnp.zeros((c,), jnp.float32)}


# How `group_norm` is differentiated: "autodiff" (JAX differentiates the forward below) or "custom_vjp" (a
# hand-written backward: one fused reduction of dy and dy * (x - mean) per channel, then one elementwise pass).
# A process-wide switch, so benchmarks can compare both; the numbers agree to float round-off.
GROUP_NORM_GRADIENT = "autodiff"


def _group_norm_stats(x, groups: int, eps: float):
    """float32 x [N, H, W, C] -> per-(sample, group) mean and 1/std, [N, G], from one pass: E[d] and E[d^2]
    together, d = x minus one sample of its group. The shift (a constant, so the gradient is unchanged) keeps
    E[d^2] - E[d]^2 from cancelling when the mean is large against the spread."""
    n, h, w, c = x.shape
    xg = x.reshape(n, h * w, groups, c // groups)
    shift = jax.lax.stop_gradient(xg[:, :1, :, :1])
    d = xg - shift
    d_mean = d.mean(axis=(1, 3))
    var = jnp.maximum(jnp.square(d).mean(axis=(1, 3)) - jnp.square(d_mean), 0.0)
    return d_mean + shift[:, 0, :, 0], jax.lax.rsqrt(var + eps)


def _per_channel(v_NG, c: int):
    """[N, G] -> [N, 1, 1, C], each group's value repeated over its channels."""
    n, g = v_NG.shape
    return jnp.broadcast_to(v_NG[:, :, None], (n, g, c // g)).reshape(n, 1, 1, c)


def _group_norm_affine(scale, bias, mean, rstd, c: int):
    """y = x * a + b: the normalisation and the affine part as one per-(sample, channel) scale and shift."""
    a = _per_channel(rstd, c) * scale
    return a, bias - _per_channel(mean, c) * a


def _group_norm_forward(scale, bias, x_NHWC, groups, eps):
    x = x_NHWC.astype(jnp.float32)
    mean, rstd = _group_norm_stats(x, groups, eps)
    a, b = _group_norm_affine(scale, bias, mean, rstd, x.shape[-1])
    return (x * a + b).astype(x_NHWC.dtype), (mean, rstd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def _group_norm_custom(scale, bias, x_NHWC, groups, eps, relu):
    y = _group_norm_forward(scale, bias, x_NHWC, groups, eps)[0]
    return jax.nn.relu(y) if relu else y


def _group_norm_custom_fwd(scale, bias, x_NHWC, groups, eps, relu):
    y, (mean, rstd) = _group_norm_forward(scale, bias, x_NHWC, groups, eps)
    # Only x (in its own dtype) and the [N, G] statistics are kept: with relu, its mask is recomputed from
    # them in the backward pass instead of keeping the output as well.
    return (jax.nn.relu(y) if relu else y), (scale, bias, x_NHWC, mean, rstd)


def _group_norm_custom_bwd(groups, eps, relu, res, dy_NHWC):
    """With xhat = (x - mean) * rstd and y = xhat * scale + bias, per (sample, group) over its m elements:
    dx = rstd * (dxhat - mean(dxhat) - xhat * mean(dxhat * xhat)), dxhat = dy * scale. Both means come from
    S1 = sum_hw dy and S2 = sum_hw dy * (x - mean) per (sample, channel): one fused reduction. With relu, dy
    is first zeroed where the normalised value was not positive."""
    scale, bias, x_NHWC, mean, rstd = res
    n, h, w, c = x_NHWC.shape
    dy = dy_NHWC.astype(jnp.float32)
    x = x_NHWC.astype(jnp.float32)
    if relu:  # the same rounding as the forward, so the mask matches the output's zeros exactly
        a, b = _group_norm_affine(scale, bias, mean, rstd, c)
        dy = jnp.where((x * a + b).astype(x_NHWC.dtype) > 0, dy, 0.0)
    xc = x - _per_channel(mean, c)
    s1 = dy.sum(axis=(1, 2))                                                  # [N, C]
    s2 = (dy * xc).sum(axis=(1, 2))
    rstd_c = _per_channel(rstd, c)[:, 0, 0]                                   # [N, C]
    d_bias = s1.sum(axis=0)
    d_scale = (s2 * rstd_c).sum(axis=0)
    m = h * w * (c // groups)
    m1 = (s1 * scale).reshape(n, groups, -1).sum(axis=2) / m                  # mean(dxhat)          [N, G]
    m2 = (s2 * scale).reshape(n, groups, -1).sum(axis=2) * rstd / m           # mean(dxhat * xhat)
    dx = (dy * (rstd_c * scale)[:, None, None] - _per_channel(rstd * rstd * m2, c) * xc
          - _per_channel(rstd * m1, c))
    return d_scale.astype(scale.dtype), d_bias.astype(bias.dtype), dx.astype(x_NHWC.dtype)


_group_norm_custom.defvjp(_group_norm_custom_fwd, _group_norm_custom_bwd)


def group_norm(params: Params, x_NHWC, *, groups: int, eps: float = 1e-5, relu: bool = False):
    """GroupNorm over NHWC activations (channels split into `groups` contiguous groups, as PyTorch); relu=True
    returns relu(GroupNorm(x)), which the hand-written backward differentiates in the same pass.

    Statistics in float32 from one pass (`_group_norm_stats`, which XLA reduces in one fused kernel), and the
    normalisation folded into one per-(sample, channel) scale and shift, y = x * a + b: the activation is read
    twice instead of three times (the op is memory-bound). The gradient: see GROUP_NORM_GRADIENT.
    """
    c = x_NHWC.shape[-1]
    if c % groups:
        raise ValueError(f"group_norm: {c} channels cannot be split into {groups} groups")
    if GROUP_NORM_GRADIENT == "custom_vjp":
        return _group_norm_custom(params["scale"], params["bias"], x_NHWC, groups, eps, bool(relu))
    if GROUP_NORM_GRADIENT != "autodiff":
        raise ValueError(f"nn.GROUP_NORM_GRADIENT must be 'autodiff' or 'custom_vjp', got {GROUP_NORM_GRADIENT!r}")
    y = _group_norm_forward(params["scale"], params["bias"], x_NHWC, groups, eps)[0]
    return jax.nn.relu(y) if relu else y


# ----------------------------------------------------------------------------------------------- dropout

# Where dropout's keep masks come from: "hash" (the default: `hash_bits`, two rounds of a 32-bit integer
# finaliser over the element's index, keyed by the key's two words, about 18 operations per element) or
# "threefry" (jax.random.bernoulli on the key: JAX's Threefry-2x32, 20 rounds, about 100 integer operations per
# element; ditjax's default before 2026-12-25). Both are a pure function of (key, shape), so vmap over keys and
# recomputation give the same masks; the masks differ between the two. "hash" recomputes the mask in the
# backward pass instead of saving it (a custom VJP: reverse mode only, so no jvp through dropout in train mode).
# `dit_release` bf16 at batch 150 (H200, 2026-12-25, one call): 45.76 against 47.84 ms a step back to back,
# peak memory 11.20 against 11.63 GiB. A process-wide switch, so benchmarks can compare both.
DROPOUT_BITS = "hash"


def fmix32(h):
    """MurmurHash3's 32-bit finaliser on uint32 arrays: a bijective avalanche mix (each input bit flips each
    output bit with p ~ 1/2), exact in wrapping uint32 arithmetic. Used by `hash_bits` and ditjax.text.hashed."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


HASH_PHI = 0x9E3779B9  # hash_bits' index multiplier (2^32 / golden ratio)


def hash_key_words(key, who: str = "hash_bits") -> jax.Array:
    """The two uint32 words (k0, k1) `hash_bits` keys its hash with, from one raw uint32[2] key or one typed
    key; `who` names the caller in the error for anything else (a batch of keys needs vmap)."""
    typed = jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
    if (key.shape != () if typed else (key.shape != (2,) or key.dtype != jnp.uint32)):
        raise ValueError(f"{who}: one key is needed (a raw uint32[2] key or a scalar typed key), got "
                         f"{key.dtype}{list(key.shape)}; vmap over a batch of keys")
    data = (jax.random.key_data(key) if typed else key).reshape(-1).astype(jnp.uint32)
    if data.shape[0] < 2:
        raise ValueError(f"{who}: a key of at least two uint32 words is needed, got {data.shape[0]}")
    return data[:2]


def hash_of_index(index, k0, k1):
    """`hash_bits`' value for uint32 element indices: fmix32(fmix32(index * phi + k0) ^ k1). Shared with the
    Pallas attention kernels (`ditjax.flash_attention`), which draw the same masks inside their tiles."""
    return fmix32(fmix32(index * jnp.uint32(HASH_PHI) + k0) ^ k1)


def hash_bits(key, shape) -> jax.Array:
    """uint32 bits of `shape` as a counter-based hash: element n gets fmix32(fmix32(n * phi + k0) ^ k1), with
    (k0, k1) the key's two words (a raw uint32[2] key or a typed threefry key) and phi = 0x9E3779B9. An
    elementwise function of the index, so XLA computes it inside the consumer's fusion."""
    k0, k1 = hash_key_words(key)
    n = math.prod(shape)
    if n >= 2 ** 32:
        raise ValueError(f"hash_bits: {n} elements do not fit a 32-bit counter")
    return hash_of_index(jax.lax.iota(jnp.uint32, n).reshape(shape), k0, k1)


def dropout(x, rate: float, *, key=None, train: bool = False):
    """Inverted dropout; identity unless train and rate > 0 (then `key` is required). The mask's source:
    DROPOUT_BITS."""
    if not train or rate == 0.0:
        return x
    if key is None:
        raise ValueError("dropout: train=True with rate > 0 needs a PRNG key")
    if DROPOUT_BITS == "hash":
        return _hash_dropout(x, key, float(rate))
    if DROPOUT_BITS != "threefry":
        raise ValueError(f"nn.DROPOUT_BITS must be 'threefry' or 'hash', got {DROPOUT_BITS!r}")
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), 0).astype(x.dtype)


def hash_keep_threshold(rate: float) -> int:
    """Hash dropout keeps an element where its `hash_bits` are below this: P(keep) = 1 - rate to within 2^-32."""
    return min(round((1.0 - rate) * 2 ** 32), 2 ** 32 - 1)


def _hash_keep(key, shape, rate: float):
    return hash_bits(key, shape) < jnp.uint32(hash_keep_threshold(rate))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _hash_dropout(x, key, rate):
    return jnp.where(_hash_keep(key, x.shape, rate), x / (1.0 - rate), 0).astype(x.dtype)


def _hash_dropout_fwd(x, key, rate):
    # only the key is kept: the backward recomputes the mask (about 18 integer operations an element) instead
    # of saving it, one byte an element written and read back
    return _hash_dropout(x, key, rate), key


def _hash_dropout_bwd(rate, key, g):
    dx = _hash_dropout(g, key, rate)  # dropout is linear in x: its transpose is the same masked scaling
    dkey = np.zeros(key.shape, jax.dtypes.float0) if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else None
    return dx, dkey


_hash_dropout.defvjp(_hash_dropout_fwd, _hash_dropout_bwd)


# ----------------------------------------------------------------------------------------------- attention

def attention_init(key, d: int, *, d_kv: int | None = None, bias: bool = True) -> Params:
    """Multi-head attention with separate q/k/v/out projections (d_kv: width of the key/value inputs)."""
    d_kv = d if d_kv is None else d_kv
    kq, kk, kv, ko = jax.random.split(key, 4)
    return {"q": dense_init(kq, d, d, bias=bias), "k": dense_init(kk, d_kv, d, bias=bias),
            "v": dense_init(kv, d_kv, d, bias=bias), "out": dense_init(ko, d, d, bias=bias)}


# `implementation` of jax.nn.dot_product_attention on the dropout-free path: None (XLA's), "cudnn" (the fused
# cuDNN kernel, CUDA GPUs and bf16/f16 only) or "auto" (`attention_implementation`). A process-wide switch, so
# benchmarks can compare them.
ATTENTION_IMPLEMENTATION = "auto"
# From this many query rows (batch x tokens) "auto" takes cuDNN: the smallest batch where it was measured faster.
# dit_release's policy call: at batch 1 (100 rows a decoder layer) 4% slower (H100, fourth session); at batch 64
# (6,400 rows) 7% faster and for a 1,024-world rollout query 18% faster (H200, twenty-third session).
CUDNN_MIN_ROWS = 6400
# With cuDNN, q/k/v come from three projections: slicing them out of one fused GEMM's output copies all three
# (12.6 of 196 ms in that query). False restores the fused projection, for the A/B.
CUDNN_SEPARATE_QKV = True
# Training attention with dropout: "xla" (einsum -> f32 softmax -> hash mask -> einsum, differentiated by XLA),
# "pallas" (`ditjax.flash_attention`: Triton kernels that keep the scores on chip and recompute the
# probabilities and the mask in the backward pass; the same masks) or "auto" (the default: "pallas" on a CUDA GPU
# of compute capability 8.0 or later, where Triton's bf16 dots run, for bf16/f16 inputs; "xla" elsewhere: off
# CUDA the kernels would run in Pallas' interpreter). "pallas" applies with DROPOUT_BITS = "hash", no mask,
# [B, T, D] inputs and a head width the kernels take; anything else stays on "xla". `dit_release` bf16 at
# batch 150 (H200, 2026-12-25, one call): 44.09 against 45.93 ms a step back to back, 49.10 against 49.93
# synced, peak memory 9.99 against 11.20 GiB.
TRAIN_ATTENTION = "auto"
# How "pallas" gets q/k/v: "packed" (the kernels read them as column blocks of the fused projection's output
# and return its gradient whole), "sliced" (slices of that output, which XLA copies out for the kernels, and a
# concatenated gradient) or "separate" (three projections, as CUDNN_SEPARATE_QKV does for cuDNN).
FLASH_QKV = "packed"


@functools.lru_cache(maxsize=None)
def cudnn_attention_available() -> bool:
    """Whether the default device is a CUDA GPU of compute capability 8.0 or later, where cuDNN's fused attention
    runs (read as jax's own cuDNN check reads it; ROCm and older cards answer False)."""
    dev = jax.devices()[0]
    if dev.platform != "gpu":
        return False
    try:
        return "cuda" in dev.client.platform_version.lower() and int(str(dev.compute_capability).split(".")[0]) >= 8
    except (AttributeError, ValueError) as e:
        warnings.warn(f"could not read the GPU's platform or compute capability ({e}); attention stays on XLA's "
                      "kernel (ditjax.nn.ATTENTION_IMPLEMENTATION = 'cudnn' forces cuDNN's)")
        return False


def attention_implementation(q_shape, dtype, *, mask=None, cudnn_ok: bool | None = None):
    """What `attention` passes to jax.nn.dot_product_attention for queries of `q_shape` [..., T, H, Dh].
    cudnn_ok: whether cuDNN's kernel can run here (default: `cudnn_attention_available()`)."""
    if ATTENTION_IMPLEMENTATION != "auto":
        return ATTENTION_IMPLEMENTATION
    if jnp.dtype(dtype) not in (jnp.bfloat16, jnp.float16) or mask is not None \
            or math.prod(q_shape[:-2]) < CUDNN_MIN_ROWS:
        return None
    return "cudnn" if (cudnn_attention_available() if cudnn_ok is None else cudnn_ok) else None


def _pallas_train_attention(q_in, mask, d: int, heads: int, keys: int) -> bool:
    """Whether `attention` takes `flash_attention`'s kernels (TRAIN_ATTENTION's conditions)."""
    if TRAIN_ATTENTION == "xla":
        return False
    if TRAIN_ATTENTION not in ("pallas", "auto"):
        raise ValueError(f"nn.TRAIN_ATTENTION must be 'auto', 'xla' or 'pallas', got {TRAIN_ATTENTION!r}")
    if TRAIN_ATTENTION == "auto" and (jnp.dtype(q_in.dtype) not in (jnp.bfloat16, jnp.float16)
                                      or not cudnn_attention_available()):  # the same test: CUDA, sm80 or later
        return False  # f32 keeps the einsum path: its tiles (twice the bytes) were never compiled on a GPU
    from ditjax import flash_attention
    return DROPOUT_BITS == "hash" and mask is None and q_in.ndim == 3 \
        and flash_attention.unsupported_reason(d, heads, keys) is None


def attention(params: Params, q_in, k_in=None, v_in=None, *, heads: int, mask=None,
              dropout_rate: float = 0.0, key=None, train: bool = False):
    """Scaled dot-product multi-head attention.

    q_in [..., T, D]; k_in [..., S, Dk] (defaults to q_in: self-attention); v_in defaults to k_in, so a caller
    can add positions to queries and keys only, as the dit-policy encoder does. mask: bool broadcastable to
    [..., heads, T, S], True = attend.
    """
    k_in = q_in if k_in is None else k_in
    v_in = k_in if v_in is None else v_in
    d = params["q"]["w"].shape[1]
    if d % heads:
        raise ValueError(f"attention: width {d} is not divisible by {heads} heads")
    dh = d // heads

    def split(x):  # [..., T, D] -> [..., T, H, Dh]
        return x.reshape(*x.shape[:-1], heads, dh)

    use_dropout = train and dropout_rate > 0.0
    pallas = use_dropout and _pallas_train_attention(q_in, mask, d, heads, k_in.shape[-2])
    fused_call = not use_dropout and q_in.ndim == 3
    impl = attention_implementation((*q_in.shape[:-1], heads, dh), q_in.dtype, mask=mask) if fused_call else None
    if pallas:
        from ditjax import flash_attention
        if FLASH_QKV not in ("packed", "sliced", "separate"):
            raise ValueError(f"nn.FLASH_QKV must be 'packed', 'sliced' or 'separate', got {FLASH_QKV!r}")
        if key is None:
            raise ValueError("attention: train=True with dropout_rate > 0 needs a PRNG key")
    fuse = not (impl == "cudnn" and CUDNN_SEPARATE_QKV) and not (pallas and FLASH_QKV == "separate")
    if pallas and FLASH_QKV == "packed" and k_in is q_in:  # q/k/v read as column blocks of the fused projection
        if v_in is q_in:
            arrays, layout = (dense_concat([params["q"], params["k"], params["v"]], q_in),), ((0, 0), (0, 1), (0, 2))
        else:
            arrays = (dense_concat([params["q"], params["k"]], q_in), dense(params["v"], v_in))
            layout = ((0, 0), (0, 1), (1, 0))
        out = flash_attention.dropout_attention_packed(arrays, layout, heads=heads, rate=dropout_rate, key=key)
        return dense(params["out"], out)
    if k_in is q_in and v_in is q_in and fuse:  # self-attention: one [D, 3D] projection
        q, k, v = dense_fused([params["q"], params["k"], params["v"]], q_in)
    elif k_in is q_in and fuse:                 # positions added to queries and keys only
        (q, k), v = dense_fused([params["q"], params["k"]], q_in), dense(params["v"], v_in)
    else:
        q, k, v = dense(params["q"], q_in), dense(params["k"], k_in), dense(params["v"], v_in)
    if pallas:  # scores, softmax and mask on chip (flash_attention): the same masks as einsum_attention's
        out = flash_attention.dropout_attention(q, k, v, heads=heads, rate=dropout_rate, key=key)
    elif fused_call:
        out = jax.nn.dot_product_attention(split(q), split(k), split(v), mask=mask, implementation=impl)
        out = out.reshape(*out.shape[:-2], d)
    else:
        out = einsum_attention(q, k, v, heads=heads, mask=mask, dropout_rate=dropout_rate, key=key,
                               train=use_dropout)
    return dense(params["out"], out)


def einsum_attention(q, k, v, *, heads: int, mask=None, dropout_rate: float = 0.0, key=None, train: bool = False):
    """`attention` after its projections as einsums: q [..., T, D], k / v [..., S, D] -> [..., T, D], with
    dropout on the probabilities (the path training takes with TRAIN_ATTENTION = "xla")."""
    d = q.shape[-1]
    dh = d // heads

    def split(x):  # [..., T, D] -> [..., T, H, Dh]
        return x.reshape(*x.shape[:-1], heads, dh)
    # logits accumulated and kept in f32 (a bf16 einsum output would round them, unlike the sampling path)
    logits = jnp.einsum("...thd,...shd->...hts", split(q), split(k), preferred_element_type=jnp.float32)
    logits = logits / math.sqrt(dh)
    if mask is not None:
        logits = jnp.where(mask, logits, jnp.finfo(jnp.float32).min)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    probs = dropout(probs, dropout_rate, key=key, train=train)
    out = jnp.einsum("...hts,...shd->...thd", probs, split(v))
    return out.reshape(*out.shape[:-2], d)


# ----------------------------------------------------------------------------------------------- MLP

def gelu_tanh(x):
    return jax.nn.gelu(x, approximate=True)


def gelu_exact(x):
    return jax.nn.gelu(x, approximate=False)


def mlp_init(key, d_in: int, d_hidden: int, d_out: int | None = None) -> Params:
    k1, k2 = jax.random.split(key)
    return {"fc1": dense_init(k1, d_in, d_hidden), "fc2": dense_init(k2, d_hidden, d_in if d_out is None else d_out)}


def mlp(params: Params, x, *, activation: Callable = gelu_tanh, dropout_rate: float = 0.0,
        key=None, train: bool = False):
    """Two-layer MLP (tanh-GELU by default) with dropout after the activation."""
    h = activation(dense(params["fc1"], x))
    h = dropout(h, dropout_rate, key=key, train=train)
    return dense(params["fc2"], h)


# ----------------------------------------------------------------------------------------------- positions

def sinusoidal_table(n: int, d: int, *, max_period: float = 10000.0):
    """Fixed sin/cos positional table [n, d] (Vaswani et al. 2017): even dims sin, odd dims cos."""
    if d % 2:
        raise ValueError(f"sinusoidal_table: width {d} must be even")
    pos = jnp.arange(n, dtype=jnp.float32)[:, None]
    freq = jnp.exp(-math.log(max_period) * jnp.arange(0, d, 2, dtype=jnp.float32) / d)
    table = jnp.zeros((n, d), jnp.float32)
    table = table.at[:, 0::2].set(jnp.sin(pos * freq))
    return table.at[:, 1::2].set(jnp.cos(pos * freq))


def learned_positions_init(key, n: int, d: int, *, std: float = 0.02) -> Params:
    return {"pos": std * jax.random.normal(key, (n, d), jnp.float32)}


def learned_positions(params: Params, x_BND):
    """Add learned positions [N, D] to tokens [..., N, D]."""
    n = x_BND.shape[-2]
    if params["pos"].shape[0] != n:
        raise ValueError(f"learned_positions: table has {params['pos'].shape[0]} positions, input has {n} tokens")
    return x_BND + params["pos"].astype(x_BND.dtype)


# ----------------------------------------------------------------------------------------------- FiLM

def film_init(key, cond_dim: int, channels: int) -> Params:
    """FiLM (Perez et al. 2018) as Octo's ResNet: zero-initialised projections, so FiLM starts as the identity."""
    del key
    return {"scale": dense_init(jax.random.PRNGKey(0), cond_dim, channels, init="zeros"),
            "shift": dense_init(jax.random.PRNGKey(0), cond_dim, channels, init="zeros")}


def film(params: Params, x_NHWC, cond_NG):
    """x * (1 + scale(cond)) + shift(cond), broadcast over the spatial axes."""
    scale = dense(params["scale"], cond_NG.astype(x_NHWC.dtype))[:, None, None, :]
    shift = dense(params["shift"], cond_NG.astype(x_NHWC.dtype))[:, None, None, :]
    return x_NHWC * (1 + scale) + shift


# ----------------------------------------------------------------------------------------------- utilities

def count_params(params) -> int:
    """Total number of scalar parameters in a pytree."""
    return int(sum(x.size for x in jax.tree_util.tree_leaves(params)))


def cast_tree(tree, dtype):
    """Cast every floating leaf of a pytree (used for bf16 compute with f32 master params)."""
    return jax.tree_util.tree_map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)
