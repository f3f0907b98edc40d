"""Building blocks shared by the forecaster's parts.

Every matmul runs in the module's compute dtype (float32 or bfloat16) with float32
accumulation and float32 results; parameters are float32. Elementwise work, norms,
softmax and the LSTM cell state stay float32, so bf16 only speeds up the matmuls.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
F32 = jnp.float32


def mm(x: jax.Array, w: jax.Array, dtype) -> jax.Array:
    """x @ w over the last axis of x, in `dtype`, accumulated and returned in float32.

    x is flattened to 2-D first: XLA:CPU lowers a dot whose lhs has several free axes,
    and above all its weight gradient (a contraction over all of them), to a slow generic
    loop; the same dot on (N, d) is one GEMM (measured: a (64, 16, 9, 64) @ (64, 192)
    fwd+bwd 23.7 ms 4-D vs 8.3 ms 2-D)."""
    lead = x.shape[:-1]
    y = jnp.dot(x.reshape(-1, x.shape[-1]).astype(dtype), w.astype(dtype),
                preferred_element_type=F32)
    return y.reshape(*lead, w.shape[-1])


def elu(x: jax.Array) -> jax.Array:
    """ELU (alpha 1) as exp(min(x, 0)) - 1 below zero: XLA:CPU vectorises exp but not
    expm1 (jax.nn.elu), which made the ELUs ~2x slower (measured: a (9216, 128) ELU
    fwd+bwd 1.66 -> 0.79 ms). Differs from expm1 by <= 9e-8 absolute."""
    return jnp.where(x > 0, x, jnp.exp(jnp.minimum(x, 0.0)) - 1.0)


def fan_in_uniform(key, shape, dtype=F32):
    """Variance 1/fan_in (fan_in = prod(shape[:-1])), uniform on +-sqrt(3/fan_in) as torch's
    Linear does."""
    fan_in = max(1, math.prod(shape[:-1]))
    return uniform_init(math.sqrt(1.0 / fan_in))(key, shape, dtype)


def uniform_init(stddev: float):
    """Zero-mean uniform with the given standard deviation.

    With a concrete key (an eager constructor) the numbers come from NumPy seeded by the
    key's bits: eager JAX would compile one RNG program per parameter shape (~0.1-0.4 s
    each here, tens of seconds per model). Under a trace (nnx.vmap over the ensemble
    constructor, jit, eval_shape) they come from jax.random. The same key gives the same
    parameters on the same path; an eager and a jitted constructor give different ones."""
    bound = stddev * math.sqrt(3.0)

    def init(key, shape, dtype=F32):
        if isinstance(key, jax.core.Tracer):
            return jax.random.uniform(key, shape, dtype, -bound, bound)
        seed = np.asarray(jax.random.key_data(key)).ravel().tolist()
        draw = np.random.default_rng(seed).uniform(-bound, bound, shape)
        return jnp.asarray(draw.astype(np.dtype(dtype)))

    return init


class Dense(nnx.Module):
    def __init__(self, n_in: int, n_out: int, *, dtype, rngs: nnx.Rngs, use_bias: bool = True,
                 init=None, bias=None):
        init = init or fan_in_uniform
        self.kernel = nnx.Param(init(rngs.params(), (n_in, n_out), F32))
        if bias is not None:
            self.bias = nnx.Param(jnp.asarray(bias, F32))
        else:
            self.bias = nnx.Param(jnp.zeros((n_out,), F32)) if use_bias else None
        self.dtype = jnp.dtype(dtype)

    def __call__(self, x: jax.Array) -> jax.Array:
        y = mm(x, self.kernel[...], self.dtype)
        return y if self.bias is None else y + self.bias[...]


class MLP(nnx.Module):
    """Dense layers of `sizes` (sizes[0] = input width) with ELU between them."""

    def __init__(self, sizes, *, dtype, rngs: nnx.Rngs, final_act: bool = False):
        self.layers = nnx.List([Dense(a, b, dtype=dtype, rngs=rngs)
                                for a, b in zip(sizes[:-1], sizes[1:], strict=True)])
        self.final_act = final_act

    def __call__(self, x: jax.Array) -> jax.Array:
        n = len(self.layers)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < n - 1 or self.final_act:
                x = elu(x)
        return x


class LSTM(nnx.Module):
    """One-layer LSTM (gate order i, f, g, o; forget bias 1) run with `lax.scan`.

    The input projection of every step is one matmul before the scan; the scan carries
    only h @ W_h. `scan(gates)` takes precomputed input gates (..., T, 4h), so callers can
    add per-mode terms without re-projecting shared inputs. Returns (all h (..., T, h),
    last h (..., h)).
    """

    def __init__(self, n_in: int, n_hidden: int, *, dtype, rngs: nnx.Rngs):
        bias = jnp.zeros((4 * n_hidden,), F32).at[n_hidden:2 * n_hidden].set(1.0)
        self.wx = Dense(n_in, 4 * n_hidden, dtype=dtype, rngs=rngs, bias=bias)
        self.wh = Dense(n_hidden, 4 * n_hidden, dtype=dtype, rngs=rngs, use_bias=False,
                        init=fan_in_uniform)
        self.n_hidden = n_hidden
        self.dtype = jnp.dtype(dtype)

    def scan(self, gates: jax.Array, modes: jax.Array | None = None
             ) -> tuple[jax.Array, jax.Array]:
        """gates (..., T, 4h) -> (all h (..., T, h), last h (..., h)).

        With `modes` (M, 4h) every row runs once per mode on gates + modes[m], giving
        (..., M, T, h) and (..., M, h): the sum is formed inside the step, so the M-fold
        gates are never materialised (nor their gradient) in memory."""
        wh = self.wh.kernel[...].astype(self.dtype)
        *lead, t, g4 = gates.shape
        # Leading axes folded into one batch axis: the per-step h @ W_h is then a 2-D GEMM
        # (see mm), and its weight gradient one GEMM per step rather than a generic loop.
        xs = jnp.moveaxis(gates.reshape(-1, t, g4), 1, 0)  # time-major (T, N, 4h)
        n, m = xs.shape[1], 1 if modes is None else modes.shape[0]
        zeros = jnp.zeros((n * m, self.n_hidden), F32)

        def step(carry, g):
            h, c = carry
            if modes is not None:
                g = (g[:, None] + modes[None]).reshape(n * m, g4)
            z = g + jnp.dot(h.astype(self.dtype), wh, preferred_element_type=F32)
            i, f, u, o = jnp.split(z, 4, axis=-1)
            c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(u)
            h = jax.nn.sigmoid(o) * jnp.tanh(c)
            return (h, c), h

        (h, _), hs = jax.lax.scan(step, (zeros, zeros), xs)
        out = tuple(lead) if modes is None else (*lead, m)
        hs = jnp.moveaxis(hs, 0, 1).reshape(*out, t, self.n_hidden)
        return hs, h.reshape(*out, self.n_hidden)

    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.scan(self.wx(x))


def masked_attention(q, k, v, key_mask, dtype):
    """Multi-head attention. q (..., Nq, heads, dh), k/v (..., Nk, heads, dh), key_mask
    (..., Nk) bool. Masked keys get weight exactly 0 (select, not -inf arithmetic); a query
    whose keys are all masked gets a zero output, never NaN."""
    scale = 1.0 / math.sqrt(q.shape[-1])
    logits = jnp.einsum("...qhd,...khd->...hqk", q.astype(dtype), k.astype(dtype),
                        preferred_element_type=F32) * scale
    m = key_mask[..., None, None, :]
    p = jax.nn.softmax(jnp.where(m, logits, -1e30), axis=-1)
    p = jnp.where(m, p, 0.0)
    return jnp.einsum("...hqk,...khd->...qhd", p.astype(dtype), v.astype(dtype),
                      preferred_element_type=F32)


class SelfAttention(nnx.Module):
    """Masked multi-head self-attention over axis -2 of x (..., N, d)."""

    def __init__(self, d: int, heads: int, *, dtype, rngs: nnx.Rngs):
        self.qkv = Dense(d, 3 * d, dtype=dtype, rngs=rngs)
        self.out = Dense(d, d, dtype=dtype, rngs=rngs)
        self.heads = heads
        self.dtype = jnp.dtype(dtype)

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        *lead, n, d = x.shape
        q, k, v = jnp.split(self.qkv(x), 3, axis=-1)
        shape = (*lead, n, self.heads, d // self.heads)
        o = masked_attention(q.reshape(shape), k.reshape(shape), v.reshape(shape), mask,
                             self.dtype)
        return self.out(o.reshape(*lead, n, d))


class TransformerLayer(nnx.Module):
    """Post-LN layer: x = LN(x + MHA(x)); x = LN(x + FFN(x)), masked over axis -2."""

    def __init__(self, d: int, heads: int, ffn: int, *, dtype, rngs: nnx.Rngs):
        self.attn = SelfAttention(d, heads, dtype=dtype, rngs=rngs)
        self.norm1 = nnx.LayerNorm(d, rngs=rngs)
        self.ffn = MLP((d, ffn, d), dtype=dtype, rngs=rngs)
        self.norm2 = nnx.LayerNorm(d, rngs=rngs)

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        x = self.norm1(x + self.attn(x, mask))
        return self.norm2(x + self.ffn(x))
