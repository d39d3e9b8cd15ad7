"""Baselines (ACT, Diffusion Policy U-Net / transformer): interface, overfitting, masking, jit parity, errors.

Each baseline compiles two functions, shared by every test through a module-scoped fixture: one train step
(loss, gradients w.r.t. params and actions, AdamW update) and `sample`. Component tests run eagerly at the
fixture's shapes, so they reuse the per-op executables the no-jit parity test already compiled. Keys use the
"rbg" PRNG: on CPU it compiles much faster than threefry for the many differently-shaped init draws.
"""

from __future__ import annotations

import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import ditjax
from ditjax.baselines import BASELINE_PRESETS, act, dp_transformer, dp_unet, make_baseline, spatial_softmax
from tests.policycheck import adamw_step_with_action_grads

NAMES = ("tiny_act", "tiny_dp_unet", "tiny_dp_transformer")
CAMERA = "cam_high"
BATCH = 4
# Fixed batch, fixed key (so fixed diffusion steps and noise): plain regression that each model can memorise.
# (AdamW learning rate, steps): L1 regression needs more steps than fixed-noise eps regression.
OVERFIT = {"tiny_act": (1e-3, 200), "tiny_dp_unet": (1e-3, 60), "tiny_dp_transformer": (1e-3, 60)}


def key(i: int):
    return jax.random.key(i, impl="rbg")


def tiny_cfg(name, **overrides):
    return ditjax.PolicyConfig(**{**BASELINE_PRESETS[name], "cameras": (CAMERA,), **overrides})


def make_batch(cfg, seed=0, batch=BATCH):
    rng = np.random.default_rng(seed)
    h, w = cfg.image_size
    mask = np.ones((batch, cfg.chunk), bool)
    mask[0, -3:] = False            # a padded tail, as at an episode's end
    mask[1, -1:] = False
    return {"images": {CAMERA: jnp.asarray(rng.integers(0, 256, (batch, h, w, 3), dtype=np.uint8))},
            "proprio": jnp.asarray(rng.normal(size=(batch, cfg.proprio_dim)), jnp.float32),
            "actions": jnp.asarray(np.clip(rng.normal(size=(batch, cfg.chunk, cfg.action_dim)), -1, 1), jnp.float32),
            "action_mask": jnp.asarray(mask)}


@pytest.fixture(scope="module", params=NAMES)
def setup(request):
    name = request.param
    cfg = tiny_cfg(name)
    policy = make_baseline(cfg)
    params = policy.init(key(0))
    batch = make_batch(cfg)
    lr, steps = OVERFIT[name]
    opt = optax.adamw(lr)

    step = adamw_step_with_action_grads(policy, opt)
    sample = jax.jit(policy.sample, static_argnames="steps")
    return types.SimpleNamespace(name=name, cfg=cfg, policy=policy, params=params, batch=batch, step=step,
                                 opt=opt, steps=steps, sample=sample, first=None)


def _first_step(s):
    """The first train step's outputs (computed once per baseline, shared by several tests)."""
    if s.first is None:
        s.first = s.step(s.params, s.opt.init(s.params), s.batch, key(1))
    return s.first


# ----------------------------------------------------------------------------------------------- interface

def test_init_loss_and_sample_shapes(setup):
    s = setup
    assert isinstance(s.policy, ditjax.Policy) and s.policy.cfg == s.cfg
    _, _, loss, metrics, _ = _first_step(s)
    assert loss.shape == () and np.isfinite(float(loss)) and float(loss) > 0
    assert float(metrics["loss"]) == pytest.approx(float(loss))
    obs = {k: s.batch[k] for k in ("images", "proprio")}
    actions = s.sample(s.params, obs, key(2))
    assert actions.shape == (BATCH, s.cfg.chunk, s.cfg.action_dim) and actions.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(actions)))
    other = s.sample(s.params, obs, key(3))
    if s.cfg.kind == "act":  # regression: the key is ignored
        np.testing.assert_array_equal(np.asarray(actions), np.asarray(other))
    else:  # diffusion: the initial noise comes from the key; DDIM clips x0 to [-1, 1]
        assert not np.allclose(np.asarray(actions), np.asarray(other))
        assert np.abs(np.asarray(actions)).max() <= 1.0 + 1e-5


def test_make_policy_dispatches_to_baselines(setup):
    policy = ditjax.make_policy(setup.cfg)
    params = jax.eval_shape(policy.init, key(0))
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(setup.params)


def test_overfits_one_batch(setup):
    s = setup
    params, opt_state = s.params, s.opt.init(s.params)
    k = key(1)
    losses = []
    for _ in range(s.steps):
        params, opt_state, loss, _, _ = s.step(params, opt_state, s.batch, k)
        losses.append(float(loss))
    assert np.all(np.isfinite(losses))
    assert min(losses[-10:]) <= losses[0] / 10, f"{s.name}: loss {losses[0]:.4f} -> {min(losses[-10:]):.4f}"


def test_masked_action_steps_get_zero_gradient(setup):
    _, _, _, _, g_actions = _first_step(setup)
    g = np.asarray(g_actions)
    mask = np.asarray(setup.batch["action_mask"])
    assert np.all(g[~mask] == 0.0)
    assert np.abs(g[mask]).sum() > 0


def test_jit_matches_no_jit(setup):
    s = setup
    _, _, loss_jit, _, _ = _first_step(s)
    loss_eager, _ = s.policy.loss(s.params, s.batch, key(1))   # op by op (lax.scan compiles only its body)
    np.testing.assert_allclose(float(loss_eager), float(loss_jit), rtol=1e-4, atol=1e-6)
    obs = {name: s.batch[name] for name in ("images", "proprio")}
    eager = s.policy.sample(s.params, obs, key(2), steps=2)
    np.testing.assert_allclose(np.asarray(eager), np.asarray(s.sample(s.params, obs, key(2), steps=2)),
                               rtol=1e-4, atol=1e-5)
    # Component checks at the same shapes (cheap now: the eager executables above are cached).
    COMPONENT_CHECKS[s.cfg.kind](s)


def test_bad_inputs_raise_clear_errors(setup):
    s = setup
    k = key(0)
    b = s.batch
    with pytest.raises(ValueError, match="lacks camera"):
        s.policy.loss(s.params, {**b, "images": {"cam_low": b["images"][CAMERA]}}, k)
    with pytest.raises(ValueError, match="uint8"):
        s.policy.sample(s.params, {**b, "images": {CAMERA: b["images"][CAMERA].astype(jnp.float32)}}, k)
    with pytest.raises(ValueError, match=r"shape \[B, 64, 64, 3\]"):
        s.policy.sample(s.params, {**b, "images": {CAMERA: b["images"][CAMERA][:, :32]}}, k)
    with pytest.raises(ValueError, match="chunk"):
        s.policy.loss(s.params, {**b, "actions": b["actions"][:, :-1]}, k)
    with pytest.raises(ValueError, match="action_mask"):
        s.policy.loss(s.params, {**b, "action_mask": b["action_mask"][:, :-1]}, k)
    with pytest.raises(ValueError, match="proprio"):
        s.policy.sample(s.params, {**b, "proprio": b["proprio"][:, :-1]}, k)


# ----------------------------------------------------------------------------------------------- configs

@pytest.mark.parametrize("name, overrides, match", [
    ("tiny_act", dict(cameras=()), "cameras is empty"),
    ("tiny_act", dict(obs_pos="rope"), "obs_pos"),
    ("tiny_act", dict(heads=3), "divisible by heads"),
    ("tiny_act", dict(image_size=(48, 48)), "multiples of 32"),
    ("tiny_dp_unet", dict(unet_dims=(12, 24)), "unet_dims"),
    ("tiny_dp_unet", dict(unet_kernel=4), "unet_kernel"),
    ("tiny_dp_unet", dict(spatial_softmax_kp=0), "spatial_softmax_kp"),
    ("tiny_dp_transformer", dict(dec_layers=0), "dec_layers"),
])
def test_bad_configs_raise(name, overrides, match):
    with pytest.raises(ValueError, match=match):
        policy = make_baseline(tiny_cfg(name, **overrides))
        jax.eval_shape(policy.init, key(0))


def test_make_baseline_rejects_other_kinds():
    with pytest.raises(ValueError, match="not a baseline"):
        make_baseline(tiny_cfg("tiny_act", kind="dit"))


def test_full_presets_build():
    """Paper-size presets (3 cameras, 224x224, 14-D, chunk 100) trace with sensible sizes; no weights allocated."""
    counts = {}
    for name in ("act", "dp_unet", "dp_transformer"):
        cfg = ditjax.PolicyConfig(**{**BASELINE_PRESETS[name], "cameras": ("cam_high", "cam_low", "cam_right_wrist"),
                                     "image_size": (224, 224), "proprio_dim": 14, "action_dim": 14, "chunk": 100})
        shapes = jax.eval_shape(make_baseline(cfg).init, key(0))
        counts[name] = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(shapes))
    resnet18_gn = 11_176_512  # torchvision ResNet-18 without fc; GroupNorm has the same affine params as BN
    for name, count in counts.items():
        assert count > 3 * resnet18_gn, (name, count)
    assert 80e6 < counts["act"] < 100e6, counts       # ACT is ~80M with one shared backbone and a CVAE encoder
    assert 60e6 < counts["dp_unet"] - 3 * resnet18_gn < 75e6, counts   # U-Net (256, 512, 1024), kernel 5
    assert 5e6 < counts["dp_transformer"] - 3 * resnet18_gn < 10e6, counts


# ----------------------------------------------------------------------------------------------- components

def check_act_queries_see_the_images(s):
    """Every chunk step depends on the images (the encoder memory), not only on its own query."""
    a = act.apply(s.params, s.cfg, s.batch)
    b = act.apply(s.params, s.cfg, {**s.batch, "images": {CAMERA: 255 - s.batch["images"][CAMERA]}})
    assert a.shape == (BATCH, s.cfg.chunk, s.cfg.action_dim)
    assert np.all(np.abs(np.asarray(a - b)).max(axis=-1) > 0)


def check_unet_keeps_any_chunk_length(s):
    """Chunks the stride-2 downsamples cannot halve are zero-padded to a multiple of 2^downsamples and cropped."""
    net = s.params["noise_net"]
    assert dp_unet.length_multiple(net) == 2 ** (len(s.cfg.unet_dims) - 1) == 2
    cond = jnp.ones((BATCH, dp_unet.global_cond_dim(s.cfg)))
    x8 = jax.random.normal(key(5), (BATCH, 8, s.cfg.action_dim))
    for length in (5, 7):
        eps = dp_unet.apply(net, x8[:, :length], jnp.arange(BATCH) * 20, cond)
        assert eps.shape == (BATCH, length, s.cfg.action_dim) and np.all(np.isfinite(np.asarray(eps)))
    # The padded 7-step chunk is exactly the 8-step chunk with a zero last step, cropped.
    eps7 = dp_unet.apply(net, x8[:, :7], jnp.arange(BATCH) * 20, cond)
    eps8 = dp_unet.apply(net, x8.at[:, 7].set(0.0), jnp.arange(BATCH) * 20, cond)
    np.testing.assert_allclose(np.asarray(eps7), np.asarray(eps8[:, :7]), rtol=1e-5, atol=1e-6)


def check_dp_transformer_is_causal(s):
    obs_tokens = dp_transformer.encode(s.params, s.cfg, s.batch, jnp.float32)
    x = jax.random.normal(key(2), (BATCH, s.cfg.chunk, s.cfg.action_dim))
    t = jnp.arange(BATCH) * 20
    out = dp_transformer.denoise(s.params, s.cfg, x, t, obs_tokens)
    cut = 3
    out2 = dp_transformer.denoise(s.params, s.cfg, x.at[:, cut:].add(1.0), t, obs_tokens)
    np.testing.assert_allclose(np.asarray(out[:, :cut]), np.asarray(out2[:, :cut]), atol=1e-6)
    assert not np.allclose(np.asarray(out[:, cut:]), np.asarray(out2[:, cut:]))


COMPONENT_CHECKS = {"act": check_act_queries_see_the_images, "dp_unet": check_unet_keeps_any_chunk_length,
                    "dp_transformer": check_dp_transformer_is_causal}


def test_conv_transpose1d_matches_torch_definition():
    p = dp_unet.conv_transpose1d_init(key(0), 4, 3, 5)
    x = np.asarray(jax.random.normal(key(1), (2, 7, 3)))
    y = np.asarray(dp_unet.conv_transpose1d(p, jnp.asarray(x), stride=2, padding=1))
    w, ref = np.asarray(p["w"]), np.zeros((2, 14, 5)) + np.asarray(p["b"])
    for i in range(7):           # torch: out[i * stride - padding + j] += x[i] @ w[j]
        for j in range(4):
            o = 2 * i - 1 + j
            if 0 <= o < 14:
                ref[:, o] += x[:, i] @ w[j]
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)


def test_spatial_softmax_finds_peaks():
    h, w, k = 4, 6, 2
    params = {"kp_conv": {"w": 50.0 * jnp.eye(k), "b": jnp.zeros((k,))},
              "out": {"w": jnp.eye(2 * k), "b": jnp.zeros((2 * k,))}}
    feat = np.zeros((1, h, w, k), np.float32)
    feat[0, 1, 5, 0] = 1.0      # keypoint 0 at row 1, column 5
    feat[0, 3, 0, 1] = 1.0      # keypoint 1 at row 3, column 0
    kp = np.asarray(spatial_softmax.keypoints(params, jnp.asarray(feat)))[0]
    xs, ys = np.linspace(-1, 1, w), np.linspace(-1, 1, h)
    np.testing.assert_allclose(kp[0], [xs[5], ys[1]], atol=1e-4)
    np.testing.assert_allclose(kp[1], [xs[0], ys[3]], atol=1e-4)
    out = np.asarray(spatial_softmax.apply(params, jnp.asarray(feat)))
    np.testing.assert_allclose(out[0], kp.reshape(-1), atol=1e-6)
    with pytest.raises(ValueError, match="grid"):
        spatial_softmax.tokens_to_grid(jnp.zeros((1, 5, 3)), (64, 64))


def test_goal_is_required_and_used():
    cfg = tiny_cfg("tiny_act", goal_dim=6)
    policy = make_baseline(cfg)
    batch = make_batch(cfg)
    with pytest.raises(ValueError, match="goal"):
        policy.sample({}, batch, key(0))
    params = jax.eval_shape(policy.init, key(0))
    assert params["input_proj_goal"]["w"].shape == (6, cfg.d_model)
    assert act.n_obs_tokens(cfg) == act.n_obs_tokens(tiny_cfg("tiny_act")) + 1


def test_presets_are_valid_configs():
    for name, fields in BASELINE_PRESETS.items():
        cfg = ditjax.PolicyConfig(**{**fields, "cameras": (CAMERA,)})
        assert cfg.kind == name.replace("tiny_", ""), name
