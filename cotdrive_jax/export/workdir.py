"""Export a training workdir's checkpoint as a PyTorch folder, verified on the spot.

    python -m cotdrive_jax.export --workdir runs/sumo_highway/train --out runs/export

OUT/ gets model.pt (the state_dict, torch.save), model.safetensors (the same tensors),
config.json (the model config TorchForecaster takes, the task's shapes, where the weights
came from), torch_model.py, torch_layers.py and torch_ensemble.py (the module: torch and
the standard library only), verify.json and README.md (how to load it with torch alone).
Before anything is written both models run on windows of the workdir's test split (random
windows when the data folder is gone) and every output must agree (fp32: |torch - jax| <=
1e-5 + 1e-6 |jax|; bf16 models are compared and reported, not checked, since XLA and
oneDNN round their bf16 matmuls differently). The folder is written atomically and replaces
only an earlier export.
"""

from __future__ import annotations

import datetime
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import torch
from flax import nnx
from safetensors.torch import save as safetensors_bytes

from cotdrive_jax import pretrained as pretrained_lib
from cotdrive_jax.data import forecast_inputs
from cotdrive_jax.export import convert
from cotdrive_jax.export import torch_model as tm
from cotdrive_jax.forecaster_setup import data_folders, restore_model
from cotdrive_jax.io_utils import atomic_dir, write_json
from cotdrive_jax.metrics import ForecastMetrics, most_probable_trajectory, top_k_trajectories

# fp32 parity: |torch - jax| <= ATOL + RTOL |jax| (the relative part is for the means, tens of
# metres, where one float32 ulp is ~4e-6); tests/test_export.py holds the model to the same.
ATOL, RTOL = 1e-5, 1e-6
MODULE_FILES = ("torch_model.py", "torch_layers.py", "torch_ensemble.py")
FORMAT = "cotdrive_jax.export/1"


class ParityError(AssertionError):
    """The converted twin's outputs differ from the JAX model's beyond the tolerance."""


def to_torch(batch: dict) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.array(v)) for k, v in batch.items()}


def compare(jax_out: dict, torch_out: dict) -> dict[str, dict]:
    """Per output: max |torch - jax|, and the worst excess over ATOL + RTOL |jax| (<= 0 ok)."""
    rows = {}
    for k, ref in jax_out.items():
        a, b = np.asarray(ref, np.float32), torch_out[k].detach().float().numpy()
        if a.shape != b.shape:
            raise ParityError(f"output {k}: JAX shape {a.shape}, torch {b.shape}")
        # A NaN on one side only is a mismatch (NaN compares false against any bound);
        # NaN on both sides (where the JAX model gives NaN too) is not.
        d = np.where(np.isnan(a) & np.isnan(b), 0.0, np.abs(a - b))
        d = np.where(np.isnan(d), np.inf, d)
        excess = (d - ATOL - RTOL * np.abs(np.nan_to_num(a))).max(initial=-ATOL)
        rows[k] = {"max_abs_diff": float(d.max(initial=0.0)), "excess": float(excess)}
    return rows


def _check_replaceable_export(out: Path) -> None:
    """`out` may be new, empty or an earlier export; never another output of this package
    (atomic_dir alone would replace any folder holding its marker: windows, text, ...)."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return
    config = out / "config.json"
    try:
        fmt = json.loads(config.read_text()).get("format")
    except (OSError, ValueError, AttributeError):
        fmt = None
    if fmt != FORMAT:
        raise FileExistsError(f"{out}: exists and is not an export of this package (no "
                              f"{config} with format {FORMAT!r}); choose another --out")


def random_windows(cfg, n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Model-batch fields of `n` random windows with padding, for a workdir without data."""
    rng = np.random.default_rng(seed)
    a, h = cfg.num_agents, cfg.hist_steps
    hist = rng.normal(size=(n, a, h, cfg.num_features)).astype(np.float32)
    hist[..., 1] *= 20.0
    hist[:, 0, -1, :2] = 0.0
    valid = rng.random((n, a, h)) > 0.3
    valid[:, 0, -1] = True
    text_valid = rng.random(n) > 0.2
    return {"hist": hist, "hist_valid": valid, "lane_valid": valid.copy(),
            "agent_valid": valid[:, :, -1], "agent_type": rng.integers(0, 7, (n, a)),
            "agent_size": (1.0 + 4.0 * rng.random((n, a, 2))).astype(np.float32),
            "text_feat": rng.normal(size=(n, cfg.text_dim)).astype(np.float32),
            "text_valid": text_valid}


def verification_windows(config, n: int) -> tuple[dict, object | None, str]:
    """(arrays, task or None, description): n windows spread over the test split."""
    try:
        folders = data_folders(config)
        arrays = forecast_inputs.forecast_arrays(folders["windows"], folders["text"], "test",
                                                 slug=folders["slug"],
                                                 text_dim=config.model.text_dim)
        task = forecast_inputs.task_of(folders["windows"])
    except (FileNotFoundError, ValueError) as e:
        return random_windows(config.model, n), None, f"{n} random windows (no test split: {e})"
    # In memory: a few windows, compared field by field with the PyTorch twin.
    arrays = {k: np.asarray(v) for k, v in forecast_inputs.spread_subset(arrays, n).items()}
    count = len(arrays["hist"])
    return arrays, task, f"{count} windows of the test split in {folders['windows']}"


def verify(config, graphdef, params, rest, module, *, windows: int = 64) -> dict:
    """Run the JAX model and the twin on the same windows; the comparison report."""
    arrays, task, where = verification_windows(config, windows)
    fields = forecast_inputs.batch_fields(arrays)
    jax_out = jax.device_get(_jax_forward(graphdef, config)(params, rest, fields))
    with torch.no_grad():
        torch_out = module(to_torch(fields))
    report = {"windows": where, "outputs": compare(jax_out, torch_out),
              "dtype": config.model.dtype, "atol": ATOL, "rtol": RTOL}
    if task is not None:  # the metrics evaluate.py reports, of both models on these windows
        k = _top_k(config)
        report["metrics"] = {"jax": _metrics(jax_out, arrays, task, k),
                             "torch": _metrics({k: v.numpy() for k, v in torch_out.items()},
                                               arrays, task, k)}
    return report


_FORWARDS: dict[str, object] = {}


def _jax_forward(graphdef, config):
    """The JAX model's jitted forward, kept per model config (a rerun compiles nothing)."""
    key = json.dumps(convert.config_json(config), sort_keys=True)
    if key not in _FORWARDS:
        _FORWARDS[key] = jax.jit(lambda p, r, b: nnx.merge(graphdef, p, r)(b))
    return _FORWARDS[key]


def _top_k(config) -> int:
    """The k of minADE_k etc. that evaluate.SplitRunner scores for this config."""
    modes = tm.num_modes(tm.plain_config(config.model))
    return min(int(config.eval.get("top_k", 0)) or modes, modes)


def _metrics(out: dict, arrays: dict, task, k: int) -> dict:
    """evaluate.py's metrics: the most probable mode, and the k most probable for min-k."""
    m = ForecastMetrics(task)
    pred = np.asarray(most_probable_trajectory(traj=out["traj"],
                                               mode_log_prob=out["mode_log_prob"]))
    modes = np.asarray(top_k_trajectories(traj=out["traj"], mode_log_prob=out["mode_log_prob"],
                                          k=k))
    m.update(pred=pred, fut=arrays["fut"], fut_valid=arrays["fut_valid"],
             agent_type=arrays["agent_type"], modes=modes)
    return {k: v for k, v in m.result().items() if isinstance(v, int | float)}


def export_workdir(workdir: str | Path | None, out: str | Path, *, which: str = "best",
                   windows: int = 64, pretrained: str | Path | None = None) -> dict:
    """Write the export folder `out` from `workdir`, or from the `pretrained` folder
    (cotdrive_jax/pretrained.py; workdir None), as the module docstring says; returns the
    report."""
    _check_replaceable_export(Path(out))  # before the minutes of restoring and verifying
    if pretrained is not None:
        config, graphdef, params, rest, info = pretrained_lib.restore(pretrained)
        where = {"pretrained": str(Path(pretrained).resolve())}
    else:
        config, graphdef, params, rest, info = restore_model(workdir, which=which)
        where = {"workdir": str(Path(workdir).resolve())}
    state = convert.torch_state_dict(params, config.model)
    module = tm.TorchForecaster(config.model)
    module.load_state_dict(state, strict=True)
    module.eval()
    report = verify(config, graphdef, params, rest, module, windows=windows)
    bad = {k: v for k, v in report["outputs"].items() if v["excess"] > 0}
    if bad and config.model.dtype == "float32":
        raise ParityError(f"{next(iter(where.values()))}: the torch twin differs from the JAX "
                          f"model beyond {ATOL} + {RTOL} |x| on {report['windows']}: {bad}")
    meta = {
        "format": FORMAT, "class": "TorchForecaster", "module": "torch_model.py",
        "model": convert.config_json(config),
        "task": {k: config.model[k] for k in ("hist_steps", "fut_steps", "num_agents",
                                               "num_features", "text_dim")},
        "source": {**where, **_plain(info)},
        "exported": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "torch_version": torch.__version__,
        "num_parameters": int(sum(v.numel() for v in state.values())),
    }
    here = Path(__file__).parent
    with atomic_dir(out) as tmp:
        torch.save(state, tmp / "model.pt")
        (tmp / "model.safetensors").write_bytes(safetensors_bytes(state, metadata={"format": "pt"}))
        write_json(tmp / "config.json", meta)
        write_json(tmp / "verify.json", report)
        for name in MODULE_FILES:
            shutil.copyfile(here / name, tmp / name)
        (tmp / "README.md").write_text(readme(meta, report))
    return {"out": str(out), "config": meta, "verify": report}


def _plain(info: dict) -> dict:
    return json.loads(json.dumps(info, default=lambda o: o.item() if hasattr(o, "item")
                                 else str(o)))


def _table(head: tuple[str, ...], rows: list[tuple[str, ...]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def readme(meta: dict, report: dict) -> str:
    """README.md of an export: the files, loading with torch alone, inputs and outputs."""
    src, task = meta["source"], meta["task"]
    origin = src.get("workdir") or src.get("pretrained")
    worst = max(v["max_abs_diff"] for v in report["outputs"].values())
    files = _table(("file", "what"), [
        ("`model.safetensors`, `model.pt`",
         "the float32 `state_dict` of `TorchForecaster` (the same tensors twice)"),
        ("`config.json`", '`"model"`: the config `TorchForecaster` is built from; '
                          '`"task"`: the input shapes'),
        (", ".join(f"`{f}`" for f in MODULE_FILES),
         "the module (imports torch and the standard library only)"),
        ("`verify.json`", f"the JAX model vs this module on {report['windows']}: "
                          f"max abs difference {worst:.2e}"),
    ])
    inputs = _table(("key", "shape, dtype", "meaning"), [
        ("`hist`", f"(B, A, H, {task['num_features']}) float32",
         "x, y, heading, speed, acceleration, lane offset"),
        ("`hist_valid`", "(B, A, H) bool", "the step exists (padding may hold anything)"),
        ("`lane_valid`", "(B, A, H) bool, optional", "the lane offset is known"),
        ("`agent_type`", "(B, A) int, optional", "0..6 (cotdrive_jax.data.tracks.AgentType)"),
        ("`agent_size`", "(B, A, 2) float32, optional", "length, width (m)"),
        ("`text_feat`", f"(B, {task['text_dim']}) float32",
         "the annotation's text-encoder vector F_s"),
        ("`text_valid`", "(B,) bool, optional", "the window has an annotation"),
    ])
    return f"""# CoT-Drive forecaster for PyTorch

Exported by `python -m cotdrive_jax.export` from `{origin}` ({src.get('checkpoint')}
checkpoint, step {src.get('step')}) on {meta['exported']} with torch {meta['torch_version']};
{meta['num_parameters']:,} parameters.

{files}

## Load it with torch alone

```python
import json, sys, torch
folder = "path/to/this/folder"
sys.path.insert(0, folder)
from torch_model import TorchForecaster

model = TorchForecaster(json.load(open(f"{{folder}}/config.json"))["model"])
model.load_state_dict(torch.load(f"{{folder}}/model.pt", weights_only=True))
# (or: from safetensors.torch import load_file
#      model.load_state_dict(load_file(f"{{folder}}/model.safetensors")))
model.eval()
# (the same in one line: model = TorchForecaster.from_export(folder))
with torch.no_grad():
    out = model(batch)
```

`batch` is a dict of tensors: B windows, A = {task['num_agents']} agents (the target first),
H = {task['hist_steps']} history steps ending at t0, positions in metres in the target's
frame at t0 (the JAX model's inputs, cotdrive_jax/model/inputs.py):

{inputs}

Outputs (float32): `traj` (B, M, T = {task['fut_steps']}, 5) = mu_x, mu_y, sigma_x, sigma_y (m),
rho of every maneuver mode (mode m = lat * num_lon + lon); `mode_log_prob` (B, M);
`lat_log_prob`, `lon_log_prob`; `member_lat_log_prob`, `member_lon_log_prob` (one row per
ensemble member); `entropy` (B,). The forecast is the mean of the most probable mode:
`out["traj"][b, out["mode_log_prob"][b].argmax(), :, :2]`.
"""
