"""The simulated intersection: SUMO -> every agent in the map at 2 Hz, as ApolloScape.

urban: 0.1 s steps, recorded every 5th step (2 Hz) after `warmup_s` (60 s) of warm-up;
every vehicle, cyclist and pedestrian in the network is recorded (the whole 300 m x 300 m
map is "in view"). The crossing is actuated with dedicated left-turn lanes
(`sumo_scenarios.write_urban_network`) so traffic keeps flowing for any duration; SUMO's
--time-to-teleport is 120 s (`counts["teleports"]` says whether it ever fired).

The returned TrackTable (tracks.py conventions): SUMO map frame (x east, y north,
metres), lane -1 / lane_sign 0; persons' accelerations from speed differences at the
recording rate. Counts in meta["counts"]. Deterministic for a seed (numpy demand and
SUMO's --seed).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from cotdrive_jax.data import sumo_scenarios as sc
from cotdrive_jax.data.sumo_run import (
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
from cotdrive_jax.data.sumo_urban import UrbanDemand, UrbanLayout, write_urban_routes
from cotdrive_jax.data.tracks import AgentType, TrackTable

URBAN_RATE_HZ = 2.0


URBAN_TYPE = {"passenger": AgentType.CAR, "bus": AgentType.BUS, "coach": AgentType.BUS,
              "truck": AgentType.TRUCK, "trailer": AgentType.TRUCK,
              "bicycle": AgentType.BICYCLE, "moped": AgentType.MOTORCYCLE,
              "motorcycle": AgentType.MOTORCYCLE, "pedestrian": AgentType.PEDESTRIAN}


def simulate_urban(minutes: float, seed: int, *, warmup_s: float = 60.0, recording: int = 1,
                   demand: UrbanDemand | None = None, layout: UrbanLayout | None = None,
                   lanechange_duration: float = 2.0, time_to_teleport_s: float = 120.0,
                   progress: bool = True,
                   keep_inputs: str | Path | None = None) -> TrackTable:
    """Simulate the signalised intersection; every agent in the map at 2 Hz.

    `time_to_teleport_s`: SUMO's --time-to-teleport, how long a vehicle may stand
    blocked before SUMO moves it on (default 120 s; SUMO's own is 300 s). The layout and
    demand are sized so it should not fire (see `counts["teleports"]`); it is a guard
    against a rare lock-up freezing the rest of a long recording.
    """
    check_sumo()
    layout = layout or UrbanLayout()
    demand = demand or UrbanDemand()
    (rng_routes,) = seed_generators(seed, 1)
    stride = int(round(1.0 / (URBAN_RATE_HZ * STEP_S)))
    n_frames = num_frames(minutes, URBAN_RATE_HZ)
    n_warm = max(1, int(round(warmup_s / STEP_S)))
    n_steps = n_warm + (n_frames - 1) * stride  # frame 1 after step n_warm - 1
    total_s = n_steps * STEP_S

    def inputs(work: Path, end: float):
        net = sc.write_urban_network(layout, work)
        return (net, *write_urban_routes(layout, demand, end, rng_routes, work))

    (raw, sizes, stats), route_summary, wall = simulate_in_workdir(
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
    finish_meta(table, counts, stats, route_summary, {
        "scenario": "urban", "minutes": minutes, "seed": int(seed),
        "warmup_s": warmup_s, "recording": recording, "step_s": STEP_S,
        "lanechange_duration_s": lanechange_duration, "time_to_teleport_s": time_to_teleport_s,
        "layout": dataclasses.asdict(layout), "demand": dataclasses.asdict(demand),
    }, total_s, n_frames / URBAN_RATE_HZ, wall, warmup_s=n_warm * STEP_S)
    return table


def _run_urban(cmd, n_warm: int, n_steps: int, stride: int, progress: bool):
    rows: list[tuple] = []
    stats = {"colliding_vehicles": 0, "teleports": 0}

    def record(ls, v: SubscribedVars, step: int) -> None:
        k = step - (n_warm - 1)
        if k >= 0 and k % stride == 0:
            frame = k // stride + 1
            append_rows(rows, ls.vehicle.getAllSubscriptionResults(), frame, v)
            append_rows(rows, ls.person.getAllSubscriptionResults(), frame, v,
                         accel=False)

    sizes = step_simulation(cmd, n_steps, "urban", progress, stats, record, persons=True)
    return rows, sizes, stats


def _urban_table(rows, sizes, recording: int) -> TrackTable:
    a = raw_arrays(rows, sizes)
    sid, frame = a["sid"], a["frame"]
    typ = np.array([int(URBAN_TYPE.get(sizes[s][2], AgentType.UNKNOWN)) for s in sid], np.int8)
    order = np.lexsort((frame, sid))
    s_o, f_o = sid[order], frame[order]
    agent, uniq, new_id = renumber(s_o, f_o)
    speed = a["speed"][order]
    accel = a["accel"][order]
    # Persons: acceleration from speed differences at the recording rate.
    miss = np.isnan(accel)
    if miss.any():
        same_prev = np.r_[False, (s_o[1:] == s_o[:-1]) & (f_o[1:] == f_o[:-1] + 1)]
        dv = np.r_[0.0, np.diff(speed)] * URBAN_RATE_HZ
        accel = np.where(miss, np.where(same_prev, dv, 0.0), accel)
    cols_out = table_columns(a, order, agent, recording, URBAN_RATE_HZ, accel=accel,
                              agent_type=typ[order])
    prefix = {True: "p", False: "v"}
    sumo_ids = {int(new_id[i]): prefix[sizes[int(u)][2] == "pedestrian"] + str(int(u))
                for i, u in enumerate(uniq)}
    meta = {"source": "sumo_urban", "frame_rate": URBAN_RATE_HZ, "sumo_ids": sumo_ids}
    return TrackTable(cols_out, meta).sorted()
