"""Static-length KV cache for the decoders.

    cache = init_cache(cfg, batch=16, length=512, dtype="bfloat16")
    logits, cache = model(ids, attention_mask=mask, cache=cache)   # writes ids' k/v

A cache holds, per layer, keys and values (B, kv_heads, T, head_dim) for T slots, the
validity of each slot (B, T) and `index`, the next slot to write (one scalar for the whole
batch: generation left-pads prompts so every row writes the same slot). A call with L
tokens writes slots index..index+L-1 with `lax.dynamic_update_slice` and advances index;
all shapes stay fixed, so one compiled decode step serves every position.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cotdrive_jax.lm.config import LMConfig

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def as_dtype(dtype) -> jnp.dtype:
    if isinstance(dtype, str):
        if dtype not in DTYPES:
            raise ValueError(f"dtype={dtype!r}: choose one of {tuple(DTYPES)}")
        return DTYPES[dtype]
    return jnp.dtype(dtype)


@struct.dataclass
class KVCache:
    keys: tuple[jax.Array, ...]  # per layer (B, kv_heads, T, head_dim)
    values: tuple[jax.Array, ...]
    mask: jax.Array  # (B, T) bool: slot holds a real token
    index: jax.Array  # () int32: next slot to write

    @property
    def length(self) -> int:
        return self.mask.shape[1]


def init_cache(cfg: LMConfig, batch: int, length: int, dtype="float32") -> KVCache:
    """An empty cache of `length` slots (keys/values in `dtype`)."""
    dt = as_dtype(dtype)
    shape = (batch, cfg.num_kv_heads, length, cfg.head_dim)
    zeros = tuple(jnp.zeros(shape, dt) for _ in range(cfg.num_layers))
    return KVCache(keys=zeros, values=tuple(jnp.zeros(shape, dt) for _ in range(cfg.num_layers)),
                   mask=jnp.zeros((batch, length), bool), index=jnp.zeros((), jnp.int32))


def extend_cache(cache: KVCache, length: int) -> KVCache:
    """The same cache with `length` slots (new slots empty); length >= the current one."""
    extra = length - cache.length
    if extra < 0:
        raise ValueError(f"cannot shrink a cache of {cache.length} slots to {length}")
    if extra == 0:
        return cache
    pad = ((0, 0), (0, 0), (0, extra), (0, 0))
    return KVCache(keys=tuple(jnp.pad(k, pad) for k in cache.keys),
                   values=tuple(jnp.pad(v, pad) for v in cache.values),
                   mask=jnp.pad(cache.mask, ((0, 0), (0, extra))), index=cache.index)
