"""Train/val/test splits that never test on what training saw (docs/design.md section 3).

A window's footprint is its recording over [t0 - history, t0 + future]: the target's
and neighbours' history points are inputs, the target's future points are predicted.
A split is leak-free when no test (or val) future point is an input of a train window.
`plan_splits` picks one rule for a whole dataset (`split_by`):

- `"published"`: the source's own split for every row (CS-LSTM .mat TrainSet/ValSet/
  TestSet), kept as is. `"auto"` takes it wherever every row has one.
- `"group"`: whole recording groups to one split. A group is what a reader names in
  `meta["recording_groups"]` (CommonRoad: the scenario group, `USA_US101-10_*`, cut from
  one stretch of traffic), else each recording alone. Groups are ordered by a seeded
  hash of their name and each goes to the split furthest below its share of rows, so
  the fractions hold by size. `"auto"` takes it with at least `MIN_GROUPS` groups.
- `"time"`: contiguous time blocks within each recording, dealt out over the whole
  dataset in (recording, time) order (each round of `BLOCKS_PER_ROUND` blocks gets the
  fractions' shares in a seeded order, so a set of short recordings of one block each
  is split recording by recording), and a window whose
  footprint reaches into a block of another split is dropped, which leaves a gap of one
  window span between blocks of different splits. Blocks are `block_s` long (default:
  the longer of `MIN_BLOCK_SPANS` window spans and 1/`TARGET_BLOCKS` of the
  recording). `"auto"` takes it with fewer groups than `MIN_GROUPS`.
- `"agent"`: CS-LSTM's rule, on request only: one vehicle's windows never straddle
  splits, but a test agent's future is another train agent's neighbour history at the
  same moment, so it leaks (88% of test future points on real urban data).

Agent ids are ordered by a seeded hash of (seed, recording, agent) and cut 70/10/20 per
recording, so an id's place depends on itself, not on the other ids.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from cotdrive_jax.data.tracks import TRACK_KEY_BASE, track_key

DEFAULT_FRACTIONS = (0.7, 0.1, 0.2)
RULES = ("auto", "published", "group", "time", "agent")
MIN_GROUPS = 10  # "auto" splits by group from this many recording groups on
BLOCKS_PER_ROUND = 10  # the fractions are dealt out exactly over this many blocks
MIN_BLOCK_SPANS = 4.0  # a block is at least this many window spans long
TARGET_BLOCKS = 20  # ... and about 1/20 of its recording


def _check_fractions(fractions) -> tuple[float, float, float]:
    if len(fractions) != 3 or abs(sum(fractions) - 1.0) > 1e-6 or min(fractions) < 0:
        raise ValueError(f"split fractions must be 3 non-negative numbers summing to 1, "
                         f"got {tuple(fractions)}")
    return tuple(float(f) for f in fractions)


@dataclasses.dataclass
class RecordingStats:
    """What a split plan needs of a dataset: per recording its rows and first and last
    time (s), whether every row carries a published split, and the reader's group names.
    `add` takes one table at a time, so a dataset larger than memory is planned in one
    pass (prepare); `of_table` is the same for a table in memory."""

    rows: dict = dataclasses.field(default_factory=dict)  # recording -> rows
    t_range: dict = dataclasses.field(default_factory=dict)  # recording -> (t min, t max)
    published: bool = True  # every row so far has a split of its own
    groups_meta: dict = dataclasses.field(default_factory=dict)  # reader's group names

    @classmethod
    def of_table(cls, table) -> RecordingStats:
        out = cls()
        out.add(table)
        return out

    def add(self, table) -> None:
        rec, t = table["recording"], table["t"]
        self.published = self.published and bool((table["split"] >= 0).all())
        self.groups_meta.update(table.meta.get("recording_groups") or {})
        if not len(rec):
            return
        order = np.argsort(rec, kind="stable")
        r_sorted = rec[order]
        starts = np.flatnonzero(np.r_[True, r_sorted[1:] != r_sorted[:-1]])
        t_min = np.minimum.reduceat(t[order], starts)
        t_max = np.maximum.reduceat(t[order], starts)
        counts = np.diff(np.r_[starts, len(rec)])
        for r, n, lo, hi in zip(r_sorted[starts], counts, t_min, t_max, strict=True):
            r = int(r)
            old_lo, old_hi = self.t_range.get(r, (float(lo), float(hi)))
            self.rows[r] = self.rows.get(r, 0) + int(n)
            self.t_range[r] = (min(old_lo, float(lo)), max(old_hi, float(hi)))

    def drop(self, recordings) -> None:
        for r in recordings:
            self.rows.pop(int(r), None)
            self.t_range.pop(int(r), None)


@dataclasses.dataclass(frozen=True)
class SplitPlan:
    """One dataset's split rule and what it decided (see the module docstring)."""

    rule: str  # "published", "group", "time" or "agent"
    seed: int
    fractions: tuple[float, float, float]
    groups: dict = dataclasses.field(default_factory=dict)  # recording -> group name
    group_split: dict = dataclasses.field(default_factory=dict)  # group -> split index
    # "time": recording -> (start time s, block length s, split index of each block)
    blocks: dict = dataclasses.field(default_factory=dict)

    def centre_splits(self, rows, centres: np.ndarray, *, span_before_s: float,
                      span_after_s: float) -> np.ndarray:
        """Split index of each window centre row; -1 where the window is dropped."""
        rec = rows["recording"][centres]
        if self.rule == "published":
            return rows["split"][centres].astype(np.int8)
        if self.rule == "agent":
            return assign_splits(rec, rows["agent"][centres], seed=self.seed,
                                 fractions=self.fractions)
        out = np.full(len(centres), -1, np.int8)
        if self.rule == "group":
            for r in np.unique(rec):
                out[rec == r] = self.group_split[self.groups.get(int(r), str(int(r)))]
            return out
        t0 = rows["t"][centres]
        for r in np.unique(rec):
            m = rec == r
            start, length, split = self.blocks[int(r)]
            split = np.asarray(split, np.int8)
            here = split[_block(t0[m], start, length, len(split))]
            first = split[_block(t0[m] - span_before_s, start, length, len(split))]
            last = split[_block(t0[m] + span_after_s, start, length, len(split))]
            out[m] = np.where((first == here) & (last == here), here, -1)
        return out

    def describe(self) -> dict:
        """For meta.json: the rule and, per group or recording, what it got."""
        out: dict = {"rule": self.rule, "seed": self.seed, "fractions": list(self.fractions)}
        if self.rule == "group":
            out["groups"] = {g: int(s) for g, s in sorted(self.group_split.items())}
        if self.rule == "time":
            out["blocks"] = {str(r): {"start_s": round(b[0], 3), "block_s": round(b[1], 3),
                                      "splits": "".join("tvT"[s] for s in b[2])}
                             for r, b in sorted(self.blocks.items())}
        return out


def _block(t: np.ndarray, start: float, length: float, n: int) -> np.ndarray:
    return np.clip(np.floor((t - start) / length).astype(np.int64), 0, n - 1)


def plan_splits(table, *, seed: int, fractions=DEFAULT_FRACTIONS, split_by: str = "auto",
                span_s: float, block_s: float | None = None,
                min_groups: int = MIN_GROUPS) -> SplitPlan:
    """The split rule for a whole dataset (see the module docstring): `table` is its
    TrackTable or, for data read a file at a time, its `RecordingStats`.

    span_s: a window's footprint in seconds (history + future), for the time blocks.
    """
    fractions = _check_fractions(fractions)
    if split_by not in RULES:
        raise ValueError(f"split_by must be one of {RULES}, got {split_by!r}")
    stats = table if isinstance(table, RecordingStats) else RecordingStats.of_table(table)
    published = bool(stats.rows) and stats.published
    if split_by == "published" and not published:
        raise ValueError("split_by='published': the source has no split of its own for "
                         "every row")
    if split_by in ("auto", "published") and published:
        return SplitPlan("published", seed, fractions)
    rec = sorted(stats.rows)
    names = stats.groups_meta
    groups = {r: str(names.get(r, names.get(str(r), r))) for r in rec}
    rule = split_by
    if rule == "auto":
        rule = "group" if len(set(groups.values())) >= min_groups else "time"
    if rule == "agent":
        return SplitPlan("agent", seed, fractions)
    if rule == "group":
        return SplitPlan("group", seed, fractions, groups,
                         _deal_groups(stats.rows, groups, seed, fractions))
    # Blocks of every recording in (recording, time) order, dealt out together, so a
    # set of short recordings (one block each) is split recording by recording.
    layout = []
    for r in rec:
        t_min, t_max = stats.t_range[r]
        start, duration = float(t_min), float(t_max - t_min)
        length = block_s or max(MIN_BLOCK_SPANS * span_s, duration / TARGET_BLOCKS)
        length = max(length, span_s)  # a window spans at most two blocks
        layout.append((r, start, length, int(duration // length) + 1))
    dealt = _deal_blocks(sum(n for *_, n in layout), seed, fractions)
    blocks, k = {}, 0
    for r, start, length, n in layout:
        blocks[r] = (start, length, dealt[k:k + n])
        k += n
    return SplitPlan("time", seed, fractions, groups, {}, blocks)


def _slots(fractions, n: int) -> np.ndarray:
    """n split indices in the fractions' shares (largest remainder), with at least one
    for every split of a non-zero fraction where n allows (3 blocks: one each)."""
    raw = np.asarray(fractions) * n
    count = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - count), kind="stable")[: n - count.sum()]:
        count[i] += 1
    wanted = np.asarray(fractions) > 0
    if n >= wanted.sum():
        for i in np.flatnonzero(wanted & (count == 0)):
            count[int(np.argmax(count))] -= 1
            count[i] += 1
    return np.repeat(np.arange(3), count).astype(np.int8)


def _deal_blocks(n: int, seed: int, fractions) -> list[int]:
    """Split index of n blocks: each round of BLOCKS_PER_ROUND blocks (the last one
    shorter) holds the fractions' shares exactly, in a seeded order; a dataset of one
    block is train."""
    out: list[int] = []
    for k in range(0, n, BLOCKS_PER_ROUND):
        m = min(BLOCKS_PER_ROUND, n - k)
        slots = _slots(fractions, m)
        order = np.argsort(id_hash(seed, np.full(m, k), np.arange(m)), kind="stable")
        out += slots[order].tolist()
    return out


def _deal_groups(rows: dict, groups: dict, seed: int, fractions) -> dict[str, int]:
    """Each group (in seeded hash order) to the split furthest below its row share."""
    size: dict[str, int] = {}
    for r, c in sorted(rows.items()):
        size[groups[r]] = size.get(groups[r], 0) + int(c)
    names = sorted(size)
    rank = id_hash(seed, np.zeros(len(names), np.int64),
                   np.array([_name_hash(g) for g in names], np.uint64).astype(np.int64))
    have = np.zeros(3)
    total = float(sum(size.values()))
    want = np.asarray(fractions) * total
    out = {}
    for i in np.argsort(rank, kind="stable"):
        g = names[i]
        deficit = np.where(want > 0, (want - have) / np.maximum(want, 1e-9), -np.inf)
        k = int(np.argmax(deficit))
        out[g] = k
        have[k] += size[g]
    return out


def _name_hash(name: str) -> int:
    """A stable 63-bit integer for a group name (FNV-1a; Python's hash() is salted)."""
    h = 0xCBF29CE484222325
    for b in name.encode():
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h >> 1


def assign_splits(recording: np.ndarray, agent: np.ndarray, *, seed: int,
                  fractions: tuple[float, float, float] = DEFAULT_FRACTIONS) -> np.ndarray:
    """Split index (0 train, 1 val, 2 test) for each row, constant per (recording, agent)."""
    fractions = _check_fractions(fractions)
    recording = np.asarray(recording, np.int64)
    agent = np.asarray(agent, np.int64)
    out = np.empty(len(agent), np.int8)
    keys = track_key(recording, agent)
    uniq, inverse = np.unique(keys, return_inverse=True)
    uniq_rec = uniq // TRACK_KEY_BASE
    rank = id_hash(seed, uniq_rec, uniq % TRACK_KEY_BASE)
    split_of_uniq = np.empty(len(uniq), np.int8)
    for rec in np.unique(uniq_rec):
        members = np.flatnonzero(uniq_rec == rec)
        perm = members[np.argsort(rank[members], kind="stable")]
        n_train = int(round(fractions[0] * len(perm)))
        n_val = int(round(fractions[1] * len(perm)))
        split_of_uniq[perm[:n_train]] = 0
        split_of_uniq[perm[n_train:n_train + n_val]] = 1
        split_of_uniq[perm[n_train + n_val:]] = 2
    out[:] = split_of_uniq[inverse]
    return out


_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser: a well-mixed, platform-independent 64-bit hash."""
    with np.errstate(over="ignore"):
        z = (x.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)) & _M64
        z = ((z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)) & _M64
        z = ((z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)) & _M64
        return z ^ (z >> np.uint64(31))


def hash_ints(first, *rest) -> np.ndarray:
    """uint64 hash of integer columns (broadcast together), SplitMix64 chained over them:
    the one hash for split order, content keys (duplicates.py) and point keys (audit.py)."""
    h = splitmix64(np.asarray(first).astype(np.int64).astype(np.uint64))
    for column in rest:
        h = splitmix64(h ^ np.asarray(column).astype(np.int64).astype(np.uint64))
    return h


def id_hash(seed: int, recording: np.ndarray, agent: np.ndarray) -> np.ndarray:
    """uint64 hash of (seed, recording, agent), the order splits are cut in."""
    return hash_ints(np.full(np.shape(agent), seed & 0xFFFFFFFF, np.uint64), recording, agent)
