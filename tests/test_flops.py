"""The benchmarks' tooling (benchmarks/common.py): the FLOP counter on hand-countable programs, the
kernel-profile helpers, and the bf16 agreement report (benchmarks/bf16_agreement.py)."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from common import (busy_time, jaxpr_flops, kernel_class, model_flops, profile_markdown,  # noqa: E402
                    summarize_kernels)
import bf16_agreement  # noqa: E402
import numpy as np  # noqa: E402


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


def test_matmul_peak_is_a_positive_rate_from_back_to_back_blocks(monkeypatch):
    """The peak's denominator: the best block of back-to-back matmuls, after a warm-up (tiny on the CPU)."""
    import common
    calls = []
    real = common.time_back_to_back
    monkeypatch.setattr(common, "time_back_to_back", lambda *a, **k: calls.append(k) or real(*a, **k))
    rate = common.jax_bf16_matmul_tflops(n=64, iters=3, warmup_s=0.01, blocks=4)
    assert np.isfinite(rate) and rate > 0
    assert len(calls) == 4 and all(k["blocks"] == 1 and k["warmup"] == 0 for k in calls)


def test_pallas_kernel_counts_once_per_grid_program():
    """A tiled Pallas GEMM counts the whole product, not one tile's (the suite's Pallas FFN rows)."""
    import mlp_epilogue
    x, w, b = jnp.ones((256, 128)), jnp.ones((128, 256)), jnp.zeros((256,))
    for bm, bn in ((128, 128), (64, 256)):
        tiled = lambda x, w, b: mlp_epilogue.gelu_fc2_pallas(x, w, b, bm=bm, bn=bn, bk=64, interpret=True)
        assert jaxpr_flops(tiled, x, w, b) == 2 * 256 * 128 * 256


def test_kernel_profile_helpers():
    # overlapping kernels on two streams count once; gaps do not count
    assert busy_time([(0, 10), (5, 12), (20, 25), (21, 22)]) == 17
    assert busy_time([]) == 0
    # XLA fusion names that merely contain "convert" are not convolutions
    assert kernel_class("loop_compare_convert_select_fusion") == "loop/elementwise fusion"
    assert kernel_class("sm90_xmma_fprop_implicit_gemm_bf16bf16_bf16f32") == "convolution (cuDNN)"
    assert kernel_class("nvjet_sm90_tst_128x232_64x4_2x1_v_bz_coopA_NNT") == "matmul (cuBLAS/cutlass)"
    assert kernel_class("input_reduce_fusion_104") == "reduction fusion (norm statistics, sums)"


def test_kernel_summary_counts_launches_per_class_and_short_kernels():
    # two calls: each one 100 us convolution and three 2 us elementwise kernels, one of them overlapping it
    conv = "sm90_xmma_fprop_implicit_gemm_bf16bf16_bf16f32"
    events = []
    for call in range(2):
        t = call * 1_000_000
        events += [(conv, t, 100_000), ("loop_add_fusion", t + 50_000, 2_000),
                   ("loop_add_fusion", t + 200_000, 2_000), ("loop_mul_fusion_3", t + 300_000, 2_000)]
    s = summarize_kernels(events, iters=2, wall_s=2e-3)
    assert s["wall_ms"] == 1.0 and s["kernels_per_call"] == 4
    assert s["busy_ms"] == (100_000 + 2 * 2_000) / 1e6          # the overlapping kernel counts once
    assert s["short_per_call"] == 3 and s["short_ms"] == 3 * 2_000 / 1e6
    assert s["class_launches"] == {"convolution (cuDNN)": 1, "loop/elementwise fusion": 3}
    assert s["classes"]["convolution (cuDNN)"] == 0.1
    assert s["top"][0]["kernel"] == conv and s["top"][1] == {"kernel": "loop_add_fusion", "class":
                                                             "loop/elementwise fusion", "ms": 0.004, "calls": 2}
    text = profile_markdown("case", dict(s, gpu_lines=[]))
    assert "4 kernels, of which 3 shorter than 5 us (0.01 ms)" in text
    assert "| convolution (cuDNN) | 0.1 | 0.9615 | 1 |" in text


def test_model_flops_count_the_direct_stem_and_leave_the_running_form_alone(monkeypatch):
    """MFU's FLOPs: the ResNet-18 stem as the 7x7 conv the model specifies, not the space-to-depth form (with
    its zero taps and zero channel) that runs; the stem switch is restored and the program traced afterwards
    runs the space-to-depth form."""
    from ditjax import nn, vision
    p = nn.conv_init(jax.random.PRNGKey(0), 7, 3, 8)
    x = jnp.ones((2, 16, 16, 3))

    def stem(p, x):  # the stem as `_resnet18_apply` picks it
        return vision.stem_conv_s2d(p, x) if vision.STEM_SPACE_TO_DEPTH else nn.conv(p, x, stride=2, padding=3)
    direct = 2 * (2 * 8 * 8 * 8) * (7 * 7 * 3)                 # [2, 8, 8, 8] outputs, 7x7x3 taps each
    assert model_flops(lambda: lambda p, x: stem(p, x), p, x) == direct
    assert vision.STEM_SPACE_TO_DEPTH is True
    assert jaxpr_flops(stem, p, x) == 2 * (2 * 8 * 8 * 8) * (4 * 4 * 16)   # what runs: 4x4 taps over 16 channels
    # inference's phase stem (3x3 taps over 4x4 blocks, four phases out) is counted as the direct conv too
    monkeypatch.setattr(vision, "STEM_PHASES_MIN_BATCH", 2)
    params = {"conv1": nn.conv_init(jax.random.PRNGKey(1), 7, 3, 16), "bn1": nn.group_norm_init(16)}  # 16 groups
    pooled = lambda: lambda q, v: vision.resnet18_stem(q, v, inference=True)
    assert model_flops(pooled, params, x) == 2 * (2 * 8 * 8 * 16) * (7 * 7 * 3)
    assert jaxpr_flops(pooled(), params, x) == 2 * (2 * 4 * 4 * 4 * 16) * (3 * 3 * 48)   # what runs


def test_bf16_agreement_report_judges_windows_after_the_first_and_adds_the_noise_floor():
    steps = np.arange(1, 101, dtype=np.float64)
    f32 = np.stack([steps, np.full(100, 1.0)], 1)
    bf16 = f32.copy()
    bf16[:10, 1] = 2.0                    # the first window is not judged: +100% there still passes
    bf16[50:60, 1] = 1.04                 # +4% in window 6
    floor = f32.copy()
    floor[90:, 1] = 0.9                   # the other seed: -10% in the last window
    runs = {"f32": f32, "bf16": bf16, "f32_seed1": floor}
    text, verdict = bf16_agreement.report(runs, "tiny", 100, 2, floor_seed=1)
    assert verdict == "pass" and "worst gap after the first window 4.00%" in text
    assert "| 51-60 | 1.0000 | 1.0400 | +4.00% |" in text
    assert "Noise floor, f32 at seed 1 against seed 0: worst gap after the first window 10.00%" in text
    assert "The bf16 gap (4.00%) is inside f32's own run-to-run spread" in text
    bf16[20:30, 1] = 0.94                 # -6% in window 3: over the 5% tolerance
    text, verdict = bf16_agreement.report({"f32": f32, "bf16": bf16}, "tiny", 100, 2)
    assert verdict == "fail" and "6.00%" in text and "Noise floor" not in text
    floor[90:, 1] = 0.97                  # a floor of 3%: the 6% bf16 gap is outside it, and still fails
    text, verdict = bf16_agreement.report({"f32": f32, "bf16": bf16, "f32_seed1": floor}, "tiny", 100, 2, floor_seed=1)
    assert verdict == "fail" and "The bf16 gap (6.00%) is outside f32's own run-to-run spread" in text


def test_bf16_agreement_reuses_finished_runs_and_trains_only_the_rest(tmp_path, monkeypatch):
    """A call killed after two of its three runs loses only the third: a rerun reads the finished logs."""
    import json
    import train
    for name, loss in (("f32", 1.0), ("bf16", 1.01)):
        (tmp_path / name).mkdir()
        rows = [json.dumps({"step": s, "loss": loss}) for s in range(1, 21)]
        (tmp_path / name / "metrics.jsonl").write_text("\n".join(rows) + "\n")
    (tmp_path / "f32_seed1").mkdir()   # unfinished: 5 of 20 steps
    (tmp_path / "f32_seed1" / "metrics.jsonl").write_text(
        "\n".join(json.dumps({"step": s, "loss": 2.0}) for s in range(1, 6)) + "\n")
    trained = []

    def fake_main(args):
        out = Path(args[args.index("--out") + 1])
        trained.append(out.name)
        (out / "metrics.jsonl").write_text("\n".join(json.dumps({"step": s, "loss": 1.02}) for s in range(1, 21)))
        return 0
    monkeypatch.setattr(train, "main", fake_main)
    assert bf16_agreement.main(["--steps", "20", "--out", str(tmp_path), "--floor-seed", "1"]) == 0
    assert trained == ["f32_seed1"]
    text = (tmp_path / "agreement.md").read_text()
    assert "+1.00%" in text and "Noise floor" in text


def test_query_flop_split_parts_add_up_and_only_the_decoder_scales_with_the_ddim_steps():
    """benchmarks/query_flops.py: tokenizers + encoder + decoder is the whole query; the decoder (its steps of
    blocks and their per-step modulation plan) is linear in the step count, the rest does not depend on it."""
    import query_flops
    two, four = query_flops.split("tiny", steps=2), query_flops.split("tiny", steps=4)
    for s in (two, four):
        assert min(s.values()) > 0
        assert abs(s["tokenizers"] + s["encoder"] + s["decoder"] - s["total"]) < 1e-9 * s["total"]
    assert four["tokenizers"] == two["tokenizers"] and four["encoder"] == two["encoder"]
    assert abs(four["decoder"] - 2 * two["decoder"]) < 1e-9 * four["decoder"]


def test_hlo_fusion_sources_name_the_lines_a_fusion_was_traced_from():
    """A kernel profile's fusion names read as code: the GroupNorm fusions of a compiled gradient point at
    nn.py's GroupNorm lines, the backward ones are marked, and a profile row with that name gets the source."""
    from common import annotate_kernels, hlo_fusion_sources
    from ditjax import nn
    p = nn.group_norm_init(8)
    grad = jax.jit(jax.grad(lambda p, x: jnp.sum(nn.group_norm(p, x, groups=2, relu=True) ** 2)))
    text = grad.lower(p, jnp.ones((2, 4, 4, 8))).compile().as_text()
    info = hlo_fusion_sources(text)
    assert info, "the compiled gradient has fusions"
    sources = [s for f in info.values() for s in f["source"]]
    assert sources and all(s.startswith("nn.py:") for s in sources)
    assert any("_group_norm_stats" in s for s in sources)
    assert {f["backward"] for f in info.values()} == {True, False}  # the forward's statistics and the backward
    name, f = next(iter(info.items()))
    assert all(op not in f["ops"] for op in ("parameter", "constant")) and sum(f["ops"].values()) > 0
    dotted = next(k for k in info if "." in k)  # the GPU's kernel for fusion "x_fusion.1" is "x_fusion_1"
    prof = annotate_kernels({"top": [{"kernel": name, "ms": 1.0}, {"kernel": "sm90_xmma_fprop", "ms": 2.0},
                                     {"kernel": dotted.replace(".", "_"), "ms": 0.5}]}, text)
    assert prof["top"][0]["source"].startswith(("fwd ", "bwd ")) and f["shape"] in prof["top"][0]["source"]
    assert "source" not in prof["top"][1]                                    # a library kernel has no fusion
    assert info[dotted]["shape"] in prof["top"][2]["source"]
    table = profile_markdown("t", dict(summarize_kernels([], 1, 1e-3), top=prof["top"]))
    assert "traced from" in table and "nn.py:" in table


def test_model_flops_count_attention_with_dropout_as_the_einsum_path(monkeypatch):
    """The Pallas training attention recomputes scores in its backward pass and runs padded tiles: MFU's FLOPs
    count the model's einsums instead, and the switch is restored."""
    from ditjax import nn
    monkeypatch.setattr(nn, "TRAIN_ATTENTION", "pallas")
    params = nn.attention_init(jax.random.PRNGKey(0), 32)
    x = jnp.ones((2, 5, 32))
    key = jax.random.PRNGKey(1)

    def make():
        return jax.grad(lambda p, x: nn.attention(p, x, heads=2, dropout_rate=0.1, key=key, train=True).sum())
    counted = model_flops(make, params, x)
    assert nn.TRAIN_ATTENTION == "pallas"
    monkeypatch.setattr(nn, "TRAIN_ATTENTION", "xla")
    assert counted == jaxpr_flops(make(), params, x)
    monkeypatch.setattr(nn, "TRAIN_ATTENTION", "pallas")
    assert jaxpr_flops(make(), params, x) != counted   # what runs: the kernels' padded tiles, counted differently
