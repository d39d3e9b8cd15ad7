"""One dit_release decoder block at sampling time, XLA against the fused Pallas kernels (GPU).

    python benchmarks/fused_block.py --out DIR [--batch 1 64] [--iters 200]

A quick check that needs no MuJoCo and compiles in seconds: the block of `ditjax/fused_decoder.py` at the
release's shapes (width 512, 8 heads, ffn 2048, 100 tokens padded to 128, bf16), its largest difference from
`dit_decoder.adaln_body` on the same inputs, and the time of a chain of six blocks (one DDIM step's blocks)
both ways, with a kernel count from a profile. Writes DIR/fused_block.md.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from common import kernel_profile, markdown_table, time_calls
from ditjax import dit_decoder, fused_decoder

D, HEADS, FFN, T, BLOCKS = 512, 8, 2048, 100, 6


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
    for b in a.batch:
        x = jax.random.normal(jax.random.key(1), (b, T, D)).astype(dtype)
        plan = (0.3 * jax.random.normal(jax.random.key(2), (b, 6 * BLOCKS + 2, D))).astype(dtype)

        def xla(x, plan):
            for i, p_ in enumerate(blocks):
                x = dit_decoder.adaln_body(p_, x, tuple(plan[:, 6 * i + j] for j in range(6)), heads=HEADS,
                                           rate=0.0, key=None, train=False)
            return x

        def fused(x, plan):
            h = jnp.pad(x, ((0, 0), (0, tp - T), (0, 0)))
            for i, p_ in enumerate(blocks):
                h = fused_decoder.adaln_block(p_, h, plan, 6 * i, heads=HEADS, t_valid=T)
            return h[:, :T]

        fns = {"xla": jax.jit(xla), "fused": jax.jit(fused)}
        outs = {k: np.asarray(f(x, plan), np.float32) for k, f in fns.items()}
        diff = float(np.abs(outs["fused"] - outs["xla"]).max())
        for name, f in fns.items():
            t = time_calls(lambda: f(x, plan), a.iters, warmup=10, sync=lambda o: o.block_until_ready())
            prof = kernel_profile(lambda: f(x, plan), 20, tempfile.mkdtemp(prefix="fused_block_"))
            rows.append({"batch": b, "impl": name, "p50_us": float(np.median(t)) * 1e6,
                         "p99_us": float(np.percentile(t, 99)) * 1e6, "kernels": prof["kernels_per_call"],
                         "busy_us": prof["busy_ms"] * 1e3,
                         "max_abs_diff": diff, "max_abs": float(np.abs(outs["xla"]).max())})
            print(rows[-1], flush=True)
            (a.out / "fused_block.md").write_text(
                f"{jax.devices()[0].device_kind}: six dit_release decoder blocks (one DDIM step), bf16\n\n"
                + markdown_table(rows, [("batch", "batch"), ("impl", "impl"), ("p50_us", "p50 us"),
                                        ("p99_us", "p99 us"), ("kernels", "kernels/call"),
                                        ("busy_us", "GPU busy us/call"),
                                        ("max_abs_diff", "max abs diff fused vs XLA"),
                                        ("max_abs", "max abs output")]) + "\n")


if __name__ == "__main__":
    main()
