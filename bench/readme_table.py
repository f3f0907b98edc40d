"""Regenerate the README's Performance section from bench/results/*.json.

    python bench/readme_table.py            # rewrite README.md between the markers
    python bench/readme_table.py --print DIR  # print the tables of DIR's results instead

Rewrites only the text between `<!-- perf:start -->` and `<!-- perf:end -->` in README.md.
A result with side-by-side ratios (forecaster.json) gets a comparison table first (JAX vs
PyTorch eager and torch.compile, per dtype and thread setting, with the targets); every
result then gets its full table of rows (the forecaster's folded in a <details> block).
Each result names its CPU class (model, AVX-512, native bf16); results of another CPU
class, kept from an earlier run, live in a subfolder named after it
(`bench/results/amd-epyc-avx2/`) and follow under their own heading.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cpu_class  # noqa: E402
from forecaster_job import TRAIN_BATCH  # noqa: E402
from forecaster_report import target  # noqa: E402
from hlo_stats import matmul_ms  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
START, END = "<!-- perf:start -->", "<!-- perf:end -->"


def _met(value: float, target: float | None) -> str:
    if target is None:
        return ""
    return f">= {target:g} ({'met' if value >= target else 'missed'})"


def comparison(r: dict) -> list[str]:
    """The JAX-vs-torch summary of a forecaster.json (empty for other results)."""
    raw = r.get("raw")
    if not raw:
        return []
    lines = ["| dtype | threads | train samples/s JAX / eager / compile | x eager | x compile "
             "| inference s (10 x 128) JAX / eager / compile | x eager | x compile |",
             "|---|---|---|---|---|---|---|---|"]
    for setting, sides in raw.items():
        jx, tr = sides["jax"], sides["torch"]
        threads = int(setting.removeprefix("threads"))
        thr = f"JAX {jx.get('cores', '?')} core(s), torch {tr.get('threads', '?')}"
        for dtype, j in jx["dtypes"].items():
            t = tr["dtypes"].get(dtype, {})
            e, c = t.get("eager"), t.get("compile")

            def fmt(x, key, digits):
                return "-" if x is None else f"{x[key]:.{digits}f}"

            tx = [f"{j['train_samples_s'] / x['train_samples_s']:.2f} "
                  f"{_met(j['train_samples_s'] / x['train_samples_s'], target(k, threads))}"
                  if x else "-" for x, k in ((e, "train_eager"), (c, "train_compile"))]
            ix = [f"{x['infer_s'] / j['infer_s']:.2f} "
                  f"{_met(x['infer_s'] / j['infer_s'], target(k, threads))}"
                  if x else "-" for x, k in ((e, "infer_eager"), (c, "infer_compile"))]
            lines.append(
                f"| {dtype} | {thr} | {j['train_samples_s']:.0f} / {fmt(e, 'train_samples_s', 0)}"
                f" / {fmt(c, 'train_samples_s', 0)} | {tx[0]} | {tx[1]} | {j['infer_s']:.2f} / "
                f"{fmt(e, 'infer_s', 2)} / {fmt(c, 'infer_s', 2)} | {ix[0]} | {ix[1]} |")
    notes = r.get("notes", [])
    return lines + [""] + [f"{n}." for n in notes] + [""] + breakdown(raw)


def student(r: dict) -> list[str]:
    """The decode summary of an lm_generate.json: tokens/s of every side's settings at
    batch 1 and 16, each side's best, and the ratios the targets are set on (empty for
    other results)."""
    if r.get("benchmark") != "lm_generate":
        return []
    batches = ("1", "16")
    sides: list[tuple[str, dict]] = []
    for name, v in r.get("flax", {}).items():
        sides.append((f"Flax {name}", v))
    for n, dtypes in r.get("torch_runs", {}).items():
        for d, v in dtypes.items():
            sides.append((f"torch eager {d}, {n} thr", v))
    if r.get("torch_compile") and r["torch_compile"].get("float32"):
        sides.append(("torch.compile float32, 2 thr", r["torch_compile"]["float32"]))
    for n, run in r.get("llama_cpp_runs", {}).items():
        by_batch: dict = {}
        for v in run.get("runs", {}).values():
            b = str(v["batch"])
            if b not in by_batch or v["decode_tok_s"] > by_batch[b]["decode_tok_s"]:
                by_batch[b] = v
        if run.get("annotate"):
            by_batch["annotate"] = run["annotate"]
        sides.append((f"llama.cpp Q4_1, {n} thr", by_batch))
    lines = ["| setting | decode tokens/s, batch 1 | batch 16 | annotations/s (16 scenes) |",
             "|---|---:|---:|---:|"]
    for name, v in sides:
        cells = [f"{v[b]['decode_tok_s']:.1f}" if b in v and "decode_tok_s" in v[b] else "-"
                 for b in batches]
        ann = v.get("annotate", {}).get("annotations_s")
        lines.append(f"| {name} | {cells[0]} | {cells[1]} | "
                     f"{'-' if ann is None else f'{ann:.3f}'} |")
    keep = [row for row in r.get("rows", []) if row["name"].startswith("ratio decode best")
            or "int8 / best torch" in row["name"] or "BERTScore" in row["name"]
            or row["name"].startswith(("Flax int8 vs", "ratio annotations"))]
    lines += [""] + [f"- {row['name'].strip()}: **{row['value']:.2f}{row['unit']}** "
                     f"{_met(row['value'], row.get('target'))}".rstrip() for row in keep]
    return lines + [""]


def breakdown(raw: dict) -> list[str]:
    """Where each side's train step goes (profiled), and the Amdahl bound on JAX / eager
    were every non-matmul JAX op free (empty for results without profiles)."""
    lines = []
    for sides in raw.values():
        jx, tr = sides["jax"], sides["torch"]
        for dtype, j in jx["dtypes"].items():
            jp = j.get("train_profile_ms") or {}
            tp = (tr["dtypes"].get(dtype, {}).get("eager") or {})
            tpp = tp.get("train_profile_ms") or {}
            if not jp.get("matmul") or not tpp:
                continue
            step = TRAIN_BATCH / tp["train_samples_s"] * 1e3
            jstep = TRAIN_BATCH / j["train_samples_s"] * 1e3
            jmm = matmul_ms(jstep, jp)
            kinds = " / ".join(f"{k} {v:.0f}" for k, v in sorted(tpp.items()))
            lines.append(f"| {dtype} | JAX {jx.get('cores', '?')}, torch "
                         f"{tr.get('threads', '?')} | {jstep:.0f}: {jmm:.0f} in matmuls | "
                         f"{step:.0f}: {kinds} | {step / jmm:.2f} |")
    if not lines:
        return []
    head = ["Where the training step goes (ms per step of 64; each side's profiler gives "
            "the shares, `train_profile_ms`; the bound is eager's step time over JAX's time "
            "in matmuls: the JAX / eager ratio were every other JAX op free):", "",
            "| dtype | cores / threads | JAX step: in matmuls | torch eager step: by kind | "
            "bound on JAX / eager |", "|---|---|---|---|---|"]
    return head + lines + [""]


def rows_table(r: dict) -> list[str]:
    lines = ["| measure | value | unit | target |", "|---|---:|---|---|"]
    for row in r.get("rows", []):
        if "value" not in row:  # a structured record (data_audit.json), not a measure
            continue
        lines.append(f"| {row['name'].strip()} | {row['value']:,.2f} | {row['unit']} | "
                     f"{_met(row['value'], row.get('target'))} |")
    return lines


def results(folder: Path, prefix: str = "") -> list[str]:
    """The tables of every result in `folder` (not its subfolders), each named `prefix` +
    its file name."""
    lines = []
    for path in sorted(folder.glob("*.json")):
        r = json.loads(path.read_text())
        if not any("value" in row for row in r.get("rows", [])):
            continue  # a report without measure rows (language_ablation.json: own docs)
        m = r.get("machine", {})
        name = prefix + path.name
        lines.append(f"`{name}` ({r.get('date', '?')}, {m.get('cpus', '?')} CPUs, "
                     f"{cpu_class(m)}, {m.get('platform', '?')}):\n")
        summary = comparison(r) or student(r)
        lines += summary
        if summary:
            lines += ["<details><summary>all rows</summary>", ""] + rows_table(r) + \
                     ["", "</details>"]
        else:
            lines += rows_table(r)
        lines.append("")
    return lines


def table(folder: Path) -> str:
    """`folder`'s results, then each subfolder's: the same benches run earlier on another
    CPU class (a subfolder per class, named after it), kept so that both classes show."""
    lines = results(folder)
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        if any(sub.glob("*.json")):
            lines += [f"#### Another CPU class: `{sub.name}/`", ""] + results(sub, f"{sub.name}/")
    return "\n".join(lines).rstrip() + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--print", dest="folder", type=Path, default=None,
                   help="print the tables of this results folder; README untouched")
    args = p.parse_args(argv)
    if args.folder is not None:
        if not any(args.folder.glob("*.json")):
            raise SystemExit(f"{args.folder}: no benchmark results (*.json)")
        print(table(args.folder))
        return
    readme = ROOT / "README.md"
    text = readme.read_text()
    if START not in text or END not in text:
        raise SystemExit(f"{readme}: markers {START} / {END} not found")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    tmp = readme.with_suffix(".md.tmp")
    tmp.write_text(f"{head}{START}\n{table(ROOT / 'bench' / 'results')}{END}{tail}")
    tmp.replace(readme)


if __name__ == "__main__":
    main()
