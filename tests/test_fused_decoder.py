"""The Pallas decoder block and DDIM step (ditjax/fused_decoder.py) against the XLA ones, in Pallas' interpreter on the CPU,
and its lowering to Triton for the GPU (traced and lowered here, compiled only on a GPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ditjax
from ditjax import dit_decoder, fused_decoder
from ditjax.policy import PolicyConfig

D, HEADS, FFN, T, B = 64, 4, 128, 10, 2


def _block(dtype, seed=0):
    p = dit_decoder.block_init(jax.random.key(seed), "adaln_zero", D, FFN)
    # a non-trivial affine on both norms, so that the kernels' use of it is checked
    p["norm1"]["scale"] = p["norm1"]["scale"] * 1.3
    p["norm2"]["bias"] = p["norm2"]["bias"] + 0.1
    return jax.tree.map(lambda a: a.astype(dtype), p)


def _inputs(dtype, t=T):
    x = jax.random.normal(jax.random.key(1), (B, t, D)).astype(dtype)
    # eight plan rows: the block's six at rows 1..6, so a wrong row offset shows up; gates non-zero
    plan = (0.5 * jax.random.normal(jax.random.key(2), (B, 8, D))).astype(dtype)
    return x, plan


def _pad(x):
    t = x.shape[1]
    return jnp.pad(x, ((0, 0), (0, fused_decoder.padded_tokens(t) - t), (0, 0)))


_fused = jax.jit(lambda p, x, plan, tile, split=False, out_tile=None: fused_decoder.adaln_block(
    p, x, plan, 1, heads=HEADS, t_valid=T, tile=tile, split_qkv=split, out_tile=out_tile), static_argnums=(3, 4, 5))


# (K tile, q/k/v as a kernel of its own, output column tile): the default layout at two tiles, the split layout
@pytest.mark.parametrize("dtype,tol", [(jnp.float32, 1e-5), (jnp.bfloat16, 0.04)])
@pytest.mark.parametrize("tile,split,out_tile", [(16, False, None), (None, False, None), (None, True, 16)])
def test_fused_block_matches_the_xla_block(dtype, tol, tile, split, out_tile):
    p = _block(dtype)
    x, plan = _inputs(dtype)
    ref = dit_decoder.adaln_body(p, x, tuple(plan[:, 1 + j] for j in range(6)), heads=HEADS, rate=0.0, key=None,
                                 train=False)
    out = _fused(p, _pad(x), plan, tile, split, out_tile)[:, :T]
    assert out.dtype == dtype and out.shape == (B, T, D)
    ref32, out32 = np.asarray(ref, np.float32), np.asarray(out, np.float32)
    assert np.abs(out32 - ref32).max() <= tol * max(1.0, np.abs(ref32).max())
    # the block did something (the gates are non-zero), so agreement is not agreement of two identities
    assert np.abs(out32 - np.asarray(x, np.float32)).max() > 0.1


@pytest.mark.parametrize("split", [False, True])
def test_row_tiles_give_the_same_block(split):
    """20 tokens padded to 32 in two programs' row tiles of 16: the same as the XLA block."""
    t = 20
    p = _block(jnp.float32)
    x, plan = _inputs(jnp.float32, t)
    ref = dit_decoder.adaln_body(p, x, tuple(plan[:, 1 + j] for j in range(6)), heads=HEADS, rate=0.0, key=None,
                                 train=False)
    out = jax.jit(lambda p, x, plan: fused_decoder.adaln_block(p, x, plan, 1, heads=HEADS, t_valid=t, split_qkv=split,
                                                               row_tile=16))(p, _pad(x), plan)[:, :t]
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-5 * max(1.0, float(np.abs(ref).max())))


def test_padded_rows_never_reach_the_valid_ones():
    p = _block(jnp.float32)
    x, plan = _inputs(jnp.float32)
    xp = _pad(x)
    noisy = xp.at[:, T:].set(1e3 * jax.random.normal(jax.random.key(5), xp[:, T:].shape))
    a, b = _fused(p, xp, plan, None), _fused(p, noisy, plan, None)
    np.testing.assert_array_equal(np.asarray(a[:, :T]), np.asarray(b[:, :T]))


def test_batch_rows_are_independent():
    p = _block(jnp.float32)
    x, plan = _inputs(jnp.float32)
    both = _fused(p, _pad(x), plan, None)
    first = _fused(p, _pad(x[:1]), plan[:1], None)
    np.testing.assert_allclose(np.asarray(both[:1, :T]), np.asarray(first[:, :T]), atol=1e-6)


def test_bad_shapes_get_named_errors():
    p = _block(jnp.float32)
    x, plan = _inputs(jnp.float32)
    with pytest.raises(ValueError, match="pad to 16"):
        fused_decoder.adaln_block(p, x, plan, 1, heads=HEADS, t_valid=T)
    with pytest.raises(ValueError, match="head width 8"):
        fused_decoder.adaln_block(p, _pad(x), plan, 1, heads=8, t_valid=T)
    with pytest.raises(ValueError, match="output tile 24"):
        fused_decoder.adaln_block(p, _pad(x), plan, 1, heads=HEADS, t_valid=T, out_tile=24)
    with pytest.raises(ValueError, match="row tile 32 must be a power of two >= 16 dividing the padded tokens, 16"):
        fused_decoder.adaln_block(p, _pad(x), plan, 1, heads=HEADS, t_valid=T, row_tile=32)
    assert fused_decoder.unsupported_reason(512, 8, 2048) is None
    assert "multiples of the tile" in fused_decoder.unsupported_reason(80, 5, 160, tile=32)
    assert fused_decoder.pick_tile(512, 2048) == 64 and fused_decoder.pick_tile(96, 192) == 32
    assert [fused_decoder.padded_tokens(t) for t in (1, 16, 17, 100)] == [16, 16, 32, 128]


def test_column_tiles_widen_with_the_batch():
    """Narrow at batch 1 (programs for the SMs), wide at rollout batches (fewer re-reads of each input)."""
    out = [fused_decoder._out_tile(64, 512, None, b) for b in (1, 16, 64, 1024)]
    assert out == [32, 32, 64, 128]
    assert [fused_decoder._column_tile(64, 2048, b) for b in (1, 16, 33, 1024)] == [64, 64, 128, 128]
    assert fused_decoder._column_tile(16, 80, 1024) == 16   # 32 does not divide 80
    assert fused_decoder._out_tile(64, 512, 16, 1024) == 16  # an explicit tile wins


def test_wide_column_tiles_give_the_same_block(monkeypatch):
    """The large-batch tiles (one program per batch row and kernel here), against the XLA block."""
    monkeypatch.setattr(fused_decoder, "TARGET_PROGRAMS", 1)
    monkeypatch.setattr(fused_decoder, "WIDE_TILE", 128)
    p = _block(jnp.float32)
    x, plan = _inputs(jnp.float32)
    assert fused_decoder._out_tile(64, D, None, B) == D and fused_decoder._column_tile(64, FFN, B) == FFN
    ref = dit_decoder.adaln_body(p, x, tuple(plan[:, 1 + j] for j in range(6)), heads=HEADS, rate=0.0, key=None,
                                 train=False)
    out = jax.jit(lambda p, x, plan: fused_decoder.adaln_block(p, x, plan, 1, heads=HEADS, t_valid=T))(
        p, _pad(x), plan)[:, :T]
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-5 * max(1.0, float(np.abs(ref).max())))


# ----------------------------------------------------------------------------------------------- the policy

CFG = PolicyConfig.preset("tiny", d_model=D, heads=HEADS, ffn_dim=FFN, chunk=12, cameras=("top",))


def test_sample_fused_equals_sample(monkeypatch):
    policy = ditjax.make_policy(CFG)
    params = policy.init(jax.random.key(0))
    # perturb every matrix, so the zero-initialised gates open and each block changes its input
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(3), len(leaves))
    params = jax.tree.unflatten(tree, [a + 0.05 * jax.random.normal(k, a.shape, a.dtype) if a.ndim == 2 else a
                                       for a, k in zip(leaves, keys)])
    rng = np.random.default_rng(0)
    obs = {"images": {"top": rng.integers(0, 255, (2, *CFG.image_size, 3), dtype=np.uint8)},
           "proprio": rng.normal(size=(2, CFG.proprio_dim)).astype(np.float32)}
    key = jax.random.key(1)
    plain = jax.jit(policy.sample)(params, obs, key)
    # most values lie inside DDIM's clip at +-1, so agreement is not two arrays of clipped ones
    assert np.mean(np.abs(np.asarray(plain)) < 0.999) > 0.5
    for fused, split in (("blocks", False), (True, False), (True, True)):
        monkeypatch.setattr(fused_decoder, "SPLIT_QKV", split)
        out = jax.jit(lambda p, o, k: policy.sample(p, o, k, fused=fused))(params, obs, key)
        np.testing.assert_allclose(np.asarray(out), np.asarray(plain), atol=2e-6,
                                   err_msg=f"fused={fused}, split_qkv={split}")


def test_sample_fused_refuses_what_it_cannot_run():
    policy = ditjax.make_policy(CFG)
    params = jax.eval_shape(policy.init, jax.random.key(0))
    obs = {"images": {"top": jax.ShapeDtypeStruct((1, *CFG.image_size, 3), jnp.uint8)},
           "proprio": jax.ShapeDtypeStruct((1, CFG.proprio_dim), jnp.float32)}
    with pytest.raises(ValueError, match="fused must be False, True or 'blocks'"):
        jax.eval_shape(lambda p, o: policy.sample(p, o, jax.random.key(0), fused="all"), params, obs)
    with pytest.raises(ValueError, match="needs plan=True"):
        jax.eval_shape(lambda p, o: policy.sample(p, o, jax.random.key(0), plan=False, fused=True), params, obs)
    narrow = ditjax.make_policy(PolicyConfig.preset("tiny", cameras=("top",)))  # width 32, 4 heads of 8
    narrow_params = jax.eval_shape(narrow.init, jax.random.key(0))
    with pytest.raises(ValueError, match="head width 8"):
        jax.eval_shape(lambda p, o: narrow.sample(p, o, jax.random.key(0), fused=True), narrow_params, obs)


def test_dit_release_sample_lowers_to_triton_for_cuda(monkeypatch):
    """The whole batch-1 call of the release policy lowers for CUDA with 4 Triton kernels per decoder block
    (5 in the split q/k/v layout), and one for the head, the DDIM update and the next tokens when all is fused."""
    cfg = PolicyConfig.preset("dit_release", cameras=("cam_high", "cam_low", "cam_right_wrist"), image_size=(224, 224),
                              proprio_dim=14, action_dim=14, compute_dtype="bfloat16")
    policy = ditjax.make_policy(cfg)
    params = jax.eval_shape(lambda k: ditjax.policy.inference_params(cfg, policy.init(k)), jax.random.key(0))
    obs = {"images": {c: jax.ShapeDtypeStruct((1, *cfg.image_size, 3), jnp.uint8) for c in cfg.cameras},
           "proprio": jax.ShapeDtypeStruct((1, cfg.proprio_dim), jnp.float32)}

    def lowered(fused):
        fn = jax.jit(lambda p, o, k: policy.sample(p, o, k, fused=fused))
        return fn.trace(params, obs, jax.random.key(1)).lower(lowering_platforms=("cuda",)).as_text()
    assert lowered(False).count("xla.gpu.triton") == 0
    assert lowered("blocks").count("xla.gpu.triton") == 4 * cfg.dec_layers
    assert lowered(True).count("xla.gpu.triton") == 4 * cfg.dec_layers + 1
    monkeypatch.setattr(fused_decoder, "SPLIT_QKV", True)
    assert lowered(True).count("xla.gpu.triton") == 5 * cfg.dec_layers + 1
