"""FLOPs of one policy query per world, split into tokenizers, encoder and decoder (CPU; traces, runs nothing).

    python benchmarks/query_flops.py [--preset dit_release] [--steps 10]

Counted by `common.model_flops` (matmuls and convolutions on the jaxpr, the ResNet stem as its direct 7x7 conv),
at the release shapes (`common.RELEASE`: 3 cameras at 224x224). The parts are differences of nested programs:
tokens, tokens + encoder, the whole `policy.sample`.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from common import RELEASE, model_flops


def split(preset: str = "dit_release", steps: int = 10) -> dict:
    import ditjax
    from ditjax import dit
    from ditjax.policy import obs_encoder_apply
    cfg = ditjax.PolicyConfig.preset(preset, **RELEASE, compute_dtype="bfloat16")
    policy = ditjax.make_policy(cfg)
    params = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    obs = {"images": {c: jax.ShapeDtypeStruct((1, *cfg.image_size, 3), jnp.uint8) for c in cfg.cameras},
           "proprio": jax.ShapeDtypeStruct((1, cfg.proprio_dim), jnp.float32)}

    def tokens(p, o):
        return obs_encoder_apply(p, cfg, o, dtype=jnp.bfloat16)
    tok = model_flops(lambda: tokens, params, obs)
    enc = model_flops(lambda: lambda p, o: dit.encode(p["noise_net"], tokens(p, o), cfg), params, obs)
    total = model_flops(lambda: lambda p, o: policy.sample(p, o, jax.random.PRNGKey(0), steps=steps), params, obs)
    return {"tokenizers": tok / 1e9, "encoder": (enc - tok) / 1e9, "decoder": (total - enc) / 1e9,
            "total": total / 1e9}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="dit_release")
    ap.add_argument("--steps", type=int, default=10, help="DDIM steps")
    a = ap.parse_args()
    for part, gflop in split(a.preset, a.steps).items():
        print(f"{part:>10}: {gflop:8.2f} GFLOP per world")
