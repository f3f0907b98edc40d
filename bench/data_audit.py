"""Windows per real-format source checked against their trajectories: the README's table.

    python bench/data_audit.py [--shared ../shared/data] [--minutes 10]
                               [--out bench/results/data_audit.json]

Sources, each through `prepare` (no TFDS build) and `cotdrive_jax.data.audit`:
- the real NGSIM US-101 CommonRoad scenarios in `SHARED/ngsim-us101-commonroad/`, highway
  and urban task (skipped with a note where the folder is absent, as on a user's clone);
- SUMO highway traffic written as highD files and SUMO urban traffic written as
  ApolloScape files (`--minutes` recorded each, seed 0): generated data in real formats.
Per source: windows per split, label balance, the split rule, the leakage check (share of
test future points among train inputs), duplicate recordings dropped, and the label
checks (standing targets with a turn label, sideways movers labelled keep). Prints a
markdown table and writes JSON (atomically).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import machine  # noqa: E402

from cotdrive_jax.data import audit, simulate  # noqa: E402
from cotdrive_jax.data.prepare import prepare  # noqa: E402
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL, SPLITS  # noqa: E402
from cotdrive_jax.io_utils import write_json  # noqa: E402

US101 = "ngsim-us101-commonroad"


def _row(name: str, source: str, task: str, path: Path, out: Path) -> dict:
    meta = prepare(source=source, path=path, task=task, out=out, build_tfds=False)
    report = audit.audit(out)
    labels = {kind: {n: sum(meta["labels"][s][kind][n] for s in SPLITS) for n in names}
              for kind, names in (("lat", LATERAL), ("lon", LONGITUDINAL))}
    return {"name": name, "source": source, "task": task, "counts": meta["counts"],
            "labels": labels, "split_rule": meta["split_rule"], "leakage": meta["leakage"],
            "duplicates_dropped": len(meta["duplicates"]),
            "duplicate_rows": sum(d["rows"] for d in meta["duplicates"]),
            "audit": report}


def table(rows: list[dict]) -> str:
    head = ("| data | task | windows (train / val / test) | lateral keep / left / right | "
            "longitudinal keep / decel / accel | split | test leakage | duplicates dropped |"
            " standing with a turn label | sideways > 1.75 m labelled keep |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        c = r["counts"]
        total = sum(c.values())

        def share(kind, names, r=r):
            v = [r["labels"][kind][n] for n in names]
            return " / ".join(f"{x / max(sum(v), 1):.1%}" for x in v)
        a = {k: sum(r["audit"][s].get(k, 0) for s in SPLITS)
             for k in ("standing", "standing_turns", "sideways", "sideways_keep")}
        lines.append(
            f"| {r['name']} | {r['task']} | {total:,} ({c['train']:,} / {c['val']:,} / "
            f"{c['test']:,}) | {share('lat', LATERAL)} | {share('lon', LONGITUDINAL)} | "
            f"{r['split_rule']} | {r['leakage']['test']:.2%} | {r['duplicates_dropped']} "
            f"({r['duplicate_rows']:,} rows) | {a['standing_turns']} of {a['standing']} | "
            f"{a['sideways_keep']} of {a['sideways']} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    root = Path(__file__).resolve().parents[1]
    p.add_argument("--shared", default=str(root.parent / "shared" / "data"))
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--out", default=str(root / "bench" / "results" / "data_audit.json"))
    args = p.parse_args(argv)
    rows = []
    notes = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        us101 = Path(args.shared) / US101
        if us101.is_dir():
            for task in ("highway", "urban"):
                rows.append(_row("NGSIM US-101 (CommonRoad, real)", "commonroad", task, us101,
                                 tmp / f"us101_{task}"))
        else:
            notes.append(f"{us101} absent: the real US-101 rows are skipped")
        simulate.run_highway(tmp / "sumo_highway", args.minutes, 0, 3)
        rows.append(_row(f"SUMO highway, both carriageways, {args.minutes:g} min "
                         "(highD files)", "highd", "highway", tmp / "sumo_highway",
                         tmp / "w_highway"))
        simulate.run_urban(tmp / "sumo_urban", args.minutes, 0)
        rows.append(_row(f"SUMO urban, {args.minutes:g} min (ApolloScape files)",
                         "apolloscape", "urban", tmp / "sumo_urban", tmp / "w_urban"))
    text = table(rows)
    print(text)
    for n in notes:
        print(n)
    write_json(args.out, {"machine": machine(), "rows": rows, "notes": notes,
                          "table": text})


if __name__ == "__main__":
    main()
