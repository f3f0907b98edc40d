"""Stage-1 SFT: batch layout, the loss against transformers', a few steps lowering the loss,
and a kill -9 mid-run whose resume continues the loss curve exactly."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cotdrive_jax.lm import finetune, sft_data
from cotdrive_jax.lm.tokenizer import load_tokenizer, prompt_ids, sft_ids
from cotdrive_jax.text.jsonl import read_jsonl, write_jsonl
from tests.lm_fixtures import dataset_texts, text_dataset, tiny_llama

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "student_smollm2.py"
PROMPT_CHARS = 200
EPOCHS = 2  # x 3 steps of 4 examples


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(tiny llama folder, Highway-Text folder)."""
    pytest.importorskip("torch")
    root = tmp_path_factory.mktemp("sft")
    _, full = text_dataset(root)
    model = tiny_llama(root / "tiny", dataset_texts(full))
    text = root / "short"  # prompts cut short: every sequence fits one 256-token bucket
    text.mkdir()
    for split in ("train", "val"):
        write_jsonl(text / f"{split}.jsonl", [{**r, "prompt": r["prompt"][:PROMPT_CHARS]}
                                              for r in read_jsonl(full / f"{split}.jsonl")])
    return model, text


def tiny_config(model, dataset, **train):
    config = finetune.load_config(f"{CONFIG}:tiny")
    config.model, config.data.dataset = str(model), str(dataset)
    for k, v in train.items():
        setattr(config.train, k, v)
    return config


def test_batches_mask_prompt_answer_and_padding(tiny):
    model, text = tiny
    tok = load_tokenizer(model)
    ex = sft_data.load_examples(text, "train", tok, max_len=2048)
    assert len(ex) == 12
    recs = sft_data.read_records(text, "train")
    ids, start = sft_ids(tok, recs[0]["prompt"], recs[0]["annotation"])
    assert ids[:start] == prompt_ids(tok, recs[0]["prompt"])
    assert tok.decode(ids[start:], skip_special_tokens=True).strip() == recs[0]["annotation"]
    assert ids[-2] == tok.eos_token_id  # the answer ends with the end-of-turn token (+ "\n")
    batch = sft_data.make_batch(ex[:3], batch_size=4, pad_id=0, buckets=(128, 256, 1024))
    assert batch["input_ids"].shape == (4, 256)
    for row, e in enumerate(ex[:3]):
        n = len(e)
        assert batch["attention_mask"][row].sum() == n and batch["attention_mask"][row, :n].all()
        assert (batch["input_ids"][row, n:] == 0).all()
        np.testing.assert_array_equal(batch["loss_mask"][row, 1:n], 1.0)
        assert batch["loss_mask"][row, 0] == 0 and not batch["loss_mask"][row, n:].any()
    assert not batch["attention_mask"][3].any() and not batch["loss_mask"][3].any()
    answer = sft_data.make_batch(ex[:1], batch_size=1, pad_id=0, buckets=(256,),
                                 answer_only=True)["loss_mask"][0]
    assert answer[:ex[0].answer_start].sum() == 0
    assert answer.sum() == len(ex[0]) - ex[0].answer_start
    # Epoch order: every example once, deterministic per (seed, epoch), new each epoch.
    lengths = [len(e) for e in ex]
    plans = [sft_data.epoch_batches(lengths, batch_size=4, seed=0, epoch=k, sort_window=2)
             for k in (0, 0, 1)]
    assert sorted(np.concatenate(plans[0]).tolist()) == list(range(12))
    assert all(np.array_equal(a, b) for a, b in zip(plans[0], plans[1], strict=True))
    assert not all(np.array_equal(a, b) for a, b in zip(plans[0], plans[2], strict=True))
    with pytest.raises(ValueError, match="exceeds the largest bucket"):
        sft_data.make_batch(ex[:1], batch_size=1, pad_id=0, buckets=(128,))


@pytest.mark.parametrize("answer_only", [False, True])
def test_loss_is_transformers_mean_token_nll(tiny, answer_only):
    """Our loss (remat layers, chunked output head) = transformers' causal-LM loss with
    labels on the same targets."""
    import jax
    import torch
    from flax import nnx
    from transformers import AutoModelForCausalLM

    from cotdrive_jax.lm.load import load_hf

    model_dir, text = tiny
    tok = load_tokenizer(model_dir)
    ex = sft_data.load_examples(text, "val", tok, max_len=2048)[:3]
    batch = sft_data.make_batch(ex, batch_size=3, pad_id=0, buckets=(256,),
                                answer_only=answer_only)
    model, _ = load_hf(model_dir)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    ours = {}
    for remat, chunk in ((True, 40), (False, 4096)):
        fn = finetune.make_loss_fn(graphdef, rest, dtype="float32", remat=remat, chunk=chunk)
        ours[remat] = float(jax.jit(fn)(params, batch)[0])
    ref = AutoModelForCausalLM.from_pretrained(str(model_dir), dtype=torch.float32).eval()
    ids = torch.tensor(batch["input_ids"], dtype=torch.long)
    labels = torch.where(torch.tensor(batch["loss_mask"]) > 0, ids, -100)
    with torch.no_grad():
        want = float(ref(input_ids=ids, attention_mask=torch.tensor(batch["attention_mask"]),
                         labels=labels).loss)
    assert ours[True] == pytest.approx(want, rel=1e-5)
    assert ours[False] == pytest.approx(want, rel=1e-5)


def _run_cli(workdir, model, dataset, *extra, check=True, jax_cache=None):
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    if jax_cache:  # the resumed run reuses the killed run's compiled steps
        env |= {"JAX_COMPILATION_CACHE_DIR": str(jax_cache),
                "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    cmd = [sys.executable, "-m", "cotdrive_jax.lm.finetune", "--config", f"{CONFIG}:tiny",
           "--workdir", str(workdir), f"--config.model={model}",
           f"--config.data.dataset={dataset}", f"--config.train.epochs={EPOCHS}", *extra]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"finetune failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


def _curve(workdir):
    return [(r["kind"], r["step"], r["loss"])
            for r in map(json.loads, (workdir / "metrics.jsonl").read_text().splitlines())]


def test_sft_lowers_loss_and_resumes_after_kill(tiny, tmp_path):
    from cotdrive_jax.lm.load import load_hf

    model_dir, text = tiny
    full = tmp_path / "full"
    summary = finetune.train(tiny_config(model_dir, text, epochs=EPOCHS), full)
    curve = _curve(full)
    train_losses = [loss for kind, _, loss in curve if kind == "train"]
    val_losses = [loss for kind, _, loss in curve if kind == "val"]
    assert summary["done"] and summary["step"] == len(train_losses) == 3 * EPOCHS
    assert train_losses[-1] < train_losses[0] - 0.2
    assert len(val_losses) == EPOCHS + 1 and val_losses[-1] < val_losses[0] - 0.2
    assert (full / finetune.PLOT).stat().st_size > 10_000
    student, cfg = load_hf(full / finetune.STUDENT_DIR)  # an HF folder the annotator loads
    assert cfg.model_type == "llama" and (full / "student" / "tokenizer.json").is_file()

    # kill -9 right after step 4 (its checkpoint save may still be in flight), then resume
    killed = tmp_path / "killed"
    jax_cache = tmp_path / "jax_cache"
    proc = _run_cli(killed, model_dir, text, "--config.train.debug_kill_at_step=4",
                    check=False, jax_cache=jax_cache)
    assert proc.returncode == -9, proc.stderr[-2000:]
    assert [s for k, s, _ in _curve(killed) if k == "train"] == [1, 2, 3, 4]
    _run_cli(killed, model_dir, text, jax_cache=jax_cache)
    assert _curve(killed) == curve  # the same losses as the uninterrupted run, bit for bit
    steps = [(k, s) for k, s, _ in _curve(killed)]
    assert len(steps) == len(set(steps))  # no step logged twice
    _same_tensors(full / finetune.STUDENT_DIR, killed / finetune.STUDENT_DIR)

    # a workdir of another config is refused, not silently mixed; the checkpoint is named
    with pytest.raises(SystemExit, match=r"another config or dataset: its checkpoint "
                                         r".*killed/checkpoints \(step 6\)"):
        finetune.train(tiny_config(model_dir, text, epochs=EPOCHS, lr=0.5), killed)
    _bad_workdirs_name_the_file_or_checkpoint(tiny_config(model_dir, text, epochs=EPOCHS),
                                              killed)


def _same_tensors(a, b):
    """The two student folders hold the same parameters, bit for bit."""
    from safetensors.numpy import load_file

    x, y = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    assert sorted(x) == sorted(y)
    for name in x:
        np.testing.assert_array_equal(x[name], y[name], err_msg=name)


def _bad_workdirs_name_the_file_or_checkpoint(config, workdir):
    """A damaged metrics line and a damaged checkpoint: errors name where, nothing lost."""
    import shutil

    metrics = workdir / "metrics.jsonl"
    good = metrics.read_bytes()
    lines = good.decode().splitlines(keepends=True)
    metrics.write_text("".join(lines[:3]) + '{"kind": "train", "loss": 1.0}\n'
                       + "".join(lines[3:]))
    damaged = metrics.read_bytes()
    with pytest.raises(ValueError, match=r"metrics.jsonl:4: not a metrics record.*'step'"):
        finetune.train(config, workdir)
    assert metrics.read_bytes() == damaged  # nothing cut from the file
    metrics.write_bytes(good)
    state = workdir / "checkpoints" / "6" / "state"
    biggest = max((p for p in state.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    biggest.write_bytes(biggest.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"checkpoints \(step 6\): cannot restore this "
                                         r"checkpoint.*remove its step folder"):
        finetune.train(config, workdir)
    shutil.rmtree(workdir / "checkpoints" / "6" / "meta")
    with pytest.raises(ValueError, match=r"checkpoints \(step 6\): cannot restore"):
        finetune.train(config, workdir)
    assert metrics.read_bytes() == good


def _write_records(path, records, blank_after=None):
    lines = [json.dumps(r) + "\n" for r in records]
    if blank_after is not None:
        lines.insert(blank_after, "\n")
    path.write_text("".join(lines))


def test_bad_records_are_named_by_file_line_id_and_field(tiny, tmp_path):
    model_dir, text = tiny
    tok = load_tokenizer(model_dir)
    recs = read_jsonl(text / "train.jsonl")[:4]
    path = tmp_path / "train.jsonl"
    cases = [({"annotation": 3}, r"train.jsonl:4 \(id '.*'\): field 'annotation' is int, not "
                                  r"a string"),
             ({"prompt": "  "}, r"train.jsonl:4 \(id '.*'\): field 'prompt' is empty"),
             ({"annotation": None}, "field 'annotation' is NoneType")]
    for change, msg in cases:
        # a blank line before the bad record: the line number is still the file's
        _write_records(path, recs[:2] + [{**recs[2], **change}] + recs[3:], blank_after=1)
        with pytest.raises(ValueError, match=msg):
            sft_data.read_records(tmp_path, "train")
        with pytest.raises(ValueError, match=msg):
            sft_data.load_examples(tmp_path, "train", tok, max_len=2048)
    _write_records(path, recs[:1] + [{k: v for k, v in recs[1].items() if k != "prompt"}])
    with pytest.raises(ValueError, match=r"train.jsonl:2 \(id .*\): field 'prompt' is missing"):
        sft_data.read_records(tmp_path, "train")
    # records that cannot be tokenised, the shortest of too-long records, a bucket
    _write_records(path, recs)
    with pytest.raises(ValueError, match=r"every record is longer than max_len=8 tokens "
                                         r"\(the shortest, .*train.jsonl:\d \(id '.*'\), has"):
        sft_data.load_examples(tmp_path, "train", tok, max_len=8)
    ex = sft_data.load_examples(tmp_path, "train", tok, max_len=2048)
    assert [e.source for e in ex] == [f"{path}:{n}" for n in range(1, 5)]
    with pytest.raises(ValueError, match=rf"{ex[0].source} \(id '{ex[0].id}'\): a sequence"):
        sft_data.make_batch(ex[:1], batch_size=1, pad_id=0, buckets=(16,))

    class Broken:
        def apply_chat_template(self, *a, **k):
            raise RuntimeError("template boom")

    with pytest.raises(ValueError, match=r"train.jsonl:1 \(id .*\): fields 'prompt' and "
                                         r"'annotation' cannot be tokenised.*template boom"):
        sft_data.load_examples(tmp_path, "train", Broken(), max_len=2048)


def test_config_errors_name_the_field(tiny, tmp_path):
    model_dir, text = tiny
    for field, value, msg in (("batch_size", 0, r"config.train.batch_size=0: must be"),
                              ("epochs", 0, r"config.train.epochs=0")):
        with pytest.raises(ValueError, match=msg):
            finetune.train(tiny_config(model_dir, text, **{field: value}), tmp_path / field)
    config = tiny_config(model_dir, text)
    config.data.buckets = ()
    with pytest.raises(ValueError, match=r"config.data.buckets=\(\)"):
        finetune.train(config, tmp_path / "buckets")
    bad = tmp_path / "noconfig.py"
    bad.write_text("x = 1\n")
    with pytest.raises(ValueError, match="noconfig.py: a config file must define get_config"):
        finetune.load_config(str(bad))


def test_a_non_finite_loss_names_the_batch_and_keeps_what_was_written(tiny, tmp_path,
                                                                      monkeypatch):
    from cotdrive_jax.training.checkpoints import RunCheckpoints

    model_dir, text = tiny
    real = finetune.make_steps

    def nan_at_step_2(loss_fn, tx, **kw):
        _, eval_step = real(loss_fn, tx, **kw)
        calls = []

        def train_step(params, opt_state, batch):  # no compile: only the loop is tested
            calls.append(1)
            loss = np.float32(1.0 if len(calls) == 1 else np.nan)
            return params, opt_state, {"loss": loss, "tokens": np.float32(1),
                                       "grad_norm": np.float32(1)}

        return train_step, eval_step

    monkeypatch.setattr(finetune, "make_steps", nan_at_step_2)
    config = tiny_config(model_dir, text, ckpt_every=1, eval_at_start=False)
    config.data.val_split = ""
    work = tmp_path / "nan"
    with pytest.raises(FloatingPointError, match=r"non-finite loss at step 2 \(epoch 0, "
                                                 r"batch 1: the examples .*train.jsonl:\d+\)"
                                                 r"\): loss=nan.*the newest checkpoint in "
                                                 r".*checkpoints \(step 1\) is the last good"):
        finetune.train(config, work)
    recs = read_jsonl(work / "metrics.jsonl")
    assert [(r["kind"], r["step"]) for r in recs] == [("train", 1), ("error", 2)]
    ckpts = RunCheckpoints(work, flat=True)
    assert ckpts.latest_step() == 1 and ckpts.meta(1)["step"] == 1  # the save in flight landed
    ckpts.close()
