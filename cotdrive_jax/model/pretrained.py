"""The pretrained-forecaster folder (the Hugging Face layout), on the model side.

    DIR/config.json        {"format": FORMAT, "architectures": ["Forecaster"],
                            "model": the resolved model config, "num_parameters", and the
                            keys cotdrive_jax/pretrained.py adds: "task", "text_encoder",
                            "training", "source"}
    DIR/model.safetensors  every variable of the model, float32, named by its NNX state path
                            joined with dots: "language.lstm.wx.kernel",
                            "interaction.layers.0.attn.qkv.kernel" (the JAX layout: kernels
                            are (in, out))
    DIR/README.md          the model card (cotdrive_jax/pretrained.py)

`Forecaster.from_pretrained(DIR)` / `Forecaster.save_pretrained(DIR)` are the entry points
(forecaster.py); this module knows the files and checks every tensor against the model
the config describes: a missing, extra or misshapen tensor is one ValueError line naming
it. The train/evaluate layer (cotdrive_jax/pretrained.py) builds folders from training
workdirs and writes the model card.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import nnx
from safetensors.numpy import load_file, save_file

from cotdrive_jax.dtypes import resolve_dtype
from cotdrive_jax.io_utils import atomic_dir, write_json

FORMAT = "cotdrive_jax.pretrained/1"
CONFIG = "config.json"
WEIGHTS = "model.safetensors"
CARD = "README.md"


def tensor_name(path) -> str:
    """The safetensors name of an NNX state path: ("decoder", "head", "layers", 0,
    "kernel") -> "decoder.head.layers.0.kernel"."""
    return ".".join(str(p) for p in path)


def flat_tensors(state) -> dict[str, np.ndarray]:
    """{name: numpy array} of every variable of an nnx.State (its dtype kept)."""
    return {tensor_name(path): np.ascontiguousarray(np.asarray(var.get_value()))
            for path, var in nnx.to_flat_state(state)}


def plain_model_config(cfg) -> dict:
    """The model config as JSON types, dtype resolved ("auto" -> what this machine runs)."""
    if hasattr(cfg, "as_configdict"):  # FrozenConfigDict (Forecaster.cfg)
        cfg = cfg.as_configdict()
    d = cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg)
    d = json.loads(json.dumps(d, default=list))  # tuples -> lists
    d["dtype"] = resolve_dtype(d["dtype"], what="forecaster")
    return d


def check_replaceable(out: str | Path) -> None:
    """`out` may be new, empty or an earlier pretrained folder, nothing else."""
    out = Path(out)
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return
    try:
        fmt = json.loads((out / CONFIG).read_text()).get("format")
    except (OSError, ValueError, AttributeError):
        fmt = None
    if fmt != FORMAT:
        raise FileExistsError(f"{out}: exists and is not a pretrained forecaster folder (no "
                              f"{CONFIG} with format {FORMAT!r}); choose another output")


def save(folder: str | Path, model_cfg, state, *, meta: dict | None = None,
         card: str | None = None) -> Path:
    """Write `folder` (atomically; it replaces only an earlier pretrained folder):
    config.json ({"format", "architectures", "model"} + `meta`), model.safetensors of
    `state` (an nnx.State of the whole model) and, given `card`, README.md."""
    check_replaceable(folder)
    tensors = flat_tensors(state)
    config = {"format": FORMAT, "architectures": ["Forecaster"],
              "model": plain_model_config(model_cfg),
              "num_parameters": int(sum(t.size for t in tensors.values())), **(meta or {})}
    with atomic_dir(folder) as tmp:
        save_file(tensors, str(tmp / WEIGHTS), metadata={"format": "flax",
                                                         "library": "cotdrive_jax"})
        write_json(tmp / CONFIG, config)
        if card is not None:
            (tmp / CARD).write_text(card)
    return Path(folder)


def read_config(folder: str | Path) -> dict:
    """The folder's config.json; errors say what the folder is instead."""
    folder = Path(folder)
    path = folder / CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: not a pretrained forecaster folder")
    try:
        config = json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path}: not JSON ({e})") from e
    fmt = config.get("format") if isinstance(config, dict) else None
    if fmt != FORMAT:
        what = ("a training workdir (use --workdir, or make a folder with python -m "
                "cotdrive_jax.pretrained --workdir ... --out ...)" if isinstance(config, dict)
                and "train" in config else f"format {fmt!r}")
        raise ValueError(f"{path}: not a pretrained forecaster folder ({FORMAT}): {what}")
    if not (folder / WEIGHTS).is_file():
        raise FileNotFoundError(f"{folder / WEIGHTS} not found")
    return config


def model_config(config: dict) -> ml_collections.ConfigDict:
    """The model ConfigDict of a config.json (read_config)."""
    return ml_collections.ConfigDict(config["model"])


def read_tensors(folder: str | Path) -> dict[str, np.ndarray]:
    path = Path(folder) / WEIGHTS
    try:
        return load_file(str(path))
    except Exception as e:  # safetensors raises its own error types on a bad file
        raise ValueError(f"{path}: not a readable safetensors file ({e})") from e


def _shape(s) -> str:
    return str(tuple(int(d) for d in s))


def check_tensors(abstract_state, tensors: dict[str, np.ndarray], *,
                  where: str = WEIGHTS) -> None:
    """Every variable of `abstract_state` (an nnx.State, e.g. of ShapeDtypeStructs from
    nnx.eval_shape) has its tensor, of its shape and dtype, and there is no other; the
    first offender is a one-line ValueError naming it."""
    want = {tensor_name(path): var.get_value()
            for path, var in nnx.to_flat_state(abstract_state)}
    missing = [n for n in want if n not in tensors]
    extra = sorted(set(tensors) - set(want))
    more = lambda names: f" (and {len(names) - 1} more)" if len(names) > 1 else ""  # noqa: E731
    if missing:
        n = missing[0]
        raise ValueError(f"{where}: tensor {n!r} is missing, the config expects shape "
                         f"{_shape(want[n].shape)} {np.dtype(want[n].dtype)}{more(missing)}")
    if extra:
        raise ValueError(f"{where}: tensor {extra[0]!r} is not a variable of the model the "
                         f"config describes{more(extra)}")
    for name, spec in want.items():
        t = tensors[name]
        if tuple(t.shape) != tuple(spec.shape):
            raise ValueError(f"{where}: tensor {name!r} has shape {_shape(t.shape)}, the "
                             f"config expects {_shape(spec.shape)}")
        if np.dtype(t.dtype) != np.dtype(spec.dtype):
            raise ValueError(f"{where}: tensor {name!r} has dtype {np.dtype(t.dtype)}, the "
                             f"config expects {np.dtype(spec.dtype)}")


def fill_state(abstract_state, tensors: dict[str, np.ndarray], *, where: str = WEIGHTS):
    """`abstract_state` with every variable taken from `tensors` (check_tensors first)."""
    check_tensors(abstract_state, tensors, where=where)
    return nnx.from_flat_state([(path, var.replace(jnp.asarray(tensors[tensor_name(path)])))
                                for path, var in nnx.to_flat_state(abstract_state)])
