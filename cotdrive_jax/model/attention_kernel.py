"""Masked attention over a few tokens, forward and backward, as one CPU kernel per pass
(small_attention.cc; built and loaded by cotdrive_jax/native.py, called via FFI).

    if usable(q, k, dtype):                  # float32, D % 8 == 0, <= 64 keys, kernel here
        out = attention(q, k, v, key_mask)   # = layers.masked_attention's XLA formulation

Why: the forecaster's attention runs over 9 agents (interaction encoder) or a few text
tokens (cross-modal) with heads of 8 channels. XLA:CPU turns each of its dots into
thousands of tiny batched GEMMs and its softmax into a reduction over a minor axis of 9:
~15 ms per interaction layer at batch 128 on one core for ~10 MFLOP of work. The kernel
does one pass per (row, head) in registers. Gradients: `jax.custom_vjp`, the backward
kernel reusing the forward's softmax weights.

Used where it can run: JAX's default backend is the CPU, the CPU reports AVX2 and FMA, a
C++ compiler built the kernel, `COTDRIVE_ATTENTION_KERNEL` is not 0, and the compute dtype
is float32 (bf16 compute keeps XLA's formulation, whose rounding it defines). Otherwise
layers.masked_attention takes the XLA formulation; the reason is logged once.
tests/test_attention_kernel.py compares both, values and gradients.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cotdrive_jax.native import NativeKernel

SOURCE = Path(__file__).with_name("small_attention.cc")
FWD, BWD = "cotdrive_small_attention_fwd", "cotdrive_small_attention_bwd"
ENV_SWITCH = "COTDRIVE_ATTENTION_KERNEL"
KERNEL = NativeKernel(SOURCE, {FWD: "CotdriveSmallAttentionFwd",
                               BWD: "CotdriveSmallAttentionBwd"},
                      switch=ENV_SWITCH, what="forecaster attention")
MAX_KEYS, MAX_DIM = 64, 64  # small_attention.cc's MAX_KEYS and its per-head width limit


def fits(q_shape, k_shape, dtype) -> bool:
    """Whether the kernel computes this attention: float32, head width a multiple of 8 (at
    most 64), at most 64 keys, the same leading axes and heads for queries and keys."""
    dh = q_shape[-1]
    return (jnp.dtype(dtype) == jnp.float32 and dh % 8 == 0 and dh <= MAX_DIM
            and len(q_shape) == len(k_shape) and k_shape[-3] <= MAX_KEYS
            and tuple(q_shape[:-3]) == tuple(k_shape[:-3]) and q_shape[-2:] == k_shape[-2:])


def usable(q_shape, k_shape, dtype) -> bool:
    return fits(q_shape, k_shape, dtype) and KERNEL.available()


def _rows(x: jax.Array) -> jax.Array:
    """(..., N, heads, dh) -> (R, N, heads, dh) float32, leading axes folded."""
    return x.reshape(-1, *x.shape[-3:]).astype(jnp.float32)


def _forward(q, k, v, key_mask):
    if not KERNEL.available():  # registers the FFI targets (once); callers check usable()
        raise RuntimeError(f"the attention kernel is unavailable: {KERNEL.unavailable_reason()}")
    lead, (nq, h, d), nk = q.shape[:-3], q.shape[-3:], k.shape[-3]
    q2, k2, v2 = _rows(q), _rows(k), _rows(v)
    m2 = jnp.broadcast_to(key_mask.astype(bool), (*lead, nk)).reshape(-1, nk)
    r = q2.shape[0]
    # p: the softmax weights for the backward pass, in the kernel's own layout
    out, p = jax.ffi.ffi_call(
        FWD, (jax.ShapeDtypeStruct(q2.shape, jnp.float32),
              jax.ShapeDtypeStruct((r, h, nq, nk), jnp.float32)),
        vmap_method="broadcast_all")(q2, k2, v2, m2)
    return out.reshape(*lead, nq, h, d), (q2, k2, v2, p)


@jax.custom_vjp
def attention(q, k, v, key_mask):
    """q (..., Nq, heads, dh), k/v (..., Nk, heads, dh), key_mask (..., Nk) bool ->
    (..., Nq, heads, dh) float32; masked keys weigh exactly 0, a query with no valid key
    gets zeros (layers.masked_attention's contract)."""
    return _forward(q, k, v, key_mask)[0]


def _fwd(q, k, v, key_mask):
    out, res = _forward(q, k, v, key_mask)
    return out, (res, key_mask)


def _bwd(saved, d_out):
    (q2, k2, v2, p), key_mask = saved
    q_shape, k_shape = d_out.shape, (*d_out.shape[:-3], *k2.shape[1:])
    dq, dk, dv = jax.ffi.ffi_call(
        BWD, (jax.ShapeDtypeStruct(q2.shape, jnp.float32),
              jax.ShapeDtypeStruct(k2.shape, jnp.float32),
              jax.ShapeDtypeStruct(v2.shape, jnp.float32)),
        vmap_method="broadcast_all")(q2, k2, v2, p, _rows(d_out))
    mask_ct = np.zeros(key_mask.shape, jax.dtypes.float0)  # a bool input's cotangent
    return dq.reshape(q_shape), dk.reshape(k_shape), dv.reshape(k_shape), mask_ct


attention.defvjp(_fwd, _bwd)
