"""The int8 weight-only matmul kernel (int8_matmul.cc): built once, loaded, called via FFI.

    if available():                       # built (or cached), loaded, registered; else why
        y = call(x, q, scale)             # x (M, K) f32, q (N, K) int8, scale (N,) -> (M, N)

The shared library is compiled on first use with the system's C++ compiler ($CXX, else
g++, else c++), `-O3 -mavx2 -mfma`, against the XLA FFI headers jaxlib ships
(jax.ffi.include_dir()), into `$COTDRIVE_CACHE/kernels/` (default
`~/.cache/cotdrive_jax/kernels/`), named by a hash of the source, the compiler command and
jax's version, so an upgrade rebuilds; the file is written under a temporary name and
renamed, so a crash never leaves a half-written library. Building takes ~4 s.

It is used only where it can run: JAX's default backend is the CPU, the CPU reports AVX2
and FMA (/proc/cpuinfo, or $COTDRIVE_CPU_FLAGS), and the build succeeded.
`COTDRIVE_INT8_KERNEL=0` turns it off. Otherwise int8.py takes XLA's slower path, and the
reason is logged once.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp

from cotdrive_jax.dtypes import cpu_flags

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("int8_matmul.cc")
TARGET = "cotdrive_int8_matmul"
SYMBOL = "CotdriveInt8Matmul"
FLAGS = ("-O3", "-mavx2", "-mfma", "-std=c++17", "-fPIC", "-shared")
ENV_SWITCH = "COTDRIVE_INT8_KERNEL"


class KernelUnavailable(RuntimeError):
    pass


def kernel_dir() -> Path:
    root = Path(os.environ.get("COTDRIVE_CACHE") or "~/.cache/cotdrive_jax").expanduser()
    return root / "kernels"


def compiler() -> str:
    for name in (os.environ.get("CXX"), "g++", "c++", "clang++"):
        if name and shutil.which(name):
            return name
    raise KernelUnavailable("no C++ compiler ($CXX, g++, c++ or clang++) on PATH")


def build(out_dir: Path | None = None) -> Path:
    """The compiled library (built now unless a matching one is cached)."""
    cxx = compiler()
    cmd = [cxx, *FLAGS, f"-I{jax.ffi.include_dir()}", str(SOURCE)]
    key = hashlib.sha256(SOURCE.read_bytes() + " ".join(cmd).encode()
                         + jax.__version__.encode()).hexdigest()[:16]
    out_dir = Path(out_dir or kernel_dir())
    lib = out_dir / f"int8_matmul-{key}.so"
    if lib.exists():
        return lib
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=lib.name + ".", suffix=".tmp")
    os.close(fd)
    try:
        run = subprocess.run([*cmd, "-o", tmp], capture_output=True, text=True)
        if run.returncode != 0:
            raise KernelUnavailable(f"{' '.join(cmd)} failed:\n{run.stderr[-2000:]}")
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


def unavailable_reason() -> str | None:
    """Why the kernel cannot be used here (None: it can)."""
    return _load()


@functools.cache
def _load() -> str | None:
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return f"{ENV_SWITCH}=0"
    if jax.default_backend() != "cpu":
        return f"JAX's backend is {jax.default_backend()}, the kernel is CPU-only"
    missing = {"avx2", "fma"} - cpu_flags()
    if missing:
        return f"the CPU lacks {', '.join(sorted(missing))}"
    try:
        lib = ctypes.cdll.LoadLibrary(str(build()))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(getattr(lib, SYMBOL)),
                                    platform="cpu")
    except (KernelUnavailable, OSError, AttributeError) as e:
        return str(e)
    return None


@functools.cache
def available() -> bool:
    reason = _load()
    if reason:
        log.warning("int8 weights: the AVX2 kernel is not used (%s); int8 matmuls take "
                    "XLA's path, which decodes slower than float32", reason)
    else:
        log.info("int8 weights: AVX2 kernel loaded (%s)", TARGET)
    return reason is None


def call(x: jax.Array, q: jax.Array, scale: jax.Array) -> jax.Array:
    """x (M, K) float32, q (N, K) int8, scale (N,) float32 -> (M, N) float32."""
    out = jax.ShapeDtypeStruct((x.shape[0], q.shape[0]), jnp.float32)
    return jax.ffi.ffi_call(TARGET, out, vmap_method="sequential")(x, q, scale)
