"""Training attention with dropout as Pallas kernels (Pallas' interpreter on the CPU): the same function, the
same masks and the same gradients as nn.attention's XLA path, across padded and multi-block shapes."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ditjax import dit, flash_attention, nn
from ditjax.policy import PolicyConfig

D, HEADS = 32, 2   # head width 16: the kernels' smallest


def _xla(q, k, v, key, rate):
    """nn.attention's einsum path after its projections, on [B, T, D] q/k/v (hash masks)."""
    return nn.einsum_attention(q, k, v, heads=HEADS, dropout_rate=rate, key=key, train=rate > 0)


def _qkv(b, t, s, seed=0, dtype=jnp.float32):
    ks = jax.random.split(jax.random.PRNGKey(seed), 4)
    q, k, v, w = (jax.random.normal(kk, (b, n, D)).astype(dtype) for kk, n in zip(ks, (t, s, s, t)))
    return q, k, v, w


def _value_and_grads(attn, q, k, v, w):
    loss = lambda q, k, v: (attn(q, k, v).astype(jnp.float32) * w).sum()  # noqa: E731
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(q, k, v)


CASES = [(t, s, block, tile, rate, pad, "pow2") for t, s, block, tile in [(10, 20, 64, 8192),  # one block, padded
                                                                           (37, 45, 16, 256)]  # several blocks
         for rate, pad in [(0.0, False), (0.3, False), (0.3, True)]]
CASES += [(37, 45, 16, 256, rate, pad, "blocks") for rate, pad in [(0.0, False), (0.3, False), (0.3, True)]]
CASES += [(10, 70, 16, 256, 0.3, False, "blocks")]   # cross-attention shapes: 1 row block, 5 key blocks


@pytest.mark.parametrize("t, s, block, score_tile, rate, pad, tiles", CASES)
def test_kernels_match_the_xla_path_with_the_same_masks(t, s, block, score_tile, rate, pad, tiles, monkeypatch):
    """Masked loads from the unpadded arrays, and plain loads from XLA-padded ones (PAD_TOKENS); tiles padded
    to powers of two, and ceil(n / block) blocks with the online-softmax forward."""
    monkeypatch.setattr(flash_attention, "TILES", tiles)
    monkeypatch.setattr(flash_attention, "PAD_TOKENS", pad)
    monkeypatch.setattr(flash_attention, "BLOCK", block)
    monkeypatch.setattr(flash_attention, "SCORE_TILE", score_tile)
    q, k, v, w = _qkv(2, t, s)
    key = jax.random.PRNGKey(7)
    out = flash_attention.dropout_attention(q, k, v, heads=HEADS, rate=rate, key=key)
    ref = _xla(q, k, v, key, rate)
    assert out.shape == (2, t, D)
    # a mask that differs in one element moves that row's output by O(1), far above f32 rounding
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=2e-6)
    (l1, g1), (l2, g2) = (_value_and_grads(lambda *a, f=f: f(*a, key, rate), q, k, v, w)
                          for f in (lambda q, k, v, key, rate: flash_attention.dropout_attention(
                              q, k, v, heads=HEADS, rate=rate, key=key), _xla))
    np.testing.assert_allclose(float(l1), float(l2), rtol=1e-5)
    for a, b in zip(g1, g2):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=5e-6)


def test_dropout_depends_on_the_key_and_keeps_its_rate():
    q, k, v, _ = _qkv(2, 12, 12)
    v = jnp.ones_like(v)  # every output element is then sum_j keep_ij * p_ij / (1 - rate): 1 in expectation
    run = jax.jit(lambda key: flash_attention.dropout_attention(q, k, v, heads=HEADS, rate=0.5, key=key))
    a, b = run(jax.random.PRNGKey(1)), run(jax.random.PRNGKey(2))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(run(jax.random.PRNGKey(1))))  # a pure function
    assert not np.allclose(np.asarray(a), np.asarray(b))
    typed = run(jax.random.wrap_key_data(jax.random.PRNGKey(1)))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(typed))  # typed and raw keys alike
    # keeping half the probabilities at twice their weight: the mean over 2 x 12 x 32 outputs stays near 1
    assert abs(float(a.mean()) - 1.0) < 0.1 and float(a.std()) > 0.1


def test_bf16_inputs_stay_close_to_the_f32_function():
    q, k, v, w = _qkv(2, 20, 20)
    key = jax.random.PRNGKey(3)
    attn = lambda q, k, v: flash_attention.dropout_attention(q, k, v, heads=HEADS, rate=0.1, key=key)  # noqa: E731
    _, g32 = _value_and_grads(attn, q, k, v, w)
    out16 = attn(q.astype(jnp.bfloat16), k.astype(jnp.bfloat16), v.astype(jnp.bfloat16))
    assert out16.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(out16, np.float32), np.asarray(attn(q, k, v)), atol=0.05)
    _, g16 = _value_and_grads(attn, *(x.astype(jnp.bfloat16) for x in (q, k, v)), w)
    for a, b in zip(g16, g32):
        assert a.dtype == jnp.bfloat16
        np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b), atol=0.05 * float(jnp.abs(b).max()))


def test_the_noise_net_trains_the_same_on_either_attention(monkeypatch):
    """dit.encode / decode in train mode: TRAIN_ATTENTION = "pallas" gives the "xla" loss and gradients."""
    cfg = PolicyConfig(cameras=("cam",), d_model=D, heads=HEADS, ffn_dim=64, enc_layers=1, dec_layers=1,
                       time_dim=16, action_dim=3, chunk=6, dropout=0.2)
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(0), 4)
    params = dit.init(k1, cfg, 5)
    params = jax.tree_util.tree_map(lambda x: x + 0.1 * jax.random.normal(k4, x.shape), params)  # open the gates
    tokens, noisy = jax.random.normal(k2, (2, 5, D)), jax.random.normal(k3, (2, cfg.chunk, cfg.action_dim))
    t = jnp.array([3, 50])

    def loss(p):
        enc = dit.encode(p, tokens, cfg, key=jax.random.PRNGKey(9), train=True)
        return jnp.square(dit.decode(p, noisy, t, enc, cfg, key=jax.random.PRNGKey(10), train=True)).mean()
    results = {}
    for mode in ("xla", "pallas"):
        monkeypatch.setattr(nn, "TRAIN_ATTENTION", mode)
        results[mode] = jax.jit(jax.value_and_grad(loss))(params)
    np.testing.assert_allclose(float(results["pallas"][0]), float(results["xla"][0]), rtol=1e-5)
    flat_x, flat_p = (jax.tree_util.tree_leaves(results[m][1]) for m in ("xla", "pallas"))
    for a, b in zip(flat_p, flat_x):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    # and the kernels did run: their custom call is in the "pallas" program only
    monkeypatch.setattr(nn, "TRAIN_ATTENTION", "pallas")
    assert "pallas_call" in str(jax.make_jaxpr(loss)(params))


def test_bad_input_is_refused(monkeypatch):
    q, k, v, _ = _qkv(1, 4, 4)
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="head width 8 is not a power of two"):
        flash_attention.dropout_attention(q, k, v, heads=4, rate=0.1, key=key)
    with pytest.raises(ValueError, match="rate must be in"):
        flash_attention.dropout_attention(q, k, v, heads=HEADS, rate=1.0, key=key)
    with pytest.raises(ValueError, match="expected q"):
        flash_attention.dropout_attention(q[0], k, v, heads=HEADS, rate=0.1, key=key)
    with pytest.raises(ValueError, match="one key is needed"):
        flash_attention.dropout_attention(q, k, v, heads=HEADS, rate=0.1, key=jax.random.split(key, 2))
    packed = jnp.concatenate([q, k, v], axis=-1)
    with pytest.raises(ValueError, match="must hold exactly"):   # a block of the array left out
        flash_attention.dropout_attention_packed((packed,), ((0, 0), (0, 1), (0, 1)), heads=HEADS, rate=0.1, key=key)
    with pytest.raises(ValueError, match="layout must name an array"):
        flash_attention.dropout_attention_packed((packed,), ((0, 0), (0, 1), (1, 0)), heads=HEADS, rate=0.1, key=key)
    monkeypatch.setattr(flash_attention, "TILES", "square")
    with pytest.raises(ValueError, match="TILES must be 'pow2' or 'blocks'"):
        flash_attention.dropout_attention(q, k, v, heads=HEADS, rate=0.1, key=key)
    monkeypatch.setattr(flash_attention, "TILES", "pow2")
    monkeypatch.setattr(nn, "TRAIN_ATTENTION", "flash")
    params = nn.attention_init(key, D)
    with pytest.raises(ValueError, match="TRAIN_ATTENTION must be 'auto', 'xla' or 'pallas'"):
        nn.attention(params, q, heads=HEADS, dropout_rate=0.1, key=key, train=True)


def test_attention_keeps_the_xla_path_where_the_kernels_do_not_apply(monkeypatch):
    monkeypatch.setattr(nn, "TRAIN_ATTENTION", "pallas")
    key = jax.random.PRNGKey(0)
    params = nn.attention_init(key, D)
    x = jax.random.normal(key, (2, 6, D))
    mask = jnp.tri(6, dtype=bool)
    for kw in (dict(heads=4), dict(heads=HEADS, mask=mask)):  # head width 8; an attention mask
        jaxpr = str(jax.make_jaxpr(lambda x: nn.attention(params, x, dropout_rate=0.1, key=key, train=True,
                                                          **kw))(x))
        assert "pallas_call" not in jaxpr
    monkeypatch.setattr(flash_attention, "MAX_KEYS", 4)   # more keys than the forward kernel holds
    assert "pallas_call" not in str(jax.make_jaxpr(
        lambda x: nn.attention(params, x, heads=HEADS, dropout_rate=0.1, key=key, train=True))(x))
    with pytest.raises(ValueError, match="more than the forward kernel holds"):
        flash_attention.dropout_attention(x, x, x, heads=HEADS, rate=0.1, key=key)
    monkeypatch.setattr(flash_attention, "MAX_KEYS", 256)
    monkeypatch.setattr(nn, "DROPOUT_BITS", "threefry")  # other masks than the kernels draw
    assert "pallas_call" not in str(jax.make_jaxpr(
        lambda x: nn.attention(params, x, heads=HEADS, dropout_rate=0.1, key=key, train=True))(x))
    monkeypatch.setattr(nn, "DROPOUT_BITS", "hash")
    assert "pallas_call" in str(jax.make_jaxpr(
        lambda x: nn.attention(params, x, heads=HEADS, dropout_rate=0.1, key=key, train=True))(x))


def test_vmap_over_seeds_gives_each_seed_its_own_masks():
    """Stacked training seeds (vmap over keys and inputs): each instance equals its own unbatched call."""
    q, k, v, _ = _qkv(2, 9, 9)
    keys = jax.random.split(jax.random.PRNGKey(4), 3)
    qs = jnp.stack([q, 2 * q, -q])
    attn = lambda q, key: flash_attention.dropout_attention(q, k, v, heads=HEADS, rate=0.3, key=key)  # noqa: E731
    batched = jax.jit(jax.vmap(attn))(qs, keys)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(_xla(qs[i], k, v, keys[i], 0.3)), atol=2e-6)
    grads = jax.jit(jax.vmap(jax.grad(lambda q, key: attn(q, key).sum())))(qs, keys)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(grads[i]), np.asarray(
            jax.grad(lambda q: _xla(q, k, v, keys[i], 0.3).sum())(qs[i])), atol=5e-6)


def test_packed_sliced_and_separate_projections_give_one_attention(monkeypatch):
    """Self-attention and positions on queries and keys only: outputs and gradients (parameters and input)."""
    monkeypatch.setattr(nn, "TRAIN_ATTENTION", "pallas")
    key = jax.random.PRNGKey(2)
    params = nn.attention_init(key, D)
    x = jax.random.normal(key, (2, 7, D))
    pos = jax.random.normal(jax.random.PRNGKey(3), (7, D))

    def loss(p, x):
        a = nn.attention(p, x, heads=HEADS, dropout_rate=0.2, key=key, train=True)
        b = nn.attention(p, x + pos, x + pos, x, heads=HEADS, dropout_rate=0.2, key=key, train=True)
        return jnp.sum(a * jnp.sin(a)) + jnp.sum(b * jnp.cos(b)), (a, b)
    results = []
    for how in ("packed", "sliced", "separate"):
        monkeypatch.setattr(nn, "FLASH_QKV", how)
        results.append(jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(params, x))
    monkeypatch.setattr(nn, "FLASH_QKV", "fused")
    with pytest.raises(ValueError, match="FLASH_QKV must be"):
        loss(params, x)
    for other in results[1:]:
        for a, b in zip(jax.tree_util.tree_leaves(results[0]), jax.tree_util.tree_leaves(other)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-5)


def test_auto_takes_the_kernels_on_cuda_only(monkeypatch):
    """The default, "auto": XLA's path on this CPU (the kernels would run in Pallas' interpreter), the kernels
    for bf16 where nn.cudnn_attention_available says a CUDA GPU of compute capability 8.0+ runs."""
    assert nn.TRAIN_ATTENTION == "auto"
    key = jax.random.PRNGKey(0)
    params = nn.attention_init(key, D)
    x = jax.random.normal(key, (2, 6, D))

    def jaxpr():
        return str(jax.make_jaxpr(lambda x: nn.attention(params, x, heads=HEADS, dropout_rate=0.1, key=key,
                                                         train=True))(x))
    if not nn.cudnn_attention_available():
        assert "pallas_call" not in jaxpr()
    monkeypatch.setattr(nn, "cudnn_attention_available", lambda: True)
    assert "pallas_call" not in jaxpr()            # f32: the einsum path (the measured kernels are bf16)
    x = x.astype(jnp.bfloat16)
    assert "pallas_call" in jaxpr()
