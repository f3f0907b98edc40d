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
optimiser state, batch). Memory: each decoder layer is rematerialised (`train.remat`)
and the output head + loss run over chunks of `train.loss_chunk` positions (the teacher's
head too), so a batch of 8 x 2500 tokens never holds (B, L, 49152) float32 logits at once
(a chunk holds a few (B, loss_chunk, V) float32 arrays, more with a teacher).

Workdir layout:
    checkpoints/            orbax CheckpointManager: parameters + optimiser state (as
                            leaves), and a JSON item with the step, epoch, batch (data
                            position) and the fingerprint of config + data
    metrics.jsonl           one record per step ({"kind": "train", step, epoch, loss,
                            tokens, lr, grad_norm; ce and kd with a teacher) and per
                            validation ({"kind": "val"})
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
an error.

Errors name where: a bad record its file, line, id and field (sft_data); a checkpoint that
cannot be restored its folder and step; a metrics line this module did not write its file
and line; a config value its field; a non-finite loss the step, the batch's examples and
the last checkpoint. Nothing written is lost on an error: metrics are appended with an
fsync per step, checkpoint saves in flight complete before the error propagates, and the
metrics file is checked before a resume trims it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cotdrive_jax import cli_logging, config_loader
from cotdrive_jax.config_loader import load_config  # noqa: F401 (finetune.load_config)
from cotdrive_jax.dtypes import resolve_dtype
from cotdrive_jax.io_utils import atomic_dir, write_json
from cotdrive_jax.lm import sft_data
from cotdrive_jax.losses import DistillationLoss, distillation_loss
from cotdrive_jax.text.jsonl import JsonlAppender, repair_tail, write_jsonl

log = logging.getLogger(__name__)

METRICS = "metrics.jsonl"
STUDENT_DIR = "student"
CKPT_DIR = "checkpoints"
PLOT = "loss_curves.png"
# Config fields that may change between a run and its resume (budget, logging, export).
RESUMABLE_FIELDS = ("train.max_steps", "train.log_every", "train.debug_kill_at_step",
                    "train.ckpt_every", "train.max_to_keep", "export")


# --------------------------------------------------------------------------- model pieces


def _hidden(model, ids, mask, dtype, remat: bool):
    """Final hidden states (B, L, D) float32 (CausalLM.hidden_states without a cache).

    With remat each layer's activations are recomputed in the backward pass instead of
    kept. Layers of one structure (llama, qwen2 without per-layer windows) run as a
    `lax.scan` over their stacked parameters: on CPU, XLA schedules the recomputations of
    an unrolled loop of checkpointed layers all at once (measured: no memory saved at
    all), while a scan recomputes one layer per backward iteration."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from cotdrive_jax.lm.layers import make_context

    if not remat:
        return model.hidden_states(ids, attention_mask=mask, dtype=dtype)[0]
    ctx = make_context(model.config, ids, mask, None, None)
    for window in set(model.config.layer_windows):
        ctx.bias(window)  # built here, outside the remat traces (Context memoises them)
    x = model.embed_inputs(ids, ctx)
    split = [nnx.split(layer) for layer in model.layers]
    graphdef = split[0][0]
    if all(g == graphdef for g, _ in split):
        stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *[s for _, s in split])

        def body(x, state):
            return nnx.merge(graphdef, state)(x, ctx, None, dtype)[0], None

        x, _ = jax.lax.scan(jax.checkpoint(body), x, stacked)
    else:
        for g, state in split:
            def run(state, x, g=g):
                return nnx.merge(g, state)(x, ctx, None, dtype)[0]

            x = jax.checkpoint(run)(state, x)
    return model.norm(x)


def _loss_sums(model, h, targets, weights, dtype, chunk: int, teacher=None, teacher_h=None,
               **kd) -> DistillationLoss:
    """distillation_loss's sums over the target tokens (and the weight sum), with the
    student's (and teacher's) logits built `chunk` positions at a time (each chunk
    recomputed in the backward pass)."""
    import jax
    import jax.numpy as jnp

    b, t, _ = h.shape
    chunk = max(1, min(chunk, t))
    n = -(-t // chunk)

    def split(x):  # (B, T, ...) -> (n, B, chunk, ...), zero-padded
        x = jnp.pad(x, [(0, 0), (0, n * chunk - t)] + [(0, 0)] * (x.ndim - 2))
        return x.reshape(b, n, chunk, *x.shape[2:]).swapaxes(0, 1)

    xs = (split(h), split(targets), split(weights),
          None if teacher_h is None else split(teacher_h))

    def body(acc, x):
        hc, tc, wc, thc = x
        part = distillation_loss(
            logits=model.logits(hc, dtype=dtype), targets=tc, weights=wc, reduction="sum",
            teacher_logits=None if thc is None else teacher.logits(thc, dtype=dtype), **kd)
        return acc + jnp.stack(part[:3]), None

    acc, _ = jax.lax.scan(jax.checkpoint(body), jnp.zeros(3, jnp.float32), xs)
    return DistillationLoss(*acc, count=jnp.sum(weights))


def make_loss_fn(graphdef, rest, *, dtype: str, remat: bool, chunk: int, teacher=None,
                 kd_weight: float = 0.0, temperature: float = 1.0):
    """loss(params, batch, teacher_state=None) -> (mean loss per target token, the
    DistillationLoss of sums). `teacher` is the teacher's graphdef: with it and its
    state (frozen: an argument, stop_gradient) the loss adds the KD term."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from cotdrive_jax.lm.cache import as_dtype

    dt = as_dtype(dtype)

    def loss_fn(params, batch, teacher_state=None):
        model = nnx.merge(graphdef, params, rest)
        ids, mask = batch["input_ids"], batch["attention_mask"]
        h = _hidden(model, ids, mask, dt, remat)
        kd, th = {}, None
        if teacher_state is not None:
            kd = {"teacher": nnx.merge(teacher, jax.lax.stop_gradient(teacher_state)),
                  "kd_weight": kd_weight, "temperature": temperature}
            th = kd["teacher"].hidden_states(ids, attention_mask=mask, dtype=dt)[0][:, :-1]
        parts = _loss_sums(model, h[:, :-1], ids[:, 1:], batch["loss_mask"][:, 1:], dt,
                           chunk, teacher_h=th, **kd)
        return parts.total / jnp.maximum(parts.count, 1.0), parts

    return loss_fn


def make_optimizer(train, total_steps: int):
    import jax
    import optax

    warmup = int(train.warmup_steps)
    if train.schedule == "constant":
        lr = optax.constant_schedule(train.lr)
    elif train.schedule == "linear":
        lr = optax.linear_schedule(train.lr, 0.0, max(1, total_steps - warmup))
    elif train.schedule == "cosine":
        lr = optax.cosine_decay_schedule(train.lr, max(1, total_steps - warmup))
    else:
        raise ValueError(f"train.schedule={train.schedule!r}: choose constant, linear or "
                         f"cosine")
    if warmup:
        lr = optax.join_schedules([optax.linear_schedule(0.0, train.lr, warmup), lr], [warmup])

    def decay_mask(params):  # matrices and embeddings decay; norms and biases do not
        return jax.tree.map(lambda p: p.ndim >= 2, params)

    parts = [optax.clip_by_global_norm(train.clip_norm)] if train.clip_norm else []
    parts.append(optax.adamw(lr, b1=train.b1, b2=train.b2, eps=train.eps,
                             weight_decay=train.weight_decay, mask=decay_mask))
    return optax.chain(*parts), lr


def make_steps(loss_fn, tx):
    """(train_step, eval_step), jitted; train_step donates params and optimiser state."""
    import jax
    import optax

    def train_step(params, opt_state, batch, teacher_state=None):
        (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch,
                                                                          teacher_state)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        n = jax.numpy.maximum(parts.count, 1.0)
        return params, opt_state, {"loss": loss, "ce": parts.ce / n, "kd": parts.kd / n,
                                   "tokens": parts.count, "grad_norm": optax.global_norm(grads)}

    def eval_step(params, batch):  # the token NLL, never the teacher
        parts = loss_fn(params, batch)[1]
        return parts.ce, parts.count

    return jax.jit(train_step, donate_argnums=(0, 1)), jax.jit(eval_step)


# --------------------------------------------------------------------------- checkpoints


def _leaves(tree) -> dict:
    import jax

    return {f"{i:05d}": leaf for i, leaf in enumerate(jax.tree.leaves(tree))}


def _from_leaves(template, leaves: dict, where: str = "checkpoint"):
    """The template's tree with the saved leaves; `where` (folder + step) names errors."""
    import jax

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


META_KEYS = ("step", "epoch", "batch", "fingerprint")


class Checkpoints:
    """orbax CheckpointManager over (params, optimiser state) + the data position."""

    def __init__(self, directory: Path, *, max_to_keep: int = 2):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = directory
        self.manager = ocp.CheckpointManager(
            directory.resolve(), options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep, create=True, cleanup_tmp_directories=True))

    def latest(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state, meta: dict) -> None:
        ocp = self._ocp
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(_leaves(state)), meta=ocp.args.JsonSave(meta)),
            force=True)

    def where(self, step: int) -> str:
        """The checkpoint's folder and step, for messages."""
        return f"{self.directory} (step {step})"

    def _unreadable(self, step: int, e: Exception) -> ValueError:
        cause = str(e).splitlines()[0][:240] if str(e) else ""
        return ValueError(f"{self.where(step)}: cannot restore this checkpoint "
                          f"({type(e).__name__}: {cause}); remove its step folder to resume "
                          f"from an earlier step, or choose another --workdir")

    def restore(self, step: int, template) -> tuple[object, dict]:
        """(the template's tree with the saved arrays, the checked meta); errors name the
        checkpoint folder and step."""
        import jax

        ocp = self._ocp
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _leaves(template))
        meta = self.meta(step)
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
        except Exception as e:  # noqa: BLE001 - orbax raises many kinds; name the step
            raise self._unreadable(step, e) from e
        return _from_leaves(template, dict(out["state"]), self.where(step)), meta

    def meta(self, step: int) -> dict:
        """The step's JSON item (step, epoch, batch, fingerprint), checked."""
        ocp = self._ocp
        try:
            out = self.manager.restore(step, args=ocp.args.Composite(
                meta=ocp.args.JsonRestore()))
            meta = dict(out["meta"])
        except Exception as e:  # noqa: BLE001
            raise self._unreadable(step, e) from e
        missing = [k for k in META_KEYS if k not in meta]
        if missing:
            raise ValueError(f"{self.where(step)}: the checkpoint's meta lacks "
                             f"{', '.join(missing)} (has {sorted(meta)})")
        if meta["step"] != step:
            raise ValueError(f"{self.where(step)}: the checkpoint's meta says step "
                             f"{meta['step']}")
        return meta

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.close()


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
    h = hashlib.sha256(json.dumps(cfg, sort_keys=True).encode())
    for e in examples:
        h.update(e.ids.tobytes())
        h.update(int(e.answer_start).to_bytes(4, "little"))
    return h.hexdigest()[:16]


def _model_folder(spec: str) -> Path:
    from cotdrive_jax.lm.gguf import resolve_model_folder

    return resolve_model_folder(spec or None)


def _trim_metrics(path: Path, step: int) -> list[dict]:
    """Metrics up to `step` (a resumed run drops what it will recompute). A record this
    module did not write is an error naming the file and line (before anything is cut)."""
    records = repair_tail(path)
    lines = sft_data.line_numbers(path) if records else []
    for r, line in zip(records, lines, strict=False):
        bad = [k for k in ("step", "loss") if not isinstance(r.get(k), (int, float))
               or isinstance(r.get(k), bool)]
        if r.get("kind") not in ("train", "val"):
            bad.insert(0, "kind")
        if bad:
            raise ValueError(f"{path}:{line}: not a metrics record of lm.finetune (field "
                             f"{', '.join(repr(k) for k in bad)} missing or wrong); move the "
                             f"file away to start its curve afresh")
    kept = [r for r in records if r["step"] <= step]
    if len(kept) != len(records):
        write_jsonl(path, kept)
    return kept


def plot_curves(metrics: list[dict], path: Path, *, steps_per_epoch: int, title: str = ""):
    """Train loss per step and validation loss per epoch, against epochs (Fig. 4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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


def _evaluate(eval_step, params, examples, config, pad_id) -> dict:
    import jax

    d, t = config.data, config.train
    plan = sft_data.epoch_batches([len(e) for e in examples], batch_size=t.batch_size,
                                  seed=0, epoch=0, shuffle=False)
    total = count = 0.0
    for idx in plan:
        batch = sft_data.make_batch([examples[int(i)] for i in idx], batch_size=t.batch_size,
                                    pad_id=pad_id, buckets=d.buckets,
                                    answer_only=d.answer_only)
        s, n = jax.device_get(eval_step(params, batch))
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
    from flax import nnx

    from cotdrive_jax.lm.load import load_hf
    from cotdrive_jax.lm.tokenizer import load_tokenizer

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


def train(config, workdir: str | os.PathLike) -> dict:
    """Fine-tune (or resume) into `workdir`; returns a summary dict (also summary.json)."""
    import jax
    from flax import nnx

    from cotdrive_jax.lm.load import load_hf
    from cotdrive_jax.lm.tokenizer import load_tokenizer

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
    ckpts = Checkpoints(workdir / CKPT_DIR, max_to_keep=t.max_to_keep)
    latest = ckpts.latest()
    if latest is not None and (saved := ckpts.meta(latest)["fingerprint"]) != fingerprint:
        raise SystemExit(f"{workdir} holds a run of another config or dataset: its checkpoint "
                         f"{ckpts.where(latest)} has fingerprint {saved}, this run "
                         f"{fingerprint}; choose another --workdir")
    model, cfg = load_hf(folder, dtype=t.dtype)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    del model
    tx, schedule = make_optimizer(t, total_steps)
    opt_state = tx.init(params)
    frozen, kd = (), {}
    if config.get("teacher_lm"):
        teacher, teacher_state = _load_teacher(config.teacher_lm, t.dtype, cfg, tok, folder)
        frozen = (teacher_state,)
        kd = {"teacher": teacher, "kd_weight": config.kd.weight,
              "temperature": config.kd.temperature}
    loss_fn = make_loss_fn(graphdef, rest, dtype=t.dtype, remat=t.remat, chunk=t.loss_chunk,
                           **kd)
    train_step, eval_step = make_steps(loss_fn, tx)

    metrics_path = workdir / METRICS
    step = 0
    if latest is not None:
        (params, opt_state), meta = ckpts.restore(latest, (params, opt_state))
        step = int(meta["step"])
        log.info("resumed from step %d (epoch %d, batch %d)", step, meta["epoch"],
                 meta["batch"])
    elif metrics_path.exists():
        metrics_path.unlink()  # metrics of a run that never checkpointed
    metrics = _trim_metrics(metrics_path, step)
    write_json(workdir / "run_config.json", json.loads(config.to_json()))
    info = {"model": str(folder), "teacher_lm": config.get("teacher_lm") or None,
            "train_examples": len(train_ex), "val_examples": len(val_ex),
            "steps_per_epoch": spe, "total_steps": total_steps, "fingerprint": fingerprint}
    log.info("SFT %s", info)

    def position(s):
        return {"step": s, "epoch": s // spe, "batch": s % spe, "fingerprint": fingerprint}

    def validate(s, sink):
        if not val_ex:
            return
        v = _evaluate(eval_step, params, val_ex, config, pad_id)
        rec = {"kind": "val", "step": s, "epoch": s / spe, **v}
        sink.write([rec])
        metrics.append(rec)
        log.info("step %d (epoch %.2f): val loss %.4f over %d tokens", s, s / spe,
                 v["loss"], v["tokens"])

    t_start, steps_run, tokens_run = time.perf_counter(), 0, 0
    # One tick per step (a step is seconds to minutes on a CPU): rate and ETA from the first.
    bar = tqdm(total=budget, initial=step, unit="step", desc="SFT", smoothing=0.3,
               disable=not t.get("progress", True))
    try:
        with JsonlAppender(metrics_path) as sink:
            if step == 0 and t.eval_at_start and not any(r["kind"] == "val" for r in metrics):
                validate(0, sink)
            while step < budget:
                epoch, b = divmod(step, spe)
                batch = sft_data.batch_at(train_ex, b, epoch=epoch, batch_size=t.batch_size,
                                          seed=t.seed, pad_id=pad_id, buckets=d.buckets,
                                          answer_only=d.answer_only, sort_window=d.sort_window)
                t_step = time.perf_counter()
                params, opt_state, out = train_step(params, opt_state, batch, *frozen)
                out = jax.device_get(out)
                t_step = time.perf_counter() - t_step  # the first of each bucket compiles
                rec = {"kind": "train", "step": step + 1, "epoch": (step + 1) / spe,
                       "loss": float(out["loss"]), "tokens": int(out["tokens"]),
                       "grad_norm": float(out["grad_norm"]), "lr": float(schedule(step)),
                       "length": int(batch["input_ids"].shape[1]),
                       "seconds": round(t_step, 3)}
                if frozen:  # the loss's parts (loss = (1 - w) ce + w kd)
                    rec |= {"ce": float(out["ce"]), "kd": float(out["kd"])}
                if not math.isfinite(rec["loss"]):
                    last = ckpts.latest()
                    raise FloatingPointError(
                        f"step {step + 1} (epoch {epoch}, batch {b}): loss is {rec['loss']} "
                        f"on the examples {_batch_names(train_ex, b, epoch=epoch, config=config)}"
                        f"; nothing of this step was saved, the last checkpoint is "
                        f"{ckpts.where(last) if last is not None else 'none'}")
                step += 1
                steps_run += 1
                tokens_run += int(batch["attention_mask"].sum())
                sink.write([rec])
                metrics.append(rec)
                bar.update(1)
                bar.set_postfix(loss=f"{rec['loss']:.3f}", refresh=False)
                if step % max(1, t.log_every) == 0 or step == budget:
                    rate = steps_run / (time.perf_counter() - t_start)
                    log.info("step %d/%d (epoch %.2f): loss %.4f, %.3f steps/s, %.0f "
                             "tokens/s", step, total_steps, step / spe, rec["loss"], rate,
                             tokens_run / (time.perf_counter() - t_start))
                end_of_epoch = step % spe == 0
                if end_of_epoch:
                    validate(step, sink)
                if end_of_epoch or step % max(1, t.ckpt_every) == 0 or step == budget:
                    ckpts.save(step, (params, opt_state), position(step))
                if t.debug_kill_at_step and step == t.debug_kill_at_step:
                    # For the resume test: die as a kill -9 would (the save may be in flight).
                    os.kill(os.getpid(), signal.SIGKILL)
    finally:  # an error stops the run, but a checkpoint save in flight still completes
        bar.close()
        ckpts.wait()
        ckpts.close()
    elapsed = time.perf_counter() - t_start
    plot_curves(metrics, workdir / PLOT, steps_per_epoch=spe,
                title=f"Stage-1 SFT: {Path(str(folder)).name}")
    summary = {**info, "step": step, "done": step >= total_steps,
               "steps_run": steps_run, "seconds": round(elapsed, 2),
               "steps_per_s": round(steps_run / elapsed, 4) if steps_run else None,
               "tokens_per_s": round(tokens_run / elapsed, 1) if steps_run else None,
               "final_train_loss": next((r["loss"] for r in reversed(metrics)
                                         if r["kind"] == "train"), None),
               "val_losses": [{"epoch": r["epoch"], "loss": r["loss"]} for r in metrics
                              if r["kind"] == "val"]}
    if config.export.save_hf:
        summary["student"] = str(export_student(graphdef, params, rest, tok,
                                                workdir / STUDENT_DIR, source=folder,
                                                step=step))
    write_json(workdir / "summary.json", summary)
    return summary


def export_student(graphdef, params, rest, tok, out: Path, *, source: Path, step: int) -> Path:
    """The trained parameters as an HF folder (LM-CORE's save_hf) with the tokenizer."""
    from flax import nnx

    from cotdrive_jax.lm.export_hf import save_hf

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
