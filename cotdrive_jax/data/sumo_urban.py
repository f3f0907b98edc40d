"""The simulated intersection as SUMO files: layout, network XML, vehicle types, demand.

urban (`UrbanLayout`): one signalised 4-arm intersection (actuated traffic light program
from netconvert), `lanes_per_arm` lanes each way (the leftmost inbound one for left turns
only) plus a bike lane and a sidewalk on every arm, zebra crossings on all four arms;
cars, buses, trucks, bicycles and pedestrians (see `write_urban_network` for why the lanes
are assigned and `UrbanDemand` for the demand).

`urban_network_xml` gives netconvert's input and options (sumo_scenarios.
write_urban_network builds urban.net.xml from them); `write_urban_routes` writes
urban.rou.xml (vehicles on arm-to-arm routes and walking persons, numpy-seeded).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from cotdrive_jax.data.sumo_files import fmt, poisson_times, write_xml


@dataclasses.dataclass(frozen=True)
class UrbanLayout:
    arm_len: float = 150.0  # centre to the end of each arm
    lanes_per_arm: int = 2  # vehicle lanes per direction; the leftmost inbound: left only
    speed_limit: float = 13.89  # m/s (50 km/h)
    sidewalk_width: float = 2.5
    bike_lane_width: float = 1.5
    # Signal control (netconvert --tls.default-type): "actuated" extends a green while
    # vehicles keep arriving on it and ends it early when its approaches are empty
    # (measured cycle ~30 s at the default demand); "static" runs a fixed 90 s cycle.
    tls_type: str = "actuated"
    # Seconds of protected left-turn green after each main green (netconvert
    # --tls.left-green.time); 0: lefts are permissive only, yielding to oncoming traffic
    # from their own lane. Protected lefts (6 s: 5 s minimum each even with nobody
    # waiting) lengthened the actuated cycle from ~30 s to ~45 s and the share of
    # stopped vehicles from 15-19 % to 28-35 % (10 min, default demand, seeds 1-3).
    left_green_s: int = 0

    def __post_init__(self):
        if self.lanes_per_arm < 1:
            raise ValueError(f"lanes_per_arm must be >= 1, got {self.lanes_per_arm}")
        if self.tls_type not in ("static", "actuated", "delay_based"):
            raise ValueError(f"tls_type must be static, actuated or delay_based, got "
                             f"{self.tls_type!r}")


ARMS = ("N", "E", "S", "W")
# Driving on the right: seen from an approach arm, where each movement leads.
TURNS = {"right": 3, "straight": 2, "left": 1}  # ARMS index offset of the exit arm


def _exit_arm(arm: str, turn: str) -> str:
    """The arm a vehicle coming in on `arm` leaves by, turning `turn`."""
    return ARMS[(ARMS.index(arm) + TURNS[turn]) % 4]


def urban_network_xml(layout: UrbanLayout) -> tuple[list[str], list[str], list[str],
                                                      tuple[str, ...]]:
    """4-arm signalised intersection with sidewalks, bike lanes and crossings: plain
    nodes, edges and connections XML lines and netconvert's options for them.

    Lane use on every approach (SUMO lane 0 is the sidewalk, 1 the bike lane, then the
    vehicle lanes from the right), written to `urban.con.xml`: with two or more vehicle
    lanes the leftmost is a dedicated left-turn lane and the others go straight, the
    rightmost also turning right (one lane: all three movements); cyclists go right or
    straight. Before (every lane guessed by netconvert: shared left/straight lanes, and
    cyclists turning left from the bike lane across all car lanes) left-turners and
    cyclists waited inside the junction for each other and the crossing locked up within
    minutes: 95 % of vehicles stopped, teleports. A waiting left-turner now blocks only
    its own lane, and netconvert keeps the junction clear (no vehicle enters it without
    room behind it).
    """
    a = layout.arm_len
    xy = {"N": (0.0, a), "E": (a, 0.0), "S": (0.0, -a), "W": (-a, 0.0)}
    nodes = ["<nodes>", '  <node id="C" x="0.00" y="0.00" type="traffic_light"/>']
    for arm, (x, y) in xy.items():
        nodes.append(f'  <node id="{arm}" x="{fmt(x)}" y="{fmt(y)}"/>')
    nodes.append("</nodes>")
    edges = ["<edges>"]
    for arm in ARMS:
        for fr, to in ((arm, "C"), ("C", arm)):
            edges.append(
                f'  <edge id="{fr}{to}" from="{fr}" to="{to}" numLanes="{layout.lanes_per_arm}" '
                f'speed="{fmt(layout.speed_limit)}" sidewalkWidth="{fmt(layout.sidewalk_width)}" '
                f'bikeLaneWidth="{fmt(layout.bike_lane_width)}"/>'
            )
    edges.append("</edges>")
    bike, first, last = 1, 2, 1 + layout.lanes_per_arm  # SUMO lane indices
    straight_lanes = list(range(first, last)) if last > first else [first]
    cons = ["<connections>"]
    for arm in ARMS:
        right, straight, left = (_exit_arm(arm, t) for t in ("right", "straight", "left"))
        links = [(bike, right, bike), (bike, straight, bike), (first, right, first),
                 *[(k, straight, k) for k in straight_lanes], (last, left, last)]
        for fr_lane, to, to_lane in links:
            cons.append(f'  <connection from="{arm}C" to="C{to}" fromLane="{fr_lane}" '
                        f'toLane="{to_lane}"/>')
    cons.append("</connections>")
    options = ("--crossings.guess", "true", "--walkingareas", "true",
               "--tls.default-type", layout.tls_type,
               "--tls.left-green.time", str(int(layout.left_green_s)),
               "--default.junctions.keep-clear", "true",
               "--junctions.corner-detail", "5")
    return nodes, edges, cons, options


@dataclasses.dataclass(frozen=True)
class UrbanDemand:
    # Per hour entering the map, spread evenly over the four arms (origins uniform).
    # 800 cars/h + buses and trucks is ~220 veh/h per two-lane approach: busy, not
    # congested (measured over 30 min: 10-25 % of vehicles stopped in most minutes, no
    # teleports; 1100 cars/h still flows, the old default that locked up the old layout).
    cars_per_h: float = 800.0
    buses_per_h: float = 40.0
    trucks_per_h: float = 30.0
    bikes_per_h: float = 240.0
    peds_per_h: float = 480.0
    # Share of vehicles turning right, going straight, turning left (cyclists: right or
    # straight, in proportion).
    turn_shares: tuple[float, float, float] = (0.25, 0.5, 0.25)


URBAN_VTYPES = [
    '  <vType id="car" vClass="passenger" length="4.60" width="1.85" height="1.50" '
    'minGap="2.00" accel="2.60" decel="4.50" sigma="0.5" '
    'speedFactor="normc(1.00,0.10,0.70,1.30)"/>',
    '  <vType id="bus" vClass="bus" length="12.00" width="2.55" height="3.20" minGap="2.50" '
    'accel="1.20" decel="4.00" sigma="0.5"/>',
    '  <vType id="truck" vClass="truck" length="9.00" width="2.50" height="3.50" '
    'minGap="2.50" accel="1.10" decel="4.00" sigma="0.5"/>',
    '  <vType id="bike" vClass="bicycle" length="1.75" width="0.65" height="1.70" '
    'minGap="0.50" speedFactor="normc(1.00,0.15,0.60,1.40)"/>',
    '  <vType id="ped" vClass="pedestrian" length="0.30" width="0.55" height="1.75" '
    'speedFactor="normc(1.00,0.15,0.60,1.40)"/>',
]


def write_urban_routes(layout: UrbanLayout, demand: UrbanDemand, duration: float,
                       rng: np.random.Generator, workdir: Path) -> tuple[Path, dict]:
    """Vehicles on arm-to-arm routes and walking persons.

    Motor vehicles turn right / go straight / turn left with `demand.turn_shares`,
    cyclists go right or straight (no bike lane leads to a left turn), pedestrians walk
    from any arm to any other.
    """
    lines = ["<routes>", *URBAN_VTYPES]
    streams = [("car", demand.cars_per_h), ("bus", demand.buses_per_h),
               ("truck", demand.trucks_per_h), ("bike", demand.bikes_per_h),
               ("ped", demand.peds_per_h)]
    deps = []
    for si, (kind, rate) in enumerate(streams):
        for t in poisson_times(rng, rate / 3600.0, duration):
            deps.append((float(t), si, kind))
    deps.sort(key=lambda d: (d[0], d[1]))
    n = len(deps)
    kinds = np.array([d[2] for d in deps])
    o = rng.integers(4, size=n)
    shares = np.asarray(demand.turn_shares, np.float64)
    if shares.shape != (3,) or (shares < 0).any() or shares.sum() <= 0:
        raise ValueError(f"turn_shares must be 3 non-negative shares, got "
                         f"{demand.turn_shares}")
    bike_shares = np.r_[shares[:2], 0.0]
    bike_shares = bike_shares / bike_shares.sum() if bike_shares.sum() > 0 else \
        np.array([0.0, 1.0, 0.0])
    u = rng.random(n)
    turn = np.where(kinds == "bike",
                    np.searchsorted(np.cumsum(bike_shares), u * bike_shares.sum(), "right"),
                    np.searchsorted(np.cumsum(shares), u * shares.sum(), "right"))
    turn = np.minimum(turn, 2)
    offset = np.array([TURNS["right"], TURNS["straight"], TURNS["left"]])[turn]
    d = np.where(kinds == "ped", (o + 1 + rng.integers(3, size=n)) % 4, (o + offset) % 4)
    arm_usable = layout.arm_len - 15.0  # stay clear of the junction area
    pos0 = rng.uniform(2.0, arm_usable, size=n)
    pos1 = rng.uniform(2.0, arm_usable, size=n)
    counts: dict[str, int] = {}
    moves: dict[str, int] = {}
    for k, (t, _si, kind) in enumerate(deps):
        fr, to = ARMS[o[k]], ARMS[d[k]]
        counts[kind] = counts.get(kind, 0) + 1
        if kind == "ped":
            lines.append(
                f'  <person id="p{k}" type="ped" depart="{t:.1f}" departPos="{fmt(pos0[k])}">'
                f'<walk from="{fr}C" to="C{to}" arrivalPos="{fmt(pos1[k])}"/></person>'
            )
        else:
            name = ("right", "straight", "left")[turn[k]]
            moves[name] = moves.get(name, 0) + 1
            lines.append(
                f'  <vehicle id="v{k}" type="{kind}" depart="{t:.1f}" departLane="best" '
                f'departSpeed="max"><route edges="{fr}C C{to}"/></vehicle>'
            )
    lines.append("</routes>")
    path = write_xml(lines, Path(workdir) / "urban.rou.xml")
    summary = {f"departures_{k}": v for k, v in sorted(counts.items())}
    summary.update({f"departures_turning_{k}": v for k, v in sorted(moves.items())})
    return path, summary
