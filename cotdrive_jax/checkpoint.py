"""Orbax checkpoints of a training run: the latest few for resuming, the best for evaluation.

    WORKDIR/checkpoints/<step>/   state (params, optimizer state, step, other model
                                  variables), data (the grain iterator, one JSON per
                                  process), meta (JSON: epoch, log accumulators, best so far)
    WORKDIR/best/<step>/          params (+ other model variables) of the best validation
                                  step, and meta (its val metrics)

Several processes (jax.distributed): every process calls save and restore (orbax syncs
them and writes the replicated state from process 0; WORKDIR must be storage they all
share), and each writes its own data/process_<i>-of-<n>.json; a checkpoint restores
only with the process count that wrote it.

Saves are synchronous (the train state is donated to the next step, and the state is
small) and atomic: orbax writes a temporary folder and renames it when complete, so a
run killed mid-save resumes from the previous checkpoint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import grain  # noqa: F401  (registers grain's checkpoint handler with orbax)
import jax
import orbax.checkpoint as ocp


def abstract(tree):
    """ShapeDtypeStructs (with shardings) of a pytree of arrays, for orbax restores."""
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


def _manager(path: Path, keep: int) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                           enable_async_checkpointing=False)
    return ocp.CheckpointManager(path.absolute(), options=options)


class RunCheckpoints:
    """The latest-N manager (`checkpoints/`) and the best-1 manager (`best/`) of a workdir."""

    def __init__(self, workdir: str | Path, *, keep: int = 3):
        self.workdir = Path(workdir)
        self.latest = _manager(self.workdir / "checkpoints", keep)
        self._best: ocp.CheckpointManager | None = None

    @property
    def best(self) -> ocp.CheckpointManager:
        if self._best is None:
            self._best = _manager(self.workdir / "best", 1)
        return self._best

    # ------------------------------------------------------------------ latest (resume)
    def latest_step(self) -> int | None:
        return self.latest.latest_step()

    def save(self, step: int, state: Any, iterator, meta: dict) -> None:
        if step in self.latest.all_steps():
            return
        args = {"state": ocp.args.StandardSave(state), "meta": ocp.args.JsonSave(meta)}
        if iterator is not None:
            args["data"] = grain.checkpoint.CheckpointSave(item=iterator)
        self.latest.save(step, args=ocp.args.Composite(**args))

    def restore(self, step: int, abstract_state: Any, iterator) -> tuple[Any, dict]:
        """(state, meta) of `step`; `iterator` is set to the saved position in place."""
        args = {"state": ocp.args.StandardRestore(abstract_state),
                "meta": ocp.args.JsonRestore()}
        if iterator is not None:
            self._check_processes(step)
            args["data"] = grain.checkpoint.CheckpointRestore(item=iterator)
        out = self.latest.restore(step, args=ocp.args.Composite(**args))
        return out["state"], dict(out["meta"])

    def _check_processes(self, step: int) -> None:
        """The data iterator's state is per process: resume with the process count that
        wrote it (ValueError otherwise, before orbax's less telling error)."""
        data = self.workdir / "checkpoints" / str(step) / "data"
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
