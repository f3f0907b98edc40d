"""Suite-wide pytest hooks.

`cpu_isa` marks the tests whose numbers depend on the CPU's instruction set (bf16 paths,
dtype "auto", oneDNN / XLA kernels compared against each other). `.ci/run` runs them a
second time with the CPU capped to AVX2 (`ONEDNN_MAX_CPU_ISA=AVX2`,
`XLA_FLAGS=--xla_cpu_max_isa=AVX2`), so a CPU without native bf16 never regresses silently
on a machine that has it:

    ONEDNN_MAX_CPU_ISA=AVX2 XLA_FLAGS=--xla_cpu_max_isa=AVX2 python -m pytest -q -m cpu_isa

`sumo` marks the tests that run SUMO: they skip where its binaries or libsumo are missing.

The fixtures several test modules share live here (their helpers in tests/*_fixtures.py,
imported when a fixture is first used, so collecting a module that needs none stays
cheap): the session's persistent jax compilation cache, the tiny training data of
tests/train_fixtures.py and one tiny forecaster trained on it.
"""

from __future__ import annotations

import functools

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
    config.addinivalue_line("markers", "sumo: runs SUMO (skips without its binaries and "
                                       "libsumo)")


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in CPU_ISA_MODULES:
            item.add_marker(pytest.mark.cpu_isa)
        if item.get_closest_marker("sumo") is not None and not _have_sumo():
            item.add_marker(pytest.mark.skip(
                reason="SUMO not installed (pip install eclipse-sumo libsumo)"))


@functools.cache
def _have_sumo() -> bool:  # (asked only when a `sumo` test is collected)
    from tests.fixtures import have_sumo

    return have_sumo()


# ------------------------------------------------------------------ shared fixtures
@pytest.fixture(scope="session")
def compile_cache(tmp_path_factory):
    """A persistent jax compilation cache for this session (and its subprocesses: see
    train_fixtures.child_env)."""
    from tests.train_fixtures import use_compile_cache

    return use_compile_cache(tmp_path_factory.mktemp("jax_cache"))


@pytest.fixture(scope="session")
def train_data(tmp_path_factory):
    """train_fixtures.make_data's windows and text features, read only: the training
    tests' data (one process or several, one device or several) and tiny_trained's."""
    from tests.train_fixtures import make_data

    return make_data(tmp_path_factory.mktemp("train_data"))


@pytest.fixture(scope="session")
def tiny_trained(tmp_path_factory, train_data, compile_cache):
    """(train_data, workdir) of one epoch of configs/sumo_highway.py:tiny on train_data:
    the workdir train_and_evaluate leaves (config.json, metrics.jsonl, summary.json, tb/,
    checkpoints). Tests may add files under workdir/eval and change nothing else."""
    from cotdrive_jax.train import train_and_evaluate
    from tests.train_fixtures import tiny_config

    work = tmp_path_factory.mktemp("tiny_trained") / "work"
    train_and_evaluate(tiny_config(train_data, **{"train.epochs": 1}), work)
    return train_data, work
