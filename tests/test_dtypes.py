"""dtype "auto": bf16 only where the machine has it natively, decided from flags."""

from __future__ import annotations

import logging

import pytest

from cotdrive_jax import dtypes

AVX2_EPYC = frozenset("fpu sse sse2 avx avx2 fma bmi2".split())
SAPPHIRE_RAPIDS = AVX2_EPYC | {"avx512f", "avx512bw", "avx512_bf16", "amx_bf16", "amx_tile"}
COOPER_LAKE = AVX2_EPYC | {"avx512f", "avx512_bf16"}
SKYLAKE_X = AVX2_EPYC | {"avx512f", "avx512bw", "avx512vl"}  # AVX-512, no BF16


@pytest.fixture(autouse=True)
def no_caps(monkeypatch):
    for var in ("XLA_FLAGS", "ONEDNN_MAX_CPU_ISA", dtypes.FLAGS_ENV):
        monkeypatch.delenv(var, raising=False)


@pytest.mark.parametrize("flags,want", [(AVX2_EPYC, "float32"), (SKYLAKE_X, "float32"),
                                        (COOPER_LAKE, "bfloat16"),
                                        (SAPPHIRE_RAPIDS, "bfloat16")])
def test_auto_on_the_cpu_follows_the_native_bf16_flags(flags, want):
    assert dtypes.resolve_dtype("auto", what="t", backend="cpu", flags=flags,
                                announce=False) == want


def test_forecaster_export_and_bertscore_auto_is_float32_on_every_cpu():
    """Measured slower in bf16 than in float32 even with native bf16, or a metric
    (dtypes.CPU_FLOAT32); on an accelerator they still take bf16."""
    for what in ("forecaster", "export", "BERTScore model"):
        for flags in (AVX2_EPYC, SAPPHIRE_RAPIDS):
            assert dtypes.resolve_dtype("auto", what=what, backend="cpu", flags=flags,
                                        announce=False) == "float32"
        assert dtypes.resolve_dtype("auto", what=what, backend="gpu", flags=AVX2_EPYC,
                                    announce=False) == "bfloat16"
        assert dtypes.resolve_dtype("bfloat16", what=what, backend="cpu") == "bfloat16"


def test_auto_is_bf16_on_accelerators():
    for backend in ("gpu", "tpu"):
        assert dtypes.resolve_dtype("auto", what="t", backend=backend, flags=AVX2_EPYC,
                                    announce=False) == "bfloat16"


@pytest.mark.parametrize("explicit", ["float32", "bfloat16"])
def test_explicit_dtypes_pass_through_on_every_machine(explicit):
    for flags in (AVX2_EPYC, SAPPHIRE_RAPIDS):
        assert dtypes.resolve_dtype(explicit, what="t", backend="cpu", flags=flags) == explicit


def test_unknown_dtype_names_the_component():
    with pytest.raises(ValueError, match="text encoder: dtype 'fp16'"):
        dtypes.resolve_dtype("fp16", what="text encoder")


@pytest.mark.parametrize("var,value", [("XLA_FLAGS", "--xla_cpu_max_isa=AVX2"),
                                       ("ONEDNN_MAX_CPU_ISA", "AVX2"),
                                       ("ONEDNN_MAX_CPU_ISA", "avx512_core")])
def test_an_isa_cap_below_bf16_means_float32(monkeypatch, var, value):
    monkeypatch.setenv(var, value)
    native, why = dtypes.native_bf16(backend="cpu", flags=SAPPHIRE_RAPIDS)
    assert not native and value in why


def test_an_isa_cap_at_bf16_keeps_it(monkeypatch):
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX512_CORE_AMX")
    assert dtypes.native_bf16(backend="cpu", flags=SAPPHIRE_RAPIDS)[0]


def test_flags_come_from_cpuinfo_or_the_override(tmp_path, monkeypatch):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Test CPU\nflags\t\t: fpu avx2 AMX_BF16\n\n"
                    "processor\t: 1\nflags\t\t: fpu avx2 amx_bf16\n")
    assert dtypes.cpu_flags(info) == {"fpu", "avx2", "amx_bf16"}
    assert dtypes.cpu_flags(tmp_path / "missing") == frozenset()
    monkeypatch.setenv(dtypes.FLAGS_ENV, "avx2 fma")
    assert dtypes.cpu_flags(info) == {"avx2", "fma"}
    assert dtypes.resolve_dtype("auto", what="t", backend="cpu", announce=False) == "float32"
    monkeypatch.setenv(dtypes.FLAGS_ENV, "avx2 avx512_bf16")
    assert dtypes.resolve_dtype("auto", what="t", backend="cpu", announce=False) == "bfloat16"


def test_the_choice_is_announced_once_with_its_reason(caplog):
    dtypes._announce.cache_clear()
    with caplog.at_level(logging.INFO, logger="cotdrive_jax.dtypes"):
        for _ in range(3):
            dtypes.resolve_dtype("auto", what="widget", backend="cpu", flags=AVX2_EPYC)
    lines = [r.getMessage() for r in caplog.records if "widget" in r.getMessage()]
    assert lines == ["widget: dtype auto -> float32: this CPU has no native bf16 (no "
                     "avx512_bf16 / amx_bf16 flag; bf16 would be emulated, slower than "
                     "float32)"]


def test_components_resolve_auto_through_the_same_rule(monkeypatch):
    """The forecaster config and the student config default to auto and build."""
    from cotdrive_jax.model import model_config
    from cotdrive_jax.model.config import validate

    monkeypatch.setenv(dtypes.FLAGS_ENV, "avx2")
    cfg = model_config()
    assert cfg.dtype == "auto"
    validate(cfg)
    cfg.dtype = "fp16"
    with pytest.raises(ValueError, match="'auto', 'float32' or 'bfloat16'"):
        validate(cfg)
