"""Hugging Face model folders (or a dict of HF-named tensors) -> our Flax decoders.

    model, cfg = load_hf("path/to/SmolLM2-135M")        # config.json + safetensors
    model = load_state_dict(cfg, {"model.embed_tokens.weight": ..., ...})

A folder holds config.json and model.safetensors, or a sharded model.safetensors.index.json
(or, with torch installed, pytorch_model.bin / its index). Every parameter comes from the
key table of hf_keys.py; loading asserts that every source key is used (bar the buffers
hf_keys.IGNORED names) and that every shape is the one config.json implies, so another
layout fails loudly instead of loading half its weights. Errors name the folder, file,
key and shapes: FileNotFoundError for missing files, CheckpointError (a ValueError) for
unreadable files, missing/unused keys and shape mismatches.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from flax import nnx
from safetensors import SafetensorError, safe_open

from cotdrive_jax.lm import hf_keys
from cotdrive_jax.lm.config import LMConfig
from cotdrive_jax.lm.layers import CausalLM
from cotdrive_jax.lm.model import build_model
from cotdrive_jax.text.hf_weights import SafetensorsFolder, params_from_table


class CheckpointError(ValueError):
    """A weight file that cannot be read, or whose keys/shapes do not fit config.json."""


# --------------------------------------------------------------------------- sources
class DictSource:
    """Tensors already in memory, by HF name."""

    def __init__(self, tensors: Mapping[str, np.ndarray], where: str = "state dict"):
        self.tensors, self.where = tensors, where

    def keys(self) -> Iterable[str]:
        return self.tensors.keys()

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(np.shape(self.tensors[key]))

    def get(self, key: str) -> np.ndarray:
        return np.asarray(self.tensors[key], dtype=np.float32)

    def file(self, key: str) -> str:
        return self.where


class SafetensorsSource:
    """A folder's model.safetensors or its shards (text/hf_weights.SafetensorsFolder)."""

    def __init__(self, folder: Path):
        self.where = str(folder)
        try:
            self.inner = SafetensorsFolder(folder)
        except SafetensorError as e:
            bad = _first_unreadable(folder)
            raise CheckpointError(f"{bad or folder}: not a readable safetensors file ({e}); "
                                  f"the download may be truncated or corrupt") from e

    def keys(self):
        return self.inner.keys()

    def shape(self, key):
        return self.inner.shape(key)

    def get(self, key):
        try:
            return self.inner.get(key)
        except Exception as e:  # noqa: BLE001 - a truncated file fails here, not at open
            raise CheckpointError(f"{self.file(key)}: cannot read tensor {key!r} ({e}); the "
                                  f"file may be truncated or corrupt") from e

    def file(self, key):
        return str(self.inner.file_of[key])


def _first_unreadable(folder: Path) -> Path | None:
    for path in sorted(folder.glob("*.safetensors")):
        try:
            safe_open(str(path), framework="np")
        except Exception:  # noqa: BLE001
            return path
    return None


class TorchBinSource:
    """pytorch_model.bin (or its sharded index); needs torch, imported here only."""

    def __init__(self, folder: Path):
        try:
            # deferred: torch is optional (the torch extra): only .bin checkpoints need it
            import torch
        except ImportError as e:
            raise FileNotFoundError(f"{folder}: only pytorch_model.bin weights, which need "
                                    f"torch (not installed); convert them to safetensors")from e
        index = folder / "pytorch_model.bin.index.json"
        files = (sorted(set(json.loads(index.read_text())["weight_map"].values()))
                 if index.is_file() else ["pytorch_model.bin"])
        self.where, self.tensors, self.file_of = str(folder), {}, {}
        for name in files:
            path = folder / name
            if not path.is_file():
                raise FileNotFoundError(f"{index}: lists shard {name}, which is missing")
            try:
                part = torch.load(path, map_location="cpu", weights_only=True)
            except Exception as e:  # noqa: BLE001
                raise CheckpointError(f"{path}: not a readable torch checkpoint ({e})") from e
            for k, v in part.items():
                self.tensors[k] = v
                self.file_of[k] = str(path)

    def keys(self):
        return self.tensors.keys()

    def shape(self, key):
        return tuple(self.tensors[key].shape)

    def get(self, key):
        return self.tensors[key].float().numpy()

    def file(self, key):
        return self.file_of[key]


def open_weights(folder: str | Path):
    folder = Path(folder)
    if (folder / "model.safetensors").is_file() or (
            folder / "model.safetensors.index.json").is_file():
        return SafetensorsSource(folder)
    if (folder / "pytorch_model.bin").is_file() or (
            folder / "pytorch_model.bin.index.json").is_file():
        return TorchBinSource(folder)
    raise FileNotFoundError(f"{folder}: no weights: neither model.safetensors, "
                            f"model.safetensors.index.json nor pytorch_model.bin found")


# ------------------------------------------------------------------------ key table
def _prefix(src, cfg: LMConfig) -> str:
    """transformers' base prefix ('model.' / 'transformer.'), or '' for a base-model save."""
    first = hf_keys.key_table(cfg)[0].sources[0]  # the token embedding
    if first in set(src.keys()):
        return hf_keys.PREFIX[cfg.model_type]
    bare = hf_keys.key_table(cfg, prefix="")[0].sources[0]
    if bare in set(src.keys()):
        return ""
    sample = sorted(src.keys())[:5]
    raise CheckpointError(f"{src.where}: no {first!r} for model_type {cfg.model_type!r}; "
                          f"keys start like {sample} (a checkpoint of another architecture?)")


def params_from_source(cfg: LMConfig, src) -> dict[str, np.ndarray]:
    """{our parameter path: float32 array}, checking keys and shapes against the table
    (text/hf_weights.params_from_table, the loop the text encoder's loading shares)."""
    return params_from_table(
        src, hf_keys.key_table(cfg, _prefix(src, cfg)), table=cfg.model_type,
        ignored=lambda key: hf_keys.ignored(key, cfg), key_error=CheckpointError,
        shape_error=CheckpointError,
        missing_hint=f"; model_type {cfg.model_type!r} with this config.json needs it",
        shape_hint=f" ({cfg.model_type}, hidden {cfg.hidden_size}, vocab {cfg.vocab_size})")


# ------------------------------------------------------------------------- modules
def module_from_params(cfg: LMConfig, params: Mapping[str, np.ndarray], *,
                       dtype: str = "float32") -> CausalLM:
    """The decoder with exactly `params` (our paths); built abstractly, no random init."""
    abstract = nnx.eval_shape(lambda: build_model(cfg, rngs=nnx.Rngs(0), dtype=dtype))
    graphdef, state = nnx.split(abstract)
    filled, missing, names = [], [], set()
    for path, var in nnx.to_flat_state(state):
        name = ".".join(str(p) for p in path)
        names.add(name)
        if name not in params:
            missing.append(name)
            continue
        value = params[name]
        want = tuple(var.get_value().shape)
        if tuple(value.shape) != want:
            raise CheckpointError(f"parameter {name}: got shape {tuple(value.shape)}, the "
                                  f"module needs {want}")
        filled.append((path, var.replace(jnp.asarray(value, jnp.float32))))
    extra = sorted(set(params) - names)
    if missing or extra:
        raise CheckpointError(f"parameters do not match the {cfg.model_type} module: missing "
                              f"{missing[:8]}, unexpected {extra[:8]}")
    return nnx.merge(graphdef, nnx.from_flat_state(filled))


def load_state_dict(cfg: LMConfig, tensors: Mapping[str, np.ndarray], *,
                    dtype: str = "float32") -> CausalLM:
    """A decoder from tensors with transformers' names (what a GGUF conversion gives)."""
    return module_from_params(cfg, params_from_source(cfg, DictSource(tensors)), dtype=dtype)


def load_hf(folder: str | Path, *, dtype: str = "float32") -> tuple[CausalLM, LMConfig]:
    """(model, config) from a local HF folder; dtype is the model's compute dtype."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: model folder not found")
    cfg = LMConfig.from_folder(folder)
    params = params_from_source(cfg, open_weights(folder))
    return module_from_params(cfg, params, dtype=dtype), cfg
