"""losses.distillation_loss: without a teacher the old SFT loss (pinned against a frozen
copy of lm.finetune's former closure), with one the temperature-scaled soft-target KL
(value and gradient against torch), masking, the chunked fine-tuning loss against the
unchunked one, and a few fine-tuning steps with a teacher LM."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cotdrive_jax.losses import distillation_loss

V = 50
A, T = 0.4, 2.5  # kd_weight and temperature of most cases (one compile of _parts)
CONFIG = Path(__file__).resolve().parents[1] / "configs" / "student_smollm2.py"


@functools.partial(jax.jit, static_argnames=("kd_weight", "temperature"))
def _parts(logits, teacher, targets, weights, *, kd_weight=A, temperature=T):
    """(the loss's parts, d total / d logits, d kd / d logits), one compile."""
    def part(z, name):
        return getattr(distillation_loss(logits=z, targets=targets, weights=weights,
                                         teacher_logits=teacher, kd_weight=kd_weight,
                                         temperature=temperature), name)

    parts = distillation_loss(logits=logits, targets=targets, weights=weights,
                              teacher_logits=teacher, kd_weight=kd_weight,
                              temperature=temperature)
    return parts, jax.grad(part)(logits, "total"), jax.grad(part)(logits, "kd")


def _inputs(seed=0, shape=(3, 11)):
    rng = np.random.default_rng(seed)
    logits = rng.normal(0, 3, (*shape, V)).astype(np.float32)
    teacher = rng.normal(0, 3, (*shape, V)).astype(np.float32)
    targets = rng.integers(0, V, shape)
    weights = (rng.random(shape) < 0.7).astype(np.float32)
    return logits, teacher, targets, weights


def _old_sft_loss(logits, targets, weights):
    """The body of lm.finetune's former _nll_sum / loss_fn, on whole logits."""
    lse = jax.nn.logsumexp(logits, axis=-1)
    picked = jnp.take_along_axis(logits, targets[..., None], axis=-1)[..., 0]
    total = jnp.sum((lse - picked) * weights)
    return total / jnp.maximum(jnp.sum(weights), 1.0)


def test_kd_off_is_the_old_sft_loss():
    logits, teacher, targets, weights = _inputs()
    out = distillation_loss(logits=logits, targets=targets, weights=weights)
    want = float(_old_sft_loss(jnp.asarray(logits), jnp.asarray(targets), weights))
    assert float(out.total) == pytest.approx(want, rel=1e-6)
    assert float(out.ce) == float(out.total) and float(out.kd) == 0.0
    assert float(out.count) == weights.sum()
    summed = distillation_loss(logits=logits, targets=targets, weights=weights,
                               reduction="sum")
    assert float(summed.total) == pytest.approx(want * weights.sum(), rel=1e-6)
    # a teacher with weight 0 leaves the loss the CE (kd is still reported)
    out0 = _parts(logits, teacher, targets, weights, kd_weight=0.0)[0]
    assert float(out0.total) == pytest.approx(want, rel=1e-6) and float(out0.kd) > 0
    with pytest.raises(ValueError, match="needs teacher_logits"):
        distillation_loss(logits=logits, targets=targets, weights=weights, kd_weight=0.5)
    with pytest.raises(ValueError, match="vocabularies 49 and 50"):
        distillation_loss(logits=logits, targets=targets, weights=weights,
                          teacher_logits=teacher[..., :49], kd_weight=0.5)
    with pytest.raises(ValueError, match="temperature=0.0"):
        distillation_loss(logits=logits, targets=targets, weights=weights,
                          teacher_logits=teacher, kd_weight=0.5, temperature=0.0)


def test_teacher_equal_to_student_gives_zero_kl():
    logits, _, targets, weights = _inputs(1)
    out, _, grad_kd = _parts(logits, logits, targets, weights)
    assert abs(float(out.kd)) < 1e-6 and float(jnp.max(jnp.abs(grad_kd))) < 1e-7
    assert float(out.total) == pytest.approx((1 - A) * float(out.ce), rel=1e-6)


@pytest.mark.parametrize("temperature", [1.0, T])
def test_kd_value_and_gradient_match_torch(temperature):
    import torch
    import torch.nn.functional as F  # noqa: N812

    logits, teacher, targets, weights = _inputs(2)
    t = temperature
    out, grad, grad_kd = _parts(logits, teacher, targets, weights, temperature=t)
    z = torch.tensor(logits, dtype=torch.float64, requires_grad=True)
    w = torch.tensor(weights, dtype=torch.float64)
    n = w.sum().clamp(min=1.0)
    ce = (F.cross_entropy(z.reshape(-1, V), torch.tensor(targets).reshape(-1),
                          reduction="none").reshape(w.shape) * w).sum() / n
    log_p = F.log_softmax(torch.tensor(teacher, dtype=torch.float64) / t, -1)
    kl = F.kl_div(F.log_softmax(z / t, -1), log_p, log_target=True, reduction="none").sum(-1)
    kd = t * t * (kl * w).sum() / n
    total = (1 - A) * ce + A * kd
    total.backward()
    np.testing.assert_allclose([float(out.ce), float(out.kd), float(out.total)],
                               [ce.item(), kd.item(), total.item()], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(grad), z.grad.numpy(), rtol=1e-4, atol=1e-7)
    # temperature scaling: d kd / dz = T (softmax(z/T) - softmax(teacher/T)) w / N
    want = t * (jax.nn.softmax(logits / t) - jax.nn.softmax(teacher / t)) * (
        weights[..., None] / max(weights.sum(), 1.0))
    np.testing.assert_allclose(np.asarray(grad_kd), np.asarray(want), rtol=1e-4, atol=1e-7)


def test_masked_tokens_are_ignored():
    logits, teacher, targets, weights = _inputs(3)
    off = weights == 0
    rng = np.random.default_rng(9)
    logits2, teacher2, targets2 = logits.copy(), teacher.copy(), targets.copy()
    logits2[off] = rng.normal(0, 50, logits2[off].shape)
    teacher2[off] = rng.normal(0, 50, teacher2[off].shape)
    targets2[off] = (targets2[off] + 7) % V
    out = _parts(logits, teacher, targets, weights)[0]
    out2, grad, _ = _parts(logits2, teacher2, targets2, weights)
    assert float(out.total) == pytest.approx(float(out2.total), rel=1e-6)
    grad = np.asarray(grad)
    assert not grad[off].any() and grad[~off].any()
    none = _parts(logits, teacher, targets, np.zeros_like(weights))[0]
    assert float(none.total) == float(none.kd) == float(none.count) == 0.0


# --------------------------------------------------------------------------- fine-tuning


def _lm(name):
    from flax import nnx

    from cotdrive_jax.lm.load import load_hf
    from tests.lm_tiny import tiny_hf

    model, cfg = load_hf(tiny_hf(name))
    return model, nnx.split(model, nnx.Param, ...), cfg


def _batch(seed=0, b=3, length=13):
    from tests.lm_tiny import VOCAB

    rng = np.random.default_rng(seed)
    mask = np.ones((b, length), np.int32)
    mask[1, 9:] = 0
    ids = np.where(mask > 0, rng.integers(3, VOCAB, (b, length)), 0).astype(np.int32)
    loss_mask = mask.astype(np.float32)
    loss_mask[:, :3] = 0  # a prompt
    return {"input_ids": ids, "attention_mask": mask, "loss_mask": loss_mask}


def _old_nll_sum(model, h, targets, weights, dtype, chunk: int):
    """lm.finetune._nll_sum before distillation_loss (commit 9487447), verbatim."""
    b, t, d = h.shape
    chunk = max(1, min(chunk, t))
    n = -(-t // chunk)
    pad = n * chunk - t
    if pad:
        h = jnp.pad(h, ((0, 0), (0, pad), (0, 0)))
        targets = jnp.pad(targets, ((0, 0), (0, pad)))
        weights = jnp.pad(weights, ((0, 0), (0, pad)))
    xs = (h.reshape(b, n, chunk, d).swapaxes(0, 1), targets.reshape(b, n, chunk).swapaxes(0, 1),
          weights.reshape(b, n, chunk).swapaxes(0, 1))

    def body(total, x):
        hc, tc, wc = x
        logits = model.logits(hc, dtype=dtype)  # float32 (B, chunk, V)
        lse = jax.nn.logsumexp(logits, axis=-1)
        picked = jnp.take_along_axis(logits, tc[..., None], axis=-1)[..., 0]
        return total + jnp.sum((lse - picked) * wc), None

    total, _ = jax.lax.scan(jax.checkpoint(body), jnp.zeros((), jnp.float32), xs)
    return total, jnp.sum(weights)


def test_finetune_loss_without_teacher_is_the_old_closure():
    """The former lm.finetune loss closure (a frozen copy) = make_loss_fn's, 1e-6."""
    from flax import nnx

    from cotdrive_jax.lm import finetune

    _, (graphdef, params, rest), _ = _lm("llama")
    batch = _batch()

    def old_loss_fn(params, batch):  # the former make_loss_fn's closure, remat, chunk 4
        model = nnx.merge(graphdef, params, rest)
        ids, mask = batch["input_ids"], batch["attention_mask"]
        h = finetune._hidden(model, ids, mask, jnp.float32, True)
        total, count = _old_nll_sum(model, h[:, :-1], ids[:, 1:], batch["loss_mask"][:, 1:],
                                    jnp.float32, 4)
        return total / jnp.maximum(count, 1.0), (total, count)

    fn = finetune.make_loss_fn(graphdef, rest, dtype="float32", remat=True, chunk=4)
    (want, _), (loss, parts) = jax.jit(lambda p, b: (old_loss_fn(p, b), fn(p, b)))(params,
                                                                                 batch)
    assert float(loss) == pytest.approx(float(want), rel=1e-6)
    assert float(parts.kd) == 0.0 and float(parts.count) == batch["loss_mask"][:, 1:].sum()


def test_finetune_kd_loss_chunked_equals_unchunked():
    """make_loss_fn with a teacher (a qwen2 of the same vocabulary), chunked over the
    sequence and not, = distillation_loss on transformers' whole logits; no gradient
    reaches the teacher."""
    from flax import nnx

    from cotdrive_jax.lm import finetune
    from tests.lm_tiny import tiny_hf, torch_logits, torch_model

    _, (graphdef, params, rest), _ = _lm("llama")
    teacher_model, _, _ = _lm("qwen2")
    teacher, teacher_state = nnx.split(teacher_model)
    batch = _batch(1)
    kd = {"kd_weight": 0.6, "temperature": 2.0}
    ids, mask = batch["input_ids"], batch["attention_mask"]
    ref = {name: torch_logits(torch_model(tiny_hf(name)), ids, mask)[:, :-1]
           for name in ("llama", "qwen2")}  # transformers' logits of the whole sequence
    whole = distillation_loss(logits=ref["llama"], targets=ids[:, 1:],
                              weights=batch["loss_mask"][:, 1:], teacher_logits=ref["qwen2"],
                              **kd)
    assert float(whole.kd) > 0
    fns = [finetune.make_loss_fn(graphdef, rest, dtype="float32", remat=False, chunk=chunk,
                                 teacher=teacher, **kd) for chunk in (5, 4096)]
    # chunks of 5 positions (the last one padded) with gradients, the whole sequence without
    (chunked, (grads, teacher_grads)), unchunked = jax.jit(lambda *a: (
        jax.value_and_grad(fns[0], argnums=(0, 2), has_aux=True)(*a), fns[1](*a)))(
        params, batch, teacher_state)
    for loss, parts in (chunked, unchunked):
        n = float(parts.count)
        np.testing.assert_allclose([float(loss), float(parts.ce) / n, float(parts.kd) / n],
                                   [float(whole.total), float(whole.ce), float(whole.kd)],
                                   rtol=1e-5)
    assert all(np.isfinite(g).all() for g in jax.tree.leaves(grads))
    assert sum(float(np.abs(g).sum()) for g in jax.tree.leaves(grads)) > 0
    assert not any(np.any(g) for g in jax.tree.leaves(teacher_grads))  # frozen


@pytest.fixture(scope="module")
def sft_data_dir(tmp_path_factory):
    """(tiny llama student, a wider tiny llama teacher of the same tokenizer, text dataset
    with prompts cut short)."""
    from cotdrive_jax.text.jsonl import read_jsonl, write_jsonl
    from tests.lm_fixtures import dataset_texts, text_dataset, tiny_llama

    pytest.importorskip("torch")
    root = tmp_path_factory.mktemp("kd")
    _, full = text_dataset(root, {"train": 4, "val": 1, "test": 1})
    texts = dataset_texts(full)
    student = tiny_llama(root / "student", texts)
    teacher = tiny_llama(root / "teacher", texts, seed=1, hidden=48)
    text = root / "short"
    text.mkdir()
    write_jsonl(text / "train.jsonl", [{**r, "prompt": r["prompt"][:120]}
                                       for r in read_jsonl(full / "train.jsonl")])
    return student, teacher, text


def test_finetune_with_teacher_logs_kd(sft_data_dir, tmp_path, monkeypatch):
    from cotdrive_jax.lm import finetune
    from tests.lm_tiny import tiny_hf

    student, teacher, text = sft_data_dir
    config = finetune.load_config(f"{CONFIG}:tiny")
    config.model, config.data.dataset, config.teacher_lm = str(student), str(text), str(teacher)
    config.kd.weight, config.kd.temperature = 0.5, 2.0
    config.train.batch_size, config.train.epochs, config.train.max_steps = 2, 1, 2
    config.train.remat = False  # (compiles less; remat is test_lm_finetune's)
    config.data.val_split, config.export.save_hf = "", False  # (compiles less)
    monkeypatch.setattr(finetune, "plot_curves", lambda *a, **k: None)  # (time)
    summary = finetune.train(config, tmp_path / "run")
    assert summary["step"] == 2 and summary["teacher_lm"] == str(teacher)
    recs = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").open()]
    train = [r for r in recs if r["kind"] == "train"]
    assert len(train) == 2
    for r in train:
        assert r["kd"] > 0 and r["ce"] > 0
        assert r["loss"] == pytest.approx(0.5 * r["ce"] + 0.5 * r["kd"], rel=1e-5)

    config.teacher_lm = str(tiny_hf("llama"))  # 97 tokens, the student's tokenizer 2048
    with pytest.raises(ValueError, match=r"config.teacher_lm=.*vocabulary of 97 tokens, "
                                         r"the student .* of \d+: KD needs the same"):
        finetune.train(config, tmp_path / "bad")
    config.teacher_lm, config.kd.weight = str(teacher), 1.5
    with pytest.raises(ValueError, match=r"config.kd.weight=1.5 must be in \[0, 1\]"):
        finetune.train(config, tmp_path / "bad")
