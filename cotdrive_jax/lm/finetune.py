"""Stage-1 distillation: supervised fine-tuning of the student LM on teacher annotations.

    python -m cotdrive_jax.lm.finetune --config configs/student_smollm2.py --workdir DIR \
        [--config.data.dataset TEXT_DIR] [--config.train.max_steps N] [...]

The loss is the paper's eq. 10, the mean token NLL over the merged prompt + answer
sequence (the chat of user = record["prompt"], assistant = record["annotation"]; with
`data.answer_only` only the answer's tokens count), averaged over the batch's target
tokens (losses.distillation_loss). With `teacher_lm` (an HF folder or .gguf of the same
vocabulary; off by default) it adds soft-target KD on the same tokens: (1 - kd.weight)
NLL + kd.weight T^2 KL(softmax(teacher/T) || softmax(student/T)), T = kd.temperature;
the teacher is frozen (a step argument, not optimised); validation reports the NLL alone.
Optimiser: optax AdamW (paper: lr 2e-5, weight decay 0.01 on matrices only, as
transformers' Trainer; batch 8; 10 epochs), linear decay to 0 over the nominal run (the
Trainer default) after optional warmup, gradient clipping at 1.0. Parameters are float32
masters; the forward runs in `train.dtype` (bfloat16 in the paper config) with float32
accumulation, norms, softmax and loss.

One jitted step per sequence-length bucket (sft_data): a pure function of (params,
optimiser state, batch), over a 1-D "data" mesh of `train.devices` devices (default 1;
0: every device; sharding.py: the batch split on its leading axis, the parameters and
optimiser state replicated and donated). Memory: each decoder layer is rematerialised
(`train.remat`) and the output head + loss run over chunks of `train.loss_chunk`
positions (the teacher's head too), so a batch of 8 x 2500 tokens never holds (B, L,
49152) float32 logits at once (a chunk holds a few (B, loss_chunk, V) float32 arrays,
more with a teacher).

The loss, optimiser and jitted steps are lm/sft_step.py; the loop is the forecaster's
(training/loop.py: resume, NaN stop, progress bar, metrics JSONL + TensorBoard,
validation, checkpoints); this module supplies the student's part (StudentTask: its
batches, step, rows and validation) and the run around it.

Workdir layout:
    checkpoints/            the latest `train.max_to_keep` checkpoints (training/
                            checkpoints.py, saved in the background): parameters +
                            optimiser state (as leaves), and a JSON meta with the step,
                            epoch, batch (data position) and the fingerprint of config + data
    metrics.jsonl           one record per step ({"kind": "train", step, epoch, loss,
                            tokens, lr, grad_norm; ce and kd with a teacher}), per
                            validation ({"kind": "val"}) and a non-finite stop ("error")
    tb/                     TensorBoard event files of the same numbers (tensorboardX)
    loss_curves.png         train (per step) and validation (per epoch) loss vs epoch,
                            the paper's Fig. 4
    student/                the fine-tuned student as an HF folder (LM-CORE's save_hf +
                            the tokenizer): what lm.annotate loads
    run_config.json         the resolved config

Resume: rerunning the same command continues from the latest checkpoint (the data order
is a function of (seed, epoch), the optimiser state is restored exactly), and metrics
past that step are dropped first, so the loss curve continues as if never interrupted.
`train.max_steps` ends a run early (a CPU budget) without changing the schedule; a later
run with a larger budget continues it. A workdir holding another config or dataset is
an error; so is a checkpoint of another layout (training/checkpoints.py).

Errors name where: a bad record its file, line, id and field (sft_data); a checkpoint that
cannot be restored its folder and step; a metrics line this module did not write its file
and line; a config value its field; a non-finite loss or gradient norm the step, the
batch's examples and the last checkpoint. Nothing written is lost on an error: metrics
are appended with an fsync per step, checkpoint saves in flight complete before the error
propagates, and the metrics file is checked before a resume trims it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from cotdrive_jax import cli_logging, config_loader, host_memory
from cotdrive_jax import sharding as sharding_lib
from cotdrive_jax.config_loader import load_config  # noqa: F401 (finetune.load_config)
from cotdrive_jax.dtypes import resolve_dtype
from cotdrive_jax.io_utils import atomic_dir, write_json
from cotdrive_jax.lm import sft_data
from cotdrive_jax.lm.export_hf import save_hf
from cotdrive_jax.lm.gguf import resolve_model_folder
from cotdrive_jax.lm.load import load_hf
from cotdrive_jax.lm.sft_step import hidden as _hidden  # noqa: F401  (tests read finetune._hidden)
from cotdrive_jax.lm.sft_step import make_loss_fn, make_optimizer, make_steps
from cotdrive_jax.lm.tokenizer import load_tokenizer
from cotdrive_jax.training import loop
from cotdrive_jax.training.checkpoints import RunCheckpoints
from cotdrive_jax.training.metrics_log import METRICS_JSONL, MetricsLog

log = logging.getLogger(__name__)

METRICS = METRICS_JSONL
STUDENT_DIR = "student"
CKPT_DIR = "checkpoints"
PLOT = "loss_curves.png"
# Config fields that may change between a run and its resume (budget, logging, export).
RESUMABLE_FIELDS = ("train.max_steps", "train.log_every", "train.debug_kill_at_step",
                    "train.ckpt_every", "train.max_to_keep", "train.progress", "export")
KINDS = ("train", "val", "error")  # metrics.jsonl's "kind" values


# --------------------------------------------------------------------------- run


def _fingerprint(config, examples: list[sft_data.Example]) -> str:
    """Hash of the config (budget fields excluded) and the tokenised training data."""
    cfg = json.loads(config.to_json())
    for dotted in RESUMABLE_FIELDS:
        node = cfg
        *head, last = dotted.split(".")
        for k in head:
            node = node.get(k, {})
        node.pop(last, None)
    if not cfg.get("teacher_lm"):  # KD off: the fingerprint of a run from before KD
        cfg.pop("teacher_lm", None)
        cfg.pop("kd", None)
    if cfg.get("train", {}).get("devices", 1) == 1:  # one device: as before train.devices
        cfg.get("train", {}).pop("devices", None)
    h = hashlib.sha256(json.dumps(cfg, sort_keys=True).encode())
    for e in examples:
        h.update(e.ids.tobytes())
        h.update(int(e.answer_start).to_bytes(4, "little"))
    return h.hexdigest()[:16]


def _model_folder(spec: str) -> Path:
    return resolve_model_folder(spec or None)


def check_row(row: dict) -> list[str]:
    """The fields of a metrics.jsonl row that this module would not have written."""
    kind = row.get("kind")
    need = ("step",) if kind == "error" else ("step", "loss")
    bad = [k for k in need if not isinstance(row.get(k), int | float)
           or isinstance(row.get(k), bool)]
    return (["kind"] if kind not in KINDS else []) + bad


def plot_curves(metrics: list[dict], path: Path, *, steps_per_epoch: int, title: str = ""):
    """Train loss per step and validation loss per epoch, against epochs (Fig. 4)."""
    import matplotlib  # optional heavy dependency: only the plot needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (after use("Agg"): no display)

    train = [r for r in metrics if r["kind"] == "train"]
    val = [r for r in metrics if r["kind"] == "val"]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    if train:
        x = np.array([r["step"] for r in train]) / steps_per_epoch
        y = np.array([r["loss"] for r in train])
        ax.plot(x, y, color="tab:blue", alpha=0.35, lw=0.8, label="train (per step)")
        k = max(1, min(len(y) // 10, steps_per_epoch))
        if k > 1:
            smooth = np.convolve(y, np.ones(k) / k, mode="valid")
            ax.plot(x[k - 1:], smooth, color="tab:blue", lw=1.6, label=f"train ({k}-step mean)")
    if val:
        ax.plot([r["step"] / steps_per_epoch for r in val], [r["loss"] for r in val], "o-",
                color="tab:orange", lw=1.6, label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("mean token NLL")
    ax.set_title(title or "Stage-1 SFT loss")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def _evaluate(eval_step, params, examples, config, pad_id, put) -> dict:
    d, t = config.data, config.train
    plan = sft_data.epoch_batches([len(e) for e in examples], batch_size=t.batch_size,
                                  seed=0, epoch=0, shuffle=False)
    total = count = 0.0
    for idx in plan:
        batch = sft_data.make_batch([examples[int(i)] for i in idx], batch_size=t.batch_size,
                                    pad_id=pad_id, buckets=d.buckets,
                                    answer_only=d.answer_only)
        s, n = jax.device_get(eval_step(params, put(batch)))
        total += float(s)
        count += float(n)
    return {"loss": total / max(count, 1.0), "tokens": int(count)}


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _check_config(config) -> None:
    """Raise ValueError naming the config field of a value that cannot run."""
    d, t = config.data, config.train
    for name, value in (("train.batch_size", t.batch_size), ("train.epochs", t.epochs),
                        ("train.loss_chunk", t.loss_chunk), ("data.sort_window", d.sort_window)):
        if not _is_int(value) or value < 1:
            raise ValueError(f"config.{name}={value!r}: must be an integer >= 1")
    if not d.buckets or any(not _is_int(b) or b < 2 for b in d.buckets):
        raise ValueError(f"config.data.buckets={tuple(d.buckets)!r}: needs lengths >= 2")
    for name in ("limit", "val_limit"):
        value = d[name]
        if value is not None and (not _is_int(value) or value < 1):
            raise ValueError(f"config.data.{name}={value!r}: must be None or >= 1")
    if config.get("teacher_lm"):
        kd = config.kd
        if not 0.0 <= kd.weight <= 1.0 or not kd.temperature > 0.0:
            raise ValueError(f"config.kd.weight={kd.weight!r} must be in [0, 1] and "
                             f"config.kd.temperature={kd.temperature!r} > 0")


def _load_teacher(spec: str, dtype: str, student_cfg, tok, student: Path):
    """The frozen teacher (graphdef, state) of `teacher_lm`; its vocabulary must be the
    student's (sizes, and the tokens where the teacher has a tokenizer)."""
    folder = _model_folder(spec)
    model, cfg = load_hf(folder, dtype=dtype)
    try:
        same = load_tokenizer(folder).get_vocab() == tok.get_vocab()
    except FileNotFoundError:  # weights without a tokenizer: the sizes are all to check
        same = True
    if cfg.vocab_size != student_cfg.vocab_size or not same:
        raise ValueError(f"config.teacher_lm={spec!r}: the teacher {folder} has a vocabulary "
                         f"of {cfg.vocab_size} tokens, the student {student} of "
                         f"{student_cfg.vocab_size}{'' if same else ' (other tokens)'}: KD "
                         f"needs the same tokenizer")
    return nnx.split(model)


def _batch_names(examples, b: int, *, epoch: int, config) -> str:
    """The ids and sources of batch `b` of `epoch`, for an error message."""
    d, t = config.data, config.train
    plan = sft_data.epoch_batches([len(e) for e in examples], batch_size=t.batch_size,
                                  seed=t.seed, epoch=epoch, sort_window=d.sort_window)
    return "; ".join(f"{examples[int(i)].id} ({examples[int(i)].source})" for i in plan[b])


def _mesh(t):
    """The "data" mesh of train.devices (absent: 1; 0: every device)."""
    ndev = int(t.get("devices", 1))
    mesh = sharding_lib.data_mesh(jax.devices()[:ndev] if ndev else None)
    sharding_lib.check_batch_size(t.batch_size, mesh, "config.train.batch_size")
    return mesh


class StudentTask(loop.TrainTask):
    """The student's part of training.loop: batch `step` of the seeded epoch order, the
    jitted step over (params, optimiser state), one "train" row per step and the val
    split's token NLL. The data position is a function of the step (no iterator)."""

    def __init__(self, config, *, train_ex, val_ex, pad_id: int, steps: tuple, schedule,
                 frozen: tuple, mesh, spe: int, budget: int, total_steps: int,
                 fingerprint: str):
        self.config, self.train_ex, self.val_ex, self.pad_id = config, train_ex, val_ex, pad_id
        self.train_fn, self.eval_fn = steps
        self.schedule, self.frozen, self.mesh = schedule, frozen, mesh
        self.spe, self.budget, self.total_steps = spe, budget, total_steps
        self.fingerprint = fingerprint
        self.t_start, self.steps_run, self.tokens_run = time.perf_counter(), 0, 0

    def put(self, batch):
        return sharding_lib.shard_batch(batch, self.mesh)

    def next_batch(self, step: int):
        d, t = self.config.data, self.config.train
        epoch, b = divmod(step, self.spe)
        return sft_data.batch_at(self.train_ex, b, epoch=epoch, batch_size=t.batch_size,
                                 seed=t.seed, pad_id=self.pad_id, buckets=d.buckets,
                                 answer_only=d.answer_only, sort_window=d.sort_window)

    def train_step(self, state, batch, step: int):
        t0 = time.perf_counter()
        params, opt_state, out = self.train_fn(*state, self.put(batch), *self.frozen)
        out = jax.device_get(out)
        metrics = {"loss": out["loss"], "tokens": out["tokens"], "grad_norm": out["grad_norm"],
                   "length": batch["input_ids"].shape[1],
                   "seconds": time.perf_counter() - t0}  # the first of each bucket compiles
        if self.frozen:  # the loss's parts (loss = (1 - w) ce + w kd)
            metrics |= {"ce": out["ce"], "kd": out["kd"]}
        self.tokens_run += int(batch["attention_mask"].sum())
        return (params, opt_state), metrics

    def train_row(self, step: int, means: dict) -> dict:
        row = {"loss": means["loss"], "tokens": int(means["tokens"]),
               "grad_norm": means["grad_norm"], "lr": float(self.schedule(step - 1)),
               "length": int(means["length"]), "seconds": round(means["seconds"], 3)}
        if self.frozen:
            row |= {"ce": means["ce"], "kd": means["kd"]}
        self.steps_run += 1
        if step % max(1, self.config.train.log_every) == 0 or step == self.budget:
            elapsed = time.perf_counter() - self.t_start
            log.info("step %d/%d (epoch %.2f): loss %.4f, %.3f steps/s, %.0f tokens/s", step,
                     self.total_steps, step / self.spe, row["loss"], self.steps_run / elapsed,
                     self.tokens_run / elapsed)
        return row

    def epoch_of(self, step: int) -> float:
        return step / self.spe

    def where(self, step: int) -> str:
        epoch, b = divmod(step - 1, self.spe)
        names = _batch_names(self.train_ex, b, epoch=epoch, config=self.config)
        return f"epoch {epoch}, batch {b}: the examples {names}"

    def validate(self, state, step: int) -> dict | None:
        if not self.val_ex:
            return None
        return _evaluate(self.eval_fn, state[0], self.val_ex, self.config, self.pad_id,
                         self.put)

    def checkpoint_meta(self, step: int) -> dict:
        return {"epoch": step // self.spe, "batch": step % self.spe,
                "fingerprint": self.fingerprint}

    def check_row(self, row: dict) -> list[str]:
        return check_row(row)


def _check_workdir(ckpts: RunCheckpoints, fingerprint: str, workdir: Path) -> None:
    """A workdir's newest checkpoint must be of this config and data (SystemExit)."""
    latest = ckpts.latest_step()
    if latest is None:
        return
    meta = ckpts.meta(latest)
    if "fingerprint" not in meta:
        raise ValueError(f"{ckpts.where(latest)}: the checkpoint's meta lacks fingerprint "
                         f"(has {sorted(meta)}): not a checkpoint of lm.finetune")
    if meta["fingerprint"] != fingerprint:
        raise SystemExit(f"{workdir} holds a run of another config or dataset: its checkpoint "
                         f"{ckpts.where(latest)} has fingerprint {meta['fingerprint']}, this "
                         f"run {fingerprint}; choose another --workdir")


def train(config, workdir: str | os.PathLike) -> dict:
    """Fine-tune (or resume) into `workdir`; returns a summary dict (also summary.json)."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    d, t = config.data, config.train
    if not d.dataset:
        raise ValueError("config.data.dataset is empty: pass --config.data.dataset=TEXT_DIR "
                         "(a Highway-Text / Urban-Text folder of build_dataset)")
    _check_config(config)
    # "auto" decided once here, before the fingerprint: a resumed run keeps its dtype.
    t.dtype = resolve_dtype(t.dtype, what="student SFT")
    folder = _model_folder(config.model)
    tok = load_tokenizer(folder)
    pad_id = int(tok.pad_token_id)
    train_ex = sft_data.load_examples(d.dataset, d.train_split, tok, max_len=max(d.buckets),
                                      limit=d.limit)
    val_ex = (sft_data.load_examples(d.dataset, d.val_split, tok, max_len=max(d.buckets),
                                     limit=d.val_limit) if d.val_split else [])
    spe = sft_data.steps_per_epoch(len(train_ex), t.batch_size)
    total_steps = spe * int(t.epochs)
    budget = total_steps if not t.max_steps or t.max_steps < 0 else min(total_steps,
                                                                        int(t.max_steps))
    fingerprint = _fingerprint(config, train_ex)
    mesh = _mesh(t)
    ckpts = RunCheckpoints(workdir, keep=t.max_to_keep, flat=True, async_save=True)
    _check_workdir(ckpts, fingerprint, workdir)
    model, cfg = load_hf(folder, dtype=t.dtype)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    del model
    tx, schedule = make_optimizer(t, total_steps)
    state = sharding_lib.replicate((params, tx.init(params)), mesh)
    frozen, kd = (), {}
    if config.get("teacher_lm"):
        teacher, teacher_state = _load_teacher(config.teacher_lm, t.dtype, cfg, tok, folder)
        frozen = (sharding_lib.replicate(teacher_state, mesh),)
        kd = {"teacher": teacher, "kd_weight": config.kd.weight,
              "temperature": config.kd.temperature}
    loss_fn = make_loss_fn(graphdef, rest, dtype=t.dtype, remat=t.remat, chunk=t.loss_chunk,
                           **kd)
    write_json(workdir / "run_config.json", json.loads(config.to_json()))
    info = {"model": str(folder), "teacher_lm": config.get("teacher_lm") or None,
            "train_examples": len(train_ex), "val_examples": len(val_ex),
            "steps_per_epoch": spe, "total_steps": total_steps, "fingerprint": fingerprint}
    log.info("SFT %s", info)
    task = StudentTask(config, train_ex=train_ex, val_ex=val_ex, pad_id=pad_id,
                       steps=make_steps(loss_fn, tx, mesh=mesh), schedule=schedule,
                       frozen=frozen, mesh=mesh, spe=spe, budget=budget,
                       total_steps=total_steps, fingerprint=fingerprint)
    plan = loop.Plan(total_steps=budget, steps_per_epoch=spe, row_every=1,
                     ckpt_every=max(1, t.ckpt_every), val_every=1, val_at_end=False,
                     val_at_start=bool(t.eval_at_start), progress=t.get("progress", True),
                     desc="SFT", split_key="kind", owner="lm.finetune",
                     kill_at_step=int(t.debug_kill_at_step))
    result = loop.run(task, state, workdir=workdir, ckpts=ckpts, plan=plan)
    params = result.state[0]
    metrics = MetricsLog.read(workdir / METRICS)
    plot_curves(metrics, workdir / PLOT, steps_per_epoch=spe,
                title=f"Stage-1 SFT: {Path(str(folder)).name}")
    steps_run, elapsed = result.steps_run, result.seconds
    summary = {**info, "step": result.step, "done": result.step >= total_steps,
               "steps_run": steps_run, "seconds": round(elapsed, 2),
               "steps_per_s": round(steps_run / elapsed, 4) if steps_run else None,
               "tokens_per_s": round(task.tokens_run / elapsed, 1) if steps_run else None,
               "final_train_loss": next((r["loss"] for r in reversed(metrics)
                                         if r["kind"] == "train"), None),
               "val_losses": [{"epoch": r["epoch"], "loss": r["loss"]} for r in metrics
                              if r["kind"] == "val"]}
    if config.export.save_hf:
        summary["student"] = str(export_student(graphdef, params, rest, tok,
                                                workdir / STUDENT_DIR, source=folder,
                                                step=result.step))
    write_json(workdir / "summary.json", summary)
    return summary


def export_student(graphdef, params, rest, tok, out: Path, *, source: Path, step: int) -> Path:
    """The trained parameters as an HF folder (LM-CORE's save_hf) with the tokenizer."""
    model = nnx.merge(graphdef, params, rest)
    with atomic_dir(out) as tmp:
        save_hf(model, tmp, tokenizer=tok)
        write_json(tmp / "student.json", {"base": str(source), "step": step})
    return out


def main(argv=None) -> None:
    """The command line; `argv` includes the program name (default sys.argv)."""
    p = argparse.ArgumentParser(prog="python -m cotdrive_jax.lm.finetune",
                                description=__doc__.split("\n\n")[0])
    config_loader.add_config_flags(p, what="student config")
    p.add_argument("--workdir", required=True,
                   help="output folder (checkpoints, metrics, student)")
    args = p.parse_args(config_loader.dotted_flags((sys.argv if argv is None else argv)[1:]))

    def run():
        cli_logging.setup(force=True)
        for name in ("absl", "orbax", "jax"):
            logging.getLogger(name).setLevel(logging.WARNING)
        host_memory.keep_freed_memory()  # before JAX's thread pool starts
        try:
            config = config_loader.load_config(args.config, args.set)
            config.lock()  # an override may set fields, not add them
            summary = train(config, args.workdir)
        except (FileNotFoundError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2) from e
        print(json.dumps({k: v for k, v in summary.items() if k != "val_losses"}, indent=1))

    run()


if __name__ == "__main__":
    main(sys.argv)
