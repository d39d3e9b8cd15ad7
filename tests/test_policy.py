"""The DiT policy end to end on a tiny config: loss, gradients, sampling, presets, sizes and input errors."""

import dataclasses
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import ditjax
from ditjax import policy as policy_lib
from tests.policycheck import adamw_step_with_action_grads

CAM = "cam_high"
B = 2
OVERFIT_STEPS = 80


def _cfg(**kw):
    return ditjax.PolicyConfig.preset("tiny", **{"cameras": (CAM,), "image_size": (32, 32), **kw})


def _batch(cfg, seed=0, n=B):
    rng = np.random.default_rng(seed)
    h, w = cfg.image_size
    batch = {"images": {c: jnp.asarray(rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)) for c in cfg.cameras},
             "proprio": jnp.asarray(rng.normal(size=(n, cfg.proprio_dim)), jnp.float32),
             "actions": jnp.asarray(rng.uniform(-0.9, 0.9, size=(n, cfg.chunk, cfg.action_dim)), jnp.float32),
             "action_mask": jnp.ones((n, cfg.chunk), bool).at[0, cfg.chunk - 3:].set(False)}
    if cfg.goal_dim is not None:
        batch["goal"] = jnp.asarray(rng.normal(size=(n, cfg.goal_dim)), jnp.float32)
    return batch


@pytest.fixture(scope="module")
def tiny():
    cfg = _cfg()
    pol = ditjax.make_policy(cfg)
    init = jax.jit(pol.init)
    params = init(jax.random.PRNGKey(0))
    opt = optax.adamw(3e-3)

    step = adamw_step_with_action_grads(pol, opt)  # one compiled function for the loss and gradient tests
    return types.SimpleNamespace(
        cfg=cfg, policy=pol, init=init, params=params, batch=_batch(cfg), opt=opt, step=step,
        loss=jax.jit(pol.loss, static_argnames="train"),
        sample=jax.jit(pol.sample, static_argnames="steps"))


# ----------------------------------------------------------------------------------------------- loss

def test_loss_is_finite_with_metrics(tiny):
    key = jax.random.PRNGKey(3)
    loss, metrics = tiny.loss(tiny.params, tiny.batch, key, train=False)
    assert loss.shape == () and bool(jnp.isfinite(loss)) and loss.dtype == jnp.float32
    assert set(metrics) >= {"loss", "eps_pred_rms", "valid_fraction"}
    assert float(metrics["eps_pred_rms"]) == 0.0                 # zero-initialised output layer
    assert float(metrics["valid_fraction"]) == pytest.approx(1 - 3 / (2 * tiny.cfg.chunk))
    eager, _ = tiny.policy.loss(tiny.params, tiny.batch, key, train=False)
    assert float(eager) == pytest.approx(float(loss), rel=1e-5)
    # at init eps_pred = 0, so the loss is the mean squared noise over valid elements: about 1
    assert 0.5 < float(loss) < 1.5


def test_masked_action_step_gets_exactly_zero_gradient(tiny):
    params = jax.tree_util.tree_map(lambda x: x, tiny.params)
    w = params["noise_net"]["eps_out"]["linear"]["w"]   # make the output depend on the inputs
    params["noise_net"]["eps_out"]["linear"]["w"] = 0.3 * jax.random.normal(jax.random.PRNGKey(1), w.shape)
    state = tiny.opt.init(params)
    key = jax.random.PRNGKey(2)
    _, _, train_loss, _, g = tiny.step(params, state, tiny.batch, key)
    # dropout (tokens, proprio, attention, FFN) is active in train mode and keyed
    assert float(train_loss) != float(tiny.loss(params, tiny.batch, key, train=False)[0])
    assert float(train_loss) == float(tiny.step(params, state, tiny.batch, key)[2])
    mask = np.asarray(tiny.batch["action_mask"])
    g = np.asarray(g)
    assert np.all(g[~mask] == 0.0)
    assert np.all(np.abs(g[mask]).sum(-1) > 0)


def test_tiny_dit_overfits_one_fixed_batch(tiny):
    """A fixed batch, including its diffusion timesteps and noise (fixed key): the loss must fall >= 10x."""
    params, state = tiny.params, tiny.opt.init(tiny.params)
    key = jax.random.PRNGKey(7)
    losses = []
    for _ in range(OVERFIT_STEPS):
        params, state, loss, metrics, _ = tiny.step(params, state, tiny.batch, key)
        losses.append(float(loss))
    assert np.isfinite(losses).all()
    assert losses[-1] <= losses[0] / 10, (losses[0], losses[-1])


def test_vmap_over_stacked_seeds_equals_separate_calls(tiny):
    seeds = [tiny.init(jax.random.PRNGKey(s)) for s in (10, 11)]
    for p in seeds:  # non-zero outputs, so the comparison means something
        w = p["noise_net"]["eps_out"]["linear"]["w"]
        p["noise_net"]["eps_out"]["linear"]["w"] = 0.3 * jax.random.normal(jax.random.PRNGKey(5), w.shape)
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *seeds)
    key = jax.random.PRNGKey(4)
    both = jax.jit(jax.vmap(lambda p: tiny.policy.loss(p, tiny.batch, key, train=False)[0]))(stacked)
    single = [float(tiny.loss(p, tiny.batch, key, train=False)[0]) for p in seeds]
    np.testing.assert_allclose(np.asarray(both), single, rtol=1e-5)
    assert abs(single[0] - single[1]) > 1e-6


def test_bfloat16_compute_keeps_f32_params_and_loss(tiny):
    cfg = dataclasses.replace(tiny.cfg, compute_dtype="bfloat16")
    pol = ditjax.make_policy(cfg)
    params = dict(tiny.params)
    params["noise_net"] = dict(params["noise_net"], eps_out={
        **params["noise_net"]["eps_out"],
        "linear": {"w": 0.3 * jax.random.normal(jax.random.PRNGKey(1), (cfg.d_model, cfg.action_dim)),
                   "b": jnp.zeros((cfg.action_dim,))}})
    key = jax.random.PRNGKey(3)
    loss16, _ = jax.jit(pol.loss, static_argnames="train")(params, tiny.batch, key, train=False)
    loss32, _ = tiny.loss(params, tiny.batch, key, train=False)
    assert loss16.dtype == jnp.float32
    assert float(loss16) == pytest.approx(float(loss32), rel=0.05)
    grads = jax.eval_shape(jax.grad(lambda p: pol.loss(p, tiny.batch, key)[0]), params)
    assert {g.dtype for g in jax.tree_util.tree_leaves(grads)} == {jnp.dtype(jnp.float32)}


def test_hold_padding_repeats_the_last_valid_action():
    a = jnp.arange(12, dtype=jnp.float32).reshape(1, 6, 2)
    mask = jnp.array([[0, 1, 1, 0, 1, 0]], bool)
    held = np.asarray(policy_lib.hold_padding(a, mask))[0, :, 0]
    assert held.tolist() == [2.0, 2.0, 4.0, 4.0, 8.0, 8.0]
    assert float(jnp.abs(policy_lib.hold_padding(a, jnp.zeros((1, 6), bool))).max()) == 0.0


# ----------------------------------------------------------------------------------------------- sampling

def test_sample_shape_and_determinism(tiny):
    obs = {k: tiny.batch[k] for k in ("images", "proprio")}
    a = tiny.sample(tiny.params, obs, jax.random.PRNGKey(0))
    assert a.shape == (B, tiny.cfg.chunk, tiny.cfg.action_dim) and a.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(a), np.asarray(tiny.sample(tiny.params, obs, jax.random.PRNGKey(0))))
    assert float(jnp.abs(a - tiny.sample(tiny.params, obs, jax.random.PRNGKey(1))).max()) > 1e-3
    # eps = 0 (zero-initialised output): the last DDIM step (alpha_prev = 1) returns the clipped x0 estimate
    assert float(jnp.abs(a).max()) <= 1.0 + 1e-6
    with pytest.raises(ValueError, match="steps must be in"):
        tiny.policy.sample(tiny.params, obs, jax.random.PRNGKey(0), steps=tiny.cfg.train_timesteps + 1)


def test_encoder_runs_once_per_sample_call(tiny, monkeypatch):
    calls = {"encode": 0, "decode_plan": 0, "decode_planned": 0}
    originals = {name: getattr(ditjax.dit, name) for name in calls}

    def counting(name, fn):
        def wrapped(*a, **k):
            calls[name] += 1
            return fn(*a, **k)
        return wrapped
    for name, fn in originals.items():
        monkeypatch.setattr(ditjax.dit, name, counting(name, fn))
    obs = {k: tiny.batch[k] for k in ("images", "proprio")}
    jaxpr = jax.make_jaxpr(lambda p, o, k: tiny.policy.sample(p, o, k, steps=7))(tiny.params, obs,
                                                                                jax.random.PRNGKey(0))
    # one encoder trace and one modulation plan outside the loop, one decoder trace inside the scan body
    assert calls == {"encode": 1, "decode_plan": 1, "decode_planned": 1}
    scans = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
    assert len(scans) == 1 and scans[0].params["length"] == 7
    body_prims = {e.primitive.name for e in scans[0].params["jaxpr"].jaxpr.eqns}
    assert "conv_general_dilated" not in body_prims      # the image tokenizer is not re-run per step


def _perturbed(params, seed=5, scale=0.1):
    """Params as after training: the zero-initialised gates and output are no longer zero."""
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
    return jax.tree_util.tree_unflatten(tree, [x + scale * jax.random.normal(k, x.shape)
                                               for x, k in zip(leaves, keys)])


@pytest.mark.parametrize("compute_dtype", ["float32", "bfloat16"])
def test_planned_unrolled_sampling_matches_the_plain_loop(tiny, compute_dtype):
    """Precomputed modulation (the default), with or without unrolled steps, gives the plain decode's actions."""
    pol = ditjax.make_policy(dataclasses.replace(tiny.cfg, compute_dtype=compute_dtype))
    params = _perturbed(tiny.params)
    obs = {k: tiny.batch[k] for k in ("images", "proprio")}
    key = jax.random.PRNGKey(3)
    planned = jax.jit(lambda p, o, k: pol.sample(p, o, k, steps=4))(params, obs, key)
    unrolled = jax.jit(lambda p, o, k: pol.sample(p, o, k, steps=4, unroll=True))(params, obs, key)
    plain = jax.jit(lambda p, o, k: pol.sample(p, o, k, steps=4, plan=False))(params, obs, key)
    assert float(jnp.abs(plain).max()) > 0.05  # the perturbed network acts
    tol = 1e-5 if compute_dtype == "float32" else 3e-2
    np.testing.assert_allclose(np.asarray(planned), np.asarray(plain), atol=tol)
    np.testing.assert_allclose(np.asarray(unrolled), np.asarray(plain), atol=tol)


def test_inference_params_cast_once_give_the_same_actions(tiny):
    """bf16 copies made once (`inference_params`) sample exactly what f32 master params cast per call sample."""
    cfg = dataclasses.replace(tiny.cfg, compute_dtype="bfloat16")
    pol = ditjax.make_policy(cfg)
    params = _perturbed(tiny.params)
    cast = policy_lib.inference_params(cfg, params)
    assert {x.dtype for x in jax.tree_util.tree_leaves(cast)} == {jnp.dtype(jnp.bfloat16)}
    assert jax.tree_util.tree_structure(cast) == jax.tree_util.tree_structure(params)
    obs = {k: tiny.batch[k] for k in ("images", "proprio")}
    fn = jax.jit(lambda p, o, k: pol.sample(p, o, k, steps=4))
    key = jax.random.PRNGKey(3)
    master, once = fn(params, obs, key), fn(cast, obs, key)
    assert float(jnp.abs(master).max()) > 0.05
    np.testing.assert_array_equal(np.asarray(once), np.asarray(master))
    assert policy_lib.inference_params(tiny.cfg, params) is params  # f32 compute: nothing to cast


def test_vmapped_camera_tokenizers_match_separate_ones():
    cfg = _cfg(cameras=("cam_a", "cam_b"))
    params = _perturbed(ditjax.make_policy(cfg).init(jax.random.PRNGKey(0)))
    obs = _batch(cfg)
    sep = jax.jit(lambda p, o: policy_lib.obs_encoder_apply(p, cfg, o))(params, obs)
    vm = jax.jit(lambda p, o: policy_lib.obs_encoder_apply(p, cfg, o, vmap_cameras=True))(params, obs)
    np.testing.assert_allclose(np.asarray(vm), np.asarray(sep), rtol=1e-4, atol=1e-4)


def test_dense_fused_equals_separate_layers():
    ks = jax.random.split(jax.random.PRNGKey(0), 4)
    layers = [ditjax.nn.dense_init(ks[0], 8, 5), ditjax.nn.dense_init(ks[1], 8, 3, bias=False),
              ditjax.nn.dense_init(ks[2], 8, 4)]
    layers[0]["b"] = jnp.arange(5.0)
    x = jax.random.normal(ks[3], (2, 6, 8))
    for got, layer in zip(ditjax.nn.dense_fused(layers, x), layers):
        np.testing.assert_allclose(np.asarray(got), np.asarray(ditjax.nn.dense(layer, x)), rtol=1e-6, atol=1e-6)


def test_auto_attention_takes_cudnn_only_for_large_half_precision_batches_where_it_runs(monkeypatch):
    pick = ditjax.nn.attention_implementation
    big = (-(-ditjax.nn.CUDNN_MIN_ROWS // 100), 100, 8, 64)         # [B, T, H, Dh] at the threshold
    assert pick(big, jnp.bfloat16, cudnn_ok=True) == "cudnn"
    assert pick(big, jnp.float16, cudnn_ok=True) == "cudnn"
    assert pick((1, 100, 8, 64), jnp.bfloat16, cudnn_ok=True) is None     # batch 1: XLA's
    assert pick((big[0] - 1, 100, 8, 64), jnp.bfloat16, cudnn_ok=True) is None
    assert pick(big, jnp.float32, cudnn_ok=True) is None                   # cuDNN's kernel is half precision
    assert pick(big, jnp.bfloat16, cudnn_ok=False) is None                # a CPU, ROCm or a pre-Ampere card
    if jax.devices()[0].platform == "cpu":                                  # the default asks the device
        assert not ditjax.nn.cudnn_attention_available()
        assert pick(big, jnp.bfloat16) is None
    assert pick(big, jnp.bfloat16, mask=jnp.ones((100, 100), bool), cudnn_ok=True) is None
    for fixed in (None, "cudnn", "xla"):                                    # a fixed choice is passed through
        monkeypatch.setattr(ditjax.nn, "ATTENTION_IMPLEMENTATION", fixed)
        assert pick((1, 100, 8, 64), jnp.float32, cudnn_ok=False) == fixed


@pytest.mark.parametrize("version, capability, expected", [
    ("cuda 12080", "9.0", True), ("cuda 12080", "8.0", True), ("cuda 12080", "7.5", False),
    ("rocm 60300", "9.0", False), ("cuda 12080", None, False)])
def test_cudnn_attention_needs_a_cuda_gpu_of_ampere_or_later(version, capability, expected, monkeypatch):
    class Client:
        platform_version = version

    class Device:
        platform, client = "gpu", Client()
    if capability is not None:
        Device.compute_capability = capability
    monkeypatch.setattr(jax, "devices", lambda *a: [Device()])
    ditjax.nn.cudnn_attention_available.cache_clear()
    try:
        if capability is None:                      # a GPU that cannot say: XLA's kernel, with a warning
            with pytest.warns(UserWarning, match="attention stays on XLA"):
                assert ditjax.nn.cudnn_attention_available() is False
        else:
            assert ditjax.nn.cudnn_attention_available() is expected
    finally:
        ditjax.nn.cudnn_attention_available.cache_clear()


@pytest.mark.parametrize("qk_only", [False, True])
def test_attention_with_separate_projections_for_cudnn_equals_the_fused_projection(qk_only, monkeypatch):
    """On the cuDNN path q, k and v come from three GEMMs rather than slices of one; the result must not change.
    (No cuDNN on the CPU: the kernel is replaced by XLA's, so this checks which weights feed which input.)"""
    params = ditjax.nn.attention_init(jax.random.PRNGKey(0), 32)
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 7, 32))
    pos = jax.random.normal(jax.random.PRNGKey(2), (7, 32))
    qk = x + pos if qk_only else x
    v_in = x if qk_only else None
    monkeypatch.setattr(ditjax.nn, "ATTENTION_IMPLEMENTATION", None)
    fused = ditjax.nn.attention(params, qk, qk, v_in, heads=4)
    seen = []
    xla_attention = jax.nn.dot_product_attention

    def fake_cudnn(q, k, v, mask=None, implementation=None):
        seen.append(implementation)
        return xla_attention(q, k, v, mask=mask)
    monkeypatch.setattr(jax.nn, "dot_product_attention", fake_cudnn)
    monkeypatch.setattr(ditjax.nn, "ATTENTION_IMPLEMENTATION", "cudnn")
    separate = ditjax.nn.attention(params, qk, qk, v_in, heads=4)
    assert seen == ["cudnn"]
    np.testing.assert_allclose(np.asarray(separate), np.asarray(fused), rtol=1e-5, atol=1e-5)
    # and it is the attention of the right inputs: v taken from x, not from x + pos
    if qk_only:
        wrong = ditjax.nn.attention(params, qk, heads=4)
        assert np.abs(np.asarray(wrong) - np.asarray(separate)).max() > 1e-3


# ----------------------------------------------------------------------------------------------- presets / sizes

def test_dit_release_has_the_reference_size():
    cfg = ditjax.PolicyConfig.preset("dit_release", cameras=("cam_high", "cam_low", "cam_right_wrist"),
                                     image_size=(224, 224), proprio_dim=14, action_dim=14, chunk=100)
    shapes = jax.eval_shape(ditjax.make_policy(cfg).init, jax.random.PRNGKey(0))
    n = ditjax.count_params(shapes)
    assert abs(n - 81.8e6) <= 0.01 * 81.8e6
    # the reference's 81,807,392 counts its frozen 128-entry time-frequency vector, which we recompute
    assert n == 81_807_392 - 128
    assert ditjax.count_params(shapes["noise_net"]) == 48_270_176 - 128
    assert list(shapes["tokenizers"]) == ["cam_high", "cam_low", "cam_right_wrist"]
    assert "obs_proj" not in shapes                          # ResNet-18 tokens are already 512 wide


@pytest.mark.parametrize("name", ["dit_paper", "dit_cross_attn", "dit_in_context", "dit_adaln_nonzero",
                                  "dit_no_resnet"])
def test_dit_presets_build(name):
    cfg = ditjax.PolicyConfig.preset(name, cameras=("a", "b", "c"))
    shapes = jax.eval_shape(ditjax.make_policy(cfg).init, jax.random.PRNGKey(0))
    assert ditjax.count_params(shapes) > 50e6
    if name == "dit_paper":
        assert cfg.goal_dim == 768 and "goal_proj" in shapes and "enc_pos" in shapes["noise_net"]
        assert "obs_proj" in shapes                          # ResNet-26 tokens are 2048 wide


def test_all_presets_are_valid_configs():
    for name in policy_lib.PRESETS:
        cfg = ditjax.PolicyConfig.preset(name, cameras=("a",))
        assert cfg.kind in policy_lib.KINDS
        assert ditjax.PolicyConfig(**cfg.to_dict()) == cfg


def test_goal_conditioning_and_shared_tokenizer():
    cfg = _cfg(goal_dim=8, share_tokenizer=True, cameras=("a", "b"))
    pol = ditjax.make_policy(cfg)
    shapes = jax.eval_shape(pol.init, jax.random.PRNGKey(0))
    assert list(shapes["tokenizers"]) == ["shared"] and "goal_proj" in shapes
    assert "film" in shapes["tokenizers"]["shared"]          # the goal also enters through FiLM
    batch = _batch(cfg)
    loss, _ = jax.eval_shape(lambda p: pol.loss(p, batch, jax.random.PRNGKey(0)), shapes)
    assert loss.shape == ()
    n_tokens, _ = policy_lib.obs_tokens_shape(cfg)
    assert n_tokens == 2 * 1 + 1 + 1                         # two cameras x 1 token, proprio, goal
    no_goal = {k: v for k, v in batch.items() if k != "goal"}
    with pytest.raises(ValueError, match="goal"):
        pol.loss(shapes, no_goal, jax.random.PRNGKey(0))


def test_make_policy_dispatches_baselines(monkeypatch):
    cfg = ditjax.PolicyConfig.preset("tiny_act", cameras=("a",))
    fake = types.ModuleType("ditjax.baselines")
    fake.make_baseline = lambda c: ("baseline", c.kind)
    monkeypatch.setitem(sys.modules, "ditjax.baselines", fake)
    assert ditjax.make_policy(cfg) == ("baseline", "act")
    monkeypatch.setitem(sys.modules, "ditjax.baselines", None)   # as if the module did not exist
    with pytest.raises(ValueError, match="unavailable"):
        ditjax.make_policy(cfg)


# ----------------------------------------------------------------------------------------------- errors

def test_bad_configs_raise_clear_errors():
    with pytest.raises(ValueError, match="unknown policy preset 'dit_huge'"):
        ditjax.PolicyConfig.preset("dit_huge")
    with pytest.raises(ValueError, match="unknown field"):
        ditjax.PolicyConfig.preset("tiny", camera=("a",))
    with pytest.raises(ValueError, match="cameras is empty"):
        ditjax.make_policy(ditjax.PolicyConfig.preset("tiny"))
    with pytest.raises(ValueError, match="goal_dim"):
        ditjax.PolicyConfig.preset("dit_paper", goal_dim=None)
    with pytest.raises(ValueError, match="sample_steps"):
        _cfg(sample_steps=200)
    with pytest.raises(ValueError, match="kind"):
        _cfg(kind="gpt")
    with pytest.raises(ValueError, match="compute_dtype"):
        _cfg(compute_dtype="float16")
    with pytest.raises(ValueError, match="dec_layers"):
        ditjax.make_policy(_cfg(dec_layers=3))
    with pytest.raises(ValueError, match="multiples of 32"):
        ditjax.make_policy(_cfg(image_size=(50, 50)))
    with pytest.raises(ValueError, match="duplicates"):
        _cfg(cameras=("a", "a"))


def test_bad_inputs_raise_clear_errors(tiny):
    key = jax.random.PRNGKey(0)
    good = tiny.batch

    def bad(**changes):
        return {**good, **changes}
    cases = [
        (bad(images={"cam_low": good["images"][CAM]}), r"lacks camera\(s\) \['cam_high'\]"),
        (bad(images={CAM: good["images"][CAM].astype(jnp.float32)}), "must be uint8"),
        (bad(images={CAM: jnp.zeros((B, 64, 64, 3), jnp.uint8)}), r"\[B, 32, 32, 3\]"),
        (bad(proprio=jnp.zeros((B, 7))), r"proprio'\] must be float\[B, 4\]"),
        ({k: v for k, v in good.items() if k != "proprio"}, "no 'proprio'"),
        (bad(actions=jnp.zeros((B, tiny.cfg.chunk, 9))), r"actions'\] must have shape"),
        (bad(action_mask=jnp.ones((B, 3))), r"action_mask'\] must have shape"),
        (bad(proprio=jnp.zeros((B + 1, 4))), "batch size"),
        ([1, 2, 3], "must be a dict"),
    ]
    for batch, msg in cases:
        with pytest.raises(ValueError, match=msg):
            tiny.policy.loss(tiny.params, batch, key)
    with pytest.raises(ValueError, match="lacks camera"):
        tiny.policy.sample(tiny.params, {"images": {}, "proprio": good["proprio"]}, key)


def _on_cuda_gpu():
    return jax.default_backend() == "gpu" and ditjax.nn.cudnn_attention_available()


def test_vmap_over_seeds_keeps_cudnn_attention_at_rollout_batches(monkeypatch):
    """evaluate.py vmaps `sample` over stacked training seeds. At rollout batches "auto" takes cuDNN's attention,
    whose custom call must batch over the seed axis rather than fail or fall back. Lowered for CUDA here (jax's
    cuDNN version and capability checks stubbed, which only a GPU could answer); on a CUDA GPU the stacked call is
    also run against one call per seed."""
    cfg = ditjax.PolicyConfig.preset("tiny", cameras=(CAM,), image_size=(32, 32), chunk=100, compute_dtype="bfloat16")
    policy = ditjax.make_policy(cfg)
    n = -(-ditjax.nn.CUDNN_MIN_ROWS // cfg.chunk)          # worlds per seed: the decoder at the threshold
    obs = {"images": {CAM: jax.ShapeDtypeStruct((n, 32, 32, 3), jnp.uint8)},
           "proprio": jax.ShapeDtypeStruct((n, cfg.proprio_dim), jnp.float32)}
    both = jax.jit(jax.vmap(policy.sample, in_axes=(0, None, None)))
    if not _on_cuda_gpu():
        fa = pytest.importorskip("jax._src.cudnn.fused_attention_stablehlo")
        if not (hasattr(fa, "check_cudnn_version") and hasattr(fa, "check_compute_capability")):
            pytest.skip("this jax names its cuDNN checks differently")
        monkeypatch.setattr(fa, "check_cudnn_version", lambda *a, **k: None)
        monkeypatch.setattr(fa, "check_compute_capability", lambda *a, **k: True)
        monkeypatch.setattr(ditjax.nn, "cudnn_attention_available", lambda: True)
    params = jax.eval_shape(policy.init, jax.random.key(0))
    stacked = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((2, *x.shape), x.dtype), params)
    text = both.trace(stacked, obs, jax.random.key(1)).lower(lowering_platforms=("cuda",)).as_text()
    calls = [line for line in text.splitlines() if "custom_call @__cudnn$fmha" in line]
    # one per decoder layer in the DDIM scan's body (the encoder's few tokens stay under the threshold: XLA's)
    assert len(calls) == cfg.dec_layers, len(calls)
    assert all(f"tensor<{2 * n}x{cfg.chunk}x" in line for line in calls)   # both seeds in one batched call
    if not _on_cuda_gpu():
        return
    seeds = []
    for s in (0, 1):   # perturbed, so the seeds act differently and the gates are open
        p = policy.init(jax.random.key(s))
        leaves, tree = jax.tree_util.tree_flatten(p)
        ks = jax.random.split(jax.random.key(10 + s), len(leaves))
        seeds.append(jax.tree_util.tree_unflatten(tree, [x + 0.05 * jax.random.normal(k, x.shape)
                                                         for x, k in zip(leaves, ks)]))
    rng = np.random.default_rng(0)
    real = {"images": {CAM: jnp.asarray(rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8))},
            "proprio": jnp.asarray(rng.normal(size=(n, cfg.proprio_dim)), jnp.float32)}
    key = jax.random.key(2)
    got = np.asarray(both(jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), *seeds), real, key), np.float32)
    one = jax.jit(policy.sample)
    for i, p in enumerate(seeds):
        np.testing.assert_allclose(got[i], np.asarray(one(p, real, key), np.float32), atol=0.05)
    assert np.abs(got[0] - got[1]).mean() > 0.01
