"""A pretrained forecaster folder (config.json + model.safetensors, cotdrive_jax/pretrained.py)
loaded straight into the PyTorch twin:

    from cotdrive_jax.export.pretrained import load_pretrained
    model = load_pretrained("hub/sumo-highway")       # TorchForecaster, eval mode, CPU
    with torch.no_grad():
        out = model(batch)                            # dict of torch tensors

The JAX-named tensors are checked against the config the way Forecaster.from_pretrained
checks them (one line naming a missing, extra or misshapen tensor), then converted by the
export's key table (convert.torch_state_dict). Needs this package and JAX; for torch
alone, export the folder (python -m cotdrive_jax.export --pretrained DIR --out OUT) and
use OUT's torch_model.py (TorchForecaster.from_export).
"""

from __future__ import annotations

from pathlib import Path

from flax import nnx

from cotdrive_jax.export import convert
from cotdrive_jax.export import torch_model as tm
from cotdrive_jax.model import Forecaster
from cotdrive_jax.model import pretrained as files


def torch_state_dict(folder: str | Path) -> tuple[dict, dict]:
    """(the TorchForecaster config, its state_dict) of a pretrained folder."""
    meta = files.read_config(folder)
    cfg = files.model_config(meta)
    tensors = files.read_tensors(folder)
    abstract = nnx.state(nnx.eval_shape(lambda: Forecaster(cfg, rngs=nnx.Rngs(0))))
    files.check_tensors(abstract, tensors)  # the JAX loader's checks and errors
    flat = {name.replace(".", "/"): t for name, t in tensors.items()}
    return meta["model"], convert.torch_state_dict(flat, meta["model"])


def load_pretrained(folder: str | Path) -> tm.TorchForecaster:
    """TorchForecaster of a pretrained folder, weights loaded, in eval mode on the CPU."""
    cfg, state = torch_state_dict(folder)
    module = tm.TorchForecaster(cfg)
    module.load_state_dict(state, strict=True)
    return module.eval()
