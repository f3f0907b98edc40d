"""Hand-built single windows for the text tests: agents on straight paths with constant
acceleration and lateral speed, written in the target frame at t0 like data/windows.py
(+y forward, +x right, lane offsets in lanes to the right of the target's lane)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cotdrive_jax.data import tasks as tasks_lib
from cotdrive_jax.data.tracks import AgentType

LANE = 3.5


@dataclasses.dataclass
class Agent:
    x: float = 0.0  # m right of the target at t0
    y: float = 0.0  # m ahead of the target at t0
    speed: float = 25.0  # m/s forward at t0
    accel: float = 0.0  # m/s^2, constant over the history
    vx: float = 0.0  # m/s lateral (+ right), constant over the history
    yaw_rate: float = 0.0  # rad/s CCW, constant (urban turns)
    type: int = int(AgentType.CAR)
    size: tuple[float, float] = (4.5, 1.8)
    steps: int | None = None  # valid history steps ending at t0 (None: all)


def window(task: tasks_lib.TaskSpec, target: Agent, neighbours=(), *,
           lane_known: bool | None = None) -> dict[str, np.ndarray]:
    """One window (window_schema fields, no batch axis) with these agents."""
    lane_known = task.highway if lane_known is None else lane_known
    schema = tasks_lib.window_schema(task)
    out = {k: np.zeros(shape, dtype) for k, (shape, dtype) in schema.items()}
    h, dt = task.hist_steps, task.dt
    times = (np.arange(h) - (h - 1)) * dt  # <= 0
    agents = [target, *neighbours]
    if len(agents) > 1 + task.max_neighbours:
        raise ValueError("too many neighbours for the task")
    for a, ag in enumerate(agents):
        n = h if ag.steps is None else ag.steps
        valid = np.arange(h) >= h - n
        speed = np.maximum(ag.speed + ag.accel * times, 0.0)
        if ag.yaw_rate:
            # Integrate backwards from t0 along a turn of constant rate (heading 0 at t0
            # for the target: the urban frame rotates with it).
            heading = ag.yaw_rate * times
            fx = -np.sin(heading) * speed
            fy = np.cos(heading) * speed
            x, y = np.empty(h), np.empty(h)
            x[-1], y[-1] = ag.x, ag.y
            for k in range(h - 1, 0, -1):
                x[k - 1] = x[k] - fx[k] * dt
                y[k - 1] = y[k] - fy[k] * dt
        else:
            heading = np.full(h, math.atan2(-ag.vx, max(ag.speed, 1e-3)) if ag.vx else 0.0)
            x = ag.x + ag.vx * times
            y = ag.y + ag.speed * times + 0.5 * ag.accel * times ** 2
        x = x - (x[-1] - ag.x)  # exactly at (x, y) at t0
        y = y - (y[-1] - ag.y)
        lane = np.round(x / LANE) if task.highway else np.zeros(h)
        out["hist"][a, :, 0] = np.where(valid, x, 0)
        out["hist"][a, :, 1] = np.where(valid, y, 0)
        out["hist"][a, :, 2] = np.where(valid, heading, 0)
        out["hist"][a, :, 3] = np.where(valid, speed, 0)
        out["hist"][a, :, 4] = np.where(valid, ag.accel, 0)
        out["hist"][a, :, 5] = np.where(valid & lane_known, lane, 0)
        out["hist_valid"][a] = valid
        out["lane_valid"][a] = valid & lane_known
        out["agent_valid"][a] = True
        out["agent_type"][a] = ag.type
        out["agent_size"][a] = ag.size
    # The target's own lane at t0 is the reference: shift its history's lane offsets.
    if lane_known and task.highway:
        ref = np.round(target.x / LANE)
        out["hist"][:, :, 5] -= np.where(out["lane_valid"], ref, 0)
    out["lane_known"] = np.asarray(lane_known)
    out["neighbour_id"][:] = -1
    out["neighbour_id"][:len(neighbours)] = np.arange(1, len(neighbours) + 1)
    out["fut_valid"][:] = True
    return {k: np.asarray(v, dtype=schema[k][1]) for k, v in out.items()}


def empty_highway(task) -> dict[str, np.ndarray]:
    return window(task, Agent(speed=28.0))


def cut_in(task) -> dict[str, np.ndarray]:
    """A car one lane to the left, just ahead (gap ~5 m), slower, drifting into the
    target's lane at 0.8 m/s."""
    return window(task, Agent(speed=27.0),
                  [Agent(x=-2.6, y=10.0, speed=23.0, vx=0.8),
                   Agent(x=3.5, y=-30.0, speed=26.0)])


def lane_change_left(task) -> dict[str, np.ndarray]:
    """The target drifting left at 0.5 m/s for the whole history (1.5 m, still in its
    lane); a free left lane."""
    return window(task, Agent(x=0.0, speed=26.0, vx=-0.5),
                  [Agent(x=-3.5, y=-45.0, speed=25.0), Agent(x=0.0, y=60.0, speed=24.0)])


def lane_change_right(task) -> dict[str, np.ndarray]:
    return window(task, Agent(x=0.0, speed=26.0, vx=0.5),
                  [Agent(x=3.5, y=-45.0, speed=25.0), Agent(x=0.0, y=60.0, speed=24.0)])


def braking_behind_slow_leader(task) -> dict[str, np.ndarray]:
    """The target closing fast on a much slower leader, already braking."""
    return window(task, Agent(speed=30.0, accel=-2.5),
                  [Agent(x=0.0, y=25.0, speed=12.0, accel=-1.0)])


def worked_example(task) -> dict[str, np.ndarray]:
    """The scene of the prompts' worked examples (prompts/*.toml): a car closing on a
    slower leader and drifting left into a free lane, a truck being passed on the right."""
    return window(task, Agent(speed=27.5, accel=-0.4, vx=-0.45),
                  [Agent(x=0.0, y=24.0, speed=23.5, accel=-0.2),
                   Agent(x=-3.5, y=-38.0, speed=29.0, accel=0.1),
                   Agent(x=3.5, y=12.0, speed=22.5, type=int(AgentType.TRUCK), size=(16.0, 2.55)),
                   Agent(x=-3.5, y=52.0, speed=30.0)])
