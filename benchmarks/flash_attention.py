"""Training attention with dropout: `ditjax.flash_attention`'s Pallas kernels against the XLA path (JAX only).

    python benchmarks/flash_attention.py --out DIR [--batch 150] [--iters 30] [--interpret]

`dit_release` trains with dropout 0.1 on the attention probabilities, so its 6 encoder and 6 decoder
attentions run as einsum -> f32 softmax -> mask -> einsum (`nn.TRAIN_ATTENTION = "xla"`). This checks and times
the kernels (`"pallas"`) at the train step's shapes (batch 150; encoder 3 x 49 + 1 = 148 tokens, decoder 100,
width 512, 8 heads), bf16:

- agreement: in f32 at batch 8, the kernels' output and q/k/v gradients (both tilings) against the XLA path
  with the same hash masks (a mask that differs anywhere shows as an O(1) difference), and in bf16 at the full
  batch both paths against the f32 XLA path;
- time: forward alone and forward + backward (one jitted vjp) per attention call, synced after every call and
  back to back, plus a kernel profile of the forward + backward.

Writes DIR/flash_attention.md and DIR/flash_attention.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from common import device_name, kernel_profile, markdown_table, time_back_to_back, time_calls
from ditjax import flash_attention, nn

D, HEADS, RATE = 512, 8, 0.1
SHAPES = {"encoder": (148, 148), "decoder": (100, 100)}


def xla_attention(q, k, v, key, heads, rate):
    """nn.attention's dropout path after the projections (hash masks), on [B, T, D] q/k/v."""
    return nn.einsum_attention(q, k, v, heads=heads, dropout_rate=rate, key=key, train=True)


def pallas_attention(q, k, v, key, heads, rate, interpret=None):
    return flash_attention.dropout_attention(q, k, v, heads=heads, rate=rate, key=key, interpret=interpret)


def _with_setting(name, value):
    """pallas_attention with flash_attention.<name> set to value while it is traced."""
    def attn(q, k, v, key, heads, rate, interpret=None):
        old = getattr(flash_attention, name)
        setattr(flash_attention, name, value)
        try:
            return pallas_attention(q, k, v, key, heads, rate, interpret)
        finally:
            setattr(flash_attention, name, old)
    return attn


padded_attention = _with_setting("PAD_TOKENS", True)   # q/k/v padded by XLA to the padded token count
blocks_attention = _with_setting("TILES", "blocks")    # ceil(n / 64) blocks, the forward looping over key blocks


def inputs(batch, t, s, dtype, seed=0):
    ks = jax.random.split(jax.random.PRNGKey(seed), 5)
    q, k, v = (jax.random.normal(kk, (batch, n, D), jnp.float32).astype(dtype) for kk, n in zip(ks, (t, s, s)))
    do = jax.random.normal(ks[3], (batch, t, D), jnp.float32).astype(dtype)
    return q, k, v, do, ks[4]


def vjp_fn(attn):
    def f(q, k, v, do, key):
        out, pull = jax.vjp(lambda a, b, c: attn(a, b, c, key, HEADS, RATE), q, k, v)
        return out, pull(do)
    return jax.jit(f)


def max_err(a, b):
    return float(jnp.abs(a.astype(jnp.float32) - b.astype(jnp.float32)).max())


def check(name, t, s, batch, interpret):
    rows = {}
    pallas = vjp_fn(lambda *a: pallas_attention(*a, interpret=interpret))
    blocks = vjp_fn(lambda *a: blocks_attention(*a, interpret=interpret))
    xla = vjp_fn(xla_attention)
    args = inputs(8, t, s, jnp.float32)
    o2, g2 = xla(*args)
    for label, fn in (("f32_same_masks", pallas), ("f32_same_masks_blocks", blocks)):
        o1, g1 = fn(*args)
        rows[label] = [max_err(o1, o2)] + [max_err(a, b) for a, b in zip(g1, g2)]
    args32 = inputs(batch, t, s, jnp.float32)
    args16 = tuple(x.astype(jnp.bfloat16) if x.dtype == jnp.float32 else x for x in args32)
    o_ref, g_ref = xla(*args32)
    scale = [float(jnp.abs(x).max()) for x in (o_ref, *g_ref)]
    for label, fn in (("bf16_pallas", pallas), ("bf16_pallas_blocks", blocks), ("bf16_xla", xla)):
        o, g = fn(*args16)
        rows[label] = [max_err(a, b) / sc for a, b, sc in zip((o, *g), (o_ref, *g_ref), scale)]
    return rows


def timing(name, t, s, batch, iters, interpret, trace_root):
    args = inputs(batch, t, s, jnp.bfloat16)
    out = []
    paths = (("xla", xla_attention), ("pallas", lambda *a: pallas_attention(*a, interpret=interpret)),
             ("pallas_padded", lambda *a: padded_attention(*a, interpret=interpret)),
             ("pallas_blocks", lambda *a: blocks_attention(*a, interpret=interpret)))
    for label, attn in paths + (("pallas_packed", None),):
        row = dict(shape=name, path=label)
        try:
            if attn is None:  # self-attention on one [B, T, 3D] projection: q/k/v read as its column blocks
                q, k, v, do, key = args
                qkv = jnp.concatenate([q, k, v], axis=-1)
                packed = lambda qkv, key, interpret=interpret: flash_attention.dropout_attention_packed(  # noqa: E731
                    (qkv,), ((0, 0), (0, 1), (0, 2)), heads=HEADS, rate=RATE, key=key, interpret=interpret)
                out.append(timing_row(row, None, (qkv, do, key), iters, trace_root, packed=packed))
                print(out[-1], flush=True)
                continue
            out.append(timing_row(row, attn, args, iters, trace_root))
        except Exception as e:  # one path's failure (a lowering error) leaves the others' rows
            out.append(dict(row, error=f"{type(e).__name__}: {str(e)[:300]}"))
        print(out[-1], flush=True)
    return out


def timing_row(row, attn, args, iters, trace_root, packed=None):
    if packed is None:
        fwd = jax.jit(lambda q, k, v, do, key: attn(q, k, v, key, HEADS, RATE))
        both = vjp_fn(attn)
    else:
        fwd = jax.jit(lambda qkv, do, key: packed(qkv, key))

        @jax.jit
        def both(qkv, do, key):
            out, pull = jax.vjp(lambda x: packed(x, key), qkv)
            return out, pull(do)
    for what, fn in (("fwd", fwd), ("fwd_bwd", both)):
        call = lambda fn=fn: fn(*args)  # noqa: E731
        row[f"{what}_ms"] = 1e3 * float(np.median(time_calls(call, iters, sync=jax.block_until_ready)))
        row[f"{what}_b2b_ms"] = 1e3 * time_back_to_back(call, iters, sync=jax.block_until_ready)
    if jax.default_backend() == "gpu":
        prof = kernel_profile(lambda: both(*args), 10, tempfile.mkdtemp(dir=trace_root), top=6)
        row["busy_ms"] = prof["busy_ms"]
        row["kernels"] = prof["kernels_per_call"]
        row["top"] = [(k["kernel"][:60], round(k["ms"], 3)) for k in prof["top"]]
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--batch", type=int, default=150)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--interpret", action="store_true", help="Pallas' interpreter (a check off the GPU)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    interpret = True if args.interpret else None
    result = dict(device=device_name(), batch=args.batch, checks={}, timings=[])
    for name, (t, s) in SHAPES.items():
        try:
            result["checks"][name] = check(name, t, s, args.batch, interpret)
        except Exception as e:  # a lowering error: reported, and the timing still runs the XLA path
            result["checks"][name] = {"error": [f"{type(e).__name__}: {str(e)[:300]}"] * 4}
        print(name, result["checks"][name], flush=True)
        result["timings"] += timing(name, t, s, args.batch, args.iters, interpret, str(out))
    (out / "flash_attention.json").write_text(json.dumps(result, indent=1))
    err_rows = [dict(shape=n, case=c, out=e[0], dq=e[1], dk=e[2], dv=e[3])
                for n, checks in result["checks"].items() for c, e in checks.items()]
    md = [f"# Training attention with dropout {RATE}: Pallas kernels against XLA ({result['device']})", "",
          f"Batch {args.batch}, width {D}, {HEADS} heads, bf16 unless named. Errors: `f32_same_masks` is the largest "
          "absolute difference at batch 8 in f32 (the same hash masks); the bf16 rows are the largest difference "
          "from the f32 XLA path over that array's largest magnitude.", "",
          markdown_table(err_rows, [("shape", "shape"), ("case", "case"), ("out", "out"), ("dq", "dq"),
                                    ("dk", "dk"), ("dv", "dv")]), "",
          markdown_table(result["timings"], [("shape", "shape"), ("path", "path"), ("fwd_ms", "fwd ms"),
                                             ("fwd_b2b_ms", "fwd b2b ms"), ("fwd_bwd_ms", "fwd+bwd ms"),
                                             ("fwd_bwd_b2b_ms", "fwd+bwd b2b ms"), ("busy_ms", "GPU busy ms"),
                                             ("kernels", "kernels"), ("error", "error")])]
    (out / "flash_attention.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
