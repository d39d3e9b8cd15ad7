"""Observation plumbing shared by the baselines: config checks, per-camera tokenizers (laid out and
goal-conditioned as the DiT policy's, `ditjax.policy`), Diffusion Policy's per-camera keypoint features,
proprio dropout and the action mask. Input checks are `ditjax.policy.check_obs` / `check_actions`."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ditjax import nn, policy, vision
from ditjax.baselines import spatial_softmax

DP_FEATURE_DIM = 64  # robomimic VisualCore feature_dimension used by Diffusion Policy


def check_config(cfg) -> None:
    """Raise a ValueError naming the field for configs the baselines cannot build."""
    if not cfg.cameras:
        raise ValueError(f"PolicyConfig.cameras is empty: the {cfg.kind} baseline is visuomotor and tokenizes at "
                         "least one camera; pass cameras=(...) matching the dataset's / env's camera names")
    vision.token_shape(cfg.tokenizer, cfg.image_size)  # raises for an unknown tokenizer or a bad image size


def check_batch(cfg, batch):
    """Validate a training batch; returns its action mask as float32 [B, chunk] (all ones when absent)."""
    n = policy.check_obs(cfg, batch, "batch")
    policy.check_actions(cfg, batch, n)
    mask = batch.get("action_mask")
    return jnp.ones((n, cfg.chunk), jnp.float32) if mask is None else jnp.asarray(mask).astype(jnp.float32)


# ----------------------------------------------------------------------------------------------- tokenizers

def film_goal_dim(cfg):
    """Goal width the tokenizers' FiLM layers take: the same rule as the DiT policy's tokenizers."""
    return cfg.goal_dim if cfg.tokenizer in ("resnet26_film", "conv_stem") else None


def tokenizers_init(key, cfg) -> dict:
    """{"shared": p} when cfg.share_tokenizer, else {camera: p}: one set of weights per camera."""
    names = ("shared",) if cfg.share_tokenizer else cfg.cameras
    kwargs = dict(image_size=cfg.image_size, goal_dim=film_goal_dim(cfg))
    return {name: vision.tokenizer_init(k, cfg.tokenizer, **kwargs)
            for name, k in zip(names, jax.random.split(key, len(names)))}


def camera_tokens(params: dict, cfg, obs, dtype) -> list:
    """Per-camera visual tokens [B, N, C] in cfg.cameras order."""
    goal = obs["goal"].astype(dtype) if film_goal_dim(cfg) is not None else None
    return [vision.tokenizer_apply(params["shared" if cfg.share_tokenizer else cam], obs["images"][cam],
                                   cfg.tokenizer, goal_BG=goal, dtype=dtype) for cam in cfg.cameras]


def proprio(cfg, obs, dtype, *, key=None, train=False):
    """Proprio [B, P] with per-dimension dropout (cfg.proprio_dropout) at train time."""
    return nn.dropout(obs["proprio"].astype(dtype), cfg.proprio_dropout, key=key, train=train)


# ----------------------------------------------------------------------------------------------- DP features

def dp_features_init(key, cfg) -> dict:
    """Diffusion Policy's per-camera encoders: tokenizer trunk + spatial-softmax head (K keypoints -> 64-D)."""
    if cfg.spatial_softmax_kp < 1:
        raise ValueError(f"PolicyConfig.spatial_softmax_kp must be >= 1, got {cfg.spatial_softmax_kp}")
    k_tok, k_kp = jax.random.split(key)
    _, width = vision.token_shape(cfg.tokenizer, cfg.image_size)
    keys = jax.random.split(k_kp, len(cfg.cameras))
    return {"tokenizers": tokenizers_init(k_tok, cfg),
            "keypoints": {cam: spatial_softmax.init(k, width, cfg.spatial_softmax_kp, DP_FEATURE_DIM)
                          for cam, k in zip(cfg.cameras, keys)}}


def dp_features(params: dict, cfg, obs, dtype):
    """Per-camera feature vectors [B, n_cameras, 64]."""
    tokens = camera_tokens(params["tokenizers"], cfg, obs, dtype)
    return jnp.stack([spatial_softmax.apply(params["keypoints"][cam],
                                            spatial_softmax.tokens_to_grid(tok, cfg.image_size))
                      for cam, tok in zip(cfg.cameras, tokens)], axis=1)
