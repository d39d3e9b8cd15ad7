"""Training-step throughput of ditjax beside the PyTorch reference, on one accelerator.

    python benchmarks/train_step.py --out DIR [--reference PATH_TO_DIT_POLICY] [--batch 150] [--smoke]

The `train` cases of benchmarks/suite.py (compiled in parallel, timed one at a time): dit_release at batch 150
(3 x 224x224) in bf16 (with a kernel profile) and f32, dit_paper bf16, the 128x128 config of the issue-6 runs,
the step split into its ResNet and transformer parts, and, with --reference, the reference's own code under
bf16 autocast with and without torch.compile. Writes DIR/train_step.md (ms/step, samples/s, FLOPs counted on
the jaxpr, MFU against the bf16 matmul rate measured in the same call, peak memory) and DIR/profile.md.
"""

from __future__ import annotations

import suite


if __name__ == "__main__":
    suite.group_main("train", "batch", "the training batch")
