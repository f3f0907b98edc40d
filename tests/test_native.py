"""cotdrive_jax/native.py, for each of the project's C++ kernels (the int8 student matmul,
the forecaster's attention): why a kernel cannot be used is named, and a build is cached
by its source hash and written atomically."""

from __future__ import annotations

import pytest

from cotdrive_jax import native
from cotdrive_jax.lm import int8_kernel
from cotdrive_jax.model import attention_kernel

KERNELS = pytest.mark.parametrize("kernel", [int8_kernel.KERNEL, attention_kernel.KERNEL],
                                  ids=["int8_matmul", "small_attention"])


@KERNELS
def test_unavailable_reasons_are_named(monkeypatch, kernel):
    monkeypatch.setenv(kernel.switch, "0")
    assert kernel.load() == f"{kernel.switch}=0"
    monkeypatch.delenv(kernel.switch)
    monkeypatch.setenv("COTDRIVE_CPU_FLAGS", "sse2 avx")
    assert kernel.load() == "the CPU lacks avx2, fma"
    monkeypatch.delenv("COTDRIVE_CPU_FLAGS")
    monkeypatch.setenv("PATH", "/nonexistent")
    monkeypatch.delenv("CXX", raising=False)
    with pytest.raises(native.KernelUnavailable, match="no C\\+\\+ compiler"):
        native.compiler()


@KERNELS
def test_build_is_cached_by_source_hash_and_atomic(tmp_path, kernel):
    if kernel.unavailable_reason() is not None:
        pytest.skip(f"{kernel.what}: {kernel.unavailable_reason()}")
    lib = kernel.build(tmp_path)
    assert lib.exists() and lib.parent == tmp_path
    assert lib.name.startswith(kernel.source.stem + "-")
    assert kernel.build(tmp_path) == lib  # cached, not rebuilt
    assert not list(tmp_path.glob("*.tmp"))


def test_unavailable_kernel_says_why_and_what_runs_instead(monkeypatch, caplog):
    monkeypatch.setenv("COTDRIVE_TEST_KERNEL", "0")
    kernel = native.NativeKernel(int8_kernel.SOURCE, {}, switch="COTDRIVE_TEST_KERNEL",
                                 what="test kernel", fallback="the slow path runs")
    with caplog.at_level("WARNING", logger="cotdrive_jax.native"):
        assert kernel.available() is False
    assert kernel.unavailable_reason() == "COTDRIVE_TEST_KERNEL=0"
    assert "test kernel: the AVX2 kernel is not used (COTDRIVE_TEST_KERNEL=0); the slow path " \
           "runs" in caplog.text
    monkeypatch.delenv("COTDRIVE_TEST_KERNEL")
    assert kernel.available() is False  # decided once per process
