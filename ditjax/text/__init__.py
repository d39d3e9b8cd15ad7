"""Instruction encoders: a built-in hashed encoder (default, not pretrained) and BERT / DistilBERT folders.

    enc = ditjax.text.load_text_encoder("hashed")            # or a Hugging Face folder path
    emb = enc.encode(["pick up the cube"])                    # float32[1, enc.dim], cached per string
    emb = enc.apply(enc.params, *enc.tokenize(texts))         # the same, jitted, for JAX users
"""

from __future__ import annotations

import functools
import os
from typing import Callable, Sequence

import jax
import numpy as np

from ditjax.text import bert, hashed
from ditjax.text.wordpiece import WordPieceTokenizer, basic_tokenize

__all__ = ["TextEncoder", "load_text_encoder", "WordPieceTokenizer", "basic_tokenize", "bert", "hashed"]


class TextEncoder:
    """Strings -> float32[N, dim] embeddings, computed once per unique string.

    `tokenize(texts) -> (input_ids int[N, L], attention_mask[N, L])` and the jitted
    `apply(params, input_ids, attention_mask) -> float32[N, dim]` are exposed for use inside JAX programs.
    """

    def __init__(self, name: str, dim: int, params, apply: Callable, tokenize: Callable[[Sequence[str]], tuple]):
        self.name, self.dim, self.params = name, dim, params
        self.apply, self.tokenize = apply, tokenize
        self._cache: dict[str, np.ndarray] = {}

    def __repr__(self):
        return f"TextEncoder(name={self.name!r}, dim={self.dim})"

    def encode(self, texts: Sequence[str], *, batch_size: int = 32) -> np.ndarray:
        """Embeddings float32[len(texts), dim]; each distinct string is encoded once per encoder."""
        if isinstance(texts, str):
            raise TypeError("encode takes a list of strings; wrap a single instruction as [text]")
        todo = list(dict.fromkeys(t for t in texts if t not in self._cache))
        for start in range(0, len(todo), batch_size):
            chunk = todo[start: start + batch_size]
            ids, mask = self.tokenize(chunk)
            # Pad the batch to a power of two so repeated calls reuse a handful of compiled shapes.
            rows = 1 << (len(chunk) - 1).bit_length()
            ids = np.pad(ids, ((0, rows - len(chunk)), (0, 0)))
            mask = np.pad(mask, ((0, rows - len(chunk)), (0, 0)))
            out = np.asarray(self.apply(self.params, ids, mask), np.float32)
            for text, row in zip(chunk, out):
                self._cache[text] = row
        if not texts:
            return np.zeros((0, self.dim), np.float32)
        return np.stack([self._cache[t] for t in texts])


def _pow2_at_least(n: int, lo: int = 8) -> int:
    return max(lo, 1 << (max(n, 1) - 1).bit_length())


def _hashed_encoder(dim: int) -> TextEncoder:
    def tokenize(texts):
        ids, w = hashed.tokenize(texts)
        return _pad_cols(ids, _pow2_at_least(ids.shape[1])), _pad_cols(w, _pow2_at_least(w.shape[1]))

    apply = jax.jit(functools.partial(hashed.apply, dim=dim))
    return TextEncoder(f"hashed-{dim}", dim, {}, apply, tokenize)


def _pad_cols(x: np.ndarray, length: int, value=0) -> np.ndarray:
    return np.pad(x, ((0, 0), (0, length - x.shape[1])), constant_values=value)


def _bert_encoder(folder: str, pooling: str, max_length: int | None) -> TextEncoder:
    params, cfg = bert.load_hf_folder(folder)
    tok = WordPieceTokenizer.from_folder(folder)
    max_length = min(max_length or tok.max_length, cfg.max_position_embeddings)
    bert.pool(np.zeros((1, 1, 1)), np.ones((1, 1)), pooling)  # reject a bad pooling name now, not at first use

    def tokenize(texts):
        ids, mask = tok(texts, max_length=max_length)
        length = min(_pow2_at_least(ids.shape[1]), max_length)
        return _pad_cols(ids, length, tok.pad_id), _pad_cols(mask, length)

    def embed(params, input_ids, attention_mask):
        return bert.pool(bert.apply(params, input_ids, attention_mask, cfg=cfg), attention_mask, pooling)

    name = f"{cfg.model_type}:{os.path.basename(os.path.normpath(folder))}:{pooling}"
    return TextEncoder(name, cfg.hidden_size, params, jax.jit(embed), tokenize)


def load_text_encoder(path_or_name: str = "hashed", *, pooling: str = "mean",
                      max_length: int | None = None) -> TextEncoder:
    """"hashed" (or "hashed:DIM") for the built-in encoder, or a local Hugging Face BERT / DistilBERT folder
    (config.json, vocab.txt, model.safetensors) for a pretrained one. Nothing is downloaded."""
    spec = os.fspath(path_or_name)
    if spec == "hashed" or spec.startswith("hashed:"):
        if pooling != "mean":
            raise ValueError("the hashed encoder has no tokens to pool; leave pooling='mean'")
        dim = hashed.DEFAULT_DIM if spec == "hashed" else int(spec.split(":", 1)[1])
        return _hashed_encoder(dim)
    if os.path.isdir(spec):
        return _bert_encoder(spec, pooling, max_length)
    raise FileNotFoundError(
        f"text encoder {spec!r} is neither 'hashed' nor a local folder. Models are never downloaded at run time: "
        "on a machine with network access run `AutoModel.from_pretrained(NAME).save_pretrained(DIR)` and "
        "`AutoTokenizer.from_pretrained(NAME).save_pretrained(DIR)`, copy DIR here and pass its path.")
