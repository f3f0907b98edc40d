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
        out.append(Lanelet(
            int(el.get("id")), bounds[0], bounds[1], adj_l, same_l, adj_r, same_r,
            tuple(int(p.get("ref")) for p in el.iterfind("predecessor")),
            tuple(int(p.get("ref")) for p in el.iterfind("successor"))))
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
