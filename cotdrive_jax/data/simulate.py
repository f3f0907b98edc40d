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

The simulation runs in-process through libsumo (one simulation per process at a time;
`libsumo.close()` always runs). Per step, positions, speeds, accelerations and angles
come from subscriptions, fetched in one call: urban subscribes every vehicle and person,
highway one context subscription of a point of interest at the measurement section
(the vehicles in view only; the rest of the road costs nothing to fetch).

highway: both carriageways, as a highD recording (`sumo_scenarios.HighwayLayout`):
drivingDirection 2, the lower one in highD's image (SUMO eastbound), and
drivingDirection 1, the upper one (westbound), each with its own lanes, on-ramp and
demand (`--opposite-*`; default: as the first, so the scene is symmetric), both seen in
the same measurement section. `--one-direction` simulates direction 2 alone: the old
single-carriageway scene, the same files byte for byte. 0.1 s steps, recorded at 10 Hz
after `warmup_s` of warm-up, only vehicles whose whole bounding box lies in the
measurement section (420 m from direction 2's merge point, so the acceleration lanes and
merges of both carriageways are in view; direction 1 merges at the section's other end);
only the recorded span counts toward `minutes`. Lane changes are continuous (SUMO
--lanechange.duration, 4 s by default). Besides the slow trucks and the merging ramp
traffic, scheduled "slowdown" disturbances on each carriageway (numpy-seeded, one every
~30 s: a vehicle inside or just downstream of the section brakes to 25-65 % of its speed
at 1.5-3.5 m/s^2, holds it 3-12 s, then resumes) make braking waves and re-acceleration
appear.

urban: 0.1 s steps, recorded every 5th step (2 Hz) after `warmup_s` (60 s) of warm-up;
every vehicle, cyclist and pedestrian in the network is recorded (the whole 300 m x 300 m
map is "in view"). The crossing is actuated with dedicated left-turn lanes
(`sumo_scenarios.write_urban_network`) so traffic keeps flowing for any duration; SUMO's
--time-to-teleport is 120 s (`counts["teleports"]` says whether it ever fired).

Both: `--minutes` counts the recorded span only. simulation.json has `warmup_s` (simulated
seconds before the first frame, not recorded), `recorded_s` (frames / rate) and
`simulated_s` (seconds stepped: warm-up plus the recorded span up to its last frame, so
one frame interval short of the sum); the CLI summary says the same.

The returned TrackTable (tracks.py conventions):
  highway, both carriageways (the default): exactly what `read_highd` gives back from the
    written files (to their two decimals): highD's normalised frame, both directions
    travelling +x with +y the driver's left. Image x = SUMO x - section start, image y
    (down) = y_top - SUMO y with the topmost lane line at image y 8.5 m
    (`highd_image`); direction 2: x = image x, y = -image y; direction 1: x = -image x
    (-section length .. 0), y = image y; heading likewise turned. `direction` = 1 / 2
    (neighbours never cross it). `lane` = the highD laneId (`carriageway_lane_ids`;
    strips counted from the image top: with 3 lanes + ramp each, direction 1 has 2
    (its acceleration lane) .. 5, direction 2 has 7 .. 10 (10 its acceleration lane)),
    lane_sign -1 on direction 1 (ids grow to the driver's left), +1 on direction 2.
    meta["lane_markings"] = {recording: {"upper": [...], "lower": [...]}} as the reader
    has them (each carriageway's lines in its own tracks' frame, ascending y);
    meta["carriageways"] = {direction: {"main_lanes", "lane_ids" (SUMO index order,
    rightmost first), "acceleration_lane" (laneId or None)}}.
  highway, `both_directions=False`: x = centre along the road, metres from the section
    start; y = centre, metres, +y left, y = 0 the road's left edge (lanes at negative y);
    `lane` = SUMO lane index of the section's main edge, found from the lateral position
    (0 = the acceleration lane when there is a ramp, else the rightmost lane; larger =
    further left), lane_sign -1, direction 2; meta["lane_markings"] = {recording: [y of
    each lane line, left to right]}, meta["num_main_lanes"], meta["acceleration_lane"].
  urban: SUMO map frame (x east, y north, metres), lane -1 / lane_sign 0.
Counts in meta["counts"] (per direction too: vehicles_direction_1, ...). Positions are
bounding-box centres (SUMO reports the front bumper; we move back by half the length
along the heading). Heading = radians(90 - SUMO angle) (SUMO: degrees clockwise from
north). Deterministic for a seed: the seed feeds numpy (demand, vehicle types,
disturbances; direction 2 draws the same numbers as the single carriageway did,
direction 1 its own) and SUMO's --seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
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
from cotdrive_jax.data import writers
from cotdrive_jax.data.tracks import AgentType, TrackTable
from cotdrive_jax.io_utils import atomic_dir, write_json

HIGHWAY_RATE_HZ = 10.0
URBAN_RATE_HZ = 2.0
STEP_S = 0.1

_RUNNING = False  # libsumo: one simulation per process


@dataclasses.dataclass(frozen=True)
class Slowdown:
    """A scheduled disturbance: at `step`, a vehicle in `lane` near `x` brakes."""

    step: int
    lane: int  # main lane counted from the right, 0 = rightmost main lane
    x: float  # local x (front bumper; `HighwayLayout.to_local`) to pick at, nearest wins
    factor: float  # target speed / current speed
    decel: float  # m/s^2
    hold_s: float
    direction: int = 2  # the carriageway (highD drivingDirection)


def plan_slowdowns(rng: np.random.Generator, layout: sc.HighwayLayout, warmup_s: float,
                   total_s: float, mean_gap_s: float = 25.0, *,
                   direction: int = 2) -> list[Slowdown]:
    """Disturbance schedule over the recorded span: Poisson, the first within 20 s.

    `layout` is the carriageway's own (`HighwayLayout.carriageway(direction)`).
    """
    out = []
    t = warmup_s + rng.uniform(2.0, 20.0)
    while t < total_s - 5.0:
        out.append(Slowdown(
            step=int(round(t / STEP_S)),
            lane=int(rng.integers(layout.lanes)),
            x=float(rng.uniform(layout.section_start + 100.0, layout.section_end + 150.0)),
            factor=float(rng.uniform(0.25, 0.65)),
            decel=float(rng.uniform(1.5, 3.5)),
            hold_s=float(rng.uniform(3.0, 12.0)),
            direction=direction,
        ))
        t += rng.exponential(mean_gap_s) + 5.0
    return out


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


def _seeds(seed: int, n: int) -> list[np.random.Generator]:
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(n)]


def _num_id(sumo_id: str) -> int:
    return int(sumo_id[1:])


def _centre(xf, yf, angle_deg, length):
    heading = np.deg2rad(90.0 - np.asarray(angle_deg, np.float64))
    heading = (heading + np.pi) % (2 * np.pi) - np.pi
    xc = xf - 0.5 * length * np.cos(heading)
    yc = yf - 0.5 * length * np.sin(heading)
    return xc, yc, heading


def _progress(total: int, desc: str, enabled: bool):
    return tqdm(total=total, desc=desc, unit="step", disable=not enabled, mininterval=0.5,
                file=sys.stderr, dynamic_ncols=True)


class _Vars(NamedTuple):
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


def _step_simulation(cmd: list[str], n_steps: int, desc: str, progress: bool,
                     stats: dict[str, int],
                     record: Callable[[Any, _Vars, int], None], *,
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
        v = _Vars(tc.VAR_POSITION, tc.VAR_SPEED, tc.VAR_ACCELERATION, tc.VAR_ANGLE)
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


def _append_rows(rows: list[tuple], results: dict, frame: int, v: _Vars, *,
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


def _raw_arrays(rows: list[tuple], sizes: dict) -> dict[str, np.ndarray]:
    """The recorded rows as arrays, plus each row's size and box centre."""
    names = ("frame", "sid", "xf", "yf", "speed", "accel", "angle")
    arr = np.array(rows, dtype=np.float64) if rows else np.zeros((0, len(names)))
    a = {c: arr[:, i] for i, c in enumerate(names)}
    a["sid"] = a["sid"].astype(np.int64)
    a["frame"] = a["frame"].astype(np.int64)
    a["length"] = np.array([sizes[s][0] for s in a["sid"]], np.float64)
    a["width"] = np.array([sizes[s][1] for s in a["sid"]], np.float64)
    a["xc"], a["yc"], a["heading"] = _centre(a["xf"], a["yf"], a["angle"], a["length"])
    return a


def _renumber(sid: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                           np.ndarray]:
    """(agent ids, unique SUMO ids, their new ids): 1.. in order of first appearance.

    Rows sorted by (sid, frame); ties in first frame go by SUMO id (departure order).
    """
    uniq, first_idx = np.unique(sid, return_index=True)
    rank = np.lexsort((uniq, frame[first_idx]))
    new_id = np.empty(len(uniq), np.int64)
    new_id[rank] = np.arange(1, len(uniq) + 1)
    return new_id[np.searchsorted(uniq, sid)], uniq, new_id


def _table_columns(a: dict[str, np.ndarray], order: np.ndarray, agent: np.ndarray,
                   recording: int, rate: float, **override) -> dict[str, np.ndarray]:
    """TrackTable columns of rows `order` of `_raw_arrays` output; `override` replaces.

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


def lane_from_y(y: np.ndarray, markings: list[float]) -> np.ndarray:
    """Lane index (0 = rightmost, as SUMO) of world y, from the lane lines (left to right)."""
    m = -np.asarray(markings, np.float64)  # ascending
    n_lanes = len(m) - 1
    from_left = np.clip(np.searchsorted(m, -np.asarray(y, np.float64)) - 1, 0, n_lanes - 1)
    return (n_lanes - 1 - from_left).astype(np.int32)


def _check_sumo() -> None:
    """A clear error now when SUMO's binaries or libsumo are missing."""
    for tool in ("netconvert", "sumo"):
        sc.find_binary(tool)
    sc.import_libsumo()


def _num_frames(minutes: float, rate_hz: float) -> int:
    n_frames = int(round(minutes * 60.0 * rate_hz))
    if n_frames < 1:
        raise ValueError(f"minutes={minutes} records no frame")
    return n_frames


def _simulate_in_workdir(scenario: str, write_inputs: Callable[[Path, float], tuple],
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
        cfg = sc.write_sumocfg(work / f"{scenario}.sumocfg", net, routes,
                               step_length=STEP_S, seed=seed, end=total_s + 1.0)
        cmd = sc.sumo_command(cfg, lanechange_duration=lanechange_duration) + list(extra_args)
        result = run(cmd)
        if keep_inputs is not None:
            _keep(work, keep_inputs, keep_names)
    return result, route_summary, time.perf_counter() - t_wall


def _finish_meta(table: TrackTable, counts: dict, stats: dict, route_summary: dict,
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


# --------------------------------------------------------------------------- highway


def simulate_highway(minutes: float, seed: int, lanes: int = 3, on_ramp: bool = True, *,
                     both_directions: bool = True, opposite_lanes: int | None = None,
                     opposite_on_ramp: bool | None = None, warmup_s: float = 120.0,
                     recording: int = 1, demand: sc.HighwayDemand | None = None,
                     opposite_demand: sc.HighwayDemand | None = None,
                     layout: sc.HighwayLayout | None = None, slowdowns: bool = True,
                     slowdown_mean_gap_s: float = 25.0, lanechange_duration: float = 4.0,
                     progress: bool = True,
                     keep_inputs: str | Path | None = None) -> TrackTable:
    """Simulate the highway and return the measurement section's tracks at 10 Hz.

    Both carriageways by default (`both_directions`; the opposite one with
    `opposite_lanes`, `opposite_on_ramp`, `opposite_demand`, each None = as the first);
    `both_directions=False` is the old single-carriageway scene. `layout`, when given,
    replaces lanes, on_ramp and the direction arguments. `keep_inputs`: a folder to copy
    the plain SUMO inputs into (nodes, edges, connections, routes, config). Counts and
    parameters are in the table's meta.
    """
    _check_sumo()
    layout = layout or sc.HighwayLayout(lanes=lanes, on_ramp=on_ramp,
                                        both_directions=both_directions,
                                        opposite_lanes=opposite_lanes,
                                        opposite_on_ramp=opposite_on_ramp)
    demand = demand or sc.HighwayDemand()
    opposite_demand = (opposite_demand or demand) if layout.both_directions else None
    # Direction 2 draws from the first two streams, as the single carriageway always did.
    rng_routes, rng_events, rng_routes_1, rng_events_1 = _seeds(seed, 4)
    n_frames = _num_frames(minutes, HIGHWAY_RATE_HZ)
    n_warm = max(1, int(round(warmup_s / STEP_S)))
    # Frame f (1-based) is the state after step n_warm + f - 2 (0-based), i.e. at time
    # n_warm * STEP_S + (f - 1) / rate.
    n_steps = n_warm + n_frames - 1
    total_s = n_steps * STEP_S
    events: list[Slowdown] = []
    if slowdowns:
        for d, rng in ((2, rng_events), (1, rng_events_1)):
            if d in layout.directions:
                events += plan_slowdowns(rng, layout.carriageway(d), warmup_s, total_s,
                                         slowdown_mean_gap_s, direction=d)

    def inputs(work: Path, end: float):
        net = sc.write_highway_network(layout, work)
        return (net, *sc.write_highway_routes(
            layout, demand, end, rng_routes, work, opposite_demand=opposite_demand,
            opposite_rng=rng_routes_1 if layout.both_directions else None))

    (raw, sizes, stats), route_summary, wall = _simulate_in_workdir(
        "highway", inputs, lambda cmd: _run_highway(cmd, layout, n_warm, n_steps, events,
                                                    progress),
        seed=seed, total_s=total_s, lanechange_duration=lanechange_duration,
        keep_inputs=keep_inputs,
        keep_names=("highway.nod.xml", "highway.edg.xml", "highway.con.xml",
                    "highway.rou.xml", "highway.sumocfg"))
    table, lane_index = _highway_table(raw, sizes, layout, recording)
    _finish_meta(table, _highway_counts(table, lane_index, layout), stats, route_summary, {
        "scenario": "highway", "minutes": minutes, "seed": int(seed), "lanes": layout.lanes,
        "on_ramp": layout.on_ramp, "both_directions": layout.both_directions,
        "warmup_s": warmup_s, "recording": recording,
        "step_s": STEP_S, "lanechange_duration_s": lanechange_duration,
        "slowdowns": slowdowns, "slowdown_mean_gap_s": slowdown_mean_gap_s,
        "layout": dataclasses.asdict(layout),
        "demand": dataclasses.asdict(demand),
        "opposite_demand": (dataclasses.asdict(opposite_demand) if opposite_demand
                            else None),
    }, total_s, n_frames / HIGHWAY_RATE_HZ, wall, warmup_s=n_warm * STEP_S)
    return table


def _section_view(layout: sc.HighwayLayout) -> tuple[float, float, float]:
    """(x, y, radius) of a circle around the measurement section of every carriageway."""
    w = layout.lane_width
    y_lo = -layout.carriageway(2).num_section_lanes * w
    y_hi = (layout.median + layout.carriageway(1).num_section_lanes * w
            if layout.both_directions else 0.0)
    radius = float(np.hypot(0.5 * layout.section_len, 0.5 * (y_hi - y_lo)))
    return layout.section_centre, 0.5 * (y_lo + y_hi), radius + SECTION_POI_MARGIN_M


def _run_highway(cmd, layout: sc.HighwayLayout, n_warm: int, n_steps: int,
                 events: list[Slowdown], progress: bool):
    lo, hi = layout.section_start, layout.section_end
    rows: list[tuple] = []
    pending = sorted(events, key=lambda e: e.step)
    actions: list[tuple[int, str, str, float]] = []  # (step, kind, vid, value)
    stats = {"colliding_vehicles": 0, "teleports": 0, "slowdown_events": 0}

    def record(ls, v: _Vars, step: int) -> None:
        nonlocal actions
        frame = step - n_warm + 2
        if pending and pending[0].step <= step:
            # Who is where now: every vehicle (disturbances pick beyond the section too).
            veh = ls.vehicle
            everyone = {vid: (veh.getPosition(vid), veh.getSpeed(vid))
                        for vid in sorted(veh.getIDList())}
            while pending and pending[0].step <= step:
                ev = pending.pop(0)
                if _start_slowdown(ls, ev, everyone, layout, step, actions):
                    stats["slowdown_events"] += 1
        if actions:
            actions = _due_actions(ls, actions, step)
        if frame >= 1:
            # Front bumper in the section (the view holds every vehicle there).
            _append_rows(rows, ls.poi.getContextSubscriptionResults(SECTION_POI), frame, v,
                         x_range=(lo, hi))

    sizes = _step_simulation(cmd, n_steps, "highway", progress, stats, record,
                             view=_section_view(layout))
    return rows, sizes, stats


def _start_slowdown(ls, ev: Slowdown, everyone: dict, layout: sc.HighwayLayout, step: int,
                    actions: list) -> bool:
    """Slow down the vehicle of `ev`'s carriageway and lane nearest its x (within 60 m)."""
    cw = layout.carriageway(ev.direction)
    markings = cw.lane_markings()
    want_lane = ev.lane + int(cw.on_ramp)  # section lane index (acceleration lane = 0)
    best, best_d = None, 1e9
    for vid, ((x, y), _speed) in everyone.items():
        if int(layout.direction_of(y)) != ev.direction:
            continue
        xl, yl = layout.to_local(ev.direction, x, y)
        dx = abs(float(xl) - ev.x)
        if dx < 60.0 and dx < best_d and int(lane_from_y(np.array([yl]), markings)[0]) == \
                want_lane:
            best, best_d = vid, dx
    if best is None:
        return False
    v0 = float(everyone[best][1])
    target = max(v0 * ev.factor, 1.0)
    ramp_s = max((v0 - target) / ev.decel, 0.5)
    try:
        ls.vehicle.slowDown(best, target, ramp_s)
    except ls.TraCIException:
        return False
    end_ramp = step + int(round(ramp_s / STEP_S))
    actions.append((end_ramp, "hold", best, target))
    actions.append((end_ramp + int(round(ev.hold_s / STEP_S)), "release", best, -1.0))
    return True


def _due_actions(ls, actions, step):
    keep = []
    for a in actions:
        if a[0] > step:
            keep.append(a)
            continue
        try:
            ls.vehicle.setSpeed(a[2], a[3])  # hold: fixed speed; release: -1 = model again
        except ls.TraCIException:
            pass  # vehicle has left the network
    return keep


class HighdImage(NamedTuple):
    """Where the simulated carriageways lie in highD's image frame (metres, y down).

    image x = SUMO x - section start; image y = `y_top` - SUMO y. `upper` / `lower`: image
    y of direction 1's / 2's lane lines, ascending; `first_lower`: laneId of direction
    2's median-side lane (laneIds count the strips between all lines from the top: 1
    above the first upper line, then the upper lanes, the median, the lower lanes).
    """

    y_top: float
    upper: list[float]
    lower: list[float]
    first_lower: int


def highd_image(layout: sc.HighwayLayout) -> HighdImage:
    """The image placement of a two-carriageway layout: the topmost line at image y
    `writers.UPPER_TOP_Y`, as the writer lays out a single carriageway."""
    w, m = layout.lane_width, layout.median
    n1 = layout.carriageway(1).num_section_lanes
    n2 = layout.carriageway(2).num_section_lanes
    y_top = m + n1 * w + writers.UPPER_TOP_Y
    upper = [y_top - (m + k * w) for k in range(n1, -1, -1)]
    lower = [y_top + k * w for k in range(n2 + 1)]
    return HighdImage(y_top, upper, lower, len(upper) + 2)


def carriageway_lane_ids(layout: sc.HighwayLayout, direction: int) -> list[int]:
    """highD laneIds of a carriageway's section lanes, SUMO lane index order (0 first =
    rightmost: the acceleration lane with a ramp), for a two-carriageway layout."""
    n = layout.carriageway(direction).num_section_lanes
    if direction == 1:
        return [2 + j for j in range(n)]  # the top strip is direction 1's rightmost lane
    first_lower = highd_image(layout).first_lower
    return [first_lower + (n - 1 - j) for j in range(n)]


def _highway_table(rows, sizes, layout: sc.HighwayLayout,
                   recording: int) -> tuple[TrackTable, np.ndarray]:
    """(table, SUMO lane index per table row: 0 = its carriageway's rightmost lane)."""
    a = _raw_arrays(rows, sizes)
    sid, frame, length = a["sid"], a["frame"], a["length"]
    direction = layout.direction_of(a["yc"])
    xl, yl, hl = layout.to_local(direction, a["xc"], a["yc"], a["heading"])
    lo, hi = layout.section_start, layout.section_end
    inside = (xl - 0.5 * length >= lo) & (xl + 0.5 * length <= hi)
    sel = np.flatnonzero(inside)
    # One contiguous run per vehicle (its first), as highD tracks.
    order = sel[np.lexsort((frame[sel], sid[sel]))]
    s_o, f_o = sid[order], frame[order]
    new_run = np.r_[True, (s_o[1:] != s_o[:-1]) | (f_o[1:] != f_o[:-1] + 1)]
    run_id = np.cumsum(new_run)
    first_run = np.r_[True, s_o[1:] != s_o[:-1]]
    first_run_id = np.maximum.accumulate(np.where(first_run, run_id, 0))
    order = order[run_id == first_run_id]
    # highD-style ids: 1.. in order of first appearance (then SUMO departure order).
    agent, uniq, new_id = _renumber(sid[order], frame[order])
    by_agent = np.lexsort((frame[order], agent))  # the table's row order
    order, agent = order[by_agent], agent[by_agent]
    d_o = direction[order]
    lane_index = np.zeros(len(order), np.int32)
    for d in layout.directions:
        m = d_o == d
        lane_index[m] = lane_from_y(yl[order][m], layout.carriageway(d).lane_markings())
    is_truck = np.array([sizes[s][2] in ("truck", "trailer", "bus", "coach")
                         for s in sid[order]], bool)
    kind = np.where(is_truck, int(AgentType.TRUCK), int(AgentType.CAR))
    meta = {
        "source": "sumo_highway",
        "frame_rate": HIGHWAY_RATE_HZ,
        "section_length_m": layout.section_len,
        "speed_limit_mps": layout.speed_limit,
    }
    if not layout.both_directions:
        cols_out = _table_columns(
            a, order, agent, recording, HIGHWAY_RATE_HZ,
            x=a["xc"][order] - lo, lane=lane_index,
            lane_sign=np.full(len(order), -1, np.int8), agent_type=kind,
            direction=np.full(len(order), 2, np.int8))
        meta.update({
            "lane_markings": {int(recording): layout.lane_markings()},
            "num_main_lanes": layout.lanes,
            "acceleration_lane": 0 if layout.on_ramp else None,
        })
    else:
        # highD's normalised frame, as `read_highd` gives the written files back: image
        # x, y (y down), then direction 2: (x, -y); direction 1: (-x, y).
        img = highd_image(layout)
        d1 = d_o == 1
        x_img = a["xc"][order] - lo
        y_img = img.y_top - a["yc"][order]
        ids = {d: np.asarray(carriageway_lane_ids(layout, d)) for d in (1, 2)}
        cols_out = _table_columns(
            a, order, agent, recording, HIGHWAY_RATE_HZ,
            x=np.where(d1, -x_img, x_img), y=np.where(d1, y_img, -y_img),
            heading=hl[order],
            lane=np.where(d1, ids[1][np.minimum(lane_index, len(ids[1]) - 1)],
                          ids[2][np.minimum(lane_index, len(ids[2]) - 1)]),
            lane_sign=np.where(d1, -1, 1).astype(np.int8), agent_type=kind,
            direction=d_o.astype(np.int8))
        meta.update({
            "lane_markings": {int(recording): {"upper": sorted(img.upper),
                                               "lower": sorted(-v for v in img.lower)}},
            "carriageways": {d: {
                "main_lanes": layout.carriageway(d).lanes,
                "lane_ids": [int(i) for i in ids[d]],
                "acceleration_lane": (int(ids[d][0]) if layout.carriageway(d).on_ramp
                                      else None)} for d in (1, 2)},
        })
    meta["sumo_ids"] = {int(new_id[i]): f"v{int(uniq[i])}" for i in range(len(uniq))}
    table = TrackTable(cols_out, meta)
    return table, lane_index


def _highway_counts(table: TrackTable, lane_index: np.ndarray,
                    layout: sc.HighwayLayout) -> dict[str, Any]:
    """Counts over the table; lane changes and merges from the SUMO lane index."""
    agent, typ, direction = table["agent"], table["agent_type"], table["direction"]
    same = np.r_[False, agent[1:] == agent[:-1]]
    change = same & np.r_[False, lane_index[1:] != lane_index[:-1]]
    ramp = np.isin(direction, [d for d in layout.directions if layout.carriageway(d).on_ramp])
    merge = change & np.r_[False, (lane_index[:-1] == 0) & ramp[:-1]]
    ids, first = np.unique(agent, return_index=True)
    trucks = int(np.sum(typ[first] == int(AgentType.TRUCK)))
    accel = table["accel"]
    counts = {
        "vehicles": len(ids),
        "cars": len(ids) - trucks,
        "trucks": trucks,
        "frames": int(table["frame"].max()) if len(table) else 0,
        "rows": len(table),
        "lane_changes": int(change.sum()),
        "merges_from_acceleration_lane": int(merge.sum()),
        "vehicles_changing_lane": int(len(np.unique(agent[change]))),
        "rows_braking_below_-1mps2": int(np.sum(accel < -1.0)),
        "rows_accelerating_above_0.5mps2": int(np.sum(accel > 0.5)),
        "min_speed_mps": float(table["speed"].min()) if len(table) else 0.0,
    }
    if layout.both_directions:
        for d in (1, 2):
            m = direction == d
            counts[f"vehicles_direction_{d}"] = len(np.unique(agent[m]))
            counts[f"lane_changes_direction_{d}"] = int(change[m].sum())
    return counts


# --------------------------------------------------------------------------- urban


URBAN_TYPE = {"passenger": AgentType.CAR, "bus": AgentType.BUS, "coach": AgentType.BUS,
              "truck": AgentType.TRUCK, "trailer": AgentType.TRUCK,
              "bicycle": AgentType.BICYCLE, "moped": AgentType.MOTORCYCLE,
              "motorcycle": AgentType.MOTORCYCLE, "pedestrian": AgentType.PEDESTRIAN}


def simulate_urban(minutes: float, seed: int, *, warmup_s: float = 60.0, recording: int = 1,
                   demand: sc.UrbanDemand | None = None, layout: sc.UrbanLayout | None = None,
                   lanechange_duration: float = 2.0, time_to_teleport_s: float = 120.0,
                   progress: bool = True,
                   keep_inputs: str | Path | None = None) -> TrackTable:
    """Simulate the signalised intersection; every agent in the map at 2 Hz.

    `time_to_teleport_s`: SUMO's --time-to-teleport, how long a vehicle may stand
    blocked before SUMO moves it on (default 120 s; SUMO's own is 300 s). The layout and
    demand are sized so it should not fire (see `counts["teleports"]`); it is a guard
    against a rare lock-up freezing the rest of a long recording.
    """
    _check_sumo()
    layout = layout or sc.UrbanLayout()
    demand = demand or sc.UrbanDemand()
    (rng_routes,) = _seeds(seed, 1)
    stride = int(round(1.0 / (URBAN_RATE_HZ * STEP_S)))
    n_frames = _num_frames(minutes, URBAN_RATE_HZ)
    n_warm = max(1, int(round(warmup_s / STEP_S)))
    n_steps = n_warm + (n_frames - 1) * stride  # frame 1 after step n_warm - 1
    total_s = n_steps * STEP_S

    def inputs(work: Path, end: float):
        net = sc.write_urban_network(layout, work)
        return (net, *sc.write_urban_routes(layout, demand, end, rng_routes, work))

    (raw, sizes, stats), route_summary, wall = _simulate_in_workdir(
        "urban", inputs, lambda cmd: _run_urban(cmd, n_warm, n_steps, stride, progress),
        seed=seed, total_s=total_s, lanechange_duration=lanechange_duration,
        extra_args=("--pedestrian.model", "striping",
                    "--time-to-teleport", str(time_to_teleport_s)),
        keep_inputs=keep_inputs,
        keep_names=("urban.nod.xml", "urban.edg.xml", "urban.con.xml", "urban.rou.xml",
                    "urban.sumocfg"))
    table = _urban_table(raw, sizes, recording)
    ids, first = np.unique(table["agent"], return_index=True)
    typ = table["agent_type"][first]
    counts = {"agents": len(ids), "rows": len(table),
              "frames": int(table["frame"].max()) if len(table) else 0}
    for t in AgentType:
        c = int(np.sum(typ == int(t)))
        if c:
            counts[t.name.lower()] = c
    _finish_meta(table, counts, stats, route_summary, {
        "scenario": "urban", "minutes": minutes, "seed": int(seed),
        "warmup_s": warmup_s, "recording": recording, "step_s": STEP_S,
        "lanechange_duration_s": lanechange_duration, "time_to_teleport_s": time_to_teleport_s,
        "layout": dataclasses.asdict(layout), "demand": dataclasses.asdict(demand),
    }, total_s, n_frames / URBAN_RATE_HZ, wall, warmup_s=n_warm * STEP_S)
    return table


def _run_urban(cmd, n_warm: int, n_steps: int, stride: int, progress: bool):
    rows: list[tuple] = []
    stats = {"colliding_vehicles": 0, "teleports": 0}

    def record(ls, v: _Vars, step: int) -> None:
        k = step - (n_warm - 1)
        if k >= 0 and k % stride == 0:
            frame = k // stride + 1
            _append_rows(rows, ls.vehicle.getAllSubscriptionResults(), frame, v)
            _append_rows(rows, ls.person.getAllSubscriptionResults(), frame, v,
                         accel=False)

    sizes = _step_simulation(cmd, n_steps, "urban", progress, stats, record, persons=True)
    return rows, sizes, stats


def _urban_table(rows, sizes, recording: int) -> TrackTable:
    a = _raw_arrays(rows, sizes)
    sid, frame = a["sid"], a["frame"]
    typ = np.array([int(URBAN_TYPE.get(sizes[s][2], AgentType.UNKNOWN)) for s in sid], np.int8)
    order = np.lexsort((frame, sid))
    s_o, f_o = sid[order], frame[order]
    agent, uniq, new_id = _renumber(s_o, f_o)
    speed = a["speed"][order]
    accel = a["accel"][order]
    # Persons: acceleration from speed differences at the recording rate.
    miss = np.isnan(accel)
    if miss.any():
        same_prev = np.r_[False, (s_o[1:] == s_o[:-1]) & (f_o[1:] == f_o[:-1] + 1)]
        dv = np.r_[0.0, np.diff(speed)] * URBAN_RATE_HZ
        accel = np.where(miss, np.where(same_prev, dv, 0.0), accel)
    cols_out = _table_columns(a, order, agent, recording, URBAN_RATE_HZ, accel=accel,
                              agent_type=typ[order])
    prefix = {True: "p", False: "v"}
    sumo_ids = {int(new_id[i]): prefix[sizes[int(u)][2] == "pedestrian"] + str(int(u))
                for i, u in enumerate(uniq)}
    meta = {"source": "sumo_urban", "frame_rate": URBAN_RATE_HZ, "sumo_ids": sumo_ids}
    return TrackTable(cols_out, meta).sorted()


# --------------------------------------------------------------------------- outputs


def _keep(work: Path, dest: str | Path, names) -> None:
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    for name in names:
        shutil.copyfile(work / name, dest / name)


def _summary(table: TrackTable, files: list[str]) -> dict[str, Any]:
    """simulation.json content: deterministic (no wall time, no temp paths)."""
    from cotdrive_jax.data.sumo_scenarios import sumo_version

    try:
        import importlib.metadata as md

        libsumo_version = md.version("libsumo")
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
        "sumo_version": sumo_version(),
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
    d = sc.HighwayDemand()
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
        kw["demand"] = sc.HighwayDemand(flow_per_lane=args.flow_per_lane,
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
