"""Phi decoder (Phi-1.5): one LayerNorm feeds attention and MLP in parallel,
x += Attn(y) + MLP(y), y = LN(x); partial rotary embedding (the first
head_dim * partial_rotary_factor dims of each head); biases on every dense layer;
GELU-new MLP; final LayerNorm; output head with a bias.
"""

from __future__ import annotations

from flax import nnx

from cotdrive_jax.lm.config import LMConfig
from cotdrive_jax.lm.gpt_neo import MLP
from cotdrive_jax.lm.layers import Attention, CausalLM, Embed, LayerNorm, Linear


class PhiBlock(nnx.Module):
    def __init__(self, cfg: LMConfig, window: int | None, *, rngs: nnx.Rngs):
        self.attn_norm = LayerNorm(cfg.hidden_size, cfg.norm_eps)
        self.attn = Attention(cfg, window, rngs=rngs)
        self.mlp = MLP(cfg, rngs=rngs)

    def __call__(self, x, ctx, kv, dtype):
        y = self.attn_norm(x)
        a, kv = self.attn(y, ctx, kv, dtype)
        return x + a + self.mlp(y, dtype), kv


class PhiForCausalLM(CausalLM):
    def __init__(self, cfg: LMConfig, *, rngs: nnx.Rngs, dtype: str = "float32"):
        if cfg.model_type != "phi":
            raise ValueError(f"PhiForCausalLM builds phi, not {cfg.model_type!r}")
        self.config = cfg
        self.compute_dtype = dtype
        self.embed = Embed(cfg.vocab_size, cfg.hidden_size, rngs=rngs)
        self.layers = nnx.List([PhiBlock(cfg, w, rngs=rngs) for w in cfg.layer_windows])
        self.norm = LayerNorm(cfg.hidden_size, cfg.norm_eps)
        self.lm_head = (None if cfg.tie_word_embeddings else
                        Linear(cfg.hidden_size, cfg.vocab_size, bias=cfg.lm_head_bias,
                               rngs=rngs))
