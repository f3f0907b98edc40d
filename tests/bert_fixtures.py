"""Tiny random BERT / DistilBERT folders saved by transformers itself (no tests): the key
layout the encoder tests check is the one transformers writes. Needs torch and
transformers (a test that imports this module skips without them)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

# A word-piece vocabulary that can spell any lower-case ASCII text (tiny models).
_LETTERS = [chr(c) for c in range(ord("a"), ord("z") + 1)] + list("0123456789")
TINY_VOCAB = (["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"] + list(".,;:()+-/%")
              + _LETTERS + [f"##{c}" for c in _LETTERS]
              + "the target car truck lane gap risk speed ahead left right keeps".split())


# Weights large enough that activations leave GELU's near-linear range and attention is
# peaked: with transformers' default 0.02, tanh-GELU or a leaky mask would pass at 1e-4.
INIT = 0.3


def write_tiny_tokenizer(folder: Path) -> None:
    """vocab.txt + tokenizer_config.json only: exercises the vocab-only tokenizer path."""
    (folder / "vocab.txt").write_text("\n".join(TINY_VOCAB) + "\n")
    (folder / "tokenizer_config.json").write_text(json.dumps(
        {"do_lower_case": True, "tokenizer_class": "BertTokenizer", "model_max_length": 64}))


def make_tiny_bert(folder: Path, *, seed: int = 0, act: str = "gelu", head: bool = False,
                   **save_kwargs) -> Path:
    torch.manual_seed(seed)
    cfg = transformers.BertConfig(vocab_size=len(TINY_VOCAB), hidden_size=32,
                                  num_hidden_layers=2, num_attention_heads=4,
                                  intermediate_size=48, max_position_embeddings=64,
                                  hidden_act=act, layer_norm_eps=1e-12,
                                  initializer_range=INIT)
    cls = transformers.BertForMaskedLM if head else transformers.BertModel
    cls(cfg).eval().save_pretrained(folder, **save_kwargs)
    write_tiny_tokenizer(folder)
    return folder


def make_tiny_distilbert(folder: Path, *, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    cfg = transformers.DistilBertConfig(vocab_size=len(TINY_VOCAB), dim=32, n_layers=2,
                                        n_heads=4, hidden_dim=48, max_position_embeddings=64,
                                        initializer_range=INIT)
    transformers.DistilBertModel(cfg).eval().save_pretrained(folder)
    write_tiny_tokenizer(folder)
    return folder
