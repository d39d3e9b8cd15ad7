"""Closed-loop throughput: env steps per second for batched MJX rollouts, with and without render and policy.

    python benchmarks/rollout.py --out DIR [--task aloha_transfer_cube] [--worlds 1 64 1024]
                                 [--physics-worlds 1 64 1024 4096] [--steps 20] [--image-size 224]
                                 [--preset dit_release] [--smoke]

The `rollout` cases of benchmarks/suite.py: physics only; physics + render (3 cameras every step); physics +
render + policy (`ditjax.rollout`, temporal ensembling) queried every step and every 10 steps (rendering
only when the policy looks); and the same episode as a sequential loop (MuJoCo C `mj_step`, one world,
images from our renderer at batch 1, the jitted policy at batch 1). Writes DIR/rollout.md: steps/s after
compilation, the policy's FLOPs per query (counted on the jaxpr), the policy's TFLOP/s as a fraction of the
bf16 matmul rate measured in the same call, and the speed-up over the sequential loop.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import suite


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--task", default="aloha_transfer_cube")
    p.add_argument("--worlds", type=int, nargs="+", default=list(suite.FULL["worlds"]))
    p.add_argument("--physics-worlds", type=int, nargs="+", default=list(suite.FULL["physics_worlds"]))
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--image-size", type=int, default=suite.FULL["image"])
    p.add_argument("--preset", default=suite.FULL["preset"])
    p.add_argument("--smoke", action="store_true", help="toy sizes (CPU check)")
    suite.add_harness_args(p)
    a = p.parse_args()
    scale = suite.SMOKE if a.smoke else dict(suite.FULL, worlds=tuple(a.worlds),
                                             physics_worlds=tuple(a.physics_worlds), image=a.image_size,
                                             preset=a.preset)
    suite.run_suite(["rollout"], a.out, task=a.task, rollout_steps=a.steps, scale=scale,
                    **suite.harness_kwargs(a))


if __name__ == "__main__":
    main()
