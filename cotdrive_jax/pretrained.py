"""Pretrained forecaster folders from training workdirs, and back into evaluation.

    python -m cotdrive_jax.pretrained --workdir runs/sumo_highway/train --out hub/sumo-highway
        [--checkpoint best|latest] [--command "the command that trained it"]
    python -m cotdrive_jax.evaluate --pretrained hub/sumo-highway --windows W [--text T]
    python -m cotdrive_jax.export --pretrained hub/sumo-highway --out hub/sumo-highway-torch

The folder (model/pretrained.py has the file formats; docs/pretrained.md the whole story):
    config.json        "model": the resolved model config; "task": the windows' task spec;
                       "text_encoder": the feature folder (slug), encoder id, pool and
                       text_dim; "training": the rest of the run's config (data folders,
                       train and eval settings); "source": workdir, checkpoint, step
    model.safetensors  the parameters by NNX path ("language.lstm.wx.kernel")
    README.md          the model card: data, split, test metrics of the workdir's
                       eval/test.json, the training command, the model config

`save_pretrained(workdir, out)` restores the workdir's checkpoint the way evaluate does
(forecaster_setup.restore_model); `restore(folder)` gives what restore_model gives, so
evaluate and export take either. Loading checks every tensor against the config (one line naming
a missing, extra or misshapen one).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

import jax
import ml_collections
from flax import nnx

from cotdrive_jax import sharding as sharding_lib
from cotdrive_jax.configs import common as config_common
from cotdrive_jax.data import forecast_inputs
from cotdrive_jax.forecaster_setup import quiet_libraries, restore_model, split_model
from cotdrive_jax.metrics import markdown_table
from cotdrive_jax.model import Forecaster
from cotdrive_jax.model import pretrained as files

log = logging.getLogger("cotdrive_jax.pretrained")

TASK_KEYS = ("name", "rate_hz", "hist_steps", "fut_steps")  # must match the windows scored


def _plain(obj):
    return json.loads(json.dumps(obj, default=lambda o: o.item() if hasattr(o, "item")
                                 else str(o)))


def _text_folder(config) -> str:
    source = config.language.get("source", "teacher")
    if source == "student":
        return str(config.language.get("student_text", ""))
    return str(config.data.get("text", "")) if source == "teacher" else ""


def text_encoder_of(config) -> dict:
    """The features the run trained on: {"slug", "model_id", "pool", "text_dim",
    "source"} (slug, model_id and pool None where the text folder no longer tells)."""
    enc = {"text_dim": int(config.model.text_dim), "source": config.language.get("source"),
           "slug": config.data.get("feature_slug", "") or None, "model_id": None,
           "pool": None, "use_language": bool(config.model.use_language)}
    base = Path(_text_folder(config) or "/nonexistent") / "features"
    if enc["slug"] is None and base.is_dir():
        found = sorted(p.name for p in base.iterdir() if p.is_dir())
        enc["slug"] = found[0] if len(found) == 1 else None
    if enc["slug"] and (base / enc["slug"] / "features.json").is_file():
        got = json.loads((base / enc["slug"] / "features.json").read_text())
        enc.update(model_id=got.get("model_id"), pool=got.get("pool"))
    return enc


def task_of(config, eval_report: dict | None) -> dict:
    """The windows' task spec (their meta.json), else what the eval report or config say."""
    windows = Path(str(config.data.get("windows", "")))
    try:
        spec = dataclasses.asdict(forecast_inputs.task_of(windows))
        meta = json.loads((windows / "meta.json").read_text())
        return {**spec, "data_source": meta.get("source")}
    except (FileNotFoundError, KeyError, TypeError, ValueError):
        name = (eval_report or {}).get("task") or config.get("task")
        return {"name": name, "hist_steps": int(config.model.hist_steps),
                "fut_steps": int(config.model.fut_steps)}


def _eval_report(workdir: Path) -> dict | None:
    path = workdir / "eval" / "test.json"
    if not path.is_file():
        found = sorted((workdir / "eval").glob("*.json")) if (workdir / "eval").is_dir() else []
        found = [p for p in found if "_" not in p.stem]  # {split}.json, not text sources
        if not found:
            return None
        path = found[0]
    try:
        return json.loads(path.read_text())
    except ValueError:
        return None


def save_pretrained(workdir: str | Path, out: str | Path, *, which: str = "best",
                    command: str | None = None) -> dict:
    """Write the pretrained folder `out` of `workdir`'s best (or newest) checkpoint;
    returns its config.json."""
    workdir = Path(workdir)
    files.check_replaceable(out)  # before restoring
    config, graphdef, params, rest, info = restore_model(workdir, which=which)
    model = nnx.merge(graphdef, *jax.device_get((params, rest)))
    report = _eval_report(workdir)
    training = config.to_dict()
    training.pop("model")
    meta = {"task": task_of(config, report), "text_encoder": text_encoder_of(config),
            "training": _plain(training),
            "source": _plain({"workdir": str(workdir.resolve()), **info})}
    meta["source"].pop("val", None)  # in the card
    given = command is not None
    command = command or (f"python -m cotdrive_jax.train --config configs/"
                          f"{config.get('name', 'CONFIG')}.py --workdir {workdir}")
    full = {"format": files.FORMAT, "model": files.plain_model_config(config.model), **meta,
            "num_parameters": int(sum(x.size for x in jax.tree.leaves(params)))}
    card = model_card(full, report, command=command, given=given,
                      val=_plain(info.get("val")))
    model.save_pretrained(out, meta=meta, card=card)
    return files.read_config(out)


# --------------------------------------------------------------------------- loading
def training_config(meta: dict) -> ml_collections.ConfigDict:
    """The run's full config of a config.json: "training" with "model" put back (the
    defaults of config_common.base_config where the folder has no "training")."""
    training = meta.get("training")
    if training is None:
        task = meta.get("task", {})
        training = config_common.base_config(
            name="pretrained", task="highway" if task.get("highway", True) else "urban",
            windows="", text="", prepare="").to_dict()
    config = ml_collections.ConfigDict({**training, "model": meta["model"]})
    slug = meta.get("text_encoder", {}).get("slug")
    if slug:
        config.data.feature_slug = slug  # the features the model was trained on, no other
    return config


def check_task(meta: dict, windows: str | Path) -> None:
    """The windows must be of the task the model was trained on (a ValueError naming the
    differing field); a folder without a recorded task spec is not checked."""
    want = meta.get("task", {})
    got = dataclasses.asdict(forecast_inputs.task_of(windows))
    for key in TASK_KEYS:
        if key in want and want[key] is not None and want[key] != got[key]:
            raise ValueError(f"{windows}: task {key}={got[key]!r}, the model was trained on "
                             f"{key}={want[key]!r} (task {want.get('name')!r})")


def restore(folder: str | Path, *, windows: str | None = None, text: str | None = None,
            score_without_text: bool = False):
    """(config, graphdef, params, rest, info) of a pretrained folder, as
    forecaster_setup.restore_model gives for a workdir. `windows` / `text` replace the recorded
    data folders; `score_without_text`: with no `text` and the recorded text folder gone,
    the windows are scored without annotations (a warning) instead of an error."""
    folder = Path(folder)
    meta = files.read_config(folder)
    config = training_config(meta)
    model = Forecaster.from_pretrained(folder)
    if windows:
        config.data.windows = str(windows)
    if text:
        config.data.text = str(text)
        config.language.source = "teacher"
    elif score_without_text and config.model.use_language and (
            not _text_folder(config) or not Path(_text_folder(config)).is_dir()):
        log.warning("%s: no --text and the training text folder %r is gone: scoring without "
                    "annotations (text_valid False everywhere)", folder, _text_folder(config))
        config.language.source = "none"
    if Path(str(config.data.get("windows", ""))).is_dir():
        check_task(meta, config.data.windows)
    graphdef, params, rest = split_model(model)
    params, rest = sharding_lib.replicate((params, rest), sharding_lib.data_mesh())
    src = meta.get("source", {})
    info = {"checkpoint": "pretrained", "step": src.get("step"),
            "pretrained": str(folder.resolve()), "trained_from": src.get("workdir")}
    return config, graphdef, params, rest, info


# -------------------------------------------------------------------------- the card
def _json_lines(d: dict) -> str:
    """A flat dict as JSON, one key a line (lists kept on their line)."""
    return "{\n" + ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}"
                               for k, v in sorted(d.items())) + "\n}"


def _fence(text: str, lang: str = "") -> str:
    return f"```{lang}\n{text}\n```"


def model_card(meta: dict, report: dict | None, *, command: str, given: bool,
               val: dict | None = None) -> str:
    """README.md: what the model is, its data and split, its test table, how it was
    trained, how to load it, its config."""
    task, enc, tr, src = meta["task"], meta["text_encoder"], meta["training"], meta["source"]
    data = tr.get("data", {})
    name = tr.get("name") or "forecaster"
    hz = f" at {task['rate_hz']:g} Hz" if task.get("rate_hz") else ""
    language = ("no language input (the no-language ablation)" if not enc["use_language"] else
                f"the {enc['text_dim']}-d text features of `{enc.get('model_id') or '?'}` "
                f"({enc.get('pool') or '?'} pooling), folder `features/{enc.get('slug') or '?'}/`"
                f" of the text dataset ({enc.get('source')} annotations)")
    rows = [("dataset (config)", f"`{name}`"),
            ("windows", f"`{data.get('windows')}` (source `{task.get('data_source', '?')}`)"),
            ("text", f"`{data.get('text')}`"),
            ("task", f"`{task.get('name')}`: {task.get('hist_steps')} history / "
                     f"{task.get('fut_steps')} future steps{hz}"),
            ("trained on", "the train split; checkpoint chosen on the val split by "
                           f"`{tr.get('eval', {}).get('best_metric')}`"),
            ("checkpoint", f"{src.get('checkpoint')}, step {src.get('step')} of "
                           f"`{src.get('workdir')}`"),
            ("language input", language),
            ("parameters", f"{meta['num_parameters']:,}")]
    about = markdown_table([["", "this model"], ["---", "---"], *[[a, b] for a, b in rows]])
    if report:
        step = report.get("step")
        note = ("" if step == src.get("step") else
                f"\n\n(scored at step {step}; this folder holds step {src.get('step')}: "
                f"rerun `python -m cotdrive_jax.evaluate --pretrained` on it)")
        metrics = (f"The `{report.get('split')}` split, {report.get('windows')} windows "
                   f"({100 * report.get('text_annotated', 0):.0f}% annotated), from "
                   f"`eval/{report.get('split')}.json` of the workdir:\n\n"
                   f"{report.get('table', '')}\n\n{report.get('min_k_table', '')}{note}")
    else:
        metrics = ("No eval JSON in the workdir: score it with `python -m "
                   "cotdrive_jax.evaluate --pretrained THIS_FOLDER --windows W --text T`.")
    if val:
        keys = [k for k in val if k.startswith(("rmse_", "ade", "fde", "wsade", "wsfde"))]
        if keys:
            metrics += "\n\nValidation at the chosen step: " + ", ".join(
                f"{k} {val[k]:.3f}" for k in keys if isinstance(val[k], int | float)) + "."
    how = _fence(command, "bash") + ("" if given else
                                     "\n\n(rebuilt from the config's name; config.json's "
                                     "`training` and `model` hold every resolved field)")
    slug_arg = f" --text TEXT_FOLDER_WITH_features/{enc.get('slug')}" if enc.get("slug") else ""
    return f"""---
library_name: cotdrive_jax
tags: [motion-forecasting, trajectory-prediction, cot-drive, jax, flax]
datasets: [{name}]
---

# CoT-Drive forecaster `{name}`

{about}

## Test metrics

{metrics}

## How it was trained

{how}

## Use

```bash
python -m cotdrive_jax.evaluate --pretrained THIS_FOLDER --windows WINDOWS{slug_arg}
python -m cotdrive_jax.export --pretrained THIS_FOLDER --out TORCH_FOLDER
```

```python
from cotdrive_jax.model import Forecaster
model = Forecaster.from_pretrained("THIS_FOLDER")   # JAX
from cotdrive_jax.export.pretrained import load_pretrained
module = load_pretrained("THIS_FOLDER")             # PyTorch (the export's TorchForecaster)
```

Files: `config.json` (below: `model`; also `task`, `text_encoder`, `training`, `source`),
`model.safetensors` (parameters named by their NNX paths, e.g. `language.lstm.wx.kernel`).

## Model config

{_fence(_json_lines(meta['model']), 'json')}
"""


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m cotdrive_jax.pretrained",
                                description="Write a pretrained forecaster folder "
                                            "(config.json, model.safetensors, README.md) "
                                            "from a training workdir.")
    p.add_argument("--workdir", required=True, help="a cotdrive_jax.train workdir")
    p.add_argument("--out", required=True, help="the folder (replaced if an earlier one)")
    p.add_argument("--checkpoint", default="best", choices=("best", "latest"))
    p.add_argument("--command", default=None, help="the training command, for the card")
    args = p.parse_args(argv)
    quiet_libraries()
    try:
        meta = save_pretrained(args.workdir, args.out, which=args.checkpoint,
                               command=args.command)
    except (FileNotFoundError, FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e
    src = meta["source"]
    print(f"{args.workdir} ({src['checkpoint']} checkpoint, step {src['step']}) -> {args.out}: "
          f"{meta['num_parameters']:,} parameters, task {meta['task'].get('name')}, "
          f"features {meta['text_encoder'].get('slug')}")


if __name__ == "__main__":
    main()
