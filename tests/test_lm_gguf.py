"""GGUF -> HF folder conversion: the shipped SmolLM2 against transformers' own GGUF loader,
a tiny written GGUF round trip (llama.cpp's Q/K permutation undone, qwen2 biases), the
cache, and clear errors for bad files."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from cotdrive_jax.lm import gguf as lmgguf

gguf = pytest.importorskip("gguf")

N_TOKENS = 20
PROMPT = "Write a short poem about the sea."


# --------------------------------------------------------------------------- tiny files


def _tiny_tensors(rng, *, layers=2, hidden=16, heads=4, kv=2, ff=24, vocab=40, tied=True,
                  biases=False) -> dict[str, np.ndarray]:
    """Random tensors with transformers' llama/qwen2 names."""
    hd = hidden // heads
    t = {"model.embed_tokens.weight": (vocab, hidden), "model.norm.weight": (hidden,)}
    if not tied:
        t["lm_head.weight"] = (vocab, hidden)
    for i in range(layers):
        p = f"model.layers.{i}."
        t |= {p + "input_layernorm.weight": (hidden,),
              p + "post_attention_layernorm.weight": (hidden,),
              p + "self_attn.q_proj.weight": (heads * hd, hidden),
              p + "self_attn.k_proj.weight": (kv * hd, hidden),
              p + "self_attn.v_proj.weight": (kv * hd, hidden),
              p + "self_attn.o_proj.weight": (hidden, heads * hd),
              p + "mlp.gate_proj.weight": (ff, hidden), p + "mlp.up_proj.weight": (ff, hidden),
              p + "mlp.down_proj.weight": (hidden, ff)}
        if biases:
            t |= {p + "self_attn.q_proj.bias": (heads * hd,),
                  p + "self_attn.k_proj.bias": (kv * hd,),
                  p + "self_attn.v_proj.bias": (kv * hd,)}
    return {k: rng.standard_normal(s).astype(np.float32) for k, s in t.items()}


def _write_gguf(path, tensors, *, arch="llama", layers=2, hidden=16, heads=4, kv=2, ff=24,
                vocab=40, edit=None):
    """A GGUF as llama.cpp's converter writes it (Q/K rows permuted for llama)."""
    inverse = {}
    for src, dst in lmgguf.ARCHS.get(arch, lmgguf.ARCHS["llama"]).keys:
        for i in range(layers):
            inverse[dst.format(i=i)] = src.format(i=i)
    w = gguf.GGUFWriter(str(path), arch)
    w.add_block_count(layers)
    w.add_context_length(256)
    w.add_embedding_length(hidden)
    w.add_feed_forward_length(ff)
    w.add_head_count(heads)
    w.add_head_count_kv(kv)
    w.add_rope_freq_base(50000.0)
    w.add_layer_norm_rms_eps(1e-5)
    w.add_vocab_size(vocab)
    w.add_bos_token_id(1)
    w.add_eos_token_id(2)
    out = {}
    for name, value in tensors.items():
        if arch == "llama" and ".q_proj.weight" in name:
            value = lmgguf.permute_like_llama_cpp(value, heads)
        elif arch == "llama" and ".k_proj.weight" in name:
            value = lmgguf.permute_like_llama_cpp(value, kv)
        out[inverse[name]] = value
    if edit:
        edit(out)
    for name, value in out.items():
        w.add_tensor(name, value)
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
    return path


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("COTDRIVE_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.mark.parametrize("arch,tied", [("llama", True), ("llama", False), ("qwen2", True)])
def test_tiny_round_trip(tmp_path, cache, arch, tied):
    from safetensors.numpy import load_file

    rng = np.random.default_rng(0)
    tensors = _tiny_tensors(rng, tied=tied, biases=arch == "qwen2")
    path = _write_gguf(tmp_path / "tiny.gguf", tensors, arch=arch)
    folder = lmgguf.convert_gguf(path, tokenizer=False)
    assert folder.parent == cache / "lm"
    got = load_file(str(folder / "model.safetensors"))
    assert sorted(got) == sorted(tensors)
    for k, v in tensors.items():  # un-permuted exactly
        np.testing.assert_array_equal(got[k], v, err_msg=k)
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["model_type"] == arch and cfg["num_key_value_heads"] == 2
    assert cfg["head_dim"] == 4 and cfg["rope_theta"] == 50000.0
    assert cfg["tie_word_embeddings"] is tied and cfg["eos_token_id"] == 2
    from cotdrive_jax.lm.config import LMConfig

    lm = LMConfig.from_folder(folder)
    assert (lm.num_layers, lm.num_heads, lm.qkv_bias) == (2, 4, arch == "qwen2")


def test_cache_reuses_and_keys_by_content(tmp_path, cache):
    rng = np.random.default_rng(1)
    path = _write_gguf(tmp_path / "a.gguf", _tiny_tensors(rng))
    first = lmgguf.convert_gguf(path, tokenizer=False)
    stamp = (first / "model.safetensors").stat().st_mtime_ns
    assert lmgguf.convert_gguf(path, tokenizer=False) == first
    assert (first / "model.safetensors").stat().st_mtime_ns == stamp  # not rewritten
    assert lmgguf.resolve_model_folder(path) == first
    path.unlink()
    _write_gguf(path, _tiny_tensors(np.random.default_rng(2)))  # same name, new content
    assert lmgguf.convert_gguf(path, tokenizer=False) != first


def _drop(name):
    return lambda t: t.pop(name)


def _add(name, shape):
    return lambda t: t.__setitem__(name, np.zeros(shape, np.float32))


@pytest.mark.parametrize("edit,arch,match", [
    (None, "gpt2", "architecture 'gpt2' is not supported"),
    (_drop("blk.1.ffn_up.weight"), "llama", r"missing, first \['blk.1.ffn_up.weight'\]"),
    (_add("blk.0.mystery.weight", (3,)), "llama", "'blk.0.mystery.weight'.*not in the llama"),
    (_add("blk.0.attn_k.weight", (8, 3)), "llama", r"has shape \(8, 3\), but the metadata "
                                                   r"implies \(8, 16\)"),
    (_add("blk.0.ffn_norm.weight", (16,)), "llama", "non-finite"),
])
def test_bad_layouts_are_clear_errors(tmp_path, cache, edit, arch, match):
    tensors = _tiny_tensors(np.random.default_rng(3))
    if match == "non-finite":
        def edit(t):
            t["blk.0.ffn_norm.weight"] = np.full(16, np.nan, np.float32)
    path = _write_gguf(tmp_path / "bad.gguf", tensors, arch=arch, edit=edit)
    with pytest.raises(lmgguf.GGUFError, match=match):
        lmgguf.convert_gguf(path, tokenizer=False)
    assert not (cache / "lm").exists() or not any((cache / "lm").iterdir())


def test_missing_truncated_and_corrupt_files(tmp_path, cache):
    with pytest.raises(FileNotFoundError, match="no such GGUF file"):
        lmgguf.convert_gguf(tmp_path / "absent.gguf")
    good = _write_gguf(tmp_path / "good.gguf", _tiny_tensors(np.random.default_rng(4)))
    data = good.read_bytes()
    cut = tmp_path / "cut.gguf"
    cut.write_bytes(data[: len(data) - 200])
    with pytest.raises(lmgguf.GGUFError, match=r"cut.gguf \(\d+ bytes\): truncated or corrupt"):
        lmgguf.convert_gguf(cut, tokenizer=False)
    header = tmp_path / "header.gguf"
    header.write_bytes(data[:40])
    with pytest.raises(lmgguf.GGUFError, match="truncated or corrupt"):
        lmgguf.convert_gguf(header, tokenizer=False)
    junk = tmp_path / "junk.gguf"
    junk.write_bytes(b"PK\x03\x04" + data[4:])
    with pytest.raises(lmgguf.GGUFError, match="not a GGUF file"):
        lmgguf.convert_gguf(junk, tokenizer=False)
    empty = tmp_path / "empty.gguf"
    empty.write_bytes(b"")
    with pytest.raises(lmgguf.GGUFError):
        lmgguf.convert_gguf(empty, tokenizer=False)


# --------------------------------------------------------------------------- shipped SmolLM2


@pytest.fixture(scope="session")
def shipped():
    try:
        path = lmgguf.shipped_smollm2_gguf()
    except FileNotFoundError as e:
        pytest.skip(str(e))
    return path


@pytest.fixture(scope="session")
def smollm2_folder(shipped, tmp_path_factory):
    return lmgguf.convert_gguf(shipped, tmp_path_factory.mktemp("smollm2") / "hf")


@pytest.mark.slow  # transformers' own GGUF loading takes ~20 s here
def test_shipped_smollm2_matches_transformers_gguf_loader(shipped, smollm2_folder):
    """Same weights (bit for bit) and the same 20 greedy tokens as transformers loading the
    GGUF itself; our Flax llama on the converted folder picks the same tokens."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("accelerate")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from transformers import AutoModelForCausalLM

    from cotdrive_jax.lm.gguf import load_pretrained
    from cotdrive_jax.lm.tokenizer import prompt_ids

    cfg = json.loads((smollm2_folder / "config.json").read_text())
    assert (cfg["num_hidden_layers"], cfg["hidden_size"], cfg["num_attention_heads"],
            cfg["num_key_value_heads"], cfg["vocab_size"], cfg["rope_theta"],
            cfg["tie_word_embeddings"]) == (30, 576, 9, 3, 49152, 100000.0, True)
    torch.set_num_threads(1)
    ours = AutoModelForCausalLM.from_pretrained(str(smollm2_folder), dtype=torch.float32)
    ref = AutoModelForCausalLM.from_pretrained(str(shipped.parent), gguf_file=shipped.name,
                                               dtype=torch.float32)
    a, b = ours.state_dict(), ref.state_dict()
    assert sorted(a) == sorted(b)
    for k in a:
        assert torch.equal(a[k], b[k]), k

    model, lm_cfg, tok = load_pretrained(smollm2_folder)
    ids = prompt_ids(tok, PROMPT)
    x = torch.tensor([ids])
    with torch.no_grad():
        want = ref.generate(x, max_new_tokens=N_TOKENS, min_new_tokens=N_TOKENS,
                            do_sample=False)[0, len(ids):].tolist()
        got = ours.generate(x, max_new_tokens=N_TOKENS, min_new_tokens=N_TOKENS,
                            do_sample=False)[0, len(ids):].tolist()
        seq = torch.tensor([ids + want])
        torch_logits = ref(seq).logits[0].numpy()
    assert got == want and len(want) == N_TOKENS
    # Flax: one teacher-forced pass over prompt + the 20 tokens; greedy picks are argmaxes.
    logits = np.asarray(model(np.asarray(seq.numpy(), np.int32)))[0]
    picks = logits[len(ids) - 1:-1].argmax(-1).tolist()
    assert picks == want
    assert np.abs(logits - torch_logits).max() < 1e-3
    assert lm_cfg.eos_ids and tok.eos_token == "<|im_end|>"


def test_shipped_tokenizer_and_chat_template(smollm2_folder):
    from cotdrive_jax.lm.tokenizer import load_tokenizer, prompt_ids, sft_ids

    tok = load_tokenizer(smollm2_folder)
    ids, start = sft_ids(tok, "Describe the scene.", "Scene: highway")
    assert ids[:start] == prompt_ids(tok, "Describe the scene.")
    assert tok.decode(ids[:start]).endswith("<|im_start|>assistant\n")
    assert tok.decode(ids[start:]) == "Scene: highway<|im_end|>\n"
    assert (smollm2_folder / "gguf_source.json").is_file()


def test_chatml_fallback_ends_turns_with_eos_when_im_end_is_plain_text(tmp_path):
    # A GPT-Neo / Phi-like tokenizer: no chat template, <|im_end|> not in its vocabulary.
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    from cotdrive_jax.lm.tokenizer import load_tokenizer

    words = ["<|endoftext|>", "[UNK]", "hi", "there", "user", "assistant"]
    raw = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words)}, unk_token="[UNK]"))
    raw.pre_tokenizer = pre_tokenizers.Whitespace()
    PreTrainedTokenizerFast(tokenizer_object=raw, eos_token="<|endoftext|>",
                            unk_token="[UNK]").save_pretrained(tmp_path)
    tok = load_tokenizer(tmp_path)
    text = tok.apply_chat_template([{"role": "user", "content": "hi"},
                                    {"role": "assistant", "content": "there"}], tokenize=False)
    assert text.count("<|im_end|><|endoftext|>") == 2
