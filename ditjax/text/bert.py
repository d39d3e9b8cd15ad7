"""BERT and DistilBERT encoders in pure JAX, loading Hugging Face `config.json` + `model.safetensors`.

Both are post-LayerNorm transformers with the same block (attention, add & norm, GELU MLP, add & norm); they
differ in key names, config names and DistilBERT having no token-type embeddings, so one `apply` serves both.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

_HIGHEST = jax.lax.Precision.HIGHEST  # text embeddings are computed once; keep f32 exact (no TF32) for parity

_ACTIVATIONS = {
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),  # Hugging Face "gelu" is the exact erf form
    "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
    "relu": jax.nn.relu,
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
}


@dataclasses.dataclass(frozen=True)
class BertConfig:
    """Architecture of a BERT-family encoder; `type_vocab_size=0` means no token-type embeddings (DistilBERT)."""

    model_type: str = "bert"
    vocab_size: int = 30522
    hidden_size: int = 768
    num_layers: int = 12
    num_heads: int = 12
    intermediate_size: int = 3072
    max_position_embeddings: int = 512
    type_vocab_size: int = 2
    layer_norm_eps: float = 1e-12
    hidden_act: str = "gelu"
    pad_token_id: int = 0

    def __post_init__(self):
        if self.model_type not in ("bert", "distilbert"):
            raise ValueError(f"model_type must be 'bert' or 'distilbert', got {self.model_type!r}")
        if self.hidden_size % self.num_heads:
            raise ValueError(f"hidden_size {self.hidden_size} is not divisible by num_heads {self.num_heads}")
        if self.hidden_act not in _ACTIVATIONS:
            raise ValueError(f"unsupported activation {self.hidden_act!r}; supported: {sorted(_ACTIVATIONS)}")

    @classmethod
    def from_hf(cls, hf: dict) -> "BertConfig":
        """From a Hugging Face config.json dict (model_type "bert" or "distilbert")."""
        mt = hf.get("model_type")
        if mt == "bert":
            if hf.get("position_embedding_type", "absolute") != "absolute":
                raise ValueError(f"only absolute position embeddings are supported, got "
                                 f"{hf['position_embedding_type']!r}")
            return cls("bert", hf["vocab_size"], hf["hidden_size"], hf["num_hidden_layers"],
                       hf["num_attention_heads"], hf["intermediate_size"], hf.get("max_position_embeddings", 512),
                       hf.get("type_vocab_size", 2), hf.get("layer_norm_eps", 1e-12), hf.get("hidden_act", "gelu"),
                       hf.get("pad_token_id") or 0)
        if mt == "distilbert":
            # DistilBERT's LayerNorms are built with eps=1e-12 regardless of config.
            return cls("distilbert", hf["vocab_size"], hf["dim"], hf["n_layers"], hf["n_heads"], hf["hidden_dim"],
                       hf.get("max_position_embeddings", 512), 0, 1e-12, hf.get("activation", "gelu"),
                       hf.get("pad_token_id") or 0)
        raise ValueError(f"config.json has model_type {mt!r}; supported: 'bert', 'distilbert'")


def init(key, cfg: BertConfig) -> dict:
    """Random params (normal(0.02) weights, unit LayerNorms), laid out as `from_hf_state_dict` returns them."""
    d, f = cfg.hidden_size, cfg.intermediate_size
    keys = iter(jax.random.split(key, 3 + 6 * cfg.num_layers))
    normal = lambda shape: 0.02 * jax.random.normal(next(keys), shape, jnp.float32)
    dense = lambda n_in, n_out: {"w": normal((n_in, n_out)), "b": jnp.zeros((n_out,), jnp.float32)}
    ln = lambda: {"scale": jnp.ones((d,), jnp.float32), "bias": jnp.zeros((d,), jnp.float32)}
    embed = {"token": normal((cfg.vocab_size, d)), "position": normal((cfg.max_position_embeddings, d)), "ln": ln()}
    if cfg.type_vocab_size:
        embed["type"] = normal((cfg.type_vocab_size, d))
    else:
        next(keys)
    layers = [{"attn": {n: dense(d, d) for n in ("q", "k", "v", "out")}, "ln_attn": ln(),
               "mlp": {"up": dense(d, f), "down": dense(f, d)}, "ln_mlp": ln()} for _ in range(cfg.num_layers)]
    return {"embed": embed, "layers": layers}


def _layer_norm(p, x, eps):
    mean = x.mean(-1, keepdims=True)
    var = jnp.square(x - mean).mean(-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]


def _dense(p, x):
    return jnp.einsum("...i,io->...o", x, p["w"], precision=_HIGHEST) + p["b"]


def apply(params, input_ids_BL, attention_mask_BL, *, cfg: BertConfig):
    """Last hidden states float32[B, L, hidden_size] (Hugging Face `last_hidden_state`); token types all 0."""
    B, L = input_ids_BL.shape
    if L > cfg.max_position_embeddings:
        raise ValueError(f"sequence length {L} exceeds max_position_embeddings {cfg.max_position_embeddings}")
    H, Dh = cfg.num_heads, cfg.hidden_size // cfg.num_heads
    act = _ACTIVATIONS[cfg.hidden_act]
    e = params["embed"]
    x_BLD = e["token"][input_ids_BL] + e["position"][:L][None]
    if "type" in e:
        x_BLD = x_BLD + e["type"][0]
    x_BLD = _layer_norm(e["ln"], x_BLD, cfg.layer_norm_eps)
    keep_B11L = (attention_mask_BL > 0)[:, None, None, :]
    for p in params["layers"]:
        split = lambda t: t.reshape(B, L, H, Dh)
        q, k, v = (split(_dense(p["attn"][n], x_BLD)) for n in ("q", "k", "v"))
        logits_BHLL = jnp.einsum("bqhd,bkhd->bhqk", q, k, precision=_HIGHEST) / math.sqrt(Dh)
        # Padded keys get the most negative float (as Hugging Face does), so a fully padded row stays finite.
        logits_BHLL = jnp.where(keep_B11L, logits_BHLL, jnp.finfo(logits_BHLL.dtype).min)
        attn = jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(logits_BHLL, -1), v, precision=_HIGHEST)
        x_BLD = _layer_norm(p["ln_attn"], x_BLD + _dense(p["attn"]["out"], attn.reshape(B, L, -1)),
                            cfg.layer_norm_eps)
        h = _dense(p["mlp"]["down"], act(_dense(p["mlp"]["up"], x_BLD)))
        x_BLD = _layer_norm(p["ln_mlp"], x_BLD + h, cfg.layer_norm_eps)
    return x_BLD


def pool(hidden_BLD, attention_mask_BL, pooling: str = "mean"):
    """Sentence embedding [B, D]: mean over non-pad tokens, or the [CLS] token's hidden state."""
    if pooling == "cls":
        return hidden_BLD[:, 0]
    if pooling == "mean":
        m = (attention_mask_BL > 0).astype(hidden_BLD.dtype)[..., None]
        return (hidden_BLD * m).sum(1) / jnp.maximum(m.sum(1), 1.0)
    raise ValueError(f"pooling must be 'mean' or 'cls', got {pooling!r}")


def _key_table(cfg: BertConfig) -> list[tuple[tuple, str, bool]]:
    """(our param path, Hugging Face key without model prefix, transposed?) for every tensor."""
    distil = cfg.model_type == "distilbert"
    rows = [(("embed", "token"), "embeddings.word_embeddings.weight", False),
            (("embed", "position"), "embeddings.position_embeddings.weight", False),
            (("embed", "ln", "scale"), "embeddings.LayerNorm.weight", False),
            (("embed", "ln", "bias"), "embeddings.LayerNorm.bias", False)]
    if cfg.type_vocab_size:
        rows.append((("embed", "type"), "embeddings.token_type_embeddings.weight", False))
    for i in range(cfg.num_layers):
        if distil:
            pre = f"transformer.layer.{i}."
            names = {("attn", "q"): "attention.q_lin", ("attn", "k"): "attention.k_lin",
                     ("attn", "v"): "attention.v_lin", ("attn", "out"): "attention.out_lin",
                     ("mlp", "up"): "ffn.lin1", ("mlp", "down"): "ffn.lin2"}
            norms = {"ln_attn": "sa_layer_norm", "ln_mlp": "output_layer_norm"}
        else:
            pre = f"encoder.layer.{i}."
            names = {("attn", "q"): "attention.self.query", ("attn", "k"): "attention.self.key",
                     ("attn", "v"): "attention.self.value", ("attn", "out"): "attention.output.dense",
                     ("mlp", "up"): "intermediate.dense", ("mlp", "down"): "output.dense"}
            norms = {"ln_attn": "attention.output.LayerNorm", "ln_mlp": "output.LayerNorm"}
        for path, hf in names.items():
            # torch Linear stores weight as [out, in]; our dense is x @ w with w [in, out].
            rows.append((("layers", i, *path, "w"), f"{pre}{hf}.weight", True))
            rows.append((("layers", i, *path, "b"), f"{pre}{hf}.bias", False))
        for ours, hf in norms.items():
            rows.append((("layers", i, ours, "scale"), f"{pre}{hf}.weight", False))
            rows.append((("layers", i, ours, "bias"), f"{pre}{hf}.bias", False))
    return rows


def from_hf_state_dict(state: dict[str, np.ndarray], cfg: BertConfig) -> dict:
    """Map a Hugging Face BertModel / DistilBertModel state dict (optionally `bert.`/`distilbert.`-prefixed,
    e.g. from a ...ForMaskedLM checkpoint; old `gamma`/`beta` LayerNorm names accepted) onto our params."""
    prefix = cfg.model_type + "."
    sd = {}
    for k, v in state.items():
        k = k[len(prefix):] if k.startswith(prefix) else k
        k = k.replace("LayerNorm.gamma", "LayerNorm.weight").replace("LayerNorm.beta", "LayerNorm.bias")
        sd[k] = v
    shapes = jax.eval_shape(lambda: init(jax.random.key(0), cfg))
    params: dict = {"embed": {"ln": {}}, "layers": [{"attn": {n: {} for n in ("q", "k", "v", "out")}, "ln_attn": {},
                                                     "mlp": {"up": {}, "down": {}}, "ln_mlp": {}}
                                                    for _ in range(cfg.num_layers)]}
    missing = [hf for _, hf, _ in _key_table(cfg) if hf not in sd]
    if missing:
        raise KeyError(f"{cfg.model_type} checkpoint lacks {len(missing)} tensors, e.g. {missing[:3]}; "
                       f"is config.json's model_type right? Keys present look like {sorted(sd)[:3]}")
    for path, hf, transpose in _key_table(cfg):
        value = np.asarray(sd[hf], np.float32)
        value = value.T if transpose else value
        want = _get(shapes, path).shape
        if value.shape != want:
            raise ValueError(f"{hf} has shape {value.shape}, config.json implies {want}")
        _set(params, path, jnp.asarray(value))
    return params


def to_hf_state_dict(params: dict, cfg: BertConfig) -> dict[str, np.ndarray]:
    """Inverse of `from_hf_state_dict` (un-prefixed Hugging Face names), for exporting and tests."""
    out = {}
    for path, hf, transpose in _key_table(cfg):
        value = np.asarray(_get(params, path), np.float32)
        out[hf] = np.ascontiguousarray(value.T if transpose else value)
    return out


def _get(tree, path):
    for p in path:
        tree = tree[p]
    return tree


def _set(tree, path, value):
    for p in path[:-1]:
        tree = tree[p]
    tree[path[-1]] = value


def load_hf_folder(folder) -> tuple[dict, BertConfig]:
    """(params, cfg) from a Hugging Face folder with config.json and model.safetensors (or pytorch_model.bin,
    read without torch)."""
    from ditjax import torchload

    cfg_path = os.path.join(folder, "config.json")
    if not os.path.isfile(cfg_path):
        raise FileNotFoundError(f"{folder} has no config.json; expected a Hugging Face model folder "
                                "(save one with `model.save_pretrained(folder)`)")
    with open(cfg_path) as f:
        cfg = BertConfig.from_hf(json.load(f))
    for name in ("model.safetensors", "pytorch_model.bin"):
        weights = os.path.join(folder, name)
        if os.path.isfile(weights):
            return from_hf_state_dict(torchload.load_state_dict(weights), cfg), cfg
    raise FileNotFoundError(f"{folder} has neither model.safetensors nor pytorch_model.bin "
                            "(sharded checkpoints are not supported)")
