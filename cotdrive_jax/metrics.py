"""Forecast metrics (docs/design.md section 6), exact over many batches.

Every metric scores the **most probable** mode's means (argmax of the predicted mode
probability); the ground-truth maneuver is never used at evaluation. Units: metres.

- RMSE at horizon h seconds, step index i = round(h * rate_hz) - 1 (highway 5 Hz: 1..5 s
  are future steps 5, 10, .., 25, indices 4, 9, .., 24):
      rmse_h = sqrt( sum over windows valid at i of ||pred_i - fut_i||^2 / #windows valid at i ).
  rmse_avg is the plain mean of the per-horizon RMSEs (the paper's AVG column), not an
  RMSE pooled over horizons.
- ADE of a window: mean Euclidean error over its valid future steps; FDE: the error at its
  last valid step. ade / fde: mean over windows with at least one valid step (each window
  weighs the same). Per agent-type group of the target (tracks.VEHICLE_TYPES, with
  UNKNOWN; PEDESTRIAN_TYPES; BIKE_TYPES), and WSADE = 0.20 ADE_veh + 0.58 ADE_ped +
  0.22 ADE_bike (WSFDE likewise); wsade/wsfde are None when any group has no window.
- minADE_k / minFDE_k over the k most probable modes: per window, the smallest ADE and
  (chosen separately) the smallest FDE over the modes, then the mean over windows.
  MR_k: fraction of windows whose best FDE exceeds `miss_threshold_m` (2 m).
Windows without a valid future step (padding) count nowhere.

`ForecastMetrics` accumulates float64 sums and integer counts on the host (numpy), so
evaluating batch by batch (or merging shards with `merge`) equals one pass over all windows.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from cotdrive_jax.data.tasks import get_task
from cotdrive_jax.data.tracks import BIKE_TYPES, PEDESTRIAN_TYPES, VEHICLE_TYPES

GROUPS = ("vehicle", "pedestrian", "bike")
GROUP_TYPES = {"vehicle": VEHICLE_TYPES, "pedestrian": PEDESTRIAN_TYPES, "bike": BIKE_TYPES}
WS_WEIGHTS = {"vehicle": 0.20, "pedestrian": 0.58, "bike": 0.22}  # ApolloScape WSADE
MISS_THRESHOLD_M = 2.0


def most_probable_trajectory(*, traj, mode_log_prob):
    """Means of the argmax mode: traj (B, M, T, >=2), mode_log_prob (B, M) -> (B, T, 2).

    Ties go to the lowest mode index (as top_k_trajectories' first entry)."""
    traj = jnp.asarray(traj)
    best = jnp.argmax(jnp.asarray(mode_log_prob), axis=-1)
    return jnp.take_along_axis(traj[..., :2], best[:, None, None, None], axis=1)[:, 0]


def top_k_trajectories(*, traj, mode_log_prob, k: int):
    """Means of the k most probable modes, most probable first: (B, k, T, 2).

    k is capped at M (a one-mode model gives (B, 1, T, 2)); ties go to the lower index."""
    traj = jnp.asarray(traj)
    k = min(int(k), traj.shape[1])
    _, idx = jax.lax.top_k(jnp.asarray(mode_log_prob), k)
    return jnp.take_along_axis(traj[..., :2], idx[:, :, None, None], axis=1)


def horizon_key(h: float) -> str:
    """'rmse_1s' for 1.0, 'rmse_0.5s' for 0.5."""
    return f"rmse_{h:g}s"


def default_horizons(*, rate_hz: float, fut_steps: int) -> tuple[float, ...]:
    """Whole seconds 1 .. floor(fut_steps / rate_hz) (highway: 1..5, urban: 1..3)."""
    return tuple(float(h) for h in range(1, int(math.floor(fut_steps / rate_hz + 1e-9)) + 1))


def _group_of(agent_type: np.ndarray) -> np.ndarray:
    """(B,) group index into GROUPS, -1 where the type is in none."""
    out = np.full(agent_type.shape, -1, np.int64)
    for g, name in enumerate(GROUPS):
        out[np.isin(agent_type, [int(t) for t in GROUP_TYPES[name]])] = g
    return out


def _ade_fde(err: np.ndarray, valid: np.ndarray):
    """err (..., T), valid (..., T) -> per-window ADE, FDE (NaN-free where any valid)."""
    n = valid.sum(-1)
    ade = np.where(valid, err, 0.0).sum(-1) / np.maximum(n, 1)
    last = valid.shape[-1] - 1 - np.argmax(valid[..., ::-1], axis=-1)
    fde = np.take_along_axis(err, last[..., None], axis=-1)[..., 0]
    return ade, np.where(n > 0, fde, 0.0)


class ForecastMetrics:
    """Streaming accumulator; `update` per batch, `result()` -> JSON-able dict.

    ForecastMetrics(task) takes rate_hz and fut_steps from a tasks.TaskSpec; or pass
    rate_hz and fut_steps (and optionally horizons_s) directly.
    """

    def __init__(self, task=None, *, rate_hz: float | None = None,
                 fut_steps: int | None = None, horizons_s=None,
                 miss_threshold_m: float = MISS_THRESHOLD_M):
        if task is not None:
            rate_hz = task.rate_hz if rate_hz is None else rate_hz
            fut_steps = task.fut_steps if fut_steps is None else fut_steps
        if rate_hz is None or fut_steps is None:
            raise ValueError("ForecastMetrics needs a task or rate_hz and fut_steps")
        self.rate_hz, self.fut_steps = float(rate_hz), int(fut_steps)
        if horizons_s is None:
            horizons_s = default_horizons(rate_hz=self.rate_hz, fut_steps=self.fut_steps)
        self.horizons_s = tuple(float(h) for h in horizons_s)
        idx = []
        for h in self.horizons_s:
            steps = h * self.rate_hz
            if abs(steps - round(steps)) > 1e-6 or not 1 <= round(steps) <= self.fut_steps:
                raise ValueError(f"horizon {h} s is not a future step at {self.rate_hz} Hz "
                                 f"with {self.fut_steps} steps")
            idx.append(int(round(steps)) - 1)
        self.horizon_index = np.asarray(idx, np.int64)
        self.miss_threshold_m = float(miss_threshold_m)
        self.reset()

    def reset(self) -> None:
        nh, ng = len(self.horizons_s), len(GROUPS)
        self.sq_sum = np.zeros(nh)  # sum of squared error at each horizon
        self.sq_count = np.zeros(nh, np.int64)
        self.ade_sum = self.fde_sum = 0.0
        self.count = 0  # windows with a valid future step
        self.group_ade = np.zeros(ng)
        self.group_fde = np.zeros(ng)
        self.group_count = np.zeros(ng, np.int64)
        self.k: int | None = None
        self.min_ade_sum = self.min_fde_sum = 0.0
        self.miss_count = 0
        self.mode_count = 0

    def update(self, *, pred, fut, fut_valid, agent_type=None, modes=None) -> None:
        """pred (B, T, 2) most-probable-mode means; fut (B, T, 2); fut_valid (B, T) bool;
        agent_type (B,) target types, or (B, A) with the target at agent 0 (None: no
        per-type groups); modes (B, K, T, 2) most probable first (minADE_K etc.)."""
        pred = np.asarray(pred, np.float64)[..., :2]
        fut = np.asarray(fut, np.float64)
        valid = np.asarray(fut_valid, bool)
        if pred.shape != fut.shape or valid.shape != fut.shape[:-1]:
            raise ValueError(f"pred {pred.shape}, fut {fut.shape}, fut_valid {valid.shape}")
        if fut.shape[1] != self.fut_steps:
            raise ValueError(f"{fut.shape[1]} future steps, metrics set for {self.fut_steps}")
        fut = np.where(valid[..., None], fut, 0.0)  # masked targets may hold anything
        err = np.where(valid, np.linalg.norm(np.where(valid[..., None], pred, 0.0) - fut,
                                             axis=-1), 0.0)
        vh = valid[:, self.horizon_index]
        self.sq_sum += np.where(vh, err[:, self.horizon_index] ** 2, 0.0).sum(0)
        self.sq_count += vh.sum(0)
        ok = valid.any(-1)
        ade, fde = _ade_fde(err, valid)
        self.ade_sum += float(ade[ok].sum())
        self.fde_sum += float(fde[ok].sum())
        self.count += int(ok.sum())
        if agent_type is not None:
            at = np.asarray(agent_type)
            at = at[:, 0] if at.ndim == 2 else at
            group = _group_of(at)
            for g in range(len(GROUPS)):
                sel = ok & (group == g)
                self.group_ade[g] += ade[sel].sum()
                self.group_fde[g] += fde[sel].sum()
                self.group_count[g] += int(sel.sum())
        if modes is not None:
            modes = np.asarray(modes, np.float64)[..., :2]
            if (modes.ndim != 4 or modes.shape[0] != fut.shape[0]
                    or modes.shape[2:] != fut.shape[1:]):
                raise ValueError(f"modes {modes.shape} do not match fut {fut.shape}")
            if self.k is not None and modes.shape[1] != self.k:
                raise ValueError(f"modes have k={modes.shape[1]}, earlier batches k={self.k}")
            self.k = modes.shape[1]
            merr = np.linalg.norm(modes - fut[:, None], axis=-1)
            mvalid = np.broadcast_to(valid[:, None], merr.shape)
            made, mfde = _ade_fde(np.where(mvalid, merr, 0.0), mvalid)
            best_ade, best_fde = made.min(1)[ok], mfde.min(1)[ok]
            self.min_ade_sum += float(best_ade.sum())
            self.min_fde_sum += float(best_fde.sum())
            self.miss_count += int((best_fde > self.miss_threshold_m).sum())
            self.mode_count += int(ok.sum())

    def update_outputs(self, *, outputs, batch, k: int | None = None) -> None:
        """Convenience: score a Forecaster output dict on a batch (most probable mode;
        with k, also the k most probable modes, k capped at the number of modes)."""
        pred = most_probable_trajectory(traj=outputs["traj"],
                                        mode_log_prob=outputs["mode_log_prob"])
        modes = None
        if k is not None:
            modes = top_k_trajectories(traj=outputs["traj"],
                                       mode_log_prob=outputs["mode_log_prob"], k=k)
        self.update(pred=pred, fut=batch["fut"], fut_valid=batch["fut_valid"],
                    agent_type=batch.get("agent_type"), modes=modes)

    def merge(self, other: ForecastMetrics) -> ForecastMetrics:
        """Add another accumulator's sums (same horizons) into this one; returns self."""
        if other.horizons_s != self.horizons_s or other.fut_steps != self.fut_steps:
            raise ValueError("merging metrics with different horizons")
        if self.k is not None and other.k is not None and self.k != other.k:
            raise ValueError(f"merging metrics with k={self.k} and k={other.k}")
        self.sq_sum += other.sq_sum
        self.sq_count += other.sq_count
        self.ade_sum += other.ade_sum
        self.fde_sum += other.fde_sum
        self.count += other.count
        self.group_ade += other.group_ade
        self.group_fde += other.group_fde
        self.group_count += other.group_count
        self.k = self.k if self.k is not None else other.k
        self.min_ade_sum += other.min_ade_sum
        self.min_fde_sum += other.min_fde_sum
        self.miss_count += other.miss_count
        self.mode_count += other.mode_count
        return self

    def result(self) -> dict:
        """JSON-able dict: floats in metres (None where nothing was counted) and counts.

        Keys: rmse_<h>s per horizon and rmse_avg, count_<h>s (windows valid at h), ade, fde,
        num_windows; with agent types ade_/fde_/num_<group> and wsade, wsfde; with modes
        minade_<k>, minfde_<k>, mr_<k>."""
        def ratio(s, n):
            return float(s) / int(n) if n > 0 else None

        out: dict = {}
        rmses = []
        for h, s, n in zip(self.horizons_s, self.sq_sum, self.sq_count, strict=True):
            r = math.sqrt(s / n) if n > 0 else None
            out[horizon_key(h)] = r
            out[f"count_{h:g}s"] = int(n)
            if r is not None:
                rmses.append(r)
        # Over the horizons that have windows (all of them on real data; a tiny split may
        # have none at the far horizons, and training still needs a number to rank by).
        out["rmse_avg"] = float(np.mean(rmses)) if rmses else None
        out["ade"] = ratio(self.ade_sum, self.count)
        out["fde"] = ratio(self.fde_sum, self.count)
        out["num_windows"] = int(self.count)
        if self.group_count.sum() > 0:
            for g, name in enumerate(GROUPS):
                out[f"ade_{name}"] = ratio(self.group_ade[g], self.group_count[g])
                out[f"fde_{name}"] = ratio(self.group_fde[g], self.group_count[g])
                out[f"num_{name}"] = int(self.group_count[g])
            complete = bool((self.group_count > 0).all())
            for m in ("ade", "fde"):
                out[f"ws{m}"] = (sum(WS_WEIGHTS[g] * out[f"{m}_{g}"] for g in GROUPS)
                                 if complete else None)
        if self.k is not None:
            k = self.k
            out[f"minade_{k}"] = ratio(self.min_ade_sum, self.mode_count)
            out[f"minfde_{k}"] = ratio(self.min_fde_sum, self.mode_count)
            out[f"mr_{k}"] = ratio(self.miss_count, self.mode_count)
        return out


def table_columns(task) -> list[tuple[str, str]]:
    """(result key, column header) of the paper's table for a task (TaskSpec or its name)."""
    if isinstance(task, str):
        task = get_task(task)
    if task.name == "nuscenes":
        return [("minade_5", "minADE_5"), ("minfde_5", "minFDE_5"), ("mr_5", "MR_5")]
    if not task.highway:
        return ([(f"ade_{g}", f"ADE {g[:3]}") for g in GROUPS] + [("wsade", "WSADE")]
                + [(f"fde_{g}", f"FDE {g[:3]}") for g in GROUPS] + [("wsfde", "WSFDE")])
    hs = default_horizons(rate_hz=task.rate_hz, fut_steps=task.fut_steps)
    return [(horizon_key(h), f"{h:g} s") for h in hs] + [("rmse_avg", "AVG")]


def format_table(results: dict[str, dict], task) -> str:
    """Markdown table, one row per named result (e.g. {"model": .., "constant velocity": ..}).

    Columns follow the paper for the task: highway RMSE (m) at 1..5 s and AVG; urban ADE/FDE
    per type and WSADE/WSFDE; nuscenes minADE_5/minFDE_5/MR_5. Missing values print '-'."""
    cols = table_columns(task)
    head = ["model"] + [h for _, h in cols]
    rows = [head, ["---"] * len(head)]
    for name, res in results.items():
        cells = [str(name)]
        for key, _ in cols:
            v = res.get(key)
            cells.append("-" if v is None else f"{v:.3f}" if key.startswith("mr_")
                         else f"{v:.2f}")
        rows.append(cells)
    return markdown_table(rows)


def markdown_table(rows: list[list[str]]) -> str:
    """Rows of cells (the first the header, the second '---' separators) as a markdown
    table with aligned columns."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True))
                     + " |" for r in rows)
