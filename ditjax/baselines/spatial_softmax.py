"""Spatial-softmax keypoint head (Levine et al. 2016) as robomimic's `SpatialSoftmax` + `VisualCore` that
Diffusion Policy (Chi et al. 2023) puts on each camera's ResNet-18 feature map.

1x1 conv to K keypoint maps -> softmax over the H*W positions -> expected (x, y) in [-1, 1] per keypoint ->
flatten to 2K -> linear to the per-camera feature width (64 in DP).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ditjax import nn


def tokens_to_grid(tokens_BNC, image_size):
    """Reshape row-major flattened feature-map tokens [B, N, C] back to [B, h, w, C].

    The grid is inferred from the image aspect ratio (tokenizers downsample both axes by the same stride).
    """
    b, n, c = tokens_BNC.shape
    height, width = image_size
    stride = math.sqrt(height * width / n)
    h, w = round(height / stride), round(width / stride)
    if h * w != n:
        raise ValueError(f"spatial softmax: cannot lay out {n} tokens of a {height}x{width} image on a grid with "
                         "equal strides; use a tokenizer whose tokens are a flattened feature map")
    return tokens_BNC.reshape(b, h, w, c)


def init(key, c_in: int, num_kp: int, d_out: int) -> nn.Params:
    """Params: `kp_conv` (the 1x1 conv, as a dense layer over channels) and `out` (linear 2K -> d_out)."""
    k_kp, k_out = jax.random.split(key)
    return {"kp_conv": nn.dense_init(k_kp, c_in, num_kp, init="torch"),
            "out": nn.dense_init(k_out, 2 * num_kp, d_out, init="torch")}


def keypoints(params: nn.Params, feat_BHWC, *, temperature: float = 1.0):
    """Expected image coordinates [B, K, 2] (x then y, each in [-1, 1]) of each keypoint's softmax map."""
    b, h, w, _ = feat_BHWC.shape
    maps_BHWK = nn.dense(params["kp_conv"], feat_BHWC)
    k = maps_BHWK.shape[-1]
    logits_BKN = jnp.moveaxis(maps_BHWK.reshape(b, h * w, k), 1, 2).astype(jnp.float32) / temperature
    attn_BKN = jax.nn.softmax(logits_BKN, axis=-1)
    # robomimic's grid: np.meshgrid(linspace(-1, 1, W), linspace(-1, 1, H)), flattened row-major like the map.
    pos_y, pos_x = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
    pos_N2 = jnp.stack([pos_x.reshape(-1), pos_y.reshape(-1)], axis=-1)
    return (attn_BKN @ pos_N2).astype(feat_BHWC.dtype)


def apply(params: nn.Params, feat_BHWC, *, temperature: float = 1.0):
    """Per-camera feature vector [B, d_out] from a feature map [B, h, w, C]."""
    kp_BK2 = keypoints(params, feat_BHWC, temperature=temperature)
    return nn.dense(params["out"], kp_BK2.reshape(kp_BK2.shape[0], -1))
