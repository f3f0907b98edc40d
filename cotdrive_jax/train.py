"""Train the CoT-Drive forecaster (stage 2) on prepared windows and cached text features.

    python -m cotdrive_jax.train --config configs/sumo_highway.py --workdir runs/sumo_highway/train
    python -m cotdrive_jax.train --config configs/highd.py:tiny --config.train.epochs=2 \
        --workdir /tmp/highd-tiny
    python -m cotdrive_jax.evaluate --workdir runs/sumo_highway/train      # test table

Importable: `train_and_evaluate(config, workdir) -> dict` (validation every epoch; the
test split is evaluate.py's job). The setup it shares with evaluation (config, data
folders, model, optimizer, state) is forecaster_setup.py; the loop it shares with the
student LM's fine-tuning (resume, NaN stop, progress, metrics, validation, best,
checkpoints) is training/loop.py. This module supplies the forecaster's part: the step,
the grain batches, the rows and the validation (a training.loop.TrainTask).

WORKDIR after a run:
    config.json          the resolved config (model fields filled from the data); evaluate
                         rebuilds the model from it
    metrics.jsonl        one JSON row per log interval ("split": "train") and validation
                         ("split": "val"); rewritten to the restored step on resume
    tb/                  TensorBoard event files (tensorboardX; `tensorboard --logdir`)
    checkpoints/<step>/  the latest `train.keep` checkpoints: params, optimizer state,
                         step and the grain iterator (training/checkpoints.py)
    best/<step>/         parameters of the best validation step (config.eval.best_metric)
    summary.json         what `train_and_evaluate` returned

How a step runs: the NNX model is split once (graphdef, params, other variables) outside
jit; the pure step `(state, batch, rng) -> (state, metrics)` merges them inside, takes the
gradient of the stage-2 loss, clips it (global norm) and applies Adam with SGDR (cosine
annealing from train.lr to train.lr_min, restarted every train.restart_epochs). It is
jitted once over a 1-D "data" mesh of every device (sharding.py): the batch is split on
its leading axis, the state replicated and donated. Every step's metrics are fetched
before the next step is issued: the NaN/inf check needs them, and on CPU multi-device
steps issued back to back hang in an XLA rendezvous (docs/design.md section 9.3).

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
import logging
import os
import sys
from pathlib import Path

import jax
import optax
from flax import nnx

from cotdrive_jax import config_loader, host_memory
from cotdrive_jax import evaluate as evaluate_lib
from cotdrive_jax import sharding as sharding_lib
from cotdrive_jax.config_loader import load_config, load_config_module
from cotdrive_jax.data import forecast_inputs, pipeline
from cotdrive_jax.forecaster_setup import (
    CONFIG_JSON,
    abstract_model,
    build_model,
    data_folders,
    init_state,
    learning_rate,
    make_optimizer,
    quiet_libraries,
    read_config,
    resolve_config,
    save_config,
    split_model,
)
from cotdrive_jax.io_utils import write_json
from cotdrive_jax.losses import stage2_loss
from cotdrive_jax.training import loop
from cotdrive_jax.training.checkpoints import RunCheckpoints
from cotdrive_jax.training.loop import NonFiniteLoss
from cotdrive_jax.training.metrics_log import METRICS_JSONL, MetricsLog

log = logging.getLogger("cotdrive_jax.train")

# The names this module has always offered (notebooks, tests and benches use train.X);
# the setup ones live in forecaster_setup, the loop's in training/.
__all__ = ["CONFIG_JSON", "METRICS_JSONL", "MetricsLog", "NonFiniteLoss", "abstract_model",
           "build_model", "data_folders", "init_state", "jit_train_step", "learning_rate",
           "load_config", "load_config_module", "main", "make_optimizer", "make_train_step",
           "quiet_libraries", "read_config", "resolve_config", "save_config", "split_model",
           "train_and_evaluate"]


# --------------------------------------------------------------------------------- step
def make_train_step(graphdef, tx, *, alpha: float, num_lon: int):
    """The pure step (state, batch, rng) -> (state, metrics) (not jitted)."""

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


class ForecasterTask(loop.TrainTask):
    """The forecaster's part of training.loop: grain batches sharded over the mesh, the
    jitted step, "train" rows with the learning rate, validation on the val split."""

    def __init__(self, config, *, folders: dict, task, mesh, iterator, step_fn, schedule,
                 graphdef, steps_per_epoch: int):
        self.config, self.folders, self.mesh, self.iterator = config, folders, mesh, iterator
        self.step_fn, self.schedule, self.spe = step_fn, schedule, steps_per_epoch
        self.validator = evaluate_lib.SplitRunner(graphdef, mesh, config, task)
        self.val_arrays = None
        self.base_rng = jax.random.key(int(config.seed))
        self.compiled = False

    def next_batch(self, step: int):
        host = forecast_inputs.batch_fields(next(self.iterator))
        return sharding_lib.shard_batch(host, self.mesh)

    def train_step(self, state, batch, step: int):
        rng = jax.random.fold_in(self.base_rng, step)
        if not self.compiled:
            # Compile first, then wait for every process: the step's collectives (gloo on
            # CPU) give a peer still compiling only 30 s, and compile times differ (a busy
            # host; a persistent compilation cache hit on one process while another
            # compiles: its entries match only the writer's key).
            self.step_fn.lower(state, batch, rng).compile()
            sharding_lib.sync("train_step_compiled")
            self.compiled = True
        state, metrics = self.step_fn(state, batch, rng)
        return state, jax.device_get(metrics)  # blocks: NaN check, CPU rendezvous

    def train_row(self, step: int, means: dict) -> dict:
        return {**means, "lr": float(self.schedule(step - 1))}

    def epoch_of(self, step: int) -> int:
        return (step - 1) // self.spe + 1

    def where(self, step: int) -> str:
        return f"epoch {self.epoch_of(step)}"

    def validate(self, state, step: int) -> dict:
        if self.val_arrays is None:
            f, c = self.folders, self.config
            self.val_arrays = forecast_inputs.spread_subset(
                forecast_inputs.forecast_arrays(f["windows"], f["text"], "val", slug=f["slug"],
                                                text_dim=c.model.text_dim),
                int(c.eval.val_windows))
            if len(self.val_arrays["text_valid"]) == 0:
                raise ValueError(f"{f['windows']}: the val split has no windows, and "
                                 f"validation (the best checkpoint) needs some: prepare "
                                 f"more data")
            if jax.process_count() > 1:
                _compile_validation(self.validator, state, self.val_arrays, self.mesh)
                sharding_lib.sync("val_step_compiled")  # as for the train step
        out = self.validator.run(state["params"], state["rest"], self.val_arrays)
        return {**out["loss"], **out["model"]}

    def score(self, values: dict) -> float:
        best_metric = self.config.eval.best_metric
        value = values.get(best_metric)
        if value is None and best_metric in ("wsade", "wsfde"):
            # WSADE needs windows of every type group; without pedestrians or bikes in the
            # val split, the plain ADE (FDE) decides.
            value = values.get(best_metric[2:])
        if value is None:
            raise KeyError(f"eval.best_metric={best_metric!r} has no value among the "
                           f"validation metrics {sorted(values)} (the val split has "
                           f"{len(self.val_arrays['text_valid'])} windows)")
        return value

    def best_tree(self, state):
        return {"params": state["params"], "rest": state["rest"]}


# ------------------------------------------------------------------------------- train
def train_and_evaluate(config, workdir: str | Path) -> dict:
    """Train `config` in `workdir` (resuming from its newest checkpoint), validating every
    `eval.val_every` epochs; returns a summary dict (also written to summary.json)."""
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

    model = build_model(config.model, config.seed)
    graphdef, params, rest = split_model(model)
    del model
    tx, schedule = make_optimizer(tc, steps_per_epoch)
    state = sharding_lib.replicate(init_state(params, rest, tx), mesh)
    num_params = int(sum(x.size for x in jax.tree.leaves(params)))

    step_fn = jit_train_step(make_train_step(graphdef, tx, alpha=tc.alpha,
                                             num_lon=config.model.num_lon), mesh)
    fc = ForecasterTask(config, folders=folders, task=task, mesh=mesh, iterator=iter(loader),
                        step_fn=step_fn, schedule=schedule, graphdef=graphdef,
                        steps_per_epoch=steps_per_epoch)
    best_metric = config.eval.best_metric
    plan = loop.Plan(total_steps=total_steps, steps_per_epoch=steps_per_epoch,
                     row_every=int(tc.log_every), ckpt_every=int(tc.ckpt_every),
                     val_every=int(config.eval.val_every), val_at_end=True,
                     best_metric=best_metric, progress=bool(tc.progress),
                     desc=config.get("name", "train"), samples_per_step=int(tc.batch_size),
                     owner="cotdrive_jax.train",
                     kill_at_step=int(tc.get("debug_kill_at_step", 0)))
    result = loop.run(fc, state, workdir=workdir, ckpts=RunCheckpoints(workdir,
                                                                       keep=int(tc.keep)),
                      plan=plan)
    timed = result.timed_s > 0
    summary = {
        "workdir": str(workdir), "steps": result.step, "total_steps": total_steps,
        "steps_per_epoch": steps_per_epoch, "epochs": total_steps / steps_per_epoch,
        "batch_size": int(tc.batch_size), "devices": int(mesh.devices.size),
        "processes": pcount, "num_params": num_params,
        "samples_per_s": tc.batch_size * result.timed_steps / result.timed_s if timed else None,
        "train_seconds": result.seconds,
        "best_step": result.meta["best_step"], "best_metric": best_metric,
        "best": result.meta["best"], "val": result.meta["last_val"],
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
        host_memory.keep_freed_memory()  # before JAX's thread pool starts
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
