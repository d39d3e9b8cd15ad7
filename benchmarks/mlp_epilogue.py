"""Does XLA fold the MLP's tanh-GELU into the cuBLASLt GEMM on the GPU, and what does it save? (JAX only)

    python benchmarks/mlp_epilogue.py --out DIR [--rows 102400] [--iters 50] [--only PATTERN...] [--dump-hlo DIR]

The 1,024-world policy query spends 19 ms of its 236 ms (H100, twenty-third session) in one elementwise kernel per
decoder layer and DDIM step: the tanh-GELU of the [102400, 2048] MLP hidden, read and written once more after
its GEMM. XLA's GEMM rewriter can fuse that GELU into a cuBLASLt epilogue, but its pattern wants a bare `tanh`
and XLA upcasts a bf16 tanh to f32 with converts. This times `dit_release`'s MLP (512 -> 2048 -> 512) at one
query's rows in a few formulations, and reports per variant whether the compiled program has a GELU epilogue,
its kernels per call, and its largest difference from the f32 formula. Writes DIR/mlp_epilogue.md.

The `pallas fc1+GELU` variants compute fc1 and the GELU in one Pallas (Triton) kernel, so the [rows, 2048] hidden
is written once, already activated, and fc2 stays XLA's GEMM. The `pallas GELU+fc2` variants leave fc1 to XLA and
apply the GELU inside fc2's kernel as it loads the hidden. Each is one tile shape (rows x columns x K step,
warps, pipeline stages). Off a GPU they run in Pallas' interpreter (`--interpret`, for a check only).
"""

from __future__ import annotations

import argparse
import fnmatch
import functools
import os
import re
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from common import kernel_profile, markdown_table, time_calls
from ditjax import nn
from ditjax.rollout import CUBLAS_GEMMS

D, FFN = 512, 2048
TWO_SQRT_2_OVER_PI = 1.5957691216057308  # 2 sqrt(2/pi): 0.5 (1 + tanh u) = sigmoid(2u)


def gelu_f32_gemm(p, x):
    """fc1 accumulated to and returned in f32, GELU in f32 (no converts inside the pattern), then bf16."""
    h = jnp.dot(x, p["fc1"]["w"], preferred_element_type=jnp.float32) + p["fc1"]["b"].astype(jnp.float32)
    return nn.dense(p["fc2"], nn.gelu_tanh(h).astype(x.dtype))


def gelu_f32_throughout(p, x):
    """The MLP in f32 (inputs and weights cast, jax.nn.gelu's graph on an f32 GEMM), then bf16: whether XLA's
    rewriter folds the GELU when neither bf16 nor a convert is anywhere near its pattern."""
    return nn.mlp(nn.cast_tree(p, jnp.float32), x.astype(jnp.float32)).astype(x.dtype)


def _probe(dtype, bias):
    """The MLP as two plain 2D GEMMs in `dtype`, fc1's bias added or left out, `jax.nn.gelu` between them: the
    simplest graph XLA's GELU pattern is written for. If even this gets no GELU epilogue, the rewriter is not
    folding GELUs at all in this XLA, whatever form the model writes."""
    def mlp(p, x):
        q = nn.cast_tree(p, dtype)
        h = x.astype(dtype) @ q["fc1"]["w"]
        if bias:
            h = h + q["fc1"]["b"]
        return (jax.nn.gelu(h, approximate=True) @ q["fc2"]["w"] + q["fc2"]["b"]).astype(x.dtype)
    return mlp


def _two_u(h):
    """2u of the tanh-GELU, u = sqrt(2/pi) (h + 0.044715 h^3)."""
    return TWO_SQRT_2_OVER_PI * (h + 0.044715 * h * h * h)


def gelu_tanh_as_sigmoid(h):
    """nn.gelu_tanh's function, 0.5 h (1 + tanh u) = h sigmoid(2u)."""
    return h * jax.nn.sigmoid(_two_u(h))


def gelu_sigmoid(p, x):
    """The MLP with the sigmoid form of its GELU, in bf16."""
    return nn.dense(p["fc2"], gelu_tanh_as_sigmoid(nn.dense(p["fc1"], x)))


def _gelu_in_kernel(h, form):
    """The tanh-GELU of an f32 tile inside a Pallas kernel. "tanh": jax.nn.gelu's formula (Triton calls
    libdevice's tanhf); "exp": the same function as h / (1 + exp(-2u)), one exp and one division."""
    if form == "exp":
        return h / (1.0 + jnp.exp(-_two_u(h)))
    return nn.gelu_tanh(h)


def _fc1_gelu_kernel(x_ref, w_ref, b_ref, o_ref, *, bk, form):
    """One (rows, columns) tile of gelu(x @ w + b): K in steps of bk, accumulated in f32, GELU in f32."""
    from jax.experimental import pallas as pl

    def step(i, acc):
        ks = pl.ds(i * bk, bk)
        return acc + jnp.dot(x_ref[:, ks], w_ref[ks, :], preferred_element_type=jnp.float32)
    acc = jax.lax.fori_loop(0, x_ref.shape[1] // bk, step, jnp.zeros(o_ref.shape, jnp.float32))
    o_ref[...] = _gelu_in_kernel(acc + b_ref[...].astype(jnp.float32)[None], form).astype(o_ref.dtype)


def fc1_gelu_pallas(x, w, b, *, bm=128, bn=128, bk=64, warps=4, stages=3, form="tanh", interpret=False):
    """gelu(x @ w + b) for x [M, K], w [K, N], b [N] as one Pallas kernel over (M/bm, N/bn) tiles."""
    return _tiled_call(_fc1_gelu_kernel, x, w, b, bm=bm, bn=bn, bk=bk, warps=warps, stages=stages, form=form,
                       interpret=interpret)


def _gelu_fc2_kernel(h_ref, w_ref, b_ref, o_ref, *, bk, form):
    """One (rows, columns) tile of gelu(h) @ w + b: the GELU applied to each K step of h as it is loaded."""
    from jax.experimental import pallas as pl

    def step(i, acc):
        ks = pl.ds(i * bk, bk)
        a = _gelu_in_kernel(h_ref[:, ks].astype(jnp.float32), form).astype(h_ref.dtype)
        return acc + jnp.dot(a, w_ref[ks, :], preferred_element_type=jnp.float32)
    acc = jax.lax.fori_loop(0, h_ref.shape[1] // bk, step, jnp.zeros(o_ref.shape, jnp.float32))
    o_ref[...] = (acc + b_ref[...].astype(jnp.float32)[None]).astype(o_ref.dtype)


def _tiled_call(kernel, x, w, b, *, bm, bn, bk, warps, stages, form, interpret):
    """pallas_call of kernel(x_ref, w_ref, b_ref, o_ref) over (M/bm, N/bn) tiles of x [M, K] @ w [K, N]."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plgpu
    (m, k), n = x.shape, w.shape[1]
    if m % bm or n % bn or k % bk:
        raise ValueError(f"shape {(m, k, n)} is not a multiple of the tile {(bm, bk, bn)}")
    return pl.pallas_call(
        functools.partial(kernel, bk=bk, form=form), out_shape=jax.ShapeDtypeStruct((m, n), x.dtype),
        grid=(m // bm, n // bn),
        in_specs=[pl.BlockSpec((bm, k), lambda i, j: (i, 0)), pl.BlockSpec((k, bn), lambda i, j: (0, j)),
                  pl.BlockSpec((bn,), lambda i, j: (j,))],
        out_specs=pl.BlockSpec((bm, bn), lambda i, j: (i, j)),
        compiler_params=plgpu.CompilerParams(num_warps=warps, num_stages=stages), interpret=interpret)(x, w, b)


def gelu_fc2_pallas(h, w, b, *, bm=128, bn=128, bk=64, warps=4, stages=3, form="tanh", interpret=False):
    """gelu(h) @ w + b for h [M, K] as one Pallas kernel, the GELU applied to h's tiles as they are loaded."""
    return _tiled_call(_gelu_fc2_kernel, h, w, b, bm=bm, bn=bn, bk=bk, warps=warps, stages=stages, form=form,
                       interpret=interpret)


def mlp_pallas_fc2(p, x, *, interpret=False, **tile):
    """nn.mlp with fc1 XLA's GEMM (bias epilogue) and the GELU inside fc2's Pallas kernel: the hidden is written
    once and read once, and no elementwise kernel runs between the GEMMs. fc2's weights are cast to x's dtype."""
    h = nn.dense(p["fc1"], x)
    w, b = (p["fc2"][k].astype(x.dtype) for k in ("w", "b"))
    out = gelu_fc2_pallas(h.reshape(-1, h.shape[-1]), w, b, interpret=interpret, **tile)
    return out.reshape(*x.shape[:-1], out.shape[-1])


def mlp_pallas_fc1(p, x, *, interpret=False, **tile):
    """nn.mlp with fc1 + GELU in one Pallas kernel (rows flattened), fc2 XLA's GEMM. fc1's weights are cast to
    x's dtype."""
    w, b = (p["fc1"][k].astype(x.dtype) for k in ("w", "b"))
    h = fc1_gelu_pallas(x.reshape(-1, x.shape[-1]), w, b, interpret=interpret, **tile)
    return nn.dense(p["fc2"], h.reshape(*x.shape[:-1], h.shape[-1]))


F8 = jnp.float8_e4m3fn
F8_MAX = 448.0  # e4m3's largest finite value


def _quantize(v, scale):
    """`v / scale` rounded to e4m3, clipped to its range (`_dequantize` with the same scale undoes it)."""
    return jnp.clip(v.astype(jnp.float32) / scale, -F8_MAX, F8_MAX).astype(F8)


def _dequantize(q, scale, dtype=jnp.bfloat16):
    """The form XLA's GEMM rewriter matches as an FP8 operand: convert(f8) times a scalar scale."""
    return q.astype(dtype) * scale.astype(dtype)


def quantize_mlp(p):
    """Each weight once to e4m3 with a per-tensor scale (as inference params are cast once); biases stay bf16."""
    out = {}
    for k in ("fc1", "fc2"):
        sw = jnp.max(jnp.abs(p[k]["w"].astype(jnp.float32))) / F8_MAX
        out[k] = {"w": _quantize(p[k]["w"], sw), "sw": sw, "b": p[k]["b"]}
    return out


def _fp8_dense(q, x, sx, direct=False):
    """`direct`: the e4m3 operands straight into the dot (bf16 output), the scales applied after it."""
    xq = _quantize(x, sx)
    if direct:
        y = jnp.dot(xq, q["w"], preferred_element_type=jnp.bfloat16) * (sx * q["sw"]).astype(jnp.bfloat16)
    else:
        y = jnp.dot(_dequantize(xq, sx), _dequantize(q["w"], q["sw"]))
    return y + q["b"].astype(jnp.bfloat16)


def mlp_fp8(q, x, scales=None, direct=False):
    """The MLP with e4m3 GEMMs (H100: twice bf16's matrix rate): weights quantized once, activations per tensor,
    by their amax in the program (`scales` None: one more reduction pass over x and over the hidden) or by given
    calibrated scales (no reduction)."""
    sx = jnp.max(jnp.abs(x.astype(jnp.float32))) / F8_MAX if scales is None else scales[0]
    h = nn.gelu_tanh(_fp8_dense(q["fc1"], x, sx, direct))
    sh = jnp.max(jnp.abs(h.astype(jnp.float32))) / F8_MAX if scales is None else scales[1]
    return _fp8_dense(q["fc2"], h, sh, direct)


def fp8_scales(p32, x32):
    """Calibrated per-tensor activation scales (x and the hidden's amax / 448) from an f32 pass."""
    h = nn.gelu_tanh(nn.dense(p32["fc1"], x32))
    return jnp.stack([jnp.max(jnp.abs(x32)), jnp.max(jnp.abs(h))]) / F8_MAX


# (rows, columns, K step, warps, stages, GELU form): Hopper's wgmma wants 64-row multiples and 4-warp groups
TILES = [(128, 128, 64, 4, 3, "tanh"), (128, 256, 64, 8, 3, "tanh"), (128, 256, 64, 8, 3, "exp"),
         (256, 128, 64, 8, 3, "exp")]
# fc2's tiles: N = 512 in one column tile (the GELU computed once per element) or in two
FC2_TILES = [(128, 256, 64, 8, 3, "tanh"), (128, 256, 64, 8, 3, "exp"), (64, 512, 64, 8, 3, "exp"),
             (128, 128, 64, 4, 3, "exp"), (128, 512, 32, 8, 3, "exp")]


def _tiled_variants(label, mlp, tiles):
    """{"LABEL BMxBNxBK wW sS FORM": mlp with that tile} for each tile."""
    return {f"{label} {bm}x{bn}x{bk} w{w} s{st} {form}": functools.partial(
        mlp, bm=bm, bn=bn, bk=bk, warps=w, stages=st, form=form) for bm, bn, bk, w, st, form in tiles}


VARIANTS = {"bf16 (ditjax)": nn.mlp, "f32 GEMM output": gelu_f32_gemm, "f32 throughout": gelu_f32_throughout,
            "sigmoid form": gelu_sigmoid,
            **{f"probe {jnp.dtype(t).name} 2D{' + bias' if b else ''}": _probe(t, b)
               for t in (jnp.float32, jnp.bfloat16) for b in (False, True)},
            **_tiled_variants("pallas fc1+GELU", mlp_pallas_fc1, TILES),
            **_tiled_variants("pallas GELU+fc2", mlp_pallas_fc2, FC2_TILES)}


# The same MLPs compiled with `ditjax.rollout.CUBLAS_GEMMS` (no Triton GEMM fusions, which hide the dot from
# XLA's cuBLAS rewriter and its GELU epilogue; see there), per program, so the other rows keep XLA's default.
for _name in ("bf16 (ditjax)", "f32 GEMM output", "sigmoid form"):
    VARIANTS[f"{_name}, no Triton GEMM"] = VARIANTS[_name]
# e4m3 GEMMs (`mlp_fp8`): the arguments are the quantized weights, and with "static" the calibrated scales
FP8_VARIANTS = {"fp8 dynamic scales": lambda q, x, s: mlp_fp8(q, x), "fp8 static scales": mlp_fp8,
                "fp8 static scales, direct dot": functools.partial(mlp_fp8, direct=True)}
for _name in list(FP8_VARIANTS):
    FP8_VARIANTS[f"{_name}, no Triton GEMM"] = FP8_VARIANTS[_name]
VARIANTS.update(FP8_VARIANTS)
COMPILER_OPTIONS = {n: CUBLAS_GEMMS for n in VARIANTS if n.endswith(", no Triton GEMM")}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--rows", type=int, default=102400, help="tokens: 1,024 worlds x 100 actions by default")
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--interpret", action="store_true", help="Pallas variants in the interpreter (no GPU)")
    ap.add_argument("--only", nargs="+", default=None, help="variants to run (glob patterns on their names)")
    ap.add_argument("--dump-hlo", type=Path, default=None,
                    help="also dump each program's HLO into this folder, before and after XLA's GEMM rewriter "
                         "(the graph its GELU pattern is matched on)")
    a = ap.parse_args(argv)
    if a.dump_hlo is not None:   # read when the backend starts, which the first array below does
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_dump_to={a.dump_hlo}"
                                   " --xla_dump_hlo_pass_re=gemm-rewriter").strip()
    variants = {n: f for n, f in VARIANTS.items() if a.only is None or any(fnmatch.fnmatch(n, q) for q in a.only)}
    if not variants:
        raise SystemExit(f"--only {' '.join(a.only)}: no such variant; there are: {', '.join(VARIANTS)}")
    a.out.mkdir(parents=True, exist_ok=True)
    p32 = nn.mlp_init(jax.random.key(0), D, FFN)
    p = nn.cast_tree(p32, jnp.bfloat16)
    x32 = jax.random.normal(jax.random.key(1), (a.rows, D))
    x = x32.astype(jnp.bfloat16)
    ref = np.asarray(jax.jit(nn.mlp)(p32, x32))
    q8, scales = jax.jit(quantize_mlp)(p), jax.jit(fp8_scales)(p32, x32)
    rows = []
    for name, fn in variants.items():
        if a.interpret and name.startswith("pallas"):
            fn = functools.partial(fn, interpret=True)
        if name in FP8_VARIANTS:  # the same (params, x) call as the others, on the quantized weights
            fn = functools.partial(lambda f8, _p, v: f8(q8, v, scales), fn)
        f = jax.jit(fn, compiler_options=COMPILER_OPTIONS.get(name))
        try:
            text = f.lower(p, x).compile().as_text()
        except Exception as e:  # a tile that does not fit (shared memory, registers) is a row, not a crash
            rows.append({"variant": name, "epilogues": f"failed: {type(e).__name__}: {str(e)[:120]}"})
            print(rows[-1], flush=True)
            continue
        epilogues = sorted(set(re.findall(r'"epilogue":"(\w+)"', text)))
        targets = sorted(set(re.findall(r'custom_call_target="([^"]+)"', text)))
        gemm_types = sorted({t for m in re.finditer(r'custom-call\((.*?)\), custom_call_target="__cublas', text)
                             for t in re.findall(r'\b(bf16|f16|f32|f8e4m3fn|f8e5m2)\[', m.group(1))})
        out = np.asarray(f(p, x), np.float32)
        t = time_calls(lambda: f(p, x), a.iters, warmup=5, sync=lambda o: o.block_until_ready())
        prof = kernel_profile(lambda: f(p, x), 10, tempfile.mkdtemp(prefix="mlp_epilogue_"))
        rows.append({"variant": name, "p50_ms": float(np.median(t)) * 1e3, "kernels": prof["kernels_per_call"],
                     "busy_ms": prof["busy_ms"], "epilogues": " ".join(epilogues) or "none",
                     "targets": " ".join(targets), "gemm_operands": " ".join(gemm_types),
                     "max_abs_diff": float(np.abs(out - ref).max()), "max_abs": float(np.abs(ref).max())})
        print(rows[-1], flush=True)
    (a.out / "mlp_epilogue.md").write_text(
        f"{jax.devices()[0].device_kind}: dit_release MLP {D} -> {FFN} -> {D}, {a.rows} rows, bf16\n\n"
        + markdown_table(rows, [("variant", "variant"), ("p50_ms", "p50 ms"), ("busy_ms", "GPU busy ms"),
                                ("kernels", "kernels/call"), ("epilogues", "cuBLASLt epilogues"),
                                ("targets", "custom calls"), ("gemm_operands", "GEMM operand types"),
                                ("max_abs_diff", "max abs diff vs f32"), ("max_abs", "max abs output")]) + "\n")


if __name__ == "__main__":
    main()
