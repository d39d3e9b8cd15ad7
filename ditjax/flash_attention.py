"""Training-time attention with dropout on the probabilities as Pallas (Triton) kernels, forward and backward.

With dropout, `nn.attention` runs as einsum -> f32 logits [B, H, T, S] -> softmax -> mask -> einsum, and the
backward reads and writes those [B, H, T, S] arrays again (cuDNN's fused kernel only takes the dropout-free
path: JAX passes its dropout seed as a compile-time constant). These kernels keep each head's scores in
registers: the forward writes the output and one log-sum-exp a query row; the backward recomputes the
probabilities from them (the FlashAttention recipe) and the dropout mask from `nn.hash_bits`' formula for the
element's index in [B, H, T, S], so the masks are exactly those of the XLA path under `nn.DROPOUT_BITS = "hash"`.

Kernels (grids over row or key blocks x heads x batch; tokens padded per `TILES`: to a power of two, or to whole
blocks of 64, since Triton's tensors must be powers of two):
1. `_fwd_kernel` ("pow2"): a block of query rows against all keys in one tile; output rows and their
   log-sum-exp. `_fwd_blocks_kernel` ("blocks"): the same, looping over key blocks with an online softmax.
2. `_dkv_kernel`: a block of keys against all query rows, looping over row blocks: dK and dV.
3. `_dq_kernel`: a block of query rows, looping over key blocks: dQ.

q/k/v are [B, T, D] with head h in columns h*dh:(h+1)*dh, as the projections write them, so no transposes.
Matmuls take the compute dtype with f32 accumulation; scores, softmax and the backward's dS in f32. Lowered for
anything but CUDA, the kernels run in Pallas' interpreter (slow; tests). Under vmap (stacked training seeds)
Pallas adds a grid axis, and each instance draws its own key's masks, as the XLA path does.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ditjax import nn
from ditjax.fused_decoder import padded_tokens, pl_ds, pl_program_id

SCORE_TILE = 8192       # most f32 scores one forward program holds ([rows, padded keys]), with 4 warps
BLOCK = 64              # rows and keys per backward program and loop step
MAX_KEYS = 256          # most padded keys of the "pow2" forward, which holds a head's keys and values whole
                        # (2 x 32 KB in bf16 at 256 x 64; the largest size run on a GPU: dit_release's encoder)
# How token rows and keys are tiled: "pow2" (padded to the next power of two; the forward holds all keys in one
# tile) or "blocks" (ceil(n / BLOCK) blocks of BLOCK; the forward loops over key blocks with an online softmax):
# dit_release's 148-token encoder runs 256 x 256 score tiles under "pow2", 192 x 192 under "blocks".
TILES = "pow2"
PAD_TOKENS = False      # True: pad q/k/v to the padded token count in XLA (plain loads; copies) instead of
                        # masked loads from the unpadded arrays
_NEG = -1e30            # score of a padded key (finite: exp underflows to exactly 0)


def tiling(t: int, s: int) -> tuple[int, int, int]:
    """(block, padded rows, padded keys) the kernels run for t query rows and s keys (`TILES`)."""
    block = min(BLOCK, padded_tokens(t), padded_tokens(s))
    if TILES == "pow2":
        return block, padded_tokens(t), padded_tokens(s)
    if TILES != "blocks":
        raise ValueError(f"flash_attention.TILES must be 'pow2' or 'blocks', got {TILES!r}")
    return block, -(-t // block) * block, -(-s // block) * block


def unsupported_reason(d: int, heads: int, keys: int | None = None) -> str | None:
    """Why these kernels cannot run attention of this width, head count and key count (None: they can)."""
    if keys is not None and TILES == "pow2" and padded_tokens(keys) > MAX_KEYS:
        return f"{keys} keys pad to {padded_tokens(keys)}, more than the forward kernel holds ({MAX_KEYS})"
    if d % heads:
        return f"width {d} is not divisible by {heads} heads"
    dh = d // heads
    if dh < 16 or dh & (dh - 1):
        return f"head width {dh} is not a power of two >= 16"
    try:
        from jax.experimental import pallas  # noqa: F401
        from jax.experimental.pallas import triton  # noqa: F401
    except ImportError as e:  # pragma: no cover - jax without Pallas
        return f"jax.experimental.pallas is unavailable ({e})"
    return None


# ----------------------------------------------------------------------------------------------- kernels
# Refs arrive with the batch axis squeezed away: arrays [rows, width] (a program reads its head's columns, at
# `col` heads from the left), lse/delta [rows], key [2]. Cols are (q, k, v[, o/do]) column offsets in heads.

def _keep(key_ref, rows, cols, *, b, h, heads, t, s, threshold):
    """The dropout keep mask of score block (rows x cols) of head h of batch row b: nn.hash_bits' formula for
    the element's flat index in [B, H, T, S] (T, S the unpadded token counts)."""
    k0, k1 = key_ref[0], key_ref[1]
    base = ((b * heads + h) * t).astype(jnp.uint32)
    index = (base + rows.astype(jnp.uint32)[:, None]) * jnp.uint32(s) + cols.astype(jnp.uint32)[None, :]
    return nn.hash_of_index(index, k0, k1) < jnp.uint32(threshold)


def _scores(q, k, scale):
    return lax.dot_general(q, k, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32) * scale


def _load(ref, start, n, valid, col, dh, padded):
    """Rows [start, start + n) of head column block `col` of a [rows, width] block. Where the block holds fewer
    rows than the padded count it is an unpadded array's, so the load is masked (rows at or past `valid` read
    as 0); a padded block is read plainly (its padding rows are zeros)."""
    sl, cs = pl_ds(start, n), pl_ds(col * dh, dh)
    if ref.shape[0] >= padded:
        return ref[sl, cs]
    from jax.experimental.pallas import triton as plgpu
    rows = start + lax.broadcasted_iota(jnp.int32, (n, 1), 0)
    return plgpu.load(ref.at[sl, cs], mask=rows < valid, other=0)


def _store(ref, start, value, valid, col, padded):
    """`_load`'s counterpart: rows at or past `valid` are not written to an unpadded block."""
    n, dh = value.shape
    sl, cs = pl_ds(start, n), pl_ds(col * dh, dh)
    value = value.astype(ref.dtype)
    if ref.shape[0] >= padded:
        ref[sl, cs] = value
        return
    from jax.experimental.pallas import triton as plgpu
    rows = start + lax.broadcasted_iota(jnp.int32, (n, 1), 0)
    plgpu.store(ref.at[sl, cs], value, mask=rows < valid)


def _fwd_kernel(key_ref, q_ref, k_ref, v_ref, o_ref, lse_ref, *, heads, dh, cols_qkv, t, s, tp, sp, rate,
                threshold, rows_n):
    """"pow2": a block of query rows against all sp keys in one tile."""
    r, h, b = pl_program_id(0), pl_program_id(1), pl_program_id(2)
    cq, ck, cv = (c + h for c in cols_qkv)
    keys_n = sp
    q = _load(q_ref, r * rows_n, rows_n, t, cq, dh, tp)
    k, v = _load(k_ref, 0, keys_n, s, ck, dh, sp), _load(v_ref, 0, keys_n, s, cv, dh, sp)
    sc = _scores(q, k, 1.0 / math.sqrt(dh))
    rows = r * rows_n + lax.broadcasted_iota(jnp.int32, (rows_n,), 0)
    cols = lax.broadcasted_iota(jnp.int32, (keys_n,), 0)
    sc = jnp.where((cols < s)[None, :], sc, _NEG)
    m = sc.max(axis=1)
    p = jnp.exp(sc - m[:, None])
    total = p.sum(axis=1)
    lse_ref[...] = m + jnp.log(total)
    p = (p / total[:, None]).astype(v.dtype)  # rounded to the compute dtype as the XLA path's probabilities
    if rate > 0.0:
        keep = _keep(key_ref, rows, cols, b=b, h=h, heads=heads, t=t, s=s, threshold=threshold)
        p = jnp.where(keep, p.astype(jnp.float32) / (1.0 - rate), 0.0).astype(v.dtype)
    _store(o_ref, r * rows_n, jnp.dot(p, v, preferred_element_type=jnp.float32), t, h, tp)


def _fwd_blocks_kernel(key_ref, q_ref, k_ref, v_ref, o_ref, lse_ref, *, heads, dh, cols_qkv, t, s, tp, sp, rate,
                       threshold, rows_n):
    """"blocks": a block of query rows, looping over key blocks of rows_n with an online softmax (running
    maximum m, sum l and unnormalised output acc, rescaled by exp(m_old - m_new) as the maximum grows)."""
    r, h, b = pl_program_id(0), pl_program_id(1), pl_program_id(2)
    cq, ck, cv = (c + h for c in cols_qkv)
    scale = 1.0 / math.sqrt(dh)
    q = _load(q_ref, r * rows_n, rows_n, t, cq, dh, tp)
    rows = r * rows_n + lax.broadcasted_iota(jnp.int32, (rows_n,), 0)

    def body(j, carry):
        m, total, acc = carry
        k = _load(k_ref, j * rows_n, rows_n, s, ck, dh, sp)
        v = _load(v_ref, j * rows_n, rows_n, s, cv, dh, sp)
        cols = j * rows_n + lax.broadcasted_iota(jnp.int32, (rows_n,), 0)
        sc = jnp.where((cols < s)[None, :], _scores(q, k, scale), _NEG)
        m_new = jnp.maximum(m, sc.max(axis=1))
        alpha = jnp.exp(m - m_new)
        p = jnp.exp(sc - m_new[:, None])
        total = total * alpha + p.sum(axis=1)
        if rate > 0.0:
            keep = _keep(key_ref, rows, cols, b=b, h=h, heads=heads, t=t, s=s, threshold=threshold)
            p = jnp.where(keep, p / (1.0 - rate), 0.0)
        acc = acc * alpha[:, None] + jnp.dot(p.astype(v.dtype), v, preferred_element_type=jnp.float32)
        return m_new, total, acc
    init = (jnp.full((rows_n,), _NEG, jnp.float32), jnp.zeros((rows_n,), jnp.float32),
            jnp.zeros((rows_n, dh), jnp.float32))
    m, total, acc = lax.fori_loop(0, sp // rows_n, body, init)
    lse_ref[...] = m + jnp.log(total)
    _store(o_ref, r * rows_n, acc / total[:, None], t, h, tp)


def _probs(key_ref, q, k, lse, rows, cols, *, b, h, heads, t, s, rate, threshold, scale):
    """Recomputed probabilities p [rows, cols] (zero for padded rows and keys) and the keep mask (None: no
    dropout)."""
    p = jnp.exp(_scores(q, k, scale) - lse[:, None])
    p = jnp.where((rows < t)[:, None] & (cols < s)[None, :], p, 0.0)
    keep = _keep(key_ref, rows, cols, b=b, h=h, heads=heads, t=t, s=s, threshold=threshold) if rate > 0 else None
    return p, keep


def _dropped(x, keep, rate):
    return x if keep is None else jnp.where(keep, x / (1.0 - rate), 0.0)


def _dkv_kernel(key_ref, q_ref, k_ref, v_ref, do_ref, lse_ref, delta_ref, *out_refs, heads, dh, cols_qkv, outs,
                t, s, tp, sp, rate, threshold, block):
    """dK and dV of one key block; outs: which of out_refs takes dK and which dV (one ref when k and v are
    columns of one array)."""
    j, h, b = pl_program_id(0), pl_program_id(1), pl_program_id(2)
    cq, ck, cv = (c + h for c in cols_qkv)
    scale = 1.0 / math.sqrt(dh)
    k, v = _load(k_ref, j * block, block, s, ck, dh, sp), _load(v_ref, j * block, block, s, cv, dh, sp)
    cols = j * block + lax.broadcasted_iota(jnp.int32, (block,), 0)

    def body(i, acc):
        dk, dv = acc
        q, do = _load(q_ref, i * block, block, t, cq, dh, tp), _load(do_ref, i * block, block, t, h, dh, tp)
        sl = pl_ds(i * block, block)
        rows = i * block + lax.broadcasted_iota(jnp.int32, (block,), 0)
        p, keep = _probs(key_ref, q, k, lse_ref[sl], rows, cols, b=b, h=h, heads=heads, t=t, s=s, rate=rate,
                         threshold=threshold, scale=scale)
        pd = _dropped(p, keep, rate).astype(do.dtype)
        dv = dv + lax.dot_general(pd, do, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)
        dp = _dropped(_scores(do, v, 1.0), keep, rate)
        ds = (p * (dp - delta_ref[sl][:, None])).astype(q.dtype)
        dk = dk + lax.dot_general(ds, q, (((0,), (0,)), ((), ())), preferred_element_type=jnp.float32)
        return dk, dv
    zero = jnp.zeros((block, dh), jnp.float32)
    dk, dv = lax.fori_loop(0, tp // block, body, (zero, zero))
    _store(out_refs[outs[0]], j * block, dk * scale, s, ck, sp)
    _store(out_refs[outs[1]], j * block, dv, s, cv, sp)


def _dq_kernel(key_ref, q_ref, k_ref, v_ref, do_ref, lse_ref, delta_ref, *refs, heads, dh, cols_qkv, t, s, tp, sp,
               rate, threshold, block):
    """dQ of one row block; refs: (the aliased gradient buffer it completes, if any, then) the output."""
    r, h, b = pl_program_id(0), pl_program_id(1), pl_program_id(2)
    cq, ck, cv = (c + h for c in cols_qkv)
    scale = 1.0 / math.sqrt(dh)
    q, do = _load(q_ref, r * block, block, t, cq, dh, tp), _load(do_ref, r * block, block, t, h, dh, tp)
    lse, delta = lse_ref[...], delta_ref[...]
    rows = r * block + lax.broadcasted_iota(jnp.int32, (block,), 0)

    def body(j, dq):
        k, v = _load(k_ref, j * block, block, s, ck, dh, sp), _load(v_ref, j * block, block, s, cv, dh, sp)
        cols = j * block + lax.broadcasted_iota(jnp.int32, (block,), 0)
        p, keep = _probs(key_ref, q, k, lse, rows, cols, b=b, h=h, heads=heads, t=t, s=s, rate=rate,
                         threshold=threshold, scale=scale)
        dp = _dropped(_scores(do, v, 1.0), keep, rate)
        ds = (p * (dp - delta[:, None])).astype(k.dtype)
        return dq + jnp.dot(ds, k, preferred_element_type=jnp.float32)
    dq = lax.fori_loop(0, sp // block, body, jnp.zeros((block, dh), jnp.float32))
    _store(refs[-1], r * block, dq * scale, t, cq, tp)


# ----------------------------------------------------------------------------------------------- calls

def _pallas(kernel, grid, in_specs, out_specs, out_shape, operands, interpret, aliases=None, num_warps=4):
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plgpu
    return pl.pallas_call(kernel, out_shape=out_shape, grid=grid, in_specs=in_specs, out_specs=out_specs,
                          input_output_aliases=aliases or {},
                          compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=2),
                          interpret=interpret)(*operands)


# BlockSpecs of grid (blocks, heads, B). The first axis varies fastest in launch order, so the programs that
# share a head's keys and values run together and find them in L2. Arrays [B, rows, width]: a program's block is its
# batch row, whole (it indexes its rows and its head's columns inside: pointer arithmetic, nothing is copied).
def _rows_spec(x):
    from jax.experimental import pallas as pl
    return pl.BlockSpec((None, *x.shape[1:]), lambda i, h, b: (b, 0, 0))


def _vector_spec(rows, row_axis):  # [B, H, padded rows] -> the program's (rows,) block
    from jax.experimental import pallas as pl
    return pl.BlockSpec((None, None, rows), lambda i, h, b: (b, h, i if row_axis else 0))


def _key_spec():
    from jax.experimental import pallas as pl
    return pl.BlockSpec((2,), lambda i, h, b: (0,))


def _pad_rows(x, n):
    return x if x.shape[1] == n else jnp.pad(x, ((0, 0), (0, n - x.shape[1]), (0, 0)))


def _forward(arrays, layout, key_data, heads, rate, t, s, interpret):
    (aq, cq), (ak, ck), (av, cv) = layout
    bsz, d = arrays[aq].shape[0], arrays[aq].shape[2] // _width_in_d(layout, aq)
    dh = d // heads
    block, tp, sp = tiling(t, s)
    rows = min(tp, max(16, SCORE_TILE // sp)) if TILES == "pow2" else block
    q, k, v = arrays[aq], arrays[ak], arrays[av]
    kernel = functools.partial(_fwd_kernel if TILES == "pow2" else _fwd_blocks_kernel, heads=heads, dh=dh,
                               cols_qkv=(cq * heads, ck * heads, cv * heads), t=t, s=s, tp=tp, sp=sp, rate=rate,
                               threshold=nn.hash_keep_threshold(rate), rows_n=rows)
    o_shape = jax.ShapeDtypeStruct((bsz, q.shape[1], d), q.dtype)
    return _pallas(kernel, (tp // rows, heads, bsz), [_key_spec(), _rows_spec(q), _rows_spec(k), _rows_spec(v)],
                   (_rows_spec(o_shape), _vector_spec(rows, True)),
                   (o_shape, jax.ShapeDtypeStruct((bsz, heads, tp), jnp.float32)), (key_data, q, k, v), interpret)


def _width_in_d(layout, a):
    """How many D-wide column blocks array a holds: the roles (q, k, v) it serves."""
    return sum(1 for ai, _ in layout if ai == a)


def _backward(arrays, layout, key_data, o, lse, do, heads, rate, t, s, interpret):
    (aq, cq), (ak, ck), (av, cv) = layout
    bsz, rows_q, d = o.shape
    dh = d // heads
    block, tp, sp = tiling(t, s)
    do = _pad_rows(do, rows_q)
    # delta_i = sum_j P_ij dP_ij = rowsum(dO * O) per head (also with dropout: O = (P * M) V, dP = (dO V^T) * M)
    delta = (do.astype(jnp.float32) * o.astype(jnp.float32)).reshape(bsz, rows_q, heads, dh).sum(-1)
    delta = jnp.pad(delta.transpose(0, 2, 1), ((0, 0), (0, 0), (0, tp - rows_q)))
    kw = dict(heads=heads, dh=dh, cols_qkv=(cq * heads, ck * heads, cv * heads), t=t, s=s, tp=tp, sp=sp, rate=rate,
              threshold=nn.hash_keep_threshold(rate), block=block)
    q, k, v = arrays[aq], arrays[ak], arrays[av]
    ops = [key_data, q, k, v, do, lse, delta]
    specs = [_key_spec(), _rows_spec(q), _rows_spec(k), _rows_spec(v), _rows_spec(do), _vector_spec(tp, False),
             _vector_spec(tp, False)]
    kv_arrays = sorted({ak, av})   # the gradient buffers the dK/dV kernel writes
    kv_shapes = tuple(jax.ShapeDtypeStruct(arrays[a].shape, arrays[a].dtype) for a in kv_arrays)
    grads = _pallas(functools.partial(_dkv_kernel, outs=(kv_arrays.index(ak), kv_arrays.index(av)), **kw),
                    (sp // block, heads, bsz), specs, tuple(_rows_spec(x) for x in kv_shapes), kv_shapes, ops,
                    interpret)
    grads = dict(zip(kv_arrays, grads))
    specs[5:] = [_vector_spec(block, True), _vector_spec(block, True)]
    q_shape = jax.ShapeDtypeStruct(q.shape, q.dtype)
    if aq in grads:  # q's columns complete a buffer the dK/dV kernel began: written in place
        ops, specs = ops + [grads[aq]], specs + [_rows_spec(q_shape)]
        grads[aq] = _pallas(functools.partial(_dq_kernel, **kw), (tp // block, heads, bsz), specs,
                            _rows_spec(q_shape), q_shape, ops, interpret, aliases={len(ops) - 1: 0})
    else:
        grads[aq] = _pallas(functools.partial(_dq_kernel, **kw), (tp // block, heads, bsz), specs,
                            _rows_spec(q_shape), q_shape, ops, interpret)
    return tuple(grads[a] for a in range(len(arrays)))


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 3, 4, 5, 6, 7))
def _attention(arrays, layout, key_data, heads, rate, t, s, interpret):
    o, _ = _forward(arrays, layout, key_data, heads, rate, t, s, interpret)
    return o[:, :t]


def _attention_fwd(arrays, layout, key_data, heads, rate, t, s, interpret):
    o, lse = _forward(arrays, layout, key_data, heads, rate, t, s, interpret)
    return o[:, :t], (arrays, key_data, o, lse)


def _attention_bwd(layout, heads, rate, t, s, interpret, res, do):
    arrays, key_data, o, lse = res
    grads = _backward(arrays, layout, key_data, o, lse, do, heads, rate, t, s, interpret)
    return grads, np.zeros(key_data.shape, jax.dtypes.float0)


_attention.defvjp(_attention_fwd, _attention_bwd)


def dropout_attention(q_BTD, k_BSD, v_BSD, *, heads: int, rate: float, key, interpret: bool | None = None):
    """softmax(q k^T / sqrt(dh)) with inverted dropout at `rate` on the probabilities, times v, per head.

    q_BTD [B, T, D], k_BSD / v_BSD [B, S, D] (the projections' output, head h in columns h*dh:(h+1)*dh), in the
    compute dtype; key: one PRNG key (raw uint32[2] or typed). Returns [B, T, D]. The masks are those of
    `nn.attention`'s XLA path with `nn.DROPOUT_BITS = "hash"`. interpret=None: Triton when lowered for CUDA,
    Pallas' interpreter on any other platform.
    """
    if q_BTD.ndim != 3 or k_BSD.ndim != 3 or v_BSD.shape != k_BSD.shape or q_BTD.shape[0] != k_BSD.shape[0] \
            or q_BTD.shape[2] != k_BSD.shape[2]:
        raise ValueError(f"dropout_attention: expected q [B, T, D] and k, v [B, S, D], got q {q_BTD.shape}, "
                         f"k {k_BSD.shape}, v {v_BSD.shape}")
    return dropout_attention_packed((q_BTD, k_BSD, v_BSD), ((0, 0), (1, 0), (2, 0)), heads=heads, rate=rate,
                                    key=key, interpret=interpret)


def dropout_attention_packed(arrays, layout, *, heads: int, rate: float, key, interpret: bool | None = None):
    """`dropout_attention` on q, k and v read as column blocks of the given arrays, so that a fused projection's
    output needs no slicing (XLA would copy each slice out for the kernel), and the gradient comes back as one
    array per input array (no concatenation for the fused projection's backward).

    arrays: [B, rows, n * D] arrays; layout: ((array, block) of q, of k, of v), block counting D-wide column
    blocks from the left. Self-attention on one [B, T, 3D] projection: ((0, 0), (0, 1), (0, 2)); the encoder's
    positions on queries and keys only, [B, T, 2D] and [B, T, D]: ((0, 0), (0, 1), (1, 0)).
    """
    arrays = tuple(arrays)
    layout = tuple((int(a), int(c)) for a, c in layout)
    if len(layout) != 3 or any(not 0 <= a < len(arrays) for a, _ in layout):
        raise ValueError(f"dropout_attention: layout must name an array for each of q, k, v, got {layout}")
    if any(x.ndim != 3 or x.shape[0] != arrays[0].shape[0] for x in arrays):
        raise ValueError(f"dropout_attention: arrays must be [B, rows, width] with one B, got "
                         f"{[x.shape for x in arrays]}")
    if any(x.dtype != arrays[0].dtype for x in arrays):
        raise ValueError(f"dropout_attention: arrays of one dtype needed, got {[str(x.dtype) for x in arrays]}")
    d = arrays[layout[0][0]].shape[2] // _width_in_d(layout, layout[0][0])
    for a, x in enumerate(arrays):
        blocks = sorted(c for ai, c in layout if ai == a)
        if blocks != list(range(len(blocks))) or x.shape[2] != d * len(blocks):
            raise ValueError(f"dropout_attention: array {a} of width {x.shape[2]} must hold exactly the D = {d} "
                             f"wide blocks {blocks} of the layout {layout}")
    t, s = arrays[layout[0][0]].shape[1], arrays[layout[1][0]].shape[1]
    if arrays[layout[2][0]].shape[1] != s:
        raise ValueError(f"dropout_attention: keys and values need the same length, got {s} and "
                         f"{arrays[layout[2][0]].shape[1]}")
    why = unsupported_reason(d, heads, s)
    if why:
        raise ValueError(f"dropout_attention: {why}")
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"dropout_attention: rate must be in [0, 1), got {rate}")
    b = arrays[0].shape[0]
    if b * heads * t * s >= 2 ** 32:
        raise ValueError(f"dropout_attention: {b * heads * t * s} scores do not fit a 32-bit counter")
    key_data = nn.hash_key_words(key, "dropout_attention")
    if PAD_TOKENS:
        _, tp, sp = tiling(t, s)
        arrays = tuple(_pad_rows(x, tp if a == layout[0][0] else sp) for a, x in enumerate(arrays))

    def run(arrays, key_data, interp):
        return _attention(arrays, layout, key_data, heads, float(rate), t, s, interp)
    if interpret is None:  # decided when lowering: Triton for CUDA, the interpreter anywhere else
        return jax.lax.platform_dependent(arrays, key_data, cuda=lambda a, k: run(a, k, False),
                                          default=lambda a, k: run(a, k, True))
    return run(arrays, key_data, bool(interpret))
