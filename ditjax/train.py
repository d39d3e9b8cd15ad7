"""Training: one jitted, donated `train_step(state, batch) -> (state, metrics)` and a Python loop around it.

The loop owns data, logging, checkpoints and signals; the step owns the maths. Data parallelism: the batch
is sharded over a 1-D mesh of every device (`data` axis), parameters and optimiser state are replicated, and
XLA inserts the gradient all-reduce. Every random stream is `fold_in(key, step)` and the sampler is a pure
function of (seed, step), so a resumed run replays exactly the batches and noise an uninterrupted one sees.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from ditjax import checkpoint as ckpt_lib
from ditjax.errors import ConfigError, InputError


# Process-wide switch, read when `fit` starts: True (default) has the data thread copy each batch to the device,
# so the loop's thread only dispatches steps and reads metrics; False copies in the loop's thread, as before the
# eighth session (kept for the A/B benchmark row). `batch_transform` runs in the data thread either way.
DEVICE_PUT_IN_THREAD = True


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimiser and loop settings; defaults are the reference's (dit-policy bc_cos_sched.yaml)."""
    steps: int = 100_000
    batch_size: int = 150
    lr: float = 3e-4
    warmup_steps: int = 2000
    lr_schedule: str = "cosine"     # after the warm-up: "cosine" decay to 0, or "constant" (ACT's)
    b1: float = 0.95
    b2: float = 0.999
    eps: float = 1e-8
    weight_decay: float = 1e-6
    decay_only_weights: bool = False  # decay only dense/conv kernels ("w" leaves), not biases, norms, positions
    encoder_weight_decay: float = -1.0  # >= 0: the observation encoder's rate (OBS_ENCODER_KEYS), all its leaves
    grad_clip: float = 1.0          # global-norm clip; 0 disables
    ema: float = 0.0                # EMA decay of params (the cap, with ema_power); 0 disables
    ema_power: float = 0.0          # > 0: decay warms up as 1 - n^-ema_power after n updates (DP's EMAModel)
    augment: bool = True            # random shift/crop on device ("medium" transform)
    seed: int = 0
    save_every: int = 1000
    log_every: int = 25
    eval_every: int = 0             # 0 disables periodic evaluation
    eval_episodes: int = 16
    keep_checkpoints: int = 2
    max_minutes: float = 0.0        # stop (after saving) once this much wall time has passed; 0: no limit
    flat_optimizer: bool = True     # AdamW moments as two flat vectors (see `flat_adamw_update`); same numbers
    device_data: bool = False       # whole dataset in device memory, batches gathered in the step; same batches

    def __post_init__(self):
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(f"TrainConfig.lr_schedule={self.lr_schedule!r}; expected one of {LR_SCHEDULES}")
        if not 0.0 <= self.ema < 1.0:
            raise ConfigError(f"TrainConfig.ema={self.ema}; expected a decay in [0, 1) (0 disables the EMA)")
        if self.ema_power < 0:
            raise ConfigError(f"TrainConfig.ema_power={self.ema_power}; expected >= 0 (0: a fixed decay)")


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class TrainState:
    step: jax.Array                 # int32[]: number of applied updates
    params: Any
    opt_state: Any
    ema: Any                        # EMA params, or None


class NonFiniteLossError(FloatingPointError):
    """The loss or gradients became NaN/Inf; the last good state was saved."""


LR_SCHEDULES = ("cosine", "constant")

# The recommended training of the paper's baselines (its Sec. 5.1 trains each "with the recommended
# hyper-parameters"), which train.py starts from for these presets; flags and --set override them. The DiT
# presets keep TrainConfig's defaults (dit-policy's bc_cos_sched.yaml).
#   act: ACT's imitate_episodes.py: AdamW lr 1e-5 (backbone too), weight decay 1e-4, batch 8, a constant rate,
#       no gradient clipping, no augmentation.
#   dp_unet / dp_transformer: Diffusion Policy's image configs: lr 1e-4 with cosine decay after 500 / 1000
#       warm-up steps, AdamW betas (0.95, 0.999) / (0.9, 0.95), batch 64. Weight decay: the U-Net policy decays
#       every parameter at 1e-6; the transformer's optimiser groups decay only its linear and attention weights
#       at 1e-3 (not biases, LayerNorms or position embeddings) and the whole observation encoder at 1e-6. EMA:
#       DP's EMAModel (power 0.75, at most 0.9999), whose decay is 0 for the first two updates and then
#       1 - n^-0.75 after n updates (0.999 at 10,000).
TRAIN_PRESETS: dict[str, dict] = {
    "act": dict(lr=1e-5, weight_decay=1e-4, batch_size=8, warmup_steps=0, lr_schedule="constant", grad_clip=0.0,
                augment=False),
    "dp_unet": dict(lr=1e-4, b1=0.95, b2=0.999, weight_decay=1e-6, warmup_steps=500, batch_size=64, ema=0.9999,
                    ema_power=0.75),
    "dp_transformer": dict(lr=1e-4, b1=0.9, b2=0.95, weight_decay=1e-3, decay_only_weights=True,
                           encoder_weight_decay=1e-6, warmup_steps=1000, batch_size=64, ema=0.9999, ema_power=0.75),
}

# The observation encoder's subtrees, at the top of a policy's params (per-camera ResNets; DP's keypoint heads).
OBS_ENCODER_KEYS = ("tokenizers", "keypoints")


def weight_decay_tree(cfg: TrainConfig, params):
    """Each leaf's decoupled weight-decay rate (a Python float), by its path: `encoder_weight_decay` (when set)
    for every leaf of the observation encoder, else `weight_decay`, or 0 where `decay_only_weights` spares a
    leaf that is not a dense or conv kernel (params name those "w"; biases, norms and position tables not)."""
    def rate(path, _):
        top = getattr(path[0], "key", None) if path else None
        if cfg.encoder_weight_decay >= 0 and top in OBS_ENCODER_KEYS:
            return cfg.encoder_weight_decay
        if cfg.decay_only_weights and getattr(path[-1], "key", None) != "w":
            return 0.0
        return cfg.weight_decay
    return jax.tree_util.tree_map_with_path(rate, params)


def ema_decay(cfg: TrainConfig, step):
    """The EMA decay for the update after `step` updates: `cfg.ema`, or with `ema_power` DP's warm-up
    min(ema, 1 - step^-power), which is 0 (the EMA copies the params) for the first two updates."""
    if cfg.ema_power <= 0:
        return jnp.float32(cfg.ema)
    n = jnp.asarray(step, jnp.float32)
    warm = 1.0 - jnp.maximum(n, 1.0) ** -cfg.ema_power
    return jnp.where(n <= 1, 0.0, jnp.minimum(warm, cfg.ema)).astype(jnp.float32)


def learning_rate_schedule(cfg: TrainConfig) -> optax.Schedule:
    """Linear warm-up, then cosine decay to 0 (diffusers' get_cosine_schedule_with_warmup) or a constant rate,
    by update count."""
    if cfg.lr_schedule == "constant":
        if cfg.warmup_steps <= 0:
            return optax.constant_schedule(cfg.lr)
        return optax.join_schedules([optax.linear_schedule(0.0, cfg.lr, cfg.warmup_steps),
                                     optax.constant_schedule(cfg.lr)], [cfg.warmup_steps])
    warmup = max(min(cfg.warmup_steps, cfg.steps - 1), 1)
    return optax.warmup_cosine_decay_schedule(0.0, cfg.lr, warmup, max(cfg.steps, warmup + 1), 0.0)


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """AdamW with linear warm-up then cosine decay to 0, after global-norm clipping (the per-leaf form); each
    leaf decays at its `weight_decay_tree` rate."""
    chain = [optax.clip_by_global_norm(cfg.grad_clip)] if cfg.grad_clip > 0 else []
    # optax.adamw's own composition (and state layout), with each leaf's rate from weight_decay_tree.
    chain.append(optax.chain(optax.scale_by_adam(b1=cfg.b1, b2=cfg.b2, eps=cfg.eps), _decayed_weights(cfg),
                             optax.scale_by_learning_rate(learning_rate_schedule(cfg))))
    return optax.chain(*chain)


def _decayed_weights(cfg: TrainConfig) -> optax.GradientTransformation:
    def update(updates, state, params):
        rates = weight_decay_tree(cfg, params)
        return jax.tree_util.tree_map(lambda u, p, r: u + r * p if r else u, updates, params, rates), state
    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


# ---------------------------------------------------------------------------------- flat optimiser state
#
# optax updates each of dit_release's ~460 parameter leaves on its own, and the global norm (taken twice: for
# the metric and for clipping) is one reduction per leaf. On the GPU that is some 2,000 kernels of the 3,300 in
# a training step at the issue-6 shape (ninth-session H100 profile: 1,249 reduction launches, 2,080 kernels
# under 5 us). With `TrainConfig.flat_optimizer` the gradients are concatenated once, the norm, clipping and
# both moments are computed on one vector, and each leaf then takes its slice of the update in one fused
# elementwise pass (with the EMA). Params and EMA stay pytrees, so checkpoints keep their params layout; the
# optimiser state is {"count", "mu", "nu"} with flat moments, which a per-leaf run cannot resume from.

def ravel(tree) -> jax.Array:
    """Every leaf of `tree`, flattened and concatenated in `tree_leaves` order, as one float32 vector."""
    return jnp.concatenate([jnp.ravel(x).astype(jnp.float32) for x in jax.tree_util.tree_leaves(tree)])


def unravel_like(tree, flat: jax.Array):
    """`ravel`'s inverse: slices of `flat` shaped (and typed) as the leaves of `tree`."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    total = sum(x.size for x in leaves)
    if flat.shape != (total,):
        raise ValueError(f"unravel_like: the vector has {flat.size} values, the tree {total}")
    out, offset = [], 0
    for x in leaves:
        out.append(flat[offset:offset + x.size].reshape(x.shape).astype(x.dtype))
        offset += x.size
    return jax.tree_util.tree_unflatten(treedef, out)


def flat_adamw_init(params) -> dict:
    n = sum(x.size for x in jax.tree_util.tree_leaves(params))
    return {"count": jnp.zeros((), jnp.int32), "mu": jnp.zeros((n,), jnp.float32), "nu": jnp.zeros((n,), jnp.float32)}


def flat_adamw_update(cfg: TrainConfig, grads, opt_state: dict, params):
    """One step of `make_optimizer(cfg)`'s maths (clip, Adam, decoupled weight decay, scheduled learning rate)
    on flat moments. Returns (new params tree, new optimiser state, pre-clip global gradient norm)."""
    g = ravel(grads)
    norm = jnp.sqrt(jnp.sum(g * g))
    if cfg.grad_clip > 0:  # optax.clip_by_global_norm: g / |g| * max_norm when |g| >= max_norm
        g = jnp.where(norm < cfg.grad_clip, g, g / norm * cfg.grad_clip)
    count = opt_state["count"]
    mu = cfg.b1 * opt_state["mu"] + (1 - cfg.b1) * g
    nu = cfg.b2 * opt_state["nu"] + (1 - cfg.b2) * g * g
    t = (count + 1).astype(jnp.float32)
    direction = (mu / (1 - cfg.b1 ** t)) / (jnp.sqrt(nu / (1 - cfg.b2 ** t)) + cfg.eps)
    lr = learning_rate_schedule(cfg)(count)
    params = jax.tree_util.tree_map(lambda p, d, r: p - lr * (d + r * p if r else d), params,
                                    unravel_like(params, direction), weight_decay_tree(cfg, params))
    return params, {"count": optax.safe_increment(count), "mu": mu, "nu": nu}, norm


def init_state(policy, cfg: TrainConfig, key) -> TrainState:
    """Fresh params, optimiser state and EMA, built in one compiled program (eager init compiles per shape)."""
    def build(key):
        params = policy.init(key)
        ema = jax.tree_util.tree_map(jnp.copy, params) if cfg.ema > 0 else None
        opt_state = flat_adamw_init(params) if cfg.flat_optimizer else make_optimizer(cfg).init(params)
        return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=opt_state, ema=ema)
    return jax.jit(build)(key)


def make_train_step(policy, cfg: TrainConfig, key) -> Callable:
    """Build `train_step(state, batch) -> (state, metrics)`; jit it with donation (see `jit_train_step`).

    A step whose loss or gradient norm is not finite leaves the state untouched and reports `finite=False`,
    so the loop can save the last good state and stop.
    """
    optimizer = make_optimizer(cfg)
    if cfg.augment:
        from ditjax.data.augment import augment

    def step_fn(state: TrainState, batch):
        step_key = jax.random.fold_in(key, state.step)
        k_aug, k_loss = jax.random.split(step_key)
        if cfg.augment:
            cams = sorted(batch["images"])
            aug_keys = jax.random.split(k_aug, len(cams))
            batch = dict(batch, images={c: augment(k, batch["images"][c]) for c, k in zip(cams, aug_keys)})

        def loss_fn(params):
            return policy.loss(params, batch, k_loss, train=True)

        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        if cfg.flat_optimizer:
            params, opt_state, grad_norm = flat_adamw_update(cfg, grads, state.opt_state, state.params)
        else:
            grad_norm = optax.tree_utils.tree_norm(grads)  # global L2 norm (optax.global_norm is deprecated)
            updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
            params = optax.apply_updates(state.params, updates)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        ema = state.ema
        if ema is not None:
            decay = ema_decay(cfg, state.step)
            ema = jax.tree_util.tree_map(lambda e, p: decay * e + (1 - decay) * p, ema, params)
        new = TrainState(step=state.step + 1, params=params, opt_state=opt_state, ema=ema)
        new = jax.tree_util.tree_map(lambda n, o: jnp.where(finite, n, o), new, state)
        metrics = dict(metrics, loss=loss, grad_norm=grad_norm, finite=finite)
        return new, metrics

    return step_fn


def jit_train_step(step_fn, mesh: Mesh | None = None):
    """jit with the state donated; with a mesh, state replicated and the batch sharded on its leading axis."""
    if mesh is None:
        return jax.jit(step_fn, donate_argnums=0)
    repl = NamedSharding(mesh, P())
    return jax.jit(step_fn, donate_argnums=0, out_shardings=(repl, repl))


def make_mesh(devices=None) -> Mesh:
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("data",))


def maybe_initialize_distributed() -> None:
    """Multi-host: `jax.distributed.initialize()` when a coordinator (or SLURM/OpenMPI job) is configured."""
    if any(v in os.environ for v in ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")) or \
            int(os.environ.get("SLURM_NTASKS", "1")) > 1 or int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1")) > 1:
        jax.distributed.initialize()


def shard_batch(batch, mesh: Mesh):
    """Host batch (this process's rows) -> global arrays sharded along the `data` axis."""
    sharding = NamedSharding(mesh, P("data"))
    return jax.tree_util.tree_map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)


def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, NamedSharding(mesh, P()))


# --------------------------------------------------------------------------------------------- checkpoints

def state_templates(state: TrainState) -> dict:
    return {"params": state.params, "opt_state": state.opt_state, "ema": state.ema}


def save_state(run_dir, state: TrainState, meta: dict, keep: int = 2) -> Path:
    state = jax.device_get(state)
    return ckpt_lib.save(run_dir, int(state.step), state_templates(state), meta, keep=keep)


BEST = "best"
EVAL_CURVE = "eval_curve.png"  # success of the periodic evaluations against the step


def save_best(run_dir, step: int, params, meta: dict) -> Path:
    """The params of the best periodic evaluation, as a checkpoint of its own (`RUN/best/ckpt_<step>`, params
    only, its result under meta["eval"]); `evaluate.py --checkpoint RUN/best` evaluates it. The rotation of the
    run's own checkpoints never touches it."""
    return ckpt_lib.save(Path(run_dir) / BEST, step, {"params": jax.device_get(params)}, meta, keep=1)


def best_meta(run_dir) -> dict | None:
    """The meta of `run_dir/best` (its step and, under "eval", its result), or None where there is none."""
    try:
        meta = ckpt_lib.load_meta(Path(run_dir) / BEST)
    except (ckpt_lib.CheckpointError, FileNotFoundError):
        return None
    return meta if "success" in meta.get("eval", {}) else None


def best_eval_success(run_dir) -> float:
    """The success of `run_dir/best`, or -1 where there is none (so a resumed run keeps its best)."""
    meta = best_meta(run_dir)
    return -1.0 if meta is None else float(meta["eval"]["success"])


def restore_state(run_dir, template: TrainState) -> tuple[TrainState, dict]:
    try:
        trees, meta = ckpt_lib.load(run_dir, state_templates(template))
    except ckpt_lib.CheckpointError as err:
        if "opt_state" not in str(err):
            raise
        flat = isinstance(template.opt_state, dict) and set(template.opt_state) == {"count", "mu", "nu"}
        raise ckpt_lib.CheckpointError(
            f"{err}. The optimiser state does not match: this run uses "
            f"{'flat' if flat else 'per-leaf'} AdamW moments (TrainConfig.flat_optimizer={flat}); resume with "
            f"the setting of the run that wrote the checkpoint") from err
    if template.ema is None and "ema" in meta.get("trees", []):
        raise ckpt_lib.CheckpointError(f"{ckpt_lib.resolve(run_dir)} keeps an EMA of the params: resume with "
                                       f"its EMA decay (TrainConfig.ema) so it is not dropped")
    state = TrainState(step=jnp.asarray(meta["step"], jnp.int32), params=trees["params"],
                       opt_state=trees["opt_state"], ema=trees.get("ema"))
    return state, meta


# --------------------------------------------------------------------------------------------- the loop

class _StopFlag:
    """SIGTERM/SIGINT set a flag; the loop saves and exits cleanly at the next step boundary."""

    def __init__(self):
        self.signum = None
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not in the main thread
                pass
        return self

    def _handle(self, signum, frame):
        if self.signum is not None:  # a second signal: stop now
            raise KeyboardInterrupt
        self.signum = signum

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


class RunFolderError(InputError, FileExistsError):
    """A fresh run aimed at a folder holding another run, or a resume whose settings differ from the run's."""


# TrainConfig fields a resumed run may change: they do not change the numbers of the steps it continues
# (`steps` does change the cosine schedule's end; `fit` says so when it differs).
RESUME_MAY_CHANGE = ("steps", "save_every", "log_every", "eval_every", "eval_episodes", "keep_checkpoints",
                     "max_minutes", "flat_optimizer", "device_data")


def _as_json(obj):
    return json.loads(json.dumps(obj, default=ckpt_lib.json_default))


def check_resume(saved: dict, meta: dict, cfg: TrainConfig, run_dir) -> None:
    """Refuse a resume whose training settings, policy config or normalisation statistics differ from those
    the checkpoint was written with (each would silently make a different run than the one resumed)."""
    diffs = []
    old_cfg, new_cfg = saved.get("train_config"), _as_json(dataclasses.asdict(cfg))
    if old_cfg is not None:
        diffs += [f"{k} {old_cfg[k]!r} -> {new_cfg[k]!r}" for k in new_cfg
                  if k in old_cfg and k not in RESUME_MAY_CHANGE and old_cfg[k] != new_cfg[k]]
    for key in ("policy_config", "stats"):
        if key in saved and key in meta and _as_json(meta[key]) != saved[key]:
            old, new = saved[key], _as_json(meta[key])
            fields = [k for k in old if isinstance(old, dict) and isinstance(new, dict) and old[k] != new.get(k)]
            diffs.append(f"{key} differs" + (f" ({', '.join(fields)})" if fields else ""))
    if diffs:
        raise RunFolderError(f"{run_dir}: cannot resume with other settings than the run's: {'; '.join(diffs)}. "
                             "Resume with the run's settings, or start a new run in another folder")
    if old_cfg is not None and old_cfg.get("steps") != new_cfg["steps"]:
        print(f"resume: steps {old_cfg.get('steps')} -> {new_cfg['steps']}: the learning-rate schedule now ends "
              f"at step {new_cfg['steps']}")


def _prepare_run_folder(run_dir: Path, overwrite: bool) -> None:
    """A fresh run: refuse a folder that holds another run's checkpoints unless `overwrite`, which removes
    them (checkpoints, best, metrics and curves; evaluation folders stay)."""
    old = sorted(run_dir.glob("ckpt_*")) + ([run_dir / BEST] if (run_dir / BEST).exists() else [])
    if not old:
        return
    if not overwrite:
        raise RunFolderError(f"{run_dir} holds another run's checkpoints ({old[-1].name}, ...): pass --resume "
                             "(resume=True) to continue it, --overwrite (overwrite=True) to replace it, or "
                             "another --out")
    for path in old:
        shutil.rmtree(path)
    for name in (ckpt_lib.LATEST, "metrics.jsonl", "loss_curve.png", EVAL_CURVE):
        (run_dir / name).unlink(missing_ok=True)


def _with_init_params(state: TrainState, init_params: Callable | None) -> TrainState:
    if init_params is None:
        return state
    params = init_params(state.params)
    if jax.tree_util.tree_structure(params) != jax.tree_util.tree_structure(state.params):
        raise ValueError("init_params changed the params' structure; it may only replace their values")
    return dataclasses.replace(state, params=params,
                               ema=None if state.ema is None else jax.tree_util.tree_map(jnp.copy, params))


def fit(policy, dataset, cfg: TrainConfig, run_dir, *, meta: dict, resume: bool = False,
        evaluate: Callable | None = None, progress: bool = True, max_steps_this_run: int | None = None,
        batch_transform: Callable | None = None, goal_table=None, overwrite: bool = False,
        init_params: Callable | None = None) -> TrainState:
    """Train `policy` on `dataset` for `cfg.steps` steps, checkpointing into `run_dir`.

    meta: JSON-serialisable run description stored in every checkpoint (policy/train config, stats...).
    evaluate: optional `(params, step) -> dict` called every `cfg.eval_every` steps. Where it returns
        "success", the evaluated params (the EMA if kept) of the best evaluation so far (the later one on a
        tie) are also saved to `run_dir/best` (see `save_best`).
    max_steps_this_run: stop (after saving) once this many steps ran in this call; used to test resume.
    batch_transform: optional host-side hook applied to each numpy batch before it is sharded (in the data
        thread); not with ``cfg.device_data``.
    goal_table: optional float[num_instructions, D]; each batch gets ``goal = goal_table[instruction]``.
    With ``cfg.device_data`` the whole dataset is copied to the device once and each step gathers its batch
    there (`ditjax.data.dataset.gather`): the data thread only draws indices. Same batches as the host path.
    Raises NonFiniteLossError (after saving the last good state) when the loss becomes NaN/Inf; any other
    error inside the loop (an evaluation that fails, say) saves the state reached first, then propagates.
    resume: continue from `run_dir`'s latest checkpoint (refused, `RunFolderError`, if `cfg`, the policy
    config or the statistics in `meta` differ from the run's; `RESUME_MAY_CHANGE` lists what may change).
    Without it, a folder holding checkpoints is refused unless `overwrite`, which deletes them first.
    `meta` gains "train_config" (`cfg`), which a resume checks against.
    init_params: optional `params -> params` applied to a fresh run's initial params (the EMA starts from its
        result), e.g. ImageNet tokenizers: `lambda p: convert.load_tokenizer_weights(p, policy.cfg, path)`.
        A resumed run restores its params instead.
    """
    from ditjax.data import dataset as ds_lib
    from ditjax.metrics_log import MetricsLog

    t_fit = time.perf_counter()
    run_dir = Path(run_dir)
    if cfg.device_data and batch_transform is not None:
        raise ValueError("device_data=True gathers each batch on the device, so a host-side batch_transform "
                         "cannot run; pass goal_table= for goals, or train with device_data=False")
    mesh = make_mesh()
    n_dev = mesh.devices.size
    if cfg.batch_size % n_dev:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the {n_dev} devices; "
                         f"pick a multiple of {n_dev}")
    meta = dict(meta, train_config=dataclasses.asdict(cfg))
    k_init, k_train = jax.random.split(jax.random.PRNGKey(cfg.seed))
    state = init_state(policy, cfg, k_init)
    resumed = False
    if resume:
        try:
            saved = ckpt_lib.load_meta(run_dir)
        except ckpt_lib.CheckpointError as err:
            if any(run_dir.glob("ckpt_*")):
                raise
            print(f"--resume: nothing to resume in {run_dir} ({err}); starting fresh")
            state = _with_init_params(state, init_params)
            _prepare_run_folder(run_dir, overwrite)
        else:
            check_resume(saved, meta, cfg, run_dir)
            state, _ = restore_state(run_dir, state)
            resumed = True
            print(f"resumed from {ckpt_lib.resolve(run_dir)} at step {int(state.step)}")
    else:
        state = _with_init_params(state, init_params)   # before the folder is touched: a bad file loses nothing
        _prepare_run_folder(run_dir, overwrite)
    start = int(state.step)
    if start >= cfg.steps:
        print(f"{run_dir}: already trained for {start} >= {cfg.steps} steps")
        return state
    state = jax.block_until_ready(replicate(state, mesh))
    startup = {"state_s": time.perf_counter() - t_fit}  # where a run's wait before its first step goes
    step_fn = make_train_step(policy, cfg, k_train)
    if cfg.device_data:
        t0 = time.perf_counter()
        arrays = ds_lib.device_arrays(dataset, goal_table)
        _check_device_room(ds_lib.device_bytes(arrays), mesh)
        data = jax.block_until_ready(jax.device_put(arrays, NamedSharding(mesh, P())))
        startup["device_copy_s"] = time.perf_counter() - t0
        chunk = dataset.chunk
        on_device = jit_train_step(lambda st, idx, d: step_fn(st, ds_lib.gather(d, idx, chunk)), mesh)
        train_step = lambda st, idx: on_device(st, idx, data)  # noqa: E731
        source = ds_lib.IndexSource(dataset)
    else:
        train_step = jit_train_step(step_fn, mesh)
        source = dataset
        if goal_table is not None:
            table, user_transform = np.asarray(goal_table), batch_transform

            def batch_transform(batch):
                batch = dict(batch, goal=table[batch["instruction"]])
                return batch if user_transform is None else user_transform(batch)
    log = MetricsLog(run_dir, start_step=start)

    saved_at = {"step": start if resumed else None, "path": ckpt_lib.resolve(run_dir) if resumed else None}

    def save():
        """Checkpoint the state reached, once per step (a second save of a step is skipped)."""
        step = int(jax.device_get(state.step))
        if saved_at["step"] != step:
            saved_at.update(step=step, path=save_state(run_dir, state, meta, keep=cfg.keep_checkpoints))
        return saved_at["path"]

    def finish_step(step, metrics):
        """Read a step's metrics (one step late, so the device stays busy); log; stop on NaN."""
        host = {k: v for k, v in jax.device_get(metrics).items() if np.ndim(v) == 0}
        if not bool(host["finite"]):
            save()
            raise NonFiniteLossError(
                f"loss is {float(host['loss'])} (gradient norm {float(host['grad_norm'])}) at step {step}: "
                f"the update was skipped and the last good state was saved to {run_dir}. "
                f"Lower the learning rate, enable gradient clipping or check the data.")
        return host

    bar = _progress(start, cfg.steps, progress)
    copy_in_thread = DEVICE_PUT_IN_THREAD
    batches = ds_lib.iterate(source, cfg.batch_size, cfg.seed, start, prefetch=2, transform=batch_transform,
                             sharding=NamedSharding(mesh, P("data")) if copy_in_thread else None)  # process's rows
    pending, t_last, ran, windows = None, time.perf_counter(), 0, 0
    best_success = best_eval_success(run_dir) if resume else -1.0
    deadline = time.perf_counter() + 60 * cfg.max_minutes if cfg.max_minutes > 0 else float("inf")
    t_loop = time.perf_counter()
    with _StopFlag() as stop:
        try:
            for step in range(start, cfg.steps):
                batch = next(batches)
                state, metrics = train_step(state, batch if copy_in_thread else shard_batch(batch, mesh))
                if pending is not None:
                    host = finish_step(*pending)
                    if pending[0] == start:  # the first step's metrics are back: compilation is over
                        startup["first_step_s"] = time.perf_counter() - t_loop
                        print("startup: " + ", ".join(f"{k[:-2].replace('_', ' ')} {v:.1f} s"
                                                      for k, v in startup.items()))
                    if (pending[0] + 1) % cfg.log_every == 0:
                        now = time.perf_counter()
                        rate = cfg.log_every / max(now - t_last, 1e-9)
                        t_last = now
                        log.write(dict(host, step=pending[0] + 1, steps_per_s=rate, lr=_lr(cfg, pending[0]),
                                       **({"startup": startup} if windows == 0 else {})))  # run's first row
                        bar.set_postfix(loss=f"{float(host['loss']):.4f}", sps=f"{rate:.2f}")
                        windows += 1
                        if windows == 2:  # the first window holds the compilation; judge the budget on the second
                            warning = budget_warning(cfg, pending[0] + 1, rate, deadline - now)
                            if warning:
                                print(f"\nwarning: {warning}")
                pending = (step, metrics)
                bar.update(1)
                ran += 1
                done = step + 1
                # Evaluate before saving: a kill during the evaluation resumes from the step before, which
                # evaluates again.
                if evaluate is not None and cfg.eval_every and done % cfg.eval_every == 0:
                    params = state.ema if state.ema is not None else state.params
                    result = evaluate(params, done)
                    log.write(dict({f"eval/{k}": v for k, v in result.items()}, step=done))
                    if "success" in result and result["success"] >= best_success:
                        best_success = float(result["success"])
                        save_best(run_dir, done, params, dict(meta, eval=result))
                if cfg.save_every and done % cfg.save_every == 0:
                    finish_step(*pending)
                    save()
                if stop.signum is not None:
                    print(f"\nsignal {stop.signum}: saving at step {done} and stopping")
                    break
                if max_steps_this_run is not None and ran >= max_steps_this_run:
                    break
                if time.perf_counter() > deadline:
                    print(f"\ntime budget of {cfg.max_minutes} min reached: saving at step {done} and stopping")
                    break
            if pending is not None:
                host = finish_step(*pending)
                log.write(dict(host, step=pending[0] + 1, lr=_lr(cfg, pending[0])))
        except NonFiniteLossError:
            raise  # saved already
        except Exception as err:  # keep the steps done (a KeyboardInterrupt, a second signal, stops at once)
            try:
                print(f"\n{type(err).__name__} at step {int(jax.device_get(state.step))}: saved {save()}")
            except Exception as save_err:  # e.g. the state's buffers went with a failed step
                print(f"\ncould not save after {type(err).__name__}: {save_err}")
            raise
        finally:
            bar.close()
            batches.close()
        path = save()
    log.plot()
    reached = list(dict.fromkeys(k for r in log.rows() for k in r if k.startswith("eval/reached/")))  # stage order
    keys = ["eval/success"] + reached
    log.plot_series(keys, name=EVAL_CURVE, title="periodic evaluation: share of episodes vs step",
                    labels=["success"] + [k[len("eval/reached/"):] for k in reached], y_range=(0.0, 1.0))
    print(f"checkpoint: {path}")
    return state


def _check_device_room(nbytes: int, mesh: Mesh) -> None:
    """device_data: refuse a dataset that would take more than half of a device's memory, with the numbers."""
    device = mesh.devices.flat[0]
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    limit = (stats or {}).get("bytes_limit")
    if limit and nbytes > limit // 2:
        raise ValueError(f"device_data=True: the dataset takes {nbytes / 2**30:.2f} GiB, more than half of the "
                         f"{limit / 2**30:.2f} GiB of {device.device_kind}; train with device_data=False (batches "
                         f"streamed from the host) or at a smaller --image-size")


def budget_warning(cfg: TrainConfig, step: int, steps_per_s: float, seconds_left: float) -> str | None:
    """What `fit` prints once when, at the measured rate, `cfg.max_minutes` runs out before `cfg.steps`: the
    cosine schedule would be cut short, with the learning rate still above zero at the stop. None when the
    budget suffices (or there is none)."""
    if cfg.max_minutes <= 0 or steps_per_s <= 0 or cfg.lr_schedule == "constant":  # nothing to cut short
        return None
    end = step + int(steps_per_s * max(seconds_left, 0.0))
    if end >= cfg.steps:
        return None
    return (f"at {steps_per_s:.1f} steps/s the {cfg.max_minutes:g}-minute budget ends near step {end} of {cfg.steps} "
            f"({100 * end / cfg.steps:.0f}% of the schedule; learning rate {_lr(cfg, end):.2e} there, against "
            f"{cfg.lr:.2e} at the peak). To finish the schedule in the budget, set --steps (TrainConfig.steps) to {end} or less")


def _lr(cfg: TrainConfig, step: int) -> float:
    """The cosine schedule's rate at `step`, in Python floats (for messages)."""
    warmup = max(min(cfg.warmup_steps, max(cfg.steps - 1, 0)), 1)
    if step < warmup:
        return cfg.lr * step / warmup
    frac = (step - warmup) / max(cfg.steps - warmup, 1)
    return 0.5 * cfg.lr * (1 + math.cos(math.pi * min(frac, 1.0)))


class _NoBar:
    def update(self, n): pass
    def set_postfix(self, **kw): pass
    def close(self): pass


def _progress(start, total, enabled):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm
    return tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)
