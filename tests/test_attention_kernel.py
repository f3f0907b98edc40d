"""model/attention_kernel.py (small_attention.cc) against the XLA formulation it replaces
at float32: outputs and gradients within 1e-5 on both of its paths (8 heads in lanes, any
other head count), masks with rows whose keys are all padding, under vmap; and where
layers.masked_attention takes it and where not (tests/test_native.py: how it is turned
off, its build cache)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cotdrive_jax.model import attention_kernel, layers

F32 = jnp.float32
TOL = 1e-5
needs_kernel = pytest.mark.skipif(
    attention_kernel.KERNEL.unavailable_reason() is not None,
    reason=f"attention kernel: {attention_kernel.KERNEL.unavailable_reason()}")


def xla(q, k, v, mask):
    return layers._attention(q, k, v, mask, jnp.dtype(F32))


def inputs(rng, lead, nq, nk, heads, dh):
    q = jnp.asarray(rng.normal(size=(*lead, nq, heads, dh)), F32)
    k, v = (jnp.asarray(rng.normal(size=(*lead, nk, heads, dh)), F32) for _ in range(2))
    mask = rng.random((*lead, nk)) > 0.3
    mask.reshape(-1, nk)[0] = False  # a row with every key padding
    mask.reshape(-1, nk)[-1] = True
    return q, k, v, jnp.asarray(mask)


def out_and_grads(fn, q, k, v, mask, g):
    def loss(q, k, v):
        return jnp.sum(fn(q, k, v, mask) * g)

    return fn(q, k, v, mask), jax.grad(loss, argnums=(0, 1, 2))(q, k, v)


def max_diff(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


@needs_kernel
@pytest.mark.parametrize("lead,nq,nk,heads,dh", [
    ((4, 3), 9, 9, 8, 8),   # the interaction encoder's shape (heads in lanes)
    ((5,), 1, 9, 8, 8),     # first_query: one query per row
    ((6,), 16, 16, 8, 16),  # cross-modal-like, wider heads
    ((3,), 4, 33, 4, 8),    # another head count (the generic path), keys past 32
    ((7,), 5, 1, 2, 8),     # a single key
])
def test_kernel_equals_xla_formulation(lead, nq, nk, heads, dh):
    rng = np.random.default_rng(nk * 100 + heads)
    q, k, v, mask = inputs(rng, lead, nq, nk, heads, dh)
    g = jnp.asarray(rng.normal(size=q.shape), F32)
    assert attention_kernel.usable(q.shape, k.shape, F32)
    got = jax.jit(lambda *a: out_and_grads(attention_kernel.attention, *a))(q, k, v, mask, g)
    want = jax.jit(lambda *a: out_and_grads(xla, *a))(q, k, v, mask, g)
    assert max_diff(got, want) < TOL
    out, (dq, dk, dv) = got
    first = (0,) * len(lead)
    assert float(np.abs(np.asarray(out[first])).max()) == 0.0  # no valid key -> zeros
    assert float(np.abs(np.asarray(dq[first])).max()) == 0.0
    masked = ~np.asarray(mask)
    assert float(np.abs(np.asarray(dv)[masked]).max(initial=0.0)) == 0.0  # p = 0 there


@needs_kernel
def test_kernel_under_vmap_and_jit():
    """The ensemble's members run vmapped: the kernel folds vmap's axis into its rows."""
    rng = np.random.default_rng(7)
    q, k, v, _ = inputs(rng, (3, 4), 9, 9, 8, 8)
    mask = jnp.asarray(rng.random((4, 9)) > 0.3)  # shared by the vmapped members

    def run(fn):
        def f(q, k, v):
            return jax.vmap(lambda q, k, v: fn(q, k, v, mask))(q, k, v)

        return jax.jit(lambda q, k, v: (f(q, k, v), jax.grad(
            lambda *a: jnp.sum(jnp.cos(f(*a))), argnums=(0, 1, 2))(q, k, v)))(q, k, v)

    assert max_diff(run(attention_kernel.attention), run(xla)) < TOL


def test_dispatch_float32_only_and_fitting_shapes(monkeypatch):
    rng = np.random.default_rng(8)
    q, k, v, mask = inputs(rng, (2,), 9, 9, 8, 8)
    assert attention_kernel.fits(q.shape, k.shape, F32)
    assert not attention_kernel.fits(q.shape, k.shape, jnp.bfloat16)  # bf16 keeps XLA's
    assert not attention_kernel.fits((2, 9, 8, 4), (2, 9, 8, 4), F32)  # head width 4
    assert not attention_kernel.fits((2, 9, 8, 8), (2, 65, 8, 8), F32)  # too many keys
    assert not attention_kernel.fits((2, 9, 8, 8), (3, 9, 8, 8), F32)  # other leading axes
    calls = []
    monkeypatch.setattr(attention_kernel, "attention",
                        lambda *a: calls.append(1) or xla(*a))
    monkeypatch.setattr(attention_kernel, "usable", lambda *a: True)
    layers.masked_attention(q, k, v, mask, F32)
    layers.single_query_attention(q[:, 0], k, v, mask, F32)
    assert len(calls) == 2
    monkeypatch.setattr(attention_kernel, "usable", lambda *a: False)  # unavailable: XLA's
    out = layers.masked_attention(q, k, v, mask, F32)
    assert len(calls) == 2
    assert max_diff(out, xla(q, k, v, mask)) == 0.0
