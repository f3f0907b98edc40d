"""Interaction-aware Encoder (docs/design.md 4.3): attention over agents, per history frame.

Per frame, every agent's input vector (inputs.py) -> MLP embed -> `interaction_layers`
post-LN transformer layers (masked multi-head self-attention over the agents of that frame,
`heads` heads, width `hidden`, + FFN). Frames are folded into the batch, so one set of
weights serves every frame. Keys are masked by hist_valid; a frame where every agent is
padding yields zeros from attention (no NaN). The target's (agent 0) token -> MLP -> F_p
(B, H, hidden). Only that token of the last layer is ever read, so the last layer computes
it alone (TransformerLayer.first_token: keys and values of every agent, the query, FFN and
norms of the target): the same numbers as the full layer for a third of its matmul work.

use_interaction=False (the "no IA" ablation): no attention layers; F_p = MLP(embed(target)).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import nnx

from cotdrive_jax.model.inputs import input_dim
from cotdrive_jax.model.layers import MLP, TransformerLayer


class InteractionEncoder(nnx.Module):
    def __init__(self, cfg, *, dtype, rngs: nnx.Rngs):
        d = cfg.hidden
        self.use_interaction = bool(cfg.use_interaction)
        self.embed = MLP((input_dim(cfg), d, d), dtype=dtype, rngs=rngs, final_act=True)
        if self.use_interaction:
            self.layers = nnx.List([
                TransformerLayer(d, cfg.heads, cfg.ffn_mult * d, dtype=dtype, rngs=rngs)
                for _ in range(cfg.interaction_layers)])
        self.out = MLP((d, d, d), dtype=dtype, rngs=rngs)

    def __call__(self, x, valid):
        """x (B, A, H, input_dim), valid (B, A, H) bool -> F_p (B, H, hidden)."""
        if not self.use_interaction:
            return self.out(self.embed(x[:, 0]))
        tokens = self.embed(jnp.swapaxes(x, 1, 2))  # (B, H, A, d): frames x agents
        mask = jnp.swapaxes(valid, 1, 2)  # (B, H, A)
        if not len(self.layers):
            return self.out(tokens[:, :, 0])
        for layer in self.layers[:-1]:
            tokens = layer(tokens, mask)
        # Only the target's token of the last layer is read: that layer runs its query
        # side, FFN and norms on the target alone (keys and values still cover every agent).
        return self.out(self.layers[-1].first_token(tokens, mask))
