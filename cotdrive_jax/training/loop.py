"""The step loop of both training stacks (the forecaster's train.py, the student LM's
lm/finetune.py): resume, NaN stop, progress bar, metrics rows, validation, best, saves.

    result = run(task, state, workdir=WORKDIR, ckpts=RunCheckpoints(WORKDIR), plan=Plan(...))

A stack supplies a TrainTask (its batches, its step, its rows, its validation) and the
initial state; the loop owns everything between them:

Resume: the newest checkpoint in WORKDIR/checkpoints (the same step on every process)
gives the state, the data iterator's position (`task.iterator`, a grain iterator; a stack
whose batch is a function of the step has none), the log accumulators and the best so
far; metrics.jsonl is cut back to that step (metrics_log.py), so a resumed run writes
the rows an uninterrupted one would. A fresh run in a reused WORKDIR removes its old
best/ first. The rest of the run must be a function of (state, step): the stacks draw
their randomness from the step.

Each step: `task.next_batch(step)`, `task.train_step(state, batch, step)` -> the new state
and its metrics on the host (fetched before the next step is issued: the NaN check needs
them, and on CPU multi-device steps issued back to back hang in an XLA rendezvous). A
non-finite "loss" or "grad_norm" stops the run (NonFiniteLoss naming the step, its place
in the data and the last good checkpoint) before anything of that step is saved; an
"error" row records it. Every `plan.row_every` steps (and at the last) one "train" row
holds the mean of the metrics since the previous row (`task.train_row` adds its fields).

Validation: at the ends of every `plan.val_every`-th epoch, at the last step
(`plan.val_at_end`) and before the first step of a fresh run (`plan.val_at_start`);
`task.validate` gives the values of a "val" row. With `plan.best_metric` (lower is
better; `task.score` reads it), an improvement saves `task.best_tree(state)` to best/,
decided by process 0 for all.

Checkpoints: every `plan.ckpt_every` steps, at every epoch end and at the last step,
after that step's validation. `plan.kill_at_step` (tests) SIGKILLs the process right
after that step's save, as kill -9 would (an async save may be in flight).

Process 0 alone writes metrics and the progress bar (sharding.is_lead); every process
runs the steps, validations and saves.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import os
import shutil
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from cotdrive_jax import sharding as sharding_lib
from cotdrive_jax.training.checkpoints import RunCheckpoints, abstract
from cotdrive_jax.training.metrics_log import MetricsLog

log = logging.getLogger(__name__)

FINITE = ("loss", "grad_norm")  # metrics that stop the run when NaN or inf


class NonFiniteLoss(FloatingPointError):
    """The loss or the gradient norm became NaN/inf; the run stopped before saving it."""


@dataclasses.dataclass(frozen=True)
class Plan:
    """When the loop does what (module docstring); steps count from 1."""

    total_steps: int  # the run stops after this step (its budget)
    steps_per_epoch: int
    row_every: int = 1  # a "train" row every N steps (the mean over them) and at the last
    ckpt_every: int = 0  # 0: at epoch ends and the last step only
    val_every: int = 1  # epochs; 0: never
    val_at_end: bool = True  # validate at the last step even when it ends no epoch
    val_at_start: bool = False  # a fresh run validates at step 0
    best_metric: str | None = None  # None: no best/ checkpoint
    progress: bool = True
    desc: str = "train"
    samples_per_step: int = 0  # the progress bar's samples/s (0: none)
    split_key: str = "split"  # metrics.jsonl's split field
    owner: str = "this run"  # who writes metrics.jsonl (its errors name it)
    kill_at_step: int = 0  # tests: SIGKILL after this step's checkpoint


class TrainTask:
    """What a stack supplies to `run`. Override next_batch, train_step, train_row and,
    to validate, validate; the rest have defaults."""

    iterator: Any = None  # a grain iterator checkpointed beside the state (None: none)

    def next_batch(self, step: int):
        """The batch of step `step` (0-based: the steps done so far)."""
        raise NotImplementedError

    def train_step(self, state, batch, step: int) -> tuple[Any, dict]:
        """(new state, metrics on the host: floats, at least "loss")."""
        raise NotImplementedError

    def train_row(self, step: int, means: dict) -> dict:
        """The fields of a "train" row from the means of the metrics since the last row
        (the loop adds step, epoch and the split)."""
        return means

    def epoch_of(self, step: int):
        """The epoch written beside `step` in rows and messages."""
        return step

    def where(self, step: int) -> str:
        """Where step `step` (1-based) is in the data, for the NaN message."""
        return f"step {step}"

    def validate(self, state, step: int) -> dict | None:
        """The values of a "val" row (with "loss"), or None: no validation."""
        return None

    def score(self, values: dict) -> float:
        """The value of the best metric among `values` (lower is better)."""
        raise NotImplementedError

    def best_tree(self, state):
        """What best/ keeps of `state`."""
        return state

    def checkpoint_meta(self, step: int) -> dict:
        """JSON-able fields of the stack saved in the checkpoint's meta."""
        return {}

    def check_row(self, row: dict) -> list[str]:
        """Bad fields of a metrics row of an earlier run (resume); [] when it is fine."""
        return []


@dataclasses.dataclass
class Result:
    state: Any
    step: int  # steps done (== plan.total_steps unless stopped)
    start: int | None  # the checkpoint resumed from (None: a fresh run)
    steps_run: int  # steps of this process's run
    timed_steps: int  # those after its first (that one compiles)
    timed_s: float
    seconds: float  # since the loop started (validation included)
    meta: dict  # best, best_step, last_val


def run(task: TrainTask, state, *, workdir: str | Path, ckpts: RunCheckpoints,
        plan: Plan) -> Result:
    """Train `state` to plan.total_steps in `workdir`, resuming from its newest checkpoint
    (module docstring). Closes `ckpts` (after every save in flight has landed)."""
    workdir = Path(workdir)
    lead = sharding_lib.is_lead()
    meta = {"acc": {}, "acc_steps": 0, "best": None, "best_step": None, "last_val": None}
    mlog = bar = None
    try:
        start = ckpts.latest_step()
        # Every process must resume from the same step (WORKDIR on storage they all share).
        sharding_lib.agree(start, f"the newest checkpoint in {ckpts.directory} (null: "
                           f"none; is WORKDIR on storage every process shares?)")
        if start is not None:
            state, saved = ckpts.restore(start, abstract(state), task.iterator)
            meta.update({k: saved[k] for k in meta if k in saved})
            log.info("resumed from %s at step %d", ckpts.directory, start)
        elif lead and (workdir / "best").exists():
            # A fresh run in a reused workdir: an old best/ would outrank (or shadow) this
            # run's, and evaluate would score the old parameters.
            log.info("fresh run: removing the previous run's %s", workdir / "best")
            shutil.rmtree(workdir / "best")
        sharding_lib.sync("train_start")  # nobody touches best/ before it is gone
        step = start or 0
        mlog = MetricsLog(workdir, resume_step=start, enabled=lead, split_key=plan.split_key,
                          check=task.check_row, owner=plan.owner)
        if lead and plan.progress:
            bar = tqdm(total=plan.total_steps, initial=step, unit="step", desc=plan.desc,
                       dynamic_ncols=True)
        loop = _Loop(task, plan, ckpts, mlog, bar, meta)
        if start is None and plan.val_at_start:
            loop.validate(state, 0)
        state, step = loop.steps(state, step, start)
    finally:
        if bar is not None:
            bar.close()
        if mlog is not None:
            mlog.close()
        ckpts.wait()  # an error stops the run, but a save in flight still completes
        ckpts.close()
    return Result(state=state, step=step, start=start, steps_run=loop.steps_run,
                  timed_steps=loop.timed_steps, timed_s=loop.timed_s,
                  seconds=time.perf_counter() - loop.t_start,
                  meta={k: meta[k] for k in ("best", "best_step", "last_val")})


class _Loop:
    """The state of one `run` between its steps."""

    def __init__(self, task, plan, ckpts, mlog, bar, meta):
        self.task, self.plan, self.ckpts, self.mlog, self.bar = task, plan, ckpts, mlog, bar
        self.meta = meta
        self.t_start = time.perf_counter()
        self.steps_run = self.timed_steps = 0
        self.timed_s = 0.0

    def say(self, msg: str) -> None:
        (self.bar.write if self.bar is not None else log.info)(msg)

    def steps(self, state, step: int, start: int | None):
        task, plan, meta = self.task, self.plan, self.meta
        spe, total = plan.steps_per_epoch, plan.total_steps
        while step < total:
            t0 = time.perf_counter()
            batch = task.next_batch(step)
            state, metrics = task.train_step(state, batch, step)
            step += 1
            self.stop_if_not_finite(step, metrics)
            dt = time.perf_counter() - t0
            self.steps_run += 1
            if step - 1 != (start or 0):  # the first step of a process compiles
                self.timed_steps += 1
                self.timed_s += dt
            acc = meta["acc"]
            for k, v in metrics.items():
                acc[k] = acc.get(k, 0.0) + float(v)
            meta["acc_steps"] += 1
            if step % plan.row_every == 0 or step == total:
                row = task.train_row(step, {k: v / meta["acc_steps"] for k, v in acc.items()})
                self.mlog.write({**row, "step": step, "epoch": task.epoch_of(step),
                                 plan.split_key: "train"})
                meta["acc"], meta["acc_steps"] = {}, 0
            self.progress(step, metrics)
            epoch_end = step % spe == 0
            epoch = (step - 1) // spe + 1  # the epoch this step belongs to (from 1)
            if plan.val_every and ((epoch_end and epoch % plan.val_every == 0)
                                   or (plan.val_at_end and step == total)):
                self.validate(state, step)
            if (plan.ckpt_every and step % plan.ckpt_every == 0) or epoch_end or step == total:
                # A deep copy: an async save serialises later, after the next steps have
                # added to meta["acc"] in place.
                self.ckpts.save(step, state, task.iterator,
                                {**task.checkpoint_meta(step), **copy.deepcopy(meta)})
            if plan.kill_at_step and step == plan.kill_at_step:
                # For the resume tests: die as a kill -9 would (the save may be in flight).
                os.kill(os.getpid(), signal.SIGKILL)
        return state, step

    def stop_if_not_finite(self, step: int, metrics: dict) -> None:
        bad = [k for k in FINITE if k in metrics and not np.isfinite(metrics[k])]
        if not bad:
            return
        values = ", ".join(f"{k}={float(metrics[k])}" for k in FINITE if k in metrics)
        msg = (f"non-finite {' and '.join(bad)} at step {step} ({self.task.where(step)}): "
               f"{values}; stopped without saving this step; the newest checkpoint in "
               f"{self.ckpts.directory} (step {self.ckpts.latest_step()}) is the last good "
               f"one")
        self.mlog.write({"step": step, self.plan.split_key: "error", "error": msg})
        raise NonFiniteLoss(msg)

    def progress(self, step: int, metrics: dict) -> None:
        if self.bar is None:
            return
        self.bar.update(1)
        plan = self.plan
        if step % max(1, min(10, plan.row_every)) == 0 or step == plan.total_steps:
            rate = (plan.samples_per_step * self.timed_steps / self.timed_s
                    if self.timed_s > 0 and plan.samples_per_step else None)
            self.bar.set_postfix(loss=f"{float(metrics['loss']):.3f}",
                                 samples_s=f"{rate:.0f}" if rate else "-")

    def validate(self, state, step: int) -> None:
        values = self.task.validate(state, step)
        if values is None:
            return
        task, meta, plan = self.task, self.meta, self.plan
        epoch = task.epoch_of(step)
        row = {**values, "step": step, "epoch": epoch, plan.split_key: "val"}
        msg = f"epoch {epoch} step {step}: val loss {values['loss']:.4f}"
        if plan.best_metric:
            value = task.score(values)
            improved = meta["best"] is None or value < meta["best"]
            # One decision for all: every process must call save_best, or none.
            improved = bool(sharding_lib.broadcast_json("improved", improved))
            if improved:
                meta["best"], meta["best_step"] = float(value), step
                self.ckpts.save_best(step, task.best_tree(state),
                                     {"step": step, "epoch": epoch, "val": values})
            row["best"] = improved
            msg += f", {plan.best_metric} {value:.4f}{' (best)' if improved else ''}"
        meta["last_val"] = values
        self.mlog.write(row)
        self.say(msg)
