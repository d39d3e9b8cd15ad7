"""Baseline policies of the DiT-Block Policy paper (Sec. 5.1) behind the same `Policy` interface.

    cfg = ditjax.PolicyConfig.preset("dp_unet", cameras=("cam_high",), image_size=(224, 224),
                                     proprio_dim=14, action_dim=14, chunk=16)
    policy = ditjax.make_policy(cfg)     # dispatches here for kind "act" | "dp_unet" | "dp_transformer"

  act             ACT (Zhao et al. 2023) without the CVAE latent: DETR encoder-decoder regressing the chunk (L1).
  dp_unet         Diffusion Policy (Chi et al. 2023), CNN: ResNet-18 + spatial softmax features, 1-D U-Net.
  dp_transformer  Diffusion Policy, transformer: causal decoder cross-attending to observation tokens.
"""

from __future__ import annotations

from ditjax.baselines import act, dp_transformer, dp_unet

BASELINE_KINDS = ("act", "dp_unet", "dp_transformer")

# Overrides of PolicyConfig fields (defaults there are the DiT release), merged by PolicyConfig.preset.
_ACT = dict(kind="act", tokenizer="resnet18_gn", d_model=512, heads=8, ffn_dim=3200, enc_layers=4, dec_layers=7,
            dropout=0.1, proprio_dropout=0.0, token_dropout=0.0, obs_pos="sinusoidal", chunk=100)
_DP_UNET = dict(kind="dp_unet", tokenizer="resnet18_gn", unet_dims=(256, 512, 1024), unet_kernel=5,
                spatial_softmax_kp=32, train_timesteps=100, sample_steps=10, proprio_dropout=0.0,
                token_dropout=0.0, dropout=0.0, chunk=16)
_DP_TRANSFORMER = dict(kind="dp_transformer", tokenizer="resnet18_gn", d_model=256, heads=4, ffn_dim=1024,
                       enc_layers=0, dec_layers=8, dropout=0.3, spatial_softmax_kp=32, train_timesteps=100,
                       sample_steps=10, proprio_dropout=0.0, token_dropout=0.0, chunk=10)
# Test / CPU-demo sizes: conv-stem tokenizer, 64x64 images, 8-step chunks, no dropout (CPU compile time).
_TINY = dict(tokenizer="conv_stem", image_size=(64, 64), proprio_dim=4, action_dim=4, chunk=8, sample_steps=5,
             dropout=0.0)

BASELINE_PRESETS: dict[str, dict] = {
    "act": _ACT,
    "dp_unet": _DP_UNET,
    "dp_transformer": _DP_TRANSFORMER,
    "tiny_act": dict(_ACT, **_TINY, d_model=64, heads=4, ffn_dim=128, enc_layers=1, dec_layers=1),
    "tiny_dp_unet": dict(_DP_UNET, **_TINY, unet_dims=(16, 32), unet_kernel=3, spatial_softmax_kp=8),
    "tiny_dp_transformer": dict(_DP_TRANSFORMER, **_TINY, d_model=32, heads=4, ffn_dim=64, dec_layers=1,
                                spatial_softmax_kp=8),
}

_MAKERS = {"act": act.make, "dp_unet": dp_unet.make, "dp_transformer": dp_transformer.make}


def make_baseline(cfg):
    """`Policy(cfg, init, loss, sample)` for a baseline kind ("act", "dp_unet", "dp_transformer")."""
    maker = _MAKERS.get(getattr(cfg, "kind", None))
    if maker is None:
        raise ValueError(f"make_baseline: PolicyConfig.kind={getattr(cfg, 'kind', None)!r} is not a baseline; "
                         f"expected one of {BASELINE_KINDS} (kind 'dit' is built by ditjax.make_policy)")
    return maker(cfg)


__all__ = ["BASELINE_KINDS", "BASELINE_PRESETS", "make_baseline", "act", "dp_unet", "dp_transformer"]
