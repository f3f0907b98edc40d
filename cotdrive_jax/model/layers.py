"""Building blocks shared by the forecaster's parts.

Every matmul runs in the module's compute dtype (float32 or bfloat16) with float32
accumulation and float32 results; parameters are float32. Elementwise work, norms,
softmax and the LSTM cell state stay float32, so bf16 only speeds up the matmuls.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from cotdrive_jax.model import attention_kernel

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

        # tanh(x) = 2 sigmoid(2x) - 1: one sigmoid over the whole (N, 4h) gate block (the
        # candidate's quarter pre-scaled by 2) and one for the cell. XLA:CPU ran the mixed
        # sigmoid / tanh cell of a forward-only scan as scalar code (measured: the decoder's
        # 25-step, 1152-row forward 49 -> 23 ms); differs from tanh by ~1e-7 absolute.
        scale = np.ones((g4,), np.float32)
        scale[2 * self.n_hidden:3 * self.n_hidden] = 2.0

        def step(carry, g):
            h, c = carry
            if modes is not None:
                g = (g[:, None] + modes[None]).reshape(n * m, g4)
            z = g + jnp.dot(h.astype(self.dtype), wh, preferred_element_type=F32)
            i, f, u, o = jnp.split(jax.nn.sigmoid(z * scale), 4, axis=-1)
            c = f * c + i * (2.0 * u - 1.0)
            h = o * (2.0 * jax.nn.sigmoid(2.0 * c) - 1.0)
            return (h, c), h

        (h, _), hs = jax.lax.scan(step, (zeros, zeros), xs)
        out = tuple(lead) if modes is None else (*lead, m)
        hs = jnp.moveaxis(hs, 0, 1).reshape(*out, t, self.n_hidden)
        return hs, h.reshape(*out, self.n_hidden)

    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.scan(self.wx(x))


def masked_attention(q, k, v, key_mask, dtype):
    """Multi-head attention. q (..., Nq, heads, dh), k/v (..., Nk, heads, dh), key_mask
    (..., Nk) bool -> (..., Nq, heads, dh) float32. Masked keys get weight exactly 0
    (select, not -inf arithmetic); a query whose keys are all masked gets a zero output,
    never NaN.

    Heads move next to the batch axes once ((..., heads, N, dh), kept for the backward
    pass), and the backward pass is written out (`_attention_bwd`) so that each of its
    batched dots has a form XLA:CPU hands to its YNNPACK kernels ([M, K] x [K, N] or
    [M, K] x [N, K] per batch): autodiff's p^T dO contracts the lhs over its row axis,
    which XLA:CPU ran as a generic loop over the 8,192 9x9x8 products of an interaction
    layer. Both transposes (p^T, dL^T: 9x9 blocks) are materialised instead, behind an
    optimization barrier so that XLA does not fold them back into the dots. Measured (one
    interaction layer, batch 64, fp32, one core, fwd+bwd): 57 -> 49 ms.
    tests/test_attention_formulation.py keeps the autodiff formulation as the reference.

    At float32 on a CPU that can build it, attention_kernel (one C++ pass per row and head,
    forward and backward) computes the same instead: this formulation still took ~15 ms
    per interaction layer at batch 128 on one core for ~10 MFLOP of work."""
    if attention_kernel.usable(q.shape, k.shape, dtype):
        return attention_kernel.attention(q, k, v, key_mask)
    return _attention(q, k, v, key_mask, jnp.dtype(dtype))


def _heads_first(x: jax.Array) -> jax.Array:
    return jnp.swapaxes(x, -2, -3)  # (..., N, heads, dh) <-> (..., heads, N, dh)


def _bdot(spec: str, a: jax.Array, b: jax.Array, dtype) -> jax.Array:
    return jnp.einsum(spec, a.astype(dtype), b.astype(dtype), preferred_element_type=F32)


def _attention_probs(qt, kt, key_mask, dtype):
    """qt (..., heads, Nq, dh), kt (..., heads, Nk, dh) -> p (..., heads, Nq, Nk)."""
    scale = 1.0 / math.sqrt(qt.shape[-1])
    logits = _bdot("...qd,...kd->...qk", qt, kt, dtype) * scale
    m = key_mask[..., None, None, :]
    p = jax.nn.softmax(jnp.where(m, logits, -1e30), axis=-1)
    return jnp.where(m, p, 0.0)


def _attention_fwd(q, k, v, key_mask, dtype):
    qt, kt, vt = _heads_first(q), _heads_first(k), _heads_first(v)
    p = _attention_probs(qt, kt, key_mask, dtype)
    out = _heads_first(_bdot("...qk,...kd->...qd", p, vt, dtype))
    return out, (qt, kt, vt, p)


def _attention_bwd(dtype, res, d_out):
    """dL = p * (dP - rowsum(p * dP)) / sqrt(dh) with dP = dO V^T; masked keys have p = 0,
    hence dL = 0 there (as autodiff of the select gives)."""
    qt, kt, vt, p = res
    scale = 1.0 / math.sqrt(qt.shape[-1])
    dot_ = _heads_first(d_out)
    dp = _bdot("...qd,...kd->...qk", dot_, vt, dtype)
    dl = p * (dp - (p * dp).sum(-1, keepdims=True)) * scale
    dl_t, p_t = jax.lax.optimization_barrier((jnp.swapaxes(dl, -1, -2), jnp.swapaxes(p, -1, -2)))
    dq = _bdot("...qk,...kd->...qd", dl, kt, dtype)
    dk = _bdot("...kq,...qd->...kd", dl_t, qt, dtype)
    dv = _bdot("...kq,...qd->...kd", p_t, dot_, dtype)
    return _heads_first(dq), _heads_first(dk), _heads_first(dv), None


@partial(jax.custom_vjp, nondiff_argnums=(4,))
def _attention(q, k, v, key_mask, dtype):
    return _attention_fwd(q, k, v, key_mask, dtype)[0]


_attention.defvjp(_attention_fwd, _attention_bwd)


def single_query_attention(q, k, v, key_mask, dtype):
    """masked_attention for one query per batch row: q (..., heads, dh), k/v (..., Nk,
    heads, dh), key_mask (..., Nk) -> (..., heads, dh). Broadcast products summed over dh
    and Nk (elementwise work of the size of k): a batched dot here would be thousands of
    1 x dh x Nk products. At float32, where it can run, attention_kernel computes it (as
    one query per row)."""
    if attention_kernel.usable(q.shape[:-2] + (1,) + q.shape[-2:], k.shape, dtype):
        return attention_kernel.attention(q[..., None, :, :], k, v, key_mask)[..., 0, :, :]
    scale = 1.0 / math.sqrt(q.shape[-1])
    q, k, v = (x.astype(dtype).astype(F32) for x in (q, k, v))  # dtype's rounding, f32 sums
    logits = (q[..., None, :, :] * k).sum(-1) * scale  # (..., Nk, heads)
    m = key_mask[..., None]
    p = jax.nn.softmax(jnp.where(m, logits, -1e30), axis=-2)
    p = jnp.where(m, p, 0.0).astype(dtype).astype(F32)
    return (p[..., None] * v).sum(-3)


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

    def first_query(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        """The output of token 0 alone, (..., d): what __call__(x, mask)[..., 0, :] gives,
        with keys and values for every token but the query, output projection and their
        gradients for token 0 only."""
        *lead, n, d = x.shape
        w, b = self.qkv.kernel[...], self.qkv.bias[...]
        kv = mm(x, w[:, d:], self.dtype) + b[d:]  # (..., N, 2d)
        q = mm(x[..., 0, :], w[:, :d], self.dtype) + b[:d]  # (..., d)
        k, v = jnp.split(kv, 2, axis=-1)
        heads = (self.heads, d // self.heads)
        o = single_query_attention(q.reshape(*lead, *heads), k.reshape(*lead, n, *heads),
                                   v.reshape(*lead, n, *heads), mask, self.dtype)
        return self.out(o.reshape(*lead, d))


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

    def first_token(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        """__call__(x, mask)[..., 0, :], (..., d), computed for token 0 only (a last layer
        whose other outputs nobody reads: attention's query side, the FFN and the norms run
        on 1/N of the rows)."""
        y = self.norm1(x[..., 0, :] + self.attn.first_query(x, mask))
        return self.norm2(y + self.ffn(y))
