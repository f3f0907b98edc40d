"""The forecaster bench's result: rows and ratios (JAX / torch eager, JAX / torch.compile)
from the workers' raw measurements, checked against the targets; `summarize` also
rebuilds them from an earlier result (bench/forecaster.py --resummarize).
"""

from __future__ import annotations

import hlo_stats
from common import result
from forecaster_job import INFER_BATCH, INFER_BATCHES, TRAIN_BATCH
from matmul_flops import best

DT = {"float32": "fp32", "bfloat16": "bf16"}


def target(key: str, threads: int) -> float | None:
    """The ratio a cell is held to (issue 18): training >= 2x torch eager at 1 thread and
    >= 3x at 2, >= 1.5x torch.compile; inference >= 3x eager."""
    if key == "train_eager":
        return 3.0 if threads >= 2 else 2.0
    return {"train_compile": 1.5, "infer_eager": 3.0}.get(key)


def matmul_ceiling(rates: dict) -> dict[str, float]:
    return {dtype: best(r) for dtype, r in rates.items()}


def compare_rows(jx: dict, tr: dict, threads: int, ensemble: str) -> tuple[list, dict]:
    """Rows and ratios of one JAX setting against one torch setting at `threads`."""
    rows, ratios = [], {}
    label = f"{threads} thr"  # JAX on its cores vs torch at `threads`
    jcores = jx["matmul"]
    tmm = tr["matmul"]
    for dtype, j in jx["dtypes"].items():
        tag = f"{ensemble}, {DT[dtype]}, {label}"
        ceil_j, ceil_t = matmul_ceiling(jcores)[dtype], matmul_ceiling(tmm)[dtype]
        step_s = TRAIN_BATCH / j["train_samples_s"]
        rows.append((f"JAX train samples/s, batch {TRAIN_BATCH} ({tag})",
                     j["train_samples_s"], "samples/s", None))
        rows.append((f"JAX inference, {INFER_BATCHES} x {INFER_BATCH} ({tag})", j["infer_s"],
                     "s", None))
        prof = j.get("train_profile_ms") or {}
        jax_mm = None
        if prof.get("matmul"):
            jax_mm = hlo_stats.matmul_ms(step_s * 1e3, prof)
            rows.append((f"JAX train step in matmul kernels, profiled share ({tag})",
                         prof["matmul"] / prof["all"] * 100, "%", None))
            rows.append((f"JAX train step in matmul kernels, that share of its time ({tag})",
                         jax_mm, "ms", None))
        rows.append((f"JAX train matmul FLOP/s as % of its matmul ceiling "
                     f"{ceil_j / 1e9:.0f} GFLOP/s ({tag})",
                     j["train_flops"] / step_s / ceil_j * 100, "%", None))
        for mode, tm in tr["dtypes"].get(dtype, {}).items():
            name = "torch eager" if mode == "eager" else "torch.compile"
            rows.append((f"{name} train samples/s ({tag})", tm["train_samples_s"],
                         "samples/s", None))
            rows.append((f"{name} inference, {INFER_BATCHES} x {INFER_BATCH} ({tag})",
                         tm["infer_s"], "s", None))
            tstep = TRAIN_BATCH / tm["train_samples_s"]
            tprof = tm.get("train_profile_ms") or {}
            for kind, ms in sorted(tprof.items()):
                rows.append((f"{name} train step in {kind}, profiled ({tag})", ms, "ms", None))
            iprof = j.get("infer_profile_ms") or {}
            if iprof.get("matmul") and mode == "eager":
                jinf = hlo_stats.matmul_ms(j["infer_s"] * 1e3, iprof)
                rows.append((f"JAX inference (10 x 128) in matmul kernels, profiled share "
                             f"of its time ({tag})", jinf, "ms", None))
                for kind, ms in sorted((tm.get("infer_profile_ms") or {}).items()):
                    rows.append((f"{name} inference (10 x 128) in {kind}, profiled ({tag})",
                                 ms, "ms", None))
                rows.append((f"bound on torch eager / JAX inference if every non-matmul JAX "
                             f"op took no time ({tag})", tm["infer_s"] * 1e3 / jinf, "x",
                             target("infer_eager", threads)))
            if jax_mm and mode == "eager":
                # Amdahl: were every JAX op but its matmuls free, the step would still take
                # jax_mm; no JAX speed-up of the other ops can pass this ratio.
                rows.append((f"bound on JAX / {name} training if every non-matmul JAX op "
                             f"took no time ({tag})", tstep * 1e3 / jax_mm, "x",
                             target("train_eager", threads)))
            rows.append((f"{name} train matmul FLOP/s as % of its matmul ceiling "
                         f"{ceil_t / 1e9:.0f} GFLOP/s ({tag})",
                         j["train_flops"] / tstep / ceil_t * 100, "%", None))
            rt = j["train_samples_s"] / tm["train_samples_s"]
            ri = tm["infer_s"] / j["infer_s"]
            key = "eager" if mode == "eager" else "compile"
            ratios[f"{dtype}/{label}/train_{key}"] = rt
            ratios[f"{dtype}/{label}/infer_{key}"] = ri
            rows.append((f"ratio JAX / {name}, training ({tag})", rt, "x",
                         target(f"train_{key}", threads)))
            rows.append((f"ratio JAX / {name}, inference ({tag})", ri, "x",
                         target(f"infer_{key}", threads)))
            if mode == "compile":
                rows.append((f"{name} compile, train step / forward ({tag})",
                             tm["compile_train_s"] + tm["compile_infer_s"], "s", None))
            rows.append((f"{name} peak RSS growth, build + compile + train ({tag})",
                         tm["train_peak_rss_mib"], "MiB", None))
        rows.append((f"JAX compile, train step + forward ({tag})",
                     j["compile_train_s"] + j["compile_infer_s"], "s", None))
        rows.append((f"JAX peak RSS growth, build + compile + train ({tag})",
                     j["train_peak_rss_mib"], "MiB", None))
        if j["xla_train_buffers_mib"] is not None:
            rows.append((f"JAX XLA buffers of the train step, args + outputs + temps ({tag})",
                         j["xla_train_buffers_mib"], "MiB", None))
    return rows, ratios


FIRST_LOSS_TOL = 1e-4  # fp32; measured gaps are ~6e-6


def summarize(raw: dict, source: str, run_args: dict) -> dict:
    """The result JSON (rows, ratios, raw) of the workers' measurements."""
    rows, ratios = [], {}
    for key, sides in raw.items():
        threads = int(key.removeprefix("threads"))
        r, q = compare_rows(sides["jax"], sides["torch"], threads, run_args["ensemble"])
        rows += r
        ratios.update(q)
    first = next(iter(raw.values()))
    for dtype, j in first["jax"]["dtypes"].items():
        gaps = [abs(m["first_loss"] - j["first_loss"])
                for m in first["torch"]["dtypes"].get(dtype, {}).values()]
        if gaps:  # the same function from the same weights: ~1e-6 in fp32
            rows.append((f"first-step loss, max |torch - JAX| from the shared weights "
                         f"({DT[dtype]})", max(gaps) * 1e6, "1e-6", None))
            if dtype == "float32" and max(gaps) > FIRST_LOSS_TOL:
                raise SystemExit(f"the fp32 first-step losses differ by {max(gaps):.2e} "
                                 f"(> {FIRST_LOSS_TOL}): the two sides do not run the same "
                                 f"model or data; no timings are reported")
    f32 = first["jax"]["dtypes"].get("float32")
    if f32:
        # Every dot of the compiled programs times its loop trip counts (bench/hlo_stats);
        # XLA's cost analysis counts each scan body once.
        rows.append(("matmul FLOPs per train step (batch 64), HLO dots x loop trips",
                     f32["train_flops"] / 1e9, "GFLOP", None))
        rows.append(("matmul FLOPs per inference batch (128), HLO dots x loop trips",
                     f32["infer_flops_per_batch"] / 1e9, "GFLOP", None))
    return result(rows, source=source, ratios=ratios, raw=raw, args=run_args,
                  notes=["one run; each side in its own subprocess with the same weights and "
                         "batches; 'N thr' = JAX pinned to N cores vs torch at N threads; "
                         "torch always OMP_WAIT_POLICY=PASSIVE; torch.compile = default mode "
                         "(inductor), Dynamo allow_rnn (one graph); ratios > 1 mean JAX is "
                         "faster; inference ratio = torch seconds / JAX seconds"])
