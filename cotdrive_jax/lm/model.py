"""`build_model(cfg, rngs=..., dtype=...)`: the decoder of cfg.model_type.

    model = build_model(LMConfig.from_hf(json.load(open("config.json"))), rngs=nnx.Rngs(0))
    logits = model(ids, attention_mask=mask)            # (B, L, V) float32

dtype is the compute dtype ("float32" or "bfloat16"); parameters are float32 either way.
"""

from __future__ import annotations

from flax import nnx

from cotdrive_jax.lm.cache import as_dtype
from cotdrive_jax.lm.config import FAMILIES, LMConfig
from cotdrive_jax.lm.gpt_neo import GPTNeoForCausalLM
from cotdrive_jax.lm.layers import CausalLM
from cotdrive_jax.lm.llama import LlamaForCausalLM
from cotdrive_jax.lm.phi import PhiForCausalLM


def model_class(model_type: str) -> type[CausalLM]:
    if model_type in ("llama", "qwen2"):
        return LlamaForCausalLM
    if model_type == "gpt_neo":
        return GPTNeoForCausalLM
    if model_type == "phi":
        return PhiForCausalLM
    raise ValueError(f"model_type={model_type!r} is not supported; the student LM implements "
                     f"{', '.join(FAMILIES)}")


def build_model(cfg: LMConfig, *, rngs: nnx.Rngs, dtype: str = "float32") -> CausalLM:
    """A randomly initialised decoder (normal(0.02) weights, unit norms)."""
    as_dtype(dtype)  # validate
    return model_class(cfg.model_type)(cfg, rngs=rngs, dtype=dtype)
