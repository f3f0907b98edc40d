"""Int8 weight-only student: per-output-channel int8 matrices, float activations.

    state = quantize_state(state)      # every kernel and embedding -> Int8Weight
    y = int8_matmul(x, w, dtype)       # (..., K) x Int8Weight(N, K) -> (..., N) float32

Quantisation: symmetric, one float32 scale per output channel (absmax / 127), so
w ~= q * scale[:, None] with q in [-127, 127]; the tied embedding is quantised per vocab
row (its output channel as the head, its row as a lookup). Norms, biases, RoPE, softmax,
the KV cache and the logits stay as in the float model; only the bytes of the matrices
shrink (4x against float32), which is what bounds decoding: each step reads every weight
once for 1-16 rows.

Where the matmul runs:
- up to SMALL_ROWS rows (decode steps, short prefills) on the CPU: the AVX2 kernel
  int8_matmul.cc through XLA's FFI (int8_kernel.py builds it once), which widens int8 to
  float32 in registers. XLA:CPU itself has no fast path for it: its int8 and bf16
  (1, K) x (K, N) dots are scalar loops, and a converted weight is materialised in
  float32 before each dot.
- more rows, or no kernel (no compiler, a CPU without AVX2/FMA, a GPU): q is converted
  to the compute dtype behind an optimization barrier, then an ordinary XLA dot, the
  scale applied to its result (the same numbers: the scale is per output channel). The
  barrier keeps XLA from fusing the convert into the dot, which XLA:CPU would run as a
  generic loop instead of its GEMM (measured: 3x slower than float32 at 128 rows).
"""

from __future__ import annotations

import logging

import jax
import jax.numpy as jnp
from flax import nnx, struct

from cotdrive_jax.lm import int8_kernel

log = logging.getLogger(__name__)

# At most this many rows go to the kernel (decode steps: 1-16 rows; short prefills). More
# rows are compute-bound, where XLA's float32 GEMM (~140 GFLOP/s here) beats the kernel's
# ~100 and the one dequantisation per call is cheap (measured, SmolLM2 prefill: 1 x 128
# tokens 0.45 s kernel vs 0.59 float32; 16 x 128 tokens 7.4 s kernel vs 3.1 float32).
SMALL_ROWS = 256
QMAX = 127.0


@struct.dataclass
class Int8Weight:
    """A matrix as int8 rows: w[n, k] ~= q[n, k] * scale[n]. q (N, K) int8, scale (N,) f32
    (N output channels, K inputs: the transpose of a Linear kernel's (in, out) layout)."""

    q: jax.Array
    scale: jax.Array

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.q.shape)

    def dequantize(self, dtype=jnp.float32) -> jax.Array:
        """(N, K) in `dtype`."""
        return (self.q.astype(jnp.float32) * self.scale[:, None]).astype(dtype)


def quantize_rows(w: jax.Array) -> Int8Weight:
    """w (N, K) float -> Int8Weight, one scale per row (absmax / 127; an all-zero row
    gets scale 1 and zeros)."""
    w = jnp.asarray(w, jnp.float32)
    amax = jnp.max(jnp.abs(w), axis=1)
    scale = jnp.where(amax > 0, amax / QMAX, 1.0)
    q = jnp.clip(jnp.round(w / scale[:, None]), -QMAX, QMAX).astype(jnp.int8)
    return Int8Weight(q=q, scale=scale.astype(jnp.float32))


def quantize_state(state: nnx.State) -> nnx.State:
    """`state` with every Linear kernel (in, out) and embedding table (vocab, dim) as an
    Int8Weight (kernels transposed to (out, in)); everything else unchanged."""

    def convert(path, var):
        value = var.get_value()
        name = str(path[-1]) if path else ""
        if getattr(value, "ndim", 0) != 2 or name not in ("kernel", "embedding"):
            return var
        rows = value.T if name == "kernel" else value
        return var.replace(quantize_rows(rows))

    return nnx.map_state(convert, state)


def int8_matmul(x: jax.Array, w: Int8Weight, dtype=jnp.float32) -> jax.Array:
    """x (..., K) @ w^T -> (..., N) float32. `dtype` is the compute dtype of the XLA path
    (the kernel computes in float32, accumulating in float32, either way)."""
    n, k = w.shape
    lead = x.shape[:-1]
    rows = 1
    for d in lead:
        rows *= d
    x2 = x.reshape(rows, k)  # 2-D: XLA:CPU runs a dot with several free lhs axes as a loop
    if rows <= SMALL_ROWS and k % 8 == 0 and int8_kernel.available():
        return int8_kernel.call(x2.astype(jnp.float32), w.q, w.scale).reshape(*lead, n)
    weights = jax.lax.optimization_barrier(w.q.astype(dtype))
    y = jax.lax.dot_general(x2.astype(dtype), weights, (((1,), (1,)), ((), ())),
                            preferred_element_type=jnp.float32)
    return (y * w.scale).reshape(*lead, n)
