"""Tiny random transformers decoders of each family, saved once per test session.

`tiny_hf(name)` builds the model with transformers (PyTorch), perturbs every parameter
(so norms and biases are not the trivial ones/zeros of a fresh init), saves it with
`save_pretrained` into a session temp folder and returns the folder; later calls reuse
it. Attention runs "eager" on the torch side, the reference implementation.
"""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

import numpy as np
from flax import nnx

VOCAB = 97
FAMILIES = ("llama", "llama_tied", "qwen2", "gpt_neo", "phi")
_ROOT = Path(tempfile.mkdtemp(prefix="cotdrive_lm_tiny_"))
atexit.register(shutil.rmtree, _ROOT, ignore_errors=True)  # one folder per test process


def hf_config(name: str):
    import transformers as tf

    common = dict(vocab_size=VOCAB, max_position_embeddings=64, bos_token_id=1,
                  eos_token_id=2, pad_token_id=0)
    if name in ("llama", "llama_tied"):
        return tf.LlamaConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=4,
                              num_key_value_heads=2, intermediate_size=64,
                              tie_word_embeddings=name == "llama_tied", **common)
    if name == "qwen2":
        return tf.Qwen2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=4,
                              num_key_value_heads=2, intermediate_size=64, **common)
    if name == "gpt_neo":  # one global and one local layer, window 4 < the test lengths
        return tf.GPTNeoConfig(hidden_size=32, num_layers=2, num_heads=4,
                               attention_types=[[["global", "local"], 1]], window_size=4,
                               **common)
    if name == "phi":
        return tf.PhiConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=4,
                            intermediate_size=64, **common)
    raise ValueError(name)


@functools.cache
def tiny_hf(name: str) -> Path:
    import torch
    import transformers as tf

    torch.manual_seed(sum(map(ord, name)))
    model = tf.AutoModelForCausalLM.from_config(hf_config(name), attn_implementation="eager")
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn_like(p))
    folder = _ROOT / name
    model.save_pretrained(folder)
    return folder


def torch_model(folder: Path):
    import transformers as tf

    return tf.AutoModelForCausalLM.from_pretrained(folder, attn_implementation="eager").eval()


def torch_logits(model, ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """transformers' fp32 logits with positions cumsum(mask) - 1 (as its generate uses)."""
    import torch

    pos = np.maximum(np.cumsum(mask, 1) - 1, 0)
    with torch.no_grad():
        return model(input_ids=torch.tensor(ids, dtype=torch.long),
                     attention_mask=torch.tensor(mask, dtype=torch.long),
                     position_ids=torch.tensor(pos, dtype=torch.long)).logits.numpy()


def padded_batch(seed: int = 0):
    """(ids, mask) of 4 rows x 12: full, left-padded by 4 and by 9, and one pad run inside."""
    rng = np.random.default_rng(seed)
    ids = rng.integers(3, VOCAB, (4, 12))
    mask = np.ones((4, 12), bool)
    mask[1, :4] = False
    mask[2, :9] = False
    mask[3, 5:7] = False
    ids[~mask] = 0
    return ids, mask



@functools.partial(nnx.jit, static_argnames=("dtype",))
def _forward(model, ids, mask, **kw):
    return model(ids, attention_mask=mask, **kw)


def flax_logits(model, ids, mask, **kw) -> np.ndarray:
    """Our logits through one jit (eager op-by-op dispatch costs seconds on 2 cores)."""
    return np.asarray(_forward(model, np.asarray(ids, np.int32), np.asarray(mask, bool), **kw))
