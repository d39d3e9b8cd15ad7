"""Action latency: p50/p99 of one `policy.sample` call (encode once + 10 DDIM steps + un-normalise).

    python benchmarks/latency.py --out DIR [--reference PATH_TO_DIT_POLICY] [--batch 64] [--smoke]

The `latency` cases of benchmarks/suite.py: the 3-camera 224x224 dit_release policy at batch 1 for each
sampling variant (plain loop, modulation plan (default), unrolled steps, vmapped camera tokenizers, cuDNN
attention), batch --batch in bf16 and f32, and with --reference the reference's `get_actions` (eager and bf16
autocast) in the same call. Timed from inputs on the device to actions ready on the device. Writes
DIR/latency.md.
"""

from __future__ import annotations

import suite


if __name__ == "__main__":
    suite.group_main("latency", "lat_batch", "the large-batch rows")
