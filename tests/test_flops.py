"""The benchmarks' FLOP counter (benchmarks/common.py: jaxpr_flops) on hand-countable programs."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from common import jaxpr_flops  # noqa: E402


def test_matmul_conv_scan_cond_and_grad_counts():
    a, b = jnp.ones((4, 8)), jnp.ones((8, 16))
    assert jaxpr_flops(lambda x, y: x @ y, a, b) == 2 * 4 * 8 * 16
    img, w = jnp.ones((2, 10, 10, 3)), jnp.ones((3, 3, 3, 5))  # NHWC, HWIO, SAME -> [2, 10, 10, 5]
    conv = lambda x, k: jax.lax.conv_general_dilated(x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    assert jaxpr_flops(conv, img, w) == 2 * (2 * 10 * 10 * 5) * (3 * 3 * 3)
    # grouped convolution: each output sees only its group's input channels
    wg = jnp.ones((3, 3, 1, 6))
    gconv = lambda x, k: jax.lax.conv_general_dilated(x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                                      feature_group_count=3)
    assert jaxpr_flops(gconv, img, wg) == 2 * (2 * 10 * 10 * 6) * (3 * 3 * 1)
    # a scan body counts once per iteration, inside jit too
    scanned = jax.jit(lambda x, y: jax.lax.scan(lambda c, _: (c @ y[:8, :8], None), x[:, :8], None, length=5)[0])
    assert jaxpr_flops(scanned, a, b) == 5 * 2 * 4 * 8 * 8
    # cond: the costliest branch
    branchy = lambda p, x, y: jax.lax.cond(p, lambda: (x @ y).sum(), lambda: x.sum())
    assert jaxpr_flops(branchy, True, a, b) == 2 * 4 * 8 * 16
    # forward + backward of a matmul: 3 matmuls of the same size (y, dL/dx; x's gradient only)
    assert jaxpr_flops(jax.grad(lambda x, y: (x @ y).sum()), a, b) == 2 * (2 * 4 * 8 * 16)
    assert jaxpr_flops(jax.grad(lambda x, y: (x @ y).sum(), argnums=(0, 1)), a, b) == 3 * (2 * 4 * 8 * 16)
