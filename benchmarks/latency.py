"""Action latency: p50/p99 of one `policy.sample` call (encode once + 10 DDIM steps + un-normalise).

    python benchmarks/latency.py --out DIR [--reference PATH_TO_DIT_POLICY] [--batch 64] [--smoke]

The `latency` cases of benchmarks/suite.py: the 3-camera 224x224 dit_release policy at batch 1 for each
sampling variant (plain loop, modulation plan (default), unrolled steps, vmapped camera tokenizers, cuDNN
attention), batch --batch in bf16 and f32, and with --reference the reference's `get_actions` (eager and bf16
autocast) in the same call. Timed from inputs on the device to actions ready on the device. Writes
DIR/latency.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import suite


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--reference", default=None)
    p.add_argument("--batch", type=int, default=suite.FULL["lat_batch"], help="the large-batch rows")
    p.add_argument("--smoke", action="store_true", help="toy sizes (CPU check)")
    suite.add_harness_args(p)
    a = p.parse_args()
    scale = suite.SMOKE if a.smoke else dict(suite.FULL, lat_batch=a.batch)
    suite.run_suite(["latency"], a.out, reference=a.reference, scale=scale, **suite.harness_kwargs(a))


if __name__ == "__main__":
    main()
