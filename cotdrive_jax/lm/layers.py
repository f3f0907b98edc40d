"""Pieces shared by the decoder families: dense/norm/embedding layers, RoPE, attention with
an optional KV cache, masks from padding, and the `CausalLM` skeleton.

Precision: parameters are float32 masters. Matmuls run in the compute dtype (float32 or
bfloat16) and accumulate in float32; the residual stream, norms, RoPE, softmax and logits
stay float32. Attention keys/values are kept (and cached) in the compute dtype. A kernel or
embedding may hold an int8.Int8Weight instead (Generator(weights="int8")): its matmuls
then go through int8.int8_matmul.

Parameter names (our nnx paths) are the same in every family where the role is the same:
`embed.embedding`, `layers.i.{attn_norm,mlp_norm}.{scale,bias}`, `layers.i.attn.qkv`
(query, key and value fused into one (hidden, (heads + 2 kv_heads) head_dim) kernel: one
matmul instead of three), `layers.i.attn.o`, `norm`, `lm_head`; kernels are (in, out),
the transpose of torch's. hf_keys.py maps them to transformers' names.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
from flax import nnx

from cotdrive_jax.lm.cache import KVCache, as_dtype, check_room
from cotdrive_jax.lm.config import LMConfig
from cotdrive_jax.lm.int8 import Int8Weight, int8_matmul

MASK_BIAS = -1e9  # additive bias of masked keys: exp() underflows to exactly 0
INIT = nnx.initializers.normal(0.02)


def activation(name: str):
    if name == "silu":
        return jax.nn.silu
    if name in ("gelu_new", "gelu_pytorch_tanh"):
        return partial(jax.nn.gelu, approximate=True)
    if name == "gelu":
        return partial(jax.nn.gelu, approximate=False)
    if name == "relu":
        return jax.nn.relu
    raise ValueError(f"activation {name!r} not supported")


class Linear(nnx.Module):
    """y = x W (+ b), W (in, out); the matmul runs in `dtype` and accumulates in float32."""

    def __init__(self, n_in: int, n_out: int, *, bias: bool, rngs: nnx.Rngs):
        self.kernel = nnx.Param(INIT(rngs.params(), (n_in, n_out), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((n_out,), jnp.float32)) if bias else None

    def __call__(self, x: jax.Array, dtype) -> jax.Array:
        w = self.kernel.get_value()
        if isinstance(w, Int8Weight):  # quantised by int8.quantize_state (Generator)
            y = int8_matmul(x, w, dtype)
        else:
            y = jnp.dot(x.astype(dtype), w.astype(dtype), preferred_element_type=jnp.float32)
        return y if self.bias is None else y + self.bias[...].astype(jnp.float32)


class RMSNorm(nnx.Module):
    def __init__(self, dim: int, eps: float):
        self.scale = nnx.Param(jnp.ones((dim,), jnp.float32))
        self.eps = eps

    def __call__(self, x: jax.Array) -> jax.Array:
        x = x.astype(jnp.float32)
        x = x * jax.lax.rsqrt(jnp.mean(x * x, axis=-1, keepdims=True) + self.eps)
        return x * self.scale[...].astype(jnp.float32)


class LayerNorm(nnx.Module):
    def __init__(self, dim: int, eps: float):
        self.scale = nnx.Param(jnp.ones((dim,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((dim,), jnp.float32))
        self.eps = eps

    def __call__(self, x: jax.Array) -> jax.Array:
        x = x.astype(jnp.float32)
        mean = jnp.mean(x, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
        y = (x - mean) * jax.lax.rsqrt(var + self.eps)
        return y * self.scale[...].astype(jnp.float32) + self.bias[...].astype(jnp.float32)


class Embed(nnx.Module):
    def __init__(self, n: int, dim: int, *, rngs: nnx.Rngs):
        self.embedding = nnx.Param(INIT(rngs.params(), (n, dim), jnp.float32))

    def __call__(self, ids: jax.Array) -> jax.Array:
        table = self.embedding.get_value()
        if isinstance(table, Int8Weight):
            rows = jnp.take(table.q, ids, axis=0, mode="clip").astype(jnp.float32)
            return rows * jnp.take(table.scale, ids, axis=0, mode="clip")[..., None]
        return jnp.take(table, ids, axis=0, mode="clip").astype(jnp.float32)

    def attend(self, x: jax.Array, dtype) -> jax.Array:
        """Tied output head: x E^T."""
        if isinstance(self.embedding.get_value(), Int8Weight):
            return int8_matmul(x, self.embedding.get_value(), dtype)
        return jnp.einsum("...d,vd->...v", x.astype(dtype), self.embedding[...].astype(dtype),
                          preferred_element_type=jnp.float32)


# --------------------------------------------------------------------------- context
@dataclass
class Context:
    """Per-call quantities every layer shares (built once per forward pass)."""

    positions: jax.Array  # (B, L) int32
    key_valid: jax.Array  # (B, T) bool: the keys this call may attend to (padding excluded)
    index: jax.Array | int  # first slot written by this call (0 without a cache)
    cos: jax.Array | None  # (B, L, rotary_dim) float32
    sin: jax.Array | None
    _biases: dict

    def bias(self, window: int | None) -> jax.Array:
        """(B, 1, L, T) additive bias: padding, causality and an optional sliding window
        (key slot k visible from query slot q when q - window < k <= q, as transformers)."""
        if window not in self._biases:
            length, total = self.positions.shape[1], self.key_valid.shape[1]
            q = self.index + jnp.arange(length)[:, None]
            k = jnp.arange(total)[None, :]
            allowed = k <= q
            if window is not None:
                allowed &= k > q - window
            allowed = allowed[None] & self.key_valid[:, None, :]
            self._biases[window] = jnp.where(allowed, 0.0, MASK_BIAS)[:, None].astype(
                jnp.float32)
        return self._biases[window]


def rope_cos_sin(positions: jax.Array, cfg: LMConfig):
    """cos/sin (B, L, rotary_dim) of transformers' rotate-half RoPE, float32."""
    dim = cfg.rotary_dim
    inv_freq = 1.0 / (cfg.rope_theta ** (jnp.arange(0, dim, 2, dtype=jnp.float32) / dim))
    inv_freq = inv_freq / cfg.rope_linear_factor
    freqs = positions.astype(jnp.float32)[..., None] * inv_freq
    emb = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(emb), jnp.sin(emb)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x (B, H, L, D) float32; rotates the first cos.shape[-1] dims (partial rotary)."""
    rot = cos.shape[-1]
    xr, rest = x[..., :rot], x[..., rot:]
    x1, x2 = xr[..., : rot // 2], xr[..., rot // 2:]
    rotated = jnp.concatenate([-x2, x1], axis=-1)
    out = xr * cos[:, None] + rotated * sin[:, None]
    return out if rest.shape[-1] == 0 else jnp.concatenate([out, rest], axis=-1)


def make_context(cfg: LMConfig, input_ids, attention_mask, positions, cache: KVCache | None):
    b, length = input_ids.shape
    mask = (jnp.ones((b, length), bool) if attention_mask is None
            else jnp.asarray(attention_mask).astype(bool))
    if cache is None:
        index, key_valid, offset = 0, mask, 0
    else:
        index = cache.index
        key_valid = jax.lax.dynamic_update_slice(cache.mask, mask, (0, index))
        offset = jnp.sum(cache.mask, axis=-1, dtype=jnp.int32)[:, None]
    if positions is None:
        positions = offset + jnp.cumsum(mask, axis=-1, dtype=jnp.int32) - 1
        positions = jnp.maximum(positions, 0)
    positions = jnp.asarray(positions, jnp.int32)
    cos = sin = None
    if cfg.rotary_dim:
        cos, sin = rope_cos_sin(positions, cfg)
    return Context(positions, key_valid, index, cos, sin, {})


class Attention(nnx.Module):
    """Multi-head attention with grouped key/value heads, optional RoPE and window."""

    def __init__(self, cfg: LMConfig, window: int | None, *, rngs: nnx.Rngs):
        self.num_heads, self.num_kv_heads, self.head_dim = (cfg.num_heads, cfg.num_kv_heads,
                                                            cfg.head_dim)
        width = (cfg.num_heads + 2 * cfg.num_kv_heads) * cfg.head_dim
        self.qkv = Linear(cfg.hidden_size, width, bias=cfg.qkv_bias, rngs=rngs)
        self.o = Linear(cfg.num_heads * cfg.head_dim, cfg.hidden_size, bias=cfg.out_bias,
                        rngs=rngs)
        # GPT-Neo does not scale its attention scores by 1/sqrt(head_dim).
        self.scale = 1.0 if cfg.model_type == "gpt_neo" else cfg.head_dim ** -0.5
        self.window = window

    def __call__(self, x, ctx: Context, kv: tuple[jax.Array, jax.Array] | None, dtype):
        b, length, _ = x.shape
        nq, nkv, d = self.num_heads, self.num_kv_heads, self.head_dim
        qkv = self.qkv(x, dtype)
        q = qkv[..., : nq * d].reshape(b, length, nq, d).transpose(0, 2, 1, 3)
        k = qkv[..., nq * d: (nq + nkv) * d].reshape(b, length, nkv, d).transpose(0, 2, 1, 3)
        v = qkv[..., (nq + nkv) * d:].reshape(b, length, nkv, d).transpose(0, 2, 1, 3)
        if ctx.cos is not None:
            q, k = apply_rope(q, ctx.cos, ctx.sin), apply_rope(k, ctx.cos, ctx.sin)
        if kv is None:
            keys, values = k.astype(dtype), v.astype(dtype)
        else:
            start = (0, 0, ctx.index, 0)
            keys = jax.lax.dynamic_update_slice(kv[0], k.astype(kv[0].dtype), start)
            values = jax.lax.dynamic_update_slice(kv[1], v.astype(kv[1].dtype), start)
        g = nq // nkv
        qg = (q * self.scale).astype(dtype).reshape(b, nkv, g, length, d)
        scores = jnp.einsum("bkgqd,bktd->bkgqt", qg, keys.astype(dtype),
                            preferred_element_type=jnp.float32)
        scores = scores + ctx.bias(self.window)[:, :, None]
        probs = jax.nn.softmax(scores, axis=-1)
        out = jnp.einsum("bkgqt,bktd->bkgqd", probs.astype(dtype), values.astype(dtype),
                         preferred_element_type=jnp.float32)
        out = out.reshape(b, nq, length, d).transpose(0, 2, 1, 3).reshape(b, length, nq * d)
        return self.o(out, dtype), (keys, values)


# ------------------------------------------------------------------------- skeleton
class CausalLM(nnx.Module):
    """A decoder: embeddings -> layers -> final norm -> output head.

    `model(ids, attention_mask=..., positions=..., cache=...)` gives float32 logits
    (B, L, V), or (logits, new cache) with a cache (the L tokens are written from its
    index; more than it has room for is a CacheOverflowError, see cache.py).
    attention_mask (B, L): True = real token, padding anywhere; positions default to
    cumsum(mask) - 1 (continued from the cache's valid tokens). Causal masking always.
    `dtype` overrides the compute dtype the model was built with (float32 or bfloat16).
    Families implement `embed_inputs(ids, ctx)`, `layers` (each `layer(x, ctx, kv,
    dtype) -> (x, kv)`), `norm` and `output_head(h, dtype)`.
    """

    config: LMConfig
    compute_dtype: str

    def __call__(self, input_ids, *, attention_mask=None, positions=None, cache=None,
                 dtype=None):
        h, new_cache = self.hidden_states(input_ids, attention_mask=attention_mask,
                                          positions=positions, cache=cache, dtype=dtype)
        logits = self.logits(h, dtype=dtype)
        return logits if cache is None else (logits, new_cache)

    def hidden_states(self, input_ids, *, attention_mask=None, positions=None, cache=None,
                      dtype=None):
        """Final-norm hidden states (B, L, hidden) float32 and the new cache (or None)."""
        dt = as_dtype(dtype or self.compute_dtype)
        input_ids = jnp.asarray(input_ids, jnp.int32)
        if cache is not None:
            check_room(cache, input_ids.shape[1])  # a clamped write would pass silently
        ctx = make_context(self.config, input_ids, attention_mask, positions, cache)
        x = self.embed_inputs(input_ids, ctx)
        keys, values = [], []
        for i, layer in enumerate(self.layers):
            kv = None if cache is None else (cache.keys[i], cache.values[i])
            x, (k, v) = layer(x, ctx, kv, dt)
            keys.append(k)
            values.append(v)
        x = self.norm(x)
        if cache is None:
            return x, None
        return x, KVCache(keys=tuple(keys), values=tuple(values), mask=ctx.key_valid,
                          index=cache.index + input_ids.shape[1])

    def logits(self, h, *, dtype=None):
        """float32 logits (..., V) of final hidden states h (..., hidden)."""
        return self.output_head(h, as_dtype(dtype or self.compute_dtype))

    # Every family has self.embed and self.lm_head (None when tied to the embeddings).
    def embed_inputs(self, ids, ctx):
        """Token embeddings; a family with learned positions (GPT-Neo) adds them."""
        return self.embed(ids)

    def output_head(self, h, dtype):
        return self.embed.attend(h, dtype) if self.lm_head is None else self.lm_head(h, dtype)
