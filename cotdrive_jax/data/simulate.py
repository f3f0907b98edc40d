"""SUMO-simulated scenes: a highD-like highway and an ApolloScape-like intersection.

    python -m cotdrive_jax.data.simulate highway --minutes 10 --seed 0 --out DIR \
        [--lanes 3] [--no-ramp] [--flow-per-lane 900] [--ramp-flow 300] [--truck-share 0.15]
        [--one-direction | --opposite-lanes N --opposite-no-ramp --opposite-flow-per-lane F
         --opposite-ramp-flow F --opposite-truck-share S]
    python -m cotdrive_jax.data.simulate urban --minutes 10 --seed 0 --out DIR

highway -> DIR/NN_tracks.csv, NN_tracksMeta.csv, NN_recordingMeta.csv (highD v1.0 columns,
frameRate 10; see `writers.py` for the conventions), DIR/simulation.json, DIR/sumo/ (the
plain SUMO inputs: nodes, edges, connections, routes, config).
urban -> DIR/NN_urban.txt (ApolloScape prediction format, 2 Hz), simulation.json, sumo/.
NN is the recording id (`--recording`, default 1), two digits.

The scenes: simulate_highway.py (both carriageways of a highD-like highway, SUMO files
in sumo_highway.py) and simulate_urban.py (an ApolloScape-like signalised intersection,
sumo_urban.py), both run in-process through libsumo (sumo_run.py). This module writes
their output folders and is the command line.

Both: `--minutes` counts the recorded span only. simulation.json has `warmup_s` (simulated
seconds before the first frame, not recorded), `recorded_s` (frames / rate) and
`simulated_s` (seconds stepped: warm-up plus the recorded span up to its last frame, so
one frame interval short of the sum); the CLI summary says the same.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import os
import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cotdrive_jax.data import sumo_scenarios as sc
from cotdrive_jax.data import writers
from cotdrive_jax.data.simulate_highway import HIGHWAY_RATE_HZ, lane_from_y, simulate_highway
from cotdrive_jax.data.simulate_urban import URBAN_RATE_HZ, simulate_urban
from cotdrive_jax.data.sumo_highway import HighwayDemand, carriageway_lane_ids, highd_image
from cotdrive_jax.data.tracks import TrackTable
from cotdrive_jax.io_utils import atomic_dir, write_json

# The scenarios' names are reachable here too (`simulate.simulate_highway`, ...): the
# notebooks, benches and tests use them through this module.
__all__ = ["HIGHWAY_RATE_HZ", "URBAN_RATE_HZ", "carriageway_lane_ids",
           "highd_image", "lane_from_y", "main", "run_highway", "run_urban",
           "simulate_highway", "simulate_urban", "summary_line"]


def _summary(table: TrackTable, files: list[str]) -> dict[str, Any]:
    """simulation.json content: deterministic (no wall time, no temp paths)."""
    try:
        libsumo_version = importlib.metadata.version("libsumo")
    except Exception:  # pragma: no cover - metadata missing
        libsumo_version = None
    return {
        "params": table.meta["params"],
        "counts": table.meta["counts"],
        # Seconds: warm-up (not recorded) + recorded span = simulated.
        "simulated_s": table.meta["simulated_s"],
        "warmup_s": table.meta["warmup_s"],
        "recorded_s": table.meta["params"]["minutes"] * 60.0,
        "frame_rate": table.meta["frame_rate"],
        "sumo_version": sc.sumo_version(),
        "libsumo_package": libsumo_version,
        "files": sorted(files),
    }


def _run_and_write(out: str | Path, simulate: Callable[[str], TrackTable],
                   write: Callable[[TrackTable, Path], list[Path]]) -> TrackTable:
    """Simulate, then write `out` atomically: dataset files, simulation.json, sumo/.

    `simulate(folder)` copies its SUMO inputs into `folder` and returns the table;
    `write(table, folder)` writes the dataset files and returns their paths.
    """
    with tempfile.TemporaryDirectory(prefix="cotdrive_sumo_inputs_") as keep:
        table = simulate(keep)
        with atomic_dir(Path(out)) as tmp:
            files = [p.name for p in write(table, tmp)]
            shutil.copytree(keep, tmp / "sumo")
            os.chmod(tmp / "sumo", 0o755)  # TemporaryDirectory made it owner-only
            files += [f"sumo/{p.name}" for p in sorted((tmp / "sumo").iterdir())]
            write_json(tmp / "simulation.json", _summary(table, files + ["simulation.json"]))
    return table


def run_highway(out: str | Path, minutes: float, seed: int, lanes: int = 3,
                on_ramp: bool = True, **kw) -> TrackTable:
    """Simulate and write DIR atomically (highD files, simulation.json, sumo/ inputs)."""
    recording = int(kw.get("recording", 1))
    return _run_and_write(
        out, lambda keep: simulate_highway(minutes, seed, lanes, on_ramp, keep_inputs=keep,
                                           **kw),
        lambda table, tmp: writers.write_highd(table, tmp, recording=recording))


def run_urban(out: str | Path, minutes: float, seed: int, **kw) -> TrackTable:
    """Simulate and write DIR atomically (ApolloScape txt, simulation.json, sumo/ inputs)."""
    recording = int(kw.get("recording", 1))
    return _run_and_write(
        out, lambda keep: simulate_urban(minutes, seed, keep_inputs=keep, **kw),
        lambda table, tmp: [writers.write_apolloscape(
            table, tmp / writers.apolloscape_name(recording), recording=recording)])


def summary_line(table: TrackTable) -> str:
    """'recorded 60 s (120 frames at 2 Hz) after 60 s warm-up; 120 s simulated in ...'."""
    m = table.meta
    sim, wall = m["simulated_s"], m["wall_s"]
    frames = int(round(m["duration_s"] * table.frame_rate))
    return (f"recorded {m['duration_s']:.0f} s ({frames} frames at {table.frame_rate:g} Hz) "
            f"after {m['warmup_s']:.0f} s warm-up (not recorded); {sim:.0f} s simulated in "
            f"{wall:.1f} s wall ({sim / max(wall, 1e-9):.1f} sim-s per wall-s)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cotdrive_jax.data.simulate",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", choices=("highway", "urban"))
    p.add_argument("--minutes", type=float, required=True, help="recorded minutes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder (replaced atomically)")
    p.add_argument("--lanes", type=int, default=3, help="highway main lanes (3-6 sensible)")
    p.add_argument("--no-ramp", action="store_true", help="highway without the on-ramp")
    p.add_argument("--warmup", type=float, default=None, help="warm-up seconds (not recorded)")
    p.add_argument("--recording", type=int, default=1, help="recording id (file prefix NN)")
    p.add_argument("--one-direction", action="store_true",
                   help="highway: one carriageway only (highD drivingDirection 2), the old "
                        "scene; default: both, as highD")
    p.add_argument("--opposite-lanes", type=int, default=None,
                   help="highway: main lanes of the opposite carriageway (default: --lanes)")
    p.add_argument("--opposite-no-ramp", action="store_true",
                   help="highway: the opposite carriageway without its on-ramp (default: "
                        "it has one when the first has)")
    d = HighwayDemand()
    p.add_argument("--flow-per-lane", type=float, default=d.flow_per_lane,
                   help="highway demand, veh/h per main lane (3 lanes flowed at 1100; "
                        "wide roads saturate their left lanes sooner)")
    p.add_argument("--ramp-flow", type=float, default=d.ramp_flow, help="on-ramp veh/h")
    p.add_argument("--truck-share", type=float, default=d.truck_share)
    for name, what in (("flow-per-lane", "veh/h per main lane"), ("ramp-flow", "on-ramp veh/h"),
                       ("truck-share", "truck share")):
        p.add_argument(f"--opposite-{name}", type=float, default=None,
                       help=f"highway: the opposite carriageway's {what} (default: "
                            f"--{name})")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    kw: dict[str, Any] = {"recording": args.recording, "progress": not args.no_progress}
    if args.warmup is not None:
        kw["warmup_s"] = args.warmup
    if args.scenario == "highway":
        kw["demand"] = HighwayDemand(flow_per_lane=args.flow_per_lane,
                                        ramp_flow=args.ramp_flow, truck_share=args.truck_share)
        if args.one_direction:
            kw["both_directions"] = False
        else:
            kw["opposite_lanes"] = args.opposite_lanes
            kw["opposite_on_ramp"] = False if args.opposite_no_ramp else None
            kw["opposite_demand"] = dataclasses.replace(kw["demand"], **{
                k: v for k, v in (("flow_per_lane", args.opposite_flow_per_lane),
                                  ("ramp_flow", args.opposite_ramp_flow),
                                  ("truck_share", args.opposite_truck_share)) if v is not None})
        table = run_highway(args.out, args.minutes, args.seed, args.lanes, not args.no_ramp,
                            **kw)
    else:
        table = run_urban(args.out, args.minutes, args.seed, **kw)
    print(f"{args.scenario}: {summary_line(table)}; counts {table.meta['counts']}; "
          f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
