"""Our decoders -> a Hugging Face folder that transformers loads with the same logits.

    save_hf(model, "out/student", tokenizer=tok)
    AutoModelForCausalLM.from_pretrained("out/student")     # same logits as `model`

The key table of hf_keys.py runs backwards: kernels are transposed back to torch's
(out, in), fused q/k/v and gate/up kernels are split at the sizes config.json implies.
Tied output heads write no lm_head.weight (as transformers saves them). Weights are
written as float32 safetensors (`format: pt` metadata, which transformers requires);
config.json is the source one when the model was loaded from a folder, else one built
from the LMConfig fields. Needs no torch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from flax import nnx
from safetensors.numpy import save_file

from cotdrive_jax.io_utils import atomic_path, write_json
from cotdrive_jax.lm import hf_keys
from cotdrive_jax.lm.layers import CausalLM


def _our_params(model: CausalLM) -> dict[str, np.ndarray]:
    state = nnx.state(model, nnx.Param)
    return {".".join(str(p) for p in path): np.asarray(var.get_value(), np.float32)
            for path, var in nnx.to_flat_state(state)}


def to_hf_state_dict(model: CausalLM) -> dict[str, np.ndarray]:
    """{transformers key: float32 array} of the model's parameters."""
    cfg = model.config
    ours = _our_params(model)
    out: dict[str, np.ndarray] = {}
    used = set()
    for rule in hf_keys.key_table(cfg):
        value = ours[rule.target]
        used.add(rule.target)
        if rule.transform == "copy":
            parts = [value]
        elif rule.transform == "linear":
            parts = [value.T]
        elif rule.transform == "fused_linear":
            sizes = np.cumsum([s[0] for s in rule.shapes])[:-1]
            parts = [p.T if p.ndim == 2 else p for p in np.split(value, sizes, axis=-1)]
        else:
            raise ValueError(f"unknown transform {rule.transform!r}")
        for key, shape, part in zip(rule.sources, rule.shapes, parts, strict=True):
            if part.shape != shape:
                raise ValueError(f"{rule.target} -> {key}: shape {part.shape}, expected {shape}")
            out[key] = np.ascontiguousarray(part)
    left = sorted(set(ours) - used)
    if left:
        raise ValueError(f"parameters without an export rule: {left[:8]}")
    return out


def save_hf(model: CausalLM, folder: str | Path, tokenizer=None) -> Path:
    """Write config.json, model.safetensors (and the tokenizer's files) to `folder`."""


    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    config = model.config.to_hf()
    config.setdefault("architectures", [_ARCH[model.config.model_type]])
    config["dtype"] = "float32"  # what the weights below are (transformers 5's name)
    config.pop("torch_dtype", None)
    with atomic_path(folder / "model.safetensors") as tmp:
        save_file(to_hf_state_dict(model), str(tmp), metadata={"format": "pt"})
    write_json(folder / "config.json", config)
    if tokenizer is not None:
        tokenizer.save_pretrained(str(folder))
    return folder


_ARCH = {"llama": "LlamaForCausalLM", "qwen2": "Qwen2ForCausalLM",
         "gpt_neo": "GPTNeoForCausalLM", "phi": "PhiForCausalLM"}
