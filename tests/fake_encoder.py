"""A deterministic stand-in for the text encoder (vectors from each text's hash)."""

from __future__ import annotations

import hashlib

import numpy as np


class FakeEncoder:
    """Deterministic vectors from the text's hash; records every text it is asked for."""

    def __init__(self, *, model_id="fake@0", pool="max", hidden=6, fail_after=None):
        self.model_id, self.pool, self.hidden_size = model_id, pool, hidden
        self.seen: list[str] = []
        self.fail_after = fail_after  # raise on this call (a "kill" mid-run)
        self.calls = 0

    def vector(self, text: str) -> np.ndarray:
        seed = int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")
        return np.random.default_rng(seed).normal(size=self.hidden_size).astype(np.float32)

    def encode(self, texts, *, batch_size=64, on_batch=None):
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise KeyboardInterrupt("killed")
        self.calls += 1
        self.seen.extend(texts)
        for start in range(0, len(texts), batch_size):  # as TextEncoder: per batch
            if on_batch is not None:
                on_batch(len(texts[start: start + batch_size]))
        return np.stack([self.vector(t) for t in texts]) if texts else \
            np.zeros((0, self.hidden_size), np.float32)
