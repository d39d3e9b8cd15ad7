"""The DiT noise network on its own (no image tokenizer): init invariants, decoder kinds, jit parity."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ditjax import dit, dit_decoder
from ditjax.policy import PolicyConfig

B, N, D = 2, 5, 32
CFG = PolicyConfig(cameras=("cam",), d_model=D, heads=4, ffn_dim=64, enc_layers=2, dec_layers=2, time_dim=16,
                   action_dim=3, chunk=6, dropout=0.1)


def _cfg(**kw):
    return dataclasses.replace(CFG, **kw)


def _inputs(seed=0):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    return (jax.random.normal(k1, (B, N, D)), jax.random.normal(k2, (B, CFG.chunk, CFG.action_dim)),
            jax.random.randint(k3, (B,), 0, 100))


def _randomise(tree, seed=1):
    """Replace every leaf by noise, so zero-initialised parts become active."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
    return treedef.unflatten([0.2 * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves)])


@pytest.fixture(scope="module")
def jit_fns():
    """Jitted encode/decode per config (config closed over; params and inputs are arguments)."""
    cache = {}

    def get(cfg):
        if cfg not in cache:
            def run(params, tokens, noisy, t, key):
                train = key is not None
                enc = dit.encode(params, tokens, cfg, key=key, train=train)
                return enc, dit.decode(params, noisy, t, enc, cfg, key=key, train=train)
            cache[cfg] = jax.jit(run)
        return cache[cfg]
    return get


@pytest.mark.parametrize("train", [False, True])
def test_adaln_zero_block_is_identity_at_init(train):
    p = dit_decoder.block_init(jax.random.PRNGKey(0), "adaln_zero", D, 64)
    x, enc = jax.random.normal(jax.random.PRNGKey(1), (B, 6, D)), jax.random.normal(jax.random.PRNGKey(2), (B, N, D))
    t_emb = jax.random.normal(jax.random.PRNGKey(3), (B, D))
    key = jax.random.PRNGKey(4) if train else None
    out = dit_decoder.block_apply(p, "adaln_zero", x, t_emb, enc, heads=4, rate=0.1, key=key, train=train)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(x))
    # the residual branches are live: the output is linear in each gate, so opening one gate changes the
    # output exactly when that gate's gradient at zero is non-zero, i.e. the block can learn
    for gate in ("attn_mod2", "mlp_mod2"):
        opened = {**p, gate: {"scale": {"w": p[gate]["scale"]["w"], "b": jnp.ones((D,))}}}
        out = dit_decoder.block_apply(opened, "adaln_zero", x, t_emb, enc, heads=4, rate=0.0)
        assert float(jnp.abs(out - x).max()) > 1e-3


def test_adaln_nonzero_block_is_not_identity():
    p = dit_decoder.block_init(jax.random.PRNGKey(0), "adaln_nonzero", D, 64)
    x, enc = jax.random.normal(jax.random.PRNGKey(1), (B, 6, D)), jax.random.normal(jax.random.PRNGKey(2), (B, N, D))
    out = dit_decoder.block_apply(p, "adaln_nonzero", x, jnp.ones((B, D)), enc, heads=4, rate=0.0)
    assert float(jnp.abs(out - x).max()) > 1e-3


def test_network_outputs_exactly_zero_at_init_and_final_layer_trains(jit_fns):
    params = dit.init(jax.random.PRNGKey(0), CFG, N)
    tokens, noisy, t = _inputs()
    enc, eps = jit_fns(CFG)(params, tokens, noisy, t, None)
    assert eps.shape == (B, CFG.chunk, CFG.action_dim)
    np.testing.assert_array_equal(np.asarray(eps), 0.0)
    out = dit.final_layer(params["eps_out"], jax.random.normal(jax.random.PRNGKey(5), (B, 6, D)), jnp.ones((B, D)))
    np.testing.assert_array_equal(np.asarray(out), 0.0)

    x, c = jax.random.normal(jax.random.PRNGKey(6), (B, 6, D)), jax.random.normal(jax.random.PRNGKey(7), (B, D))
    g = jax.grad(lambda p: jnp.sum(dit.final_layer(p, x, c)))(params["eps_out"])
    assert float(jnp.abs(g["linear"]["w"]).max()) > 0   # not stuck at zero (see final_layer_init)


def test_encoder_returns_every_layer():
    params = dit.init(jax.random.PRNGKey(0), CFG, N)
    tokens, _, _ = _inputs()
    enc = dit.encode(params, tokens, CFG)
    assert len(enc) == CFG.enc_layers and all(e.shape == (B, N, D) for e in enc)
    assert float(jnp.abs(enc[0] - enc[1]).max()) > 1e-3


def test_positions_sinusoidal_breaks_and_zero_learned_keeps_permutation_equivariance():
    tokens, _, _ = _inputs()
    perm = jnp.array([3, 0, 4, 1, 2])
    for obs_pos, equivariant in (("sinusoidal", False), ("learned", True)):
        cfg = _cfg(obs_pos=obs_pos)
        params = dit.init(jax.random.PRNGKey(0), cfg, N)
        if obs_pos == "learned":
            assert params["enc_pos"].shape == (N, D)
            params["enc_pos"] = jnp.zeros_like(params["enc_pos"])
        else:
            assert "enc_pos" not in params
        a = dit.encode(params, tokens, cfg)[-1][:, perm]
        b = dit.encode(params, tokens[:, perm], cfg)[-1]
        assert bool(jnp.allclose(a, b, atol=1e-5)) == equivariant


@pytest.mark.parametrize("decoder", dit_decoder.DECODERS)
def test_each_decoder_runs_with_same_shape_and_jit_parity(decoder, jit_fns):
    cfg = _cfg(decoder=decoder)
    params = _randomise(dit.init(jax.random.PRNGKey(0), cfg, N))
    tokens, noisy, t = _inputs()
    _, eps = jit_fns(cfg)(params, tokens, noisy, t, None)
    assert eps.shape == (B, cfg.chunk, cfg.action_dim) and bool(jnp.all(jnp.isfinite(eps)))
    assert float(jnp.abs(eps).max()) > 0
    eager = dit.decode(params, noisy, t, dit.encode(params, tokens, cfg), cfg)
    np.testing.assert_allclose(np.asarray(eps), np.asarray(eager), rtol=1e-4, atol=1e-5)


def test_decoder_kinds_have_their_own_params():
    shapes = {k: jax.tree_util.tree_structure(dit.init(jax.random.PRNGKey(0), _cfg(decoder=k), N)["decoder"][0])
              for k in dit_decoder.DECODERS}
    assert shapes["adaln_zero"] == shapes["adaln_nonzero"]
    assert len({shapes["adaln_zero"], shapes["cross_attn"], shapes["in_context"]}) == 3


def test_in_context_decoder_is_causal_over_actions(jit_fns):
    cfg = _cfg(decoder="in_context")
    params = _randomise(dit.init(jax.random.PRNGKey(0), cfg, N))
    tokens, noisy, t = _inputs()
    _, a = jit_fns(cfg)(params, tokens, noisy, t, None)
    _, b = jit_fns(cfg)(params, tokens, noisy.at[:, 3].add(1.0), t, None)
    np.testing.assert_allclose(np.asarray(a[:, :3]), np.asarray(b[:, :3]), atol=1e-5)
    assert float(jnp.abs(a[:, 3:] - b[:, 3:]).min()) > 0


def test_adaln_decoder_conditions_on_time_and_observations(jit_fns):
    params = _randomise(dit.init(jax.random.PRNGKey(0), CFG, N))
    tokens, noisy, t = _inputs()
    fn = jit_fns(CFG)
    _, base = fn(params, tokens, noisy, t, None)
    _, other_t = fn(params, tokens, noisy, t + 1, None)
    _, other_obs = fn(params, tokens + 0.5, noisy, t, None)
    assert float(jnp.abs(base - other_t).max()) > 1e-4
    assert float(jnp.abs(base - other_obs).max()) > 1e-4


def test_time_features_layout():
    w = np.exp(-np.arange(8) * np.log(10000.0) / 7)
    t = np.array([0, 5])
    want = np.concatenate([np.cos(t[:, None] * w), np.sin(t[:, None] * w)], axis=1)
    np.testing.assert_allclose(np.asarray(dit.time_features(jnp.asarray(t), 16)), want, rtol=1e-5, atol=1e-6)


def test_bad_network_configs_raise():
    with pytest.raises(ValueError, match="dec_layers"):
        dit.init(jax.random.PRNGKey(0), _cfg(dec_layers=3), N)
    with pytest.raises(ValueError, match="decoder"):
        dit.init(jax.random.PRNGKey(0), _cfg(decoder="film"), N)
    with pytest.raises(ValueError, match="divisible"):
        dit.init(jax.random.PRNGKey(0), _cfg(heads=5), N)
    with pytest.raises(ValueError, match="obs_pos"):
        dit.init(jax.random.PRNGKey(0), _cfg(obs_pos="rotary"), N)


def test_layers_initialised_in_one_vmapped_trace_equal_one_by_one():
    # nn.init_each is a compile-time saving only: each layer's params are exactly those of its own key
    from ditjax import nn, vision
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    for init_fn in (lambda k: dit_decoder.block_init(k, "adaln_nonzero", D, 64),
                    lambda k: dit_decoder.block_init(k, "cross_attn", D, 64),
                    lambda k: dit_decoder.post_norm_block_init(k, D, 64),
                    lambda k: vision.tokenizer_init(k, "resnet18_gn", image_size=(32, 32))):
        together, alone = nn.init_each(init_fn, keys), [init_fn(k) for k in keys]
        assert len(together) == 3
        for a, b in zip(together, alone):
            assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
            assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
    first = dit.init(jax.random.PRNGKey(0), CFG, N)["decoder"]        # the layers still differ from each other
    assert not np.array_equal(first[0]["self_attn"]["q"]["w"], first[1]["self_attn"]["q"]["w"])


@pytest.mark.parametrize("mode", ["threefry", "hash"])
def test_dropout_masks_keep_their_rate_and_are_independent(mode, monkeypatch):
    """Either source of keep masks: P(keep) = 1 - rate, no correlation between neighbouring elements or
    between two keys, kept values scaled by 1 / (1 - rate), the same mask for the same key and under vmap."""
    from ditjax import nn
    monkeypatch.setattr(nn, "DROPOUT_BITS", mode)
    p, n = 0.9, 512
    x = jnp.ones((n, n))
    drop = jax.jit(lambda k, x: nn.dropout(x, 1 - p, key=k, train=True))
    out = np.asarray(drop(jax.random.PRNGKey(0), x))
    m = out > 0
    sigma = np.sqrt(p * (1 - p) / m.size)
    assert abs(m.mean() - p) < 5 * sigma
    assert np.allclose(out[m], 1 / p)
    for pair in ((m[:, 1:], m[:, :-1]), (m[1:], m[:-1])):       # along a row and along a column
        assert abs((pair[0] & pair[1]).mean() - p * p) < 5 * np.sqrt(p * p * (1 - p * p) / pair[0].size)
    other = np.asarray(drop(jax.random.PRNGKey(1), x)) > 0
    assert abs((m & other).mean() - p * p) < 5 * np.sqrt(p * p * (1 - p * p) / m.size)
    assert np.array_equal(m, np.asarray(drop(jax.random.PRNGKey(0), x)) > 0)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    batched = np.asarray(jax.vmap(drop)(keys, jnp.ones((2, 16, 16))))
    for i in range(2):
        assert np.array_equal(batched[i], np.asarray(drop(keys[i], jnp.ones((16, 16)))))
    # the gradient flows through the forward's mask exactly (the hash form recomputes it in the backward)
    w = jax.random.normal(jax.random.PRNGKey(4), (n, n))
    g = jax.jit(jax.grad(lambda x, k: jnp.sum(nn.dropout(x, 1 - p, key=k, train=True) * w)))(x, jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(g), np.where(m, np.asarray(w) / p, 0.0), rtol=1e-6)


def test_hash_bits_are_balanced_and_depend_on_both_key_words():
    from ditjax import nn
    bits = np.asarray(nn.hash_bits(jax.random.PRNGKey(5), (1 << 16,)))
    ones = np.unpackbits(bits.view(np.uint8)).reshape(-1, 32).mean(0)  # each of the 32 bit positions
    assert np.all(np.abs(ones - 0.5) < 5 * np.sqrt(0.25 / bits.size))
    assert len(np.unique(bits)) > 0.99 * bits.size
    k = np.asarray(jax.random.PRNGKey(5))
    for flipped in (k ^ np.array([1, 0], np.uint32), k ^ np.array([0, 1], np.uint32)):
        other = np.asarray(nn.hash_bits(jnp.asarray(flipped), (1 << 16,)))
        # one flipped key bit changes about half of the output bits
        assert abs(np.unpackbits((bits ^ other).view(np.uint8)).mean() - 0.5) < 0.01
    assert np.array_equal(np.asarray(nn.hash_bits(jax.random.key(5), (8,))),
                          np.asarray(nn.hash_bits(jax.random.PRNGKey(5), (8,))))  # typed and raw keys alike
    with pytest.raises(ValueError, match="one key is needed"):
        nn.hash_bits(jax.random.split(jax.random.PRNGKey(5), 3), (8,))        # a batch of keys, not vmapped


def test_an_unknown_dropout_source_is_refused(monkeypatch):
    from ditjax import nn
    monkeypatch.setattr(nn, "DROPOUT_BITS", "philox")
    with pytest.raises(ValueError, match="DROPOUT_BITS must be 'threefry' or 'hash'"):
        nn.dropout(jnp.ones(3), 0.5, key=jax.random.PRNGKey(0), train=True)
