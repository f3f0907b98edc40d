"""CommonRoad lanelet networks -> lanes and a road-aligned frame for the tracks.

A CommonRoad scenario stores its map as lanelets: a left and a right bound (polylines,
metres, the scenario's map frame), the adjacent lanelets on either side with their
driving direction (`same` / `opposite`), predecessors and successors. Both the 2018b and
the 2020a+ formats write lanelets the same way, so they are parsed from the XML here
whichever engine read the obstacles.

From the network, for each lanelet:

- **direction**: 1 where it runs along the reference lanelet chain (the chain of
  successors with the largest length x (1 + same-direction neighbours): a through lane,
  not a ramp), 2 where it runs against it (the other carriageway);
- **lane number**: 1 + the number of same-direction lanelets to its left (walking
  `adjacentLeft` while its direction is `same`): lane 1 is the leftmost (median) lane,
  numbers grow to the driver's right, as NGSIM's lane ids (lane_sign +1). A lanelet with
  no adjacent lanelet (an on-ramp before it joins) takes the number of its successor
  (or predecessor), so merging from the ramp into the rightmost lane is a change left.

Per row, the lanelet the vehicle's centre lies in (the nearest centre line where lanelet
polygons overlap at a seam); rows outside every lanelet have an unknown lane (-1).

**Road frame** (`frame="road"`): each direction's tracks are moved into the curvilinear
frame of that direction's reference chain: x = arc length along its centre line
(metres, +x the direction of travel), y = signed distance to its left (metres), heading
relative to the centre line's tangent. Speed and acceleration are unchanged. Beyond the
reference's ends its first and last segments are extended straight. This is what the
highway task needs: forward is +x for every carriageway, and a lateral position is a
lateral position however the road bends or lies on the map (US-101 runs at -44 degrees).
`frame="auto"` takes the road frame where the network is a road, i.e. every lanelet runs
within `ROAD_ANGLE_DEG` of its reference (or against it), and keeps the map frame
otherwise (intersections: the urban task rotates each window by its target's heading).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import shapely
from lxml import etree

from cotdrive_jax.data.tracks import TrackError, wrap_angle

ROAD_ANGLE_DEG = 30.0  # a lanelet further off its reference's direction: not a road


@dataclasses.dataclass
class Lanelet:
    id: int
    left: np.ndarray  # (n, 2) left bound, map frame, metres
    right: np.ndarray  # (m, 2) right bound
    adj_left: int | None = None
    left_same: bool = False
    adj_right: int | None = None
    right_same: bool = False
    predecessors: tuple[int, ...] = ()
    successors: tuple[int, ...] = ()
    speed_limit: float | None = None  # m/s, 2018b `<speedLimit>` where the file has one

    @property
    def centre(self) -> np.ndarray:
        """(k, 2) centre line: the bounds resampled to one arc-length parameter."""
        k = max(len(self.left), len(self.right))
        return 0.5 * (_resample(self.left, k) + _resample(self.right, k))

    @property
    def length(self) -> float:
        return float(_arc(self.centre)[-1])

    def polygon(self) -> shapely.Polygon:
        poly = shapely.Polygon(np.r_[self.left, self.right[::-1]])
        return poly if poly.is_valid else shapely.make_valid(poly)


def _arc(points: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]


def _resample(points: np.ndarray, k: int) -> np.ndarray:
    s = _arc(points)
    if s[-1] <= 0:
        return np.repeat(points[:1], k, 0)
    u = np.linspace(0.0, s[-1], k)
    return np.c_[np.interp(u, s, points[:, 0]), np.interp(u, s, points[:, 1])]


def parse_lanelets(path: str | Path) -> list[Lanelet]:
    """Every `<lanelet>` of a CommonRoad file (2018b or 2020a+); [] where it has none."""
    path = Path(path)
    try:
        root = etree.parse(str(path)).getroot()
    except (etree.XMLSyntaxError, OSError) as e:
        raise TrackError(f"not a readable XML file: {e}", path=path) from e
    out = []
    for el in root.iterfind("lanelet"):
        try:
            bounds = [np.array([[float(p.findtext("x")), float(p.findtext("y"))]
                                for p in el.iterfind(f"{side}/point")], np.float64)
                      for side in ("leftBound", "rightBound")]
        except (TypeError, ValueError) as e:
            raise TrackError(f"lanelet {el.get('id')}: a bound point is not a number",
                             path=path, row=el.sourceline) from e
        if min(len(b) for b in bounds) < 2:
            raise TrackError(f"lanelet {el.get('id')}: a bound has fewer than 2 points",
                             path=path, row=el.sourceline)

        def ref(tag, el=el):
            a = el.find(tag)
            return (int(a.get("ref")), a.get("drivingDir", "same") == "same") \
                if a is not None and a.get("ref") else (None, False)
        adj_l, same_l = ref("adjacentLeft")
        adj_r, same_r = ref("adjacentRight")
        try:
            limit = float(el.findtext("speedLimit"))
        except (TypeError, ValueError):
            limit = None
        out.append(Lanelet(
            int(el.get("id")), bounds[0], bounds[1], adj_l, same_l, adj_r, same_r,
            tuple(int(p.get("ref")) for p in el.iterfind("predecessor")),
            tuple(int(p.get("ref")) for p in el.iterfind("successor")),
            limit if limit is not None and np.isfinite(limit) and limit > 0 else None))
    return out


class RoadNetwork:
    """Directions, lane numbers, point location and the road frame of one network."""

    def __init__(self, lanelets: list[Lanelet]):
        if not lanelets:
            raise ValueError("a road network needs at least one lanelet")
        self.lanelets = {ll.id: ll for ll in lanelets}
        self.ids = np.array(sorted(self.lanelets), np.int64)
        self._centres = {i: self.lanelets[i].centre for i in self.ids}
        self.direction = self._directions()
        self.references = {d: self._reference(d) for d in sorted(set(self.direction.values()))}
        self.lane_number = self._lane_numbers()
        self._polys = [self.lanelets[i].polygon() for i in self.ids]

    # -- structure

    def _weight(self, i: int) -> float:
        """Length times same-direction neighbours (+1): through lanes in the middle of
        the road outweigh a ramp that is as long but beside nothing for most of it."""
        ll = self.lanelets[i]
        return ll.length * (1 + (ll.adj_left is not None and ll.left_same)
                            + (ll.adj_right is not None and ll.right_same))

    def _chain_length(self, start: int, allowed: set, memo: dict) -> tuple[float, list]:
        if start in memo:
            return memo[start]
        memo[start] = (self._weight(start), [start])  # cycle guard
        best = (0.0, [])
        for nxt in self.lanelets[start].successors:
            if nxt in allowed and nxt in self.lanelets:
                cand = self._chain_length(nxt, allowed, memo)
                if cand[0] > best[0]:
                    best = cand
        memo[start] = (self._weight(start) + best[0], [start] + best[1])
        return memo[start]

    def _longest_chain(self, allowed: set) -> list[int]:
        memo: dict = {}
        return max((self._chain_length(i, allowed, memo) for i in sorted(allowed)),
                   key=lambda c: c[0])[1]

    def _directions(self) -> dict[int, int]:
        chain = self._longest_chain(set(self.lanelets))
        ref = np.concatenate([self._centres[i] for i in chain])
        out = {}
        for i, c in self._centres.items():
            _, _, tangent = project(c, ref)
            seg = np.diff(c, axis=0)
            ang = np.arctan2(seg[:, 1], seg[:, 0])
            along = np.cos(ang - tangent[:-1]) * np.linalg.norm(seg, axis=1)
            out[int(i)] = 1 if along.sum() >= 0 else 2
        return out

    def _reference(self, direction: int) -> np.ndarray:
        chain = self._longest_chain({i for i, d in self.direction.items() if d == direction})
        pts = np.concatenate([self._centres[i] for i in chain])
        keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6]
        return pts[keep]

    def _lane_numbers(self) -> dict[int, int]:
        num: dict[int, int] = {}
        isolated = []
        for i, ll in self.lanelets.items():
            if ll.adj_left is None and ll.adj_right is None:
                isolated.append(i)
                continue
            k, cur, seen = 0, ll, {i}
            while (cur.adj_left is not None and cur.left_same and cur.adj_left in self.lanelets
                   and cur.adj_left not in seen):
                seen.add(cur.adj_left)
                cur = self.lanelets[cur.adj_left]
                k += 1
            num[i] = k + 1
        # Lanelets beside nothing (a ramp before it merges): their successor's number.
        for _ in range(len(isolated)):
            for i in isolated:
                if i in num:
                    continue
                ll = self.lanelets[i]
                for j in ll.successors + ll.predecessors:
                    if j in num:
                        num[i] = num[j]
                        break
        for i in isolated:
            num.setdefault(i, 1)
        return num

    def is_road(self) -> bool:
        """Every lanelet runs within ROAD_ANGLE_DEG of its direction's reference."""
        limit = np.cos(np.deg2rad(ROAD_ANGLE_DEG))
        for i, c in self._centres.items():
            ref = self.references[self.direction[int(i)]]
            _, _, tangent = project(c, ref)
            seg = np.diff(c, axis=0)
            n = np.linalg.norm(seg, axis=1)
            ok = n > 1e-6
            if not ok.any():
                continue
            ang = np.arctan2(seg[ok, 1], seg[ok, 0])
            if np.average(np.cos(ang - tangent[:-1][ok]), weights=n[ok]) < limit:
                return False
        return True

    # -- per point

    def locate(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Lanelet id holding each point (-1 outside all); overlaps: nearest centre."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        inside = np.stack([shapely.intersects_xy(p, x, y) for p in self._polys], 1) \
            if len(x) else np.zeros((0, len(self.ids)), bool)
        count = inside.sum(1)
        out = np.where(count > 0, self.ids[np.argmax(inside, 1)], -1)
        multi = np.flatnonzero(count > 1)
        if len(multi):
            pts = shapely.points(x[multi], y[multi])
            dist = np.stack([shapely.distance(pts, shapely.LineString(self._centres[i]))
                             for i in self.ids], 1)
            dist = np.where(inside[multi], dist, np.inf)
            out[multi] = self.ids[np.argmin(dist, 1)]
        return out

    def to_road(self, x, y, heading, direction) -> tuple[np.ndarray, ...]:
        """(s, d, relative heading) of map points in their direction's road frame."""
        s = np.zeros(len(x))
        d = np.zeros(len(x))
        h = np.zeros(len(x))
        for dirn, ref in self.references.items():
            m = direction == dirn
            if m.any():
                s[m], d[m], tangent = project(np.c_[x[m], y[m]], ref)
                h[m] = wrap_angle(np.asarray(heading, np.float64)[m] - tangent)
        return s, d, h

    def from_road(self, s, d, direction: int) -> tuple[np.ndarray, np.ndarray]:
        """Map x, y of road-frame points (s, d) of a direction (to_road's inverse; the end
        segments extend straight past the reference's ends, as in `project`)."""
        ref = self.references[direction]
        s, d = np.atleast_1d(np.asarray(s, np.float64)), np.atleast_1d(np.asarray(d, np.float64))
        cum = _arc(ref)
        j = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(ref) - 2)
        seg = ref[j + 1] - ref[j]
        unit = seg / np.maximum(np.linalg.norm(seg, axis=1), 1e-12)[:, None]
        foot = ref[j] + (s - cum[j])[:, None] * unit
        normal = np.c_[-unit[:, 1], unit[:, 0]]  # to the left of the direction of travel
        p = foot + d[:, None] * normal
        return p[:, 0], p[:, 1]

    def _s_range(self, i: int) -> tuple[float, float]:
        if not hasattr(self, "_ranges"):
            self._ranges = {}
        if i not in self._ranges:
            s, _, _ = project(self._centres[i], self.references[self.direction[i]])
            self._ranges[i] = (float(s.min()), float(s.max()))
        return self._ranges[i]

    def _beside(self, i: int, side: str) -> int | None:
        ll = self.lanelets[i]
        j, same = (ll.adj_left, ll.left_same) if side == "left" else (ll.adj_right,
                                                                       ll.right_same)
        return j if j is not None and same and j in self.lanelets else None

    def _isolated(self, i: int) -> bool:
        return self._beside(i, "left") is None and self._beside(i, "right") is None

    def _from_ramp(self, i: int, depth: int = 4) -> bool:
        """The lanelet began as a ramp: an isolated lanelet among its predecessors."""
        todo, seen = [i], set()
        for _ in range(depth):
            nxt = []
            for k in todo:
                for j in self.lanelets[k].predecessors:
                    if j in self.lanelets and j not in seen:
                        if self._isolated(j):
                            return True
                        seen.add(j)
                        nxt.append(j)
            todo = nxt
        return False

    def _across(self, i: int) -> tuple[int, int]:
        """(lanes side by side at lanelet i, its lane there with 1 = leftmost)."""
        left, right = 0, 0
        for side in ("left", "right"):
            cur, seen = i, {i}
            while (j := self._beside(cur, side)) is not None and j not in seen:
                seen.add(j)
                cur = j
                if side == "left":
                    left += 1
                else:
                    right += 1
        return left + right + 1, left + 1

    def context_at(self, x: float, y: float, *, lookahead_m: float = 200.0
                   ) -> LaneContext | None:
        """LaneContext of a map point (None outside every lanelet): lanes here, the
        point's lane, ramps, a lane that ends, where the map ends, the speed limit."""
        lid = int(self.locate(np.array([x]), np.array([y]))[0])
        if lid < 0:
            return None
        direction = self.direction[lid]
        s0 = float(project(np.array([[x, y]]), self.references[direction])[0][0])
        road_end = max(self._s_range(i)[1] for i, d in self.direction.items()
                       if d == direction)
        lanes, lane = self._across(lid)
        on_ramp = self._isolated(lid)
        # Walk the point's chain of successors (the first, then the through one).
        chain, cur, seen = [lid], lid, {lid}
        while True:
            nxt = [j for j in self.lanelets[cur].successors if j in self.lanelets
                   and j not in seen]
            if not nxt or self._s_range(cur)[1] - s0 > lookahead_m:
                break
            through = [j for j in nxt if not self._isolated(j)] or nxt
            cur = through[0]
            seen.add(cur)
            chain.append(cur)
        end = self._s_range(chain[-1])[1]
        lane_ends = (end - s0 if not self.lanelets[chain[-1]].successors
                     and end < road_end - 5.0 and end - s0 <= lookahead_m else None)
        ramp_joins = None
        if on_ramp:
            joined = next((k for k in chain if not self._isolated(k)), None)
            ramp_joins = (max(self._s_range(joined)[0] - s0, 0.0) if joined is not None
                          else None)
        off_ramp = None
        for k in chain:
            outs = [j for j in self.lanelets[k].successors if j in self.lanelets
                    and self._isolated(j)]
            if outs and not self._isolated(k) and len(self.lanelets[k].successors) > 1:
                off_ramp = max(self._s_range(k)[1] - s0, 0.0)
                break
        ramps: dict[str, float | None] = {"left": None, "right": None}
        for side in ramps:
            for k in chain:
                j = self._beside(k, side)
                if j is not None and self._from_ramp(j):
                    d = max(self._s_range(j)[0] - s0, 0.0)
                    if d <= lookahead_m:
                        ramps[side] = d
                    break
        ahead = next((k for k in chain if self._s_range(k)[1] - s0 >= lookahead_m), chain[-1])
        limits = [self.lanelets[lid].speed_limit]
        return LaneContext(
            lanelet=lid, lanes=lanes, lane=lane, on_ramp=on_ramp, ramp_joins_m=ramp_joins,
            auxiliary=not on_ramp and self._from_ramp(lid), lane_ends_m=lane_ends,
            right_ramp_m=ramps["right"], left_ramp_m=ramps["left"], off_ramp_m=off_ramp,
            lanes_ahead=self._across(ahead)[0], map_ahead_m=max(road_end - s0, 0.0),
            speed_limit=limits[0])

    def lane_lines(self, direction: int) -> list[float]:
        """Road-frame y (metres) of the lane bounds of a direction (bounds within 0.5 m merged)."""
        ref = self.references[direction]
        lines = set()
        for i, ll in self.lanelets.items():
            if self.direction[i] != direction:
                continue
            for bound in (ll.left, ll.right):
                _, d, _ = project(bound, ref)
                lines.add(float(np.median(d)))
        merged: list[list[float]] = []
        for v in sorted(lines):  # bounds shared by two lanelets differ by centimetres
            if merged and v - merged[-1][-1] < 0.5:
                merged[-1].append(v)
            else:
                merged.append([v])
        return [round(float(np.mean(g)), 1) for g in merged]


@dataclasses.dataclass(frozen=True)
class LaneContext:
    """What the map says about one point of a road (RoadNetwork.context_at). Distances
    are metres along the direction's reference line from the point; None: not within
    the look-ahead (or not on the map)."""

    lanelet: int  # the lanelet holding the point
    lanes: int  # same-direction lanes side by side here, the point's included
    lane: int  # the point's lane here, 1 = leftmost
    on_ramp: bool  # the point's lanelet is beside no lane: a ramp before it joins
    ramp_joins_m: float | None  # on a ramp: where it joins the road
    auxiliary: bool  # the point's lane began as an on-ramp (an auxiliary / merge lane)
    lane_ends_m: float | None  # the point's lane ends here, short of the road's end
    right_ramp_m: float | None  # an on-ramp joins beside the lane to the right (0: already)
    left_ramp_m: float | None
    off_ramp_m: float | None  # the point's lane (or its chain) diverges into a ramp
    lanes_ahead: int  # lanes side by side at the look-ahead (or where the map ends)
    map_ahead_m: float  # the map (the recorded stretch) ends this far ahead
    speed_limit: float | None  # m/s, where the file gives one


def project(points: np.ndarray, ref: np.ndarray, budget: int = 1 << 21):
    """Curvilinear coordinates of `points` (n, 2) along polyline `ref` (k, 2).

    Returns s (arc length of the nearest point of the polyline, metres; the end segments
    extend straight past the ends), d (signed distance, + to the left of the direction
    of `ref`) and the tangent angle (rad) of the nearest segment.
    """
    points = np.asarray(points, np.float64)
    a, b = ref[:-1], ref[1:]
    seg = b - a
    seg_len = np.maximum(np.linalg.norm(seg, axis=1), 1e-12)
    unit = seg / seg_len[:, None]
    cum = _arc(ref)[:-1]
    nseg = len(seg)
    chunk = max(1, budget // nseg)  # (points x segments) held at once
    s = np.empty(len(points))
    d = np.empty(len(points))
    tan = np.empty(len(points))
    for lo in range(0, len(points), chunk):
        p = points[lo:lo + chunk]
        rel = p[:, None, :] - a[None]
        u = (rel * unit[None]).sum(-1)  # along each segment, metres
        lo_u = np.where(np.arange(nseg) == 0, -np.inf, 0.0)
        hi_u = np.where(np.arange(nseg) == nseg - 1, np.inf, seg_len)
        uc = np.clip(u, lo_u, hi_u)
        foot = a[None] + uc[..., None] * unit[None]
        dist = np.linalg.norm(p[:, None, :] - foot, axis=-1)
        j = np.argmin(dist, 1)
        r = np.arange(len(p))
        s[lo:lo + chunk] = cum[j] + uc[r, j]
        cross = unit[j, 0] * rel[r, j, 1] - unit[j, 1] * rel[r, j, 0]
        d[lo:lo + chunk] = cross
        tan[lo:lo + chunk] = np.arctan2(unit[j, 1], unit[j, 0])
    return s, d, tan
