"""The int8 weight-only matmul kernel (int8_matmul.cc): built once, loaded, called via FFI.

    if available():                       # built (or cached), loaded, registered; else why
        y = call(x, q, scale)             # x (M, K) f32, q (N, K) int8, scale (N,) -> (M, N)

Building, caching and loading are cotdrive_jax/native.py's (compiled on first use with
`-O3 -mavx2 -mfma` into `$COTDRIVE_CACHE/kernels/`, ~4 s). It is used only where it can
run: JAX's default backend is the CPU, the CPU reports AVX2 and FMA, and the build
succeeded. `COTDRIVE_INT8_KERNEL=0` turns it off. Otherwise int8.py takes XLA's slower
path, and the reason is logged once.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp

from cotdrive_jax.native import FLAGS, KernelUnavailable, NativeKernel, compiler, kernel_dir

SOURCE = Path(__file__).with_name("int8_matmul.cc")
TARGET = "cotdrive_int8_matmul"
SYMBOL = "CotdriveInt8Matmul"
ENV_SWITCH = "COTDRIVE_INT8_KERNEL"
KERNEL = NativeKernel(SOURCE, {TARGET: SYMBOL}, switch=ENV_SWITCH, what="int8 weights",
                      fallback="int8 matmuls take XLA's path, which decodes slower than "
                               "float32")
# Built, loaded and registered once per process (NativeKernel caches the reason).
build, available, unavailable_reason = KERNEL.build, KERNEL.available, KERNEL.unavailable_reason
__all__ = ["FLAGS", "KERNEL", "KernelUnavailable", "available", "build", "call", "compiler",
           "kernel_dir", "unavailable_reason"]


def call(x: jax.Array, q: jax.Array, scale: jax.Array) -> jax.Array:
    """x (M, K) float32, q (N, K) int8, scale (N,) float32 -> (M, N) float32."""
    out = jax.ShapeDtypeStruct((x.shape[0], q.shape[0]), jnp.float32)
    return jax.ffi.ffi_call(TARGET, out, vmap_method="sequential")(x, q, scale)
