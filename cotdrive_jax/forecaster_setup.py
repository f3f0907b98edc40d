"""The forecaster's setup, shared by training, evaluation, pretrained folders and export:
its config (resolved from the data, saved in and read from a workdir), its data folders,
the model (built, split, abstract), the optimizer and train state, and the model of a
workdir's checkpoint.

    config = resolve_config(config, task, text_dim); save_config(config, workdir)
    model = build_model(config.model, seed); graphdef, params, rest = split_model(model)
    tx, schedule = make_optimizer(config.train, steps_per_epoch)
    state = init_state(params, rest, tx)
    config, graphdef, params, rest, info = restore_model(workdir, which="best")

The optimizer: the global-norm clip of train.clip_norm, then Adam with SGDR (cosine
annealing from train.lr to train.lr_min, restarted every train.restart_epochs).
"""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import optax
from absl import logging as absl_logging
from flax import nnx

from cotdrive_jax import cli_logging
from cotdrive_jax import sharding as sharding_lib
from cotdrive_jax.data import forecast_inputs
from cotdrive_jax.dtypes import resolve_dtype
from cotdrive_jax.io_utils import atomic_path
from cotdrive_jax.model import Forecaster
from cotdrive_jax.training.checkpoints import RunCheckpoints, abstract, restore_best

log = logging.getLogger("cotdrive_jax.forecaster_setup")

CONFIG_JSON = "config.json"


# ----------------------------------------------------------------------------- configs
def data_folders(config) -> dict[str, Any]:
    """{"windows", "text", "slug"} for the config; errors name a missing folder.

    The text folder follows config.language.source: "teacher" reads data.text (the
    teacher's dataset); "student" reads language.student_text (the student LM's
    annotations of the same windows, issue 5)."""
    prepare = config.data.get("prepare", "")
    windows = str(config.data.windows)
    source = config.language.source
    if source == "teacher":
        text = str(config.data.text)
    elif source == "student":
        text = str(config.language.get("student_text", ""))
        if not text:
            raise ValueError("language.source='student' needs language.student_text (the "
                             "student's annotation dataset folder with features/)")
    elif source == "none":
        text = ""
    else:
        raise ValueError(f"language.source={source!r}: 'teacher', 'student' or 'none'")
    _require(windows, "prepared windows", prepare)
    if text:
        _require(text, f"text ({source})", prepare)
        if not (Path(text) / "features").is_dir():
            raise FileNotFoundError(
                f"text folder {text!r} has no features/: cache them with python -m "
                f"cotdrive_jax.text.features --dataset {text}")
    return {"windows": windows, "text": text or None,
            "slug": config.data.get("feature_slug", "") or None}


def _require(path: str, what: str, prepare: str) -> None:
    if not Path(path).is_dir():
        hint = f" Prepare it with:\n{prepare}\n" if prepare else " "
        raise FileNotFoundError(f"{what} folder {path!r} not found.{hint}or point the config "
                                f"at it (--config.data.windows=DIR --config.data.text=DIR)")


def resolve_config(config, task, text_dim: int) -> ml_collections.ConfigDict:
    """A copy of `config` with the model's data-dependent fields set from the data."""
    want = config.get("task", "")
    family = "highway" if task.highway else "urban"
    if want and want != family and want != task.name:
        raise ValueError(f"config {config.get('name')!r} is for the {want} task but the "
                         f"windows in {config.data.windows} are {task.name!r}")
    c = ml_collections.ConfigDict(copy.deepcopy(config.to_dict()))
    c.model.hist_steps = task.hist_steps
    c.model.fut_steps = task.fut_steps
    c.model.num_agents = 1 + task.max_neighbours
    c.model.text_dim = int(text_dim)
    c.model.dtype = resolve_dtype(c.model.dtype, what="forecaster")
    if "num_features" in c.model:
        c.model.num_features = forecast_inputs.tasks_lib.NUM_FEATURES
    return c


def save_config(config, workdir: Path) -> None:
    with atomic_path(Path(workdir) / CONFIG_JSON) as tmp:
        tmp.write_text(config.to_json_best_effort(indent=2, sort_keys=True) + "\n")


def read_config(workdir: str | Path) -> ml_collections.ConfigDict:
    path = Path(workdir) / CONFIG_JSON
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: not a training workdir")
    return ml_collections.ConfigDict(json.loads(path.read_text()))


# ------------------------------------------------------------------------ model, state
def build_model(model_config, seed: int, *, jit: bool = True):
    """The Forecaster with its initial parameters. `jit`: initialise in one compiled
    program instead of hundreds of eager ops (each of which XLA compiles on first use)."""
    if not jit:
        return Forecaster(model_config, rngs=nnx.Rngs(int(seed)))
    return nnx.jit(lambda key: Forecaster(model_config, rngs=nnx.Rngs(key)))(
        jax.random.key(int(seed)))


def split_model(model):
    """(graphdef, params, rest): trainable nnx.Param leaves and every other variable."""
    return nnx.split(model, nnx.Param, ...)


def abstract_model(model_config):
    """(graphdef, abstract params, abstract rest) without allocating parameters."""
    model = nnx.eval_shape(lambda: build_model(model_config, 0, jit=False))
    return split_model(model)


def learning_rate(train_config, steps_per_epoch: int):
    """SGDR (cosine annealing with warm restarts): within each cycle of restart_epochs
    epochs the rate decays from lr to lr_min on a cosine, then restarts at lr.

    The same values as optax.sgdr_schedule with equal cycles and no warm-up, written as one
    cosine of (step mod cycle) so the compiled step does not depend on the run's length."""
    cycle = max(1, int(round(train_config.restart_epochs * steps_per_epoch)))
    lr, lr_min = float(train_config.lr), float(train_config.lr_min)
    cosine = optax.cosine_decay_schedule(lr, cycle, alpha=lr_min / lr)
    return lambda count: cosine(jnp.mod(count, cycle))


def make_optimizer(train_config, steps_per_epoch: int):
    schedule = learning_rate(train_config, steps_per_epoch)
    tx = optax.chain(optax.clip_by_global_norm(train_config.clip_norm),
                     optax.adam(schedule, b1=train_config.b1, b2=train_config.b2))
    return tx, schedule


def init_state(params, rest, tx) -> dict:
    return {"step": jnp.zeros((), jnp.int32), "params": params,
            "opt_state": tx.init(params), "rest": rest}


# ------------------------------------------------------------------ a workdir's model
def restore_model(workdir: str | Path, *, which: str = "best"):
    """(config, graphdef, params, rest, info) of a training workdir: its best validation
    checkpoint ("best"; the newest when no validation ran) or its newest ("latest")."""
    workdir = Path(workdir)
    config = read_config(workdir)
    mesh = sharding_lib.data_mesh()
    repl = sharding_lib.replicated(mesh)
    graphdef, params_a, rest_a = abstract_model(config.model)
    put = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=repl),
                       {"params": params_a, "rest": rest_a})
    if which not in ("best", "latest"):
        raise ValueError(f"checkpoint {which!r}: 'best' or 'latest'")
    if which == "best":
        got = restore_best(workdir, put)
        if got is not None:
            tree, meta, step = got
            return config, graphdef, tree["params"], tree["rest"], {
                "checkpoint": "best", "step": step, "val": meta.get("val")}
        log.warning("%s: no best checkpoint (no validation yet); using the newest", workdir)
    # The newest full train state: build its abstract tree the way train.py does.
    tx, _ = make_optimizer(config.train, 1)
    state_a = jax.eval_shape(lambda: init_state(put["params"], put["rest"], tx))
    state_a = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=repl),
                           state_a)
    ckpts = RunCheckpoints(workdir)
    try:
        step = ckpts.latest_step()
        if step is None:
            raise FileNotFoundError(f"{workdir}: no checkpoint (train first: python -m "
                                    f"cotdrive_jax.train --config ... --workdir {workdir})")
        state, _ = ckpts.restore(step, abstract(state_a), None)
    finally:
        ckpts.close()
    return config, graphdef, state["params"], state["rest"], {"checkpoint": "latest",
                                                              "step": step}


# ----------------------------------------------------------------------------- logging
def quiet_libraries() -> None:
    """INFO from this package; only warnings from orbax/absl (one line per file write)."""
    absl_logging.set_verbosity(absl_logging.WARNING)
    logging.getLogger("absl").setLevel(logging.WARNING)
    cli_logging.setup(force=True)
    for name in ("orbax", "jax._src.xla_bridge"):
        logging.getLogger(name).setLevel(logging.WARNING)
