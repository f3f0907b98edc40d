"""Orbax checkpoints of a training run: the latest few for resuming, the best for evaluation.

    WORKDIR/checkpoints/<step>/   state (the stack's train state: parameters, optimizer
                                  state, ...), data (a grain iterator's position, one JSON
                                  per process; only where the stack has one) and meta
                                  (JSON: the loop's accumulators and best so far, "step",
                                  "layout", and what the stack adds)
    WORKDIR/best/<step>/          params (what the stack keeps of its best validation step)
                                  and meta (its val metrics)

`flat=True` saves the state as its leaves in order ("00000", "00001", ...: the student
LM's layout), so that a restore names the first array whose shape differs; otherwise the
state pytree is saved as it is (the forecaster's).

Several processes (jax.distributed): every process calls save and restore (orbax syncs
them and writes the replicated state from process 0; WORKDIR must be storage they all
share), and each writes its own data/process_<i>-of-<n>.json; a checkpoint restores
only with the process count that wrote it.

Saves are atomic: orbax writes a temporary folder and renames it when complete, so a run
killed mid-save resumes from the previous checkpoint. `async_save=False` (the
forecaster: its state is small and donated to the next step) returns when the files are
written; `async_save=True` (the student LM: hundreds of MB) returns once the arrays are
copied to host memory and writes them in the background (`wait` blocks until done, and a
temporary folder left by a kill is removed when the manager opens).

Layout: every meta carries LAYOUT; a checkpoint of another layout is refused (ValueError
naming it), never restored into this one. Checkpoints written before the marker existed
have this layout (the items and leaves are unchanged), so they restore.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import grain  # noqa: F401  (registers grain's checkpoint handler with orbax)
import jax
import numpy as np
import orbax.checkpoint as ocp

LAYOUT = "cotdrive_jax.training/1"


def abstract(tree):
    """ShapeDtypeStructs (with shardings) of a pytree of arrays, for orbax restores."""
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


def _manager(path: Path, keep: int, async_save: bool = False) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                           enable_async_checkpointing=async_save,
                                           cleanup_tmp_directories=async_save)
    return ocp.CheckpointManager(path.absolute(), options=options)


def _leaves(tree) -> dict:
    return {f"{i:05d}": leaf for i, leaf in enumerate(jax.tree.leaves(tree))}


def _from_leaves(template, leaves: dict, where: str):
    """The template's tree with the saved leaves; `where` (folder + step) names errors."""
    flat, treedef = jax.tree.flatten(template)
    names = [f"{i:05d}" for i in range(len(flat))]
    if len(leaves) != len(flat) or set(leaves) != set(names):
        raise ValueError(f"{where}: holds {len(leaves)} arrays, the training state has "
                         f"{len(flat)}: another model or optimiser")
    out = [leaves[name] for name in names]
    for i, (a, b) in enumerate(zip(out, flat, strict=True)):
        if tuple(np.shape(a)) != tuple(np.shape(b)):
            raise ValueError(f"{where}: array {i} has shape {np.shape(a)}, the training "
                             f"state needs {np.shape(b)}")
    return jax.tree.unflatten(treedef, out)


class RunCheckpoints:
    """The latest-N manager (`checkpoints/`) and the best-1 manager (`best/`) of a workdir."""

    def __init__(self, workdir: str | Path, *, keep: int = 3, flat: bool = False,
                 async_save: bool = False):
        self.workdir = Path(workdir)
        self.directory = self.workdir / "checkpoints"
        self.flat = flat
        self.latest = _manager(self.directory, keep, async_save)
        self._best: ocp.CheckpointManager | None = None

    @property
    def best(self) -> ocp.CheckpointManager:
        if self._best is None:
            self._best = _manager(self.workdir / "best", 1)
        return self._best

    def where(self, step: int | None) -> str:
        """The checkpoint's folder and step, for messages."""
        return f"{self.directory} (step {step})"

    # ------------------------------------------------------------------ latest (resume)
    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    def save(self, step: int, state: Any, iterator, meta: dict) -> None:
        """Save `state`, the iterator's position (None: none) and `meta` (+ step, layout)."""
        if step in self.latest.all_steps():
            return
        meta = {**meta, "step": step, "layout": LAYOUT}
        args = {"state": ocp.args.StandardSave(_leaves(state) if self.flat else state),
                "meta": ocp.args.JsonSave(meta)}
        if iterator is not None:
            args["data"] = grain.checkpoint.CheckpointSave(item=iterator)
        self.latest.save(step, args=ocp.args.Composite(**args))

    def restore(self, step: int, abstract_state: Any, iterator) -> tuple[Any, dict]:
        """(state, meta) of `step`; `iterator` is set to the saved position in place.
        Errors name the checkpoint folder and step."""
        meta = self.meta(step)
        if iterator is not None:
            self._check_processes(step)
        target = jax.tree.map(ocp.utils.to_shape_dtype_struct, _leaves(abstract_state)) \
            if self.flat else abstract_state
        args = {"state": ocp.args.StandardRestore(target)}
        if iterator is not None:
            args["data"] = grain.checkpoint.CheckpointRestore(item=iterator)
        try:
            out = self.latest.restore(step, args=ocp.args.Composite(**args))
        except Exception as e:  # noqa: BLE001 - orbax raises many kinds; name the step
            raise self._unreadable(step, e) from e
        state = out["state"]
        if self.flat:
            state = _from_leaves(abstract_state, dict(state), self.where(step))
        return state, meta

    def meta(self, step: int) -> dict:
        """The step's JSON item, checked (its step and layout)."""
        try:
            out = self.latest.restore(step, args=ocp.args.Composite(
                meta=ocp.args.JsonRestore()))
            meta = dict(out["meta"])
        except Exception as e:  # noqa: BLE001
            raise self._unreadable(step, e) from e
        if meta.get("step", step) != step:
            raise ValueError(f"{self.where(step)}: the checkpoint's meta says step "
                             f"{meta['step']}")
        if meta.get("layout", LAYOUT) != LAYOUT:
            raise ValueError(f"{self.where(step)}: a checkpoint of layout "
                             f"{meta['layout']!r}, this version reads {LAYOUT!r}: train in "
                             f"a new workdir (or remove {self.directory} to start afresh)")
        return meta

    def _unreadable(self, step: int, e: Exception) -> ValueError:
        cause = str(e).splitlines()[0][:240] if str(e) else ""
        return ValueError(f"{self.where(step)}: cannot restore this checkpoint "
                          f"({type(e).__name__}: {cause}); remove its step folder to resume "
                          f"from an earlier step, or choose another workdir")

    def _check_processes(self, step: int) -> None:
        """The data iterator's state is per process: resume with the process count that
        wrote it (ValueError otherwise, before orbax's less telling error)."""
        data = self.directory / str(step) / "data"
        i, n = jax.process_index(), jax.process_count()
        if not data.is_dir() or (data / f"process_{i}-of-{n}.json").is_file():
            return
        written = sorted(p.name for p in data.glob("process_*-of-*.json"))
        counts = sorted({p.split("-of-")[1].removesuffix(".json") for p in written})
        raise ValueError(f"checkpoint {data.parent} was written by {' or '.join(counts)} "
                         f"process(es) ({', '.join(written)}); this run has {n}: resume "
                         f"with the same process count (the data iterator's position is "
                         f"per process), or train in a new WORKDIR")

    # ---------------------------------------------------------------- best (evaluation)
    def save_best(self, step: int, params: Any, meta: dict) -> None:
        if step in self.best.all_steps():
            return
        self.best.save(step, args=ocp.args.Composite(params=ocp.args.StandardSave(params),
                                                     meta=ocp.args.JsonSave(meta)))

    def wait(self) -> None:
        """Block until every save in flight is written."""
        self.latest.wait_until_finished()
        if self._best is not None:
            self._best.wait_until_finished()

    def close(self) -> None:
        self.latest.close()
        if self._best is not None:
            self._best.close()


def restore_best(workdir: str | Path, abstract_params: Any) -> tuple[Any, dict, int] | None:
    """(params, meta, step) of `WORKDIR/best/`, or None when no validation has saved one."""
    path = Path(workdir) / "best"
    if not path.is_dir():
        return None
    mngr = _manager(path, 1)
    try:
        step = mngr.latest_step()
        if step is None:
            return None
        out = mngr.restore(step, args=ocp.args.Composite(
            params=ocp.args.StandardRestore(abstract_params), meta=ocp.args.JsonRestore()))
        return out["params"], dict(out["meta"]), step
    finally:
        mngr.close()
