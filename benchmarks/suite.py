"""Every GPU benchmark of issues 6 and 8 in one device call: compiled in parallel waves, timed in series.

    python benchmarks/suite.py --out DIR [--reference .ref/dit-policy] [--budget-s 480] [--only train latency profile rollout]
                                [--cases GLOB...] [--hold-file PATH]

Writes DIR/train_step.md, DIR/latency.md, DIR/rollout.md (rewritten after every case, so a killed call keeps
what finished), DIR/results.json and one log per case under DIR/logs/. See benchmarks/harness.py for how
cases share the card without sharing timed regions. Cases:
  train    ditjax dit_release bf16/f32 at batch 150 (3 x 224x224), dit_paper bf16, the 128x128 config the
           issue-6 runs train (the step alone, and train.py's whole loop on synthetic episodes, with the
           host-to-device copy in the data thread or in the loop's), the reference (its own code) under bf16
           autocast with and without torch.compile, and the step split into its parts (ResNets only,
           transformer only).
  latency  policy.sample at batch 1 (bf16) for each sampling variant (plain loop / modulation plan (default) /
           plan + unrolled steps / plan + vmapped camera tokenizers), batch 64 bf16 and f32, and the
           reference's get_actions.
  profile  kernel-time profiles (jax.profiler trace, summed per kernel class and per kernel; DIR/profile.md) of
           the dit_release bf16 train step and of batch-1 sampling, with A/B rows in the same wave: two-pass
           GroupNorm, the sampling variants, and XLA command buffers that also capture loops (XLA_FLAGS).
  rollout  env steps/s: physics, + render (3 cameras), + policy queried every step and every 10 steps, for 1, 64,
           1024 and 4096 worlds (the policy at 4096 only every 10 steps); a sequential MuJoCo C loop with the
           policy at batch 1, queried every step and every 10 steps; the policy query alone at 1024 worlds,
           profiled.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (RELEASE, markdown_table, model_flops, profile_markdown,  # noqa: E402
                    time_back_to_back, time_calls)
import harness  # noqa: E402

ROLLOUT_CAMS = ("cam_high", "cam_low", "cam_right_wrist")


# ----------------------------------------------------------------------------------------------- worker setups

def _group_norm_two_pass(params, x_NHWC, *, groups, eps=1e-5):
    """The GroupNorm ditjax used before the one-pass version (mean, then centred variance, then normalise):
    the "gn": "two_pass" variant, so the same call measures both."""
    import jax
    import jax.numpy as jnp
    n, h, w, c = x_NHWC.shape
    x = x_NHWC.astype(jnp.float32).reshape(n, h, w, groups, c // groups)
    mean = x.mean(axis=(1, 2, 4), keepdims=True)
    var = jnp.square(x - mean).mean(axis=(1, 2, 4), keepdims=True)
    y = ((x - mean) * jax.lax.rsqrt(var + eps)).reshape(n, h, w, c)
    return (y * params["scale"] + params["bias"]).astype(x_NHWC.dtype)


def _apply_variant(spec):
    from ditjax import nn
    if spec.get("gn") == "two_pass":
        nn.group_norm = _group_norm_two_pass
    if spec.get("gn") == "custom_vjp":
        nn.GROUP_NORM_GRADIENT = "custom_vjp"
    if spec.get("attention"):  # "xla", "cudnn" or "auto" (the default)
        nn.ATTENTION_IMPLEMENTATION = None if spec["attention"] == "xla" else spec["attention"]
    if spec.get("cudnn_fused_qkv"):  # cuDNN attention on q/k/v sliced out of one fused projection
        nn.CUDNN_SEPARATE_QKV = False
    if spec.get("gelu") == "sigmoid":  # the tanh-GELU as x * sigmoid(2u), the same function
        from mlp_epilogue import gelu_tanh_as_sigmoid
        nn.gelu_tanh = gelu_tanh_as_sigmoid
    if spec.get("ffn"):  # "pallas_fc1" / "pallas_fc2": inference FFNs with the GELU inside a Pallas GEMM
        _use_pallas_ffn(spec["ffn"])
    if spec.get("fused_layout"):  # the fused decoder's switches, e.g. {"SPLIT_QKV": True, "ROW_TILE": 64}
        from ditjax import fused_decoder
        for name, value in spec["fused_layout"].items():
            assert hasattr(fused_decoder, name), name
            setattr(fused_decoder, name, value)
    if spec.get("stem") == "direct":
        from ditjax import vision
        vision.STEM_SPACE_TO_DEPTH = False
    if spec.get("stem") == "s2d_2x2_inference":  # inference on the 2x2 space-to-depth stem (before 2026-12-25)
        from ditjax import vision
        vision.STEM_PHASES = False
    if spec.get("stem") == "s2d_2x2_train":  # training on the 2x2 space-to-depth stem (before 2026-12-25, 30th)
        from ditjax import vision
        vision.STEM_PHASES_TRAIN = False
    if spec.get("stem") == "s2d_12ch":  # space-to-depth stem without the zero channel (before the seventh session)
        from ditjax import vision
        vision.STEM_PAD_CHANNELS = False
    if spec.get("pool") == "reduce_window":
        import jax
        from ditjax import vision

        def pool(x, padding):  # the max pool ditjax used before the nine-slice version
            pads = ((0, 0), (padding, padding), (padding, padding), (0, 0)) if isinstance(padding, int) else padding
            return jax.lax.reduce_window(x, -jax.numpy.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), pads)
        vision._max_pool_3x3_s2 = pool
    if spec.get("pool") == "nine_slice_autodiff":  # the nine-slice maximum differentiated by autodiff (before the VJP)
        from ditjax import vision
        vision._max_pool_3x3_s2 = lambda x, padding: vision._pool9_max(x, ((padding, padding),) * 2)
    if spec.get("pool") == "interior_pad_backward":  # the hand-written backward as first built (sixth session)
        from ditjax import vision
        vision.POOL_BACKWARD = "interior_pad"
    if spec.get("dropout_bits"):  # "threefry" (JAX's bernoulli) or "hash" (nn.hash_bits)
        nn.DROPOUT_BITS = spec["dropout_bits"]
    if spec.get("train_attention"):  # "xla" or "pallas" (ditjax.flash_attention's kernels)
        nn.TRAIN_ATTENTION = spec["train_attention"]
    from ditjax import flash_attention
    if spec.get("flash_pad"):  # the kernels on q/k/v padded by XLA (plain loads) instead of masked loads
        flash_attention.PAD_TOKENS = True
    if spec.get("flash_tiles"):  # "pow2" (the default) or "blocks": how the kernels tile tokens
        flash_attention.TILES = spec["flash_tiles"]
    if spec.get("flash_qkv"):  # "packed" (the default), "sliced" or "separate": how the kernels get q/k/v
        nn.FLASH_QKV = spec["flash_qkv"]


PALLAS_FFN_TILES = {"pallas_fc1": dict(bm=128, bn=256, bk=64, warps=8, stages=3, form="exp"),
                    "pallas_fc2": dict(bm=64, bn=512, bk=64, warps=8, stages=3, form="exp")}


def _use_pallas_ffn(which):
    """dit_decoder.ffn without dropout with its GELU inside a Pallas GEMM (mlp_epilogue.py): "pallas_fc1" fuses
    linear1 + GELU (linear2 XLA's), "pallas_fc2" applies the GELU as linear2's kernel loads the hidden (linear1
    XLA's). Shapes that do not divide into the tile, and training with dropout, keep the original."""
    import jax
    import mlp_epilogue
    from ditjax import dit_decoder
    original = dit_decoder.ffn
    interpret = jax.default_backend() != "gpu"  # Pallas' interpreter off the GPU (the CPU test)
    t = PALLAS_FFN_TILES[which]
    tiled, mlp = (("linear1", mlp_epilogue.mlp_pallas_fc1) if which == "pallas_fc1" else
                  ("linear2", mlp_epilogue.mlp_pallas_fc2))

    def ffn(params, x, *, rate, keys, train):
        rows = int(np.prod(x.shape[:-1]))
        k_in, n_out = params[tiled]["w"].shape
        if (train and rate) or rows % t["bm"] or k_in % t["bk"] or n_out % t["bn"]:
            return original(params, x, rate=rate, keys=keys, train=train)
        return mlp({"fc1": params["linear1"], "fc2": params["linear2"]}, x, interpret=interpret, **t)
    dit_decoder.ffn = ffn


def _maybe_profile(spec, fn, result, compiled=None):
    """With spec["profile"] = N: N more calls under the profiler; the kernel summary goes in the result. With
    the `compiled` program, its top kernels that are XLA fusions name the code they were traced from, and
    spec["profile_top"] (default 20) sets how many are listed."""
    if spec.get("profile"):
        import tempfile
        from common import annotate_kernels, kernel_profile
        result["profile"] = kernel_profile(fn, spec["profile"], tempfile.mkdtemp(prefix="ditjax_prof_"),
                                           top=spec.get("profile_top", 20))
        if compiled is not None:
            annotate_kernels(result["profile"], compiled.as_text())
    return result


def _ready(x):
    import jax
    return jax.block_until_ready(x)


def _peak_gib():
    import jax
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use", float("nan")) / 2 ** 30


def setup_peak(spec):
    import jax
    import jax.numpy as jnp
    n = spec.get("n", 8192)
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.bfloat16)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.bfloat16)
    f = jax.jit(lambda x, y: x @ y).lower(a, b).compile()

    def timed():
        t = time_calls(lambda: f(a, b), 20, warmup=3, sync=_ready)
        return {"bf16_tflops": 2 * n ** 3 / float(np.median(t)) / 1e12}
    return timed


def setup_train_ours(spec):
    _apply_variant(spec)
    import jax
    import ditjax
    from ditjax import train as T
    size = spec.get("image", 224)
    over = dict(RELEASE, image_size=(size, size), compute_dtype="bfloat16" if spec["dtype"] == "bf16" else "float32")
    cfg = ditjax.PolicyConfig.preset(spec["preset"], **over, **spec.get("cfg", {}))
    policy = ditjax.make_policy(cfg)
    batch = spec["batch"]
    tcfg = T.TrainConfig(steps=100_000, batch_size=batch, augment=spec.get("augment", False),
                         ema=spec.get("ema", 0.0), flat_optimizer=spec.get("flat_opt", True))
    state = T.init_state(policy, tcfg, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    data = jax.device_put({
        "images": {c: rng.integers(0, 255, (batch, size, size, 3), dtype=np.uint8) for c in cfg.cameras},
        "proprio": rng.normal(size=(batch, cfg.proprio_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(batch, cfg.chunk, cfg.action_dim)).astype(np.float32),
        "action_mask": np.ones((batch, cfg.chunk), bool)})
    step_fn = T.make_train_step(policy, tcfg, jax.random.PRNGKey(1))
    flops = model_flops(lambda: T.make_train_step(policy, tcfg, jax.random.PRNGKey(1)), state, data)
    step = T.jit_train_step(step_fn).lower(state, data).compile()
    holder = {"s": state}

    def one():
        holder["s"], m = step(holder["s"], data)
        return m["loss"]

    def timed():
        t = time_calls(one, spec.get("iters", 20), warmup=3, sync=_ready)
        ms = float(np.median(t)) * 1e3
        b2b = time_back_to_back(one, spec.get("iters", 20), warmup=1, sync=_ready) * 1e3
        return _maybe_profile(spec, one, {
            "impl": "ditjax", "preset": spec["preset"] + spec.get("label", ""), "dtype": spec["dtype"], "image": size,
            "batch": batch, "ms": ms, "p90_ms": float(np.percentile(t, 90)) * 1e3, "ms_b2b": b2b,
            "samples_s": batch / (ms / 1e3),
            "gflop": flops / 1e9, "params_m": ditjax.count_params(state.params) / 1e6, "peak_gib": _peak_gib()},
            compiled=step)
    return timed


def _synthetic_episodes(folder: Path, episodes: int, size: int, steps: int = 400):
    """ALOHA-shaped episodes (RELEASE's cameras and dimensions) of random pixels and actions: only the shapes
    matter for timing."""
    from ditjax.data import Episode, episode_path, write_episode
    rng = np.random.default_rng(0)
    for e in range(episodes):
        ep = Episode(images={c: rng.integers(0, 255, (steps, size, size, 3), dtype=np.uint8)
                             for c in RELEASE["cameras"]},
                     proprio=rng.normal(size=(steps, RELEASE["proprio_dim"])).astype(np.float32),
                     actions=rng.normal(size=(steps, RELEASE["action_dim"])).astype(np.float32),
                     task="aloha_insertion", instruction="insert the peg into the socket", fps=50.0, robot="aloha",
                     success=1.0)
        write_episode(episode_path(folder, e), ep)


def setup_train_loop(spec):
    """`train.py`'s whole loop (data thread, host-to-device copies, the step with augmentation and EMA, metrics
    read a step late) on synthetic episodes of the issue-6 shape, so its steps/s sits beside the step alone
    (`train_ours_small`). Setup runs a few steps to fill a compilation cache; the timed run loads from it, and
    its rate is the median of the metrics log's windows after the first."""
    import functools
    import tempfile
    from ditjax import train as T
    T.DEVICE_PUT_IN_THREAD = spec.get("put_in_thread", True)
    import train as cli
    size, batch = spec["image"], spec["batch"]
    root = Path(tempfile.mkdtemp(prefix="ditjax_loop_"))
    _synthetic_episodes(root / "data", spec.get("episodes", 12), size)
    args = ["--data", str(root / "data"), "--preset", spec["preset"], "--steps", "14000", "--batch-size",
            str(batch), "--bf16", "--ema", "0.999", "--set", "warmup_steps=200",
            "--log-every", str(spec.get("log_every", 25)),
            "--save-every", "0", "--no-progress", "--compile-cache", str(root / "xla")]
    args += ["--set", f"flat_optimizer={str(spec.get('flat_opt', True)).lower()}"]
    if spec.get("device_data"):
        args += ["--device-data"]
    real_fit = T.fit

    def run(out: Path, n: int):
        T.fit = functools.partial(real_fit, max_steps_this_run=n)
        try:
            if cli.main(args + ["--out", str(out)]) != 0:
                raise RuntimeError("train.py failed")
        finally:
            T.fit = real_fit
        return [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines() if x.strip()]
    run(root / "warm", 3)

    def timed():
        rows = run(root / "run", spec.get("steps", 150))
        rates = [r["steps_per_s"] for r in rows if "steps_per_s" in r][1:]
        ms = 1e3 / float(np.median(rates))
        return {"impl": "ditjax", "preset": spec["preset"] + spec.get("label", ""), "dtype": "bf16", "image": size,
                "batch": batch, "ms": ms, "samples_s": batch / (ms / 1e3), "windows": len(rates),
                "peak_gib": _peak_gib()}
    return timed


def setup_train_part(spec):
    """Forward + backward of one part of the dit_release loss (no optimiser): "tokenizers" (the three
    ResNets on the batch's images) or "noise_net" (encoder + decoder on random observation tokens). With the
    full step's row this splits a training step's time between the vision and transformer parts."""
    import jax
    import jax.numpy as jnp
    import ditjax
    from ditjax import dit, diffusion
    from ditjax.policy import obs_encoder_apply, obs_tokens_shape
    size, batch = spec.get("image", 224), spec["batch"]
    cfg = ditjax.PolicyConfig.preset(spec["preset"], **dict(RELEASE, image_size=(size, size)),
                                     compute_dtype="bfloat16")
    policy = ditjax.make_policy(cfg)
    params = jax.jit(policy.init)(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    key = jax.random.PRNGKey(1)
    bf = jnp.bfloat16
    cast = lambda p: jax.tree_util.tree_map(lambda x: x.astype(bf) if x.dtype == jnp.float32 else x, p)
    if spec["part"] == "tokenizers":
        obs = jax.device_put({"images": {c: rng.integers(0, 255, (batch, size, size, 3), dtype=np.uint8)
                                         for c in cfg.cameras},
                              "proprio": rng.normal(size=(batch, cfg.proprio_dim)).astype(np.float32)})

        def loss(p, obs):
            return jnp.mean(jnp.square(obs_encoder_apply(cast(p), cfg, obs, key=key, train=True, dtype=bf)
                                       .astype(jnp.float32)))
        args = (params, obs)
    else:
        n_tok, _ = obs_tokens_shape(cfg)
        tokens = jax.device_put(rng.normal(size=(batch, n_tok, cfg.d_model)).astype(np.float32))
        actions = jax.device_put(rng.uniform(-1, 1, size=(batch, cfg.chunk, cfg.action_dim)).astype(np.float32))
        schedule = diffusion.cosine_schedule(cfg.train_timesteps)

        def loss(p, tokens, actions):
            k_t, k_n, k_e, k_d = jax.random.split(key, 4)
            t = jax.random.randint(k_t, (batch,), 0, cfg.train_timesteps)
            noise = jax.random.normal(k_n, actions.shape)
            net = cast(p["noise_net"])
            enc = dit.encode(net, tokens.astype(bf), cfg, key=k_e, train=True)
            eps = dit.decode(net, diffusion.q_sample(schedule, actions, t, noise), t, enc, cfg, key=k_d, train=True)
            return jnp.mean(jnp.square(eps.astype(jnp.float32) - noise))
        args = (params, tokens, actions)
    grad = jax.value_and_grad(loss)
    flops = model_flops(lambda: jax.value_and_grad(loss), *args)
    fn = jax.jit(grad).lower(*args).compile()

    def timed():
        t = time_calls(lambda: fn(*args), spec.get("iters", 20), warmup=3, sync=_ready)
        ms = float(np.median(t)) * 1e3
        return _maybe_profile(spec, lambda: fn(*args), {
            "impl": "ditjax", "preset": f"{spec['preset']}: {spec['part']} fwd+bwd only", "dtype": "bf16",
            "image": size, "batch": batch, "ms": ms, "samples_s": batch / (ms / 1e3), "gflop": flops / 1e9,
            "peak_gib": _peak_gib()}, compiled=fn)
    return timed


def setup_train_ref(spec):
    import torch
    from common import build_reference_agent
    mode, batch = spec["mode"], spec["batch"]
    if mode == "tf32":  # f32 with TF32 matmuls, as the reference's eval script sets and XLA does for f32 by default
        torch.set_float32_matmul_precision("high")
    agent = build_reference_agent(spec["reference"]).cuda().train()
    opt = torch.optim.AdamW(agent.parameters(), lr=3e-4, betas=(0.95, 0.999), weight_decay=1e-6)
    g = torch.Generator(device="cpu").manual_seed(0)
    imgs = {f"cam{i}": torch.randn(batch, 1, 3, 224, 224, generator=g).cuda() for i in range(3)}
    obs = torch.randn(batch, 14, generator=g).cuda()
    ac = (torch.rand(batch, 100 * 14, generator=g) * 2 - 1).cuda()
    mask = torch.ones(batch, 100 * 14, device="cuda")
    fwd = torch.compile(agent) if mode == "bf16_compile" else agent

    def one():
        opt.zero_grad(set_to_none=True)
        if mode in ("f32", "tf32"):
            loss = fwd(imgs, obs, ac, mask)
        else:
            with torch.autocast("cuda", dtype=torch.bfloat16):
                loss = fwd(imgs, obs, ac, mask)
        loss.backward()
        opt.step()
        return loss

    for _ in range(3 if mode == "bf16_compile" else 1):  # torch.compile compiles at the first calls
        one()
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()

    def timed():
        sync = lambda o: torch.cuda.synchronize()
        t = time_calls(one, spec.get("iters", 20), warmup=3, sync=sync)
        ms = float(np.median(t)) * 1e3
        b2b = time_back_to_back(one, spec.get("iters", 20), warmup=1, sync=sync) * 1e3
        return {"impl": "reference", "preset": "dit_release", "dtype": mode, "image": 224, "batch": batch, "ms": ms,
                "p90_ms": float(np.percentile(t, 90)) * 1e3, "ms_b2b": b2b, "samples_s": batch / (ms / 1e3),
                "params_m": sum(p.numel() for p in agent.parameters()) / 1e6,
                "peak_gib": torch.cuda.max_memory_allocated() / 2 ** 30}
    return timed


def _perturbed(params, scale=0.02):
    """Every matrix plus scale x N(0, 1) noise (same dtype): at init the decoder's gates are zero, so each block is
    the identity and a fused-vs-XLA comparison would test only the head. Timing does not depend on the values."""
    import jax
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(7), len(leaves))
    return jax.tree.unflatten(tree, [a + (scale * jax.random.normal(k, a.shape)).astype(a.dtype) if a.ndim == 2 else a
                                     for a, k in zip(leaves, keys)])


def _dump_hlo(spec, compiled):
    """Write the compiled program's optimised HLO (gzip text) to $SUITE_HLO_DIR/<spec["dump_hlo"]>.hlo.txt.gz,
    so the fusion names in the case's kernel profile can be looked up: which tensors each one reads and
    writes."""
    import gzip
    root = os.environ.get("SUITE_HLO_DIR")
    if not (root and spec.get("dump_hlo")):
        return
    os.makedirs(root, exist_ok=True)
    with gzip.open(os.path.join(root, f"{spec['dump_hlo']}.hlo.txt.gz"), "wt") as f:
        f.write(compiled.as_text())


def _with_xla_attention(fn):
    """`fn` called with `nn.ATTENTION_IMPLEMENTATION` at XLA's (None) and set back after: the switch is read when
    a jitted `fn` traces, on its first call."""
    from ditjax import nn

    def call(*args):
        chosen, nn.ATTENTION_IMPLEMENTATION = nn.ATTENTION_IMPLEMENTATION, None
        try:
            return fn(*args)
        finally:
            nn.ATTENTION_IMPLEMENTATION = chosen
    return call


def setup_latency_ours(spec):
    _apply_variant(spec)
    import jax
    import jax.numpy as jnp
    import ditjax
    from ditjax.data.normalize import NormStats, unnormalize
    dtype, batch, size = spec["dtype"], spec["batch"], spec.get("image", 224)
    cfg = ditjax.PolicyConfig.preset(spec.get("preset", "dit_release"), **dict(RELEASE, image_size=(size, size)),
                                     compute_dtype="bfloat16" if dtype == "bf16" else "float32",
                                     **spec.get("model", {}))
    policy = ditjax.make_policy(cfg)
    params = jax.jit(policy.init)(jax.random.PRNGKey(0))
    if spec.get("precast"):  # bf16 copies made once, as a deployed policy (and ditjax.rollout) would hold them
        params = jax.jit(lambda p: ditjax.policy.inference_params(cfg, p))(params)
    if spec.get("fused") or spec.get("check_attention"):  # open adaLN-Zero's zero gates, so the checks below
        params = jax.jit(_perturbed)(params)                # compare blocks that do something
    a = cfg.action_dim
    stats = NormStats(mean=jnp.zeros(a), std=jnp.ones(a), min=-2 * jnp.ones(a), max=2 * jnp.ones(a))
    rng = np.random.default_rng(0)
    obs = jax.device_put({"images": {c: rng.integers(0, 255, (batch, size, size, 3), dtype=np.uint8)
                                     for c in cfg.cameras},
                          "proprio": rng.normal(size=(batch, cfg.proprio_dim)).astype(np.float32)})
    kw = {k: spec[k] for k in ("plan", "unroll", "vmap_cameras", "fused") if k in spec}
    key = jax.random.PRNGKey(1)

    def sample(p, o, k, **extra):
        return unnormalize(stats, policy.sample(p, o, k, **{**kw, **extra}))
    # counted on the XLA decoder: the same model, and the count does not look inside Pallas kernels
    flops = model_flops(lambda: lambda p, o, k: sample(p, o, k, fused=False), params, obs, key)
    fn = jax.jit(sample).lower(params, obs, key).compile()
    _dump_hlo(spec, fn)
    reference = None  # the same call through XLA's path, for an agreement check on this card
    if spec.get("fused") and batch <= 64:  # the Pallas kernels against the XLA decoder, same inputs
        # (not at rollout batches: a second program of that size would double the case's compile time)
        reference = jax.jit(lambda p, o, k: sample(p, o, k, fused=False))
    if spec.get("check_attention"):  # this program's attention against XLA's, same inputs and noise
        # a fresh function, so it is traced anew (with the switch at XLA's), not served from the trace above
        reference = _with_xla_attention(jax.jit(lambda p, o, k: sample(p, o, k)))
    check = {}
    if reference is not None:
        ours, xla = np.asarray(fn(params, obs, key), np.float32), np.asarray(reference(params, obs, key), np.float32)
        check = {"max_abs_diff_vs_xla": float(np.abs(ours - xla).max()), "max_abs_xla": float(np.abs(xla).max()),
                 "mean_abs_diff_vs_xla": float(np.abs(ours - xla).mean())}  # the max may sit at a clipped action

    def timed():
        t = time_calls(lambda: fn(params, obs, key), spec.get("iters", 100), warmup=5, sync=_ready)
        return _maybe_profile(spec, lambda: fn(params, obs, key), {
            "impl": "ditjax", "variant": spec.get("variant", "default"), "batch": batch, "dtype": dtype,
            "p50_ms": float(np.median(t)) * 1e3, "p99_ms": float(np.percentile(t, 99)) * 1e3, "gflop": flops / 1e9,
            **check})
    return timed


def setup_latency_ref(spec):
    import torch
    from common import build_reference_agent
    agent = build_reference_agent(spec["reference"]).cuda().eval()
    inputs = {}
    for b in spec["batches"]:
        inputs[b] = ({f"cam{i}": torch.randn(b, 1, 3, 224, 224, device="cuda") for i in range(3)},
                     torch.randn(b, 14, device="cuda"))

    @torch.no_grad()
    def one(b, mode):
        imgs, obs = inputs[b]
        if mode == "bf16":
            with torch.autocast("cuda", dtype=torch.bfloat16):
                return agent.get_actions(imgs, obs, n_steps=10)
        return agent.get_actions(imgs, obs, n_steps=10)

    for b in spec["batches"]:
        for mode in spec["modes"]:
            one(b, mode)
    torch.cuda.synchronize()

    def timed():
        rows = []
        for b in spec["batches"]:
            for mode in spec["modes"]:
                t = time_calls(lambda: one(b, mode), spec.get("iters", 30), warmup=3,
                               sync=lambda o: torch.cuda.synchronize())
                rows.append({"impl": "reference", "variant": "get_actions", "batch": b,
                             "dtype": "bf16 autocast" if mode == "bf16" else "f32",
                             "p50_ms": float(np.median(t)) * 1e3, "p99_ms": float(np.percentile(t, 99)) * 1e3})
        return {"rows": rows}
    return timed


_EXPERT_STARTS = {}  # (task, start, steps, worlds) -> (the expert's states at `start`, its next actions)


def _rollout_program(spec):
    """(compiled fn, args, worlds, steps) for one rollout mode."""
    import jax
    import envs
    task, n, steps, size, mode = spec["task"], spec["worlds"], spec["steps"], spec.get("image", 224), spec["mode"]
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    if mode == "physics":
        env = envs.make(task, cameras=())

        def run(keys):
            s = jax.vmap(env.reset)(keys)
            a = s.obs["proprio"]  # hold the initial pose
            s, _ = jax.lax.scan(lambda s, _: (jax.vmap(env.step)(s, a), None), s, None, length=steps)
            return s.success
        return jax.jit(run).lower(keys).compile(), (keys,)
    if mode == "physics_expert":
        # The "physics" mode holds the reset pose, where the solver converges in few iterations. Here the
        # scripted expert's recorded actions are replayed from its state at step `start` (grasps and contacts
        # in the middle of an episode; the vmapped solver loop runs until its slowest world converges).
        import jax.numpy as jnp
        from envs import experts
        env = envs.make(task, cameras=())
        start = spec.get("start", 200)
        if start + steps > env.horizon:
            raise ValueError(f"physics_expert: start {start} + steps {steps} exceeds {task}'s {env.horizon} steps")

        def play(s, a_TBA):
            return jax.lax.scan(lambda s, a: (jax.vmap(lambda st, x: env.step(st, x, render=False))(s, a), None),
                                s, a_TBA)[0]
        # The expert's episodes and the states at `start` once, for `expert_worlds` distinct episodes (64 by
        # default); world i of any count replays episode i mod that. A world's physics costs the same whether
        # or not another world holds the same state, and the expert at 4,096 worlds did not finish its setup in
        # 240-280 s (thirtieth and thirty-first sessions). The solver loop runs until its slowest world
        # converges, so the distinct episodes set that slowest world.
        distinct = spec.get("expert_worlds", 64)
        memo = (task, start, steps, distinct)
        if memo not in _EXPERT_STARTS:
            ep_keys = jax.random.split(jax.random.PRNGKey(0), distinct)
            traj, _ = experts.run_episodes(env, ep_keys)
            acts = jnp.asarray(traj["actions"]).transpose(1, 0, 2)  # [T, B, A]
            k_reset = jax.vmap(lambda k: jax.random.split(k)[0])(ep_keys)  # the expert's resets (_rollout_fn)
            s_ep = jax.jit(lambda k, a: play(jax.vmap(env.reset)(k), a))(k_reset, acts[:start])
            _EXPERT_STARTS[memo] = (s_ep, acts[start:start + steps])
        s_ep, window_ep = _EXPERT_STARTS[memo]
        idx = np.arange(n) % distinct
        s_start = jax.tree_util.tree_map(lambda x: x[idx], s_ep)
        window = window_ep[:, idx]
        return jax.jit(lambda s, a: play(s, a).success).lower(s_start, window).compile(), (s_start, window)
    env = envs.make(task, cameras=ROLLOUT_CAMS, image_size=(size, size))
    if mode == "render":
        def run(keys):
            s = jax.vmap(env.reset)(keys)
            a = s.obs["proprio"]

            def body(s, _):
                s = jax.vmap(env.step)(s, a)  # renders every step
                return s, s.obs["images"][ROLLOUT_CAMS[0]][:, 0, 0, 0].astype(jax.numpy.float32).sum()
            return jax.lax.scan(body, s, None, length=steps)[1]
        return jax.jit(run).lower(keys).compile(), (keys,)
    import ditjax
    from ditjax.rollout import gemm_options, rollout
    cfg = ditjax.PolicyConfig.preset(spec.get("preset", "dit_release"), cameras=ROLLOUT_CAMS, image_size=(size, size),
                                     proprio_dim=env.proprio_dim, action_dim=env.action_dim, chunk=100,
                                     compute_dtype="bfloat16", **spec.get("model", {}))
    policy = ditjax.make_policy(cfg)
    params = jax.jit(policy.init)(jax.random.PRNGKey(0))
    opts = {"fused": spec["fused"]} if spec.get("fused") else None
    # the GEMM choice evaluate.py makes (--cublas-gemms auto: no Triton GEMM fusions from 64 worlds on a GPU)
    fn = jax.jit(lambda p, k: rollout(policy, p, env, k, steps=steps, query_every=spec["q"],
                                      sample_options=opts)["success"],
                 compiler_options=gemm_options(spec.get("gemms", "auto"), n))
    return fn.lower(params, keys).compile(), (params, keys)


def _policy_query_flops(size, preset, model=None):
    import jax
    import ditjax
    cfg = ditjax.PolicyConfig.preset(preset, cameras=ROLLOUT_CAMS, image_size=(size, size), proprio_dim=14,
                                     action_dim=14, chunk=100, compute_dtype="bfloat16", **(model or {}))
    policy = ditjax.make_policy(cfg)
    params = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    obs = {"images": {c: jax.ShapeDtypeStruct((1, size, size, 3), np.uint8) for c in ROLLOUT_CAMS},
           "proprio": jax.ShapeDtypeStruct((1, 14), np.float32)}
    return model_flops(lambda: policy.sample, params, obs, jax.random.PRNGKey(0))


def setup_rollout(spec):
    """One or more rollout modes compiled in setup, timed one after another (a full call each, after one warm
    call), so small cases can share a worker."""
    _apply_variant(spec)  # e.g. attention="cudnn" for the whole program
    progs = [(s, *_rollout_program(s)) for s in spec["modes"]]
    first = spec["modes"][0]
    flops = (_policy_query_flops(first.get("image", 224), first.get("preset", "dit_release"), first.get("model", {}))
             if any("q" in s for s in spec["modes"]) else None)

    from ditjax.evaluation import compiled_bytes

    def timed():
        rows = []
        for s, fn, args in progs:
            _ready(fn(*args))
            t0 = time.perf_counter()
            _ready(fn(*args))
            dt = time.perf_counter() - t0
            sps = s["worlds"] * s["steps"] / dt
            row = {"mode": s["label"], "worlds": s["worlds"], "steps_s": sps, "ms_per_step": dt / s["steps"] * 1e3,
                   # XLA's memory analysis (what evaluate.py's memory check reads) beside the allocator's peak
                   # (the worker's whole run so far: exact for the first mode, an upper bound after it)
                   "compiled_gib": (compiled_bytes(fn) or float("nan")) / 2 ** 30, "peak_gib": _peak_gib()}
            if "q" in s:
                row["q"] = s["q"]
                if flops:
                    row["policy_tflops"] = sps / s["q"] * flops / 1e12
            rows.append(row)
        out = {"rows": rows, "query_gflop": flops / 1e9 if flops else None}
        if spec.get("profile"):  # the first mode's program, profiled whole (physics, renderer, policy)
            s, fn, args = progs[0]
            out.update(variant=s["label"], batch=s["worlds"], dtype="bf16")
            return _maybe_profile(spec, lambda: fn(*args), out)
        return out
    return timed


def setup_sequential(spec):
    import types
    import jax
    import jax.numpy as jnp
    import mujoco
    from mujoco import mjx
    import envs
    import ditjax
    from envs.aloha import qpos_to_proprio
    from envs.render import make_renderer
    task, steps, size = spec["task"], spec["steps"], spec.get("image", 224)
    env = envs.make(task, cameras=())
    cfg = ditjax.PolicyConfig.preset(spec.get("preset", "dit_release"), cameras=ROLLOUT_CAMS,
                                     image_size=(size, size), proprio_dim=env.proprio_dim, action_dim=env.action_dim,
                                     chunk=100, compute_dtype="bfloat16")
    policy = ditjax.make_policy(cfg)
    params = jax.jit(policy.init)(jax.random.PRNGKey(0))
    renderer = make_renderer(env.mj_model, ROLLOUT_CAMS, size, size)
    fields = ("cam_xpos", "cam_xmat", "geom_xpos", "geom_xmat", "xmat", "xpos", "light_xpos", "light_xdir")
    render = jax.jit(lambda arrays: renderer(types.SimpleNamespace(**arrays)).rgb)
    sample = jax.jit(policy.sample)
    ctrl = jax.jit(env._ctrl)
    proprio = jax.jit(qpos_to_proprio)  # the ALOHA envs' proprio is a function of qpos alone
    m = env.mj_model
    d = mujoco.MjData(m)
    mjx.get_data_into(d, m, jax.jit(env.reset)(jax.random.PRNGKey(0)).data)

    q = spec.get("q", 1)
    held = {}

    def one_step(t):
        if t % q == 0:  # render and query only when the policy looks; chunked execution in between
            rgb = render({f: getattr(d, f) for f in fields})  # the C data's poses, rendered on the device
            obs = {"images": {c: rgb[i][None] for i, c in enumerate(ROLLOUT_CAMS)},
                   "proprio": proprio(jnp.asarray(d.qpos))[None]}
            held["chunk"] = np.asarray(sample(params, obs, jax.random.PRNGKey(t)))
        d.ctrl[:] = np.asarray(ctrl(jnp.asarray(held["chunk"][0, t % q])))
        for _ in range(env.n_substeps):
            mujoco.mj_step(m, d)

    for t in range(3):
        one_step(t)

    def timed():
        t0 = time.perf_counter()
        for t in range(steps):
            one_step(t)
        dt = time.perf_counter() - t0
        return {"rows": [{"mode": f"sequential C loop + policy q={q}", "q": q, "worlds": 1, "steps_s": steps / dt,
                          "ms_per_step": dt / steps * 1e3}]}
    return timed


SETUPS = {"peak": setup_peak, "train_ours": setup_train_ours, "train_part": setup_train_part,
          "train_loop": setup_train_loop,
          "train_ref": setup_train_ref,
          "latency_ours": setup_latency_ours, "latency_ref": setup_latency_ref, "rollout": setup_rollout,
          "sequential": setup_sequential}


# ----------------------------------------------------------------------------------------------- the case list

FULL = dict(preset="dit_release", image=224, batch=150, small_batch=128, small_image=128, lat_batch=64,
            stem_batch=256, worlds=(1, 64, 1024), physics_worlds=(1, 64, 1024, 4096), paper="dit_paper", peak_n=8192,
            model={})
# --smoke: the same cases at toy sizes, for CPU checks; two heads of 16 so the fused decoder's cases run too
SMOKE = dict(preset="tiny", image=32, batch=2, small_batch=2, small_image=32, lat_batch=2,
             stem_batch=4, worlds=(1, 2), physics_worlds=(1, 2), paper="tiny", peak_n=256, model={"heads": 2})


TRITON_ANY = {"XLA_FLAGS": "--xla_gpu_triton_gemm_any=true"}
CUBLASLT = {"XLA_FLAGS": "--xla_gpu_enable_cublaslt=true"}
# no Triton GEMM fusions: XLA's cuBLAS GEMM rewriter then sees the plain dots and can fold the MLP's GELU into a
# BIAS_GELU epilogue (mlp_epilogue.py: the Triton rewriter, which runs first, wraps every dot in a fusion)
NO_TRITON_GEMM = {"XLA_FLAGS": "--xla_gpu_enable_triton_gemm=false"}


def cases(groups, ref, task, roll_steps, sc=FULL):
    """Ordered so the greedy wave packing gives: training; latency + rollout; the optional extras last."""
    me = str(Path(__file__).resolve())
    pre, img = sc["preset"], sc["image"]
    C = harness.Case
    first, second, extras = [C("peak", me, {"kind": "peak", "n": sc["peak_n"]}, mem=0.04)], [], []

    def train_bf16(name, label="", env=None, **kw):  # dit_release, bf16, the full batch: the main row, A/B variants
        # (0.25 of an H100 is 19.9 GiB: a 0.18 cap, 14.3 GiB, ran out of memory there; the step's peak is 12.6 GiB)
        return C(name, me, dict(kind="train_ours", preset=pre, dtype="bf16", batch=sc["batch"], image=img,
                                **({"label": label} if label else {}), **kw), mem=0.25, env=env or {})

    def lat(name, batch, dtype, variant, env=None, mem=None, **kw):
        return C(name, me, dict(kind="latency_ours", preset=pre, image=img, batch=batch, dtype=dtype,
                                variant=variant, model=sc["model"], **kw), mem=mem or (0.03 if batch == 1 else 0.06), env=env or {})
    # Cases that both the train/latency groups and the profile group run, defined once.
    train_main = train_bf16("train_ours_bf16", profile=5, profile_top=40)
    train_no_triton = train_bf16("train_ours_bf16_no_triton_gemm", label=" (no Triton GEMMs)", env=NO_TRITON_GEMM,
                                 profile=5)
    lat_b1 = {c.name: c for c in [lat("lat_b1_plain", 1, "bf16", "plain loop", plan=False),
                                  lat("lat_b1_default", 1, "bf16", "plan (default)", profile=20),
                                  lat("lat_b1_unroll", 1, "bf16", "plan + unroll", unroll=True),
                                  lat("lat_b1_vmapcams", 1, "bf16", "plan + vmapped cameras", vmap_cameras=True),
                                  lat("lat_b1_precast", 1, "bf16", "plan, params cast to bf16 once (inference_params)",
                                      precast=True, profile=20),
                                  lat("lat_b1_precast_stem_2x2", 1, "bf16", "plan, params cast once, the 2x2 "
                                      "space-to-depth stem (no phase stem)", precast=True, stem="s2d_2x2_inference",
                                      profile=20),
                                  lat("lat_b1_precast_no_triton_gemm", 1, "bf16", "plan, params cast once, no "
                                      "Triton GEMMs (cuBLAS epilogues)", precast=True, env=NO_TRITON_GEMM,
                                      profile=20),
                                  # each decoder block as four Pallas kernels (ditjax/fused_decoder.py)
                                  lat("lat_b1_precast_fused_blocks", 1, "bf16", "plan + params cast once + fused "
                                      "Pallas decoder blocks", precast=True, fused="blocks", profile=20),
                                  lat("lat_b1_precast_fused", 1, "bf16", "plan + params cast once + fused Pallas "
                                      "decoder blocks and DDIM step", precast=True, fused=True, profile=20),
                                  lat("lat_b1_precast_fused_split", 1, "bf16", "plan + params cast once + fused "
                                      "Pallas decoder (q/k/v its own kernel) and DDIM step", precast=True, fused=True,
                                      fused_layout={"SPLIT_QKV": True}, profile=20),
                                  lat("lat_b1_precast_fused_split_rows64", 1, "bf16", "plan + params cast once + "
                                      "fused Pallas decoder (q/k/v its own kernel, row tiles of 64) and DDIM step",
                                      precast=True, fused=True, fused_layout={"SPLIT_QKV": True, "ROW_TILE": 64},
                                      profile=20),
                                  lat("lat_b1_precast_fused_vmapcams", 1, "bf16", "plan + params cast once + fused "
                                      "Pallas decoder and DDIM step + vmapped cameras", precast=True, fused=True,
                                      vmap_cameras=True, profile=20)]}
    if "train" in groups:
        first += [train_main, train_no_triton]
        if ref:
            first += [C("train_ref_bf16_compile", me, dict(kind="train_ref", mode="bf16_compile", batch=sc["batch"],
                                                           reference=ref), mem=0.16),
                      C("train_ref_bf16", me, dict(kind="train_ref", mode="bf16", batch=sc["batch"], reference=ref),
                        mem=0.23),
                      C("train_ref_f32", me, dict(kind="train_ref", mode="f32", batch=sc["batch"], reference=ref),
                        mem=0.26),
                      C("train_ref_tf32", me, dict(kind="train_ref", mode="tf32", batch=sc["batch"], reference=ref),
                        mem=0.26)]  # torch is not capped: these shares book its peaks (H100: 11.6, 17.7, 19.5 GiB)
        small = dict(preset=pre, batch=sc["small_batch"], image=sc["small_image"])
        first += [C("train_ours_small", me, dict(kind="train_ours", dtype="bf16", augment=True, profile=5,
                                                 label=" (step alone, augmented)", **small), mem=0.14),
                  # the same shape through train.py's loop, with the copy in the data thread (default) and not
                  C("train_loop_small", me, dict(kind="train_loop", label=" (train.py loop)", **small), mem=0.14),
                  C("train_loop_small_main_put", me, dict(kind="train_loop", put_in_thread=False,
                                                          label=" (train.py loop, copy in the loop's thread)",
                                                          **small), mem=0.14),
                  # flat AdamW moments (TrainConfig.flat_optimizer, the default since the tenth session): the
                  # step with EMA as the loop runs it, flat and per-leaf; the loop with per-leaf moments
                  C("train_ours_small_ema", me, dict(kind="train_ours", dtype="bf16", augment=True, ema=0.999,
                                                     flat_opt=False,
                                                     label=" (step alone, augmented, EMA, per-leaf AdamW)",
                                                     **small), mem=0.14),
                  C("train_ours_small_flat", me, dict(kind="train_ours", dtype="bf16", augment=True, ema=0.999,
                                                      profile=5,
                                                      label=" (step alone, augmented, EMA, flat AdamW)", **small),
                    mem=0.14),
                  C("train_loop_small_per_leaf", me, dict(kind="train_loop", flat_opt=False,
                                                          label=" (train.py loop, per-leaf AdamW)", **small),
                    mem=0.14),
                  # the dataset in device memory, batches gathered in the step (TrainConfig.device_data)
                  C("train_loop_small_device", me, dict(kind="train_loop", device_data=True,
                                                        label=" (train.py loop, data on device)", **small),
                    mem=0.14),
                  C("train_ours_paper_bf16", me, dict(kind="train_ours", preset=sc["paper"], dtype="bf16",
                                                      batch=sc["batch"], image=img), mem=0.2)]
        extras += [C("train_ours_f32", me, dict(kind="train_ours", preset=pre, dtype="f32", batch=sc["batch"],
                                                image=img), mem=0.35)]
        extras += [C(f"train_part_{part}", me, dict(kind="train_part", part=part, preset=pre, batch=sc["batch"],
                                                    image=img, profile=5, profile_top=40), mem=0.15)
                   for part in ("tokenizers", "noise_net")]
    if "latency" in groups:
        second += list(lat_b1.values())
        second += [lat("lat_b1_cudnn", 1, "bf16", "plan + cuDNN attention", attention="cudnn"),
                   lat("lat_b1_vmapcams_cudnn", 1, "bf16", "plan + vmapped cameras + cuDNN attention",
                       vmap_cameras=True, attention="cudnn"),
                   lat("lat_bN_bf16", sc["lat_batch"], "bf16", "plan (default)"),
                   lat("lat_bN_bf16_precast", sc["lat_batch"], "bf16", "plan + params cast once", precast=True),
                   lat("lat_bN_bf16_precast_no_triton_gemm", sc["lat_batch"], "bf16", "plan + params cast once, no "
                       "Triton GEMMs (cuBLAS epilogues)", precast=True, env=NO_TRITON_GEMM),
                   lat("lat_bN_bf16_precast_stem_2x2", sc["lat_batch"], "bf16", "plan + params cast once, the 2x2 "
                       "space-to-depth stem (no phase stem)", precast=True, stem="s2d_2x2_inference"),
                   lat("lat_bN_bf16_precast_cudnn", sc["lat_batch"], "bf16", "plan + params cast once + cuDNN "
                       "attention", precast=True, attention="cudnn"),  # where "auto"'s threshold should sit
                   lat("lat_bN_bf16_attention_check", sc["lat_batch"], "bf16", "plan + params cast once + cuDNN "
                       "attention, against XLA's (open gates)", precast=True, attention="cudnn",
                       check_attention=True, iters=20),
                   lat("lat_bN_bf16_precast_fused", sc["lat_batch"], "bf16",
                       "plan + params cast once + fused Pallas blocks and step", precast=True, fused=True)]
        if ref:
            second.append(C("lat_ref", me, dict(kind="latency_ref", reference=ref, batches=[1, sc["lat_batch"]],
                                                modes=["f32", "bf16"]), mem=0.06))
        extras += [lat("lat_b1_f32", 1, "f32", "plan (default)"),
                   lat("lat_bN_f32", sc["lat_batch"], "f32", "plan (default)")]
        # where the phase stem's batch threshold (vision.STEM_PHASES_MIN_BATCH) should sit: at it, with and without
        extras += [lat("lat_b256_bf16_precast", sc["stem_batch"], "bf16", "plan + params cast once (phase stem)",
                       precast=True, mem=0.1),
                   lat("lat_b256_bf16_precast_stem_2x2", sc["stem_batch"], "bf16", "plan + params cast once, the 2x2 "
                       "space-to-depth stem (no phase stem)", precast=True, stem="s2d_2x2_inference", mem=0.1)]
    if "profile" in groups:  # the profiles and A/B variants that explain the train and latency rows
        first += [train_main,
                  train_bf16("train_bf16_gn_two_pass", " (two-pass GroupNorm)", gn="two_pass"),
                  train_bf16("train_bf16_gn_custom_vjp", " (GroupNorm hand-written backward)", gn="custom_vjp"),
                  train_bf16("train_bf16_direct_stem", " (direct 7x7 stem conv)", stem="direct"),
                  train_bf16("train_bf16_stem_12ch", " (space-to-depth stem, 12 channels)", stem="s2d_12ch"),
                  train_bf16("train_bf16_stem_2x2", " (2x2 space-to-depth stem, no phase stem)",
                             stem="s2d_2x2_train"),
                  train_bf16("train_bf16_reduce_window_pool", " (reduce_window max pool)", pool="reduce_window"),
                  train_bf16("train_bf16_autodiff_pool", " (nine-slice max pool, autodiff backward)",
                             pool="nine_slice_autodiff"),
                  train_bf16("train_bf16_interior_pad_pool", " (max pool backward as interior-padded copies)",
                             pool="interior_pad_backward"),
                  train_bf16("train_bf16_per_leaf_opt", " (per-leaf AdamW moments)", flat_opt=False),
                  train_bf16("train_bf16_dropout_threefry", " (dropout masks from Threefry)", dropout_bits="threefry"),
                  train_bf16("train_bf16_dropout_hash", " (dropout masks from nn.hash_bits)", dropout_bits="hash"),
                  train_bf16("train_bf16_pallas_attention", " (attention with dropout as Pallas kernels)",
                             train_attention="pallas"),
                  train_bf16("train_bf16_pallas_attention_padded", " (attention with dropout as Pallas kernels, "
                             "tokens padded by XLA)", train_attention="pallas", flash_pad=True),
                  train_bf16("train_bf16_pallas_attention_blocks", " (attention with dropout as Pallas kernels, "
                             "tokens in blocks of 64)", train_attention="pallas", flash_tiles="blocks"),
                  train_bf16("train_bf16_pallas_attention_sliced_qkv", " (attention with dropout as Pallas "
                             "kernels, q/k/v sliced out of the fused projection)", train_attention="pallas",
                             flash_qkv="sliced"),
                  train_bf16("train_bf16_pallas_attention_separate_qkv", " (attention with dropout as Pallas "
                             "kernels, three q/k/v projections)", train_attention="pallas", flash_qkv="separate"),
                  # what all dropout costs: none at all (the attention then takes the fused, dropout-free path)
                  train_bf16("train_bf16_no_dropout", " (no dropout: a bound, not the model)",
                             cfg=dict(dropout=0.0, token_dropout=0.0, proprio_dropout=0.0)),
                  # the same bound with XLA's attention: splits it between the masks and cuDNN's fused kernel
                  train_bf16("train_bf16_no_dropout_xla_attention", " (no dropout, XLA's attention: a bound)",
                             cfg=dict(dropout=0.0, token_dropout=0.0, proprio_dropout=0.0), attention="xla")]
        graphs = {"XLA_FLAGS": "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUDNN,CUSTOM_CALL,"
                               "CONDITIONAL,WHILE --xla_gpu_graph_min_graph_size=1"}
        first += [lat_b1["lat_b1_default"], lat_b1["lat_b1_plain"], lat_b1["lat_b1_unroll"], lat_b1["lat_b1_vmapcams"],
                  lat_b1["lat_b1_precast"], lat_b1["lat_b1_precast_fused"],
                  lat("lat_b1_precast_fused_unroll_graphs", 1, "bf16",
                      "plan + params cast once + fused blocks and step + unroll, command buffers incl. WHILE",
                      env=graphs, unroll=True, precast=True, fused=True, profile=20),
                  lat("lat_b1_graphs", 1, "bf16", "plan, command buffers incl. WHILE", env=graphs),
                  lat("lat_b1_unroll_vmap_graphs", 1, "bf16",
                      "plan + unroll + vmapped cameras, command buffers incl. WHILE",
                      env=graphs, unroll=True, vmap_cameras=True),
                  lat("lat_b1_precast_unroll_graphs", 1, "bf16",
                      "plan + params cast once + unroll, command buffers incl. WHILE",
                      env=graphs, unroll=True, precast=True, profile=20),
                  # every GEMM through XLA's Triton emitter, which fuses the GEMM's elementwise producers and
                  # consumers (the modulation's scale and shift before, bias + GELU / gate + residual after) into it
                  lat("lat_b1_precast_triton", 1, "bf16", "plan + params cast once, Triton GEMMs with fusions",
                      env=TRITON_ANY, precast=True, profile=20),
                  lat("lat_b1_precast_unroll_graphs_triton", 1, "bf16",
                      "plan + params cast once + unroll, command buffers incl. WHILE, Triton GEMMs with fusions",
                      env={"XLA_FLAGS": graphs["XLA_FLAGS"] + " " + TRITON_ANY["XLA_FLAGS"]}, unroll=True,
                      precast=True, profile=20),
                  train_bf16("train_bf16_triton", " (Triton GEMMs with fusions)", env=TRITON_ANY)]
    if "rollout" in groups:
        def mode(label, worlds, **kw):
            return dict(label=label, task=task, worlds=worlds, steps=roll_steps, image=img, preset=pre,
                        model=sc["model"], **kw)
        # two workers, so the seven small programs compile in two processes rather than one after another
        second.append(C("roll_physics", me, dict(kind="rollout", modes=[
            mode("physics", n, mode="physics") for n in sc["physics_worlds"]]), mem=0.05))
        # physics under the expert's actions in mid-episode (grasps, contacts), beside the held pose's rows
        extras.append(C("roll_physics_expert", me, dict(kind="rollout", modes=[
            mode("physics, expert actions from step 200", n, mode="physics_expert", start=200,
                 expert_worlds=min(64, max(sc["physics_worlds"]))) for n in sc["physics_worlds"]]), mem=0.05))
        second.append(C("roll_physics_render", me, dict(kind="rollout", modes=[
            mode("physics+render (3 cams)", n, mode="render") for n in sc["worlds"]]), mem=0.1))
        big = max(sc["physics_worlds"])  # beyond the policy's world counts: 4096 worlds
        if big not in sc["worlds"]:  # its own worker: the frames of 4096 worlds x 3 cameras need 18.4 GiB
            second.append(C(f"roll_render_{big}", me, dict(kind="rollout", modes=[
                mode("physics+render (3 cams)", big, mode="render")]), mem=0.35))
        for n in sc["worlds"]:  # one program per worker: each compiles the whole policy + physics + renderer
            for q in (1, 10):
                second.append(C(f"roll_policy_{n}_q{q}", me, dict(kind="rollout", modes=[
                    mode(f"physics+render+policy q={q}", n, mode="policy", q=q)]), mem=0.3 if n >= 1024 else 0.05))
        n_most = max(sc["worlds"])
        for q in (1, 10):  # the same at the most worlds with the fused Pallas decoder (ditjax/fused_decoder.py)
            second.append(C(f"roll_policy_{n_most}_q{q}_fused", me, dict(kind="rollout", modes=[
                mode(f"physics+render+policy q={q}, fused decoder", n_most, mode="policy", q=q, fused=True)]),
                mem=0.3))
        # the q = 10 row profiled whole: its parts timed alone (physics, rendering, one query) add up to about
        # 23 ms a step at 1,024 worlds against 27.3 measured (H100, 2026-12-25)
        extras.append(C(f"roll_policy_{n_most}_q10_profile", me, dict(kind="rollout", profile=1, modes=[
            mode("physics+render+policy q=10", n_most, mode="policy", q=10)]), mem=0.3))
        # 4096 worlds with the policy, alone on the card: a query's ResNet activations are tens of GB
        if big not in sc["worlds"]:
            second.append(C(f"roll_policy_{big}_q10", me, dict(kind="rollout", modes=[
                mode("physics+render+policy q=10", big, mode="policy", q=10)]), mem=0.9))
        # the policy query alone at the rollout's batch, with a kernel profile: what the q = 1 rows spend on it
        n_query = max(sc["worlds"])
        second.append(lat(f"roll_query_{n_query}", n_query, "bf16",
                          f"plan (default), one rollout query of {n_query} worlds", mem=0.3, iters=10, profile=3,
                          dump_hlo=f"roll_query_{n_query}"))
        second.append(lat(f"roll_query_{n_query}_triton", n_query, "bf16",
                          f"plan + Triton GEMMs with fusions, one rollout query of {n_query} worlds", mem=0.3,
                          iters=10, env=TRITON_ANY, profile=3))
        second.append(lat(f"roll_query_{n_query}_fused", n_query, "bf16",
                          f"plan + fused Pallas blocks and step, one rollout query of {n_query} worlds", mem=0.3,
                          iters=10, fused=True, profile=3))
        # A/B of the per-layer elementwise kernels (attention "auto" takes cuDNN at this size, with separate
        # q/k/v projections): XLA's attention (head transposes of q/k/v, an f32 score tensor); cuDNN on q/k/v sliced
        # from one fused projection; cuBLASLt's flag, which XLA already sets
        second.append(lat(f"roll_query_{n_query}_xla", n_query, "bf16",
                          f"plan + XLA attention, one rollout query of {n_query} worlds", mem=0.3, iters=10,
                          attention="xla", profile=3))
        second.append(lat(f"roll_query_{n_query}_cudnn_fused_qkv", n_query, "bf16",
                          f"plan + cuDNN attention on a fused q/k/v projection, one rollout query of {n_query} "
                          "worlds", mem=0.3, iters=10, attention="cudnn", cudnn_fused_qkv=True, profile=3))
        second.append(lat(f"roll_query_{n_query}_attention_check", n_query, "bf16",
                          f"plan (default), open gates, actions against XLA's attention, {n_query} worlds", mem=0.3,
                          iters=5, check_attention=True))
        second.append(lat(f"roll_query_{n_query}_gelu_sigmoid", n_query, "bf16",
                          f"plan + GELU as x sigmoid(2u), one rollout query of {n_query} worlds", mem=0.3, iters=10,
                          gelu="sigmoid", profile=3))
        second.append(lat(f"roll_query_{n_query}_pallas_fc1", n_query, "bf16",
                          f"plan + fc1 and GELU in one Pallas kernel, one rollout query of {n_query} worlds",
                          mem=0.3, iters=10, ffn="pallas_fc1", profile=3))
        second.append(lat(f"roll_query_{n_query}_pallas_fc2", n_query, "bf16",
                          f"plan + GELU inside fc2's Pallas kernel, one rollout query of {n_query} worlds",
                          mem=0.3, iters=10, ffn="pallas_fc2", profile=3))
        second.append(lat(f"roll_query_{n_query}_no_triton_gemm", n_query, "bf16",
                          f"plan + no Triton GEMMs (cuBLAS's GELU epilogue), one rollout query of {n_query} worlds",
                          mem=0.3, iters=10, env=NO_TRITON_GEMM, profile=3))
        second.append(lat(f"roll_query_{n_query}_stem_2x2", n_query, "bf16",
                          f"plan + the 2x2 space-to-depth stem (no phase stem), one rollout query of {n_query} "
                          "worlds", mem=0.3, iters=10, stem="s2d_2x2_inference", profile=3))
        second.append(lat(f"roll_query_{n_query}_cublaslt", n_query, "bf16",
                          f"plan + cuBLASLt epilogues, one rollout query of {n_query} worlds", mem=0.3, iters=10,
                          env=CUBLASLT, profile=3))
        for q in (1, 10):  # the whole loop with XLA's Triton GEMM fusions (`evaluate.py --cublas-gemms off`, the
            # default before 2026-12-25), beside roll_policy_{n}_q{q} (auto: cuBLAS GEMMs from 64 worlds)
            second.append(C(f"roll_policy_{n_query}_q{q}_triton_gemm", me, dict(kind="rollout", modes=[
                mode(f"physics+render+policy q={q}, Triton GEMMs", n_query, mode="policy", q=q, gemms="off")]),
                mem=0.3))
        second.append(C(f"roll_policy_{n_query}_q1_stem_2x2", me, dict(kind="rollout", stem="s2d_2x2_inference",
                        modes=[mode("physics+render+policy q=1, 2x2 stem", n_query, mode="policy", q=1)]), mem=0.3))
        second.append(C("roll_physics_no_triton_gemm", me, dict(kind="rollout", modes=[
            mode("physics, no Triton GEMMs", n, mode="physics") for n in sc["physics_worlds"]]), mem=0.05,
            env=NO_TRITON_GEMM))
        for q in (1, 10):  # the whole loop with XLA's attention, beside roll_policy_{n}_q{q} (auto: cuDNN)
            second.append(C(f"roll_policy_{n_query}_q{q}_xla", me, dict(kind="rollout", attention="xla", modes=[
                mode(f"physics+render+policy q={q}, XLA attention", n_query, mode="policy", q=q)]), mem=0.3))
        for q in (1, 10):  # the same query rates as the batched rows, so each has a same-rate baseline
            second.append(C("roll_sequential" + ("" if q == 1 else f"_q{q}"), me, dict(
                kind="sequential", task=task, steps=max(roll_steps, 2 * q), image=img, preset=pre, q=q), mem=0.04))
    # The train/latency groups and the profile group share cases (train_main, lat_b1): keep each once.
    unique = {}
    for c in first + second + extras:
        unique.setdefault(c.name, c)
    return list(unique.values())


# ----------------------------------------------------------------------------------------------- tables

def write_tables(results, out: Path):
    peak = next((r["bf16_tflops"] for r in results if "bf16_tflops" in r), float("nan"))
    header = f"bf16 matmul peak measured in this call: {peak:.0f} TFLOP/s (8192^3, jax)\n\n"
    train = [r for r in results if r.get("impl") and "ms" in r]
    refs = [r["ms"] for r in train if r["impl"] == "reference"]
    refs_b2b = [r["ms_b2b"] for r in train if r["impl"] == "reference" and "ms_b2b" in r]
    for r in train:
        if r.get("gflop") == r.get("gflop") and r.get("gflop"):
            r["mfu"] = r["gflop"] * 1e9 / (r["ms"] / 1e3) / (peak * 1e12)
        if refs:
            r["x_ref_best"] = min(refs) / r["ms"]
        if refs_b2b and "ms_b2b" in r:
            r["x_ref_best_b2b"] = min(refs_b2b) / r["ms_b2b"]
    (out / "train_step.md").write_text(header + markdown_table(train, [
        ("impl", "impl"), ("preset", "preset"), ("dtype", "precision"), ("image", "image"), ("batch", "batch"),
        ("ms", "ms/step"), ("samples_s", "samples/s"), ("gflop", "GFLOP/step"), ("mfu", "MFU"),
        ("peak_gib", "peak GiB"), ("x_ref_best", "x ref best"), ("ms_b2b", "ms/step back to back"),
        ("x_ref_best_b2b", "x ref best, back to back"), ("compile_s", "setup s")]) + "\n")
    lat = [r for r in results if "p50_ms" in r]
    lat += [dict(x) for r in results for x in r.get("rows", []) if "p50_ms" in x]
    for r in lat:
        ref = [x["p50_ms"] for x in lat if x["impl"] == "reference" and x["batch"] == r["batch"]]
        if ref and r["impl"] == "ditjax":
            r["x_ref_best"] = min(ref) / r["p50_ms"]
    (out / "latency.md").write_text(markdown_table(lat, [
        ("impl", "impl"), ("variant", "variant"), ("batch", "batch"), ("dtype", "precision"), ("p50_ms", "p50 ms"),
        ("p99_ms", "p99 ms"), ("gflop", "GFLOP/call"), ("x_ref_best", "x ref best"),
        ("max_abs_diff_vs_xla", "max abs diff vs the XLA decoder (fused) or attention (check)"),
        ("mean_abs_diff_vs_xla", "mean abs diff"), ("max_abs_xla", "max abs action")]) + "\n")
    roll = [dict(x) for r in results for x in r.get("rows", []) if "steps_s" in x]
    qflop = next((r["query_gflop"] for r in results if r.get("query_gflop")), None)
    # each policy row against the sequential loop at its own query rate; physics rows against q = 1
    seq = {x.get("q", 1): x["steps_s"] for x in roll if x["mode"].startswith("sequential")}
    for x in roll:
        if "policy_tflops" in x:
            x["frac_peak"] = x["policy_tflops"] / peak
        if x.get("q", 1) in seq:
            x["x_sequential"] = x["steps_s"] / seq[x.get("q", 1)]
    note = (f"policy: {qflop:.1f} GFLOP per query per world (matmul + conv FLOPs counted on the jaxpr)\n\n"
            if qflop else "")
    (out / "rollout.md").write_text(note + markdown_table(roll, [
        ("mode", "mode"), ("worlds", "worlds"), ("steps_s", "env steps/s"), ("ms_per_step", "ms per control step"),
        ("policy_tflops", "policy TFLOP/s"), ("frac_peak", "fraction of bf16 peak"),
        ("x_sequential", "x sequential"), ("compiled_gib", "XLA memory analysis GiB"),
        ("peak_gib", "allocator peak GiB")]) + "\n")
    profs = [r for r in results if "profile" in r]
    if profs:
        (out / "profile.md").write_text("\n".join(profile_markdown(
            f"{r['case']}: {r.get('preset') or r.get('variant')} batch {r['batch']} {r['dtype']}", r["profile"])
            for r in profs))
    errors = [r for r in results if "error" in r]
    (out / "errors.md").write_text("\n\n".join(f"{e['case']}: {e['error']}" for e in errors) + "\n")
    (out / "results.json").write_text(json.dumps(results, indent=1))


def select(todo, patterns):
    """The cases whose names match a glob of `patterns` (plus "peak", which every MFU needs); a pattern that
    matches nothing is an error naming the cases there are, so a typo cannot drop a measurement silently."""
    if not patterns:
        return todo
    names = [c.name for c in todo]
    unmatched = [pat for pat in patterns if not fnmatch.filter(names, pat)]
    if unmatched:
        raise SystemExit(f"--cases {' '.join(unmatched)}: no such case in these groups; there are: {' '.join(names)}")
    return [c for c in todo if c.name == "peak" or any(fnmatch.fnmatch(c.name, pat) for pat in patterns)]


DEFAULT_SETUP_TIMEOUT_S = 240.0   # a wave's compilation, when the call's end is not given


def run_suite(groups, out: Path, *, reference=None, task="aloha_transfer_cube", rollout_steps=20, scale=FULL,
              patterns=None, parallel=10, mem_budget=0.95, setup_timeout=DEFAULT_SETUP_TIMEOUT_S, budget_s=480.0,
              hold=None, end_s=None):
    """Build the cases of `groups` (filtered by glob `patterns`), run them, keep the tables in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    os.environ["SUITE_HLO_DIR"] = str(out / "hlo")  # read by the workers of cases with dump_hlo (_dump_hlo)
    todo = select(cases(groups, reference, task, rollout_steps, scale), patterns)
    results = []

    def keep(r):
        results.append(r)
        write_tables(results, out)
    t0 = time.monotonic()
    harness.run(todo, log_dir=out / "logs", max_parallel=parallel, mem_budget=mem_budget,
                setup_timeout=setup_timeout, hold=hold, deadline=t0 + budget_s, on_result=keep,
                end=None if end_s is None else t0 + end_s)
    return results


def serve_worker() -> bool:
    """In a worker process (`--worker SPEC`): serve the case and return True."""
    if "--worker" not in sys.argv:
        return False
    spec = json.loads(sys.argv[sys.argv.index("--worker") + 1])
    harness.serve(SETUPS[spec["kind"]])
    return True


def add_harness_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--budget-s", type=float, default=480, help="start no new wave after this many seconds")
    p.add_argument("--parallel", type=int, default=10, help="cases compiled at once")
    p.add_argument("--mem-budget", type=float, default=0.95, help="sum of the wave's device-memory fractions")
    p.add_argument("--setup-timeout", type=float, default=None,
                   help=f"seconds a wave's compilation may take (default: as long as --end-s allows, else "
                        f"{DEFAULT_SETUP_TIMEOUT_S:.0f})")
    p.add_argument("--end-s", type=float, default=None,
                   help="timing should be over this many seconds after the start (the device call's limit): "
                        "setup then waits as long as that allows, keeping 20 s per case for timing")
    p.add_argument("--hold-file", type=Path, default=None,
                   help="time nothing while this file exists (other GPU work of the same call is running)")


def harness_kwargs(a) -> dict:
    """run_suite's keywords from the parsed harness arguments. With --end-s and no --setup-timeout a wave's
    compilation may take whatever the call's end leaves (a fixed cap lost two rows of the twenty-sixth session
    with 130 s of the call unused)."""
    setup = a.setup_timeout
    if setup is None:
        setup = float("inf") if a.end_s is not None else DEFAULT_SETUP_TIMEOUT_S
    return dict(parallel=a.parallel, mem_budget=a.mem_budget, setup_timeout=setup, budget_s=a.budget_s,
                hold=a.hold_file, end_s=a.end_s)


def group_main(group: str, batch_key: str, batch_help: str) -> None:
    """The command line of a one-group script (train_step.py, latency.py): --out, --reference, --batch, --smoke."""
    p = argparse.ArgumentParser()
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--reference", default=None, help="dit-policy checkout to time beside ours")
    p.add_argument("--batch", type=int, default=FULL[batch_key], help=batch_help)
    p.add_argument("--smoke", action="store_true", help="toy sizes (CPU check)")
    add_harness_args(p)
    a = p.parse_args()
    scale = SMOKE if a.smoke else dict(FULL, **{batch_key: a.batch})
    run_suite([group], a.out, reference=a.reference, scale=scale, **harness_kwargs(a))


def main():
    if serve_worker():
        return
    p = argparse.ArgumentParser()
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--reference", default=None)
    p.add_argument("--only", nargs="+", default=["train", "latency", "rollout"])
    p.add_argument("--task", default="aloha_transfer_cube")
    p.add_argument("--rollout-steps", type=int, default=20)
    p.add_argument("--smoke", action="store_true", help="toy sizes (CPU check of the whole suite)")
    p.add_argument("--cases", nargs="+", default=None, help="keep only these case names (glob patterns)")
    add_harness_args(p)
    a = p.parse_args()
    run_suite(a.only, a.out, reference=a.reference, task=a.task, rollout_steps=a.rollout_steps,
              scale=SMOKE if a.smoke else FULL, patterns=a.cases, **harness_kwargs(a))


if __name__ == "__main__":
    main()
