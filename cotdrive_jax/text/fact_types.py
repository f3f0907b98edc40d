"""The facts a teacher may know about one window: `SceneFacts` and its agent records.

`SceneFacts` holds the road, the task's rates and horizons, the density, the target's
`TargetFacts` and one `NeighbourFacts` per neighbour (nearest first); units and frames
are text.facts' (metres and m/s in the target's frame at t0, degrees CCW). `to_dict()` /
`from_dict()` round-trip through JSON. `text.facts.scene_facts` builds them from a
window; `text.facts_text.describe` turns them into the prompt's text blocks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from cotdrive_jax.data.tracks import AgentType


@dataclasses.dataclass(frozen=True)
class AgentFacts:
    """One agent at t0, in the target frame (m, m/s, m/s^2, degrees)."""

    slot: int  # 0 = target, k = neighbour slot k of the window (nearest first)
    type: str  # AgentType name, lower case
    x: float  # m, + right of the target
    y: float  # m, + ahead of the target
    speed: float
    accel: float
    heading_deg: float  # CCW from the target's forward
    vx: float  # m/s, velocity from the last ~1 s of positions (+ right)
    vy: float  # m/s (+ forward)
    length: float  # m; DEFAULT_SIZE of its type where the source gives none
    width: float
    lane_delta: int | None  # lanes right of the target's lane (- left); None unknown
    history_s: float  # seconds of contiguous history up to t0
    # False: length or width not given (0 in agent_size); the DEFAULT_SIZE is used.
    size_known: bool = dataclasses.field(default=True, kw_only=True)


@dataclasses.dataclass(frozen=True)
class TargetFacts(AgentFacts):
    speed_mean: float  # m/s over the valid history
    speed_min: float
    speed_max: float
    accel_mean: float  # m/s^2 over the last ~1 s
    lateral_shift: float  # m moved right over the contiguous history
    yaw_rate_deg_s: float  # over the last ~1 s, CCW + (left)
    heading_change_deg: float  # over the contiguous history, CCW +
    lane_change: str | None  # "left"/"right": the lane id changed during the history
    lane_change_ago_s: float | None  # seconds since that change; None: unknown (a change
    #                                  inferred from the lateral shift, lane ids unknown)
    lane_cue: str | None  # "left"/"right": lateral speed beyond LANE_CUE_MPS
    turn_cue: str | None  # "left"/"right": yaw rate beyond TURN_CUE_DEG_S
    # The constant-velocity baseline's velocity (baselines.constant_velocity: the last two
    # valid history points), m/s, target frame; None in facts written before it existed.
    cv_vx: float | None = dataclasses.field(default=None, kw_only=True)
    cv_vy: float | None = dataclasses.field(default=None, kw_only=True)


@dataclasses.dataclass(frozen=True)
class NeighbourFacts(AgentFacts):
    distance: float  # m, centre to centre
    relation: str  # "ahead" / "behind" / "alongside" (bumpers overlap)
    lane: str  # "same lane", "left lane", "2 lanes right", "unknown lane", ...
    direction: str  # "same direction", "oncoming", "crossing leftward", ... "stationary"
    gap: float  # m, longitudinal bumper-to-bumper gap (0 alongside)
    rel_speed: float  # m/s, its forward speed minus the target's
    closing: float  # m/s, rate the gap shrinks (> 0 closing)
    in_path: bool  # in the target's lane / path
    ttc: float | None  # s, only when closing in the path (or cutting in); None otherwise
    thw: float | None  # s, time headway of the follower of the pair, when in the path
    drift: float  # m/s lateral speed toward the target's lane centre (+ toward)
    cut_in: bool  # adjacent lane, ahead or alongside, drifting into the target's lane


@dataclasses.dataclass(frozen=True)
class SceneFacts:
    task: str
    road: str  # "highway" / "urban"
    rate_hz: float
    history_s: float  # task history span (s), t0 included
    sensing_m: float  # neighbours farther than this at t0 are not in the window
    horizons_s: tuple[int, ...]  # whole seconds of the future the prediction covers
    lane_known: bool  # lane ids given by the source and the target's lane known at t0
    #                   (else lanes are inferred from geometry)
    lanes_left: int  # lanes seen to the target's left (from neighbours or its own history)
    lanes_right: int
    density: float
    density_unit: str
    target: TargetFacts
    neighbours: tuple[NeighbourFacts, ...]  # nearest first
    recording: int = -1
    agent_id: int = -1
    frame: int = -1

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["horizons_s"] = list(self.horizons_s)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SceneFacts:
        kw = dict(d)
        kw["horizons_s"] = tuple(kw["horizons_s"])
        kw["target"] = TargetFacts(**kw["target"])
        kw["neighbours"] = tuple(NeighbourFacts(**n) for n in kw["neighbours"])
        return cls(**kw)

    @property
    def type_counts(self) -> dict[str, int]:
        """Neighbours per type, in AgentType order."""
        out: dict[str, int] = {}
        for t in AgentType:
            k = sum(n.type == t.name.lower() for n in self.neighbours)
            if k:
                out[t.name.lower()] = k
        return out
