"""Int8 weight-only student: quantisation error bounds, the AVX2 kernel equals XLA's
dequantised matmul (every tile shape, row blocks, odd channel counts), the fallback path
and its reasons, and generation with int8 weights stays close to the float model."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cotdrive_jax.lm import int8, int8_kernel
from cotdrive_jax.lm.generate import Generator
from cotdrive_jax.lm.load import load_hf
from tests.lm_tiny import tiny_hf

needs_kernel = pytest.mark.skipif(not int8_kernel.available(),
                                  reason=f"int8 kernel: {int8_kernel.unavailable_reason()}")


def random_weight(rng, n, k):
    return int8.quantize_rows(jnp.asarray(rng.standard_normal((n, k)), jnp.float32))


def reference(x, w):
    """float64 x @ dequantised(w)^T."""
    deq = np.asarray(w.q, np.float64) * np.asarray(w.scale, np.float64)[:, None]
    return np.asarray(x, np.float64) @ deq.T


def test_quantize_rows_error_is_within_half_a_step_and_zero_rows_stay_zero():
    rng = np.random.default_rng(0)
    w = rng.standard_normal((7, 40)).astype(np.float32)
    w[3] = 0.0
    q = int8.quantize_rows(jnp.asarray(w))
    assert q.q.dtype == jnp.int8 and q.q.shape == (7, 40) and q.scale.shape == (7,)
    err = np.abs(np.asarray(q.dequantize()) - w)
    assert (err <= np.asarray(q.scale)[:, None] / 2 + 1e-7).all()
    assert np.abs(np.asarray(q.q)).max() == 127  # every non-zero row uses the full range
    assert (np.asarray(q.q)[3] == 0).all() and float(q.scale[3]) == 1.0


@needs_kernel
@pytest.mark.parametrize("rows", [1, 3, 5, 16, 70])
@pytest.mark.parametrize("n,k", [(13, 16), (200, 40)])
def test_kernel_equals_the_dequantised_matmul(rows, n, k):
    # rows: every tile height (1-4 and the 4-row loop), 70 crosses a 64-row block; n:
    # channel tails of the 3- and 4-channel tiles and a split over threads.
    rng = np.random.default_rng(rows * 1000 + n)
    w = random_weight(rng, n, k)
    x = rng.standard_normal((rows, k)).astype(np.float32)
    got = np.asarray(jax.jit(int8_kernel.call)(jnp.asarray(x), w.q, w.scale))
    want = reference(x, w)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


@needs_kernel
def test_kernel_threads_split_a_large_layer_the_same_way():
    # large enough (N K M > 64k) for the work to be shared over XLA's pool
    rng = np.random.default_rng(1)
    w = random_weight(rng, 1000, 256)
    x = rng.standard_normal((16, 256)).astype(np.float32)
    got = np.asarray(int8.int8_matmul(jnp.asarray(x), w))
    want = reference(x, w)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


def test_xla_path_matches_and_is_taken_for_many_rows_and_odd_k(monkeypatch):
    rng = np.random.default_rng(2)
    for rows, k in ((int8.SMALL_ROWS + 1, 16), (3, 20)):  # too many rows; K % 8 != 0
        w = random_weight(rng, 24, k)
        x = rng.standard_normal((rows, k)).astype(np.float32)
        monkeypatch.setattr(int8_kernel, "call", lambda *a: pytest.fail("kernel called"))
        got = np.asarray(int8.int8_matmul(jnp.asarray(x), w))
        np.testing.assert_allclose(got, reference(x, w), rtol=1e-5,
                                   atol=1e-5 * np.abs(reference(x, w)).max())


@pytest.mark.parametrize("name", ["llama_tied", "qwen2"])
def test_int8_generation_stays_close_to_float(name):
    model, cfg = load_hf(tiny_hf(name))
    prompts = [[5, 17, 33, 8, 90], [44, 3, 71, 9, 12, 60, 23, 81, 4], [30, 7, 66]]
    fgen = Generator(model, pad_id=0, eos_ids=[], dtype="float32")
    qgen = Generator(model, pad_id=0, eos_ids=[], dtype="float32", weights="int8")
    assert isinstance(qgen._state["embed"]["embedding"].get_value(), int8.Int8Weight)
    ids = np.array([[0, 0, 5, 17, 33, 8], [44, 3, 71, 9, 12, 60]], np.int32)
    f_logits = np.asarray(fgen._prefill(fgen._state, ids, ids > 0)[0])
    q_logits = np.asarray(qgen._prefill(qgen._state, ids, ids > 0)[0])
    # int8 per channel: a relative error of ~1% of the logits' spread, not more
    assert np.abs(f_logits - q_logits).max() < 0.02 * np.ptp(f_logits)
    f_out = fgen.generate(prompts, max_new_tokens=8)
    q_out = qgen.generate(prompts, max_new_tokens=8)
    assert [len(r) for r in q_out] == [8, 8, 8]
    assert np.mean([a[0] == b[0] for a, b in zip(f_out, q_out, strict=True)]) >= 2 / 3
    with pytest.raises(ValueError, match="weights='int4'"):
        Generator(model, weights="int4")
