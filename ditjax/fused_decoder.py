"""The adaLN decoder at sampling time as Pallas (Triton) kernels: four per block instead of about fifteen.

At batch 1 a policy call is launch-bound: about 1,200 kernels of 2-3 us each, 450 of them GEMMs and about
600 elementwise fusions around them (benchmarks/NOTES.md, latency). This block is one kernel per dependent
matmul stage, with the layer norms, modulations, bias, GELU, gates and residuals fused into them:

1. `_attn_kernel`, grid (B, heads): LayerNorm 1, shift/scale, the head's q/k/v projections, softmax attention
   over the valid tokens; writes the head's [T, dh] slice of the attention output.
2. `_out_kernel`, grid (B, D / n_tile): the output projection, its gate and the residual add.
3. `_proj_kernel`, grid (B, ffn / n_tile): LayerNorm 2, shift/scale, linear1 and GELU.
4. `_out_kernel` again, for linear2, its gate and the residual add.

Column tiles are narrow at batch 1 (16-32 programs per kernel at width 512) and widen with the batch up to
`WIDE_TILE` (`_column_tile`), since each column tile re-reads its program's whole input.

With `SPLIT_QKV` (or `adaln_block(..., split_qkv=True)`) kernel 1 is two: the q/k/v projection over 3D / out_tile
column tiles (more programs at batch 1 than the heads), then attention alone, grid (B, heads). With `ROW_TILE`
(`row_tile=`) every kernel but the unsplit attention also splits its token rows over programs.

`ddim_sample` runs the whole denoising loop on them, with `_step_kernel` as the fifth kind: the output head,
the DDIM update and the next step's action tokens in one kernel, so a DDIM step is 4 x blocks + 1 kernels.

Eval mode only (no dropout), for the planned decoders (`dit.decode_planned`): the six modulation vectors come
from the sampling plan. Tokens are padded to a power of two (Triton's tile rule); padded keys are masked out
of the softmax and padded rows are dropped by the caller. Matmuls take the compute dtype with f32
accumulation; norms and softmax run in f32; the residual stream is stored in the compute dtype, as in
`dit_decoder.adaln_body`. Lowered for anything but CUDA, the kernels run in Pallas' interpreter (slow; tests).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import lax

from ditjax.diffusion import ddim_alpha_bars
from ditjax.dit_decoder import MODULATIONS

TILE = 64            # default width of the K and N tiles every kernel loops over
SPLIT_QKV = False    # default layout: q/k/v projections inside the attention kernel (True: a kernel of their own)
OUT_TILE = None      # default column tile of the kernels that write width D (None: `_out_tile`'s rule)
ROW_TILE = None      # default token rows per program (None: all of them)
WIDE_TILE = 128      # the widest column tile the default rule picks (at large batch)
TARGET_PROGRAMS = 264  # programs per kernel the default column tiles aim for: two per SM of an H100 (132 SMs)
LN_EPS = 1e-5        # nn.layer_norm's default
_NEG = -1e30         # softmax mask value for padded keys (finite: exp underflows to exactly 0)


def padded_tokens(t: int) -> int:
    """The token count the kernels run on: the next power of two, at least 16 (Triton's smallest dot)."""
    return max(16, 1 << (t - 1).bit_length())


def pick_tile(d: int, ffn: int) -> int:
    """The widest tile up to TILE that divides both widths (16 if none does; `unsupported_reason` says so)."""
    tile = TILE
    while tile > 16 and (d % tile or ffn % tile):
        tile //= 2
    return tile


def unsupported_reason(d: int, heads: int, ffn: int, tile: int | None = None) -> str | None:
    """Why these kernels cannot run a decoder of this width with this tile (None: they can)."""
    tile = pick_tile(d, ffn) if tile is None else tile

    def pow2(n):
        return n >= 16 and n & (n - 1) == 0
    if d % heads:
        return f"width {d} is not divisible by {heads} heads"
    if not pow2(d // heads):
        return f"head width {d // heads} is not a power of two >= 16"
    if not pow2(tile):
        return f"tile {tile} is not a power of two >= 16"
    if d % tile or ffn % tile:
        return f"width {d} and ffn width {ffn} must be multiples of the tile, {tile}"
    try:
        from jax.experimental import pallas  # noqa: F401
        from jax.experimental.pallas import triton  # noqa: F401
    except ImportError as e:  # pragma: no cover - jax without Pallas
        return f"jax.experimental.pallas is unavailable ({e})"
    return None


# ----------------------------------------------------------------------------------------------- kernels
# Refs arrive with the batch axis squeezed away: x [Tp, D], plan [M, D], weights whole.

def _ln_stats(x_ref, width, tile):
    """Per-row mean and 1/std of x_ref [Tp, width] in f32, two passes over tile-wide column blocks."""
    rows = x_ref.shape[0]
    n = width // tile

    def sum_body(c, s):
        return s + x_ref[:, pl_ds(c * tile, tile)].astype(jnp.float32).sum(axis=1)
    mean = lax.fori_loop(0, n, sum_body, jnp.zeros((rows,), jnp.float32)) / width

    def var_body(c, s):
        dev = x_ref[:, pl_ds(c * tile, tile)].astype(jnp.float32) - mean[:, None]
        return s + (dev * dev).sum(axis=1)
    var = lax.fori_loop(0, n, var_body, jnp.zeros((rows,), jnp.float32)) / width
    return mean, lax.rsqrt(var + LN_EPS)


def _modulated_tile(x_ref, c, tile, mean, rstd, norm_refs, plan_ref, shift_row, dtype):
    """Column block c of layer_norm(x) * scale + shift (scale is the plan row after shift), in dtype."""
    sl = pl_ds(c * tile, tile)
    y = (x_ref[:, sl].astype(jnp.float32) - mean[:, None]) * rstd[:, None]
    if norm_refs is not None:
        w_ref, b_ref = norm_refs
        y = y * w_ref[sl].astype(jnp.float32)[None] + b_ref[sl].astype(jnp.float32)[None]
    # The reference's modulation is x * scale + shift, rounded to the compute dtype like adaln_body's.
    y = y.astype(dtype).astype(jnp.float32)
    y = y * plan_ref[shift_row + 1, sl].astype(jnp.float32)[None] + plan_ref[shift_row, sl].astype(jnp.float32)[None]
    return y.astype(dtype)


def _dot(a, b):
    return jnp.dot(a, b, preferred_element_type=jnp.float32)


def _attn_kernel(x_ref, plan_ref, *refs, row, t_valid, dh, has_norm, dtype, tile):
    norm, refs = _norm_refs(refs, has_norm)
    wq_ref, bq_ref, wk_ref, bk_ref, wv_ref, bv_ref, o_ref = refs
    h = pl_program_id(1)
    hs = pl_ds(h * dh, dh)
    rows, width = x_ref.shape
    mean, rstd = _ln_stats(x_ref, width, tile)

    def proj_body(c, acc):
        q, k, v = acc
        xm = _modulated_tile(x_ref, c, tile, mean, rstd, norm, plan_ref, row, dtype)
        ks = pl_ds(c * tile, tile)
        return (q + _dot(xm, wq_ref[ks, hs]), k + _dot(xm, wk_ref[ks, hs]), v + _dot(xm, wv_ref[ks, hs]))
    zero = jnp.zeros((rows, dh), jnp.float32)
    q, k, v = lax.fori_loop(0, width // tile, proj_body, (zero, zero, zero))
    # Biases added in f32, then rounded to the compute dtype as the XLA path's projections are.
    q = (q + bq_ref[hs].astype(jnp.float32)[None]).astype(dtype)
    k = (k + bk_ref[hs].astype(jnp.float32)[None]).astype(dtype)
    v = (v + bv_ref[hs].astype(jnp.float32)[None]).astype(dtype)
    o_ref[:, hs] = _attend(q, k, v, t_valid).astype(o_ref.dtype)


def _attend(q, k, v, t_valid):
    """softmax(q k^T / sqrt(dh)) v over the first t_valid keys, f32 scores, in v's dtype for the last matmul."""
    dh = q.shape[1]
    s = lax.dot_general(q, k, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32) / math.sqrt(dh)
    key_ok = lax.broadcasted_iota(jnp.int32, (q.shape[0], k.shape[0]), 1) < t_valid
    s = jnp.where(key_ok, s, _NEG)
    p = jnp.exp(s - s.max(axis=1, keepdims=True))
    p = p / p.sum(axis=1, keepdims=True)
    return _dot(p.astype(v.dtype), v)


def _attn_core_kernel(qkv_ref, o_ref, *, t_valid, dh):
    """The split layout's attention (grid (B, heads, row tiles)): the head's q for the program's query rows, its k
    and v for all rows, read from the projection's [Tp, 3D]."""
    h, r = pl_program_id(1), pl_program_id(2)
    rt, d = o_ref.shape
    q = qkv_ref[pl_ds(r * rt, rt), pl_ds(h * dh, dh)]
    k, v = (qkv_ref[:, pl_ds(j * d + h * dh, dh)] for j in (1, 2))
    o_ref[:, pl_ds(h * dh, dh)] = _attend(q, k, v, t_valid).astype(o_ref.dtype)


def _out_kernel(a_ref, x_ref, plan_ref, w_ref, b_ref, out_ref, *, gate_row, tile, n_tile):
    """out = x + gate * (a @ W + b) on the program's n_tile output columns (K in tile-wide steps)."""
    n = pl_program_id(1)
    ns = pl_ds(n * n_tile, n_tile)
    rows, k_width = a_ref.shape

    def body(c, acc):
        ks = pl_ds(c * tile, tile)
        return acc + _dot(a_ref[:, ks], w_ref[ks, ns])
    y = lax.fori_loop(0, k_width // tile, body, jnp.zeros((rows, n_tile), jnp.float32))
    y = (y + b_ref[ns].astype(jnp.float32)[None]).astype(out_ref.dtype).astype(jnp.float32)
    g = plan_ref[gate_row, ns].astype(jnp.float32)[None]
    gated = (y * g).astype(out_ref.dtype).astype(jnp.float32)
    out_ref[:, ns] = (x_ref[:, ns].astype(jnp.float32) + gated).astype(out_ref.dtype)


def _proj_kernel(x_ref, plan_ref, *refs, row, has_norm, dtype, tile, n_tile, gelu):
    """LayerNorm + shift/scale, then (x @ W + b) on the program's n_tile output columns, GELU if asked."""
    norm, refs = _norm_refs(refs, has_norm)
    w_ref, b_ref, h_ref = refs
    n = pl_program_id(1)
    ns = pl_ds(n * n_tile, n_tile)
    rows, width = x_ref.shape
    mean, rstd = _ln_stats(x_ref, width, tile)

    def body(c, acc):
        xm = _modulated_tile(x_ref, c, tile, mean, rstd, norm, plan_ref, row, dtype)
        return acc + _dot(xm, w_ref[pl_ds(c * tile, tile), ns])
    y = lax.fori_loop(0, width // tile, body, jnp.zeros((rows, n_tile), jnp.float32))
    y = (y + b_ref[ns].astype(jnp.float32)[None]).astype(dtype)
    h_ref[:, ns] = (_gelu_tanh(y.astype(jnp.float32)) if gelu else y).astype(h_ref.dtype)


# Pallas names are bound lazily, so importing ditjax never requires Pallas.
def pl_ds(start, size):
    from jax.experimental import pallas as pl
    return pl.ds(start, size)


def pl_program_id(axis):
    from jax.experimental import pallas as pl
    return pl.program_id(axis)


# ----------------------------------------------------------------------------------------------- the block

def _call(kernel, grid, operands, kinds, out, *, interpret, num_warps, row_tile=None):
    """pallas_call over grid (batch, columns[, row tiles]); kinds[i] says what a program sees of operand i:
    "batch" its batch row, "rows" its row tile of its batch row (row_tile rows), "whole" all of it.

    out: one ShapeDtypeStruct or a tuple of them, each with a batch axis; a program sees its row tile of its
    batch row when row_tile is given, else its batch row."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plgpu

    def spec(x, kind):
        n = len(x.shape)
        if kind == "rows":
            return pl.BlockSpec((None, row_tile, *x.shape[2:]), lambda b, j, r=0: (b, r) + (0,) * (n - 2))
        if kind == "batch":
            return pl.BlockSpec((None, *x.shape[1:]), lambda b, j, r=0: (b,) + (0,) * (n - 1))
        return pl.BlockSpec(x.shape, lambda b, j, r=0: (0,) * n)
    out_kind = "rows" if row_tile else "batch"
    return pl.pallas_call(
        kernel, out_shape=out, grid=grid,
        in_specs=[spec(x, k) for x, k in zip(operands, kinds)],
        out_specs=tuple(spec(o, out_kind) for o in out) if isinstance(out, tuple) else spec(out, out_kind),
        compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=2),
        interpret=interpret)(*operands)


def _kinds(ops, *lead):
    """`_call`'s operand kinds: the leading operands as named, every operand after them (the weights) whole."""
    return [*lead] + ["whole"] * (len(ops) - len(lead))


def _out_tile(tile: int, d: int, out_tile: int | None = None, batch: int = 1) -> int:
    """Column tile of the kernels that write width d: out_tile, else `OUT_TILE`, else `_column_tile` from a base
    narrower than `tile`, so that d = 512 still spreads over 16 programs at batch 1 (each reads its whole
    [Tp, K] input; the matmul is too small to fill the card otherwise)."""
    out_tile = OUT_TILE if out_tile is None else out_tile
    return _column_tile(max(16, min(tile, d // 16)), d, batch) if out_tile is None else out_tile


def _column_tile(base: int, width: int, batch: int) -> int:
    """base, widened (up to WIDE_TILE, dividing width) while batch x width / tile still gives TARGET_PROGRAMS
    programs: every column tile re-reads the program's whole input, so at large batch narrow tiles multiply the
    activation traffic (at 1,024 worlds, 32-column tiles of linear2 re-read its 0.5 GB input 16 times a block)."""
    n = base
    while 2 * n <= WIDE_TILE and width % (2 * n) == 0 and batch * (width // (2 * n)) >= TARGET_PROGRAMS:
        n *= 2
    return n


def _warps(n_tile: int) -> int:
    return 8 if n_tile >= 128 else 4   # a [Tp, 128] f32 accumulator is 128 registers a thread at four warps


def _norm_refs(refs, has_norm):
    """Split a kernel's refs into the LayerNorm's (scale, bias) refs, or None, and the rest."""
    if has_norm:
        nw_ref, nb_ref, *rest = refs
        return (nw_ref, nb_ref), rest
    return None, list(refs)


def adaln_block(params, x_BTD, plan_BMD, shift_row: int, *, heads: int, t_valid: int, tile: int | None = None,
                split_qkv: bool | None = None, out_tile: int | None = None, row_tile: int | None = None,
                interpret: bool | None = None):
    """One adaLN decoder block on padded tokens x [B, Tp, D] (Tp = `padded_tokens(t_valid)`).

    plan_BMD holds the block's six modulation vectors at rows shift_row .. shift_row + 5 in
    `dit_decoder.MODULATIONS` order (the layout of `dit.decode_plan`). Rows t_valid.. of x are padding: they
    are never attended to and their outputs are meaningless. split_qkv (None: `SPLIT_QKV`): the q/k/v
    projection as a kernel of its own over 3D / out_tile column tiles, then attention alone (five kernels);
    params may then carry `self_attn["qkv"]` from `prepare_blocks`. out_tile (None: `OUT_TILE`, else the
    `_out_tile` rule): column tile of the kernels that write width D. row_tile (None: `ROW_TILE`, else all Tp
    rows): the token rows per program of every kernel but the unsplit attention (their rows are independent;
    a smaller tile gives more programs at batch 1). interpret=None: Triton when lowered for
    CUDA, Pallas' interpreter on any other platform.
    """
    b, tp, d = x_BTD.shape
    ffn_w = params["linear1"]["w"].shape[1]
    tile = pick_tile(d, ffn_w) if tile is None else tile
    split_qkv = SPLIT_QKV if split_qkv is None else split_qkv
    n_tile = _out_tile(tile, d, out_tile, b)
    row_tile = ROW_TILE if row_tile is None else row_tile
    rt = tp if row_tile is None else row_tile
    if tp != padded_tokens(t_valid):
        raise ValueError(f"fused decoder block: {tp} token rows for {t_valid} valid tokens; pad to "
                         f"{padded_tokens(t_valid)} (padded_tokens)")
    why = (unsupported_reason(d, heads, ffn_w, tile) or _tile_reason(n_tile, d, "output tile", "the width")
           or _tile_reason(rt, tp, "row tile", "the padded tokens"))
    if why:
        raise ValueError(f"fused decoder block: {why}; use the XLA path (sample(..., fused=False))")
    if interpret is None:  # decided when lowering: Triton for CUDA, the interpreter anywhere else
        def run(interp):
            return adaln_block(params, x_BTD, plan_BMD, shift_row, heads=heads, t_valid=t_valid, tile=tile,
                               split_qkv=split_qkv, out_tile=n_tile, row_tile=rt, interpret=interp)
        return lax.platform_dependent(cuda=lambda: run(False), default=lambda: run(True))
    dtype = x_BTD.dtype
    dh = d // heads

    def w(p):
        return p["w"].astype(dtype)

    def bias(p):
        return p["b"].astype(dtype)

    def norm_ops(name):
        n = params[name]
        return [n["scale"], n["bias"]] if "scale" in n else []

    sa = params["self_attn"]
    rows = tp // rt
    call = functools.partial(_call, interpret=interpret)
    rcall = functools.partial(_call, interpret=interpret, row_tile=rt)   # grid (B, columns, row tiles)

    def grid(cols):
        return (b, cols, rows)
    n1 = norm_ops("norm1")
    if split_qkv:
        qkv = sa["qkv"] if "qkv" in sa else _concat_qkv(sa)
        ops = [x_BTD, plan_BMD, *n1, w(qkv), bias(qkv)]
        proj = rcall(functools.partial(_proj_kernel, row=shift_row, has_norm=bool(n1), dtype=dtype, tile=tile,
                                       n_tile=n_tile, gelu=False),
                     grid(3 * d // n_tile), ops, _kinds(ops, "rows", "batch"),
                     jax.ShapeDtypeStruct((b, tp, 3 * d), dtype), num_warps=_warps(n_tile))
        attn = rcall(functools.partial(_attn_core_kernel, t_valid=t_valid, dh=dh), grid(heads), [proj], ["batch"],
                     jax.ShapeDtypeStruct((b, tp, d), dtype), num_warps=4)
    else:  # all rows in one program: its k and v need every row
        ops = [x_BTD, plan_BMD, *n1, w(sa["q"]), bias(sa["q"]), w(sa["k"]), bias(sa["k"]), w(sa["v"]),
               bias(sa["v"])]
        attn = call(functools.partial(_attn_kernel, row=shift_row, t_valid=t_valid, dh=dh, has_norm=bool(n1),
                                      dtype=dtype, tile=tile),
                    (b, heads), ops, _kinds(ops, "batch", "batch"),
                    jax.ShapeDtypeStruct((b, tp, d), dtype), num_warps=8)
    ops = [attn, x_BTD, plan_BMD, w(sa["out"]), bias(sa["out"])]
    x1 = rcall(functools.partial(_out_kernel, gate_row=shift_row + 2, tile=tile, n_tile=n_tile), grid(d // n_tile),
               ops, _kinds(ops, "rows", "rows", "batch"),
               jax.ShapeDtypeStruct((b, tp, d), dtype), num_warps=_warps(n_tile))
    n2 = norm_ops("norm2")
    ops = [x1, plan_BMD, *n2, w(params["linear1"]), bias(params["linear1"])]
    h_tile = _column_tile(tile, ffn_w, b)
    hid = rcall(functools.partial(_proj_kernel, row=shift_row + 3, has_norm=bool(n2), dtype=dtype, tile=tile,
                                  n_tile=h_tile, gelu=True),
                grid(ffn_w // h_tile), ops, _kinds(ops, "rows", "batch"),
                jax.ShapeDtypeStruct((b, tp, ffn_w), dtype), num_warps=_warps(h_tile))
    ops = [hid, x1, plan_BMD, w(params["linear2"]), bias(params["linear2"])]
    return rcall(functools.partial(_out_kernel, gate_row=shift_row + 5, tile=tile, n_tile=n_tile), grid(d // n_tile),
                 ops, _kinds(ops, "rows", "rows", "batch"),
                 jax.ShapeDtypeStruct((b, tp, d), dtype), num_warps=_warps(n_tile))


def _tile_reason(n: int, of: int, what: str, of_what: str) -> str | None:
    if n < 16 or n & (n - 1) or of % n:
        return f"{what} {n} must be a power of two >= 16 dividing {of_what}, {of}"
    return None


def _concat_qkv(sa):
    return {"w": jnp.concatenate([sa[n]["w"] for n in "qkv"], axis=1),
            "b": jnp.concatenate([sa[n]["b"] for n in "qkv"])}


def prepare_blocks(blocks, dtype, split_qkv: bool | None = None):
    """The decoder blocks' params cast to dtype once, with the split layout's q/k/v weights concatenated,
    so a loop over DDIM steps does neither per step."""
    split_qkv = SPLIT_QKV if split_qkv is None else split_qkv

    def cast(layer):  # the kernels' dense layers only: norms keep their dtype, as in the XLA block
        return {k: v.astype(dtype) for k, v in layer.items()}
    out = []
    for p in blocks:
        sa = {n: cast(p["self_attn"][n]) for n in ("q", "k", "v", "out")}
        if split_qkv:
            sa["qkv"] = _concat_qkv(sa)
        out.append({**p, "self_attn": sa, "linear1": cast(p["linear1"]), "linear2": cast(p["linear2"])})
    return out


# ----------------------------------------------------------------------------------------------- the DDIM step
# Between two passes through the blocks, the XLA path runs about ten more kernels: the output head (modulate,
# linear), the DDIM update, the next step's action tokens (linear, GELU, linear, positions) and the padding.
# `_step_kernel` is all of them: the head and the update are recomputed by each program (a [Tp, d] x [d, A]
# matmul), which then writes its column tile of the next tokens; program 0 also writes the new x.

def _step_kernel(h_ref, plan_ref, x_ref, coef_ref, k_ref, lw_ref, lb_ref, w1_ref, b1_ref, w2_ref, b2_ref,
                 pos_ref, x_out_ref, tok_ref, *, tile, n_tile, dtype, clip):
    j = pl_program_id(1)
    rows, width = h_ref.shape
    a_pad = x_ref.shape[1]

    shift_row = plan_ref.shape[0] - 2  # the plan's last two rows: the head's shift, then its scale

    def head_body(c, acc):  # final_apply: (h * scale + shift) @ W + b, the modulation in the compute dtype
        sl = pl_ds(c * tile, tile)
        hm = (h_ref[:, sl].astype(jnp.float32) * plan_ref[shift_row + 1, sl].astype(jnp.float32)[None]).astype(dtype)
        hm = (hm.astype(jnp.float32) + plan_ref[shift_row, sl].astype(jnp.float32)[None]).astype(dtype)
        return acc + _dot(hm, lw_ref[sl, :])
    eps = lax.fori_loop(0, width // tile, head_body, jnp.zeros((rows, a_pad), jnp.float32))
    eps = (eps + lb_ref[...].astype(jnp.float32)[None]).astype(dtype).astype(jnp.float32)
    # this step's [sqrt(abar_t), sqrt(1 - abar_t), sqrt(abar_prev), sqrt(1 - abar_prev)] (diffusion.ddim_step)
    row = coef_ref[k_ref[0], :]
    lane = lax.broadcasted_iota(jnp.int32, row.shape, 0)
    c = [jnp.sum(jnp.where(lane == i, row, 0.0)) for i in range(4)]
    x0 = (x_ref[...] - c[1] * eps) / c[0]
    if clip is not None:
        x0 = jnp.clip(x0, -clip, clip)
    x_new = c[2] * x0 + c[3] * eps

    @pl_when(j == 0)
    def _():
        x_out_ref[...] = x_new

    # dit._action_tokens of x_new: fc2(gelu(fc1(x))) + dec_pos, for this program's columns
    g = _dot(x_new.astype(dtype), w1_ref[...]) + b1_ref[...].astype(jnp.float32)[None]
    g = _gelu_tanh(g.astype(dtype).astype(jnp.float32)).astype(dtype)
    js = pl_ds(j * n_tile, n_tile)
    t = (_dot(g, w2_ref[:, js]) + b2_ref[js].astype(jnp.float32)[None]).astype(dtype).astype(jnp.float32)
    tok_ref[:, js] = (t + pos_ref[:, js].astype(jnp.float32)).astype(tok_ref.dtype)


def _gelu_tanh(y):
    """nn.gelu_tanh in f32, with tanh written through exp (lowers everywhere)."""
    u = math.sqrt(2.0 / math.pi) * (y + 0.044715 * y * y * y)
    return 0.5 * y * (2.0 - 2.0 / (jnp.exp(2.0 * u) + 1.0))


def pl_when(cond):
    from jax.experimental import pallas as pl
    return pl.when(cond)


def _pad_to(a, shape):
    return jnp.pad(a, [(0, s - n) for n, s in zip(a.shape, shape)])


def ddim_sample(net, plan_KBMD, x_T_BTA, schedule, ts, ts_prev, *, heads: int, clip: float | None = 1.0,
                unroll: int | bool = 1, split_qkv: bool | None = None, out_tile: int | None = None,
                row_tile: int | None = None, interpret: bool | None = None):
    """Deterministic DDIM over the fused blocks and `_step_kernel`: per step 4 kernels per block plus one.

    net: the noise network's params (`ac_proj`, `dec_pos`, `decoder`, `eps_out`); plan_KBMD: `dit.decode_plan`
    for the descending timesteps ts (ts_prev: the step after each, negative at the end). Same numbers as
    `diffusion.ddim_sample` over `dit.decode_planned`, up to float round-off. Returns x_0 [B, T, A] in f32.
    """
    if interpret is None:
        def run(interp):
            return ddim_sample(net, plan_KBMD, x_T_BTA, schedule, ts, ts_prev, heads=heads, clip=clip,
                               unroll=unroll, split_qkv=split_qkv, out_tile=out_tile, row_tile=row_tile,
                               interpret=interp)
        return lax.platform_dependent(cuda=lambda: run(False), default=lambda: run(True))
    from ditjax.dit import _action_tokens  # dit imports this module
    dtype = plan_KBMD.dtype
    b, t, a = x_T_BTA.shape
    d = net["dec_pos"].shape[1]
    tp, a_pad = padded_tokens(t), padded_tokens(a)
    tile = pick_tile(d, net["decoder"][0]["linear1"]["w"].shape[1])
    split_qkv = SPLIT_QKV if split_qkv is None else split_qkv
    n_tile = _out_tile(tile, d, out_tile, b)
    # the small action-side weights padded once: zero rows/columns keep the padded action lanes at exactly 0
    fc1, fc2, lin = net["ac_proj"]["fc1"], net["ac_proj"]["fc2"], net["eps_out"]["linear"]
    w1, b1 = _pad_to(fc1["w"].astype(dtype), (a_pad, a_pad)), _pad_to(fc1["b"].astype(dtype), (a_pad,))
    w2, b2 = _pad_to(fc2["w"].astype(dtype), (a_pad, d)), fc2["b"].astype(dtype)
    lw, lb = _pad_to(lin["w"].astype(dtype), (d, a_pad)), _pad_to(lin["b"].astype(dtype), (a_pad,))
    pos = _pad_to(net["dec_pos"].astype(dtype), (tp, d))
    ts, ts_prev = jnp.asarray(ts), jnp.asarray(ts_prev)
    abar_t, abar_prev = ddim_alpha_bars(schedule, ts, ts_prev)
    coef = _pad_to(jnp.stack([jnp.sqrt(abar_t), jnp.sqrt(1.0 - abar_t), jnp.sqrt(abar_prev),
                              jnp.sqrt(1.0 - abar_prev)], axis=1).astype(jnp.float32), (ts.shape[0], 16))
    n_mod = len(MODULATIONS)
    blocks = prepare_blocks(net["decoder"], dtype, split_qkv)
    step = functools.partial(_step_kernel, tile=tile, n_tile=n_tile, dtype=dtype, clip=clip)
    step_out = (jax.ShapeDtypeStruct((b, tp, a_pad), jnp.float32), jax.ShapeDtypeStruct((b, tp, d), dtype))

    def body(carry, xs):
        x, tok = carry
        plan_k, k = xs
        h = tok
        for i, p in enumerate(blocks):
            h = adaln_block(p, h, plan_k, n_mod * i, heads=heads, t_valid=t, tile=tile, split_qkv=split_qkv,
                            out_tile=n_tile, row_tile=row_tile, interpret=interpret)
        ops = [h, plan_k, x, coef, k[None], lw, lb, w1, b1, w2, b2, pos]
        x, tok = _call(step, (b, d // n_tile), ops, _kinds(ops, "batch", "batch", "batch"), step_out,
                       interpret=interpret, num_warps=_warps(n_tile))
        return (x, tok), None

    x0 = _pad_to(x_T_BTA.astype(jnp.float32), (b, tp, a_pad))
    tok0 = _pad_to(_action_tokens(net, x_T_BTA, dtype), (b, tp, d))
    ks = jnp.arange(ts.shape[0], dtype=jnp.int32)
    (x, _), _ = lax.scan(body, (x0, tok0), (plan_KBMD, ks), unroll=unroll)
    return x[:, :t, :a]

