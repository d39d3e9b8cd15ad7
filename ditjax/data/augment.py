"""On-device image augmentation: the reference's "medium" transform as a pure jax function.

The reference (dit-policy ``data4robotics/transforms.py``, name "medium") applies torchvision's
RandomResizedCrop(scale=(0.9, 1.0), default ratio (3/4, 4/3)) resized back to the input size, then
GaussianBlur with kernel ``int(0.05 * size)`` rounded up to odd and sigma ~ U(0.1, 2.0). We do the same per
sample, with two simplifications that keep it one jit-able, shape-static program:

- the crop's (area, log-ratio) is drawn once and its sides clipped to the image, instead of torchvision's
  rejection loop with a centre-crop fallback;
- the aspect ratio is relative to the image's (torchvision's is absolute; the reference's images are square);
- the blur truncates the kernel at the border and renormalises it, instead of reflect padding.

Crop-resize and blur are both separable linear maps, so each is folded into one [H_out, H_in] row matrix and
one [W_out, W_in] column matrix per sample: the whole transform is two small matmuls per image (MXU/tensor-core
friendly, no gathers).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MEDIUM_SCALE = (0.9, 1.0)
MEDIUM_RATIO = (3 / 4, 4 / 3)
MEDIUM_BLUR_SIGMA = (0.1, 2.0)


def _resize_matrix(start, length, n_in: int, n_out: int):
    """[n_out, n_in] bilinear weights sampling [start, start + length) of an n_in axis at n_out points."""
    centers = start + (jnp.arange(n_out) + 0.5) * (length / n_out) - 0.5  # half-pixel convention
    centers = jnp.clip(centers, 0.0, n_in - 1.0)
    return jnp.maximum(0.0, 1.0 - jnp.abs(centers[:, None] - jnp.arange(n_in)[None, :]))


def _blur_matrix(sigma, n: int, kernel_size: int):
    """[n, n] Gaussian blur with a truncated, renormalised kernel of odd ``kernel_size``."""
    offsets = jnp.arange(n)[None, :] - jnp.arange(n)[:, None]
    weights = jnp.exp(-0.5 * jnp.square(offsets / sigma)) * (jnp.abs(offsets) <= kernel_size // 2)
    return weights / weights.sum(axis=1, keepdims=True)


def blur_kernel_size(size: int) -> int:
    """The reference's kernel size for an image side: 5% of it, rounded up to odd."""
    k = int(0.05 * size)
    return k + (1 - k % 2)


def _one(key, img_HWC, scale, ratio, blur_sigma):
    H, W, _ = img_HWC.shape
    k_area, k_ratio, k_y, k_x, k_sigma = jax.random.split(key, 5)
    area = jax.random.uniform(k_area, minval=scale[0], maxval=scale[1]) * H * W
    log_r = jax.random.uniform(k_ratio, minval=jnp.log(ratio[0]), maxval=jnp.log(ratio[1]))
    aspect = jnp.exp(log_r) * (W / H)  # ratio is relative to the image's own aspect (same as torchvision if square)
    crop_w = jnp.clip(jnp.sqrt(area * aspect), 1.0, W)
    crop_h = jnp.clip(jnp.sqrt(area / aspect), 1.0, H)
    top = jax.random.uniform(k_y) * (H - crop_h)
    left = jax.random.uniform(k_x) * (W - crop_w)
    rows_HH = _resize_matrix(top, crop_h, H, H)
    cols_WW = _resize_matrix(left, crop_w, W, W)
    if blur_sigma is not None:
        sigma = jax.random.uniform(k_sigma, minval=blur_sigma[0], maxval=blur_sigma[1])
        rows_HH = _blur_matrix(sigma, H, blur_kernel_size(H)) @ rows_HH
        cols_WW = _blur_matrix(sigma, W, blur_kernel_size(W)) @ cols_WW
    x = img_HWC.astype(jnp.float32)
    out = jnp.einsum("oh,hwc,pw->opc", rows_HH, x, cols_WW, precision=jax.lax.Precision.HIGHEST)
    return jnp.clip(jnp.round(out), 0, 255).astype(jnp.uint8)


def augment(key, images_BHWC, *, scale=MEDIUM_SCALE, ratio=MEDIUM_RATIO, blur_sigma=MEDIUM_BLUR_SIGMA):
    """Random resized crop (+ Gaussian blur) per sample; uint8[B, H, W, 3] -> same; deterministic in ``key``.

    ``blur_sigma=None`` disables the blur; ``scale=(1, 1), ratio=(1, 1), blur_sigma=None`` is the identity.
    Keyword arguments must be Python constants (close over them with functools.partial before jit).
    """
    if images_BHWC.ndim != 4 or images_BHWC.dtype != jnp.uint8:
        raise ValueError(f"augment expects uint8[B, H, W, C] images, got {images_BHWC.dtype}{list(images_BHWC.shape)}")
    keys = jax.random.split(key, images_BHWC.shape[0])
    return jax.vmap(lambda k, im: _one(k, im, scale, ratio, blur_sigma))(keys, images_BHWC)


def augment_cameras(key, images: dict, **kwargs) -> dict:
    """``augment`` for each camera of ``{cam: uint8[B, H, W, 3]}``, with an independent key per camera."""
    return {cam: augment(jax.random.fold_in(key, i), img, **kwargs) for i, (cam, img) in enumerate(sorted(images.items()))}
