"""The DiT-Block Policy: config + presets, observation tokens, and the pure `Policy` functions.

    cfg = PolicyConfig.preset("dit_release", cameras=("cam_high", "cam_low", "cam_right_wrist"),
                              image_size=(224, 224), proprio_dim=14, action_dim=14, chunk=100)
    policy = make_policy(cfg)
    params = policy.init(key)
    loss, metrics = policy.loss(params, batch, key)
    actions = policy.sample(params, obs, key, steps=None)   # jit with static_argnames="steps"

Top-level param map, our path -> reference key (SudeepDasari/dit-policy `DiffusionTransformerAgent`):
  tokenizers/<cameras[i]>/...  -> visual_features.i._model... (torchvision names; "shared" when share_tokenizer)
  obs_proc                     -> _obs_proc.1 (proprio Linear after per-dimension Dropout(0.2))
  obs_proj                     -> post_proc.0 (only when the tokenizer width differs from d_model)
  goal_proj                    -> none (paper: the goal embedding also enters as one observation token)
  noise_net/...                -> noise_net... (see `ditjax.dit`)
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp

from ditjax import diffusion, dit, fused_decoder, nn, vision
from ditjax.errors import ConfigError

KINDS = ("dit", "act", "dp_unet", "dp_transformer")
COMPUTE_DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Everything that defines a policy's architecture and diffusion process; defaults are `dit_release`."""
    kind: str = "dit"
    cameras: tuple[str, ...] = ()
    image_size: tuple[int, int] = (224, 224)
    proprio_dim: int = 14                 # 0: no proprioception token
    action_dim: int = 14
    chunk: int = 100
    tokenizer: str = "resnet18_gn"
    share_tokenizer: bool = False         # release: one ResNet per camera
    d_model: int = 512
    heads: int = 8
    ffn_dim: int = 2048
    enc_layers: int = 6
    dec_layers: int = 6
    dropout: float = 0.1                  # attention, FFN and residual dropout in the noise net
    token_dropout: float = 0.1            # dropout on all observation tokens (reference `post_proc`)
    proprio_dropout: float = 0.2          # per-dimension dropout on proprioception (paper Sec. 3.2)
    obs_pos: str = "sinusoidal"           # "sinusoidal" (release, on queries/keys) | "learned" (paper, on tokens)
    decoder: str = "adaln_zero"           # | "cross_attn" | "in_context" | "adaln_nonzero"
    time_dim: int = 256
    train_timesteps: int = 100
    sample_steps: int = 10
    goal_dim: int | None = None           # width of the goal (instruction) embedding, e.g. 768 for DistilBERT
    compute_dtype: str = "float32"        # "bfloat16": bf16 activations and param copies, f32 master params/loss
    # baselines (ditjax.baselines)
    unet_dims: tuple[int, ...] = (256, 512, 1024)
    unet_kernel: int = 5
    spatial_softmax_kp: int = 32

    def __post_init__(self):
        # Accept lists from JSON / CLI, store tuples so the config stays hashable (it is closed over by jit).
        for name in ("cameras", "image_size", "unet_dims"):
            value = getattr(self, name)
            if isinstance(value, str) or not hasattr(value, "__iter__"):
                if name == "image_size" and isinstance(value, int):
                    value = (value, value)
                else:
                    raise ConfigError(f"PolicyConfig.{name} must be a sequence, got {value!r}")
            object.__setattr__(self, name, tuple(value))
        if self.kind not in KINDS:
            raise ConfigError(f"PolicyConfig.kind={self.kind!r} is unknown; expected one of {KINDS}")
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ConfigError(f"PolicyConfig.compute_dtype={self.compute_dtype!r}; expected one of {COMPUTE_DTYPES}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ConfigError(f"PolicyConfig.cameras has duplicates: {self.cameras}")
        for name in ("action_dim", "chunk", "train_timesteps", "sample_steps", "d_model", "heads"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"PolicyConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.proprio_dim < 0:
            raise ConfigError(f"PolicyConfig.proprio_dim must be >= 0 (0 = no proprioception), got {self.proprio_dim}")
        if self.sample_steps > self.train_timesteps:
            raise ConfigError(f"PolicyConfig.sample_steps={self.sample_steps} exceeds train_timesteps="
                             f"{self.train_timesteps}; DDIM cannot take more steps than the training schedule has")
        if self.goal_dim is not None and self.goal_dim < 1:
            raise ConfigError(f"PolicyConfig.goal_dim must be a positive int or None, got {self.goal_dim}")
        if self.tokenizer == "resnet26_film" and self.goal_dim is None:
            raise ConfigError("PolicyConfig: tokenizer 'resnet26_film' is FiLM-conditioned on a goal; set goal_dim "
                             "(e.g. 768 for DistilBERT instruction embeddings) or use tokenizer 'resnet18_gn'")
        for name in ("dropout", "token_dropout", "proprio_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ConfigError(f"PolicyConfig.{name} must be in [0, 1), got {getattr(self, name)}")

    @classmethod
    def preset(cls, name: str, **overrides) -> "PolicyConfig":
        """A named preset (see PRESETS) with field overrides, e.g. preset("tiny", cameras=("cam",))."""
        presets = all_presets()
        if name not in presets:
            raise ConfigError(f"unknown policy preset {name!r}; available presets: {sorted(presets)}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise ConfigError(f"PolicyConfig.preset({name!r}): unknown field(s) {unknown}; valid fields: "
                             f"{sorted(fields)}")
        return cls(**{**presets[name], **overrides})

    def to_dict(self) -> dict:
        """JSON-serialisable form; PolicyConfig(**d) rebuilds it."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


_TINY = dict(tokenizer="conv_stem", image_size=(64, 64), proprio_dim=4, action_dim=4, chunk=8, d_model=32,
             heads=4, ffn_dim=64, enc_layers=2, dec_layers=2, time_dim=32, train_timesteps=100, sample_steps=5,
             unet_dims=(16, 32), unet_kernel=3, spatial_softmax_kp=8, dropout=0.0, token_dropout=0.0)

PRESETS: dict[str, dict] = {
    # Reference release (dit-policy experiments/agent/diffusion.yaml + features/resnet_gn_nopool.yaml).
    "dit_release": {},
    # Paper Sec. 3: ResNet-26 tokenizers FiLM-conditioned on a DistilBERT goal, learned positions.
    "dit_paper": dict(tokenizer="resnet26_film", goal_dim=768, obs_pos="learned"),
    "tiny": _TINY,
    # Paper Table 3 attention ablations, otherwise the release setup.
    "dit_cross_attn": dict(decoder="cross_attn"),
    "dit_in_context": dict(decoder="in_context"),
    "dit_adaln_nonzero": dict(decoder="adaln_nonzero"),
    # Paper Table 4 "No ResNet": conv stems, transformer deepened to the paper's ~85M parameters.
    "dit_no_resnet": dict(tokenizer="conv_stem", enc_layers=10, dec_layers=10),
    # Baselines (paper Sec. 5.1): act, dp_unet, dp_transformer, tiny_* live in ditjax.baselines.BASELINE_PRESETS.
}


def all_presets() -> dict[str, dict]:
    """The DiT presets here plus the baselines' (imported lazily: the baselines import this module)."""
    from ditjax.baselines import BASELINE_PRESETS
    return {**BASELINE_PRESETS, **PRESETS}


def register_preset(name: str, **fields) -> None:
    """Add a preset (e.g. from ditjax.baselines); refuses to overwrite an existing name."""
    if name in PRESETS:
        raise ValueError(f"policy preset {name!r} already exists")
    PolicyConfig(**fields)  # validate now, not at first use
    PRESETS[name] = dict(fields)


class Policy(NamedTuple):
    cfg: PolicyConfig
    init: Callable      # (key) -> params
    loss: Callable      # (params, batch, key, *, train=True) -> (loss, metrics dict)
    # (params, obs, key, *, steps=None) -> actions [B, chunk, A] (normalised space); key: one, or one per row
    sample: Callable


def count_params(params) -> int:
    """Number of scalar parameters in a params pytree."""
    return nn.count_params(params)


def compute_dtype(cfg: PolicyConfig):
    return jnp.bfloat16 if cfg.compute_dtype == "bfloat16" else jnp.float32


def inference_params(cfg: PolicyConfig, params):
    """The params as `sample` computes with them: bf16 copies of every floating leaf under bf16 compute.

    `sample` casts f32 master params itself on every call (one convert per leaf, about 460 for dit_release);
    passing these instead does that once. The numbers are identical: the cast inside becomes a no-op.
    Under f32 compute the params are returned as they are. Keep the f32 params for training and checkpoints.
    """
    dtype = compute_dtype(cfg)
    return nn.cast_tree(params, dtype) if dtype != jnp.float32 else params


# ----------------------------------------------------------------------------------------------- input checks

def _batch_size(x, what: str) -> int:
    if not hasattr(x, "shape") or len(x.shape) < 1:
        raise ValueError(f"{what} must be an array with a leading batch axis, got {type(x).__name__}")
    return int(x.shape[0])


def check_obs(cfg: PolicyConfig, obs, where: str = "obs") -> int:
    """Validate an observation dict against cfg; returns the batch size. Extra cameras are ignored."""
    if not isinstance(obs, Mapping) or not isinstance(obs.get("images"), Mapping):
        raise ValueError(f"{where} must be a dict with 'images' = {{camera: uint8[B, H, W, 3]}}, 'proprio' and "
                         f"optionally 'goal'; got {type(obs).__name__} with keys "
                         f"{sorted(obs) if isinstance(obs, Mapping) else '-'}")
    images = obs["images"]
    missing = [c for c in cfg.cameras if c not in images]
    if missing:
        raise ValueError(f"{where}['images'] lacks camera(s) {missing}: the policy was configured with cameras="
                         f"{cfg.cameras} but the batch has {sorted(images)}. Render/load those cameras or set "
                         f"PolicyConfig.cameras to the ones you have.")
    batch = None
    h, w = cfg.image_size
    for cam in cfg.cameras:
        img = images[cam]
        b = _batch_size(img, f"{where}['images'][{cam!r}]")
        if img.dtype != jnp.uint8:
            raise ValueError(f"{where}['images'][{cam!r}] must be uint8 in [0, 255] (normalised inside the "
                             f"model), got dtype {img.dtype}; pass the raw camera frames")
        if tuple(img.shape[1:]) != (h, w, 3):
            raise ValueError(f"{where}['images'][{cam!r}] must have shape [B, {h}, {w}, 3] (PolicyConfig."
                             f"image_size={cfg.image_size}, NHWC RGB), got {tuple(img.shape)}; resize the images "
                             f"or change image_size")
        batch = b if batch is None else batch
        if b != batch:
            raise ValueError(f"{where}: camera {cam!r} has batch size {b}, other inputs have {batch}")
    if cfg.proprio_dim:
        if "proprio" not in obs:
            raise ValueError(f"{where} has no 'proprio' but PolicyConfig.proprio_dim={cfg.proprio_dim}; pass "
                             f"normalised proprio float[B, {cfg.proprio_dim}] or set proprio_dim=0")
        p = obs["proprio"]
        b = _batch_size(p, f"{where}['proprio']")
        if tuple(p.shape) != (b, cfg.proprio_dim) or not jnp.issubdtype(p.dtype, jnp.floating):
            raise ValueError(f"{where}['proprio'] must be float[B, {cfg.proprio_dim}] (PolicyConfig.proprio_dim), "
                             f"got {p.dtype}{list(p.shape)}")
        batch = b if batch is None else batch
        if b != batch:
            raise ValueError(f"{where}['proprio'] has batch size {b}, the images have {batch}")
    if cfg.goal_dim is not None:
        g = obs.get("goal")
        if g is None:
            raise ValueError(f"{where} has no 'goal' but the policy is goal-conditioned (PolicyConfig.goal_dim="
                             f"{cfg.goal_dim}); pass the instruction embedding as goal float[B, {cfg.goal_dim}]")
        if tuple(g.shape) != (batch, cfg.goal_dim):
            raise ValueError(f"{where}['goal'] must have shape [B, G] = [{batch}, {cfg.goal_dim}] (PolicyConfig."
                             f"goal_dim), got {list(g.shape)}")
    if batch is None:
        raise ValueError(f"{where}: no cameras and no proprio, so there is nothing to condition on")
    return batch


def check_actions(cfg: PolicyConfig, batch, n: int, where: str = "batch") -> None:
    """Validate batch['actions'] (and batch['action_mask'] when present) against cfg and batch size n."""
    if "actions" not in batch:
        raise ValueError(f"{where} has no 'actions'; the loss needs normalised actions float[B, {cfg.chunk}, "
                         f"{cfg.action_dim}]")
    a = batch["actions"]
    if tuple(a.shape) != (n, cfg.chunk, cfg.action_dim):
        raise ValueError(f"{where}['actions'] must have shape [B, chunk, A] = [{n}, {cfg.chunk}, {cfg.action_dim}] "
                         f"(PolicyConfig.chunk / action_dim), got {list(a.shape)}")
    m = batch.get("action_mask")
    if m is not None and tuple(m.shape) != (n, cfg.chunk):
        raise ValueError(f"{where}['action_mask'] must have shape [B, chunk] = [{n}, {cfg.chunk}] (True/1 = a real "
                         f"action, False/0 = padding past the episode end), got {list(m.shape)}")


# ----------------------------------------------------------------------------------------------- observation tokens

def _film_goal_dim(cfg: PolicyConfig):
    """Goal width the tokenizer FiLM layers take (resnet26_film always; conv_stem when a goal exists)."""
    return cfg.goal_dim if cfg.tokenizer in ("resnet26_film", "conv_stem") else None


def obs_tokens_shape(cfg: PolicyConfig) -> tuple[int, int]:
    """(n_tokens, width before projection) of the observation tokens: images, then proprio, then goal."""
    n_img, width = vision.token_shape(cfg.tokenizer, cfg.image_size)
    return n_img * len(cfg.cameras) + (cfg.proprio_dim > 0) + (cfg.goal_dim is not None), width


def obs_encoder_init(key, cfg: PolicyConfig) -> dict:
    """Per-camera tokenizers, proprio/goal token projections and the optional projection to d_model."""
    n_tokens, width = obs_tokens_shape(cfg)
    k_tok, k_obs, k_goal, k_proj = jax.random.split(key, 4)
    names = ("shared",) if cfg.share_tokenizer else cfg.cameras
    tok_kwargs = dict(image_size=cfg.image_size, goal_dim=_film_goal_dim(cfg))
    toks = nn.init_each(lambda k: vision.tokenizer_init(k, cfg.tokenizer, **tok_kwargs),
                        jax.random.split(k_tok, len(names)))
    params = {"tokenizers": dict(zip(names, toks))}
    if cfg.proprio_dim:
        params["obs_proc"] = nn.dense_init(k_obs, cfg.proprio_dim, width, init="torch")
    if cfg.goal_dim is not None:
        params["goal_proj"] = nn.dense_init(k_goal, cfg.goal_dim, width, init="torch")
    if width != cfg.d_model:
        params["obs_proj"] = nn.dense_init(k_proj, width, cfg.d_model, init="torch")
    return params


def obs_encoder_apply(params, cfg: PolicyConfig, obs, *, key=None, train: bool = False, dtype=jnp.float32,
                      vmap_cameras: bool = False):
    """Observation dict -> tokens [B, N, d_model]: camera tokens in cfg.cameras order, proprio token, goal token.

    vmap_cameras: run the per-camera tokenizers as one program vmapped over camera-stacked weights (grouped
    convolutions: a third of the kernel launches for 3 cameras; the same numbers up to round-off).
    """
    k_prop, k_tok = (None, None) if key is None else jax.random.split(key)
    goal = obs.get("goal") if cfg.goal_dim is not None else None
    film_goal = goal.astype(dtype) if goal is not None and _film_goal_dim(cfg) else None

    def tokenize(p, img):
        return vision.tokenizer_apply(p, img, cfg.tokenizer, goal_BG=film_goal, dtype=dtype, inference=not train)

    if vmap_cameras and not cfg.share_tokenizer and len(cfg.cameras) > 1:
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[params["tokenizers"][c] for c in cfg.cameras])
        tokens = list(jax.vmap(tokenize)(stacked, jnp.stack([obs["images"][c] for c in cfg.cameras])))
    else:
        tokens = [tokenize(params["tokenizers"]["shared" if cfg.share_tokenizer else cam], obs["images"][cam])
                  for cam in cfg.cameras]
    if cfg.proprio_dim:
        # Per-dimension observation dropout (paper Sec. 3.2), then one linear token (reference `_obs_proc`).
        prop = nn.dropout(obs["proprio"].astype(dtype), cfg.proprio_dropout, key=k_prop, train=train)
        tokens.append(nn.dense(params["obs_proc"], prop)[:, None])
    if goal is not None:
        tokens.append(nn.dense(params["goal_proj"], goal.astype(dtype))[:, None])
    x = jnp.concatenate(tokens, axis=1)
    if "obs_proj" in params:
        x = nn.dense(params["obs_proj"], x)
    return nn.dropout(x, cfg.token_dropout, key=k_tok, train=train)


# ----------------------------------------------------------------------------------------------- the DiT policy

def hold_padding(actions_BTA, mask_BT):
    """Replace padded steps by the nearest earlier valid action (else the next valid one, else zeros).

    The reference's data loader pads chunk tails by repeating the last action; doing it here as well makes the
    loss independent of whatever values a caller put in padded steps (they get exactly zero gradient) while the
    network still sees a plausible full chunk, as at sampling time.
    """
    valid = mask_BT.astype(bool)
    t = actions_BTA.shape[1]
    idx = jnp.arange(t)
    prev = jax.lax.cummax(jnp.where(valid, idx, -1), axis=1)
    nxt = jax.lax.cummin(jnp.where(valid, idx, t), axis=1, reverse=True)
    src = jnp.where(prev >= 0, prev, nxt)
    held = jnp.take_along_axis(actions_BTA, jnp.clip(src, 0, t - 1)[..., None], axis=1)
    return jnp.where(valid[..., None], actions_BTA, jnp.where((src < t)[..., None], held, 0.0))


def _make_dit(cfg: PolicyConfig) -> Policy:
    if not cfg.cameras:
        raise ValueError("PolicyConfig.cameras is empty: the DiT policy tokenizes at least one camera; pass "
                         "cameras=(...) to PolicyConfig.preset, matching the dataset's / env's camera names")
    dit.check_config(cfg)
    n_tokens, _ = obs_tokens_shape(cfg)  # also validates tokenizer and image size
    schedule = diffusion.cosine_schedule(cfg.train_timesteps)
    dtype = compute_dtype(cfg)

    def init(key):
        k_obs, k_net = jax.random.split(key)
        return {**obs_encoder_init(k_obs, cfg), "noise_net": dit.init(k_net, cfg, n_tokens)}

    def loss(params, batch, key, *, train: bool = True):
        n = check_obs(cfg, batch, "batch")
        check_actions(cfg, batch, n)
        mask = batch.get("action_mask")
        mask = jnp.ones((n, cfg.chunk), jnp.float32) if mask is None else mask.astype(jnp.float32)
        k_t, k_noise, k_obs, k_enc, k_dec = jax.random.split(key, 5)
        actions = hold_padding(batch["actions"].astype(jnp.float32), mask)
        t = jax.random.randint(k_t, (n,), 0, cfg.train_timesteps)
        noise = jax.random.normal(k_noise, actions.shape, jnp.float32)
        noisy = diffusion.q_sample(schedule, actions, t, noise)
        p = inference_params(cfg, params)
        tokens = obs_encoder_apply(p, cfg, batch, key=k_obs, train=train, dtype=dtype)
        enc = dit.encode(p["noise_net"], tokens, cfg, key=k_enc, train=train)
        eps = dit.decode(p["noise_net"], noisy, t, enc, cfg, key=k_dec, train=train).astype(jnp.float32)
        value = diffusion.masked_mse(eps, noise, mask)
        metrics = {"loss": value,
                   "eps_pred_rms": jax.lax.stop_gradient(jnp.sqrt(jnp.mean(jnp.square(eps)))),
                   "valid_fraction": mask.mean()}
        return value, metrics

    def sample(params, obs, key, *, steps: int | None = None, plan: bool = True, unroll: int | bool = 1,
               vmap_cameras: bool | None = None, fused: bool | str = False):
        """Action chunk [B, chunk, A] (normalised) by K deterministic DDIM steps.

        The encoder runs once. plan=True (adaLN decoders) computes every block's modulation for all K steps
        before the loop (`dit.decode_plan`), so each step runs only the blocks' bodies; unroll=True makes the
        K steps one straight-line program (longer compiles; no measured gain yet, see benchmarks/NOTES.md);
        vmap_cameras: see `obs_encoder_apply`; None (default) vmaps at batch 1 only, where it measured faster
        (H200: 6.79 against 7.36 ms p50, benchmarks/RESULTS.md) and leaves larger batches, where grouped
        convolutions are unmeasured, to one tokenizer call per camera. fused (needs plan): "blocks" runs each
        decoder block as four Pallas kernels instead of about fifteen XLA ones, True also the output head, the
        DDIM update and the next step's action tokens as one more (`fused_decoder`; lowered for anything but
        CUDA they run in Pallas' interpreter, slowly). All keep the numbers of the plain loop (float round-off
        aside).
        """
        n = check_obs(cfg, obs, "obs")
        if fused not in (False, True, "blocks"):
            raise ValueError(f"sample: fused must be False, True or 'blocks', got {fused!r}")
        if fused:
            if not (plan and cfg.decoder in dit.PLANNED_DECODERS):
                raise ValueError(f"sample(fused={fused!r}) needs plan=True and an adaLN decoder "
                                 f"{dit.PLANNED_DECODERS}; got plan={plan}, decoder={cfg.decoder!r}")
            why = fused_decoder.unsupported_reason(cfg.d_model, cfg.heads, cfg.ffn_dim)
            if why:
                raise ValueError(f"sample(fused={fused!r}): {why}; pass fused=False")
        vmap_cameras = (n == 1) if vmap_cameras is None else bool(vmap_cameras)
        steps = cfg.sample_steps if steps is None else int(steps)
        x_T, k_steps = diffusion.initial_noise(key, n, (cfg.chunk, cfg.action_dim))  # key: one, or one per row
        p = inference_params(cfg, params)
        net = p["noise_net"]
        enc = dit.encode(net, obs_encoder_apply(p, cfg, obs, dtype=dtype, vmap_cameras=vmap_cameras), cfg)
        if plan and cfg.decoder in dit.PLANNED_DECODERS:
            ts_np = diffusion.ddim_timesteps(cfg.train_timesteps, steps)
            per_step = dit.decode_plan(net, enc, jnp.asarray(ts_np), cfg)
            if fused is True:
                return fused_decoder.ddim_sample(net, per_step, x_T, schedule, ts_np,
                                                 diffusion.ddim_prev_timesteps(cfg.train_timesteps, steps),
                                                 heads=cfg.heads, unroll=unroll)
            return diffusion.ddim_sample(lambda x, t_B, _k, plan_k: dit.decode_planned(net, x, plan_k, cfg,
                                                                                         fused=bool(fused)),
                                         schedule, x_T, k_steps, steps=steps, unroll=unroll, per_step=per_step)
        return diffusion.ddim_sample(lambda x, t_B, _k: dit.decode(net, x, t_B, enc, cfg), schedule, x_T, k_steps,
                                     steps=steps, unroll=unroll)

    return Policy(cfg, init, loss, sample)


def make_policy(cfg: PolicyConfig) -> Policy:
    """Pure policy functions closed over cfg: "dit" here, baseline kinds via ditjax.baselines.make_baseline."""
    if not isinstance(cfg, PolicyConfig):
        raise ValueError(f"make_policy expects a PolicyConfig (e.g. PolicyConfig.preset('dit_release', ...)), "
                         f"got {type(cfg).__name__}")
    if cfg.kind == "dit":
        return _make_dit(cfg)
    import importlib
    try:
        baselines = importlib.import_module("ditjax.baselines")
    except ModuleNotFoundError as e:
        if e.name not in ("ditjax.baselines", "ditjax"):
            raise  # a missing dependency inside the baselines: let the real error through
        baselines = None
    if not hasattr(baselines, "make_baseline"):
        raise ValueError(f"policy kind {cfg.kind!r} is built by ditjax.baselines.make_baseline, which is "
                         f"unavailable in this checkout; use kind 'dit' (e.g. preset 'dit_release') meanwhile")
    return baselines.make_baseline(cfg)
