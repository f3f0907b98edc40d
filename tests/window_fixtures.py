"""Small random-but-valid prepared-window directories for tests (no readers needed)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from cotdrive_jax.data import store
from cotdrive_jax.data import tasks as tasks_lib
from cotdrive_jax.data.tracks import AgentType


def small_task(name: str = "highway", **overrides) -> tasks_lib.TaskSpec:
    """A task with few neighbours / steps so fixtures stay tiny."""
    base = tasks_lib.get_task(name)
    kw = {"max_neighbours": 3, "hist_steps": 6, "fut_steps": 8}
    kw.update(overrides)
    return base.replace(**kw)


def make_windows(task: tasks_lib.TaskSpec, n: int, *, seed: int = 0, split: str = "train",
                 recording: int = 1) -> dict[str, np.ndarray]:
    """`n` windows with every window_schema field, shape (n,)+shape, schema dtypes.

    Values are plausible: the target sits at the origin at t0 heading +y, neighbours are
    within a few lanes, trailing masks are False (missing steps / agents), masked
    entries are zero.
    """
    rng = np.random.default_rng(seed)
    schema = tasks_lib.window_schema(task)
    a, h, f = 1 + task.max_neighbours, task.hist_steps, task.fut_steps
    dt = task.dt
    out: dict[str, np.ndarray] = {}

    speed = rng.uniform(5, 30, (n, a)).astype(np.float32)
    x0 = np.concatenate([np.zeros((n, 1)), rng.uniform(-8, 8, (n, a - 1))], 1)
    y0 = np.concatenate([np.zeros((n, 1)), rng.uniform(-50, 50, (n, a - 1))], 1)
    tt = (np.arange(h) - (h - 1)) * dt  # <= 0
    hist = np.zeros((n, a, h, tasks_lib.NUM_FEATURES), np.float32)
    hist[..., 0] = x0[..., None] + rng.normal(0, 0.05, (n, a, h))
    hist[..., 1] = y0[..., None] + speed[..., None] * tt
    hist[..., 2] = rng.normal(0, 0.03, (n, a, h))
    hist[..., 3] = speed[..., None]
    hist[..., 4] = rng.normal(0, 0.3, (n, a, h))
    hist[..., 5] = rng.uniform(-1.5, 1.5, (n, a, h))
    hist[:, 0, -1, :2] = 0.0  # target at the origin at t0

    n_agents = rng.integers(1, a + 1, n)  # target always present
    agent_valid = np.arange(a)[None] < n_agents[:, None]
    first = rng.integers(0, h, (n, a))
    first[:, 0] = rng.integers(0, max(1, h // 2), n)
    hist_valid = (np.arange(h)[None, None] >= first[..., None]) & agent_valid[..., None]
    hist_valid[:, :, -1] = agent_valid  # present at t0
    hist[~hist_valid] = 0.0

    nf = rng.integers(task.min_fut_steps, f + 1, n)
    fut_valid = np.arange(f)[None] < nf[:, None]
    ft = np.arange(1, f + 1) * dt
    fut = np.stack([rng.normal(0, 0.2, (n, f)), speed[:, :1] * ft], -1).astype(np.float32)
    fut[~fut_valid] = 0.0

    agent_type = rng.choice([int(AgentType.CAR), int(AgentType.TRUCK)], (n, a)).astype(np.int8)
    agent_type[~agent_valid] = int(AgentType.UNKNOWN)
    size = np.stack([rng.uniform(4, 12, (n, a)), rng.uniform(1.7, 2.6, (n, a))], -1)
    size[~agent_valid] = 0.0
    neighbour_id = np.where(agent_valid[:, 1:], rng.integers(0, 10_000, (n, a - 1)), -1)

    out.update(
        hist=hist, hist_valid=hist_valid, lane_valid=hist_valid.copy(), fut=fut,
        fut_valid=fut_valid,
        agent_valid=agent_valid, agent_type=agent_type, agent_size=size,
        lane_known=np.full(n, task.highway),
        lat=rng.integers(0, len(tasks_lib.LATERAL), n),
        lon=rng.integers(0, len(tasks_lib.LONGITUDINAL), n),
        recording=np.full(n, recording),
        agent_id=rng.integers(0, 10_000, n),
        frame=rng.integers(0, 100_000, n),
        t0=rng.uniform(0, 1000, n),
        origin=np.stack([rng.uniform(0, 400, n), rng.uniform(5, 15, n)], -1),
        theta=(np.zeros(n) if task.highway else rng.uniform(-np.pi, np.pi, n)),
        neighbour_id=neighbour_id,
        split=np.full(n, tasks_lib.SPLITS.index(split)),
    )
    for k, (shape, dtype) in schema.items():
        out[k] = np.ascontiguousarray(np.asarray(out[k]).astype(dtype))
        assert out[k].shape == (n, *shape), (k, out[k].shape)
    assert set(out) == set(schema)
    return out


def lane_markings_for(recording: int = 1) -> dict:
    """meta["lane_markings"] in the highD reader's shape: {str(recording): [y, ...]}."""
    return {str(recording): [2.0, 5.75, 9.5, 13.25, 17.0]}


def write_prepared(root: str | Path, task: tasks_lib.TaskSpec,
                   counts: dict[str, int] | None = None, *, seed: int = 0,
                   lane_markings: dict | None = None) -> Path:
    """A prepared directory (windows/{split}/*.npy + meta.json) of random windows."""
    root = Path(root)
    counts = counts or {"train": 40, "val": 10, "test": 12}
    for i, (split, n) in enumerate(counts.items()):
        store.save_split(root, split, make_windows(task, n, seed=seed + i, split=split))
    meta = {"task": dataclasses.asdict(task), "source": "fixture", "seed": seed,
            "counts": dict(counts)}
    if lane_markings is not None:
        meta["lane_markings"] = lane_markings
    store.save_meta(root, meta)
    assert store.task_from_meta(store.load_meta(root)) == task
    return root
