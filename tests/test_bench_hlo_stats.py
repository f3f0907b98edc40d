"""bench/hlo_stats: matmul FLOPs with loop trip counts, op kinds, profiled wall time."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import hlo_stats  # noqa: E402


def _program():
    def f(h, w, v):
        def step(h, _):
            return jnp.tanh(h @ w), None

        h, _ = jax.lax.scan(step, h, None, length=5)
        return h @ v

    args = (jnp.ones((8, 16)), jnp.ones((16, 16)) * 0.1, jnp.ones((16, 4)))
    return jax.jit(f), args


def test_dot_flops_count_every_scan_iteration():
    f, args = _program()
    compiled = f.lower(*args).compile()
    want = 5 * 2 * 8 * 16 * 16 + 2 * 8 * 16 * 4
    assert hlo_stats.dot_flops(compiled.as_text()) == want
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    assert cost["flops"] < want  # XLA's own count sees the loop body once


def test_union_of_overlapping_spans():
    assert hlo_stats._union_us([(0, 10), (5, 15), (20, 25), (21, 22)]) == 20


def test_trace_breakdown_of_a_profiled_run(tmp_path):
    f, args = _program()
    compiled = f.lower(*args).compile()
    kinds = hlo_stats.op_kinds(compiled.as_text())
    assert "matmul" in kinds.values()
    jax.block_until_ready(compiled(*args))
    with jax.profiler.trace(str(tmp_path)):
        for _ in range(3):
            jax.block_until_ready(compiled(*args))
    ms = hlo_stats.trace_breakdown(tmp_path, kinds, 3)
    assert ms["matmul"] > 0
    assert ms["all"] >= ms["matmul"]
    assert np.isfinite(list(ms.values())).all()
