"""Running a SUMO scenario in-process and recording its agents, for the simulator.

The simulation runs in-process through libsumo (one simulation per process at a time;
`libsumo.close()` always runs). Per step, positions, speeds, accelerations and angles
come from subscriptions, fetched in one call: urban subscribes every vehicle and person,
highway one context subscription of a point of interest at the measurement section
(the vehicles in view only; the rest of the road costs nothing to fetch).

`simulate_in_workdir` writes a scenario's inputs into a temporary folder and runs it;
`step_simulation` steps it, subscribing every departing agent (or the vehicles in a
view); `append_rows` records (frame, id, x, y, speed, accel, angle) rows, and
`raw_arrays` / `renumber` / `table_columns` turn them into TrackTable columns: box
centres (SUMO reports the front bumper; we move back by half the length along the
heading), heading = radians(90 - SUMO angle), ids 1.. in order of first appearance.
simulate_highway.py and simulate_urban.py are the two scenarios built on these.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from tqdm import tqdm

from cotdrive_jax.data import sumo_scenarios as sc
from cotdrive_jax.data.sumo_files import write_sumocfg
from cotdrive_jax.data.tracks import TrackTable

STEP_S = 0.1

_RUNNING = False  # libsumo: one simulation per process


class _Session:
    """libsumo.start ... libsumo.close, guarding against a second simulation."""

    def __init__(self, cmd: list[str]):
        self.cmd = cmd
        self.libsumo = sc.import_libsumo()

    def __enter__(self):
        global _RUNNING
        if _RUNNING:
            raise RuntimeError("a libsumo simulation is already running in this process")
        _RUNNING = True
        try:
            self.libsumo.start(self.cmd)
        except BaseException:
            _RUNNING = False
            raise
        return self.libsumo

    def __exit__(self, *exc):
        global _RUNNING
        try:
            self.libsumo.close()
        finally:
            _RUNNING = False
        return False


def seed_generators(seed: int, n: int) -> list[np.random.Generator]:
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(n)]


def _num_id(sumo_id: str) -> int:
    return int(sumo_id[1:])


def box_centre(xf, yf, angle_deg, length):
    heading = np.deg2rad(90.0 - np.asarray(angle_deg, np.float64))
    heading = (heading + np.pi) % (2 * np.pi) - np.pi
    xc = xf - 0.5 * length * np.cos(heading)
    yc = yf - 0.5 * length * np.sin(heading)
    return xc, yc, heading


def _progress(total: int, desc: str, enabled: bool):
    return tqdm(total=total, desc=desc, unit="step", disable=not enabled, mininterval=0.5,
                file=sys.stderr, dynamic_ncols=True)


class SubscribedVars(NamedTuple):
    """libsumo variable ids of the subscribed values."""

    pos: int
    speed: int
    acc: int
    angle: int


# The highway's view: a point of interest whose context subscription returns the vehicles
# in the circle around the measurement section (both carriageways), widened by the margin.
# A vehicle whose box lies in the section is always in it (the tables are the same as
# with every vehicle subscribed, checked on both carriageways).
SECTION_POI = "measurement_section"
SECTION_POI_MARGIN_M = 5.0


def step_simulation(cmd: list[str], n_steps: int, desc: str, progress: bool,
                     stats: dict[str, int],
                     record: Callable[[Any, SubscribedVars, int], None], *,
                     persons: bool = False,
                     view: tuple[float, float, float] | None = None
                     ) -> dict[int, tuple[float, float, str]]:
    """Run `n_steps` libsumo steps of `cmd`; `record(libsumo, vars, step)` after each.

    Every departing vehicle is subscribed to position, speed, acceleration and angle
    (persons, with `persons=True`, to position, speed and angle). With `view` = (x, y,
    radius) instead, only the vehicles within that circle are: one context subscription
    of a point of interest `SECTION_POI` there (`ls.poi.getContextSubscriptionResults`),
    so that the vehicles outside it cost nothing to fetch. Collisions and teleports are
    summed into `stats`. Returns {numeric id: (length, width, class)} of every departed
    agent (class "pedestrian" for persons).
    """
    sizes: dict[int, tuple[float, float, str]] = {}
    with _Session(cmd) as ls:
        tc = ls.constants
        v = SubscribedVars(tc.VAR_POSITION, tc.VAR_SPEED, tc.VAR_ACCELERATION, tc.VAR_ANGLE)
        veh, per, sim = ls.vehicle, ls.person, ls.simulation
        vwant = (v.pos, v.speed, v.acc, v.angle)
        pwant = (v.pos, v.speed, v.angle)
        if view is not None:
            ls.poi.add(SECTION_POI, float(view[0]), float(view[1]), (0, 0, 0, 0))
            ls.poi.subscribeContext(SECTION_POI, tc.CMD_GET_VEHICLE_VARIABLE,
                                    float(view[2]), vwant)
        bar = _progress(n_steps, desc, progress)
        try:
            for step in range(n_steps):
                ls.simulationStep()
                for vid in sim.getDepartedIDList():
                    if view is None:
                        veh.subscribe(vid, vwant)
                    sizes[_num_id(vid)] = (veh.getLength(vid), veh.getWidth(vid),
                                           veh.getVehicleClass(vid))
                if persons:
                    for pid in sim.getDepartedPersonIDList():
                        per.subscribe(pid, pwant)
                        sizes[_num_id(pid)] = (per.getLength(pid), per.getWidth(pid),
                                               "pedestrian")
                stats["colliding_vehicles"] += sim.getCollidingVehiclesNumber()
                stats["teleports"] += sim.getStartingTeleportNumber()
                record(ls, v, step)
                if step % 100 == 99:
                    bar.update(100)
            bar.update(n_steps - bar.n)
        finally:
            bar.close()
    return sizes


def append_rows(rows: list[tuple], results: dict, frame: int, v: SubscribedVars, *,
                 accel: bool = True, x_range: tuple[float, float] | None = None) -> None:
    """Append (frame, id, x, y, speed, accel, angle) per subscribed agent.

    `accel=False` (persons: no acceleration subscription) writes NaN; `x_range` = (lo,
    hi) keeps the agents whose front-bumper x lies in [lo, hi].
    """
    pos, speed, acc, angle = v.pos, v.speed, v.acc, v.angle
    lo, hi = x_range if x_range is not None else (-np.inf, np.inf)
    for sid, d in results.items():
        x, y = d[pos]
        if lo <= x <= hi:
            rows.append((frame, int(sid[1:]), x, y, d[speed], d[acc] if accel else np.nan,
                         d[angle]))


def raw_arrays(rows: list[tuple], sizes: dict) -> dict[str, np.ndarray]:
    """The recorded rows as arrays, plus each row's size and box centre."""
    names = ("frame", "sid", "xf", "yf", "speed", "accel", "angle")
    arr = np.array(rows, dtype=np.float64) if rows else np.zeros((0, len(names)))
    a = {c: arr[:, i] for i, c in enumerate(names)}
    a["sid"] = a["sid"].astype(np.int64)
    a["frame"] = a["frame"].astype(np.int64)
    a["length"] = np.array([sizes[s][0] for s in a["sid"]], np.float64)
    a["width"] = np.array([sizes[s][1] for s in a["sid"]], np.float64)
    a["xc"], a["yc"], a["heading"] = box_centre(a["xf"], a["yf"], a["angle"], a["length"])
    return a


def renumber(sid: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                           np.ndarray]:
    """(agent ids, unique SUMO ids, their new ids): 1.. in order of first appearance.

    Rows sorted by (sid, frame); ties in first frame go by SUMO id (departure order).
    """
    uniq, first_idx = np.unique(sid, return_index=True)
    rank = np.lexsort((uniq, frame[first_idx]))
    new_id = np.empty(len(uniq), np.int64)
    new_id[rank] = np.arange(1, len(uniq) + 1)
    return new_id[np.searchsorted(uniq, sid)], uniq, new_id


def table_columns(a: dict[str, np.ndarray], order: np.ndarray, agent: np.ndarray,
                   recording: int, rate: float, **override) -> dict[str, np.ndarray]:
    """TrackTable columns of rows `order` of `raw_arrays` output; `override` replaces.

    Defaults: box-centre x, y and heading, SUMO speed and acceleration, lane unknown
    (-1, lane_sign 0), t = frame / rate (as the readers).
    """
    n = len(order)
    f_o = a["frame"][order]
    cols = {
        "recording": np.full(n, recording, np.int32),
        "agent": agent,
        "frame": f_o,
        "t": f_o / rate,
        "x": a["xc"][order],
        "y": a["yc"][order],
        "heading": a["heading"][order],
        "speed": a["speed"][order],
        "accel": a["accel"][order],
        "lane": np.full(n, -1, np.int32),
        "lane_sign": np.zeros(n, np.int8),
        "agent_type": np.zeros(n, np.int8),
        "length": a["length"][order],
        "width": a["width"][order],
    }
    cols.update(override)
    return cols


def check_sumo() -> None:
    """A clear error now when SUMO's binaries or libsumo are missing."""
    for tool in ("netconvert", "sumo"):
        sc.find_binary(tool)
    sc.import_libsumo()


def num_frames(minutes: float, rate_hz: float) -> int:
    n_frames = int(round(minutes * 60.0 * rate_hz))
    if n_frames < 1:
        raise ValueError(f"minutes={minutes} records no frame")
    return n_frames


def simulate_in_workdir(scenario: str, write_inputs: Callable[[Path, float], tuple],
                         run: Callable[[list[str]], Any], *, seed: int, total_s: float,
                         lanechange_duration: float, extra_args: tuple[str, ...] = (),
                         keep_inputs: str | Path | None,
                         keep_names: tuple[str, ...]) -> tuple[Any, dict, float]:
    """Write a scenario's SUMO inputs into a temporary folder and `run(cmd)` on them.

    `write_inputs(folder, end_s)` returns (net, routes, route summary). The config is
    `<scenario>.sumocfg`; `keep_names` are copied to `keep_inputs` when given.
    Returns (run's result, route summary, wall seconds).
    """
    t_wall = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cotdrive_sumo_") as tmp:
        work = Path(tmp)
        net, routes, route_summary = write_inputs(work, total_s + 1.0)
        cfg = write_sumocfg(work / f"{scenario}.sumocfg", net, routes,
                               step_length=STEP_S, seed=seed, end=total_s + 1.0)
        cmd = sc.sumo_command(cfg, lanechange_duration=lanechange_duration) + list(extra_args)
        result = run(cmd)
        if keep_inputs is not None:
            _keep(work, keep_inputs, keep_names)
    return result, route_summary, time.perf_counter() - t_wall


def finish_meta(table: TrackTable, counts: dict, stats: dict, route_summary: dict,
                 params: dict, total_s: float, duration_s: float, wall: float, *,
                 warmup_s: float) -> None:
    """Counts (table's, then the run's, then the routes'), parameters and timings.

    Timings: `warmup_s` simulated seconds before the first recorded frame, then
    `duration_s` recorded (frames / rate); `simulated_s` = all steps run (warm-up plus
    the recorded span, which ends at its last frame).
    """
    counts.update(stats)
    counts.update(route_summary)
    table.meta.update({
        "counts": counts,
        "params": params,
        "simulated_s": total_s,
        "warmup_s": warmup_s,
        "duration_s": duration_s,
        "wall_s": wall,
    })


def _keep(work: Path, dest: str | Path, names) -> None:
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copyfile(work / name, dest / name)
