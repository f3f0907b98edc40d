"""CommonRoad highway scenarios written by the tests: lanes, lane changes, any placement.

`write_road(path, vehicles, ...)` writes a straight road of `lanes` parallel lanes (lane
1 leftmost, 3.5 m wide), split into two lanelets along its length (so lanes run through
successors), with an on-ramp lanelet beside the rightmost lane that has no adjacency,
and places the whole scene on the map rotated by `angle_deg` about the origin and then
shifted by `offset` (a real map frame: US-101 runs at -44 degrees). Vehicles are given
in road coordinates: `Vehicle(id, s0, speed, lane_at)` where `lane_at(t)` is the
(fractional) lane the vehicle's centre is in at time t: a lane change is a smooth
move between lane centres.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

LANE_W = 3.5
LENGTH = 400.0


@dataclasses.dataclass
class Vehicle:
    id: int
    s0: float  # metres along the road at t = 0
    speed: float  # m/s
    lane_at: Callable[[np.ndarray], np.ndarray]  # t (s) -> lane number (1 = leftmost)
    steps: int = 150
    first_step: int = 0
    kind: str = "car"
    size: tuple[float, float] = (4.5, 1.8)
    oncoming: bool = False  # on the other carriageway, driving towards s = 0


def keep_lane(lane: float):
    return lambda t: np.full(np.shape(t), float(lane))


def change_lane(lane_from: float, lane_to: float, at_s: float, over_s: float = 4.0):
    """A smooth change centred on `at_s` that takes `over_s` seconds."""
    def lane_at(t):
        u = np.clip((np.asarray(t) - at_s) / over_s + 0.5, 0.0, 1.0)
        return lane_from + (lane_to - lane_from) * (0.5 - 0.5 * np.cos(np.pi * u))
    return lane_at


def _place(s, lat_left, angle_deg, offset):
    """Road (s along it, metres to the left of its left edge) -> map x, y."""
    a = math.radians(angle_deg)
    x = s * math.cos(a) - lat_left * math.sin(a) + offset[0]
    y = s * math.sin(a) + lat_left * math.cos(a) + offset[1]
    return x, y


def _points(xs, ys) -> str:
    return "".join(f"<point><x>{x:.4f}</x><y>{y:.4f}</y></point>"
                   for x, y in zip(xs, ys, strict=True))


def _lanelet_xml(lid, left, right, *, adj_left=None, adj_right=None, pred=None, succ=None,
                 left_dir="same"):
    parts = [f'  <lanelet id="{lid}">',
             f"    <leftBound>{_points(*left)}</leftBound>",
             f"    <rightBound>{_points(*right)}</rightBound>"]
    if pred is not None:
        parts.append(f'    <predecessor ref="{pred}"/>')
    if succ is not None:
        parts.append(f'    <successor ref="{succ}"/>')
    if adj_left is not None:
        parts.append(f'    <adjacentLeft ref="{adj_left}" drivingDir="{left_dir}"/>')
    if adj_right is not None:
        parts.append(f'    <adjacentRight ref="{adj_right}" drivingDir="same"/>')
    parts.append("  </lanelet>")
    return "\n".join(parts)


def _network(lanes: int, angle_deg: float, offset, ramp: bool, oncoming: int) -> str:
    out = []
    cut = LENGTH / 2

    def bound(lat, s_a, s_b):
        s = np.linspace(s_a, s_b, 6)
        pts = [_place(v, lat, angle_deg, offset) for v in s]
        return [p[0] for p in pts], [p[1] for p in pts]
    # The other carriageway, left of the median (lat > 0), driven towards s = 0: its
    # lane k spans lat (k-1..k) * LANE_W, its left bound on the median side.
    for k in range(1, oncoming + 1):
        left_lat, right_lat = (k - 1) * LANE_W, k * LANE_W
        for part, (a, b) in enumerate(((LENGTH, cut), (cut, 0.0))):
            lid = 700 + 10 * k + part
            out.append(_lanelet_xml(
                lid, bound(left_lat, a, b), bound(right_lat, a, b),
                adj_left=700 + 10 * (k - 1) + part if k > 1 else 100 + (1 - part),
                left_dir="same" if k > 1 else "opposite",
                adj_right=700 + 10 * (k + 1) + part if k < oncoming else None,
                pred=lid - 1 if part else None, succ=lid + 1 if not part else None))
    for k in range(1, lanes + 1):
        left_lat, right_lat = -(k - 1) * LANE_W, -k * LANE_W
        for part, (a, b) in enumerate(((0.0, cut), (cut, LENGTH))):
            lid = 100 * k + part
            out.append(_lanelet_xml(
                lid, bound(left_lat, a, b), bound(right_lat, a, b),
                adj_left=(100 * (k - 1) + part if k > 1
                          else (710 + (1 - part) if oncoming else None)),
                left_dir="same" if k > 1 else "opposite",
                adj_right=(100 * (k + 1) + part if k < lanes
                           else (900 + part if ramp and part == 1 else None)),
                pred=lid - 1 if part else None, succ=lid + 1 if not part else None))
    if ramp:  # beside nothing for its first half, then an extra lane right of the road
        left_lat, right_lat = -lanes * LANE_W, -(lanes + 1) * LANE_W
        out.append(_lanelet_xml(900, bound(left_lat, 0.0, cut), bound(right_lat, 0.0, cut),
                                succ=901))
        out.append(_lanelet_xml(901, bound(left_lat, cut, LENGTH),
                                bound(right_lat, cut, LENGTH), pred=900,
                                adj_left=100 * lanes + 1))
    return "\n".join(out)


def _obstacle(v: Vehicle, dt: float, angle_deg: float, offset) -> str:
    k = np.arange(v.first_step, v.first_step + v.steps)
    t = k * dt
    if v.oncoming:  # lanes count from the median the other way
        s = v.s0 - v.speed * t
        lat = (v.lane_at(t) - 0.5) * LANE_W
    else:
        s = v.s0 + v.speed * t
        lat = -(v.lane_at(t) - 0.5) * LANE_W  # metres left of the road's left edge
    xy = [_place(a, b, angle_deg, offset) for a, b in zip(s, lat, strict=True)]
    x = np.array([p[0] for p in xy])
    y = np.array([p[1] for p in xy])
    vx, vy = np.gradient(x, dt), np.gradient(y, dt)
    heading = np.arctan2(vy, vx)
    speed = np.hypot(vx, vy)

    def state(i, tag):
        return (f"<{tag}><position><point><x>{x[i]:.4f}</x><y>{y[i]:.4f}</y></point>"
                f"</position><orientation><exact>{heading[i]:.5f}</exact></orientation>"
                f"<time><exact>{k[i]}</exact></time><velocity><exact>{speed[i]:.4f}"
                f"</exact></velocity><acceleration><exact>0.0</exact></acceleration>"
                f"</{tag}>")
    traj = "\n".join("      " + state(i, "state") for i in range(1, len(k)))
    return f"""  <dynamicObstacle id="{v.id}">
    <type>{v.kind}</type>
    <shape><rectangle><length>{v.size[0]}</length><width>{v.size[1]}</width></rectangle></shape>
    {state(0, "initialState")}
    <trajectory>
{traj}
    </trajectory>
  </dynamicObstacle>"""


def write_road(path: str | Path, vehicles: list[Vehicle], *, lanes: int = 3,
               angle_deg: float = 0.0, offset=(0.0, 0.0), dt: float = 0.1,
               benchmark_id: str = "USA_Test-1_1_T-1", ramp: bool = True,
               lanelets: bool = True, oncoming: int = 0) -> Path:
    """A 2020a scenario file of a straight multi-lane road (see the module docstring);
    `oncoming` lanes of a second carriageway beyond the median, driven the other way."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    net = _network(lanes, angle_deg, offset, ramp, oncoming) if lanelets else ""
    obs = "\n".join(_obstacle(v, dt, angle_deg, offset) for v in vehicles)
    p.write_text(f"""<?xml version='1.0' encoding='UTF-8'?>
<commonRoad timeStepSize="{dt}" commonRoadVersion="2020a" author="cotdrive tests"
    affiliation="none" source="hand written" benchmarkID="{benchmark_id}"
    date="2020-01-01">
  <location><geoNameId>-999</geoNameId><gpsLatitude>999</gpsLatitude>
    <gpsLongitude>999</gpsLongitude></location>
  <scenarioTags><Highway/></scenarioTags>
{net}
{obs}
</commonRoad>
""")
    return p


def traffic(seed: int = 0, n: int = 8, lanes: int = 3, steps: int = 150,
            first_id: int = 1) -> list[Vehicle]:
    """Lane-keeping traffic with one change right (vehicle `first_id`) and one left
    (`first_id + 1`). Scenes meant as different traffic need different `first_id`s:
    vehicles of one id on perfect lane centres meet each other's positions by chance."""
    rng = np.random.default_rng(seed)
    a = first_id
    out = [Vehicle(a, float(rng.uniform(10, 30)), 20.0, change_lane(2, 3, at_s=7.5),
                   steps=steps),
           Vehicle(a + 1, float(rng.uniform(50, 70)), 18.0, change_lane(3, 2, at_s=7.5),
                   steps=steps)]
    for i in range(a + 2, a + n):
        out.append(Vehicle(i, float(rng.uniform(0, 50)), float(rng.uniform(15, 22)),
                           keep_lane(int(rng.integers(1, lanes + 1))), steps=steps))
    return out
