"""One dit_release decoder block at sampling time, XLA against the fused Pallas kernels (GPU).

    python benchmarks/fused_block.py --out DIR [--batch 1 64] [--iters 200]

A quick check that needs no MuJoCo and compiles in seconds: the block of `ditjax/fused_decoder.py` at the
release's shapes (width 512, 8 heads, ffn 2048, 100 tokens padded to 128, bf16), its largest difference from
`dit_decoder.adaln_body` on the same inputs, and the time of a chain of six blocks (one DDIM step's blocks)
with XLA and with each fused layout in VARIANTS, with a kernel count from a profile. Writes DIR/fused_block.md.
"""

from __future__ import annotations

import argparse
import functools
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from common import kernel_profile, markdown_table, time_calls
from ditjax import dit_decoder, fused_decoder

D, HEADS, FFN, T, BLOCKS = 512, 8, 2048, 100, 6
# the fused layouts timed against XLA: the default (q/k/v inside attention, 16 output tiles of 32 columns, all 128
# rows per program), then more programs per kernel at batch 1 (32 output tiles of 16; q/k/v as its own kernel over
# 48 or 96 tiles; two row tiles of 64), then a wider K step (fewer loop iterations, more registers)
VARIANTS = {"fused": {}, "fused_out16": {"out_tile": 16}, "fused_split": {"split": True},
            "fused_split_out16": {"split": True, "out_tile": 16}, "fused_rows64": {"row_tile": 64},
            "fused_split_rows64": {"split": True, "row_tile": 64}, "fused_k128": {"tile": 128}}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 64])
    p.add_argument("--iters", type=int, default=200)
    a = p.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    dtype = jnp.bfloat16
    keys = jax.random.split(jax.random.key(0), BLOCKS)
    # random gates (not adaLN-Zero's zeros), so the blocks change their input
    blocks = [jax.tree.map(lambda x: x.astype(dtype), dit_decoder.block_init(k, "adaln_nonzero", D, FFN))
              for k in keys]
    tp = fused_decoder.padded_tokens(T)
    rows = []

    def write(rows):  # after every row, so a call cut short keeps what it measured
        (a.out / "fused_block.md").write_text(
            f"{jax.devices()[0].device_kind}: six dit_release decoder blocks (one DDIM step), bf16\n\n"
            + markdown_table(rows, [("batch", "batch"), ("impl", "impl"), ("p50_us", "p50 us"), ("p99_us", "p99 us"),
                                    ("kernels", "kernels/call"), ("busy_us", "GPU busy us/call"),
                                    ("max_abs_diff", "max abs diff fused vs XLA"), ("max_abs", "max abs output"),
                                    ("error", "error")]) + "\n")
    for b in a.batch:
        x = jax.random.normal(jax.random.key(1), (b, T, D)).astype(dtype)
        plan = (0.3 * jax.random.normal(jax.random.key(2), (b, 6 * BLOCKS + 2, D))).astype(dtype)

        def xla(blocks, x, plan):
            for i, p_ in enumerate(blocks):
                x = dit_decoder.adaln_body(p_, x, tuple(plan[:, 6 * i + j] for j in range(6)), heads=HEADS,
                                           rate=0.0, key=None, train=False)
            return x

        def fused(blocks, x, plan, *, split=False, out_tile=None, row_tile=None, tile=None):
            h = jnp.pad(x, ((0, 0), (0, tp - T), (0, 0)))
            for i, p_ in enumerate(blocks):
                h = fused_decoder.adaln_block(p_, h, plan, 6 * i, heads=HEADS, t_valid=T, split_qkv=split,
                                              out_tile=out_tile, row_tile=row_tile, tile=tile)
            return h[:, :T]

        # each layout gets its weights prepared once (cast, q/k/v concatenated), as ddim_sample does per call
        fns = {"xla": (jax.jit(xla), blocks)}
        for name, kw in VARIANTS.items():
            fns[name] = (jax.jit(functools.partial(fused, **kw)),
                         fused_decoder.prepare_blocks(blocks, dtype, kw.get("split", False)))
        ref = np.asarray(fns["xla"][0](blocks, x, plan), np.float32)
        for name, (f, ps) in fns.items():
            row = {"batch": b, "impl": name, "max_abs": float(np.abs(ref).max())}
            try:  # one layout that Triton cannot compile must not cost the others' rows
                out = np.asarray(f(ps, x, plan), np.float32)
            except Exception as e:  # noqa: BLE001 - reported in the table
                rows.append({**row, "error": f"{type(e).__name__}: {str(e).splitlines()[0][:160]}"})
                print(rows[-1], flush=True)
                write(rows)
                continue
            t = time_calls(lambda: f(ps, x, plan), a.iters, warmup=10, sync=lambda o: o.block_until_ready())
            prof = kernel_profile(lambda: f(ps, x, plan), 20, tempfile.mkdtemp(prefix="fused_block_"))
            rows.append({**row, "p50_us": float(np.median(t)) * 1e6, "p99_us": float(np.percentile(t, 99)) * 1e6,
                         "kernels": prof["kernels_per_call"], "busy_us": prof["busy_ms"] * 1e3,
                         "max_abs_diff": float(np.abs(out - ref).max())})
            print(rows[-1], flush=True)
            write(rows)


if __name__ == "__main__":
    main()
