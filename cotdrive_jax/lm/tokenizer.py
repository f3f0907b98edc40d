"""Tokenizer and chat template of a student LM folder (transformers' AutoTokenizer, local
files only), and the two token layouts the student uses:

    prompt_ids(tok, prompt)            the chat-templated user turn + the assistant header
                                       (what generation is fed)
    sft_ids(tok, prompt, answer)       the same prefix + the assistant's answer and its
                                       end-of-turn tokens; returns (ids, answer_start)

The training sequence starts with exactly the tokens generation is fed (the prefix is
tokenised on its own, then the rest), so what the student learns to continue is what it
is asked to continue. A folder whose tokenizer has no chat template gets ChatML (the
SmolLM2 / Qwen layout) with a warning.

`generate_text(generator, tok, prompts)` and `make_generate_fn(...)` (the `generate`
callable of text.teachers.local) run LM-CORE's Generator on chat prompts.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

log = logging.getLogger(__name__)

Message = dict  # {"role": "system" | "user" | "assistant", "content": str}

# ChatML, as SmolLM2-Instruct and Qwen1.5-Chat use it (without their default system turn).
DEFAULT_CHAT_TEMPLATE = (
    "{% for message in messages %}{{ '<|im_start|>' + message['role'] + '\n' + "
    "message['content'] + '<|im_end|>' + '\n' }}{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}")


def load_tokenizer(folder: str | os.PathLike):
    """The tokenizer saved in `folder` (tokenizer.json / tokenizer_config.json ...)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such model folder")
    if not any((folder / f).exists() for f in ("tokenizer.json", "tokenizer_config.json",
                                               "vocab.json", "tokenizer.model")):
        raise FileNotFoundError(f"{folder}: no tokenizer files (tokenizer.json, "
                                f"tokenizer_config.json, ...)")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    # deferred: transformers costs seconds at import; only loading a tokenizer needs it
    from transformers import AutoTokenizer

    tok = AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    if not tok.chat_template:
        log.warning("%s: the tokenizer has no chat template; using ChatML", folder)
        tok.chat_template = DEFAULT_CHAT_TEMPLATE
        if "<|im_end|>" not in tok.get_vocab() and tok.eos_token:
            # <|im_end|> is plain text here (GPT-Neo, Phi-1.5): end every turn with the real
            # EOS too, so a fine-tuned student learns to stop where generation looks for it.
            tok.chat_template = DEFAULT_CHAT_TEMPLATE.replace(
                "'<|im_end|>' + '\n'", "'<|im_end|>' + eos_token + '\n'")
    if tok.pad_token_id is None:
        tok.pad_token = tok.eos_token
    return tok


def _messages(prompt: str | Sequence[Message]) -> list[Message]:
    if isinstance(prompt, str):
        return [{"role": "user", "content": prompt}]
    return list(prompt)


def _render(tok, messages: list[Message], *, generation_prompt: bool) -> str:
    return tok.apply_chat_template(messages, tokenize=False,
                                   add_generation_prompt=generation_prompt)


def _encode(tok, text: str) -> list[int]:
    return list(tok(text, add_special_tokens=False)["input_ids"])


def prompt_text(tok, prompt: str | Sequence[Message]) -> str:
    return _render(tok, _messages(prompt), generation_prompt=True)


def prompt_ids(tok, prompt: str | Sequence[Message]) -> list[int]:
    """Token ids fed to generation: the conversation and the assistant header."""
    return _encode(tok, prompt_text(tok, prompt))


def sft_ids(tok, prompt: str | Sequence[Message], answer: str) -> tuple[list[int], int]:
    """(ids of prompt + answer as one chat, index of the answer's first token)."""
    messages = _messages(prompt)
    prefix = _render(tok, messages, generation_prompt=True)
    full = _render(tok, messages + [{"role": "assistant", "content": answer}],
                   generation_prompt=False)
    if not full.startswith(prefix):
        raise ValueError("the chat template does not render the assistant turn after the "
                         "generation prompt; cannot align prompt and answer tokens")
    head = _encode(tok, prefix)
    return head + _encode(tok, full[len(prefix):]), len(head)


def eos_ids(tok, cfg=None) -> tuple[int, ...]:
    """Tokens that end an answer: the model config's EOS ids and the tokenizer's EOS (the
    chat template's end-of-turn token)."""
    ids = set(getattr(cfg, "eos_ids", ()) or ())
    if tok.eos_token_id is not None:
        ids.add(int(tok.eos_token_id))
    end = tok.convert_tokens_to_ids("<|im_end|>") if "<|im_end|>" in tok.get_vocab() else None
    if end is not None:
        ids.add(int(end))
    return tuple(sorted(ids))


def generate_text(generator, tok, prompts: Sequence[str] | Sequence[Sequence[Message]], *,
                  max_new_tokens: int, temperature: float = 0.0, top_p: float = 1.0,
                  seed: int = 0) -> list[str]:
    """Replies (special tokens dropped, stripped) of `generator` to chat prompts."""
    ids = [prompt_ids(tok, p) for p in prompts]
    out = generator.generate(ids, max_new_tokens=max_new_tokens, temperature=temperature,
                             top_p=top_p, seed=seed)
    return [tok.decode(o, skip_special_tokens=True).strip() for o in out]


def make_generate_fn(generator, tok, **kwargs):
    """`generate(batch of message lists) -> list[str]` for text.teachers.local."""

    def generate(batch: Sequence[list[Message]]) -> list[str]:
        return generate_text(generator, tok, list(batch), **kwargs)

    return generate
