"""Built-in text encoder that needs no download: hashed word / bigram / character-trigram features.

This encoder is NOT pretrained and knows no semantics: two instructions are close only if they share words or
spellings ("pick up the cube" ~ "pick up the cubes", but "grasp" is unrelated to "pick up"). It exists so that
language-conditioned tasks train out of the box; for the paper's setting load a DistilBERT folder instead.

Each feature string is hashed (BLAKE2b, fixed) to a 32-bit id; the id's vector is a fixed pseudo-random +-1
vector computed from the id with integer hashing (same bits on every machine and JAX version, no table stored).
The embedding is the weighted sum of feature vectors, rescaled to unit RMS (norm sqrt(dim)).
"""

from __future__ import annotations

import hashlib

import jax
import jax.numpy as jnp
import numpy as np

from ditjax.nn import fmix32
from ditjax.text.wordpiece import basic_tokenize

DEFAULT_DIM = 768  # same width as DistilBERT, so the two are interchangeable in a config
_SEED = 0x5EED_D17  # fixed forever: changing it changes every embedding and invalidates trained policies
_PERSON = b"ditjax-hashed"


def _feature_id(feature: str) -> int:
    return int.from_bytes(hashlib.blake2b(feature.encode(), digest_size=4, person=_PERSON).digest(), "little")


def features(text: str) -> list[tuple[int, float]]:
    """(feature id, weight) pairs: each word 1, each word bigram 1, each word's char trigrams 1 in total."""
    words = [w for w in basic_tokenize(text) if any(c.isalnum() for c in w)]  # punctuation carries nothing here
    out = [(_feature_id("w:" + w), 1.0) for w in words]
    out += [(_feature_id(f"b:{a} {b}"), 1.0) for a, b in zip(words, words[1:])]
    for w in words:
        padded = f"<{w}>"
        grams = [padded[i: i + 3] for i in range(len(padded) - 2)]
        out += [(_feature_id("c:" + g), 1.0 / len(grams)) for g in grams]
    return out


def tokenize(texts, *, pad_to_multiple_of: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(feature ids uint32[N, L], weights float32[N, L]); weight 0 marks padding."""
    if isinstance(texts, str):
        raise TypeError("pass a list of strings, not one string")
    rows = [features(t) for t in texts]
    length = max(max((len(r) for r in rows), default=1), 1)
    length = -(-length // pad_to_multiple_of) * pad_to_multiple_of
    ids = np.zeros((len(rows), length), np.uint32)
    weights = np.zeros((len(rows), length), np.float32)
    for i, r in enumerate(rows):
        if r:
            ids[i, : len(r)] = [f for f, _ in r]
            weights[i, : len(r)] = [w for _, w in r]
    return ids, weights


def feature_signs(ids, dim: int):
    """The fixed +-1 vector of each feature id: float32[..., dim]."""
    col = fmix32(jnp.arange(dim, dtype=jnp.uint32) * jnp.uint32(0x9E3779B9) + jnp.uint32(_SEED))
    bits = fmix32(jnp.asarray(ids, jnp.uint32)[..., None] ^ col)
    return jnp.where((bits >> 31) == 1, 1.0, -1.0).astype(jnp.float32)


def apply(params, input_ids_BL, attention_mask_BL, *, dim: int = DEFAULT_DIM):
    """Embeddings float32[B, dim]; `attention_mask_BL` holds the feature weights. Empty text gives zeros."""
    del params  # nothing is learnt or stored: the projection is a fixed function of the feature id
    v_BD = jnp.einsum("bl,bld->bd", attention_mask_BL.astype(jnp.float32), feature_signs(input_ids_BL, dim),
                      precision=jax.lax.Precision.HIGHEST)
    norm_B1 = jnp.linalg.norm(v_BD, axis=-1, keepdims=True)
    return jnp.where(norm_B1 > 0, v_BD * (jnp.sqrt(float(dim)) / jnp.maximum(norm_B1, 1e-12)), 0.0)
