"""Batched generation with a KV cache: jitted prefill + jitted on-device decode loop.

    gen = Generator(model, pad_id=tok.pad_token_id, eos_ids=[tok.eos_token_id],
                    dtype="bfloat16")
    new = gen.generate([[1, 2, 3], [4, 5]], max_new_tokens=200)      # list of token lists

How a call runs: prompts are sorted by length and cut into batches of `batch_size` rows
(the last batch padded to the next power of two, filler rows marked done). Each batch is
left-padded to the next length bucket P, so every row's last prompt token sits in slot
P - 1 and all rows write the same cache slot at each step. The prefill (one jit per
(rows, P)) runs the prompts into a P-slot cache and returns the last position's logits;
the decode jit (one per (rows, P, cap)) widens the cache to P + cap slots, cap = the
new-token bucket >= max_new_tokens, and runs a `lax.while_loop` of one-token steps that
stops when every row has produced an EOS or max_new_tokens tokens (never more than cap,
so the loop cannot write past its cache, whose index is traced there; `cache_plan` checks
the sizes on the host); max_new_tokens, temperature and top_p are traced values, so they
do not recompile. `traces` counts the compilations.

Selection: greedy (temperature 0) or temperature sampling with optional nucleus (top_p)
filtering, from a per-call `seed`. Returned rows hold the new tokens only, up to and
including the first EOS (as transformers' generate returns them, minus its padding).

dtype "bfloat16" casts the matrices (kernels and embeddings) once, keeps keys/values in
bf16, and runs matmuls in bf16 with f32 accumulation; norms, softmax, RoPE and logits
stay float32. dtype "auto" is cotdrive_jax.dtypes.resolve_dtype's choice (bf16 only where
the CPU has native bf16).

weights "int8" stores every matrix as int8 with a float32 scale per output channel
(int8.py: weight-only, activations in the compute dtype; the decode steps' matmuls run in
the AVX2 kernel int8_matmul.cc on CPUs that have it), a quarter of float32's bytes.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from tqdm import tqdm

from cotdrive_jax.dtypes import resolve_dtype
from cotdrive_jax.lm.cache import (
    CacheOverflowError,
    KVCache,
    as_dtype,
    extend_cache,
    init_cache,
)
from cotdrive_jax.lm.int8 import quantize_state
from cotdrive_jax.lm.layers import CausalLM
from cotdrive_jax.text.encoder import micro_batch

WEIGHTS = (None, "float", "int8")
DEFAULT_BUCKETS = (16, 32, 64, 128, 192, 256, 384, 512, 768, 1024, 1536, 2048, 3072, 4096)


def _next_pow2(n: int) -> int:
    return 1 << (n - 1).bit_length()


def cast_matrices(state, dtype):
    """The state with every >= 2-D parameter (kernels, embeddings) cast to `dtype`."""
    return nnx.from_flat_state([
        (path, var.replace(var.get_value().astype(dtype)) if var.get_value().ndim >= 2
         else var) for path, var in nnx.to_flat_state(state)])


def select(logits, key, temperature, top_p, *, sample: bool, use_top_p: bool):
    """Next token (B,) from float32 logits (B, V)."""
    if not sample:
        return jnp.argmax(logits, axis=-1).astype(jnp.int32)
    logits = logits / jnp.maximum(temperature, 1e-6)
    if use_top_p:
        ordered = jnp.sort(logits, axis=-1)[:, ::-1]
        probs = jax.nn.softmax(ordered, axis=-1)
        before = jnp.cumsum(probs, axis=-1) - probs  # mass of the strictly better tokens
        # The best token is always kept (its "before" mass is 0), whatever top_p is.
        best = jnp.arange(ordered.shape[-1]) == 0
        kept = jnp.where((before < top_p) | best, ordered, jnp.inf)
        threshold = jnp.min(kept, axis=-1, keepdims=True)  # the worst token still kept
        logits = jnp.where(logits >= threshold, logits, -jnp.inf)
    return jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)


class Generator:
    """Jitted, bucketed, KV-cached batched generation around a CausalLM."""

    def __init__(self, model: CausalLM, *, pad_id: int | None = None,
                 eos_ids: Sequence[int] | None = None, buckets: Sequence[int] = DEFAULT_BUCKETS,
                 max_cache: int | None = None, dtype: str | None = None, batch_size: int = 16,
                 tokens_per_step: int = 2048, weights: str | None = None):
        cfg = model.config
        self.config = cfg
        self.eos_ids = tuple(cfg.eos_ids if eos_ids is None else eos_ids)
        if pad_id is None:
            pad_id = cfg.pad_token_id if cfg.pad_token_id is not None else (
                self.eos_ids[0] if self.eos_ids else 0)
        self.pad_id = int(pad_id)
        limit = cfg.max_position_embeddings
        self.max_cache = max_cache or min(limit, 4096)
        if cfg.rotary_dim == 0:  # learned positions (GPT-Neo) end at the table's size
            self.max_cache = min(self.max_cache, limit)
        self.buckets = tuple(sorted({b for b in buckets if b < self.max_cache}
                                    | {self.max_cache}))
        self.batch_size = batch_size
        self.tokens_per_step = tokens_per_step
        if dtype == "auto":
            dtype = resolve_dtype("auto", what="student LM")
        self.dtype = dtype or model.compute_dtype
        compute = as_dtype(self.dtype)
        if weights not in WEIGHTS:
            raise ValueError(f"weights={weights!r}: choose one of {WEIGHTS}")
        self.weights = weights or "float"
        self._graphdef, state = nnx.split(model)
        if self.weights == "int8":
            self._state = quantize_state(state)
        else:
            self._state = state if compute == jnp.float32 else cast_matrices(state, compute)
        self.traces: dict[tuple, int] = {}
        self.stats: dict[str, float] = {}
        self._on_step: Callable[[int], object] | None = None  # set by generate(progress=)
        self._prefill = jax.jit(self._prefill_fn)
        self._decode = jax.jit(self._decode_fn, static_argnames=("cap", "sample", "use_top_p"))

    # ------------------------------------------------------------------ jitted parts
    def _count(self, key):
        self.traces[key] = self.traces.get(key, 0) + 1

    def _prefill_fn(self, state, ids, mask):
        """Last-position logits and the P-slot cache; rows run in micro-batches of about
        tokens_per_step tokens (lax.map), so long prompts never hold the scores of the
        whole batch (16 x 9 heads x 1536^2 floats would be 1.4 GB) at once."""
        self._count(("prefill", *ids.shape))
        model = nnx.merge(self._graphdef, state)
        rows, length = ids.shape
        group = micro_batch(rows, length, self.tokens_per_step)

        def run(batch):
            jax.debug.callback(self._tick, 0)  # a micro-batch starts (progress, if shown)
            cache = init_cache(self.config, group, length, self.dtype)
            h, cache = model.hidden_states(batch[0], attention_mask=batch[1], cache=cache,
                                           dtype=self.dtype)
            return model.logits(h[:, -1], dtype=self.dtype), cache

        split = (ids.reshape(rows // group, group, length),
                 mask.reshape(rows // group, group, length))
        logits, cache = jax.lax.map(run, split)
        merged = jax.tree.map(lambda x: x.reshape(rows, *x.shape[2:]),
                              (logits, cache.keys, cache.values, cache.mask))
        return merged[0], KVCache(keys=merged[1], values=merged[2], mask=merged[3],
                                  index=cache.index[0])

    def _decode_fn(self, state, cache, logits, done, eos, max_new, key, temperature, top_p,
                   *, cap: int, sample: bool, use_top_p: bool):
        self._count(("decode", cache.mask.shape[0], cache.length, cap))
        model = nnx.merge(self._graphdef, state)
        cache = extend_cache(cache, cache.length + cap)
        rows = logits.shape[0]
        pick = partial(select, temperature=temperature, top_p=top_p, sample=sample,
                       use_top_p=use_top_p)

        def emit(i, logits, out, done):
            tok = pick(logits, jax.random.fold_in(key, i))
            tok = jnp.where(done, self.pad_id, tok)
            out = out.at[:, i].set(tok)
            return tok, out, done | jnp.isin(tok, eos)

        out = jnp.full((rows, cap), self.pad_id, jnp.int32)
        tok, out, done = emit(0, logits, out, done)

        def cond(carry):  # i < cap: never more steps than the cache has slots for
            i, _, _, _, done = carry
            return (i < max_new) & (i < cap) & ~jnp.all(done)

        def body(carry):
            i, tok, cache, out, done = carry
            # Host tick per decode step (a no-op unless a progress bar listens): microseconds
            # against a step of tens of milliseconds.
            jax.debug.callback(self._tick, i)
            logits, cache = model(tok[:, None], cache=cache, dtype=self.dtype)
            tok, out, done = emit(i, logits[:, -1], out, done)
            return i + 1, tok, cache, out, done

        steps, _, _, out, _ = jax.lax.while_loop(cond, body, (jnp.int32(1), tok, cache, out,
                                                              done))
        return out, steps

    # ------------------------------------------------------------------ host side
    def _tick(self, i) -> None:
        if self._on_step is not None:
            self._on_step(int(i))

    def bucket(self, n: int) -> int:
        for b in self.buckets:
            if b >= n:
                return b
        raise ValueError(f"{n} tokens exceed the largest cache bucket {self.buckets[-1]} "
                         f"(max_cache={self.max_cache})")

    def cache_plan(self, longest: int, max_new_tokens: int) -> tuple[int, int]:
        """(prompt slots P, new-token cap) of a batch: P + cap slots hold the longest prompt
        and max_new_tokens tokens, within max_cache (checked here, on the host: inside the
        decode loop the cache index is a traced value)."""
        length = self.bucket(longest)
        cap = self.bucket(max_new_tokens)
        if length + cap > self.max_cache:
            cap = self.max_cache - length
        if cap < max_new_tokens:  # longest prompt's bucket leaves too little room
            length = longest
            cap = max_new_tokens
        if length < longest or length + cap > self.max_cache:
            raise CacheOverflowError(f"a prompt of {longest} tokens + {max_new_tokens} new "
                                     f"tokens need {longest + max_new_tokens} cache slots, "
                                     f"max_cache={self.max_cache}")
        return length, cap

    def _check(self, prompt_ids, max_new_tokens):
        if isinstance(prompt_ids, np.ndarray) or not isinstance(prompt_ids, Sequence):
            raise TypeError("prompt_ids must be a list of token-id lists")
        if max_new_tokens < 1:
            raise ValueError(f"max_new_tokens={max_new_tokens}: must be >= 1")
        vocab = self.config.vocab_size
        for i, p in enumerate(prompt_ids):
            if len(p) == 0:
                raise ValueError(f"prompt {i} is empty (a prompt needs at least one token, "
                                 f"e.g. BOS)")
            lo, hi = min(p), max(p)
            if lo < 0 or hi >= vocab:
                raise ValueError(f"prompt {i} has token id {lo if lo < 0 else hi} outside "
                                 f"the vocabulary [0, {vocab})")
            if len(p) + max_new_tokens > self.max_cache:
                raise ValueError(f"prompt {i}: {len(p)} tokens + max_new_tokens "
                                 f"{max_new_tokens} exceed max_cache={self.max_cache}")

    def generate(self, prompt_ids: Sequence[Sequence[int]], *, max_new_tokens: int,
                 temperature: float = 0.0, top_p: float = 1.0, seed: int = 0,
                 progress: bool = False) -> list[list[int]]:
        """New tokens of each prompt (in input order), up to and including an EOS.

        `progress`: per batch, a tqdm bar that moves with every prefill micro-batch, then
        one that moves with every decode step."""
        self._check(prompt_ids, max_new_tokens)
        if not 0.0 < top_p <= 1.0:  # also rejects NaN
            raise ValueError(f"top_p={top_p!r}: must be in (0, 1]")
        if not temperature >= 0.0:
            raise ValueError(f"temperature={temperature!r}: must be >= 0 (0 = greedy)")
        sample = temperature > 0
        use_top_p = sample and top_p < 1.0
        order = np.argsort([-len(p) for p in prompt_ids], kind="stable")
        results: list[list[int]] = [[] for _ in prompt_ids]
        key = jax.random.key(seed)
        stats = dict(prefill_s=0.0, decode_s=0.0, new_tokens=0, steps=0, batches=0)
        for start in range(0, len(order), self.batch_size):
            pos = order[start: start + self.batch_size]
            n = len(pos)
            rows = self.batch_size if n == self.batch_size else min(self.batch_size,
                                                                    _next_pow2(n))
            length, cap = self.cache_plan(max(len(prompt_ids[i]) for i in pos),
                                          max_new_tokens)
            ids = np.full((rows, length), self.pad_id, np.int32)
            mask = np.zeros((rows, length), bool)
            for r, i in enumerate(pos):
                p = prompt_ids[i]
                ids[r, length - len(p):] = p
                mask[r, length - len(p):] = True
            mask[n:, -1] = True  # filler rows: one valid token, so no row is all padding
            done = np.arange(rows) >= n
            name = f"batch {start // self.batch_size + 1}/{-(-len(order) // self.batch_size)}"
            bar = None
            if progress:  # prefill: a tick per micro-batch of ~tokens_per_step tokens
                bar = tqdm(total=rows // micro_batch(rows, length, self.tokens_per_step),
                           unit="part", mininterval=1.0,
                           desc=f"prefill {name} ({n} x {length} tokens)")
                self._on_step = lambda _, bar=bar: bar.update(1)
            t0 = time.perf_counter()
            logits, cache = self._prefill(self._state, ids, mask)
            jax.block_until_ready(logits)
            t1 = time.perf_counter()
            if bar is not None:  # decode: a tick per step
                bar.close()
                bar = tqdm(total=max_new_tokens, unit="tok", mininterval=1.0,
                           desc=f"decode {name} ({n} rows)")
                self._on_step = lambda i, bar=bar: bar.update(i - bar.n)
            out, steps = self._decode(
                self._state, cache, logits, done, np.asarray(self.eos_ids or (-1,), np.int32),
                jnp.int32(max_new_tokens),
                jax.random.fold_in(key, start), jnp.float32(temperature), jnp.float32(top_p),
                cap=cap, sample=sample, use_top_p=use_top_p)
            out = np.asarray(out)
            t2 = time.perf_counter()
            if bar is not None:
                self._on_step = None
                bar.close()
            eos = set(self.eos_ids)
            for r, i in enumerate(pos):
                row = out[r, :max_new_tokens].tolist()
                stop = next((j for j, t in enumerate(row) if t in eos), None)
                results[i] = row if stop is None else row[: stop + 1]
                stats["new_tokens"] += len(results[i])
            stats["prefill_s"] += t1 - t0
            stats["decode_s"] += t2 - t1
            stats["steps"] += int(steps)
            stats["batches"] += 1
        self.stats = stats
        return results
