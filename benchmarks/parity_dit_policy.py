"""Numerical parity of ditjax with the PyTorch reference (SudeepDasari/dit-policy) on the same weights.

    python benchmarks/parity_dit_policy.py --reference PATH_TO_DIT_POLICY_CHECKOUT [--device cpu|cuda] [--out FILE]

Builds the reference's own `DiffusionTransformerAgent` from the checkout at PATH (release config: 3 cameras at
224x224, 14-D proprio and actions, chunk 100, width 512, 6 + 6 blocks, ResNet-18 GroupNorm(16) without pooling),
random-initialises it, re-randomises the parameters its init leaves constant (adaLN-Zero gates, zero biases, norm
weights) so every weight matters, converts the state dict with `ditjax.convert.from_dit_policy`, and compares on
the same images, proprio, noisy actions, timesteps and initial DDIM noise:
  observation tokens, encoder output, the noise prediction, and the 10-step DDIM actions (the reference's own
  `get_actions` with diffusers' DDIMScheduler against `ditjax.diffusion.ddim_sample`),
plus the exact round trip `to_dit_policy(from_dit_policy(sd)) == sd`. Both sides run in float32 at the highest
matmul precision (no TF32). Needs torch, torchvision and diffusers; the reference's unused imports (r3m, timm
through its package __init__) are stubbed. Exit status 1 when a tolerance is not met.
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import sys
import time
import types

import numpy as np

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

EPS_RTOL = 1e-4       # issue 9: noise prediction within 1e-4 relative error
ACTIONS_ATOL = 1e-3   # issue 9: 10-step DDIM actions within 1e-3

# name -> (reference agent kwargs, ditjax PolicyConfig overrides of dit_release)
CONFIGS = {
    "release": dict(n_cams=3, image=224, odim=14, ac_dim=14, chunk=100, hidden=512, heads=8, ffn=2048, blocks=6,
                    time_dim=256),
    # A small variant for the unit test; hidden 64 != 512 also exercises the token projection (post_proc.0).
    "small": dict(n_cams=2, image=64, odim=4, ac_dim=4, chunk=8, hidden=64, heads=4, ffn=128, blocks=2,
                  time_dim=32),
}


def import_reference(path: str):
    """Import the reference's diffusion and resnet modules from a checkout, stubbing what they do not need."""
    pkg_dir = os.path.join(os.path.abspath(path), "data4robotics")
    if not os.path.isfile(os.path.join(pkg_dir, "models", "diffusion.py")):
        raise SystemExit(f"--reference {path}: no data4robotics/models/diffusion.py there; pass the root of a "
                         f"SudeepDasari/dit-policy checkout")
    # The package __init__ imports load_pretrained -> models.vit -> timm; register the package without running it.
    pkg = types.ModuleType("data4robotics")
    pkg.__path__ = [pkg_dir]
    sys.modules["data4robotics"] = pkg
    r3m = types.ModuleType("r3m")   # resnet.py imports load_r3m for its R3M class, which the release never builds

    def load_r3m(*_a, **_k):
        raise RuntimeError("r3m is stubbed by parity_dit_policy.py")

    r3m.load_r3m = load_r3m
    sys.modules.setdefault("r3m", r3m)
    # The model modules import neither wandb nor hydra (only the trainers do), and stubs without a __spec__
    # would break diffusers' own optional-package probing, so none are installed here.
    diffusion = importlib.import_module("data4robotics.models.diffusion")
    resnet = importlib.import_module("data4robotics.models.resnet")
    return diffusion, resnet


def build_reference(diffusion_mod, resnet_mod, c: dict):
    """The agent as hydra would instantiate experiments/agent/diffusion.yaml + features/resnet_gn_nopool.yaml."""
    features = resnet_mod.ResNet(size=18, norm_cfg={"name": "group_norm", "num_groups": 16}, weights=None,
                                 restore_path="", avg_pool=False, conv_repeat=0)
    return diffusion_mod.DiffusionTransformerAgent(
        features=features, odim=c["odim"], n_cams=c["n_cams"], use_obs="add_token", ac_dim=c["ac_dim"],
        ac_chunk=c["chunk"], train_diffusion_steps=100, eval_diffusion_steps=10, imgs_per_cam=1, dropout=0.1,
        share_cam_features=False, early_fusion=False, feat_norm=None,
        token_dim=None if c["hidden"] == 512 else c["hidden"],
        noise_net_kwargs=dict(time_dim=c["time_dim"], hidden_dim=c["hidden"], num_blocks=c["blocks"],
                              dim_feedforward=c["ffn"], dropout=0.1, nhead=c["heads"], activation="gelu"))


def ditjax_config(c: dict):
    import ditjax
    return ditjax.PolicyConfig.preset(
        "dit_release", cameras=tuple(f"cam{i}" for i in range(c["n_cams"])), image_size=(c["image"], c["image"]),
        proprio_dim=c["odim"], action_dim=c["ac_dim"], chunk=c["chunk"], d_model=c["hidden"], heads=c["heads"],
        ffn_dim=c["ffn"], enc_layers=c["blocks"], dec_layers=c["blocks"], time_dim=c["time_dim"])


def perturb_constant_params(agent, torch, generator) -> list[str]:
    """Re-randomise parameters that init leaves constant (zero gates and biases, unit norm weights)."""
    changed = []
    with torch.no_grad():
        for name, p in agent.named_parameters():
            if not p.requires_grad or p.numel() < 2 or float(p.std()) > 0:
                continue  # trainable and already random (time_net.w is frozen and skipped here)
            noise = torch.randn(p.shape, generator=generator)
            if p.dim() == 1:
                p.add_(0.1 * noise)
            else:
                p.copy_(noise / np.sqrt(p[0].numel()))
            changed.append(name)
    return changed


def _errors(ours, ref) -> dict:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    if ours.shape != ref.shape:
        raise AssertionError(f"shape mismatch: ditjax {ours.shape}, reference {ref.shape}")
    diff = np.abs(ours - ref)
    scale = float(np.max(np.abs(ref)))
    return {"max_abs": float(diff.max()), "rel": float(diff.max() / max(scale, 1e-30)),
            "rel_l2": float(np.linalg.norm(ours - ref) / max(np.linalg.norm(ref), 1e-30)), "ref_max": scale}


def run_parity(reference: str, *, device: str = "cpu", config: str = "release", batch: int = 2, seed: int = 0,
               steps: int = 10) -> dict:
    """Run both models; returns {"rows": {name: errors}, "round_trip": ..., "meta": ...}."""
    import torch
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.set_float32_matmul_precision("highest")
    import jax
    jax.config.update("jax_default_matmul_precision", "highest")
    import jax.numpy as jnp

    from ditjax import convert, diffusion, dit, policy as policy_mod

    c = CONFIGS[config]
    diffusion_mod, resnet_mod = import_reference(reference)
    torch.manual_seed(seed)
    agent = build_reference(diffusion_mod, resnet_mod, c)
    changed = perturb_constant_params(agent, torch, torch.Generator().manual_seed(seed + 1))
    agent = agent.to(device).eval()
    sd = {k: v.detach().cpu().numpy() for k, v in agent.state_dict().items()}

    cfg = ditjax_config(c)
    t0 = time.perf_counter()
    params = convert.from_dit_policy(sd, cfg)
    convert_s = time.perf_counter() - t0
    back = convert.to_dit_policy(params, cfg, buffers_from=sd)
    rt_keys = sorted(set(back) ^ set(sd))
    rt_diff = {k: float(np.max(np.abs(back[k].astype(np.float64) - sd[k]))) for k in sd if k in back
               and (back[k].shape != sd[k].shape or not np.array_equal(back[k], sd[k]))}
    regenerated = convert.to_dit_policy(params, cfg)   # buffers recomputed instead of copied
    buffer_diff = {k: float(np.max(np.abs(regenerated[k].astype(np.float64) - sd[k])))
                   for k in (convert.PE_KEY, convert.TIME_W_KEY)}

    # Inputs shared by both sides.
    rng = np.random.default_rng(seed)
    n, h, p, a, t_len = batch, c["image"], c["odim"], c["ac_dim"], c["chunk"]
    images = {f"cam{i}": rng.integers(0, 256, (n, h, h, 3), dtype=np.uint8) for i in range(c["n_cams"])}
    proprio = rng.standard_normal((n, p), dtype=np.float32)
    noisy = rng.standard_normal((n, t_len, a), dtype=np.float32)
    timesteps = np.linspace(99, 0, n).round().astype(np.int64)

    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    t_imgs = {k: ((torch.from_numpy(v).permute(0, 3, 1, 2).float() / 255 - mean) / std).to(device)
              for k, v in images.items()}
    t_obs = torch.from_numpy(proprio).to(device)
    with torch.no_grad():
        ref_tokens = agent.tokenize_obs(t_imgs, t_obs)
        ref_enc = agent.noise_net.forward_enc(ref_tokens)
        ref_eps = agent.noise_net.forward_dec(torch.from_numpy(noisy).to(device),
                                              torch.from_numpy(timesteps).to(device), ref_enc)
        # get_actions draws its initial noise with the first torch.randn after this seed: record it first.
        torch.manual_seed(seed + 2)
        x_T = torch.randn(n, t_len, a, device=device)
        torch.manual_seed(seed + 2)
        t0 = time.perf_counter()
        ref_actions = agent.get_actions(t_imgs, t_obs, n_steps=steps)
        ref_sample_s = time.perf_counter() - t0
    ref_tokens, ref_eps, ref_actions = (x.cpu().numpy() for x in (ref_tokens, ref_eps, ref_actions))
    ref_enc_last = ref_enc[-1].transpose(0, 1).cpu().numpy()   # sequence-first -> batch-first
    x_T = x_T.cpu().numpy()

    obs = {"images": {k: jnp.asarray(v) for k, v in images.items()}, "proprio": jnp.asarray(proprio)}
    schedule = diffusion.cosine_schedule(cfg.train_timesteps)

    @jax.jit
    def forward(params, obs, noisy_BTA, t_B):
        tokens = policy_mod.obs_encoder_apply(params, cfg, obs)
        enc = dit.encode(params["noise_net"], tokens, cfg)
        return tokens, enc[-1], dit.decode(params["noise_net"], noisy_BTA, t_B, enc, cfg)

    @jax.jit
    def sample(params, obs, x_T_BTA):
        # policy.sample's body with the initial noise given instead of drawn, so both sides start from x_T.
        enc = dit.encode(params["noise_net"], policy_mod.obs_encoder_apply(params, cfg, obs), cfg)
        return diffusion.ddim_sample(lambda x, t_B, _k: dit.decode(params["noise_net"], x, t_B, enc, cfg),
                                     schedule, x_T_BTA, jax.random.PRNGKey(0), steps=steps)

    tokens, enc_last, eps = jax.block_until_ready(forward(params, obs, jnp.asarray(noisy),
                                                          jnp.asarray(timesteps, jnp.int32)))
    actions = jax.block_until_ready(sample(params, obs, jnp.asarray(x_T)))
    t0 = time.perf_counter()
    jax.block_until_ready(sample(params, obs, jnp.asarray(x_T)))
    jax_sample_s = time.perf_counter() - t0

    rows = {
        "observation tokens": _errors(tokens, ref_tokens),
        "encoder output (last layer)": _errors(enc_last, ref_enc_last),
        f"noise prediction eps (t = {', '.join(map(str, timesteps))})": _errors(eps, ref_eps),
        f"DDIM actions ({steps} steps)": _errors(actions, ref_actions),
    }
    eps_row = rows[next(k for k in rows if k.startswith("noise prediction"))]
    act_row = rows[next(k for k in rows if k.startswith("DDIM"))]
    import diffusers
    meta = {"config": config, "batch": batch, "seed": seed, "torch_device": str(device),
            "jax_backend": jax.default_backend(), "torch": torch.__version__, "jax": jax.__version__,
            "diffusers": diffusers.__version__, "python": platform.python_version(),
            "n_params": int(sum(int(np.prod(v.shape)) for k, v in sd.items()
                                if k not in (convert.PE_KEY, convert.TIME_W_KEY))),
            "n_keys": len(sd), "perturbed": len(changed), "convert_s": convert_s,
            "ref_sample_s": ref_sample_s, "jax_sample_s": jax_sample_s}
    ok = (eps_row["rel"] <= EPS_RTOL and act_row["max_abs"] <= ACTIONS_ATOL and not rt_keys and not rt_diff)
    return {"rows": rows, "round_trip": {"key_set_diff": rt_keys, "value_diff": rt_diff},
            "regenerated_buffers_max_abs": buffer_diff, "meta": meta, "ok": ok}


def markdown(result: dict) -> str:
    m = result["meta"]
    lines = [f"### dit-policy parity ({m['config']} config, batch {m['batch']}, seed {m['seed']})", "",
             f"torch {m['torch']} on {m['torch_device']} (no TF32), jax {m['jax']} on {m['jax_backend']} "
             f"(matmul precision highest), diffusers {m['diffusers']}, Python {m['python']}; "
             f"{m['n_params']:,} parameters in {m['n_keys']} reference keys ({m['perturbed']} constant-initialised "
             f"tensors re-randomised).", "",
             "| quantity | max abs error | relative error (max abs / max abs ref) | relative L2 | max abs ref |",
             "| --- | --- | --- | --- | --- |"]
    for name, e in result["rows"].items():
        lines.append(f"| {name} | {e['max_abs']:.3g} | {e['rel']:.3g} | {e['rel_l2']:.3g} | {e['ref_max']:.3g} |")
    rt = result["round_trip"]
    rt_text = "exact for every key" if not rt["key_set_diff"] and not rt["value_diff"] else \
        f"NOT exact: key-set difference {rt['key_set_diff']}, differing values {rt['value_diff']}"
    buf = ", ".join(f"`{k}` {v:.3g}" for k, v in result["regenerated_buffers_max_abs"].items())
    lines += ["", f"Round trip `to_dit_policy(from_dit_policy(sd), buffers_from=sd) == sd`: {rt_text}. "
              f"Buffers regenerated without `buffers_from`, max abs difference from torch's: {buf}.",
              f"Tolerances: noise prediction relative error <= {EPS_RTOL:g}, DDIM actions max abs error <= "
              f"{ACTIONS_ATOL:g}: **{'PASS' if result['ok'] else 'FAIL'}**.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reference", required=True, help="root of a SudeepDasari/dit-policy checkout")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="torch device for the reference")
    ap.add_argument("--out", help="write the markdown table to this file as well")
    ap.add_argument("--config", default="release", choices=sorted(CONFIGS))
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=10)
    args = ap.parse_args(argv)
    result = run_parity(args.reference, device=args.device, config=args.config, batch=args.batch, seed=args.seed,
                        steps=args.steps)
    text = markdown(result)
    print(text)
    if args.out:
        tmp = args.out + ".tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, args.out)
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
