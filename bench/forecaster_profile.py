"""Where the forecaster's train step and forward go, op by op, at paper size on this CPU.

    python bench/forecaster_profile.py [--ensemble 3x2] [--dtype float32] [--batch 64]
        [--steps 10] [--top 25] [--infer]

A random batch of window shape (paper config: 16 history steps, 25 future, target + 8
neighbours, 384-d text, ~30% padding), the train step of train.py (forward, stage-2 loss,
backward, Adam), jitted. Prints the median step time, then a `jax.profiler` trace of
`--steps` steps split four ways: by op kind (bench/hlo_stats.py: matmul or other; the
wall time of the union of op intervals), by model part (interaction.py, decoder.py, ...:
the first model file in the op's source chain), by the model source lines each XLA op
came from (HLO stack frames, innermost first, forward and backward together), and the
`--top` single ops. The last three take each op's fastest traced run, so that a busy
machine's preemptions do not land on whichever op was running. `--infer`: the same for
a forward pass of 128 windows. JAX uses every core it may run on (`taskset -c 0 python
...` for one core).

Page faults: XLA:CPU allocates each run's temporaries (~230 MB for this train step) with
malloc; glibc serves blocks that large with a fresh mmap and unmaps them on free, so every
step first-touches (page-faults and zeroes) all of it again: ~58k faults per step, which
the trace shows as slow ops that write new buffers. The step's faults are printed;
`--reuse-memory` sets glibc's malloc to keep freed memory for reuse, as train.main does
(cotdrive_jax.host_memory; mallopt: one arena,
mmap and trim thresholds 1 GiB; the same as MALLOC_ARENA_MAX=1
MALLOC_MMAP_THRESHOLD_=1073741824 MALLOC_TRIM_THRESHOLD_=1073741824 in the environment)
before JAX starts.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import resource
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
import optax
from flax import nnx

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402,F401  (puts the repository root on sys.path)
import hlo_stats  # noqa: E402

from cotdrive_jax import host_memory  # noqa: E402
from cotdrive_jax.losses import stage2_loss  # noqa: E402
from cotdrive_jax.model import Forecaster, model_config  # noqa: E402


def paper_config(ensemble: str, dtype: str):
    cfg = model_config()
    cfg.ensemble, cfg.dtype = ensemble, dtype
    return cfg


def random_batch(cfg, b: int, seed: int = 0) -> dict:
    """Window-shaped random inputs with ~30% padding and the labels the loss reads."""
    rng = np.random.default_rng(seed)
    a, h, t = cfg.num_agents, cfg.hist_steps, cfg.fut_steps
    hist = rng.normal(size=(b, a, h, 6)).astype(np.float32)
    hist[..., 1] *= 20.0
    hist[..., 3] = 20.0 + 5.0 * hist[..., 3]
    valid = rng.random((b, a, h)) > 0.3
    valid[:, 0, -1] = True
    feat = rng.normal(size=(b, cfg.text_dim)).astype(np.float32)
    return {
        "hist": hist, "hist_valid": valid, "lane_valid": valid & (rng.random((b, a, h)) > 0.2),
        "agent_valid": valid[:, :, -1], "agent_type": rng.integers(0, 7, (b, a)).astype(np.int8),
        "agent_size": (1.0 + 4.0 * rng.random((b, a, 2))).astype(np.float32),
        "text_feat": feat / np.linalg.norm(feat, axis=1, keepdims=True),
        "text_valid": np.ones((b,), bool),
        "fut": (rng.normal(size=(b, t, 2)) * 5.0).astype(np.float32),
        "fut_valid": rng.random((b, t)) > 0.1,
        "lat": rng.integers(0, cfg.num_lat, (b,)).astype(np.int32),
        "lon": rng.integers(0, cfg.num_lon, (b,)).astype(np.int32),
    }


def train_step_fn(graphdef, tx, num_lon: int):
    def step(params, opt_state, batch):
        def loss_fn(p):
            out = nnx.merge(graphdef, p)(batch)
            return stage2_loss(outputs=out, batch=batch, alpha=0.5, num_lon=num_lon)

        (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return jax.jit(step, donate_argnums=(0, 1))


def _table(lines: list[str], key: str) -> dict[int, str]:
    start = next((i for i, ln in enumerate(lines) if ln.strip() == key), None)
    out = {}
    for ln in lines[start + 1:] if start is not None else []:
        m = re.match(r"\s*(\d+) (.*)$", ln)
        if not m:
            break
        out[int(m.group(1))] = m.group(2)
    return out


def source_of(hlo: str, depth: int = 3) -> dict[str, str]:
    """HLO instruction name -> the model source lines that emitted it, innermost first
    ('layers.py:170<layers.py:186<interaction.py:40'), from the HLO text's stack-frame
    tables (a frame's parent_frame_id is printed one above the frame's own id)."""
    lines = hlo.splitlines()
    files = {k: Path(v.strip('"')).name for k, v in _table(lines, "FileNames").items()}
    locs = {}
    for k, v in _table(lines, "FileLocations").items():
        f, ln = re.search(r"file_name_id=(\d+)", v), re.search(r"\bline=(\d+)", v)
        locs[k] = f"{files.get(int(f.group(1)), '?')}:{ln.group(1)}"
    frames = {}
    for k, v in _table(lines, "StackFrames").items():
        loc, parent = re.search(r"file_location_id=(\d+) parent_frame_id=(\d+)", v).groups()
        frames[k] = (locs.get(int(loc), "?"), int(parent) - 1)

    def chain(fid: int) -> str:
        out, seen = [], set()
        while fid in frames and fid not in seen and len(out) < depth:
            seen.add(fid)
            loc, fid = frames[fid]
            if not loc.startswith(("<", "forecaster_profile", "losses")):
                out.append(loc)
        return "<".join(out) or "?"

    out = {}
    for ln in lines:
        m = hlo_stats._INSTR.match(ln)
        if m:
            s = re.search(r"stack_frame_id=(\d+)", ln)
            out[m.group(1)] = chain(int(s.group(1))) if s else "?"
    return out


def trace_ops(trace_dir: str) -> list[tuple[str, float]]:
    files = sorted(Path(trace_dir).rglob("*.trace.json.gz"))
    events = json.load(gzip.open(files[-1]))["traceEvents"]
    return [(e["name"], float(e["dur"])) for e in events if e.get("ph") == "X" and "dur" in e]


MODULES = ("interaction.py", "crossmodal.py", "ensemble.py", "decoder.py", "language.py",
           "inputs.py", "forecaster.py")


def module_of(chain: str) -> str:
    """The model part an op belongs to: the first model file (not layers.py) in its
    source chain; 'loss/optimizer' for ops with no model frame."""
    files = [part.split(":")[0] for part in chain.split("<")]
    return next((f for f in files if f in MODULES), "loss/optimizer" if files == ["?"]
                else files[-1])


def op_ms(trace: str, kinds: dict, runs: int) -> dict[str, float]:
    """ms per run of each op: its fastest traced run times how often it runs per run (a
    shared, loaded machine preempts some op runs; the minimum is the op's own cost)."""
    durs = collections.defaultdict(list)
    for name, dur in trace_ops(trace):
        if name in kinds and kinds[name] != "while":
            durs[name].append(dur / 1e3)
    return {n: len(v) / runs * min(v) for n, v in durs.items()}


def report(title: str, hlo: str, trace: str, runs: int, top: int) -> None:
    kinds, src = hlo_stats.op_kinds(hlo), source_of(hlo, depth=8)
    by_kind = hlo_stats.trace_breakdown(trace, kinds, runs)
    print(f"\n== {title}: ms per run by kind (wall, union over threads; includes preemption)")
    for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1]):
        print(f"  {k:24s} {v:8.2f}")
    per_op = op_ms(trace, kinds, runs)
    per_mod: dict[tuple, float] = collections.Counter()
    per_src: dict[tuple, float] = collections.Counter()
    for name, ms in per_op.items():
        mm = kinds[name] == "matmul"
        per_mod[(module_of(src.get(name, "?")), mm)] += ms
        per_src[("<".join(src.get(name, "?").split("<")[:3]), mm)] += ms
    total = sum(per_op.values())
    print(f"== {title}: op ms per run by model part (each op's fastest run; sum {total:.1f})")
    for (m, mm), ms in sorted(per_mod.items(), key=lambda kv: -kv[1]):
        print(f"  {m:20s} {'matmul' if mm else 'other ':6s} {ms:8.2f}")
    print(f"== {title}: by source line (matmul | other)")
    for (s_, mm), ms in sorted(per_src.items(), key=lambda kv: -kv[1])[:top]:
        print(f"  {s_:60s} {'matmul' if mm else 'other ':6s} {ms:8.2f}")
    print(f"== {title}: top {top} ops")
    for name, ms in sorted(per_op.items(), key=lambda kv: -kv[1])[:top]:
        print(f"  {name:32s} {kinds[name]:10s} {src.get(name, '?')[:50]:50s} {ms:8.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ensemble", default="3x2")
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--infer", action="store_true")
    ap.add_argument("--reuse-memory", action="store_true",
                    help="glibc malloc keeps freed memory (see the module docstring)")
    args = ap.parse_args()
    if args.reuse_memory:
        host_memory.keep_freed_memory()
    cfg = paper_config(args.ensemble, args.dtype)
    graphdef, params = nnx.split(Forecaster(cfg, rngs=nnx.Rngs(0)))
    tx = optax.adam(1e-3)
    opt_state = tx.init(params)
    step = train_step_fn(graphdef, tx, cfg.num_lon)
    batch = jax.device_put(random_batch(cfg, args.batch))
    compiled = step.lower(params, opt_state, batch).compile()
    times, faults = [], []
    for i in range(args.steps + 2):
        f0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
        params, opt_state, loss = compiled(params, opt_state, batch)
        jax.block_until_ready(loss)
        if i >= 2:
            times.append(time.perf_counter() - t0)
            faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
    mem = compiled.memory_analysis()
    print(f"train step, batch {args.batch}: median {1e3 * np.median(times):.1f} ms "
          f"(min {1e3 * min(times):.1f}); matmul GFLOP/step "
          f"{hlo_stats.dot_flops(compiled.as_text()) / 1e9:.2f}; temporaries "
          f"{mem.temp_size_in_bytes / 2**20:.0f} MiB; page faults/step {np.median(faults):.0f}")
    with tempfile.TemporaryDirectory(prefix="fprof_") as trace:
        with jax.profiler.trace(trace):
            for _ in range(args.steps):
                params, opt_state, loss = compiled(params, opt_state, batch)
                jax.block_until_ready(loss)
        report("train step", compiled.as_text(), trace, args.steps, args.top)
    if args.infer:
        fwd = jax.jit(lambda p, b: nnx.merge(graphdef, p)(b))
        ib = jax.device_put(random_batch(cfg, 128, seed=1))
        fc = fwd.lower(params, ib).compile()
        jax.block_until_ready(fc(params, ib))
        with tempfile.TemporaryDirectory(prefix="fprof_") as trace:
            with jax.profiler.trace(trace):
                for _ in range(args.steps):
                    jax.block_until_ready(fc(params, ib))
            report("forward 128", fc.as_text(), trace, args.steps, args.top)


if __name__ == "__main__":
    main()
