"""Image tokenizers: one camera's uint8 NHWC images -> a grid of visual tokens [B, (H/32)*(W/32), C].

Kinds (all have total stride 32, no pooling; tokens are the final feature map flattened row-major over H, W):
  resnet18_gn    torchvision ResNet-18 with every BatchNorm replaced by GroupNorm(16, C), avgpool and fc removed,
                 as the dit-policy release (`data4robotics/models/resnet.py`, `features/resnet_gn_nopool.yaml`).
                 512-wide tokens; params named as torchvision's state_dict so a converter maps keys 1:1.
  resnet26_film  Octo's ResNet26FILM (`octo/model/components/vit_encoders.py`, ViTResnet with num_layers
                 (2, 2, 2, 2)): weight-standardised convs, GroupNorm(32), bottleneck units (x4 expansion), FiLM on
                 a goal embedding after stages 2-4 (paper Sec. 3). 2048-wide tokens; requires `goal_dim`.
  conv_stem      the "No ResNet" ablation (paper Sec. 5.2: "three small convolutional stem layers [Octo, Xiao et
                 al. 2021]"): three 3x3/2 WS-conv + GroupNorm(32) + ReLU layers (32, 96, 192 channels) and a
                 4x4/4 patch embedding to 512 channels; optional FiLM on the goal when `goal_dim` is given.

Images are normalised inside with ImageNet mean/std. `dtype` sets the compute precision: params stay float32
and are cast where used; norm statistics stay float32 (see `ditjax.nn`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ditjax import nn

TOKENIZERS = ("resnet18_gn", "resnet26_film", "conv_stem")
TOKEN_WIDTH = {"resnet18_gn": 512, "resnet26_film": 2048, "conv_stem": 512}
STRIDE = 32  # every kind downsamples by 32: 224x224 -> 7x7 = 49 tokens

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_R18_GROUPS = 16          # dit-policy norm_cfg {name: group_norm, num_groups: 16} -> nn.GroupNorm(16, C), eps 1e-5
_R18_WIDTHS = (64, 128, 256, 512)
_R18_STRIDES = (1, 2, 2, 2)
_R18_BLOCKS = (2, 2, 2, 2)

_R26_GROUPS = 32          # flax nn.GroupNorm defaults: 32 groups, epsilon 1e-6
_R26_EPS = 1e-6
_R26_WIDTHS = (64, 128, 256, 512)
_R26_BLOCKS = (2, 2, 2, 2)
_R26_FILM_STAGES = (2, 3, 4)  # Octo's ViTResnet applies FiLM inside its loop over stages 2..4 only

_STEM_WIDTHS = (32, 96, 192)  # Octo's "small-stem-8" feature widths, 3x3 kernels, stride 2, padding 1
_STEM_PATCH = 4               # 8x from the stem, 4x from the patch embedding: total stride 32


# ----------------------------------------------------------------------------------------------- validation

def _check_kind(kind: str) -> None:
    if kind not in TOKENIZERS:
        raise ValueError(f"unknown image tokenizer {kind!r}; expected one of {TOKENIZERS}")


def _hw(image_size) -> tuple[int, int]:
    if isinstance(image_size, (int, np.integer)):
        image_size = (int(image_size), int(image_size))
    try:
        h, w = (int(s) for s in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be an int or a (height, width) pair, got {image_size!r}") from None
    return h, w


def token_shape(kind: str, image_size) -> tuple[int, int]:
    """(n_tokens, width) a tokenizer gives for images of `image_size` (int or (H, W)); raises for bad sizes."""
    _check_kind(kind)
    h, w = _hw(image_size)
    for name, s in (("height", h), ("width", w)):
        if s <= 0 or s % STRIDE:
            raise ValueError(f"{kind}: image {name} {s} (image_size {(h, w)}) is not allowed; sizes must be "
                             f"positive multiples of {STRIDE} (e.g. 64, 128, 224), since the tokenizer "
                             f"downsamples by {STRIDE}. Resize or crop the camera images.")
    return (h // STRIDE) * (w // STRIDE), TOKEN_WIDTH[kind]


def _check_images(kind: str, images) -> None:
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"{kind}: images must be uint8 [B, H, W, 3] (NHWC RGB), got shape {tuple(images.shape)}")
    if images.dtype != jnp.uint8:
        raise ValueError(f"{kind}: images must be uint8 in [0, 255] (normalisation happens inside the tokenizer), "
                         f"got dtype {images.dtype}")
    token_shape(kind, images.shape[1:3])


def _check_goal(kind: str, params, goal_BG, batch: int) -> None:
    film_dim = _film_dim(params)
    if film_dim is None:
        if goal_BG is not None:
            raise ValueError(f"{kind}: got goal_BG but these params have no FiLM layers (built with goal_dim=None); "
                             f"pass goal_dim to tokenizer_init, or condition on the goal elsewhere")
        return
    if goal_BG is None:
        raise ValueError(f"{kind}: these params are goal-conditioned (FiLM on a {film_dim}-D goal); "
                         f"pass goal_BG of shape [B, {film_dim}]")
    if goal_BG.shape != (batch, film_dim):
        raise ValueError(f"{kind}: goal_BG must have shape [B, G] = {(batch, film_dim)}, got {tuple(goal_BG.shape)}")


def _film_dim(params):
    film = params.get("film")
    if not film:
        return None
    return next(iter(film.values()))["scale"]["w"].shape[0]


def _preprocess(images_BHWC, dtype):
    x = images_BHWC.astype(jnp.float32) / 255.0
    x = (x - jnp.asarray(IMAGENET_MEAN, jnp.float32)) / jnp.asarray(IMAGENET_STD, jnp.float32)
    return x.astype(dtype)


def _max_pool_3x3_s2(x, padding):
    """3x3/2 max pool; padded cells are -inf (as torch.nn.MaxPool2d and flax's max_pool).

    The forward is the maximum of nine strided slices, which XLA fuses into one kernel. The backward is
    hand-written (`_pool9`): the forward keeps, per output cell, which of the nine window cells won (int8), and
    the backward routes each output gradient to that one cell, like `lax.reduce_window`'s select-and-scatter
    but as one elementwise fusion. At ties the first window cell in row-major order wins, as in
    torch.nn.MaxPool2d. On an H100 the hand-written backward made the dit_release bf16 step 65.7 ms against
    69.2 ms for autodiff through the nine `maximum`s (benchmarks/RESULTS.md, seventh session).
    """
    h, w = x.shape[1:3]
    if isinstance(padding, int):
        pads = ((padding, padding), (padding, padding))
    else:
        pads = tuple(tuple(p) for p in jax.lax.padtype_to_pads((h, w), (3, 3), (2, 2), padding))
    return _pool9(x, (h, w, pads))


def _pool9_windows(x, pads):
    """The nine strided [N, Ho, Wo, C] views of the -inf padded input, in row-major window order."""
    xp = jnp.pad(x, ((0, 0), *pads, (0, 0)), constant_values=-jnp.inf)
    ho, wo = (xp.shape[1] - 3) // 2 + 1, (xp.shape[2] - 3) // 2 + 1
    return [jax.lax.slice(xp, (0, i, j, 0), (xp.shape[0], i + 2 * ho - 1, j + 2 * wo - 1, xp.shape[3]), (1, 2, 2, 1))
            for i in range(3) for j in range(3)]


def _pool9_max(x, pads):
    """The pool's value: the maximum of the nine windows (differentiable by autodiff, as `_pool9` is not)."""
    out = None
    for win in _pool9_windows(x, pads):
        out = win if out is None else jnp.maximum(out, win)
    return out


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _pool9(x, geom):
    return _pool9_max(x, geom[2])


def _pool9_fwd(x, geom):
    wins = _pool9_windows(x, geom[2])
    out, arg = wins[0], jnp.zeros(wins[0].shape, jnp.int8)
    for k, win in enumerate(wins[1:], 1):
        better = win > out  # strict: the first maximum keeps the gradient
        out, arg = jnp.where(better, win, out), jnp.where(better, jnp.int8(k), arg)
    return out, arg


# How `_pool9`'s backward lays the routed gradient back onto the input grid: "parity" (the default) or
# "interior_pad" (the sixth session's form, kept as the suite's A/B baseline). Both give the same numbers.
POOL_BACKWARD = "parity"


def _pool9_bwd(geom, arg, g):
    """Each output gradient to its window's winning cell (arg), accumulated in float32."""
    if POOL_BACKWARD not in ("parity", "interior_pad"):
        raise ValueError(f"vision.POOL_BACKWARD must be 'parity' or 'interior_pad', got {POOL_BACKWARD!r}")
    h, w, ((top, _), (left, _)) = geom
    g32 = g.astype(jnp.float32)
    part = [[jnp.where(arg == 3 * i + j, g32, 0.0) for j in range(3)] for i in range(3)]  # window cell (i, j)
    # on the padded grid, from its origin
    dxp = _pool9_grad_parity(part) if POOL_BACKWARD == "parity" else _pool9_grad_interior_pad(part, geom)
    return (dxp[:, top:top + h, left:left + w, :].astype(g.dtype),)


def _pool9_grad_parity(part):
    """Padded cell p of an axis gets window offset i of output r where p = 2r + i: even p = 2t from offsets
    0 (r = t) and 2 (r = t - 1), odd p = 2t + 1 from offset 1 (r = t). So each axis is two planes of
    one-cell shifts, interleaved; the whole gradient is one fusion of short pads, with no strided scatter.
    Covers 2 Ho + 2 >= the padded size (which is 2 Ho + 1 or 2 Ho + 2) cells per axis."""
    def interleave(p0, p1, p2, axis):
        def pad(v, lo, hi):
            return jnp.pad(v, [(lo, hi) if d == axis else (0, 0) for d in range(v.ndim)])
        planes = jnp.stack([pad(p0, 0, 1) + pad(p2, 1, 0), pad(p1, 0, 1)], axis=axis + 1)
        shape = list(planes.shape)
        shape[axis:axis + 2] = [shape[axis] * 2]
        return planes.reshape(shape)
    rows = [interleave(part[0][j], part[1][j], part[2][j], axis=1) for j in range(3)]
    return interleave(*rows, axis=2)


def _pool9_grad_interior_pad(part, geom):
    """The same gradient as nine stride-2 (interior-padded) copies, summed."""
    h, w, ((top, bottom), (left, right)) = geom
    n, ho, wo, c = part[0][0].shape
    hp, wp = h + top + bottom, w + left + right
    dxp = None
    for i in range(3):
        for j in range(3):
            spread = jax.lax.pad(part[i][j], jnp.float32(0), ((0, 0, 0), (i, hp - i - 2 * ho + 1, 1),
                                                              (j, wp - j - 2 * wo + 1, 1), (0, 0, 0)))
            dxp = spread if dxp is None else dxp + spread
    return dxp


_pool9.defvjp(_pool9_fwd, _pool9_bwd)


# ----------------------------------------------------------------------------------------------- resnet18_gn

def _basic_block_init(key, c_in: int, c_out: int, stride: int) -> dict:
    k1, k2, k3 = jax.random.split(key, 3)
    block = {"conv1": nn.conv_init(k1, 3, c_in, c_out), "bn1": nn.group_norm_init(c_out),
             "conv2": nn.conv_init(k2, 3, c_out, c_out), "bn2": nn.group_norm_init(c_out)}
    if stride != 1 or c_in != c_out:  # torchvision: downsample = Sequential(conv1x1(stride), norm)
        block["downsample"] = {"conv": nn.conv_init(k3, 1, c_in, c_out), "norm": nn.group_norm_init(c_out)}
    return block


def _basic_block(p, x, stride: int):
    out = nn.conv(p["conv1"], x, stride=stride, padding=1)
    out = nn.group_norm(p["bn1"], out, groups=_R18_GROUPS, relu=True)
    out = nn.group_norm(p["bn2"], nn.conv(p["conv2"], out, padding=1), groups=_R18_GROUPS)
    if "downsample" in p:
        x = nn.conv(p["downsample"]["conv"], x, stride=stride, padding=0)
        x = nn.group_norm(p["downsample"]["norm"], x, groups=_R18_GROUPS)
    return jax.nn.relu(out + x)


def _resnet18_init(key) -> dict:
    # Kaiming-normal (fan_out) convs and GroupNorm weight 1 / bias 0, as torchvision's ResNet.__init__
    # (zero_init_residual is off by default, so bn2 also starts at weight 1).
    k_stem, *k_layers = jax.random.split(key, 1 + len(_R18_WIDTHS))
    params = {"conv1": nn.conv_init(k_stem, 7, 3, 64), "bn1": nn.group_norm_init(64)}
    c_in = 64
    for i, (k, c, s, n) in enumerate(zip(k_layers, _R18_WIDTHS, _R18_STRIDES, _R18_BLOCKS)):
        keys = jax.random.split(k, n)
        params[f"layer{i + 1}"] = [_basic_block_init(keys[j], c_in if j == 0 else c, c, s if j == 0 else 1)
                                   for j in range(n)]
        c_in = c
    return params


# The 7x7/2 stem conv sees 3 input channels, a shape tensor-core conv kernels handle badly (the H200 profile
# of a dit_release step: 2.7 ms forward + 1.6 ms weight gradient for 0.1 TFLOP). STEM_SPACE_TO_DEPTH computes
# the same conv as a 4x4/1 conv over 2x2 space-to-depth blocks; False: the direct conv (3.5 ms slower per
# H100 step, benchmarks/RESULTS.md). STEM_PAD_CHANNELS gives an odd channel count one zero channel first, so
# RGB makes 16 block channels rather than 12: bf16 tensor-core convolutions want a multiple of 8, and XLA
# otherwise pads 12 to 16 itself in separate kernels before the conv and its weight gradient.
STEM_SPACE_TO_DEPTH = True
STEM_PAD_CHANNELS = True


def stem_conv_s2d(params, x):
    """The 7x7 stride-2 padding-3 conv of `params` on x [B, H, W, C] (H, W even), via space-to-depth.

    Padded by 3, output pixel o reads padded rows 2o..2o+6; a zero 8th kernel row makes that 2o..2o+7, which
    is rows o..o+3 of the 2x2 blocks: a 4x4 VALID conv over [B, H/2+3, W/2+3, 4C] with the kernel regrouped.
    With STEM_PAD_CHANNELS an odd C first gets a zero channel (and zero weights): the same numbers.
    """
    b, h, w, c = x.shape
    k = params["w"].astype(x.dtype)                                   # [7, 7, C, O]
    o = k.shape[-1]
    extra = c % 2 if STEM_PAD_CHANNELS else 0
    k = jnp.pad(k, ((0, 1), (0, 1), (0, extra), (0, 0)))              # [8, 8, C', O], zero last row/column
    xp = jnp.pad(x, ((0, 0), (3, 3), (3, 3), (0, extra)))
    c += extra
    k = k.reshape(4, 2, 4, 2, c, o).transpose(0, 2, 1, 3, 4, 5).reshape(4, 4, 4 * c, o)
    hb, wb = (h + 6) // 2, (w + 6) // 2
    xs = xp.reshape(b, hb, 2, wb, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, hb, wb, 4 * c)
    return nn.conv({"w": k}, xs, stride=1, padding="VALID")


# At inference (`tokenizer_apply(..., inference=True)`, which `policy.sample` and the rollout use) on batches of
# at least STEM_PHASES_MIN_BATCH images, the stem, its GroupNorm + ReLU and the 3x3/2 max pool run on the stem
# output's four stride-2 phases (`stem_phases`): one 3x3 conv with 4 x 64 outputs over 4x4 space-to-depth
# blocks (48 channels), which tensor-core kernels run well. The 2x2 form's 4x4 conv over 16 channels took 3.2 ms
# per camera at 1,024 worlds (H100, 2026-12-25: 77 TFLOP/s, 9.5 ms of a 163 ms query). H200, 2026-12-25: a
# 1,024-world query 171.9 against 177.2 ms, the rollout 5,823 against 5,690 env steps/s; batch 64 unchanged
# (18.25 / 18.18 ms); batch 1 5.88 against 5.68 ms (24 more kernels), hence the threshold (those rows pooled with
# zeros for padding, a maximum chain equal to `_phase_pool`'s forward). Batch 256 (H200, 2026-12-25, thirtieth
# session): 49.18 against 50.04 ms, so the crossing lies between 64 and 256 and the threshold stays.
# Training takes the phase stem too (any batch) with STEM_PHASES_TRAIN: the `dit_release` bf16 step at batch 150
# 52.89 against 54.64 ms, back to back 48.06 against 49.23 (H200, 2026-12-25, same call; suite cases
# `train_ours_bf16` / `train_bf16_stem_2x2`).
# STEM_PHASES = False: the 2x2 form everywhere. The same numbers either way, to float round-off.
STEM_PHASES = True
STEM_PHASES_MIN_BATCH = 256
STEM_PHASES_TRAIN = True


def _phase_kernel(w, p: int, q: int):
    """The 7x7 kernel [7, 7, C, O] as the 3x3 block kernel [3, 3, 16C, O] of output phase (p, q).

    Output row 2i + p of the padding-3 stride-2 conv reads input rows 4i + 2p - 3 .. 4i + 2p + 3, inside the
    4-row blocks i - 1, i, i + 1; the block row 4m + u (m the block offset) holds tap k = 4m + u - 1 - 2p."""
    c, o = w.shape[2:]
    k = jnp.pad(w, ((1 + 2 * p, 4 - 2 * p), (1 + 2 * q, 4 - 2 * q), (0, 0), (0, 0)))  # [12, 12, C, O]
    return k.reshape(3, 4, 3, 4, c, o).transpose(0, 2, 1, 3, 4, 5).reshape(3, 3, 16 * c, o)


def stem_phases(conv_params, norm_params, x):
    """`max_pool_3x3_s2(relu(GroupNorm(conv7x7_s2(x))), padding 1)` for x [B, H, W, C], H and W multiples of 4.

    The stem output's pixel (2i + p, 2j + q) is channel block (2p + q) of one 3x3 VALID conv over the 4x4
    space-to-depth blocks of x padded by one block: four phases at the pooled resolution, never interleaved.
    GroupNorm's statistics span all of them (a free reshape makes the phases spatial positions). The pooled
    cell (i, j) covers stem rows 2i - 1, 2i, 2i + 1, i.e. phase row 0 at i and phase row 1 at i - 1 and i (and
    likewise for columns): nine cells, the outside ones -inf. `_phase_pool` has a hand-written backward (the
    winner's index kept as int8, as `_pool9`), so the phase stem can also train (`STEM_PHASES_TRAIN`)."""
    b, h, w, c = x.shape
    k = conv_params["w"].astype(x.dtype)
    o = k.shape[-1]
    k = jnp.concatenate([_phase_kernel(k, p, q) for p in (0, 1) for q in (0, 1)], axis=-1)  # [3, 3, 16C, 4O]
    xp = jnp.pad(x, ((0, 0), (4, 4), (4, 4), (0, 0)))
    hb, wb = h // 4 + 2, w // 4 + 2
    xs = xp.reshape(b, hb, 4, wb, 4, c).transpose(0, 1, 3, 2, 4, 5).reshape(b, hb, wb, 16 * c)
    y = nn.conv({"w": k}, xs, stride=1, padding="VALID")                          # [B, H/4, W/4, 4O]
    y = nn.group_norm(norm_params, y.reshape(b, h // 4, w, o), groups=_R18_GROUPS, relu=True)
    return _phase_pool(y.reshape(b, h // 4, w // 4, 2, 2, o))


# The 3x3/2 pool's window on the phases, in torch's row-major window order (the first maximum keeps the
# gradient): window row a = 0, 1, 2 is stem row 2i - 1, 2i, 2i + 1, i.e. phase row 1 one cell up, phase row 0,
# phase row 1; likewise for columns. (phase row, phase column, shifted up, shifted left) per window cell.
_PHASE_WINDOW = [((1, 0, 1)[a], (1, 0, 1)[c], a == 0, c == 0) for a in range(3) for c in range(3)]


def _phase_windows(y6):
    """The nine [N, Ho, Wo, C] window cells of each pooled cell, from the phases [N, Ho, Wo, 2, 2, C]; cells
    outside the image are -inf, as the full-resolution pool's padding."""
    out = []
    for pr, pc, up, left in _PHASE_WINDOW:
        v = y6[:, :, :, pr, pc]
        v = jnp.pad(v, ((0, 0), (int(up), 0), (int(left), 0), (0, 0)), constant_values=-jnp.inf)
        out.append(v[:, :v.shape[1] - int(up), :v.shape[2] - int(left)])
    return out


@jax.custom_vjp
def _phase_pool(y6):
    out = None
    for win in _phase_windows(y6):
        out = win if out is None else jnp.maximum(out, win)
    return out


def _phase_pool_fwd(y6):
    wins = _phase_windows(y6)
    out, arg = wins[0], jnp.zeros(wins[0].shape, jnp.int8)
    for k, win in enumerate(wins[1:], 1):
        better = win > out  # strict: the first maximum in window order keeps the gradient
        out, arg = jnp.where(better, win, out), jnp.where(better, jnp.int8(k), arg)
    return out, arg


def _phase_pool_bwd(arg, g):
    """Each pooled gradient to its winning cell: per phase plane, the masked gradients of the window cells it
    holds, shifted back (down / right) where the window took them from one cell up / left. All at the pooled
    resolution: no strided scatter and no interleaving."""
    g32 = g.astype(jnp.float32)
    planes = [[None, None], [None, None]]
    for k, (pr, pc, up, left) in enumerate(_PHASE_WINDOW):
        part = jnp.where(arg == k, g32, 0.0)
        part = jnp.pad(part, ((0, 0), (0, int(up)), (0, int(left)), (0, 0)))[:, int(up):, int(left):]
        planes[pr][pc] = part if planes[pr][pc] is None else planes[pr][pc] + part
    return (jnp.stack([jnp.stack(row, axis=3) for row in planes], axis=3).astype(g.dtype),)


_phase_pool.defvjp(_phase_pool_fwd, _phase_pool_bwd)


def resnet18_stem(params, x, inference: bool = False):
    """The ResNet-18 stem (conv, GroupNorm + ReLU, 3x3/2 max pool) in the form that runs: on images whose sides
    are multiples of 4, the phase stem at inference on batches of at least STEM_PHASES_MIN_BATCH images, and in
    training with STEM_PHASES_TRAIN (STEM_PHASES off turns both off); else the full-resolution form."""
    phases = STEM_PHASES and (x.shape[0] >= STEM_PHASES_MIN_BATCH if inference else STEM_PHASES_TRAIN)
    if phases and x.shape[1] % 4 == 0 and x.shape[2] % 4 == 0:
        return stem_phases(params["conv1"], params["bn1"], x)
    return _stem_full_resolution(params, x)


def _resnet18_apply(params, x, inference: bool = False):
    x = resnet18_stem(params, x, inference)
    for i, s in enumerate(_R18_STRIDES):
        for j, block in enumerate(params[f"layer{i + 1}"]):
            x = _basic_block(block, x, s if j == 0 else 1)
    return x


def _stem_full_resolution(params, x):
    """The stem conv (2x2 space-to-depth or direct), GroupNorm + ReLU and the 3x3/2 max pool, at the stem's
    full resolution."""
    if STEM_SPACE_TO_DEPTH and x.shape[1] % 2 == 0 and x.shape[2] % 2 == 0:
        x = stem_conv_s2d(params["conv1"], x)
    else:
        x = nn.conv(params["conv1"], x, stride=2, padding=3)
    x = nn.group_norm(params["bn1"], x, groups=_R18_GROUPS, relu=True)
    return _max_pool_3x3_s2(x, 1)


# ----------------------------------------------------------------------------------------------- resnet26_film

def _gn26(p, x, relu: bool = False):
    return nn.group_norm(p, x, groups=_R26_GROUPS, eps=_R26_EPS, relu=relu)


def _bottleneck_init(key, c_in: int, width: int, stride: int) -> dict:
    k1, k2, k3, kp = jax.random.split(key, 4)
    c_out = 4 * width
    unit = {"conv1": nn.conv_init(k1, 1, c_in, width, init="lecun"), "gn1": nn.group_norm_init(width),
            "conv2": nn.conv_init(k2, 3, width, width, init="lecun"), "gn2": nn.group_norm_init(width),
            "conv3": nn.conv_init(k3, 1, width, c_out, init="lecun"),
            # Octo zero-initialises the last GroupNorm scale: each unit starts as relu(residual)
            "gn3": {"scale": jnp.zeros((c_out,), jnp.float32), "bias": jnp.zeros((c_out,), jnp.float32)}}
    if c_in != c_out or stride != 1:
        unit["conv_proj"] = nn.conv_init(kp, 1, c_in, c_out, init="lecun")
        unit["gn_proj"] = nn.group_norm_init(c_out)
    return unit


def _bottleneck(p, x, stride: int):
    residual = x
    if "conv_proj" in p:
        residual = _gn26(p["gn_proj"], nn.ws_conv(p["conv_proj"], x, stride=stride, padding="SAME"))
    y = _gn26(p["gn1"], nn.ws_conv(p["conv1"], x), relu=True)
    y = _gn26(p["gn2"], nn.ws_conv(p["conv2"], y, stride=stride, padding="SAME"), relu=True)
    y = _gn26(p["gn3"], nn.ws_conv(p["conv3"], y))
    return jax.nn.relu(residual + y)


def _resnet26_init(key, goal_dim: int) -> dict:
    k_root, *k_stages = jax.random.split(key, 1 + len(_R26_WIDTHS))
    params = {"conv_root": nn.conv_init(k_root, 7, 3, 64, init="lecun"), "gn_root": nn.group_norm_init(64)}
    c_in = 64
    for i, (k, width, n) in enumerate(zip(k_stages, _R26_WIDTHS, _R26_BLOCKS)):
        keys = jax.random.split(k, n)
        stride = 1 if i == 0 else 2
        params[f"block{i + 1}"] = [_bottleneck_init(keys[j], c_in if j == 0 else 4 * width, width,
                                                    stride if j == 0 else 1) for j in range(n)]
        c_in = 4 * width
    params["film"] = {f"block{s}": nn.film_init(None, goal_dim, 4 * _R26_WIDTHS[s - 1]) for s in _R26_FILM_STAGES}
    return params


def _resnet26_apply(params, x, goal_BG):
    x = nn.ws_conv(params["conv_root"], x, stride=2, padding="SAME")
    x = _gn26(params["gn_root"], x, relu=True)
    x = _max_pool_3x3_s2(x, "SAME")
    for i in range(len(_R26_WIDTHS)):
        name = f"block{i + 1}"
        for j, unit in enumerate(params[name]):
            x = _bottleneck(unit, x, 2 if (i > 0 and j == 0) else 1)
        if name in params["film"]:
            x = nn.film(params["film"][name], x, goal_BG)
    return x


# ----------------------------------------------------------------------------------------------- conv_stem

def _conv_stem_init(key, goal_dim: int | None) -> dict:
    *k_convs, k_embed = jax.random.split(key, len(_STEM_WIDTHS) + 1)
    params, c_in = {"stem": []}, 3
    for k, c in zip(k_convs, _STEM_WIDTHS):
        params["stem"].append({"conv": nn.conv_init(k, 3, c_in, c, init="lecun"), "gn": nn.group_norm_init(c)})
        c_in = c
    params["embed"] = nn.conv_init(k_embed, _STEM_PATCH, c_in, TOKEN_WIDTH["conv_stem"], bias=True, init="lecun")
    if goal_dim is not None:
        params["film"] = {"embed": nn.film_init(None, goal_dim, TOKEN_WIDTH["conv_stem"])}
    return params


def _conv_stem_apply(params, x, goal_BG):
    for layer in params["stem"]:
        x = nn.ws_conv(layer["conv"], x, stride=2, padding=1)
        x = nn.group_norm(layer["gn"], x, groups=_R26_GROUPS, eps=_R26_EPS, relu=True)
    x = nn.conv(params["embed"], x, stride=_STEM_PATCH, padding="VALID")
    if "film" in params:
        x = nn.film(params["film"]["embed"], x, goal_BG)
    return x


# ----------------------------------------------------------------------------------------------- public API

def tokenizer_init(key, kind: str, *, image_size, goal_dim: int | None = None) -> dict:
    """One camera's tokenizer params (float32). `goal_dim` adds FiLM layers; resnet26_film requires it."""
    token_shape(kind, image_size)  # validates kind and size; the weights themselves do not depend on the size
    if goal_dim is not None and (not isinstance(goal_dim, (int, np.integer)) or goal_dim <= 0):
        raise ValueError(f"{kind}: goal_dim must be a positive int or None, got {goal_dim!r}")
    if kind == "resnet18_gn":
        if goal_dim is not None:
            raise ValueError("resnet18_gn has no FiLM layers (the dit-policy release conditions on the goal "
                             "through a separate token); use goal_dim=None, or kind 'resnet26_film'")
        return _resnet18_init(key)
    if kind == "resnet26_film":
        if goal_dim is None:
            raise ValueError("resnet26_film is goal-conditioned through FiLM; pass goal_dim (the width of the "
                             "goal / instruction embedding)")
        return _resnet26_init(key, int(goal_dim))
    return _conv_stem_init(key, None if goal_dim is None else int(goal_dim))


def tokenizer_apply(params, images_BHWC_uint8, kind: str, *, goal_BG=None, dtype=jnp.float32,
                    inference: bool = False):
    """uint8 [B, H, W, 3] images -> tokens [B, (H/32)*(W/32), width] in `dtype`, row-major over (H, W).
    `inference`: forms that are faster without a gradient (`STEM_PHASES`); the same numbers to round-off."""
    _check_kind(kind)
    _check_images(kind, images_BHWC_uint8)
    dtype = jnp.dtype(dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"{kind}: dtype must be a floating type (float32 or bfloat16), got {dtype}")
    _check_goal(kind, params, goal_BG, images_BHWC_uint8.shape[0])
    x = _preprocess(images_BHWC_uint8, dtype)
    if kind == "resnet18_gn":
        fmap = _resnet18_apply(params, x, inference)
    elif kind == "resnet26_film":
        fmap = _resnet26_apply(params, x, goal_BG)
    else:
        fmap = _conv_stem_apply(params, x, goal_BG)
    b, h, w, c = fmap.shape
    return fmap.reshape(b, h * w, c).astype(dtype)
