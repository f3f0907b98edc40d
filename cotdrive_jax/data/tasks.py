"""Prediction tasks (docs/design.md section 1) and the window schema they produce.

A window is one prediction problem: a target agent at time t0, its history and future,
and up to `max_neighbours` other agents' histories, all in the target's frame at t0:
origin at the target's position, +y forward, +x to the target's right (CS-LSTM's
convention: x lateral, y longitudinal). Highway tasks take forward as the direction of
travel (+x of the normalised world frame); urban tasks rotate by the target's heading.

Shapes are (windows, agents, time, features); agent 0 is the target.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Per-step agent state features, in this order, in the target frame.
FEATURES = ("x", "y", "heading", "speed", "accel", "lane_offset")
NUM_FEATURES = len(FEATURES)

LATERAL = ("keep", "left", "right")  # CS-LSTM order
# Longitudinal order makes num_lon=2 CS-LSTM's (normal, braking): accelerate folds into keep.
LONGITUDINAL = ("keep", "decelerate", "accelerate")

SPLITS = ("train", "val", "test")


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    name: str
    rate_hz: float  # task sampling rate
    hist_steps: int  # history points including t0
    fut_steps: int  # future points after t0
    max_neighbours: int
    neighbour_radius_m: float  # neighbours farther than this at t0 are ignored
    highway: bool  # True: forward = +x world and lanes give lateral labels
    lane_window_s: float = 4.0  # lateral label looks this far back and ahead (CS-LSTM)
    decel_ratio: float = 0.8  # mean future / mean history speed below this: decelerate
    accel_ratio: float = 1.25  # above this: accelerate (STDAN thresholds)
    turn_deg: float = 30.0  # urban: future heading change beyond this is a turn
    min_speed_mps: float = 0.5  # speed floor in the speed ratio (standing agents)
    min_hist_steps: int = 0  # windows need this many contiguous history points; 0 = all
    min_fut_steps: int = 1  # windows need at least this many contiguous future points
    stride: int = 1  # a window at every `stride`-th task step of each track
    # Highway: a carriageway without lane ids is refused (its lateral labels would be
    # guesses); False labels it by lateral displacement beyond half a lane instead.
    lanes_required: bool = True
    # Lateral "keep" for a target within this of its t0 position over the window's whole
    # valid history and future (labels.keep_if_standing; urban and highway alike).
    min_path_m: float = 1.0

    @property
    def required_hist(self) -> int:
        return self.hist_steps if self.min_hist_steps <= 0 else self.min_hist_steps

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def replace(self, **kw) -> TaskSpec:
        return dataclasses.replace(self, **kw)


TASKS = {
    "highway": TaskSpec("highway", 5.0, 16, 25, 8, 60.0, True),
    # Urban agents enter and leave often: one second of history (2 points) suffices,
    # the rest is masked (ApolloScape's challenge predicts every agent in view).
    "urban": TaskSpec("urban", 2.0, 6, 6, 16, 40.0, False, min_hist_steps=2),
    "nuscenes": TaskSpec("nuscenes", 2.0, 5, 8, 16, 40.0, False, min_hist_steps=2),
}


def get_task(name: str, **overrides) -> TaskSpec:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose one of {sorted(TASKS)}")
    return TASKS[name].replace(**overrides) if overrides else TASKS[name]


def window_schema(task: TaskSpec) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Field name -> (per-window shape, dtype). Every window array has these fields."""
    a, h, f = 1 + task.max_neighbours, task.hist_steps, task.fut_steps
    return {
        # (agents, time, features) history of target + neighbours, target frame.
        "hist": ((a, h, NUM_FEATURES), np.dtype(np.float32)),
        "hist_valid": ((a, h), np.dtype(bool)),
        # lane_offset is meaningful: both this agent's and the target's lane are known.
        "lane_valid": ((a, h), np.dtype(bool)),
        # (time, 2) target future x, y (metres, target frame).
        "fut": ((f, 2), np.dtype(np.float32)),
        "fut_valid": ((f,), np.dtype(bool)),
        "agent_valid": ((a,), np.dtype(bool)),  # agent present at t0
        "agent_type": ((a,), np.dtype(np.int8)),  # tracks.AgentType
        "agent_size": ((a, 2), np.dtype(np.float32)),  # length, width (m)
        "lane_known": ((), np.dtype(bool)),  # lane_offset feature is meaningful
        "lat": ((), np.dtype(np.int8)),  # index into LATERAL
        "lon": ((), np.dtype(np.int8)),  # index into LONGITUDINAL
        # Identity and the map back to the world frame (for plots and the teacher).
        "recording": ((), np.dtype(np.int32)),
        "agent_id": ((), np.dtype(np.int64)),
        "frame": ((), np.dtype(np.int64)),  # source frame number at t0
        "t0": ((), np.dtype(np.float64)),  # seconds
        "origin": ((2,), np.dtype(np.float64)),  # world x, y of the target at t0
        "theta": ((), np.dtype(np.float32)),  # world heading of the target frame's +y
        "neighbour_id": ((task.max_neighbours,), np.dtype(np.int64)),  # -1 empty
        "split": ((), np.dtype(np.int8)),  # index into SPLITS
    }
