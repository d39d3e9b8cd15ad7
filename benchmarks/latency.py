"""Action latency: p50/p99 of one `policy.sample` call (encode once + 10 DDIM steps + un-normalise).

    python benchmarks/latency.py [--reference PATH_TO_DIT_POLICY] [--out benchmarks/latency.md]

Timed from host inputs already on device to actions ready on device, at batch 1 and 64, f32 and bf16, for
the 3-camera 224x224 `dit_release` policy; the reference's `get_actions` (eager, and bf16 autocast) beside it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RELEASE, device_name, markdown_table, time_calls  # noqa: E402


def ours(batch: int, dtype: str, iters: int) -> dict:
    import jax
    import jax.numpy as jnp
    import ditjax
    from ditjax.data.normalize import NormStats, unnormalize

    cfg = ditjax.PolicyConfig.preset("dit_release", **RELEASE,
                                     compute_dtype="bfloat16" if dtype == "bf16" else "float32")
    policy = ditjax.make_policy(cfg)
    params = policy.init(jax.random.PRNGKey(0))
    a = cfg.action_dim
    stats = NormStats(mean=jnp.zeros(a), std=jnp.ones(a), min=-2 * jnp.ones(a), max=2 * jnp.ones(a))
    rng = np.random.default_rng(0)
    obs = jax.device_put({"images": {c: rng.integers(0, 255, (batch, 224, 224, 3), dtype=np.uint8)
                                     for c in cfg.cameras},
                          "proprio": rng.normal(size=(batch, cfg.proprio_dim)).astype(np.float32)})
    fn = jax.jit(lambda p, o, k: unnormalize(stats, policy.sample(p, o, k)))
    key = jax.random.PRNGKey(1)
    t = time_calls(lambda: fn(params, obs, key), iters, warmup=5, sync=lambda o: o.block_until_ready())
    return {"impl": "ditjax", "batch": batch, "dtype": dtype, "p50_ms": float(np.median(t)) * 1e3,
            "p99_ms": float(np.percentile(t, 99)) * 1e3}


def reference(ref: str, batch: int, mode: str, iters: int) -> dict:
    import torch
    from common import build_reference_agent
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    agent = build_reference_agent(ref).to(dev).eval()
    imgs = {f"cam{i}": torch.randn(batch, 1, 3, 224, 224, device=dev) for i in range(3)}
    obs = torch.randn(batch, 14, device=dev)

    @torch.no_grad()
    def one():
        if mode == "bf16":
            with torch.autocast(dev, dtype=torch.bfloat16):
                return agent.get_actions(imgs, obs, n_steps=10)
        return agent.get_actions(imgs, obs, n_steps=10)

    t = time_calls(one, iters, warmup=5, sync=lambda o: torch.cuda.synchronize() if dev == "cuda" else None)
    return {"impl": "reference", "batch": batch, "dtype": mode, "p50_ms": float(np.median(t)) * 1e3,
            "p99_ms": float(np.percentile(t, 99)) * 1e3}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--reference", default=None)
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 64])
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args()
    rows = []
    for b in a.batches:
        for d in ("f32", "bf16"):
            rows.append(ours(b, d, a.iters))
            print(rows[-1], flush=True)
        if a.reference:
            for d in ("f32", "bf16"):
                rows.append(reference(a.reference, b, d, max(a.iters // 4, 20)))
                print(rows[-1], flush=True)
    for r in rows:
        ref = [x for x in rows if x["impl"] == "reference" and x["batch"] == r["batch"]]
        if ref and r["impl"] == "ditjax":
            r["x_ref_best"] = min(x["p50_ms"] for x in ref) / r["p50_ms"]
    text = f"Device: {device_name()}\n\n" + markdown_table(rows, [
        ("impl", "impl"), ("batch", "batch"), ("dtype", "precision"), ("p50_ms", "p50 ms"), ("p99_ms", "p99 ms"),
        ("x_ref_best", "x faster than ref best")])
    print(text)
    if a.out:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
