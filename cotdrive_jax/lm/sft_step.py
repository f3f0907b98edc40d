"""The student LM's SFT step: the loss (remat decoder layers, a chunked output head,
optional KD from a frozen teacher), the AdamW schedule and the jitted train/eval steps.

    loss_fn = make_loss_fn(graphdef, rest, dtype="float32", remat=True, chunk=256)
    tx, schedule = make_optimizer(config.train, total_steps)
    train_step, eval_step = make_steps(loss_fn, tx, mesh=mesh)
    params, opt_state, metrics = train_step(params, opt_state, batch[, teacher_state])

lm/finetune.py runs them in the training loop (its docstring has the recipe).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from cotdrive_jax import sharding as sharding_lib
from cotdrive_jax.lm.cache import as_dtype
from cotdrive_jax.lm.layers import make_context
from cotdrive_jax.losses import DistillationLoss, distillation_loss


def hidden(model, ids, mask, dtype, remat: bool):
    """Final hidden states (B, L, D) float32 (CausalLM.hidden_states without a cache).

    With remat each layer's activations are recomputed in the backward pass instead of
    kept. Layers of one structure (llama, qwen2 without per-layer windows) run as a
    `lax.scan` over their stacked parameters: on CPU, XLA schedules the recomputations of
    an unrolled loop of checkpointed layers all at once (measured: no memory saved at
    all), while a scan recomputes one layer per backward iteration."""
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


def loss_sums(model, h, targets, weights, dtype, chunk: int, teacher=None, teacher_h=None,
               **kd) -> DistillationLoss:
    """distillation_loss's sums over the target tokens (and the weight sum), with the
    student's (and teacher's) logits built `chunk` positions at a time (each chunk
    recomputed in the backward pass)."""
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
    dt = as_dtype(dtype)

    def loss_fn(params, batch, teacher_state=None):
        model = nnx.merge(graphdef, params, rest)
        ids, mask = batch["input_ids"], batch["attention_mask"]
        h = hidden(model, ids, mask, dt, remat)
        kd, th = {}, None
        if teacher_state is not None:
            kd = {"teacher": nnx.merge(teacher, jax.lax.stop_gradient(teacher_state)),
                  "kd_weight": kd_weight, "temperature": temperature}
            th = kd["teacher"].hidden_states(ids, attention_mask=mask, dtype=dt)[0][:, :-1]
        parts = loss_sums(model, h[:, :-1], ids[:, 1:], batch["loss_mask"][:, 1:], dt,
                           chunk, teacher_h=th, **kd)
        return parts.total / jnp.maximum(parts.count, 1.0), parts

    return loss_fn


def make_optimizer(train, total_steps: int):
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


def make_steps(loss_fn, tx, mesh=None):
    """(train_step, eval_step), jitted; train_step donates params and optimiser state.
    With `mesh` their outputs are replicated over it (the inputs bring their shardings:
    the batch split over "data", the rest replicated)."""
    out = {} if mesh is None else {"out_shardings": sharding_lib.replicated(mesh)}

    def train_step(params, opt_state, batch, teacher_state=None):
        (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch,
                                                                          teacher_state)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        n = jnp.maximum(parts.count, 1.0)
        return params, opt_state, {"loss": loss, "ce": parts.ce / n, "kd": parts.kd / n,
                                   "tokens": parts.count, "grad_norm": optax.global_norm(grads)}

    def eval_step(params, batch):  # the token NLL, never the teacher
        parts = loss_fn(params, batch)[1]
        return parts.ce, parts.count

    return jax.jit(train_step, donate_argnums=(0, 1), **out), jax.jit(eval_step, **out)
