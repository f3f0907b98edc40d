"""Flax BERT / DistilBERT encoder vs transformers' PyTorch models, key tables, bucketing.

Tiny random models are saved by transformers itself (safetensors), so the key layout
tested is the one transformers writes; the shipped MiniLM is checked the same way.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from flax import nnx

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from cotdrive_jax.text import encoder as E  # noqa: E402
from cotdrive_jax.text.hf_weights import load_params, read_config  # noqa: E402
from tests.bert_fixtures import make_tiny_bert, make_tiny_distilbert  # noqa: E402

TOL = 1e-4
TEXTS = [
    "The target car keeps lane 2 at 27.4 m/s; the leader is 38 m ahead.",
    "A truck on the right merges in front of the target with a time to collision of 2.1 s, "
    "so the risk is high and the target should decelerate.",
    "Empty road.",
    "",
    "Neighbour 3 (motorcycle) accelerates on the left; gap 12 m, relative speed +3.5 m/s. "
    "Urgency 0.7 because it is close and fast. Future: (0.1, 27.5) (0.3, 55.2) (0.6, 83.0).",
]


def load_f32(*args, **kw) -> E.TextEncoder:
    """load_text_encoder pinned to float32 (the default "auto" is bf16 on a CPU with native
    bf16): these tests compare with transformers' fp32 model; bf16 tests ask for it."""
    return E.load_text_encoder(*args, **{"dtype": "float32", **kw})


@pytest.fixture(scope="module")
def tiny_bert(tmp_path_factory) -> Path:
    return make_tiny_bert(tmp_path_factory.mktemp("tiny_bert"))


@pytest.fixture(scope="module")
def tiny_distilbert(tmp_path_factory) -> Path:
    return make_tiny_distilbert(tmp_path_factory.mktemp("tiny_distilbert"))


@pytest.fixture(scope="module")
def minilm() -> E.TextEncoder:
    return load_f32()


def torch_batch(folder: Path, texts):
    tok = transformers.AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    return tok(list(texts), padding=True, truncation=True, return_tensors="pt")


def torch_hidden(folder: Path, batch, *, all_hidden: bool = False):
    model = transformers.AutoModel.from_pretrained(str(folder)).eval()
    assert model.dtype == torch.float32
    inputs = {k: v for k, v in batch.items() if k in ("input_ids", "attention_mask")}
    with torch.no_grad():
        out = model(**inputs, output_hidden_states=all_hidden)
    if all_hidden:
        return [h.numpy() for h in out.hidden_states]
    return out.last_hidden_state.numpy()


def np_pool(hidden: np.ndarray, mask: np.ndarray, how: str) -> np.ndarray:
    rows = [h[m.astype(bool)] for h, m in zip(hidden, mask, strict=True)]
    return np.stack([r.max(0) if how == "max" else r.mean(0) for r in rows])


def check_against_torch(folder: Path, enc: E.TextEncoder, texts=TEXTS) -> float:
    batch = torch_batch(folder, texts)
    ref = torch_hidden(folder, batch)
    ids, mask = batch["input_ids"].numpy(), batch["attention_mask"].numpy()
    # Same token ids as transformers' AutoTokenizer (we read the files with `tokenizers`).
    assert [list(r[m.astype(bool)]) for r, m in zip(ids, mask, strict=True)] == \
        enc.tokenize(texts)
    ours = enc.forward(ids, mask)
    valid = mask.astype(bool)
    err = float(np.abs(ours[valid] - ref[valid]).max())
    assert err < TOL, f"max abs diff {err:.2e} vs torch"
    # The bucketed, length-sorted path gives the same per-token states and pooled vectors.
    for got, want, m in zip(enc.hidden_states(texts), ref, valid, strict=True):
        np.testing.assert_allclose(got, want[m], atol=TOL, rtol=0)
    np.testing.assert_allclose(enc.encode(texts), np_pool(ref, mask, enc.pool), atol=TOL,
                               rtol=0)
    return err


def test_shipped_minilm_matches_torch(minilm):
    assert minilm.model_id.startswith(f"{E.SHIPPED_NAME}@")
    assert minilm.hidden_size == 384 and minilm.max_length == 512
    check_against_torch(E.shipped_model_dir(), minilm)


@pytest.mark.parametrize("act", ["gelu", "gelu_new", "relu"])
def test_tiny_bert_matches_torch(tmp_path, act):
    folder = make_tiny_bert(tmp_path, act=act, seed=1)
    check_against_torch(folder, load_f32(folder, pool="mean"))


def test_tiny_distilbert_matches_torch(tiny_distilbert):
    assert read_config(tiny_distilbert).type_vocab_size == 0
    check_against_torch(tiny_distilbert, load_f32(tiny_distilbert))


def test_all_hidden_states_match_torch(tiny_bert):
    batch = torch_batch(tiny_bert, TEXTS)
    ref = torch_hidden(tiny_bert, batch, all_hidden=True)
    cfg, params = load_params(tiny_bert)
    model = E.build_encoder(cfg, params)
    ids, mask = batch["input_ids"].numpy(), batch["attention_mask"].numpy()
    ours = nnx.jit(lambda m, i, k: m(i, k, all_hidden=True))(model, ids, mask)
    assert len(ours) == len(ref) == cfg.num_layers + 1
    valid = mask.astype(bool)
    for layer, (a, b) in enumerate(zip(ours, ref, strict=True)):
        assert np.abs(np.asarray(a)[valid] - b[valid]).max() < TOL, f"hidden state {layer}"


def test_pooling_matches_numpy_reference():
    rng = np.random.default_rng(0)
    hidden = rng.normal(size=(3, 7, 5)).astype(np.float32) - 4.0  # all negative: max != 0
    mask = np.array([[1] * 7, [1, 1, 1, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0, 0]], np.int32)
    hidden[mask == 0] = 100.0  # padding positions must never leak into either pool
    for how in E.POOLS:
        np.testing.assert_allclose(np.asarray(E.pool_tokens(hidden, mask, how)),
                                   np_pool(hidden, mask, how), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="pool="):
        E.pool_tokens(hidden, mask, "sum")


def test_prefixed_checkpoint_with_heads_and_shards(tmp_path):
    """BertForMaskedLM saves `bert.`-prefixed keys plus cls.* heads, here in shards."""
    folder = make_tiny_bert(tmp_path, head=True, max_shard_size="20KB")
    assert (folder / "model.safetensors.index.json").is_file()
    assert not (folder / "model.safetensors").exists()
    ref_model = transformers.BertForMaskedLM.from_pretrained(str(folder)).eval().bert
    batch = torch_batch(folder, TEXTS)
    with torch.no_grad():
        ref = ref_model(input_ids=batch["input_ids"],
                        attention_mask=batch["attention_mask"]).last_hidden_state.numpy()
    enc = load_f32(folder)
    valid = batch["attention_mask"].numpy().astype(bool)
    ours = enc.forward(batch["input_ids"].numpy(), batch["attention_mask"].numpy())
    assert np.abs(ours[valid] - ref[valid]).max() < TOL


# ------------------------------------------------------------------------- key tables
def _rewrite(folder: Path, edit) -> None:
    from safetensors.numpy import load_file, save_file

    path = folder / "model.safetensors"
    tensors = load_file(str(path))
    edit(tensors)
    save_file(tensors, str(path))


@pytest.fixture
def bert_copy(tiny_bert, tmp_path) -> Path:
    return Path(shutil.copytree(tiny_bert, tmp_path / "copy"))


def test_missing_key_is_named(bert_copy):
    key = "encoder.layer.1.attention.self.value.weight"
    _rewrite(bert_copy, lambda t: t.pop(key))
    with pytest.raises(KeyError, match=key.replace(".", r"\.")):
        load_params(bert_copy)


def test_unused_key_is_named(bert_copy):
    key = "encoder.layer.0.attention.self.rotary.weight"
    _rewrite(bert_copy, lambda t: t.__setitem__(key, np.zeros((4,), np.float32)))
    with pytest.raises(KeyError, match=r"not used.*rotary"):
        load_params(bert_copy)


def test_wrong_shape_names_file_and_key(bert_copy):
    key = "encoder.layer.0.intermediate.dense.weight"
    _rewrite(bert_copy, lambda t: t.__setitem__(key, np.zeros((47, 32), np.float32)))
    with pytest.raises(ValueError, match=r"model\.safetensors: key '" + key.replace(".", r"\.")
                       + r"' has shape \(47, 32\).*\(48, 32\)"):
        load_params(bert_copy)


def test_documented_ignored_keys_and_old_norm_names(bert_copy, tiny_bert):
    def edit(t):
        t["embeddings.position_ids"] = np.arange(64)[None]
        for name in [k for k in t if k.endswith("LayerNorm.weight")]:
            t[name.replace(".weight", ".gamma")] = t.pop(name)
        for name in [k for k in t if k.endswith("LayerNorm.bias")]:
            t[name.replace(".bias", ".beta")] = t.pop(name)

    _rewrite(bert_copy, edit)
    _, got = load_params(bert_copy)
    _, want = load_params(tiny_bert)
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k])


def test_unknown_model_type_and_missing_files(bert_copy, tmp_path):
    cfg = json.loads((bert_copy / "config.json").read_text())
    (bert_copy / "config.json").write_text(json.dumps({**cfg, "model_type": "roberta"}))
    with pytest.raises(ValueError, match=r"config\.json: model_type='roberta' is not supported"):
        load_f32(bert_copy)
    with pytest.raises(FileNotFoundError, match="encoder folder not found"):
        load_f32(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no config.json"):
        load_f32(tmp_path / "empty")
    (bert_copy / "config.json").write_text(json.dumps(cfg))
    (bert_copy / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="neither model.safetensors"):
        load_f32(bert_copy)


def test_bad_arguments(tiny_bert):
    with pytest.raises(ValueError, match="pool="):
        load_f32(tiny_bert, pool="cls")
    with pytest.raises(ValueError, match="text encoder: dtype 'float16'"):
        load_f32(tiny_bert, dtype="float16")
    enc = load_f32(tiny_bert)
    with pytest.raises(TypeError, match="not one string"):
        enc.encode("a single string")
    with pytest.raises(TypeError, match=r"texts\[1\] is NoneType"):
        enc.encode(["ok", None])
    assert enc.encode([]).shape == (0, 32)


# -------------------------------------------------------------- bucketing and batching
def test_one_compilation_per_bucket_and_order_restored(tiny_bert):
    enc = load_f32(tiny_bert, buckets=(16, 32))
    assert enc.buckets == (16, 32, 64)  # capped at, and ending in, the model maximum
    words = "the target car keeps lane ".split()
    texts = [" ".join(words[: 1 + i % 5] * (1 + i % 7)) for i in range(37)]
    lengths = [len(t) for t in enc.tokenize(texts)]
    want_buckets = {enc.bucket(n) for n in lengths}
    assert len(want_buckets) >= 2
    first = enc.encode(texts, batch_size=8)
    assert {k[2] for k in enc.traces} == want_buckets
    assert all(v == 1 for v in enc.traces.values())
    seen = dict(enc.traces)
    again = enc.encode(list(reversed(texts)), batch_size=8)
    assert enc.traces == seen  # same shapes: no new compilation
    np.testing.assert_allclose(again[::-1], first, atol=1e-5)
    # Each text alone (a batch of one, no neighbours) gives its row of the batched call.
    for i in (0, 5, 36):
        np.testing.assert_allclose(enc.encode([texts[i]])[0], first[i], atol=1e-5)
    assert all(k[1] in (1, 8) or k[1] & (k[1] - 1) == 0 for k in enc.traces)


def test_truncation_at_model_maximum(tiny_bert, caplog):
    enc = load_f32(tiny_bert)
    long = "the target car " * 50
    ids = enc.tokenize(["short", long])
    assert len(ids[1]) == enc.max_length == 64
    assert ids[1][0] == ids[0][0] and ids[1][-1] == ids[0][-1]  # [CLS] ... [SEP] kept
    assert enc.truncated == 1
    with caplog.at_level("WARNING"):
        feats = enc.encode([long, long])
    assert enc.truncated == 3 and "truncated" in caplog.text
    assert np.isfinite(feats).all()


def test_bfloat16_close_to_float32(tiny_bert):
    f32 = load_f32(tiny_bert).encode(TEXTS)
    enc16 = load_f32(tiny_bert, dtype="bfloat16")
    assert enc16.model_id.endswith("+bf16")
    b16 = enc16.encode(TEXTS)
    cos = (f32 * b16).sum(1) / np.linalg.norm(f32, axis=1) / np.linalg.norm(b16, axis=1)
    assert cos.min() > 0.999
    assert not np.array_equal(f32, b16)  # it really ran in bf16


@pytest.mark.parametrize("flags,want", [("avx2 fma", "float32"),
                                        ("avx2 avx512_bf16 amx_bf16", "bfloat16")])
def test_auto_dtype_follows_the_cpu(tiny_bert, monkeypatch, flags, want):
    """The default "auto": bf16 (and its own feature cache key) only on native-bf16 CPUs."""
    import jax

    if jax.default_backend() != "cpu":
        pytest.skip("auto is bf16 on every accelerator")
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    monkeypatch.setenv("COTDRIVE_CPU_FLAGS", flags)
    enc = E.load_text_encoder(tiny_bert)
    assert enc.dtype == want
    assert enc.model_id.endswith("+bf16") == (want == "bfloat16")


def test_model_id_tracks_weights(tiny_bert, bert_copy):
    assert E.model_id_of(bert_copy).startswith("copy@")  # folder name + content digest
    assert E.model_id_of(tiny_bert).split("@")[1] == E.model_id_of(bert_copy).split("@")[1]
    _rewrite(bert_copy, lambda t: t.__setitem__(
        "embeddings.LayerNorm.bias", t["embeddings.LayerNorm.bias"] + 1.0))
    assert E.model_id_of(tiny_bert).split("@")[1] != E.model_id_of(bert_copy).split("@")[1]


def test_core_does_not_import_torch(tiny_bert):
    code = ("import sys; from cotdrive_jax.text.encoder import load_text_encoder; "
            f"e = load_text_encoder({str(tiny_bert)!r}); e.encode(['the car']); "
            "assert 'torch' not in sys.modules, 'torch imported'; "
            "assert 'transformers' not in sys.modules, 'transformers imported'")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "JAX_PLATFORMS": "cpu"}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=120)
