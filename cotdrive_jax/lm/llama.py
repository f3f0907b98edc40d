"""Llama-family decoder (TinyLlama, SmolLM2) and Qwen2 (Qwen1.5: llama + q/k/v biases).

Pre-norm blocks: x += Attn(RMSNorm(x)); x += down(silu(gate(y)) * up(y)), y = RMSNorm(x);
RoPE on all head dims; grouped key/value heads; output head tied to the embedding or not.
Gate and up projections are fused into one (hidden, 2 intermediate) kernel `gate_up`.
Qwen2 sliding-window layers (when a config enables them) use the per-layer windows of
LMConfig.layer_windows.
"""

from __future__ import annotations

import jax
from flax import nnx

from cotdrive_jax.lm.config import LMConfig
from cotdrive_jax.lm.layers import Attention, CausalLM, Embed, Linear, RMSNorm


class LlamaMLP(nnx.Module):
    def __init__(self, cfg: LMConfig, *, rngs: nnx.Rngs):
        self.inter = cfg.intermediate_size
        self.gate_up = Linear(cfg.hidden_size, 2 * cfg.intermediate_size, bias=cfg.mlp_bias,
                              rngs=rngs)
        self.down = Linear(cfg.intermediate_size, cfg.hidden_size, bias=cfg.mlp_bias,
                           rngs=rngs)

    def __call__(self, x, dtype):
        gu = self.gate_up(x, dtype)
        return self.down(jax.nn.silu(gu[..., : self.inter]) * gu[..., self.inter:], dtype)


class LlamaBlock(nnx.Module):
    def __init__(self, cfg: LMConfig, window: int | None, *, rngs: nnx.Rngs):
        self.attn_norm = RMSNorm(cfg.hidden_size, cfg.norm_eps)
        self.attn = Attention(cfg, window, rngs=rngs)
        self.mlp_norm = RMSNorm(cfg.hidden_size, cfg.norm_eps)
        self.mlp = LlamaMLP(cfg, rngs=rngs)

    def __call__(self, x, ctx, kv, dtype):
        a, kv = self.attn(self.attn_norm(x), ctx, kv, dtype)
        x = x + a
        return x + self.mlp(self.mlp_norm(x), dtype), kv


class LlamaForCausalLM(CausalLM):
    def __init__(self, cfg: LMConfig, *, rngs: nnx.Rngs, dtype: str = "float32"):
        if cfg.model_type not in ("llama", "qwen2"):
            raise ValueError(f"LlamaForCausalLM builds llama/qwen2, not {cfg.model_type!r}")
        self.config = cfg
        self.compute_dtype = dtype
        self.embed = Embed(cfg.vocab_size, cfg.hidden_size, rngs=rngs)
        self.layers = nnx.List([LlamaBlock(cfg, w, rngs=rngs) for w in cfg.layer_windows])
        self.norm = RMSNorm(cfg.hidden_size, cfg.norm_eps)
        self.lm_head = (None if cfg.tie_word_embeddings else
                        Linear(cfg.hidden_size, cfg.vocab_size, bias=False, rngs=rngs))
