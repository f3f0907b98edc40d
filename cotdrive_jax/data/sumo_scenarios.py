"""SUMO scenario files for the simulated scenes: networks, vehicle types, demand, configs.

Everything here writes plain SUMO XML from numpy-seeded choices and runs `netconvert`;
nothing runs a simulation (that is `simulate.py`). Two scenarios:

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

urban (`UrbanLayout`): one signalised 4-arm intersection (actuated traffic light program
from netconvert), `lanes_per_arm` lanes each way (the leftmost inbound one for left turns
only) plus a bike lane and a sidewalk on every arm, zebra crossings on all four arms;
cars, buses, trucks, bicycles and pedestrians (see `write_urban_network` for why the lanes
are assigned and `UrbanDemand` for the demand).

Binaries are found via the `sumo` package (eclipse-sumo wheel), then $SUMO_HOME/bin, then
PATH; `find_binary` raises `SumoNotFoundError` saying how to install them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

INSTALL_HINT = (
    "install SUMO with `pip install eclipse-sumo libsumo` (or a system SUMO and set "
    "SUMO_HOME to its folder)"
)


class SumoNotFoundError(RuntimeError):
    """SUMO binaries or libsumo could not be found."""


# --------------------------------------------------------------------------- lookup


def _sumo_package_home() -> str | None:
    """SUMO_HOME of the eclipse-sumo wheel (`import sumo`), None if not installed."""
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError:
        return None
    home = getattr(sumo, "SUMO_HOME", None)
    return str(home) if home else None


def sumo_homes() -> list[Path]:
    """Candidate SUMO homes, in lookup order: the sumo package, then $SUMO_HOME."""
    homes = []
    pkg = _sumo_package_home()
    if pkg:
        homes.append(Path(pkg))
    env = os.environ.get("SUMO_HOME")
    if env:
        homes.append(Path(env))
    return homes


def find_binary(name: str) -> str:
    """Absolute path of a SUMO binary (`sumo`, `netconvert`, ...)."""
    for home in sumo_homes():
        for cand in (home / "bin" / name, home / "bin" / f"{name}.exe"):
            if cand.is_file() and os.access(cand, os.X_OK):
                return str(cand)
    found = shutil.which(name)
    if found:
        return found
    env = os.environ.get("SUMO_HOME")
    where = f"SUMO_HOME={env!r} has no bin/{name}" if env else "SUMO_HOME is unset"
    raise SumoNotFoundError(
        f"SUMO binary {name!r} not found: the `sumo` python package (eclipse-sumo) is not "
        f"installed or has no binaries, {where}, and {name!r} is not on PATH; "
        f"{INSTALL_HINT}"
    )


def import_libsumo():
    """Import libsumo quietly (its import prints a pyarrow version note to stdout)."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import libsumo
    except ImportError as e:
        raise SumoNotFoundError(f"libsumo is not importable ({e}); {INSTALL_HINT}") from e
    return libsumo


def sumo_version() -> str:
    """SUMO version string of libsumo, e.g. '1.28.0'."""
    libsumo = import_libsumo()
    return str(libsumo.getVersion()[1]).replace("SUMO", "").strip()


def run_tool(args: list[str], cwd: str | os.PathLike | None = None) -> None:
    """Run a SUMO command-line tool; raise with its output on failure."""
    proc = subprocess.run(args, cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(
            f"{Path(args[0]).name} failed (exit {proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
        )


def _xml(lines: list[str], path: Path) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def _f(x: float, nd: int = 2) -> str:
    return f"{x:.{nd}f}"


# --------------------------------------------------------------------------- highway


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
        return f"{_f(px)},{_f(py)}"

    def node(name, x, y):
        px, py = place(x, y)
        return f'  <node id="{prefix}{name}" x="{_f(px)}" y="{_f(py)}"/>'

    nodes = [node("start", 0.0, 0.0), node("merge", x0, 0.0), node("accend", x1, 0.0),
             node("end", cw.length, 0.0)]
    acc_lanes = n + int(cw.on_ramp)
    sp = _f(cw.speed_limit)
    up, acc, down, ramp = (prefix + e for e in ("up", "acc", "down", "ramp"))
    edges = [
        f'  <edge id="{up}" from="{prefix}start" to="{prefix}merge" numLanes="{n}" '
        f'speed="{sp}" width="{_f(w)}"/>',
        f'  <edge id="{acc}" from="{prefix}merge" to="{prefix}accend" numLanes="{acc_lanes}" '
        f'speed="{sp}" width="{_f(w)}"/>',
        f'  <edge id="{down}" from="{prefix}accend" to="{prefix}end" numLanes="{n}" '
        f'speed="{sp}" width="{_f(w)}"/>',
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
            f'speed="{_f(cw.ramp_speed)}" width="{_f(w)}" shape="{shape}"/>'
        )
        cons.append(f'  <connection from="{ramp}" to="{acc}" fromLane="0" toLane="0"/>')
    return nodes, edges, cons


def write_highway_network(layout: HighwayLayout, workdir: Path) -> Path:
    """Plain nodes/edges/connections XML -> `highway.net.xml` via netconvert.

    Direction 2's carriageway first (as it always was), then with `both_directions`
    direction 1's, turned about the section centre (`HighwayLayout.to_local`).
    """
    workdir = Path(workdir)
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
    return _netconvert(workdir, "highway", nodes, edges, cons)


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
                         f'speedFactor="normc({_f(d["speedFactorMean"])},0.10,0.75,1.35)"')
            else:
                extra = (f'vClass="truck" guiShape="truck" height="3.80" emergencyDecel="7.00" '
                         f'maxSpeed="{_f(d["maxSpeed"])}" speedFactor="normc(1.00,0.04,0.85,1.10)"')
            lc = " ".join(f'{k}="{_f(d[k])}"' for k in _LC)
            out.append(
                f'  <vType id="{kind}{i}" {extra} carFollowModel="IDM" '
                f'length="{_f(d["length"])}" width="{_f(d["width"])}" minGap="{_f(d["minGap"])}" '
                f'accel="{_f(d["accel"])}" decel="{_f(d["decel"])}" tau="{_f(d["tau"])}" '
                f'delta="4" {lc}/>'
            )
    return out


def _poisson_times(rng: np.random.Generator, rate_per_s: float, duration: float) -> np.ndarray:
    """Arrival times of a Poisson process on [0, duration), rounded to 0.1 s."""
    if rate_per_s <= 0:
        return np.zeros(0)
    n_max = int(rate_per_s * duration * 1.5 + 50)
    t = np.cumsum(rng.exponential(1.0 / rate_per_s, n_max))
    while t[-1] < duration:  # rare: extend
        t = np.r_[t, t[-1] + np.cumsum(rng.exponential(1.0 / rate_per_s, n_max))]
    return np.round(t[t < duration], 1)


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
        for t in _poisson_times(rng, flow / 3600.0, duration):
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
    path = _xml(lines, Path(workdir) / "highway.rou.xml")
    summary = {"departures": len(deps), "departures_trucks": sum(e[4] for e in deps),
               "departures_ramp": sum(1 for e in deps if e[2].endswith("onramp"))}
    if layout.both_directions:
        for d in sorted(per_dir):
            summary[f"departures_direction_{d}"] = len(per_dir[d])
    return path, summary


# --------------------------------------------------------------------------- urban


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


def write_urban_network(layout: UrbanLayout, workdir: Path) -> Path:
    """4-arm signalised intersection with sidewalks, bike lanes and crossings.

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
    workdir = Path(workdir)
    a = layout.arm_len
    xy = {"N": (0.0, a), "E": (a, 0.0), "S": (0.0, -a), "W": (-a, 0.0)}
    nodes = ["<nodes>", '  <node id="C" x="0.00" y="0.00" type="traffic_light"/>']
    for arm, (x, y) in xy.items():
        nodes.append(f'  <node id="{arm}" x="{_f(x)}" y="{_f(y)}"/>')
    nodes.append("</nodes>")
    edges = ["<edges>"]
    for arm in ARMS:
        for fr, to in ((arm, "C"), ("C", arm)):
            edges.append(
                f'  <edge id="{fr}{to}" from="{fr}" to="{to}" numLanes="{layout.lanes_per_arm}" '
                f'speed="{_f(layout.speed_limit)}" sidewalkWidth="{_f(layout.sidewalk_width)}" '
                f'bikeLaneWidth="{_f(layout.bike_lane_width)}"/>'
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
    return _netconvert(workdir, "urban", nodes, edges, cons,
                       "--crossings.guess", "true", "--walkingareas", "true",
                       "--tls.default-type", layout.tls_type,
                       "--tls.left-green.time", str(int(layout.left_green_s)),
                       "--default.junctions.keep-clear", "true",
                       "--junctions.corner-detail", "5")


def _netconvert(workdir: Path, name: str, nodes, edges, cons, *options: str) -> Path:
    """Write NAME.nod/.edg/.con.xml and build NAME.net.xml from them with netconvert."""
    nod = _xml(nodes, workdir / f"{name}.nod.xml")
    edg = _xml(edges, workdir / f"{name}.edg.xml")
    con = _xml(cons, workdir / f"{name}.con.xml")
    net = workdir / f"{name}.net.xml"
    run_tool([find_binary("netconvert"), "-n", str(nod), "-e", str(edg), "-x", str(con),
              "-o", str(net), "--offset.disable-normalization", "true",
              "--no-turnarounds", "true", *options, "--no-warnings", "true"])
    return net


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
        for t in _poisson_times(rng, rate / 3600.0, duration):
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
                f'  <person id="p{k}" type="ped" depart="{t:.1f}" departPos="{_f(pos0[k])}">'
                f'<walk from="{fr}C" to="C{to}" arrivalPos="{_f(pos1[k])}"/></person>'
            )
        else:
            name = ("right", "straight", "left")[turn[k]]
            moves[name] = moves.get(name, 0) + 1
            lines.append(
                f'  <vehicle id="v{k}" type="{kind}" depart="{t:.1f}" departLane="best" '
                f'departSpeed="max"><route edges="{fr}C C{to}"/></vehicle>'
            )
    lines.append("</routes>")
    path = _xml(lines, Path(workdir) / "urban.rou.xml")
    summary = {f"departures_{k}": v for k, v in sorted(counts.items())}
    summary.update({f"departures_turning_{k}": v for k, v in sorted(moves.items())})
    return path, summary


# --------------------------------------------------------------------------- config


def write_sumocfg(path: Path, net: Path, routes: Path, *, step_length: float, seed: int,
                  end: float, additional: list[Path] = ()) -> Path:
    """A .sumocfg naming the files (relative to its folder) and the run options."""
    path = Path(path)
    rel = lambda p: os.path.relpath(p, path.parent)  # noqa: E731
    add = ""
    if additional:
        add = f'    <additional-files value="{",".join(rel(p) for p in additional)}"/>\n'
    path.write_text(
        "<configuration>\n"
        "  <input>\n"
        f'    <net-file value="{rel(net)}"/>\n'
        f'    <route-files value="{rel(routes)}"/>\n'
        f"{add}"
        "  </input>\n"
        "  <time>\n"
        '    <begin value="0"/>\n'
        f'    <end value="{end:.1f}"/>\n'
        f'    <step-length value="{step_length}"/>\n'
        "  </time>\n"
        "  <random_number>\n"
        f'    <seed value="{int(seed) % (2**31 - 1)}"/>\n'
        "  </random_number>\n"
        "</configuration>\n"
    )
    return path


def sumo_command(cfg: Path, *, lanechange_duration: float | None = None) -> list[str]:
    """The command line for libsumo.start: quiet, single-threaded, deterministic."""
    cmd = [find_binary("sumo"), "-c", str(cfg), "--no-step-log", "true",
           "--no-warnings", "true", "--duration-log.disable", "true",
           "--threads", "1", "--xml-validation", "never"]
    if lanechange_duration:
        # Continuous lane changes (lateral motion over this many seconds) instead of
        # SUMO's default jump to the next lane within one step.
        cmd += ["--lanechange.duration", str(lanechange_duration)]
    return cmd
