"""Key tables: each parameter of our decoders and the transformers tensors it comes from.

A `Rule` (text/hf_weights.py's) names our parameter path, its source keys (transformers'
names), the shape config.json implies for each, and the transform: "copy", "linear"
(torch's (out, in) weight -> our (in, out) kernel) or "fused_linear" (several linears
side by side along the output axis: q/k/v -> `attn.qkv`, gate/up -> `mlp.gate_up`).
The transforms are invertible, so export (export_hf.py) runs the same table backwards.

IGNORED lists source keys that hold no weights of ours (buffers, duplicates of tied
weights); everything else in a checkpoint must be used by a rule.
"""

from __future__ import annotations

import re

from cotdrive_jax.lm.config import LMConfig
from cotdrive_jax.text.hf_weights import Rule

# transformers' prefix of the base model inside *ForCausalLM.
PREFIX = {"llama": "model.", "qwen2": "model.", "phi": "model.", "gpt_neo": "transformer."}

IGNORED = (
    (r"(.*\.)?rotary_emb\.inv_freq$", "RoPE buffer of older checkpoints (recomputed)"),
    (r".*\.attn\.attention\.(masked_)?bias$", "GPT-Neo causal-mask buffers"),
)
_IGNORED_RE = re.compile("|".join(f"(?:{p})" for p, _ in IGNORED))


def ignored(key: str, cfg: LMConfig) -> bool:
    """Source keys that carry nothing we load (lm_head.weight duplicating a tied embedding)."""
    if cfg.tie_word_embeddings and key == "lm_head.weight":
        return True
    return bool(_IGNORED_RE.fullmatch(key))


def key_table(cfg: LMConfig, prefix: str | None = None) -> list[Rule]:
    """Every parameter of cfg's decoder and its source keys (with `prefix` for the base)."""
    p = PREFIX[cfg.model_type] if prefix is None else prefix
    h, inter, d = cfg.hidden_size, cfg.intermediate_size, cfg.head_dim
    nq, nkv = cfg.num_heads * d, cfg.num_kv_heads * d
    rules: list[Rule] = []

    def add(target, sources, shapes, transform="copy"):
        rules.append(Rule(target, tuple(sources), tuple(shapes), transform))

    def linear(target, src, n_in, n_out, bias):
        add(f"{target}.kernel", [f"{src}.weight"], [(n_out, n_in)], "linear")
        if bias:
            add(f"{target}.bias", [f"{src}.bias"], [(n_out,)])

    def fused(target, srcs, n_in, n_outs, bias):
        add(f"{target}.kernel", [f"{s}.weight" for s in srcs],
            [(n, n_in) for n in n_outs], "fused_linear")
        if bias:
            add(f"{target}.bias", [f"{s}.bias" for s in srcs], [(n,) for n in n_outs],
                "fused_linear")

    def norm(target, src, bias):
        add(f"{target}.scale", [f"{src}.weight"], [(h,)])
        if bias:
            add(f"{target}.bias", [f"{src}.bias"], [(h,)])

    kind = cfg.model_type
    if kind == "gpt_neo":
        add("embed.embedding", [f"{p}wte.weight"], [(cfg.vocab_size, h)])
        add("pos_embed.embedding", [f"{p}wpe.weight"], [(cfg.max_position_embeddings, h)])
    else:
        add("embed.embedding", [f"{p}embed_tokens.weight"], [(cfg.vocab_size, h)])
    for i in range(cfg.num_layers):
        ours = f"layers.{i}"
        if kind == "gpt_neo":
            src = f"{p}h.{i}"
            norm(f"{ours}.attn_norm", f"{src}.ln_1", True)
            fused(f"{ours}.attn.qkv", [f"{src}.attn.attention.{n}_proj" for n in "qkv"], h,
                  (nq, nkv, nkv), False)
            linear(f"{ours}.attn.o", f"{src}.attn.attention.out_proj", nq, h, True)
            norm(f"{ours}.mlp_norm", f"{src}.ln_2", True)
            linear(f"{ours}.mlp.fc_in", f"{src}.mlp.c_fc", h, inter, True)
            linear(f"{ours}.mlp.fc_out", f"{src}.mlp.c_proj", inter, h, True)
            continue
        src = f"{p}layers.{i}"
        fused(f"{ours}.attn.qkv", [f"{src}.self_attn.{n}_proj" for n in "qkv"], h,
              (nq, nkv, nkv), cfg.qkv_bias)
        if kind == "phi":
            norm(f"{ours}.attn_norm", f"{src}.input_layernorm", True)
            linear(f"{ours}.attn.o", f"{src}.self_attn.dense", nq, h, True)
            linear(f"{ours}.mlp.fc_in", f"{src}.mlp.fc1", h, inter, True)
            linear(f"{ours}.mlp.fc_out", f"{src}.mlp.fc2", inter, h, True)
        else:  # llama, qwen2
            norm(f"{ours}.attn_norm", f"{src}.input_layernorm", False)
            linear(f"{ours}.attn.o", f"{src}.self_attn.o_proj", nq, h, cfg.out_bias)
            norm(f"{ours}.mlp_norm", f"{src}.post_attention_layernorm", False)
            fused(f"{ours}.mlp.gate_up", [f"{src}.mlp.gate_proj", f"{src}.mlp.up_proj"], h,
                  (inter, inter), cfg.mlp_bias)
            linear(f"{ours}.mlp.down", f"{src}.mlp.down_proj", inter, h, cfg.mlp_bias)
    final = {"gpt_neo": "ln_f", "phi": "final_layernorm"}.get(kind, "norm")
    norm("norm", f"{p}{final}", kind in ("gpt_neo", "phi"))
    if not cfg.tie_word_embeddings:
        linear("lm_head", "lm_head", h, cfg.vocab_size, cfg.lm_head_bias)
    return rules
