"""Language-Instructed Encoder (docs/design.md section 4.2) and the raw-text entry point.

F_s: the frozen text encoder's max-pooled annotation vector (B, D), usually cached
(batch["text_feat"]), zeroed where batch["text_valid"] is False and layer-normalised.
F_t: target history -> Linear -> ELU -> LSTM (one scan over the H steps) -> (B, H, hidden).
F_m = MLP([F_s, text_valid, F_t]) per history step -> (B, H, hidden).
Without language (use_language=False, the "no LI" ablation) F_m = MLP(F_t) and there is
no F_s and no text parameter.

Raw text: `text_inputs(texts, encoder)` runs a `cotdrive_jax.text.encoder.TextEncoder`
(frozen, outside the jitted forecaster) and returns the two batch fields, so
`model(with_text(batch, texts, encoder))` forecasts from annotation strings.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from cotdrive_jax.model.inputs import input_dim
from cotdrive_jax.model.layers import LSTM, MLP, Dense, elu


def text_inputs(texts: Sequence[str | None], encoder, *, batch_size: int = 64) -> dict:
    """Annotation strings -> {"text_feat": (n, D) float32, "text_valid": (n,) bool}.

    None or blank strings are "not annotated": zero features, text_valid False.
    `encoder` is a TextEncoder (`encoder.encode(texts) -> (n, D)`), e.g.
    `cotdrive_jax.text.encoder.load_text_encoder()`.
    """
    texts = list(texts)
    valid = np.array([t is not None and bool(str(t).strip()) for t in texts], bool)
    idx = np.flatnonzero(valid)
    if idx.size:
        enc = np.asarray(encoder.encode([str(texts[i]) for i in idx], batch_size=batch_size),
                         np.float32)
        dim = enc.shape[1]
        feats = np.zeros((len(texts), dim), np.float32)
        feats[idx] = enc
    else:
        dim = np.asarray(encoder.encode(["."]), np.float32).shape[1]  # width only
        feats = np.zeros((len(texts), dim), np.float32)
    return {"text_feat": feats, "text_valid": valid}


def with_text(batch: dict, texts: Sequence[str | None], encoder, **kw) -> dict:
    """A copy of `batch` whose text_feat / text_valid come from encoding `texts`."""
    return {**batch, **text_inputs(texts, encoder, **kw)}


def text_features(batch, cfg) -> tuple[jax.Array, jax.Array]:
    """(F_s (B, D) float32 with missing rows zeroed, text_valid (B,) bool)."""
    if batch["text_feat"].shape[-1] != cfg.text_dim:
        raise ValueError(f"text_feat has {batch['text_feat'].shape[-1]} features, config text_dim "
                         f"{cfg.text_dim}")
    feat = jnp.asarray(batch["text_feat"], jnp.float32)
    valid = jnp.asarray(batch.get("text_valid", jnp.ones(feat.shape[:1], bool)), bool)
    ok = valid & jnp.all(jnp.isfinite(feat), axis=-1)
    return jnp.where(ok[:, None], feat, 0.0), ok


class LanguageEncoder(nnx.Module):
    def __init__(self, cfg, *, dtype, rngs: nnx.Rngs):
        d = cfg.hidden
        self.use_language = bool(cfg.use_language)
        self.embed = Dense(input_dim(cfg), d, dtype=dtype, rngs=rngs)
        self.lstm = LSTM(d, d, dtype=dtype, rngs=rngs)
        if self.use_language:
            self.text_norm = nnx.LayerNorm(cfg.text_dim, rngs=rngs)
            self.fuse = MLP((cfg.text_dim + 1 + d, d, d), dtype=dtype, rngs=rngs)
        else:
            self.fuse = MLP((d, d, d), dtype=dtype, rngs=rngs)

    def __call__(self, target_x, text_feat=None, text_valid=None):
        """target_x (B, H, input_dim) -> F_s (B, D) or None, F_t, F_m (B, H, hidden)."""
        f_t, _ = self.lstm(elu(self.embed(target_x)))
        if not self.use_language:
            return None, f_t, self.fuse(f_t)
        s = self.text_norm(text_feat) * text_valid[:, None]
        h = f_t.shape[1]
        s_b = jnp.broadcast_to(s[:, None], (s.shape[0], h, s.shape[1]))
        v_b = jnp.broadcast_to(text_valid[:, None, None].astype(jnp.float32),
                               (s.shape[0], h, 1))
        return s, f_t, self.fuse(jnp.concatenate([s_b, v_b, f_t], -1))
