"""The project's own CPU kernels (C++ against XLA's FFI): built once, loaded, registered.

    lib = NativeKernel(source, {"ffi_target": "HandlerSymbol"}, switch="COTDRIVE_X_KERNEL",
                       what="x")
    if lib.available():                   # built (or cached), loaded, registered; else why
        jax.ffi.ffi_call("ffi_target", ...)

A kernel's shared library is compiled on first use with the system's C++ compiler ($CXX,
else g++, else c++, else clang++), `-O3 -mavx2 -mfma`, against the XLA FFI headers jaxlib
ships (jax.ffi.include_dir()), into `$COTDRIVE_CACHE/kernels/` (default
`~/.cache/cotdrive_jax/kernels/`), named by a hash of the source, the compiler command and
jax's version, so an upgrade rebuilds; the file is written under a temporary name and
renamed, so a crash never leaves a half-written library. A build takes a few seconds.

A kernel is used only where it can run: JAX's default backend is the CPU, the CPU reports
AVX2 and FMA (/proc/cpuinfo, or $COTDRIVE_CPU_FLAGS), and the build succeeded; its
environment switch set to 0 turns it off. Otherwise the caller takes XLA's path, and the
reason is logged once (lm/int8_kernel.py: the int8 student's matmul;
model/attention_kernel.py: the forecaster's small attention).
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

from cotdrive_jax.dtypes import cpu_flags

log = logging.getLogger(__name__)

FLAGS = ("-O3", "-mavx2", "-mfma", "-std=c++17", "-fPIC", "-shared")
NEEDS = frozenset({"avx2", "fma"})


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


class NativeKernel:
    """One C++ source with its FFI handlers: `targets` maps each FFI target name to the
    symbol XLA_FFI_DEFINE_HANDLER_SYMBOL gave it; `switch` is the environment variable that
    turns it off (0); `what` names it in log lines and `fallback` says there what runs
    instead."""

    def __init__(self, source: Path, targets: dict[str, str], *, switch: str, what: str,
                 fallback: str = "XLA's path is taken"):
        self.source, self.targets, self.switch = Path(source), targets, switch
        self.what, self.fallback = what, fallback

    def build(self, out_dir: Path | None = None) -> Path:
        """The compiled library (built now unless a matching one is cached)."""
        cxx = compiler()
        cmd = [cxx, *FLAGS, f"-I{jax.ffi.include_dir()}", str(self.source)]
        key = hashlib.sha256(self.source.read_bytes() + " ".join(cmd).encode()
                             + jax.__version__.encode()).hexdigest()[:16]
        out_dir = Path(out_dir or kernel_dir())
        lib = out_dir / f"{self.source.stem}-{key}.so"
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

    def load(self) -> str | None:
        """Build, load and register now; the reason it cannot be used (None: it can).
        Uncached: `unavailable_reason` is the cached form."""
        if os.environ.get(self.switch, "1") == "0":
            return f"{self.switch}=0"
        if jax.default_backend() != "cpu":
            return f"JAX's backend is {jax.default_backend()}, the kernel is CPU-only"
        missing = NEEDS - cpu_flags()
        if missing:
            return f"the CPU lacks {', '.join(sorted(missing))}"
        try:
            lib = ctypes.cdll.LoadLibrary(str(self.build()))
            for target, symbol in self.targets.items():
                jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)),
                                            platform="cpu")
        except (KernelUnavailable, OSError, AttributeError) as e:
            return str(e)
        return None

    @functools.cached_property
    def _reason(self) -> str | None:
        return self.load()

    def unavailable_reason(self) -> str | None:
        """Why the kernel cannot be used here (None: it can); built and loaded once."""
        return self._reason

    @functools.cached_property
    def _available(self) -> bool:
        reason = self._reason
        if reason:
            log.warning("%s: the AVX2 kernel is not used (%s); %s", self.what, reason,
                        self.fallback)
        else:
            log.info("%s: AVX2 kernel loaded (%s)", self.what, ", ".join(self.targets))
        return reason is None

    def available(self) -> bool:
        return self._available
