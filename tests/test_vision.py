"""Image tokenizers: token shapes, parameter counts, FiLM behaviour, jit/eager and bf16/f32 agreement, errors."""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ditjax import nn, vision

H, W = 64, 96      # small non-square images: 2 x 3 = 6 tokens, keeps CPU compile and run time low
B = 2
GOAL_DIM = 8

# One jitted function shared by every test (kind and dtype are static), so each (kind, dtype, shape) compiles once.
apply_jit = jax.jit(vision.tokenizer_apply, static_argnums=(2,), static_argnames=("dtype", "inference"))
# Init under jit too: eagerly, every distinct weight shape would compile its own random kernel.
init_jit = jax.jit(vision.tokenizer_init, static_argnums=(1,), static_argnames=("image_size", "goal_dim"))


def _images(seed=0, b=B, h=H, w=W):
    return jnp.asarray(np.random.default_rng(seed).integers(0, 256, (b, h, w, 3), dtype=np.uint8))


def _goal_dim(kind):
    return GOAL_DIM if kind == "resnet26_film" else None


@pytest.fixture(scope="module")
def params():
    keys = jax.random.split(jax.random.PRNGKey(0), len(vision.TOKENIZERS))
    return {kind: init_jit(k, kind, image_size=(H, W), goal_dim=_goal_dim(kind))
            for k, kind in zip(keys, vision.TOKENIZERS)}


@pytest.fixture(scope="module")
def goal():
    return jax.random.normal(jax.random.PRNGKey(1), (B, GOAL_DIM))


def _goal_for(kind, goal):
    return goal if kind == "resnet26_film" else None


# ----------------------------------------------------------------------------------------------- shapes

def test_token_shape_table():
    assert vision.token_shape("resnet18_gn", (224, 224)) == (49, 512)
    assert vision.token_shape("resnet26_film", 224) == (49, 2048)
    assert vision.token_shape("conv_stem", (224, 224)) == (49, 512)
    assert vision.token_shape("resnet18_gn", (64, 96)) == (6, 512)
    assert vision.token_shape("conv_stem", (128, 256)) == (32, 512)


@pytest.mark.parametrize("kind", vision.TOKENIZERS)
def test_apply_shape_matches_token_shape(kind, params, goal):
    tokens = apply_jit(params[kind], _images(), kind, goal_BG=_goal_for(kind, goal))
    n, c = vision.token_shape(kind, (H, W))
    assert tokens.shape == (B, n, c) and tokens.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(tokens)))
    # GroupNorm before the last ReLU (or the patch embedding) keeps activations O(1): not collapsed, not exploding
    assert 0.05 < float(jnp.std(tokens)) < 20.0


def test_resnet18_at_224_gives_49_tokens(params):
    start = time.perf_counter()
    tokens = apply_jit(params["resnet18_gn"], _images(b=1, h=224, w=224), "resnet18_gn").block_until_ready()
    assert tokens.shape == (1, 49, 512)
    assert bool(jnp.all(jnp.isfinite(tokens)))
    assert time.perf_counter() - start < 20.0


def test_resnet18_param_count_and_torchvision_names(params):
    # torchvision resnet18 has 11,689,512 params; fc is 512 * 1000 + 1000 = 513,000, leaving 11,176,512.
    # By hand: conv1 7*7*3*64 = 9,408 + bn1 128
    #   layer1: 4 convs 3*3*64*64 = 147,456 + 4 norms * 128 = 512                      -> 147,968
    #   layer2: 3*3*64*128 + 3 * 3*3*128*128 = 516,096, downsample 64*128 = 8,192, 5 norms * 256 -> 525,568
    #   layer3: 3*3*128*256 + 3 * 3*3*256*256 = 2,064,384, ds 32,768, 5 * 512           -> 2,099,712
    #   layer4: 3*3*256*512 + 3 * 3*3*512*512 = 8,257,536, ds 131,072, 5 * 1024         -> 8,393,728
    #   total 9,408 + 128 + 147,968 + 525,568 + 2,099,712 + 8,393,728 = 11,176,512.
    # GroupNorm's affine params have the same count as BatchNorm's (running stats are buffers, not params).
    p = params["resnet18_gn"]
    assert nn.count_params(p) == 11_176_512
    assert sorted(p) == ["bn1", "conv1", "layer1", "layer2", "layer3", "layer4"]
    assert p["conv1"]["w"].shape == (7, 7, 3, 64) and "b" not in p["conv1"]
    for i in range(1, 5):
        blocks = p[f"layer{i}"]
        assert len(blocks) == 2
        assert ("downsample" in blocks[0]) == (i > 1) and "downsample" not in blocks[1]
        assert set(blocks[1]) == {"conv1", "bn1", "conv2", "bn2"}
    assert p["layer2"][0]["downsample"]["conv"]["w"].shape == (1, 1, 64, 128)
    assert float(p["layer4"][1]["bn2"]["scale"].min()) == 1.0  # torchvision's zero_init_residual is off


def test_other_param_counts(params):
    # conv_stem: 3*3*3*32 + 3*3*32*96 + 3*3*96*192 + 4*4*192*512 (+512 bias) + GroupNorm affines 2*(32+96+192)
    assert nn.count_params(params["conv_stem"]) == 864 + 27_648 + 165_888 + 1_572_864 + 512 + 640 == 1_768_416
    # resnet26_film FiLM: scale and shift projections (G*C + C each) after stages 2, 3, 4 (C = 512, 1024, 2048)
    film = nn.count_params(params["resnet26_film"]["film"])
    assert film == 2 * (GOAL_DIM + 1) * (512 + 1024 + 2048)
    assert nn.count_params(params["resnet26_film"]) - film == 13_946_176


# ----------------------------------------------------------------------------------------------- transforms

@pytest.mark.parametrize("kind", vision.TOKENIZERS)
def test_jit_matches_eager(kind, params, goal):
    images, g = _images(seed=3), _goal_for(kind, goal)
    eager = vision.tokenizer_apply(params[kind], images, kind, goal_BG=g)
    jitted = apply_jit(params[kind], images, kind, goal_BG=g)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("kind", vision.TOKENIZERS)
def test_bf16_close_to_f32(kind, params, goal):
    images, g = _images(seed=4), _goal_for(kind, goal)
    ref = apply_jit(params[kind], images, kind, goal_BG=g)
    low = apply_jit(params[kind], images, kind, goal_BG=g, dtype=jnp.bfloat16)
    assert low.dtype == jnp.bfloat16
    rel = float(jnp.linalg.norm(low.astype(jnp.float32) - ref) / jnp.linalg.norm(ref))
    assert rel < 0.05, f"{kind}: bf16 relative error {rel:.3f}"


def test_grad_is_finite_and_reaches_the_stem(params):
    images = _images(seed=5, b=1, h=64, w=64)

    def loss(p):
        return jnp.mean(jnp.square(vision.tokenizer_apply(p, images, "resnet18_gn")))

    grads = jax.jit(jax.grad(loss))(params["resnet18_gn"])
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
    assert float(jnp.abs(grads["conv1"]["w"]).max()) > 0.0
    assert float(jnp.abs(grads["layer1"][0]["bn1"]["scale"]).max()) > 0.0


@pytest.mark.parametrize("kind", ["resnet18_gn", "resnet26_film"])
def test_tokenizer_gradients_with_the_custom_group_norm_backward(params, goal, kind, monkeypatch):
    """A whole tokenizer, vmapped over two cameras' stacked weights as the policy runs it at batch 1: the
    hand-written GroupNorm backward (ReLU fused) gives autodiff's gradients to every weight."""
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, x * 0.9]), params[kind])
    images = jnp.stack([_images(seed=6, b=2, h=32, w=32), _images(seed=7, b=2, h=32, w=32)])
    g = _goal_for(kind, goal)

    def grads(impl):
        monkeypatch.setattr(nn, "GROUP_NORM_GRADIENT", impl)

        def loss(p):
            tok = jax.vmap(lambda q, im: vision.tokenizer_apply(q, im, kind, goal_BG=g))(p, images)
            return jnp.mean(jnp.square(tok))
        return jax.jit(jax.grad(loss))(stacked)
    want, got = grads("autodiff"), grads("custom_vjp")
    for path, w in jax.tree_util.tree_leaves_with_path(want):
        gv = got
        for k in path:
            gv = gv[k.key if hasattr(k, "key") else k.idx]
        scale = float(jnp.abs(w).max()) + 1e-12
        err = float(jnp.abs(gv - w).max()) / scale
        assert err < 1e-3, f"{kind} {jax.tree_util.keystr(path)}: relative gradient error {err:.2e}"


def test_vmap_over_stacked_params_matches_loop():
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    stack = [init_jit(k, "conv_stem", image_size=(H, W)) for k in keys]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *stack)
    images = _images(seed=6)
    batched = jax.jit(jax.vmap(lambda p: vision.tokenizer_apply(p, images, "conv_stem")))(stacked)
    for i, p in enumerate(stack):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(apply_jit(p, images, "conv_stem")),
                                   rtol=1e-5, atol=1e-5)
    assert float(jnp.abs(batched[0] - batched[1]).max()) > 1e-3  # different seeds, different tokens


# ----------------------------------------------------------------------------------------------- FiLM

def _randomise_film(p, key):
    film = jax.tree_util.tree_map(lambda x: 0.1 * jax.random.normal(key, x.shape), p["film"])
    return {**p, "film": film}


@pytest.mark.parametrize("kind", ["resnet26_film", "conv_stem"])
def test_film_is_identity_at_init_and_conditions_when_trained(kind, params, goal):
    if kind == "resnet26_film":
        p = params[kind]
    else:  # the fixture's stem plus the FiLM layer tokenizer_init adds for a goal_dim
        p = {**params[kind], "film": {"embed": nn.film_init(None, GOAL_DIM, 512)}}
        assert jax.tree_util.tree_structure(p) == jax.tree_util.tree_structure(
            jax.eval_shape(lambda: vision.tokenizer_init(jax.random.PRNGKey(2), kind, image_size=64, goal_dim=GOAL_DIM)))
    images, other_goal = _images(seed=8), -2.0 * goal
    out_a = apply_jit(p, images, kind, goal_BG=goal)
    out_b = apply_jit(p, images, kind, goal_BG=other_goal)
    np.testing.assert_array_equal(np.asarray(out_a), np.asarray(out_b))  # zero projections ignore the goal
    if kind == "conv_stem":  # ... and equal the unconditioned stem with the same weights
        np.testing.assert_array_equal(np.asarray(out_a), np.asarray(apply_jit(params[kind], images, kind)))
    q = _randomise_film(p, jax.random.PRNGKey(3))
    out_qa = apply_jit(q, images, kind, goal_BG=goal)
    out_qb = apply_jit(q, images, kind, goal_BG=other_goal)
    scale = float(jnp.abs(out_a).mean())
    assert float(jnp.abs(out_qa - out_a).mean()) > 1e-2 * scale
    assert float(jnp.abs(out_qa - out_qb).mean()) > 1e-2 * scale


# ----------------------------------------------------------------------------------------------- errors

@pytest.mark.parametrize("size", [200, (224, 100), (0, 64), (-32, 64), (64, 48)])
def test_bad_image_size_raises(size):
    bad = size if isinstance(size, int) else [s for s in size if s <= 0 or s % 32][0]
    with pytest.raises(ValueError, match=rf"{bad}.*multiples of 32"):
        vision.token_shape("resnet18_gn", size)
    with pytest.raises(ValueError, match="multiples of 32"):
        vision.tokenizer_init(jax.random.PRNGKey(0), "conv_stem", image_size=size)


def test_unknown_kind_and_malformed_size_raise():
    with pytest.raises(ValueError, match="unknown image tokenizer 'vit'"):
        vision.token_shape("vit", 224)
    with pytest.raises(ValueError, match="image_size must be"):
        vision.token_shape("resnet18_gn", (224, 224, 3))


def test_bad_images_raise(params):
    p = params["resnet18_gn"]
    with pytest.raises(ValueError, match="must be uint8"):
        vision.tokenizer_apply(p, jnp.zeros((1, 64, 64, 3), jnp.float32), "resnet18_gn")
    with pytest.raises(ValueError, match=r"\[B, H, W, 3\]"):
        vision.tokenizer_apply(p, jnp.zeros((1, 64, 64, 4), jnp.uint8), "resnet18_gn")
    with pytest.raises(ValueError, match=r"\[B, H, W, 3\]"):
        vision.tokenizer_apply(p, jnp.zeros((64, 64, 3), jnp.uint8), "resnet18_gn")
    with pytest.raises(ValueError, match="80.*multiples of 32"):
        vision.tokenizer_apply(p, jnp.zeros((1, 80, 64, 3), jnp.uint8), "resnet18_gn")
    with pytest.raises(ValueError, match="floating"):
        vision.tokenizer_apply(p, jnp.zeros((1, 64, 64, 3), jnp.uint8), "resnet18_gn", dtype=jnp.int32)


def test_goal_errors(params, goal):
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="pass goal_dim"):
        vision.tokenizer_init(key, "resnet26_film", image_size=64)
    with pytest.raises(ValueError, match="resnet18_gn has no FiLM"):
        vision.tokenizer_init(key, "resnet18_gn", image_size=64, goal_dim=8)
    images = _images(h=64, w=64)
    with pytest.raises(ValueError, match=rf"pass goal_BG of shape \[B, {GOAL_DIM}\]"):
        vision.tokenizer_apply(params["resnet26_film"], images, "resnet26_film")
    with pytest.raises(ValueError, match="goal_BG must have shape"):
        vision.tokenizer_apply(params["resnet26_film"], images, "resnet26_film", goal_BG=goal[:, :3])
    with pytest.raises(ValueError, match="no FiLM layers"):
        vision.tokenizer_apply(params["resnet18_gn"], images, "resnet18_gn", goal_BG=goal)


# ----------------------------------------------------------------------------------------------- PyTorch parity

def _torch_resnet18_gn(torch):
    """torchvision's resnet18 layout (BasicBlock, [2, 2, 2, 2]) with norm_layer = GroupNorm(16, C), no avgpool/fc,
    as dit-policy builds it; written out here because torchvision is not installable next to the CPU torch."""
    tnn = torch.nn

    def norm(c):
        return tnn.GroupNorm(16, c)

    class BasicBlock(tnn.Module):
        def __init__(self, c_in, c_out, stride):
            super().__init__()
            self.conv1 = tnn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
            self.bn1 = norm(c_out)
            self.conv2 = tnn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
            self.bn2 = norm(c_out)
            self.downsample = None
            if stride != 1 or c_in != c_out:
                self.downsample = tnn.Sequential(tnn.Conv2d(c_in, c_out, 1, stride, bias=False), norm(c_out))

        def forward(self, x):
            out = torch.relu(self.bn1(self.conv1(x)))
            out = self.bn2(self.conv2(out))
            return torch.relu(out + (x if self.downsample is None else self.downsample(x)))

    class ResNet18(tnn.Module):
        def __init__(self):
            super().__init__()
            self.conv1 = tnn.Conv2d(3, 64, 7, 2, 3, bias=False)
            self.bn1 = norm(64)
            self.maxpool = tnn.MaxPool2d(3, 2, 1)
            chans = [64, 64, 128, 256, 512]
            for i in range(4):
                stride = 1 if i == 0 else 2
                setattr(self, f"layer{i + 1}", tnn.Sequential(BasicBlock(chans[i], chans[i + 1], stride),
                                                              BasicBlock(chans[i + 1], chans[i + 1], 1)))

        def forward(self, x):  # dit-policy ResNet.forward with avg_pool=False: [B, 512, h, w] -> [B, h*w, 512]
            x = self.maxpool(torch.relu(self.bn1(self.conv1(x))))
            x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
            return x.reshape(x.shape[0], 512, -1).transpose(1, 2)

    return ResNet18()


def _torch_key_to_path(key):
    """torchvision state_dict key -> our params path: 'layer2.0.downsample.1.weight' -> layer2/0/downsample/norm/scale."""
    parts = key.split(".")
    path = []
    for i, part in enumerate(parts):
        if part.isdigit() and parts[i - 1] == "downsample":
            path.append({"0": "conv", "1": "norm"}[part])
        elif part.isdigit():
            path.append(int(part))
        else:
            path.append(part)
    leaf = path.pop()
    is_conv = path[-1] in ("conv1", "conv2", "conv") and leaf == "weight"
    path.append("w" if is_conv else {"weight": "scale", "bias": "bias"}[leaf])
    return path, is_conv


def test_resnet18_matches_pytorch_groupnorm_resnet():
    torch = pytest.importorskip("torch", reason="PyTorch not installed (use /work/venv-torch for the parity check)")
    torch.manual_seed(0)
    model = _torch_resnet18_gn(torch).eval()
    with torch.no_grad():  # non-trivial norm affines, so a swapped scale/bias would show
        for m in model.modules():
            if isinstance(m, torch.nn.GroupNorm):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    state = model.state_dict()

    params = init_jit(jax.random.PRNGKey(0), "resnet18_gn", image_size=(H, W))
    leaves = {}
    for key, value in state.items():  # every torch key maps to exactly one of our leaves
        path, is_conv = _torch_key_to_path(key)
        array = value.numpy().transpose(2, 3, 1, 0) if is_conv else value.numpy()  # OIHW -> HWIO
        node = params
        for part in path[:-1]:
            node = node[part]
        assert node[path[-1]].shape == array.shape, key
        node[path[-1]] = jnp.asarray(array)
        leaves[tuple(path)] = key
    assert len(leaves) == len(jax.tree_util.tree_leaves(params)) == len(state)

    images = _images(seed=9)
    mean = torch.tensor(vision.IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(vision.IMAGENET_STD).view(1, 3, 1, 1)
    x = (torch.from_numpy(np.array(images)).permute(0, 3, 1, 2).float() / 255.0 - mean) / std
    with torch.no_grad():
        want = model(x).numpy()
    got = np.asarray(apply_jit(params, images, "resnet18_gn"))
    assert got.shape == want.shape == (B, 6, 512)
    err = float(np.abs(got - want).max())
    print(f"resnet18_gn vs PyTorch: max abs error {err:.2e} (output std {want.std():.3f})")
    assert err < 1e-3 * max(1.0, float(np.abs(want).max()))


# ----------------------------------------------------------------------------------------------- group norm

def _group_norm_two_pass(scale, bias, x, groups, eps):
    """The textbook definition in float64 numpy: centred variance over (H, W, channels of the group)."""
    n, h, w, c = x.shape
    xg = np.asarray(x, np.float64).reshape(n, h, w, groups, c // groups)
    mean = xg.mean(axis=(1, 2, 4), keepdims=True)
    var = np.square(xg - mean).mean(axis=(1, 2, 4), keepdims=True)
    y = ((xg - mean) / np.sqrt(var + eps)).reshape(n, h, w, c)
    return y * np.asarray(scale) + np.asarray(bias)


@pytest.mark.parametrize("offset", [0.0, 20.0])  # 20: mean 40 std, where one-pass statistics could cancel
def test_group_norm_matches_the_two_pass_definition(offset):
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(2, 5, 3, 32)) * 0.5 + offset).astype(np.float32)
    p = {"scale": jnp.asarray(rng.normal(size=32), jnp.float32), "bias": jnp.asarray(rng.normal(size=32),
                                                                                    jnp.float32)}
    want = _group_norm_two_pass(p["scale"], p["bias"], x, 8, 1e-5)
    got = jax.jit(lambda p, x: nn.group_norm(p, x, groups=8))(p, jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-4 if offset else 2e-5)
    # each (sample, group) is normalised: unit variance, zero mean before the affine part
    plain = np.asarray(nn.group_norm(nn.group_norm_init(32), jnp.asarray(x), groups=8)).reshape(2, 15, 8, 4)
    np.testing.assert_allclose(plain.mean(axis=(1, 3)), 0, atol=2e-4)
    np.testing.assert_allclose(plain.std(axis=(1, 3)), 1, atol=2e-3)


def test_group_norm_gradient_and_dtype():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(2, 4, 4, 16)), jnp.float32)
    p = {"scale": jnp.asarray(rng.normal(size=16), jnp.float32), "bias": jnp.zeros(16, jnp.float32)}
    w = jnp.asarray(rng.normal(size=x.shape), jnp.float32)

    def two_pass(x):  # the same definition in jnp, differentiated by JAX
        xg = x.reshape(2, 4, 4, 4, 4)
        m = xg.mean(axis=(1, 2, 4), keepdims=True)
        v = jnp.square(xg - m).mean(axis=(1, 2, 4), keepdims=True)
        return ((xg - m) / jnp.sqrt(v + 1e-5)).reshape(x.shape) * p["scale"] + p["bias"]
    g_want = jax.grad(lambda x: jnp.sum(two_pass(x) * w))(x)
    g_got = jax.grad(lambda x: jnp.sum(nn.group_norm(p, x, groups=4) * w))(x)
    np.testing.assert_allclose(np.asarray(g_got), np.asarray(g_want), atol=1e-4)
    assert nn.group_norm(p, x.astype(jnp.bfloat16), groups=4).dtype == jnp.bfloat16
    with pytest.raises(ValueError, match="cannot be split"):
        nn.group_norm(p, x, groups=3)


@pytest.mark.parametrize("offset,fused_relu", [(0.0, False), (20.0, False), (0.0, True)])
def test_group_norm_custom_vjp_matches_autodiff(offset, fused_relu, monkeypatch):
    """The hand-written backward gives autodiff's gradients for x, scale and bias (f32 and bf16 inputs, a
    large mean too, and with the ReLU fused in) and leaves the forward unchanged."""
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(3, 5, 4, 32)) * 0.5 + offset, jnp.float32)
    p = {"scale": jnp.asarray(rng.normal(size=32), jnp.float32), "bias": jnp.asarray(rng.normal(size=32),
                                                                                    jnp.float32)}
    w = jnp.asarray(rng.normal(size=x.shape), jnp.float32)

    def run(impl, dtype):
        monkeypatch.setattr(nn, "GROUP_NORM_GRADIENT", impl)
        if fused_relu:
            f = lambda p, x: jnp.sum(nn.group_norm(p, x, groups=8, relu=True).astype(jnp.float32) * w)
        else:
            f = lambda p, x: jnp.sum(jax.nn.relu(nn.group_norm(p, x, groups=8)).astype(jnp.float32) * w)
        return jax.jit(jax.value_and_grad(f, argnums=(0, 1)))(p, x.astype(dtype))
    for dtype, tol in ((jnp.float32, 2e-4), (jnp.bfloat16, 3e-2)):
        (v_want, (gp_want, gx_want)), (v_got, (gp_got, gx_got)) = run("autodiff", dtype), run("custom_vjp", dtype)
        assert gx_got.dtype == dtype
        np.testing.assert_allclose(float(v_got), float(v_want), rtol=1e-5)
        scale_ref = float(np.abs(np.asarray(gx_want, np.float32)).max())
        np.testing.assert_allclose(np.asarray(gx_got, np.float32), np.asarray(gx_want, np.float32),
                                   atol=tol * scale_ref)
        for k in ("scale", "bias"):
            np.testing.assert_allclose(np.asarray(gp_got[k]), np.asarray(gp_want[k]),
                                       atol=tol * float(np.abs(np.asarray(gp_want[k])).max()))
    # the gradient of a GroupNorm output is orthogonal to shifting one group of x (it is shift-invariant)
    monkeypatch.setattr(nn, "GROUP_NORM_GRADIENT", "custom_vjp")
    gx = jax.grad(lambda x: jnp.sum(nn.group_norm(p, x, groups=8) * w))(x)
    per_group = np.asarray(gx).reshape(3, 20, 8, 4).sum(axis=(1, 3))
    np.testing.assert_allclose(per_group, 0, atol=1e-3 * float(np.abs(np.asarray(gx)).max()) * 80)
    monkeypatch.setattr(nn, "GROUP_NORM_GRADIENT", "fused")
    with pytest.raises(ValueError, match="GROUP_NORM_GRADIENT"):
        nn.group_norm(p, x, groups=8)


def _pool_grad_reference(x, g, pads):
    """The max pool's gradient by a direct loop: each output's gradient to the first maximal cell of its window
    (row-major), the rule of torch.nn.MaxPool2d."""
    (top, _), (left, _) = pads
    n, h, w, c = x.shape
    dx = np.zeros_like(x)
    for b, r, s_, ch in np.ndindex(*g.shape):
        cells = [(2 * r + i - top, 2 * s_ + j - left) for i in range(3) for j in range(3)]
        cells = [(y, z) for y, z in cells if 0 <= y < h and 0 <= z < w]
        best = max(x[b, y, z, ch] for y, z in cells)
        y, z = next(cell for cell in cells if x[b, cell[0], cell[1], ch] == best)
        dx[b, y, z, ch] += g[b, r, s_, ch]
    return dx


POOL_BACKWARDS = ["parity", "interior_pad"]  # vision.POOL_BACKWARD: the default and the suite's A/B baseline


@pytest.mark.parametrize("backward", POOL_BACKWARDS)
@pytest.mark.parametrize("padding", [1, "SAME"])  # resnet18_gn (torch padding 1) and resnet26_film (flax SAME)
def test_max_pool_matches_reduce_window(padding, backward, monkeypatch):
    """The nine-slice max pool equals lax.reduce_window in value and gradient (random data: no ties); the odd
    and even sizes cover padded grids of 2 Ho + 1 and 2 Ho + 2 cells."""
    monkeypatch.setattr(vision, "POOL_BACKWARD", backward)
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 14, 11, 3))

    def ref(x):
        pads = ((0, 0), (1, 1), (1, 1), (0, 0)) if padding == 1 else padding
        return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 3, 3, 1), (1, 2, 2, 1), pads)
    got = vision._max_pool_3x3_s2(x, padding)
    assert got.shape == ref(x).shape == (2, 7, 6, 3)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref(x)))
    w = jax.random.normal(jax.random.PRNGKey(1), got.shape)
    g_got = jax.jit(jax.grad(lambda x: jnp.sum(vision._max_pool_3x3_s2(x, padding) * w)))(x)
    g_ref = jax.grad(lambda x: jnp.sum(ref(x) * w))(x)
    np.testing.assert_allclose(np.asarray(g_got), np.asarray(g_ref), atol=1e-6)


@pytest.mark.parametrize("backward", POOL_BACKWARDS)
@pytest.mark.parametrize("padding", [1, "SAME"])
def test_max_pool_gradient_at_ties_goes_to_the_first_cell(padding, backward, monkeypatch):
    """With many ties (a ReLU's zeros, small integers), each output's gradient goes to exactly one cell, the
    first maximal one of its window, as in torch.nn.MaxPool2d; the gradient's total is the output gradient's."""
    monkeypatch.setattr(vision, "POOL_BACKWARD", backward)
    rng = np.random.default_rng(0)
    x = np.maximum(rng.integers(-2, 3, (2, 12, 9, 2)), 0).astype(np.float32)
    pads = ((1, 1), (1, 1)) if padding == 1 else jax.lax.padtype_to_pads((12, 9), (3, 3), (2, 2), padding)
    out = vision._max_pool_3x3_s2(jnp.asarray(x), padding)
    g = rng.normal(size=out.shape).astype(np.float32)
    dx = np.asarray(jax.grad(lambda x: jnp.sum(vision._max_pool_3x3_s2(x, padding) * g))(jnp.asarray(x)))
    np.testing.assert_allclose(dx, _pool_grad_reference(x, g, pads), atol=1e-6)
    np.testing.assert_allclose(dx.sum(), g.sum(), rtol=1e-5)
    # bf16 activations (the training step's): the same routing, the gradient in the input's dtype
    dx16 = jax.grad(lambda x: jnp.sum(vision._max_pool_3x3_s2(x, padding).astype(jnp.float32) * g))(
        jnp.asarray(x, jnp.bfloat16))
    assert dx16.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(dx16, np.float32), dx, atol=0.02 * np.abs(dx).max())


def test_max_pool_backward_switch_rejects_unknown_names(monkeypatch):
    monkeypatch.setattr(vision, "POOL_BACKWARD", "scatter")
    x = jnp.ones((1, 6, 6, 1))
    with pytest.raises(ValueError, match="POOL_BACKWARD"):
        jax.grad(lambda x: jnp.sum(vision._max_pool_3x3_s2(x, 1)))(x)


@pytest.mark.parametrize("c, pad_channels, block_channels", [(3, True, 16), (3, False, 12), (4, True, 16)])
def test_space_to_depth_stem_equals_the_direct_conv(c, pad_channels, block_channels, monkeypatch):
    """The ResNet-18 stem as a 4x4 conv over 2x2 blocks is the 7x7/2 conv: values and weight gradient, with
    RGB's block channels padded to 16 (STEM_PAD_CHANNELS) or left at 12; an even channel count is not padded."""
    monkeypatch.setattr(vision, "STEM_PAD_CHANNELS", pad_channels)
    p = nn.conv_init(jax.random.PRNGKey(0), 7, c, 16)
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 32, 20, c))
    direct = nn.conv(p, x, stride=2, padding=3)
    s2d = vision.stem_conv_s2d(p, x)
    assert s2d.shape == direct.shape == (2, 16, 10, 16)
    convs = [e for e in jax.make_jaxpr(lambda p, x: vision.stem_conv_s2d(p, x))(p, x).jaxpr.eqns  # uncached
             if e.primitive.name == "conv_general_dilated"]
    assert [e.invars[0].aval.shape for e in convs] == [(2, 19, 13, block_channels)]
    np.testing.assert_allclose(np.asarray(s2d), np.asarray(direct), atol=1e-5)
    w = jax.random.normal(jax.random.PRNGKey(2), direct.shape)
    g_direct = jax.grad(lambda p: jnp.sum(nn.conv(p, x, stride=2, padding=3) * w))(p)["w"]
    g_s2d = jax.grad(lambda p: jnp.sum(vision.stem_conv_s2d(p, x) * w))(p)["w"]
    np.testing.assert_allclose(np.asarray(g_s2d), np.asarray(g_direct), atol=1e-4)


@pytest.mark.parametrize("shape", [(2, 32, 20, 3), (1, 16, 16, 3)])
def test_phase_stem_equals_conv_norm_relu_pool(shape):
    """`stem_phases` (inference: one 3x3 conv over 4x4 blocks, 48 channels in, the four output phases out, pooled
    without interleaving them) is the 2x2 form's conv + GroupNorm + ReLU + 3x3/2 max pool, also with negative
    GroupNorm scales (where pooling before the norm would be wrong) and at the borders' padded windows."""
    p = {"conv1": nn.conv_init(jax.random.PRNGKey(0), 7, 3, 64),
         "bn1": {"scale": jax.random.normal(jax.random.PRNGKey(3), (64,)),
                 "bias": jax.random.normal(jax.random.PRNGKey(4), (64,))}}
    x = jax.random.normal(jax.random.PRNGKey(1), shape)
    ref = vision.resnet18_stem(p, x)
    out = vision.stem_phases(p["conv1"], p["bn1"], x)
    assert out.shape == ref.shape == (shape[0], shape[1] // 4, shape[2] // 4, 64)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=2e-5)
    assert float(jnp.mean(ref == 0)) > 0.05  # the ReLU zeroed cells, so zero padding was exercised
    convs = [e for e in jax.make_jaxpr(vision.stem_phases)(p["conv1"], p["bn1"], x).jaxpr.eqns
             if e.primitive.name == "conv_general_dilated"]
    assert [e.invars[1].aval.shape for e in convs] == [(3, 3, 48, 256)]
    # the parameter gradients of both forms (STEM_PHASES_TRAIN trains through the phases)
    w = jax.random.normal(jax.random.PRNGKey(2), ref.shape)
    g_ref = jax.grad(lambda q: jnp.sum(vision.resnet18_stem(q, x) * w))(p)
    g_phase = jax.grad(lambda q: jnp.sum(vision.stem_phases(q["conv1"], q["bn1"], x) * w))(p)
    for a, b in zip(jax.tree_util.tree_leaves(g_phase), jax.tree_util.tree_leaves(g_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5 * float(jnp.abs(b).max()))


def test_phase_pool_and_its_gradient_equal_the_full_resolution_pool_at_ties():
    """The pool on the phases [N, Ho, Wo, 2, 2, C] is the 3x3/2 padding-1 pool of the interleaved image, and its
    hand-written backward sends each gradient to the same cell, the first maximum in window order, where small
    integer values make many ties."""
    rng = np.random.default_rng(0)
    y6 = jnp.asarray(rng.integers(-2, 3, (2, 5, 6, 2, 2, 3)).astype(np.float32))
    full = y6.transpose(0, 1, 3, 2, 4, 5).reshape(2, 10, 12, 3)  # pixel (2i + p, 2j + q) = phase (p, q) at (i, j)
    g = jnp.asarray(rng.normal(size=(2, 5, 6, 3)).astype(np.float32))
    np.testing.assert_array_equal(np.asarray(vision._phase_pool(y6)), np.asarray(vision._max_pool_3x3_s2(full, 1)))
    g_phase = jax.grad(lambda v: jnp.sum(vision._phase_pool(v) * g))(y6)
    g_full = jax.grad(lambda v: jnp.sum(vision._max_pool_3x3_s2(v, 1) * g))(full)
    np.testing.assert_allclose(np.asarray(g_phase.transpose(0, 1, 3, 2, 4, 5).reshape(full.shape)),
                               np.asarray(g_full), atol=1e-6)
    assert float(jnp.sum(g_phase != 0)) < g_phase.size / 2  # most cells win nothing: the routing was exercised


def test_tokenizer_inference_form_matches_training_form(params, monkeypatch):
    """`inference=True` (what sampling uses) takes the phase stem from STEM_PHASES_MIN_BATCH images whose sides
    are multiples of 4, and gives the training form's tokens in f32 and bf16; below the batch threshold, with
    STEM_PHASES off, or on sides not a multiple of 4 it runs the training form itself."""
    monkeypatch.setattr(vision, "STEM_PHASES_MIN_BATCH", B)
    images = _images(3)
    p = params["resnet18_gn"]
    infer_jit = jax.jit(lambda p, im, dtype: vision.tokenizer_apply(p, im, "resnet18_gn", dtype=dtype,
                                                                    inference=True), static_argnums=(2,))
    for dtype, tol in ((jnp.float32, 1e-4), (jnp.bfloat16, 0.1)):
        train = apply_jit(p, images, "resnet18_gn", dtype=dtype)
        infer = infer_jit(p, images, dtype)
        np.testing.assert_allclose(np.asarray(infer, np.float32), np.asarray(train, np.float32), atol=tol)

    def stem_kernels(x, inference=True):
        eqns = jax.make_jaxpr(lambda q, v: vision.resnet18_stem(q, v, inference))(p, x).jaxpr.eqns
        return [e.invars[1].aval.shape for e in eqns if e.primitive.name == "conv_general_dilated"]
    x = jax.random.normal(jax.random.PRNGKey(5), (B, 16, 16, 3))
    assert vision.STEM_PHASES_TRAIN  # the default: training on the phases, any batch
    assert stem_kernels(x[:B - 1], inference=False) == [(3, 3, 48, 256)]
    assert stem_kernels(jnp.zeros((2, 18, 18, 3)), inference=False) == [(4, 4, 16, 64)]  # not multiples of 4
    monkeypatch.setattr(vision, "STEM_PHASES_TRAIN", False)
    assert stem_kernels(x) == [(3, 3, 48, 256)]                   # the phase stem
    assert stem_kernels(x, inference=False) == [(4, 4, 16, 64)]   # training: the 2x2 form
    assert stem_kernels(x[:B - 1]) == [(4, 4, 16, 64)]            # below the batch threshold
    assert stem_kernels(jnp.zeros((B, 18, 18, 3))) == [(4, 4, 16, 64)]  # even sides, not multiples of 4
    monkeypatch.setattr(vision, "STEM_PHASES_TRAIN", True)
    monkeypatch.setattr(vision, "STEM_PHASES", False)  # the master switch: off for inference and training
    assert stem_kernels(x) == [(4, 4, 16, 64)] and stem_kernels(x, inference=False) == [(4, 4, 16, 64)]


def test_weight_standardisation_matches_bit_std_conv():
    """(w - mean) / (std + eps) per output channel over HWI, as BiT's and Octo's StdConv: at a small weight scale
    the eps placement shows (eps under the square root gives 0.69x there)."""
    rng = np.random.default_rng(0)
    w = 0.003 * rng.standard_normal((3, 3, 4, 5)).astype(np.float64)
    c = w - w.mean(axis=(0, 1, 2), keepdims=True)
    want = c / (c.std(axis=(0, 1, 2), keepdims=True) + 1e-5)
    np.testing.assert_allclose(np.asarray(nn.standardize_weight(jnp.asarray(w, jnp.float32))), want, rtol=1e-4)
    big = nn.standardize_weight(jnp.asarray(w / 0.003, jnp.float32))
    np.testing.assert_allclose(np.asarray(big).std(axis=(0, 1, 2)), 1.0, rtol=1e-4)
