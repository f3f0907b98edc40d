"""GPT-Neo decoder: learned positions, LayerNorm pre-norm blocks, global and local
(sliding-window) attention layers, GELU-new MLP, output head tied to the embedding.

GPT-Neo quirks kept: attention scores are not scaled by 1/sqrt(head_dim); q/k/v have no
bias, the output projection and MLP do. The local window counts sequence slots (as
transformers' GPT-Neo does), with padding slots masked.
"""

from __future__ import annotations

from flax import nnx

from cotdrive_jax.lm.config import LMConfig
from cotdrive_jax.lm.layers import Attention, CausalLM, Embed, LayerNorm, Linear, activation


class MLP(nnx.Module):
    """fc_out(act(fc_in(x))) with biases (GPT-Neo and Phi)."""

    def __init__(self, cfg: LMConfig, *, rngs: nnx.Rngs):
        self.fc_in = Linear(cfg.hidden_size, cfg.intermediate_size, bias=cfg.mlp_bias,
                            rngs=rngs)
        self.fc_out = Linear(cfg.intermediate_size, cfg.hidden_size, bias=cfg.mlp_bias,
                             rngs=rngs)
        self.act = activation(cfg.hidden_act)

    def __call__(self, x, dtype):
        return self.fc_out(self.act(self.fc_in(x, dtype)), dtype)


class GPTNeoBlock(nnx.Module):
    def __init__(self, cfg: LMConfig, window: int | None, *, rngs: nnx.Rngs):
        self.attn_norm = LayerNorm(cfg.hidden_size, cfg.norm_eps)
        self.attn = Attention(cfg, window, rngs=rngs)
        self.mlp_norm = LayerNorm(cfg.hidden_size, cfg.norm_eps)
        self.mlp = MLP(cfg, rngs=rngs)

    def __call__(self, x, ctx, kv, dtype):
        a, kv = self.attn(self.attn_norm(x), ctx, kv, dtype)
        x = x + a
        return x + self.mlp(self.mlp_norm(x), dtype), kv


class GPTNeoForCausalLM(CausalLM):
    def __init__(self, cfg: LMConfig, *, rngs: nnx.Rngs, dtype: str = "float32"):
        if cfg.model_type != "gpt_neo":
            raise ValueError(f"GPTNeoForCausalLM builds gpt_neo, not {cfg.model_type!r}")
        self.config = cfg
        self.compute_dtype = dtype
        self.embed = Embed(cfg.vocab_size, cfg.hidden_size, rngs=rngs)
        self.pos_embed = Embed(cfg.max_position_embeddings, cfg.hidden_size, rngs=rngs)
        self.layers = nnx.List([GPTNeoBlock(cfg, w, rngs=rngs) for w in cfg.layer_windows])
        self.norm = LayerNorm(cfg.hidden_size, cfg.norm_eps)
        self.lm_head = (None if cfg.tie_word_embeddings else
                        Linear(cfg.hidden_size, cfg.vocab_size, bias=False, rngs=rngs))

    def embed_inputs(self, ids, ctx):
        return self.embed(ids) + self.pos_embed(ctx.positions)
