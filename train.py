"""Train a DiT-Block Policy (or a baseline) on MCAP demonstrations.

    python train.py                                   # built-in default: scripted transfer-cube demos, tiny preset
    python train.py --data DIR --preset dit_release --steps 100000 --out runs/NAME
    python train.py --data DIR --out runs/NAME --resume                # continue a killed run exactly
    python train.py --data DIR --out runs/NAME --overwrite             # start that run folder over
    python train.py --data DIR --set d_model=256 --set lr=1e-4         # override PolicyConfig / TrainConfig fields

The run folder gets checkpoints (`ckpt_*/arrays.safetensors` + `meta.json`), `metrics.jsonl` and `loss_curve.png`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

# The built-in default job: small enough to finish on a 2-core CPU in about ten minutes.
DEFAULT_TASK = "aloha_transfer_cube"
DEFAULT_DATA = Path("data/default_aloha_transfer_cube")
DEFAULT_EPISODES = 12
DEFAULT_CAMERAS = ("cam_high", "cam_right_wrist")
DEFAULT_IMAGE_SIZE = (64, 64)
DEFAULT_STEPS = 500
DEFAULT_BATCH = 16


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, help="folder of episode_*.mcap files (default: generate scripted demos)")
    p.add_argument("--preset", default=None, help="policy preset (default: dit_release with --data, tiny without)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<preset>)")
    p.add_argument("--steps", type=int, default=None, help="training steps")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--seed", type=int, default=None, help="training seed (default 0; a resumed run keeps its own)")
    p.add_argument("--cameras", nargs="+", default=None, help="cameras to train on (default: all in the data)")
    p.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="training resolution (default: the data's)")
    p.add_argument("--chunk", type=int, default=None, help="action chunk length H (default: the preset's)")
    p.add_argument("--tokenizer-weights", type=Path, default=None, metavar="FILE",
                   help="torchvision ResNet-18 weights to start every camera's tokenizer from, as the release "
                        "does with ImageNet's (resnet18-f37072fd.pth; .pth or .safetensors; default: random)")
    p.add_argument("--bf16", action="store_true", help="bfloat16 compute (float32 master params)")
    p.add_argument("--ema", type=float, default=None, help="EMA decay of params, e.g. 0.999 (default off)")
    p.add_argument("--no-augment", action="store_true", help="disable the random shift/crop augmentation")
    p.add_argument("--device-data", action="store_true",
                   help="copy the whole dataset to the accelerator once and gather batches there (same batches)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the run folder's latest checkpoint, with the run's training settings "
                        "(flags given change only steps, saving, logging, evaluation and time budget)")
    p.add_argument("--overwrite", action="store_true",
                   help="start over in a run folder that holds checkpoints (they are deleted; the built-in "
                        "default job always does)")
    p.add_argument("--save-every", type=int, default=None)
    p.add_argument("--max-minutes", type=float, default=None, help="stop (after saving) after this wall time")
    p.add_argument("--log-every", type=int, default=None)
    p.add_argument("--skip-bad", action="store_true", help="skip corrupt episodes instead of stopping")
    p.add_argument("--cache", type=Path, default=None, help="decoded-dataset cache folder (default DATA/.cache)")
    p.add_argument("--text-encoder", default="hashed",
                   help="instruction encoder: 'hashed' (built-in, not pretrained) or a Hugging Face BERT folder")
    p.add_argument("--eval-task", default=None, help="task for periodic closed-loop evaluation (default: data's)")
    p.add_argument("--eval-every", type=int, default=None, help="evaluate every N steps (0: never)")
    p.add_argument("--eval-episodes", type=int, default=None)
    p.add_argument("--eval-cublas-gemms", choices=("auto", "on", "off"), nargs="?", const="on", default="auto",
                   help="GPU: compile the periodic evaluation's rollout without XLA's Triton GEMM fusions (as "
                        "evaluate.py --cublas-gemms; 'auto', the default: from 64 episodes)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override any PolicyConfig or TrainConfig field (JSON value), repeatable")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--compile-cache", default=None, metavar="DIR|off",
                   help="persistent XLA compilation cache (default: $DITJAX_COMPILE_CACHE or ~/.cache/ditjax/xla)")
    return p.parse_args(argv)


def _parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def split_overrides(pairs, policy_fields, train_fields):
    """`--set a=b` pairs -> (policy overrides, train overrides), with a clear error for unknown fields."""
    pol, tr = {}, {}
    for pair in pairs:
        if "=" not in pair:
            raise SystemExit(f"--set {pair!r}: expected FIELD=VALUE")
        name, value = pair.split("=", 1)
        value = _parse_value(value)
        if isinstance(value, list):
            value = tuple(value)
        if name in policy_fields:
            pol[name] = value
        elif name in train_fields:
            tr[name] = value
        else:
            raise SystemExit(f"--set {name}: unknown field. PolicyConfig fields: {sorted(policy_fields)}; "
                             f"TrainConfig fields: {sorted(train_fields)}")
    return pol, tr


def ensure_default_data(path: Path) -> Path:
    """Generate the built-in default dataset (scripted transfer-cube demos) unless it is already there."""
    from ditjax.data.episode import episode_paths
    if path.exists() and len(episode_paths(path)) >= DEFAULT_EPISODES:
        print(f"default data: reusing {len(episode_paths(path))} episodes in {path}")
        return path
    from envs.generate import generate
    print(f"default data: generating {DEFAULT_EPISODES} scripted {DEFAULT_TASK} demonstrations into {path}")
    generate(DEFAULT_TASK, DEFAULT_EPISODES, path, cameras=DEFAULT_CAMERAS, image_size=DEFAULT_IMAGE_SIZE, seed=0)
    return path


def _resumed_train_config(run_dir: Path) -> dict:
    """The training settings of the run being resumed (its checkpoint's), so `--resume` needs only the flags
    that change something. Runs written before flat moments became the default (tenth session) have per-leaf
    state and no `flat_optimizer` entry. A folder without a checkpoint gives {}."""
    from ditjax import checkpoint as ckpt_lib
    try:
        meta = ckpt_lib.load_meta(run_dir)
    except (ckpt_lib.CheckpointError, FileNotFoundError):
        return {}
    return {"flat_optimizer": False, **meta.get("train_config", {})}


def base_train_settings(preset: str, resumed: dict, builtin: bool, train_fields) -> dict:
    """TrainConfig fields before the flags: a resumed run's own, else the preset's recommended training
    (`ditjax.train.TRAIN_PRESETS`: the baselines'), else the built-in default job's, else TrainConfig's."""
    from ditjax import train as train_lib
    if resumed:
        return {k: v for k, v in resumed.items() if k in train_fields}
    if builtin:
        return dict(steps=DEFAULT_STEPS, batch_size=DEFAULT_BATCH, warmup_steps=50, save_every=250, lr=1e-3,
                    log_every=10)
    out = dict(train_lib.TRAIN_PRESETS.get(preset, {}))
    if out:
        print(f"preset {preset}: its recommended training ({', '.join(f'{k}={v}' for k, v in out.items())}); "
              "flags and --set override it")
    return out


def action_norm_for(pcfg) -> str | None:
    """ACT normalises actions by mean / std; the DiT and Diffusion Policy map them to [-1, 1] (the data's
    default statistics, None)."""
    return "gaussian" if pcfg.kind == "act" else None


def _tokenizer_init(path, pcfg, resumed: dict):
    """(init_params for fit, meta entry) for --tokenizer-weights; the file is read and checked against the
    config's tokenizer now (`pcfg`, before the data is known), before anything is generated or written."""
    if path is None:
        return None, None
    if resumed:
        print(f"--tokenizer-weights {path}: not used, the resumed run restores its own params")
        return None, None
    if not path.is_file():
        from ditjax.errors import InputError
        raise InputError(f"--tokenizer-weights {path}: no such file")
    import jax
    import ditjax
    from ditjax import checkpoint as ckpt_lib
    from ditjax import convert, torchload
    state = torchload.load_state_dict(path)
    template = jax.eval_shape(ditjax.make_policy(pcfg).init, jax.random.PRNGKey(0))
    convert.load_tokenizer_weights(template, pcfg, state)   # raises ConversionError naming what does not fit
    record = ckpt_lib.file_record(path)
    print(f"tokenizers start from {path} (sha256 {record['sha256'][:12]})")
    return (lambda params: convert.load_tokenizer_weights(params, pcfg, state)), record


def main(argv=None):
    args = parse_args(argv)
    from ditjax import compile_cache, xla_cpu
    xla_cpu.set_cpu_flags()  # before any backend starts: the XLA:CPU hang workaround and fusion setting
    compile_cache.enable(args.compile_cache)
    from ditjax.train import TrainConfig, maybe_initialize_distributed
    maybe_initialize_distributed()
    import ditjax
    from ditjax import train as train_lib
    from ditjax import data as ds_lib
    from ditjax.data.normalize import stats_to_dict

    builtin = args.data is None
    preset = args.preset or ("tiny" if builtin else "dit_release")
    ditjax.PolicyConfig.preset(preset)  # an unknown preset fails here, before any data is generated
    out = args.out or Path("runs") / (f"default_{preset}" if builtin else preset)
    policy_fields = {f.name for f in dataclasses.fields(ditjax.PolicyConfig)}
    train_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    pol_over, tr_over = split_overrides(args.set, policy_fields, train_fields)
    resumed = _resumed_train_config(out) if args.resume else {}
    # The config before the data is known (a placeholder camera): its kind and tokenizer do not depend on the
    # data, so a bad weights file is refused before any is generated.
    early_cfg = ditjax.PolicyConfig.preset(preset, **{"cameras": ("camera",), **pol_over})
    init_params, weights_meta = _tokenizer_init(args.tokenizer_weights, early_cfg, resumed)
    data_dir = ensure_default_data(DEFAULT_DATA) if builtin else args.data
    if not data_dir.exists():
        raise SystemExit(f"--data {data_dir}: no such folder")

    paths = ds_lib.episode_paths(data_dir)
    if not paths:
        raise SystemExit(f"--data {data_dir}: no episode_*.mcap files")
    first = ds_lib.read_episode_info(paths[0])
    cameras = tuple(args.cameras) if args.cameras else first.cameras
    image_size = tuple(args.image_size) if args.image_size else tuple(first.image_shapes[cameras[0]])
    chunk = args.chunk or pol_over.get("chunk") or ditjax.PolicyConfig.preset(preset).chunk
    t_data = time.perf_counter()
    dataset = ds_lib.load_dataset(data_dir, image_size=image_size, chunk=chunk, cameras=cameras,
                                  cache_dir=args.cache, skip_bad=args.skip_bad,
                                  action_norm=action_norm_for(early_cfg))
    t_data = time.perf_counter() - t_data
    cfg_kwargs = dict(cameras=dataset.cameras, image_size=dataset.image_size,
                      proprio_dim=dataset.manifest["proprio_dim"], action_dim=dataset.manifest["action_dim"])
    if args.chunk:
        cfg_kwargs["chunk"] = args.chunk
    if args.bf16:
        cfg_kwargs["compute_dtype"] = "bfloat16"
    cfg_kwargs.update(pol_over)
    pcfg = ditjax.PolicyConfig.preset(preset, **cfg_kwargs)
    if pcfg.chunk != dataset.chunk:
        raise SystemExit(f"policy chunk {pcfg.chunk} != dataset chunk {dataset.chunk}; pass --chunk")

    tr_kwargs = base_train_settings(preset, resumed, builtin, train_fields)
    for name, value in (("seed", args.seed), ("steps", args.steps), ("batch_size", args.batch_size), ("lr", args.lr),
                        ("ema", args.ema), ("save_every", args.save_every), ("log_every", args.log_every),
                        ("eval_every", args.eval_every), ("eval_episodes", args.eval_episodes),
                        ("max_minutes", args.max_minutes)):
        if value is not None:
            tr_kwargs[name] = value
    if args.no_augment:
        tr_kwargs["augment"] = False
    if args.device_data:
        tr_kwargs["device_data"] = True
    tr_kwargs.update(tr_over)
    tcfg = TrainConfig(**tr_kwargs)

    goal_table = None
    if pcfg.goal_dim:
        from ditjax.text import load_text_encoder
        encoder = load_text_encoder(args.text_encoder)
        goal_table = encoder.encode(list(dataset.instructions))
        if goal_table.shape[1] != pcfg.goal_dim:
            raise SystemExit(f"text encoder {args.text_encoder} gives {goal_table.shape[1]}-D embeddings, "
                             f"the policy expects goal_dim={pcfg.goal_dim}; pass --set goal_dim="
                             f"{goal_table.shape[1]}")

    policy = ditjax.make_policy(pcfg)
    meta = {"policy_config": dataclasses.asdict(pcfg), "train_config": dataclasses.asdict(tcfg),
            "stats": stats_to_dict(dataset.stats), "task": first.task, "instructions": list(dataset.instructions),
            "data": str(data_dir), "fps": dataset.fps, "text_encoder": args.text_encoder if pcfg.goal_dim else None}
    if weights_meta:
        meta["tokenizer_weights"] = weights_meta
    evaluate = None
    if tcfg.eval_every:
        from ditjax.evaluation import make_periodic_eval
        from ditjax.rollout import gemm_options
        evaluate = make_periodic_eval(policy, meta, task=args.eval_task or first.task,
                                      episodes=tcfg.eval_episodes, goal_table=goal_table,
                                      compiler_options=gemm_options(args.eval_cublas_gemms, tcfg.eval_episodes))

    import jax
    n = ditjax.count_params(jax.eval_shape(policy.init, jax.random.PRNGKey(0)))
    print(f"preset {preset}: {n / 1e6:.2f}M parameters, cameras {pcfg.cameras}, images {pcfg.image_size}, "
          f"chunk {pcfg.chunk}; {len(dataset)} samples from {dataset.num_episodes} episodes (loaded in {t_data:.1f} s); "
          f"run folder {out}")
    try:
        train_lib.fit(policy, dataset, tcfg, out, meta=meta, resume=args.resume, evaluate=evaluate,
                      progress=not args.no_progress, goal_table=goal_table, overwrite=args.overwrite or builtin,
                      init_params=init_params)
    except train_lib.NonFiniteLossError as err:
        print(f"stopped: {err}", file=sys.stderr)
        return 2
    for what, curve in (("loss curve", out / "loss_curve.png"), ("evaluation curve", out / train_lib.EVAL_CURVE)):
        if curve.exists():
            print(f"{what}: {curve}")
    best = train_lib.best_meta(out)
    if best is not None:
        print(f"best periodic evaluation: step {best['step']}, success {best['eval']['success']:.3f} "
              f"(evaluate it with: python evaluate.py --checkpoint {out / train_lib.BEST})")
    return 0


if __name__ == "__main__":
    from ditjax.errors import run_main
    sys.exit(run_main(main))
