"""Train the CoT-Drive forecaster (stage 2) on prepared windows and cached text features.

    python -m cotdrive_jax.train --config configs/sumo_highway.py --workdir runs/sumo_highway/train
    python -m cotdrive_jax.train --config configs/highd.py:tiny --config.train.epochs=2 \
        --workdir /tmp/highd-tiny
    python -m cotdrive_jax.evaluate --workdir runs/sumo_highway/train      # test table

Importable: `train_and_evaluate(config, workdir) -> dict` (validation every epoch; the
test split is evaluate.py's job).

WORKDIR after a run:
    config.json          the resolved config (model fields filled from the data); evaluate
                         rebuilds the model from it
    metrics.jsonl        one JSON row per log interval ("split": "train") and validation
                         ("split": "val"); rewritten to the restored step on resume
    tb/                  TensorBoard event files (tensorboardX; `tensorboard --logdir`)
    checkpoints/<step>/  the latest `train.keep` checkpoints: params, optimizer state,
                         step and the grain iterator (checkpoint.py)
    best/<step>/         parameters of the best validation step (config.eval.best_metric)
    summary.json         what `train_and_evaluate` returned

How a step runs: the NNX model is split once (graphdef, params, other variables) outside
jit; the pure step `(state, batch, rng) -> (state, metrics)` merges them inside, takes the
gradient of the stage-2 loss, clips it (global norm) and applies Adam with SGDR (cosine
annealing from train.lr to train.lr_min, restarted every train.restart_epochs). It is
jitted once over a 1-D "data" mesh of every device (sharding.py): the batch is split on
its leading axis, the state replicated and donated. Every step's metrics are fetched
before the next step is issued: the NaN/inf check needs them, and on CPU multi-device
steps issued back to back hang in an XLA rendezvous (DESIGN.md 9).

Resume: rerunning the same command on the same WORKDIR restores the newest checkpoint
(state, data iterator, log accumulators, best-so-far) and continues; the metrics equal an
uninterrupted run's (the step's rng is fold_in(seed, step), nothing else is random).
A non-finite loss or gradient norm stops the run (NonFiniteLoss, naming the step) before
anything of that step is saved, so the newest checkpoint is the last good one.

Several processes (`jax.distributed`): start the same command once per process with the
cluster variables sharding.py reads (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and
JAX_PROCESS_ID, or those of SLURM, Open MPI, a TPU slice; launch/ has a SLURM and a
Kubernetes JobSet template). Every process reads the same config, data and WORKDIR
(shared storage). The mesh spans every device of every process; train.batch_size is the
global batch and each process loads its batch_size / process_count rows per step from its
own shard of the training windows (pipeline.py: process k of K takes elements k, k+K, ...
of the one seeded order, so together they see exactly the windows one process would, in
the same steps). Validation: every process reads the whole val split and contributes a
contiguous block of each batch; the predictions are gathered to every process, so every
process computes the same metrics and the same "best" decision (process 0's is broadcast
to be sure). Checkpoints: every process calls orbax's save and restore (orbax writes the
replicated state once, from process 0); the grain iterator's position is per process
(checkpoints/<step>/data/process_<i>-of-<n>.json), so a run resumes with the same process
count. Process 0 alone writes config.json, metrics.jsonl, tb/, summary.json, the progress
bar and INFO logs; the others log warnings and errors only. The losses equal a single
process's on the same global batch up to float summation order (tests/test_distributed.py:
2 CPU processes over gloo against 1 process with 2 devices).
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import nnx

from cotdrive_jax import cli_logging, config_loader
from cotdrive_jax import sharding as sharding_lib
from cotdrive_jax.config_loader import load_config, load_config_module  # noqa: F401 (train.X)
from cotdrive_jax.data import forecast_inputs, pipeline
from cotdrive_jax.dtypes import resolve_dtype
from cotdrive_jax.io_utils import atomic_path, write_json

log = logging.getLogger("cotdrive_jax.train")

CONFIG_JSON = "config.json"
METRICS_JSONL = "metrics.jsonl"


class NonFiniteLoss(FloatingPointError):
    """The loss or the gradient norm became NaN/inf; the run stopped before saving it."""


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
    with atomic_path(workdir / CONFIG_JSON) as tmp:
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
    from cotdrive_jax.model import Forecaster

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


def make_train_step(graphdef, tx, *, alpha: float, num_lon: int):
    """The pure step (state, batch, rng) -> (state, metrics) (not jitted)."""
    from cotdrive_jax.losses import stage2_loss

    def step(state, batch, rng):
        del rng  # the model is deterministic (no dropout); kept for the interface

        def loss_fn(params):
            model = nnx.merge(graphdef, params, state["rest"])
            outputs = model(batch)
            return stage2_loss(outputs=outputs, batch=batch, alpha=alpha, num_lon=num_lon)

        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"])
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        metrics = dict(metrics, loss=loss, grad_norm=optax.global_norm(grads))
        new = {"step": state["step"] + 1, "params": params, "opt_state": opt_state,
               "rest": state["rest"]}
        return new, metrics

    return step


def jit_train_step(step_fn, mesh):
    repl, data = sharding_lib.replicated(mesh), sharding_lib.batch_sharding(mesh)
    return jax.jit(step_fn, in_shardings=(repl, data, repl), out_shardings=(repl, repl),
                   donate_argnums=(0,))


# ----------------------------------------------------------------------------- logging
class MetricsLog:
    """metrics.jsonl (one fsynced line per row) + TensorBoard event files (tensorboardX)."""

    def __init__(self, workdir: Path, *, resume_step: int | None, enabled: bool = True):
        self.path = workdir / METRICS_JSONL
        self.enabled = enabled
        self.writer = None
        if not enabled:
            return
        if resume_step is None:
            rows = []
        else:  # keep the rows up to the restored step: the rerun writes the rest again
            rows = [r for r in self.read(self.path) if r.get("step", 0) <= resume_step]
        with atomic_path(self.path) as tmp:
            tmp.write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))
        try:
            from tensorboardX import SummaryWriter
        except ImportError:  # optional: metrics.jsonl has everything
            log.warning("tensorboardX is not installed: no TensorBoard event files")
        else:
            purge = None if resume_step is None else resume_step + 1
            self.writer = SummaryWriter(str(workdir / "tb"), purge_step=purge)

    @staticmethod
    def read(path: str | Path) -> list[dict]:
        path = Path(path)
        if not path.exists():
            return []
        rows = []
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:  # a line torn by a kill: dropped
                continue
        return rows

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(row, sort_keys=True, default=_num) + "\n")
            f.flush()
            os.fsync(f.fileno())
        if self.writer is not None:
            split = row.get("split", "train")
            for k, v in row.items():
                if k in ("step", "epoch", "split") or not isinstance(v, int | float):
                    continue
                if v is not None and math.isfinite(v):
                    self.writer.add_scalar(f"{split}/{k}", v, row["step"])
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _num(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))


# ------------------------------------------------------------------------------- train
def train_and_evaluate(config, workdir: str | Path) -> dict:
    """Train `config` in `workdir` (resuming from its newest checkpoint), validating every
    `eval.val_every` epochs; returns a summary dict (also written to summary.json)."""
    from cotdrive_jax import evaluate as evaluate_lib
    from cotdrive_jax.checkpoint import RunCheckpoints, abstract

    sharding_lib.maybe_initialize_distributed()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    lead = sharding_lib.is_lead()
    folders = data_folders(config)
    task = forecast_inputs.task_of(folders["windows"])
    # Memory-mapped, pickled as its paths (a grain worker reopens the files); or, with
    # data.in_memory, the window fields copied into memory (pickled as arrays).
    source = forecast_inputs.forecast_source(
        folders["windows"], folders["text"], "train", slug=folders["slug"],
        text_dim=config.model.get("text_dim", 384), random_access=True)
    if config.data.get("in_memory", False):
        source = pipeline.ArraySource(forecast_inputs.in_memory(source.arrays))
    config = resolve_config(config, task, source.arrays["text_feat"].shape[1])
    if lead:
        save_config(config, workdir)
    tc = config.train

    ndev = int(tc.get("devices", 0))
    if ndev and jax.process_count() > 1 and ndev != jax.device_count():
        raise ValueError(f"train.devices={ndev} picks the first devices of one process; with "
                         f"{jax.process_count()} processes leave it 0 (all "
                         f"{jax.device_count()} devices)")
    mesh = sharding_lib.data_mesh(jax.devices()[:ndev] if ndev else None)
    sharding_lib.check_batch_size(tc.batch_size, mesh, "train.batch_size")
    local_bs = sharding_lib.local_batch_size(tc.batch_size)
    pcount, pindex = jax.process_count(), jax.process_index()
    full_epoch = pipeline.batches_per_epoch(len(source), local_bs, shard_count=pcount)
    if full_epoch == 0:
        raise ValueError(f"{len(source)} training windows are fewer than one batch of "
                         f"{tc.batch_size}")
    steps_per_epoch = int(tc.steps_per_epoch) or full_epoch
    total_steps = int(tc.epochs) * steps_per_epoch
    if tc.get("max_steps", 0):
        total_steps = min(total_steps, int(tc.max_steps))
    read_threads = int(config.data.get("read_threads", 0))
    loader = pipeline.make_loader(source, batch_size=local_bs, shuffle=True, seed=config.seed,
                                  num_epochs=None, shard_index=pindex, shard_count=pcount,
                                  worker_count=config.data.worker_count,
                                  prefetch=config.data.prefetch, read_threads=read_threads)
    iterator = iter(loader)

    model = build_model(config.model, config.seed)
    graphdef, params, rest = split_model(model)
    del model
    tx, schedule = make_optimizer(tc, steps_per_epoch)
    state = sharding_lib.replicate(init_state(params, rest, tx), mesh)
    num_params = int(sum(x.size for x in jax.tree.leaves(params)))

    ckpts = RunCheckpoints(workdir, keep=int(tc.keep))
    meta = {"acc": {}, "acc_steps": 0, "best": None, "best_step": None, "last_val": None}
    start = ckpts.latest_step()
    # Every process must resume from the same step (WORKDIR on storage they all share).
    sharding_lib.agree(start, f"the newest checkpoint in {workdir / 'checkpoints'} (null: "
                       f"none; is WORKDIR on storage every process shares?)")
    if start is not None:
        state, meta = ckpts.restore(start, abstract(state), iterator)
        log.info("resumed from %s at step %d", workdir / "checkpoints", start)
    elif lead and (workdir / "best").exists():
        # A fresh run in a reused workdir: an old best/ would outrank (or shadow) this
        # run's, and evaluate would score the old parameters.
        log.info("fresh run: removing the previous run's %s", workdir / "best")
        shutil.rmtree(workdir / "best")
    sharding_lib.sync("train_start")  # nobody touches best/ before it is gone
    step = int(jax.device_get(state["step"]))
    mlog = MetricsLog(workdir, resume_step=start, enabled=lead)

    train_step = jit_train_step(make_train_step(graphdef, tx, alpha=tc.alpha,
                                                num_lon=config.model.num_lon), mesh)
    validator = evaluate_lib.SplitRunner(graphdef, mesh, config, task)
    val_arrays = None
    best_metric = config.eval.best_metric
    base_rng = jax.random.key(int(config.seed))

    bar = None
    if lead and tc.progress:
        from tqdm import tqdm

        bar = tqdm(total=total_steps, initial=step, unit="step", desc=config.get("name", "train"),
                   dynamic_ncols=True)
    t_start = time.perf_counter()
    timed_steps, timed_s = 0, 0.0  # steps after the first of this process (compile excluded)
    val_result = meta.get("last_val")
    compiled = False
    try:
        while step < total_steps:
            t0 = time.perf_counter()
            host = forecast_inputs.batch_fields(next(iterator))
            batch = sharding_lib.shard_batch(host, mesh)
            rng = jax.random.fold_in(base_rng, step)
            if not compiled:
                # Compile first, then wait for every process: the step's collectives
                # (gloo on CPU) give a peer still compiling only 30 s, and compile times
                # differ (a busy host; a persistent compilation cache hit on one process
                # while another compiles: its entries match only the writer's key).
                train_step.lower(state, batch, rng).compile()
                sharding_lib.sync("train_step_compiled")
                compiled = True
            state, metrics = train_step(state, batch, rng)
            metrics = jax.device_get(metrics)  # blocks: NaN check, CPU rendezvous (module doc)
            step += 1
            bad = [k for k in ("loss", "grad_norm") if not np.isfinite(metrics[k])]
            if bad:
                msg = (f"non-finite {' and '.join(bad)} at step {step} (epoch "
                       f"{(step - 1) // steps_per_epoch + 1}): loss={float(metrics['loss'])}, "
                       f"grad_norm={float(metrics['grad_norm'])}; stopped without saving "
                       f"this step; the newest checkpoint in {workdir / 'checkpoints'} "
                       f"(step {ckpts.latest_step()}) is the last good one")
                mlog.write({"step": step, "split": "error", "error": msg})
                raise NonFiniteLoss(msg)
            dt = time.perf_counter() - t0
            if step - 1 != (start or 0):
                timed_steps += 1
                timed_s += dt
            acc = meta["acc"]
            for k, v in metrics.items():
                acc[k] = acc.get(k, 0.0) + float(v)
            meta["acc_steps"] += 1
            epoch = (step - 1) // steps_per_epoch + 1
            rate = tc.batch_size * timed_steps / timed_s if timed_s > 0 else None
            if step % tc.log_every == 0 or step == total_steps:
                row = {k: v / meta["acc_steps"] for k, v in acc.items()}
                row.update(step=step, epoch=epoch, split="train", lr=float(schedule(step - 1)))
                mlog.write(row)
                meta["acc"], meta["acc_steps"] = {}, 0
            if bar is not None:
                bar.update(1)
                if step % max(1, min(10, tc.log_every)) == 0 or step == total_steps:
                    bar.set_postfix(loss=f"{float(metrics['loss']):.3f}",
                                    samples_s=f"{rate:.0f}" if rate else "-")
            epoch_end = step % steps_per_epoch == 0 or step == total_steps
            val_every = int(config.eval.val_every)
            if epoch_end and val_every and (epoch % val_every == 0 or step == total_steps):
                if val_arrays is None:
                    val_arrays = forecast_inputs.spread_subset(
                        forecast_inputs.forecast_arrays(
                            folders["windows"], folders["text"], "val", slug=folders["slug"],
                            text_dim=config.model.text_dim), int(config.eval.val_windows))
                    if pcount > 1:
                        _compile_validation(validator, state, val_arrays, mesh)
                        sharding_lib.sync("val_step_compiled")  # as for the train step
                out = validator.run(state["params"], state["rest"], val_arrays)
                val_result = {**out["loss"], **out["model"]}
                value = val_result.get(best_metric)
                if value is None and best_metric in ("wsade", "wsfde"):
                    # WSADE needs windows of every type group; without pedestrians or
                    # bikes in the val split, the plain ADE (FDE) decides.
                    value = val_result.get(best_metric[2:])
                if value is None:
                    raise KeyError(f"eval.best_metric={best_metric!r} has no value among the "
                                   f"validation metrics {sorted(val_result)} (the val split "
                                   f"has {len(val_arrays['text_valid'])} windows)")
                improved = meta["best"] is None or value < meta["best"]
                # One decision for all: every process must call save_best, or none.
                improved = bool(sharding_lib.broadcast_json("improved", improved))
                if improved:
                    meta["best"], meta["best_step"] = float(value), step
                    ckpts.save_best(step, {"params": state["params"], "rest": state["rest"]},
                                    {"step": step, "epoch": epoch, "val": val_result})
                meta["last_val"] = val_result
                mlog.write({**val_result, "step": step, "epoch": epoch, "split": "val",
                            "best": improved})
                msg = (f"epoch {epoch} step {step}: val loss {val_result['loss']:.4f}, "
                       f"{best_metric} {value:.4f}{' (best)' if improved else ''}")
                (bar.write if bar is not None else log.info)(msg)
            if step % tc.ckpt_every == 0 or epoch_end:
                ckpts.save(step, state, iterator, meta)
    finally:
        if bar is not None:
            bar.close()
        mlog.close()
        ckpts.close()
    summary = {
        "workdir": str(workdir), "steps": step, "total_steps": total_steps,
        "steps_per_epoch": steps_per_epoch, "epochs": total_steps / steps_per_epoch,
        "batch_size": int(tc.batch_size), "devices": int(mesh.devices.size),
        "processes": pcount, "num_params": num_params,
        "samples_per_s": (tc.batch_size * timed_steps / timed_s) if timed_s > 0 else None,
        "train_seconds": time.perf_counter() - t_start,
        "best_step": meta["best_step"], "best_metric": best_metric, "best": meta["best"],
        "val": val_result,
    }
    if lead:
        write_json(workdir / "summary.json", summary)
    return summary


def _compile_validation(validator, state, val_arrays, mesh) -> None:
    """Compile the validation step before its first run, so that the processes can wait
    for each other before its collectives (as for the train step). The jit keeps the
    executable: the run's first call does not compile again. (Reaches into
    SplitRunner's jitted `_step`; does nothing if it is gone.)"""
    step = getattr(validator, "_step", None)
    if not hasattr(step, "lower"):
        return
    host, _, _ = next(forecast_inputs.iter_eval_batches(val_arrays, validator.batch_size))
    batch = sharding_lib.shard_global_batch(forecast_inputs.batch_fields(host), mesh)
    step.lower(state["params"], state["rest"], batch).compile()


# --------------------------------------------------------------------------------- CLI
def quiet_libraries() -> None:
    """INFO from this package; only warnings from orbax/absl (one line per file write)."""
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.WARNING)
    logging.getLogger("absl").setLevel(logging.WARNING)
    cli_logging.setup(force=True)
    for name in ("orbax", "jax._src.xla_bridge"):
        logging.getLogger(name).setLevel(logging.WARNING)


def _exit(code: int, several: bool, cause: BaseException) -> None:
    """Exit with `code`. One process of several exits at once (os._exit): jax's exit hook
    would wait up to 5 minutes for the others at a shutdown barrier, while they wait for
    this process in a collective; gone, it makes their collectives fail within a minute."""
    if not several:
        raise SystemExit(code) from cause
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main(argv=None) -> None:
    """The command line; `argv` includes the program name (default sys.argv)."""
    p = argparse.ArgumentParser(prog="python -m cotdrive_jax.train",
                                description=__doc__.split("\n\n")[0])
    config_loader.add_config_flags(p, what="training config")
    p.add_argument("--workdir", required=True,
                   help="run folder (resumed when it has checkpoints)")
    args = p.parse_args(config_loader.dotted_flags((sys.argv if argv is None else argv)[1:]))

    def run():
        quiet_libraries()
        several = False
        try:
            config = config_loader.load_config(args.config, args.set)
            config.lock()  # an override may set fields, not add them
            several = sharding_lib.maybe_initialize_distributed()
            if several and not sharding_lib.is_lead():
                logging.getLogger("cotdrive_jax").setLevel(logging.WARNING)  # process 0 logs
            summary = train_and_evaluate(config, args.workdir)
        except (FileNotFoundError, ValueError, NonFiniteLoss) as e:
            where = f"process {jax.process_index()} of {jax.process_count()}: " if several else ""
            print(f"error: {where}{e}", file=sys.stderr)
            _exit(2 if not isinstance(e, NonFiniteLoss) else 3, several, e)
        except Exception as e:
            if not several:
                raise
            import traceback  # stdlib, only on a failure of one process of several

            traceback.print_exc()
            _exit(1, several, e)
        if not sharding_lib.is_lead():
            return
        rate = summary["samples_per_s"]
        print(f"trained {summary['steps']} steps ({summary['epochs']:.2f} epochs) in "
              f"{summary['train_seconds']:.0f} s, "
              f"{'-' if rate is None else f'{rate:.0f}'} samples/s on "
              f"{summary['devices']} device(s); best {summary['best_metric']} "
              f"{summary['best']} at step {summary['best_step']} -> {summary['workdir']}")

    run()


if __name__ == "__main__":
    main()
