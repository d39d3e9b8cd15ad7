"""Training-step throughput of ditjax (and optionally the PyTorch reference) on one accelerator.

    python benchmarks/train_step.py [--reference PATH_TO_DIT_POLICY] [--batch 150] [--out benchmarks/train_step.md]

Each case runs in its own process (clean peak-memory counter). Reports ms/step, samples/s, model FLOPs per
step from XLA's (pre-optimisation) cost analysis, MFU against the card's measured bf16 matmul rate, and peak device memory.
The reference is timed with its own code (eager f32, bf16 autocast, bf16 autocast + torch.compile) on the
same shapes: 3 cameras at 224x224, 14-D proprio/actions, chunk 100.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (RELEASE, device_name, emit, jax_bf16_matmul_tflops, markdown_table,  # noqa: E402
                    run_isolated, time_calls)


def ours(preset: str, dtype: str, batch: int, iters: int, augment: bool) -> dict:
    import jax
    import jax.numpy as jnp
    import ditjax
    from ditjax import train as T

    over = dict(RELEASE, compute_dtype="bfloat16" if dtype == "bf16" else "float32")
    cfg = ditjax.PolicyConfig.preset(preset, **over)
    policy = ditjax.make_policy(cfg)
    tcfg = T.TrainConfig(steps=100_000, batch_size=batch, augment=augment)
    state = T.init_state(policy, tcfg, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    batch_np = {"images": {c: rng.integers(0, 255, (batch, *cfg.image_size, 3), dtype=np.uint8) for c in cfg.cameras},
                "proprio": rng.normal(size=(batch, cfg.proprio_dim)).astype(np.float32),
                "actions": rng.uniform(-1, 1, size=(batch, cfg.chunk, cfg.action_dim)).astype(np.float32),
                "action_mask": np.ones((batch, cfg.chunk), bool)}
    if cfg.goal_dim:
        batch_np["goal"] = rng.normal(size=(batch, cfg.goal_dim)).astype(np.float32)
    data = jax.device_put(batch_np)
    step = T.jit_train_step(T.make_train_step(policy, tcfg, jax.random.PRNGKey(1)))
    lowered = step.lower(state, data)
    # Pre-optimisation HLO cost: on GPU the compiled module's convolutions and GEMMs are library custom calls
    # whose FLOPs XLA's post-optimisation analysis does not count.
    cost = lowered.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    lowered.compile()
    flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    holder = {"s": state}

    def one():
        holder["s"], m = step(holder["s"], data)
        return m["loss"]

    t = time_calls(one, iters, warmup=3, sync=lambda o: o.block_until_ready())
    stats = jax.devices()[0].memory_stats() or {}
    ms = float(np.median(t)) * 1e3
    return {"impl": "ditjax", "preset": preset, "dtype": dtype, "augment": augment, "batch": batch,
            "ms": ms, "p90_ms": float(np.percentile(t, 90)) * 1e3, "samples_s": batch / (ms / 1e3),
            "gflop": flops / 1e9, "params_m": ditjax.count_params(state.params) / 1e6,
            "peak_gib": stats.get("peak_bytes_in_use", float("nan")) / 2 ** 30}


def reference(ref: str, mode: str, batch: int, iters: int) -> dict:
    import torch
    from common import build_reference_agent
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    agent = build_reference_agent(ref).to(dev).train()
    opt = torch.optim.AdamW(agent.parameters(), lr=3e-4, betas=(0.95, 0.999), weight_decay=1e-6)
    g = torch.Generator(device="cpu").manual_seed(0)
    imgs = {f"cam{i}": torch.randn(batch, 1, 3, 224, 224, generator=g).to(dev) for i in range(3)}
    obs = torch.randn(batch, 14, generator=g).to(dev)
    ac = torch.rand(batch, 100 * 14, generator=g).to(dev) * 2 - 1
    mask = torch.ones(batch, 100 * 14, device=dev)
    fwd = agent
    if mode == "bf16_compile":
        fwd = torch.compile(agent)

    def one():
        opt.zero_grad(set_to_none=True)
        if mode == "f32":
            loss = fwd(imgs, obs, ac, mask)
        else:
            with torch.autocast(dev, dtype=torch.bfloat16):
                loss = fwd(imgs, obs, ac, mask)
        loss.backward()
        opt.step()
        return loss

    t = time_calls(one, iters, warmup=5 if mode == "bf16_compile" else 3, sync=lambda o: torch.cuda.synchronize() if dev == "cuda" else None)
    ms = float(np.median(t)) * 1e3
    n = sum(p.numel() for p in agent.parameters())
    return {"impl": "reference", "preset": "dit_release", "dtype": mode, "augment": False, "batch": batch, "ms": ms,
            "p90_ms": float(np.percentile(t, 90)) * 1e3, "samples_s": batch / (ms / 1e3), "params_m": n / 1e6,
            "peak_gib": torch.cuda.max_memory_allocated() / 2 ** 30 if dev == "cuda" else float("nan"),
            "tf32_matmul": torch.backends.cuda.matmul.allow_tf32}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--reference", default=None, help="dit-policy checkout to time beside ours")
    p.add_argument("--batch", type=int, default=150)
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--presets", nargs="+", default=["dit_release", "dit_paper"])
    p.add_argument("--out", type=Path, default=None, help="write the markdown table here")
    p.add_argument("--no-aug-case", action="store_true", help="skip the row with on-device augmentation")
    p.add_argument("--case-timeout", type=int, default=240, help="seconds allowed per isolated case")
    p.add_argument("--case", nargs="+", default=None, help=argparse.SUPPRESS)  # internal: one isolated case
    a = p.parse_args()
    if a.case:
        kind = a.case[0]
        if kind == "ours":
            emit(ours(a.case[1], a.case[2], a.batch, a.iters, a.case[3] == "aug"))
        elif kind == "ref":
            emit(reference(a.reference, a.case[1], a.batch, a.iters))
        elif kind == "peak":
            emit({"bf16_tflops": jax_bf16_matmul_tflops()})
        return
    me = Path(__file__)
    common = ["--batch", str(a.batch), "--iters", str(a.iters)] + (["--reference", a.reference] if a.reference else [])
    peak = run_isolated(me, common + ["--case", "peak"]).get("bf16_tflops", float("nan"))
    # Most wanted first, so a time limit still leaves the headline comparison.
    cases = [["ours", "dit_release", "bf16", "noaug"]] + ([["ref", "bf16_compile"]] if a.reference else [])
    cases += [["ours", "dit_release", "f32", "noaug"]] + ([["ref", "bf16"], ["ref", "f32"]] if a.reference else [])
    if not a.no_aug_case:
        cases.append(["ours", "dit_release", "bf16", "aug"])
    cases += [["ours", pr, "bf16", "noaug"] for pr in a.presets if pr != "dit_release"]  # last: optional
    rows = []
    for c in cases:
        t0 = time.perf_counter()
        r = run_isolated(me, common + ["--case"] + c, timeout=a.case_timeout)
        r["case_s"] = time.perf_counter() - t0
        if "gflop" in r:
            r["mfu"] = r["gflop"] * 1e9 / (r["ms"] / 1e3) / (peak * 1e12)
        rows.append(r)
        print(r, flush=True)
        write_table(rows, peak, a.out)  # after every case, so a time limit keeps what finished


def write_table(rows, peak, out):
    best_ref = min((r["ms"] for r in rows if r.get("impl") == "reference" and "ms" in r), default=None)
    for r in rows:
        if best_ref and "ms" in r:
            r["speedup_vs_ref_best"] = best_ref / r["ms"]
    table = markdown_table(rows, [("impl", "impl"), ("preset", "preset"), ("dtype", "precision"),
                                  ("augment", "aug"), ("batch", "batch"), ("ms", "ms/step"),
                                  ("samples_s", "samples/s"), ("gflop", "GFLOP/step"), ("mfu", "MFU"),
                                  ("peak_gib", "peak GiB"), ("params_m", "params (M)"),
                                  ("speedup_vs_ref_best", "x ref best")])
    errors = [r for r in rows if "error" in r]
    header = f"Device: {device_name()}; measured bf16 matmul peak {peak:.0f} TFLOP/s (8192^3, jax)\n\n"
    text = header + table + ("\n\nErrors:\n" + "\n".join(str(e) for e in errors) if errors else "")
    print(text)
    if out:
        out.write_text(text + "\n")

if __name__ == "__main__":
    main()
