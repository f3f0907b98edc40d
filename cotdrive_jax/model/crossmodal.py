"""Cross-modal Encoder (docs/design.md section 4.4): Q = W_Q F_s, K = W_K F_m, V = W_V F_p.

F_s is one vector per window, F_m and F_p are sequences over the H history steps, and the
decoder needs a sequence F_c (B, H, hidden). The query of step h is therefore
Q_h = W_Q F_s + e_h, with e_h a learned per-step query embedding: each of the H language-
conditioned queries attends over the H steps (keys from F_m, values from F_p; history steps
where the target is missing are masked out), i.e.
    F_c = LN(W_R [F_m, F_p] + W_O softmax(Q K^T / sqrt(d_k)) V)       (cross_heads heads).
The residual W_R [F_m, F_p] keeps the target's own motion (F_m) and the interaction
features (F_p) of every step in F_c, whatever the attention weights do.
Without language (no LI) the queries are the step embeddings alone (Q_h = e_h).

cross="mlp" (the "cross-attention -> MLP" ablation): F_c = LN(MLP([F_s, F_m, F_p])) per
step (F_s broadcast over steps; dropped without language).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import nnx

from cotdrive_jax.model.layers import MLP, Dense, masked_attention, uniform_init


class CrossModal(nnx.Module):
    def __init__(self, cfg, *, dtype, rngs: nnx.Rngs):
        d = cfg.hidden
        self.kind = cfg.cross
        self.use_language = bool(cfg.use_language)
        self.heads = cfg.cross_heads
        self.dtype = jnp.dtype(dtype)
        if self.kind == "mlp":
            n_in = 2 * d + (cfg.text_dim if self.use_language else 0)
            self.mlp = MLP((n_in, d, d), dtype=dtype, rngs=rngs)
        else:
            if self.use_language:
                self.wq = Dense(cfg.text_dim, d, dtype=dtype, rngs=rngs)
            self.step_query = nnx.Param(
                uniform_init(1.0)(rngs.params(), (cfg.hist_steps, d)))
            self.wk = Dense(d, d, dtype=dtype, rngs=rngs)
            self.wv = Dense(d, d, dtype=dtype, rngs=rngs)
            self.wo = Dense(d, d, dtype=dtype, rngs=rngs)
            self.residual = Dense(2 * d, d, dtype=dtype, rngs=rngs)
        self.norm = nnx.LayerNorm(d, rngs=rngs)

    def __call__(self, f_s, f_m, f_p, step_valid):
        """f_s (B, D) or None, f_m/f_p (B, H, d), step_valid (B, H) -> F_c (B, H, d)."""
        b, h, d = f_p.shape
        if self.kind == "mlp":
            parts = [f_m, f_p]
            if self.use_language:
                parts.insert(0, jnp.broadcast_to(f_s[:, None], (b, h, f_s.shape[-1])))
            return self.norm(self.mlp(jnp.concatenate(parts, -1)))
        q = jnp.broadcast_to(self.step_query[...][None], (b, h, d))
        if self.use_language:
            q = q + self.wq(f_s)[:, None]
        heads = (self.heads, d // self.heads)
        att = masked_attention(q.reshape(b, h, *heads), self.wk(f_m).reshape(b, h, *heads),
                               self.wv(f_p).reshape(b, h, *heads), step_valid, self.dtype)
        res = self.residual(jnp.concatenate([f_m, f_p], -1))
        return self.norm(res + self.wo(att.reshape(b, h, d)))
