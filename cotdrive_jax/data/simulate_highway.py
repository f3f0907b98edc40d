"""The simulated highway: SUMO -> the measurement section's tracks at 10 Hz, as highD.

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
Counts in meta["counts"] (per direction too: vehicles_direction_1, ...). Deterministic
for a seed: the seed feeds numpy (demand, vehicle types, disturbances; direction 2 draws
the same numbers as the single carriageway did, direction 1 its own) and SUMO's --seed.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from cotdrive_jax.data import sumo_scenarios as sc
from cotdrive_jax.data.sumo_highway import (
    HighwayDemand,
    HighwayLayout,
    carriageway_lane_ids,
    highd_image,
    write_highway_routes,
)
from cotdrive_jax.data.sumo_run import (
    SECTION_POI,
    SECTION_POI_MARGIN_M,
    STEP_S,
    SubscribedVars,
    append_rows,
    check_sumo,
    finish_meta,
    num_frames,
    raw_arrays,
    renumber,
    seed_generators,
    simulate_in_workdir,
    step_simulation,
    table_columns,
)
from cotdrive_jax.data.tracks import AgentType, TrackTable

HIGHWAY_RATE_HZ = 10.0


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


def plan_slowdowns(rng: np.random.Generator, layout: HighwayLayout, warmup_s: float,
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


def simulate_highway(minutes: float, seed: int, lanes: int = 3, on_ramp: bool = True, *,
                     both_directions: bool = True, opposite_lanes: int | None = None,
                     opposite_on_ramp: bool | None = None, warmup_s: float = 120.0,
                     recording: int = 1, demand: HighwayDemand | None = None,
                     opposite_demand: HighwayDemand | None = None,
                     layout: HighwayLayout | None = None, slowdowns: bool = True,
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
    check_sumo()
    layout = layout or HighwayLayout(lanes=lanes, on_ramp=on_ramp,
                                        both_directions=both_directions,
                                        opposite_lanes=opposite_lanes,
                                        opposite_on_ramp=opposite_on_ramp)
    demand = demand or HighwayDemand()
    opposite_demand = (opposite_demand or demand) if layout.both_directions else None
    # Direction 2 draws from the first two streams, as the single carriageway always did.
    rng_routes, rng_events, rng_routes_1, rng_events_1 = seed_generators(seed, 4)
    n_frames = num_frames(minutes, HIGHWAY_RATE_HZ)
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
        return (net, *write_highway_routes(
            layout, demand, end, rng_routes, work, opposite_demand=opposite_demand,
            opposite_rng=rng_routes_1 if layout.both_directions else None))

    (raw, sizes, stats), route_summary, wall = simulate_in_workdir(
        "highway", inputs, lambda cmd: _run_highway(cmd, layout, n_warm, n_steps, events,
                                                    progress),
        seed=seed, total_s=total_s, lanechange_duration=lanechange_duration,
        keep_inputs=keep_inputs,
        keep_names=("highway.nod.xml", "highway.edg.xml", "highway.con.xml",
                    "highway.rou.xml", "highway.sumocfg"))
    table, lane_index = _highway_table(raw, sizes, layout, recording)
    finish_meta(table, _highway_counts(table, lane_index, layout), stats, route_summary, {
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


def _section_view(layout: HighwayLayout) -> tuple[float, float, float]:
    """(x, y, radius) of a circle around the measurement section of every carriageway."""
    w = layout.lane_width
    y_lo = -layout.carriageway(2).num_section_lanes * w
    y_hi = (layout.median + layout.carriageway(1).num_section_lanes * w
            if layout.both_directions else 0.0)
    radius = float(np.hypot(0.5 * layout.section_len, 0.5 * (y_hi - y_lo)))
    return layout.section_centre, 0.5 * (y_lo + y_hi), radius + SECTION_POI_MARGIN_M


def _run_highway(cmd, layout: HighwayLayout, n_warm: int, n_steps: int,
                 events: list[Slowdown], progress: bool):
    lo, hi = layout.section_start, layout.section_end
    rows: list[tuple] = []
    pending = sorted(events, key=lambda e: e.step)
    actions: list[tuple[int, str, str, float]] = []  # (step, kind, vid, value)
    stats = {"colliding_vehicles": 0, "teleports": 0, "slowdown_events": 0}

    def record(ls, v: SubscribedVars, step: int) -> None:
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
            append_rows(rows, ls.poi.getContextSubscriptionResults(SECTION_POI), frame, v,
                         x_range=(lo, hi))

    sizes = step_simulation(cmd, n_steps, "highway", progress, stats, record,
                             view=_section_view(layout))
    return rows, sizes, stats


def _start_slowdown(ls, ev: Slowdown, everyone: dict, layout: HighwayLayout, step: int,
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


def lane_from_y(y: np.ndarray, markings: list[float]) -> np.ndarray:
    """Lane index (0 = rightmost, as SUMO) of world y, from the lane lines (left to right)."""
    m = -np.asarray(markings, np.float64)  # ascending
    n_lanes = len(m) - 1
    from_left = np.clip(np.searchsorted(m, -np.asarray(y, np.float64)) - 1, 0, n_lanes - 1)
    return (n_lanes - 1 - from_left).astype(np.int32)


def _highway_table(rows, sizes, layout: HighwayLayout,
                   recording: int) -> tuple[TrackTable, np.ndarray]:
    """(table, SUMO lane index per table row: 0 = its carriageway's rightmost lane)."""
    a = raw_arrays(rows, sizes)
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
    agent, uniq, new_id = renumber(sid[order], frame[order])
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
        cols_out = table_columns(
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
        cols_out = table_columns(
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
                    layout: HighwayLayout) -> dict[str, Any]:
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
