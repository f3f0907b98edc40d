"""Tiny student-LM fixtures: a BPE tokenizer trained on the texts, a random llama saved as
an HF folder, and a small Highway-Text dataset (analytic teacher over random windows)."""

from __future__ import annotations

from pathlib import Path

from cotdrive_jax.lm.tokenizer import DEFAULT_CHAT_TEMPLATE
from cotdrive_jax.text import build_dataset as bd
from tests.window_fixtures import small_task, write_prepared

TEXT_COUNTS = {"train": 12, "val": 4, "test": 4}
SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]  # pad 0, bos 1, eos 2


def text_dataset(root: Path, counts=None) -> tuple[Path, Path]:
    """(windows folder, text dataset folder) under root."""
    windows = write_prepared(root / "windows", small_task("highway"), counts or TEXT_COUNTS,
                             seed=5)
    text = root / "text"
    bd.build_text_dataset(windows=windows, out=text, progress=False)
    return windows, text


def tiny_tokenizer(texts, vocab_size: int = 2048):
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tk = Tokenizer(models.BPE())
    tk.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tk.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=SPECIALS,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  show_progress=False)
    tk.train_from_iterator(texts, trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tk, pad_token=SPECIALS[0],
                                   bos_token=SPECIALS[1], eos_token=SPECIALS[2],
                                   chat_template=DEFAULT_CHAT_TEMPLATE)


def tiny_llama(folder: Path, texts, *, seed: int = 0, hidden: int = 32, layers: int = 2
               ) -> Path:
    """A random llama (GQA, untied head) with a tokenizer trained on `texts`, in `folder`."""
    import torch
    from transformers import LlamaConfig, LlamaForCausalLM

    tok = tiny_tokenizer(texts)
    torch.manual_seed(seed)
    cfg = LlamaConfig(vocab_size=len(tok), hidden_size=hidden, intermediate_size=2 * hidden,
                      num_hidden_layers=layers, num_attention_heads=4, num_key_value_heads=2,
                      max_position_embeddings=2048, rope_theta=10000.0,
                      tie_word_embeddings=False, pad_token_id=0, bos_token_id=1,
                      eos_token_id=2)
    model = LlamaForCausalLM(cfg).eval()
    model.save_pretrained(str(folder), safe_serialization=True)
    tok.save_pretrained(str(folder))
    return folder


def dataset_texts(text: Path) -> list[str]:
    """Prompts and annotations of every split of a text dataset (tokenizer training)."""
    from cotdrive_jax.text.jsonl import read_jsonl

    out = []
    for path in sorted(text.glob("*.jsonl")):
        if path.name.endswith(".failed.jsonl"):
            continue
        for r in read_jsonl(path):
            out += [r["prompt"], r["annotation"]]
    return out
