"""The simulated highway as SUMO files: layout (and its place in highD's image), network
XML, vehicle types, demand.

highway (`HighwayLayout`): two straight carriageways side by side, one per direction of
travel as in a highD recording, `median` metres apart. Each is built in the same "local"
frame: SUMO x east, y north, travel along +x (so +y is the driver's left), lanes
`lane_width` wide to the right of y = 0 (netconvert's default spreadType "right"), so
the lane lines sit at y = 0, -w, -2w, ... (y = 0 the median-side edge). Edges:

    up   (0 .. ramp_x)                       `lanes` lanes
    acc  (ramp_x .. ramp_x + accel_len)      `lanes` + 1 lanes, lane 0 = acceleration lane
    down (.. length)                         `lanes` lanes
    ramp (single lane, joins acc lane 0 at ramp_x, parallel for its last 100 m)

Without the ramp, `acc` has `lanes` lanes and `ramp` does not exist. The measurement
section (highD's ~420 m drone view) starts at the merge point, so the acceleration lane
and the merges are in view.

Direction 2 (highD's lower carriageway, eastbound, +x) lies in the local frame itself,
with the ids it always had (up, acc, down, ramp, start, merge, ...). Direction 1 (highD's
upper carriageway, westbound, -x; ids prefixed `d1_`) is its local layout turned by 180
degrees about (section centre x, median / 2): SUMO (x, y) = (2 x_c - x_l, median - y_l)
(`HighwayLayout.to_local`). Its lanes lie north of the median, y in [median, median +
lanes w], and its merge point and acceleration lane sit at the other end of the same
measurement section, which both carriageways share (the same x range, as in highD). Its
lane count, ramp (`opposite_lanes`, `opposite_on_ramp`) and demand are its own; by default
as direction 2's. `both_directions=False` builds direction 2 alone: the old
single-carriageway scene, the same files byte for byte.

`highway_network_xml` gives netconvert's input (sumo_scenarios.write_highway_network
builds highway.net.xml from it); `write_highway_routes` writes highway.rou.xml (vTypes
and one vehicle per departure, numpy-seeded).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import numpy as np

from cotdrive_jax.data import writers
from cotdrive_jax.data.sumo_files import fmt, poisson_times, write_xml


@dataclasses.dataclass(frozen=True)
class HighwayLayout:
    lanes: int = 3
    on_ramp: bool = True
    lane_width: float = 3.5
    ramp_x: float = 600.0  # merge point (start of the acceleration lane)
    accel_len: float = 250.0  # acceleration lane length
    length: float = 1700.0  # whole carriageway
    section_len: float = 420.0  # measurement section, starting at ramp_x
    speed_limit: float = 33.33  # m/s (120 km/h)
    ramp_speed: float = 22.22  # m/s (80 km/h)
    # The opposite carriageway (highD's upper one, drivingDirection 1), on as in highD.
    both_directions: bool = True
    opposite_lanes: int | None = None  # None: `lanes`
    opposite_on_ramp: bool | None = None  # None: `on_ramp`
    median: float = 4.5  # metres between the carriageways' median-side edges

    def __post_init__(self):
        for name, n in (("lanes", self.lanes), ("opposite_lanes", self.opposite_lanes)):
            if n is not None and not 1 <= n <= 8:
                raise ValueError(f"{name} must be in 1..8, got {n}")
        if self.section_start + self.section_len > self.length - 100:
            raise ValueError("measurement section must end at least 100 m before the road end")
        if not self.median > 0:
            raise ValueError(f"median must be > 0, got {self.median}")

    @property
    def section_start(self) -> float:
        return self.ramp_x

    @property
    def section_end(self) -> float:
        return self.section_start + self.section_len

    @property
    def section_centre(self) -> float:
        return self.section_start + 0.5 * self.section_len

    @property
    def num_section_lanes(self) -> int:
        """Lanes in the measurement section: main lanes plus the acceleration lane."""
        return self.lanes + int(self.on_ramp)

    def lane_markings(self) -> list[float]:
        """World y of the lane lines in view, left (y = 0) to right (most negative)."""
        return [-k * self.lane_width for k in range(self.num_section_lanes + 1)]

    @property
    def directions(self) -> tuple[int, ...]:
        """The highD drivingDirections simulated: (2, 1), or (2,) for one carriageway."""
        return (2, 1) if self.both_directions else (2,)

    def carriageway(self, direction: int) -> HighwayLayout:
        """One carriageway's layout in its local frame (`lanes`, `on_ramp` its own)."""
        one = {"both_directions": False, "opposite_lanes": None, "opposite_on_ramp": None}
        if direction == 2:
            return dataclasses.replace(self, **one)
        if direction != 1 or not self.both_directions:
            raise ValueError(f"no carriageway for drivingDirection {direction}")
        on_ramp = self.on_ramp if self.opposite_on_ramp is None else self.opposite_on_ramp
        return dataclasses.replace(self, lanes=self.opposite_lanes or self.lanes,
                                   on_ramp=bool(on_ramp), **one)

    def direction_of(self, y) -> np.ndarray:
        """drivingDirection (1 or 2) of SUMO y: north of the median's middle is 1."""
        y = np.asarray(y, np.float64)
        if not self.both_directions:
            return np.full(y.shape, 2, np.int8)
        return np.where(y > 0.5 * self.median, 1, 2).astype(np.int8)

    def to_local(self, direction, x, y, heading=None):
        """SUMO x, y (and heading, radians) -> that carriageway's local frame.

        The identity for direction 2; for direction 1 the 180-degree turn about (section
        centre, median / 2), which is its own inverse (so it also maps local -> SUMO).
        """
        d1 = np.asarray(direction) == 1
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        xl = np.where(d1, 2.0 * self.section_centre - x, x)
        yl = np.where(d1, self.median - y, y)
        if heading is None:
            return xl, yl
        h = np.asarray(heading, np.float64)
        return xl, yl, np.where(d1, (h + 2.0 * np.pi) % (2.0 * np.pi) - np.pi, h)


# Edge and node id prefix of each drivingDirection's carriageway.
DIRECTION_PREFIX = {2: "", 1: "d1_"}


def _carriageway_xml(cw: HighwayLayout, prefix: str, place) -> tuple[list, list, list]:
    """Node, edge and connection lines of one carriageway; `place(x, y)` -> SUMO x, y."""
    n, w, x0 = cw.lanes, cw.lane_width, cw.ramp_x
    x1 = x0 + cw.accel_len

    def pt(x, y):
        px, py = place(x, y)
        return f"{fmt(px)},{fmt(py)}"

    def node(name, x, y):
        px, py = place(x, y)
        return f'  <node id="{prefix}{name}" x="{fmt(px)}" y="{fmt(py)}"/>'

    nodes = [node("start", 0.0, 0.0), node("merge", x0, 0.0), node("accend", x1, 0.0),
             node("end", cw.length, 0.0)]
    acc_lanes = n + int(cw.on_ramp)
    sp = fmt(cw.speed_limit)
    up, acc, down, ramp = (prefix + e for e in ("up", "acc", "down", "ramp"))
    edges = [
        f'  <edge id="{up}" from="{prefix}start" to="{prefix}merge" numLanes="{n}" '
        f'speed="{sp}" width="{fmt(w)}"/>',
        f'  <edge id="{acc}" from="{prefix}merge" to="{prefix}accend" numLanes="{acc_lanes}" '
        f'speed="{sp}" width="{fmt(w)}"/>',
        f'  <edge id="{down}" from="{prefix}accend" to="{prefix}end" numLanes="{n}" '
        f'speed="{sp}" width="{fmt(w)}"/>',
    ]
    shift = int(cw.on_ramp)
    cons = []
    for i in range(n):
        cons.append(f'  <connection from="{up}" to="{acc}" fromLane="{i}" toLane="{i + shift}"/>')
        cons.append(f'  <connection from="{acc}" to="{down}" fromLane="{i + shift}" '
                    f'toLane="{i}"/>')
    if cw.on_ramp:
        # The ramp's left edge line ends on the road's right edge (y = -n w), parallel to
        # the road for its last 100 m, so its lane continues straight into acc lane 0.
        yr = -n * w
        rx0 = max(x0 - 350.0, 10.0)
        nodes.append(node("rampstart", rx0, yr - 35.0))
        shape = f"{pt(rx0, yr - 35.0)} {pt(x0 - 100.0, yr - 1.0)} {pt(x0 - 20.0, yr)} {pt(x0, yr)}"
        edges.append(
            f'  <edge id="{ramp}" from="{prefix}rampstart" to="{prefix}merge" numLanes="1" '
            f'speed="{fmt(cw.ramp_speed)}" width="{fmt(w)}" shape="{shape}"/>'
        )
        cons.append(f'  <connection from="{ramp}" to="{acc}" fromLane="0" toLane="0"/>')
    return nodes, edges, cons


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


def highd_image(layout: HighwayLayout) -> HighdImage:
    """The image placement of a two-carriageway layout: the topmost line at image y
    `writers.UPPER_TOP_Y`, as the writer lays out a single carriageway."""
    w, m = layout.lane_width, layout.median
    n1 = layout.carriageway(1).num_section_lanes
    n2 = layout.carriageway(2).num_section_lanes
    y_top = m + n1 * w + writers.UPPER_TOP_Y
    upper = [y_top - (m + k * w) for k in range(n1, -1, -1)]
    lower = [y_top + k * w for k in range(n2 + 1)]
    return HighdImage(y_top, upper, lower, len(upper) + 2)


def carriageway_lane_ids(layout: HighwayLayout, direction: int) -> list[int]:
    """highD laneIds of a carriageway's section lanes, SUMO lane index order (0 first =
    rightmost: the acceleration lane with a ramp), for a two-carriageway layout."""
    n = layout.carriageway(direction).num_section_lanes
    if direction == 1:
        return [2 + j for j in range(n)]  # the top strip is direction 1's rightmost lane
    first_lower = highd_image(layout).first_lower
    return [first_lower + (n - 1 - j) for j in range(n)]


def highway_network_xml(layout: HighwayLayout) -> tuple[list[str], list[str], list[str]]:
    """Plain nodes, edges and connections XML lines of the highway (netconvert's input).

    Direction 2's carriageway first (as it always was), then with `both_directions`
    direction 1's, turned about the section centre (`HighwayLayout.to_local`).
    """
    nodes, edges, cons = ["<nodes>"], ["<edges>"], ["<connections>"]
    for d in layout.directions:
        def place(x, y, d=d):
            px, py = layout.to_local(d, x, y)
            return float(px), float(py)

        part = _carriageway_xml(layout.carriageway(d), DIRECTION_PREFIX[d], place)
        for lines, new in zip((nodes, edges, cons), part, strict=True):
            lines += new
    nodes.append("</nodes>")
    edges.append("</edges>")
    cons.append("</connections>")
    return nodes, edges, cons


@dataclasses.dataclass(frozen=True)
class HighwayDemand:
    # 3 lanes + ramp measured free of stop-and-go up to 1100; 6 lanes at 900 run at
    # ~23 m/s (the left lanes carry most of the flow).
    flow_per_lane: float = 900.0  # veh/h per main lane at the upstream end
    ramp_flow: float = 300.0  # veh/h on the on-ramp
    truck_share: float = 0.15
    num_car_types: int = 16
    num_truck_types: int = 6


# Per-type parameter ranges (uniform draws, one per vType). IDM: accel = a, decel = b,
# tau = T, minGap = s0; LC2013 weights lc*.
CAR_RANGES = {
    "length": (3.9, 5.2), "width": (1.7, 2.05), "minGap": (1.5, 2.5), "accel": (1.2, 2.4),
    "decel": (2.5, 3.8), "tau": (0.6, 1.4), "speedFactorMean": (0.98, 1.12),
    "lcStrategic": (0.5, 2.0), "lcSpeedGain": (0.4, 2.5), "lcCooperative": (0.2, 1.0),
    # lcAssertive: SUMO's default 1 (and 0.8-2.5 here) let merging vehicles stall at the
    # end of the acceleration lane while the main lane queued behind them (stop-and-go at
    # 1000 veh/h/lane); 2-5 cured that but its small-gap cut-ins made IDM followers brake
    # below -4 m/s^2 in 0.2 % of rows; 1.2-3 (with lcSpeedGainRight below) has neither.
    "lcAssertive": (1.2, 3.0), "lcKeepRight": (0.5, 2.0),
    # SUMO's default 0.1 (changing right for speed needs 10x the gain) crowds the left
    # lanes to capacity on wide roads (measured on 6 lanes: mean speed 18.8 -> 22.5 m/s).
    "lcSpeedGainRight": (0.5, 1.0),
}


TRUCK_RANGES = {
    "length": (10.0, 18.5), "width": (2.45, 2.6), "minGap": (2.0, 3.0), "accel": (0.5, 1.0),
    "decel": (2.0, 3.0), "tau": (1.3, 2.2), "maxSpeed": (22.0, 25.5),
    "lcStrategic": (1.0, 1.0), "lcSpeedGain": (0.1, 0.6), "lcCooperative": (0.5, 1.0),
    "lcAssertive": (1.5, 3.0), "lcKeepRight": (1.0, 3.0), "lcSpeedGainRight": (0.5, 1.0),
}
_LC = ("lcStrategic", "lcSpeedGain", "lcCooperative", "lcAssertive", "lcKeepRight",
       "lcSpeedGainRight")


def highway_vtypes(rng: np.random.Generator, demand: HighwayDemand) -> list[str]:
    """IDM cars and trucks with spread sizes, desired speeds and lane-change temper.

    Each type draws its own length/width, IDM parameters and LC2013 lane-change weights
    (lcStrategic, lcSpeedGain, lcCooperative, lcAssertive, lcKeepRight) from
    CAR_RANGES / TRUCK_RANGES; SUMO then draws each vehicle's desired-speed factor from
    the type's `speedFactor` distribution.
    """
    out = []
    for kind, n, rg in (("car", demand.num_car_types, CAR_RANGES),
                        ("truck", demand.num_truck_types, TRUCK_RANGES)):
        for i in range(n):
            d = {k: float(rng.uniform(*v)) for k, v in rg.items()}
            if kind == "car":
                extra = (f'vClass="passenger" height="1.50" emergencyDecel="9.00" '
                         f'speedFactor="normc({fmt(d["speedFactorMean"])},0.10,0.75,1.35)"')
            else:
                extra = (f'vClass="truck" guiShape="truck" height="3.80" emergencyDecel="7.00" '
                         f'maxSpeed="{fmt(d["maxSpeed"])}" '
                         'speedFactor="normc(1.00,0.04,0.85,1.10)"')
            lc = " ".join(f'{k}="{fmt(d[k])}"' for k in _LC)
            out.append(
                f'  <vType id="{kind}{i}" {extra} carFollowModel="IDM" '
                f'length="{fmt(d["length"])}" width="{fmt(d["width"])}" '
                f'minGap="{fmt(d["minGap"])}" '
                f'accel="{fmt(d["accel"])}" decel="{fmt(d["decel"])}" tau="{fmt(d["tau"])}" '
                f'delta="4" {lc}/>'
            )
    return out


def _carriageway_departures(cw: HighwayLayout, demand: HighwayDemand, types: HighwayDemand,
                            duration: float, rng: np.random.Generator, prefix: str,
                            lines: list[str]) -> list[tuple]:
    """One carriageway's routes (appended to `lines`) and its departures, from `rng`.

    Departures: (time, stream, route, vType, is_truck), in time order; vType indices
    are drawn among `types`' car and truck types.
    """
    lines.append(f'  <route id="{prefix}main" edges="{prefix}up {prefix}acc {prefix}down"/>')
    streams = [(f"{prefix}main", demand.flow_per_lane * cw.lanes)]
    if cw.on_ramp:
        lines.append(f'  <route id="{prefix}onramp" edges="{prefix}ramp {prefix}acc '
                     f'{prefix}down"/>')
        streams.append((f"{prefix}onramp", demand.ramp_flow))
    deps = []
    for si, (route, flow) in enumerate(streams):
        for t in poisson_times(rng, flow / 3600.0, duration):
            deps.append((float(t), si, route))
    deps.sort(key=lambda d: (d[0], d[1]))
    truck = rng.random(len(deps)) < demand.truck_share
    car_k = rng.integers(types.num_car_types, size=len(deps))
    truck_k = rng.integers(types.num_truck_types, size=len(deps))
    return [(t, si, route, f"truck{truck_k[k]}" if truck[k] else f"car{car_k[k]}",
             bool(truck[k])) for k, (t, si, route) in enumerate(deps)]


def write_highway_routes(layout: HighwayLayout, demand: HighwayDemand, duration: float,
                         rng: np.random.Generator, workdir: Path, *,
                         opposite_demand: HighwayDemand | None = None,
                         opposite_rng: np.random.Generator | None = None) -> tuple[Path, dict]:
    """vTypes and one `<vehicle>` per departure, for each carriageway of `layout`.

    Direction 2 draws its types and departures from `rng` exactly as the single
    carriageway always did; direction 1 (with `both_directions`) draws its departures
    from `opposite_rng` with `opposite_demand` (default `demand`: its flows and truck
    share), among the same vehicle types. Vehicles are numbered v0, v1, ... in departure
    order over both. Returns the route file and a summary (departures, trucks, ramp
    departures; per direction with two).
    """
    lines = ["<routes>", *highway_vtypes(rng, demand)]
    per_dir = {2: _carriageway_departures(layout.carriageway(2), demand, demand, duration,
                                          rng, DIRECTION_PREFIX[2], lines)}
    if layout.both_directions:
        if opposite_rng is None:
            raise ValueError("two carriageways need opposite_rng for direction 1's demand")
        per_dir[1] = _carriageway_departures(
            layout.carriageway(1), opposite_demand or demand, demand, duration, opposite_rng,
            DIRECTION_PREFIX[1], lines)
    order = {d: i for i, d in enumerate(layout.directions)}
    deps = sorted(((*dep, d) for d, ds in per_dir.items() for dep in ds),
                  key=lambda e: (e[0], order[e[5]], e[1]))
    for k, (t, _si, route, vtype, _truck, _d) in enumerate(deps):
        lane = "free" if route.endswith("main") else "0"
        lines.append(f'  <vehicle id="v{k}" type="{vtype}" route="{route}" depart="{t:.1f}" '
                     f'departLane="{lane}" departSpeed="max"/>')
    lines.append("</routes>")
    path = write_xml(lines, Path(workdir) / "highway.rou.xml")
    summary = {"departures": len(deps), "departures_trucks": sum(e[4] for e in deps),
               "departures_ramp": sum(1 for e in deps if e[2].endswith("onramp"))}
    if layout.both_directions:
        for d in sorted(per_dir):
            summary[f"departures_direction_{d}"] = len(per_dir[d])
    return path, summary
