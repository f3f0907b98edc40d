"""KV-cached batched generation: the cache changes nothing (greedy tokens equal a full
recompute without cache, and transformers' generate), EOS stops a row, sampling is seeded,
buckets compile once, bf16 runs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from cotdrive_jax.lm.generate import Generator  # noqa: E402
from cotdrive_jax.lm.load import load_hf  # noqa: E402
from tests.lm_tiny import VOCAB, tiny_hf, torch_model  # noqa: E402

N_NEW = 10
PROMPTS = [[5, 17, 33, 8, 90], [44, 3, 71, 9, 12, 60, 23, 81, 4], [30, 7, 66]]


def recompute_greedy(model, prompts, n_new):
    """Greedy tokens from full forward passes (no cache): right-padded rows, one jit."""
    total = max(map(len, prompts)) + n_new
    ids = np.zeros((len(prompts), total), np.int32)
    lens = np.array([len(p) for p in prompts])
    for r, p in enumerate(prompts):
        ids[r, : len(p)] = p
    forward = jax.jit(lambda ids, mask: model(ids, attention_mask=mask))
    for _ in range(n_new):
        mask = np.arange(total)[None] < lens[:, None]
        logits = np.asarray(forward(ids, mask))
        ids[np.arange(len(prompts)), lens] = logits[np.arange(len(prompts)), lens - 1].argmax(-1)
        lens += 1
    return [ids[r, len(p): len(p) + n_new].tolist() for r, p in enumerate(prompts)]


def hf_greedy(folder, prompts, n_new):
    """transformers' generate, greedy, left-padded batch, exactly n_new tokens."""
    length = max(map(len, prompts))
    ids = np.zeros((len(prompts), length), np.int64)
    mask = np.zeros_like(ids)
    for r, p in enumerate(prompts):
        ids[r, length - len(p):] = p
        mask[r, length - len(p):] = 1
    with torch.no_grad():
        out = torch_model(folder).generate(
            input_ids=torch.tensor(ids), attention_mask=torch.tensor(mask), do_sample=False,
            max_new_tokens=n_new, min_new_tokens=n_new, pad_token_id=0, eos_token_id=None)
    return out[:, length:].tolist()


@pytest.mark.parametrize("name", ["llama", "qwen2", "gpt_neo", "phi"])
def test_greedy_cache_equals_recompute_and_transformers(name):
    folder = tiny_hf(name)
    model, _ = load_hf(folder)
    gen = Generator(model, pad_id=0, eos_ids=[])
    got = gen.generate(PROMPTS, max_new_tokens=N_NEW)
    assert [len(r) for r in got] == [N_NEW] * 3
    assert got == recompute_greedy(model, PROMPTS, N_NEW)
    assert got == hf_greedy(folder, PROMPTS, N_NEW)


def test_eos_buckets_sampling_and_batches():
    model, _ = load_hf(tiny_hf("llama"))
    gen = Generator(model, pad_id=0, eos_ids=[], batch_size=4)
    free = gen.generate(PROMPTS, max_new_tokens=N_NEW)
    # EOS: the token row 0 emits third stops it there (EOS included); other rows stop at
    # their own first occurrence or run to max_new_tokens
    eos = free[0][2]
    gen.eos_ids = (eos,)  # a traced value: no recompilation
    stopped = gen.generate(PROMPTS, max_new_tokens=N_NEW)
    gen.eos_ids = ()
    for row, full in zip(stopped, free, strict=True):
        cut = full.index(eos) + 1 if eos in full else N_NEW
        assert row == full[:cut]
    # same buckets -> no recompilation, whatever the prompt lengths and max_new_tokens
    traces = dict(gen.traces)
    gen.generate([p[:-1] for p in PROMPTS], max_new_tokens=N_NEW - 3)
    assert gen.traces == traces
    assert gen.stats["steps"] == N_NEW - 3
    # more prompts than batch_size: the same tokens as one batch
    many = PROMPTS * 3
    assert gen.generate(many, max_new_tokens=4) == [r[:4] for r in free] * 3
    assert gen.stats["batches"] == 3
    # sampling: seeded, and a tiny top_p is greedy
    a = gen.generate(PROMPTS, max_new_tokens=N_NEW, temperature=1.0, seed=3)
    assert a == gen.generate(PROMPTS, max_new_tokens=N_NEW, temperature=1.0, seed=3)
    assert a != gen.generate(PROMPTS, max_new_tokens=N_NEW, temperature=1.0, seed=4)
    assert all(0 <= t < VOCAB for row in a for t in row)
    assert gen.generate(PROMPTS, max_new_tokens=N_NEW, temperature=1.0, top_p=1e-6) == free
    with pytest.raises(ValueError, match="prompt 1 is empty"):
        gen.generate([[3], []], max_new_tokens=2)
    with pytest.raises(ValueError, match="exceed max_cache"):
        gen.generate([[3] * 60], max_new_tokens=10)


def test_bf16_generation_and_cache_logits():
    model, cfg = load_hf(tiny_hf("phi"))
    # a prefill + decode step through the cache gives the no-cache logits
    from cotdrive_jax.lm.cache import init_cache

    ids = np.array([[0, 0, 5, 17, 33, 8], [44, 3, 71, 9, 12, 60]], np.int32)
    mask = ids > 0

    @jax.jit
    def run(ids, mask):
        full = model(ids, attention_mask=mask)
        bf = model(ids, attention_mask=mask, dtype="bfloat16")
        cache = init_cache(cfg, 2, 8)
        first, cache = model(ids[:, :4], attention_mask=mask[:, :4], cache=cache)
        rest, cache = model(ids[:, 4:], attention_mask=mask[:, 4:], cache=cache)
        return full, bf, jnp.concatenate([first, rest], axis=1), cache.index

    full, bf, both, index = map(np.asarray, run(ids, mask))
    np.testing.assert_allclose(both[mask], full[mask], atol=1e-5)
    assert int(index) == 6
    assert np.abs(bf - full)[mask].max() < 0.1
    gen = Generator(model, pad_id=0, eos_ids=[], dtype="bfloat16")
    assert gen._state["embed"]["embedding"].get_value().dtype == jnp.bfloat16
    out = gen.generate(PROMPTS, max_new_tokens=N_NEW)
    assert [len(r) for r in out] == [N_NEW] * 3


def test_top_p_keeps_the_best_token_and_bad_settings_are_refused():
    from cotdrive_jax.lm.generate import select

    logits = jnp.array([[-1.0, 1.0, 3.0, 0.5]] * 4)
    for i in range(4):  # a nucleus smaller than the best token's mass is the best token
        picks = select(logits, jax.random.key(i), 1.0, 1e-6, sample=True, use_top_p=True)
        assert picks.tolist() == [2, 2, 2, 2]
    model, _ = load_hf(tiny_hf("llama"))
    gen = Generator(model, pad_id=0, eos_ids=[])
    for kw, msg in (({"top_p": 0.0}, "top_p"), ({"top_p": float("nan")}, "top_p"),
                    ({"top_p": 1.5}, "top_p"), ({"temperature": -1.0}, "temperature")):
        with pytest.raises(ValueError, match=msg):
            gen.generate(PROMPTS, max_new_tokens=2, **kw)


def test_an_overfull_cache_is_an_error_not_a_clamped_write():
    from cotdrive_jax.lm.cache import init_cache

    model, cfg = load_hf(tiny_hf("llama"))
    ids = np.array([[5, 17, 33], [44, 3, 71]], np.int32)
    # more tokens than slots: refused at trace time, whatever the index
    # (CacheOverflowError is a ValueError)
    with pytest.raises(ValueError, match="3 tokens does not fit a KV cache of 2"):
        jax.jit(lambda ids: model(ids, cache=init_cache(cfg, 2, 2)))(ids)
    # a cache made inside the jit keeps a known index: the second call is refused there
    with pytest.raises(ValueError, match=r"3 tokens from slot 3 need 6 slots, the cache "
                                         r"has 4"):
        jax.jit(lambda ids: model(ids, cache=model(ids, cache=init_cache(cfg, 2, 4))[1]))(ids)
    # an eager call with a concrete index
    full = init_cache(cfg, 2, 4).replace(index=jnp.int32(2))
    with pytest.raises(ValueError, match="overfull"):
        model(ids, cache=full)
    # a traced index cannot be checked inside the jit, but the returned index tells
    step = jax.jit(lambda ids, cache: model(ids, cache=cache)[1])
    after = step(ids, init_cache(cfg, 2, 4).replace(index=jnp.int32(2)))
    assert int(after.index) == 5
    from cotdrive_jax.lm.cache import CacheOverflowError, check_room

    with pytest.raises(CacheOverflowError, match="from slot 5 need 5 slots"):
        check_room(after)
    check_room(step(ids, init_cache(cfg, 2, 4).replace(index=jnp.int32(1))))  # fits: fine


def test_decode_loop_never_writes_past_its_cache():
    model, _ = load_hf(tiny_hf("llama"))
    gen = Generator(model, pad_id=0, eos_ids=[])
    ids = np.array([[0, 5, 17, 33]], np.int32)
    logits, cache = gen._prefill(gen._state, ids, ids > 0)
    # max_new_tokens above the cap the cache was widened by: the loop stops at the cap
    out, steps = gen._decode(gen._state, cache, logits, np.zeros(1, bool),
                             np.array([-1], np.int32), jnp.int32(50), jax.random.key(0),
                             jnp.float32(0.0), jnp.float32(1.0), cap=8, sample=False,
                             use_top_p=False)
    assert int(steps) == 8 and out.shape == (1, 8)
    assert out[0].tolist() == gen.generate([[5, 17, 33]], max_new_tokens=8)[0]
    # the host-side plan: P + cap slots within max_cache (64 for this tiny model)
    assert gen.cache_plan(5, 10) == (16, 16)
    assert gen.cache_plan(40, 20) == (40, 20)  # bucket 64 + 32 > max_cache: exact sizes
    with pytest.raises(ValueError, match="need 65 cache slots, max_cache=64"):
        gen.cache_plan(60, 5)


def test_progress_bar_moves_with_every_decode_step(monkeypatch):
    """progress=True: one bar per batch, advanced from inside the jitted decode loop, with
    the same tokens and no recompilation."""
    import cotdrive_jax.lm.generate as G

    bars = []

    class Bar:
        def __init__(self, total, **kw):
            self.total, self.n, self.updates, self.closed = total, 0, [], False
            bars.append(self)

        def update(self, k):
            self.n += k
            self.updates.append(self.n)

        def close(self):
            self.closed = True

    monkeypatch.setattr(G, "tqdm", Bar)
    model, _ = load_hf(tiny_hf("llama"))
    gen = Generator(model, pad_id=0, eos_ids=[], batch_size=2)
    plain = gen.generate(PROMPTS, max_new_tokens=N_NEW)
    traces = dict(gen.traces)
    shown = gen.generate(PROMPTS, max_new_tokens=N_NEW, progress=True)
    assert shown == plain and gen.traces == traces
    assert len(bars) == 4 and all(b.closed for b in bars)  # prefill, decode per batch
    for prefill, decode in zip(bars[::2], bars[1::2], strict=True):
        assert prefill.total >= 1 and prefill.n == prefill.total  # a tick per micro-batch
        assert decode.total == N_NEW  # a tick per step after the first token, in order
        assert decode.updates == list(range(1, N_NEW))
