"""Suite-wide pytest hooks.

`cpu_isa` marks the tests whose numbers depend on the CPU's instruction set (bf16 paths,
dtype "auto", oneDNN / XLA kernels compared against each other). `.ci/run` runs them a
second time with the CPU capped to AVX2 (`ONEDNN_MAX_CPU_ISA=AVX2`,
`XLA_FLAGS=--xla_cpu_max_isa=AVX2`), so a CPU without native bf16 never regresses silently
on a machine that has it:

    ONEDNN_MAX_CPU_ISA=AVX2 XLA_FLAGS=--xla_cpu_max_isa=AVX2 python -m pytest -q -m cpu_isa
"""

from __future__ import annotations

import pytest

CPU_ISA_MODULES = {
    "test_dtypes.py",  # dtype "auto" from the CPU flags and the ISA caps
    "test_export.py",  # torch (oneDNN) vs JAX parity, bf16 autocast with the LSTM fallback
    "test_text_encoder.py",  # fp32 parity with transformers, bf16 vs fp32
    "test_lm_generate.py",  # greedy tokens vs transformers, bf16 generation
    "test_model_shapes.py",  # bf16 compute, float32 outputs
    "test_evaluate.py",  # metrics through the same code on a trained model
}


def pytest_configure(config):
    config.addinivalue_line("markers", "cpu_isa: numbers depend on the CPU's instruction set "
                                       "(rerun by .ci/run under an AVX2 cap)")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in CPU_ISA_MODULES:
            item.add_marker(pytest.mark.cpu_isa)
