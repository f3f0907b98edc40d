"""Map facts for the teacher: what the lanelet network says about a window's target.

The forecaster's numeric inputs are the agents' histories; they do not carry the map. A
driver knows how many lanes there are, which one it is in, that an on-ramp feeds the lane
beside it or that its own lane ends ahead. `MapIndex(windows_dir)` gives the analytic
teacher (`--option map=DIR`) these facts per window:

- the windows folder's meta.json names the source (`request.source == "commonroad"`,
  `request.path`); recording r is the r-th CommonRoad file in the reader's order
  (`meta["files"]` where prepare writes it, else `readers.list_source_files`), and its
  lanelet network is parsed once (RoadNetwork, data/readers/lanelets.py);
- the target's position at t0 is the window's `origin` (the track table's frame: the road
  frame (s, d) where the network is a road, as the CommonRoad reader writes it, else the
  map frame), looked up by (recording, agent_id, frame) among the folder's windows;
- `RoadNetwork.context_at` then gives the LaneContext: lanes here, the target's lane
  (1 = leftmost), on-ramp / auxiliary lane, a lane ending ahead, ramps beside, where the
  recorded map ends, the speed limit where the file has one.

Sources without a lanelet network (highD, NGSIM csv, SUMO, ApolloScape) give no map facts:
the teacher then reasons from the history alone, as with `map=False`.

A per-window field would avoid the look-up: `map_context_fields(net, x, y)` below is the
function prepare would call per window (see docs/teacher_calibration.md).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from cotdrive_jax.data import store
from cotdrive_jax.data.readers import list_source_files
from cotdrive_jax.data.readers.lanelets import LaneContext, RoadNetwork, parse_lanelets

SPLITS = ("train", "val", "test")
MAP_SOURCES = ("commonroad",)  # prepare sources whose recordings carry a lanelet network


@dataclasses.dataclass(frozen=True)
class MapFacts:
    """LaneContext of the target at t0, with lanes counted from it."""

    lanes: int
    lane: int  # 1 = leftmost
    lanes_left: int  # lanes to the target's left on the map
    lanes_right: int
    on_ramp: bool
    ramp_joins_m: float | None
    auxiliary: bool
    lane_ends_m: float | None
    right_ramp_m: float | None
    left_ramp_m: float | None
    off_ramp_m: float | None
    lanes_ahead: int
    map_ahead_m: float
    speed_limit: float | None

    @classmethod
    def from_context(cls, c: LaneContext) -> MapFacts:
        def r(v):
            return None if v is None else round(float(v))

        return cls(lanes=c.lanes, lane=c.lane, lanes_left=c.lane - 1,
                   lanes_right=c.lanes - c.lane, on_ramp=c.on_ramp,
                   ramp_joins_m=r(c.ramp_joins_m), auxiliary=c.auxiliary,
                   lane_ends_m=r(c.lane_ends_m), right_ramp_m=r(c.right_ramp_m),
                   left_ramp_m=r(c.left_ramp_m), off_ramp_m=r(c.off_ramp_m),
                   lanes_ahead=c.lanes_ahead, map_ahead_m=round(float(c.map_ahead_m)),
                   speed_limit=None if c.speed_limit is None else round(c.speed_limit, 1))

    @property
    def merge_side(self) -> str | None:
        """The side a driver must leave its lane to: its lane is a ramp, or ends ahead."""
        if self.on_ramp or self.lane_ends_m is not None:
            return "left" if self.lanes_left > 0 or self.on_ramp else "right"
        return None


def map_context_fields(net: RoadNetwork, x: float, y: float) -> dict | None:
    """The per-window map fields (JSON-able) of a target at map point (x, y); None off the
    map. (What prepare would store per window, were it to carry the map.)"""
    c = net.context_at(x, y)
    return None if c is None else dataclasses.asdict(MapFacts.from_context(c))


def _source_files(meta: dict) -> dict[int, Path]:
    req = meta.get("request", {})
    if meta.get("files"):
        return {int(k): Path(v) for k, v in meta["files"].items()}
    if req.get("source") != "commonroad" or not req.get("path"):
        return {}

    first = int(req.get("reader_options", {}).get("recording", 1))
    return {first + i: f for i, f in enumerate(list_source_files("commonroad", req["path"]))}


class MapIndex:
    """(recording, agent_id, frame) -> MapFacts for the windows of one prepared folder."""

    def __init__(self, windows_dir: str | Path):
        self.root = Path(windows_dir)
        meta = store.load_meta(self.root)
        self.files = _source_files(meta)
        self.frame_opt = meta.get("request", {}).get("reader_options", {}).get("frame", "auto")
        self._nets: dict[int, tuple[RoadNetwork | None, bool]] = {}
        self._origin: dict[tuple[int, int, int], tuple[float, float]] = {}
        if self.files:
            for split in SPLITS:
                if not store.has_split(self.root, split):
                    continue
                a = store.load_split(self.root, split)
                for r, g, f, o in zip(np.asarray(a["recording"]), np.asarray(a["agent_id"]),
                                      np.asarray(a["frame"]), np.asarray(a["origin"]),
                                      strict=True):
                    self._origin[(int(r), int(g), int(f))] = (float(o[0]), float(o[1]))

    def __bool__(self) -> bool:
        return bool(self.files)

    def _network(self, recording: int) -> tuple[RoadNetwork | None, bool]:
        if recording not in self._nets:
            path = self.files.get(recording)
            lanelets = parse_lanelets(path) if path is not None and path.exists() else []
            net = RoadNetwork(lanelets) if lanelets else None
            road = net is not None and self.frame_opt != "map" and (
                self.frame_opt == "road" or net.is_road())
            self._nets[recording] = (net, road)
        return self._nets[recording]

    def lookup(self, recording: int, agent_id: int, frame: int) -> MapFacts | None:
        origin = self._origin.get((int(recording), int(agent_id), int(frame)))
        if origin is None:
            return None
        net, road = self._network(int(recording))
        if net is None:
            return None
        if road:  # the track table's road frame: (s, d) along a direction's reference
            best = None
            for direction in net.references:
                x, y = net.from_road(origin[0], origin[1], direction)
                c = net.context_at(float(x[0]), float(y[0]))
                if c is not None and net.direction[c.lanelet] == direction:
                    best = c
                    break
                best = best or c
            c = best
        else:
            c = net.context_at(*origin)
        return None if c is None else MapFacts.from_context(c)

    def for_facts(self, facts) -> MapFacts | None:
        if not self.files or facts.recording < 0:
            return None
        return self.lookup(facts.recording, facts.agent_id, facts.frame)


def load_map_index(windows_dir: str | Path) -> MapIndex:
    d = Path(windows_dir)
    if d.name == "meta.json":
        d = d.parent
    if not (d / "meta.json").exists():
        raise ValueError(f"map={str(windows_dir)!r}: not a prepared windows folder (no "
                         f"meta.json there)")
    return MapIndex(d)


def windows_have_map(windows_dir: str | Path) -> bool:
    """Whether a prepared windows folder came from a source with a lanelet network (its
    meta.json `source`), i.e. whether `map=DIR` can give its windows map facts."""

    try:
        meta = store.load_meta(windows_dir)
    except (FileNotFoundError, ValueError):
        return False
    source = meta.get("source") or meta.get("request", {}).get("source")
    return source in MAP_SOURCES


def map_disabled(value) -> bool:
    """`map=` values meaning the history-only teacher (False / None, or their spelling as
    a `--option` string: "False", "false", "none", "no", "off", "0", "")."""
    if value is None or value is False:
        return True
    return isinstance(value, str) and value.strip().lower() in (
        "false", "none", "null", "no", "off", "0", "")


def describe_map(m: MapFacts) -> str:
    """The map facts as one clause of text."""
    if m.on_ramp:
        where = "the target is on an on-ramp" + (
            f" that joins the road in {m.ramp_joins_m} m" if m.ramp_joins_m is not None
            else "")
    else:
        side = (" (leftmost)" if m.lane == 1 and m.lanes > 1 else
                " (rightmost)" if m.lane == m.lanes and m.lanes > 1 else "")
        where = f"{m.lanes} lanes, the target in lane {m.lane} from the left{side}"
        if m.auxiliary:
            where += ", an auxiliary lane fed by an on-ramp"
    bits = [where]
    if m.lane_ends_m is not None:
        bits.append(f"its lane ends in {m.lane_ends_m} m")
    for side, d in (("right", m.right_ramp_m), ("left", m.left_ramp_m)):
        if d is not None:
            bits.append(f"an on-ramp lane beside it on the {side}" if d == 0 else
                        f"an on-ramp joins on the {side} in {d} m")
    if m.off_ramp_m is not None:
        bits.append(f"an off-ramp leaves its lane in {m.off_ramp_m} m")
    if m.lanes_ahead != m.lanes and not m.on_ramp:
        bits.append(f"{m.lanes_ahead} lanes ahead")
    bits.append(f"mapped road ends {m.map_ahead_m} m ahead")
    bits.append(f"speed limit {m.speed_limit:.1f} m/s" if m.speed_limit is not None
                else "no speed limit in the map")
    return "; ".join(bits)

