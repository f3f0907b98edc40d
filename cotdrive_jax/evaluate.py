"""Evaluate a trained forecaster on a split, next to constant velocity.

    python -m cotdrive_jax.evaluate --workdir runs/sumo_highway/train [--split test]
        [--checkpoint best|latest] [--batch-size 256] [--figures 4] [--top-k 0]

Restores the best validation checkpoint (or the newest with --checkpoint latest) of a
`cotdrive_jax.train` workdir, rebuilds the model from its config.json, runs every window
of the split and prints the paper's table (metrics.format_table): highway RMSE at 1..5 s
and AVG; urban ADE/FDE per agent type and WSADE/WSFDE; then minADE_k / minFDE_k / MR_k of
the k most probable modes. The model and the constant-velocity baseline go through the
same ForecastMetrics code. Scores use the most probable mode (never the true maneuver).

    python -m cotdrive_jax.evaluate --pretrained DIR --windows W [--text T] [--out O]

scores a pretrained folder (cotdrive_jax/pretrained.py) instead, on prepared windows W
with the text dataset T (features of the encoder DIR/config.json names; without --text,
the training text folder, else no annotations), writing to O (default DIR/eval).

Writes WORKDIR/eval/{split}.json (both results, the table, the checkpoint used) and
WORKDIR/eval/{split}_window<i>.png: the target's history and neighbours, the ground-truth
future, every mode's mean (line width by probability) with 1-sigma ellipses of the most
probable modes, and the constant-velocity rollout.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from cotdrive_jax import cli_logging
from cotdrive_jax import pretrained as pretrained_lib
from cotdrive_jax import sharding as sharding_lib
from cotdrive_jax.baselines import constant_velocity
from cotdrive_jax.data import forecast_inputs
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL
from cotdrive_jax.forecaster_setup import data_folders, restore_model
from cotdrive_jax.io_utils import write_json
from cotdrive_jax.losses import stage2_loss
from cotdrive_jax.metrics import (
    ForecastMetrics,
    format_table,
    markdown_table,
    most_probable_trajectory,
    top_k_trajectories,
)
from cotdrive_jax.model.config import num_modes as model_modes

log = logging.getLogger("cotdrive_jax.evaluate")

MODEL_NAME = "CoT-Drive (ours)"
CV_NAME = "constant velocity"


def _eval_batch_size(requested: int, mesh) -> int:
    n = mesh.devices.size  # every process's devices: the global batch splits over them
    return max(n, -(-int(requested) // n) * n)


class SplitRunner:
    """One jitted forward + loss + mode selection, run over a split's arrays in order.

    Last batches are filled up to the batch size by repeating their own rows; metrics count
    only the real rows. The reported loss is the mean over batches of stage2_loss (the
    filled rows of a last batch count there, a small bias documented here)."""

    def __init__(self, graphdef, mesh, config, task, *, top_k: int | None = None,
                 batch_size: int | None = None):
        self.mesh, self.task, self.config = mesh, task, config
        self.batch_size = _eval_batch_size(batch_size or config.eval.batch_size, mesh)
        num_modes = model_modes(config.model)  # 1 for ensemble "0"
        k = top_k if top_k is not None else config.eval.get("top_k", 0)
        self.k = min(int(k) or num_modes, num_modes)  # the k actually scored
        alpha, num_lon, k_ = float(config.train.alpha), int(config.model.num_lon), self.k

        def step(params, rest, batch):
            model = nnx.merge(graphdef, params, rest)
            outputs = model(batch)
            _, metrics = stage2_loss(outputs=outputs, batch=batch, alpha=alpha, num_lon=num_lon)
            pred = most_probable_trajectory(traj=outputs["traj"],
                                            mode_log_prob=outputs["mode_log_prob"])
            modes = top_k_trajectories(traj=outputs["traj"],
                                       mode_log_prob=outputs["mode_log_prob"], k=k_)
            return {"pred": pred, "modes": modes}, metrics

        repl, data = sharding_lib.replicated(mesh), sharding_lib.batch_sharding(mesh)
        self._step = jax.jit(step, in_shardings=(repl, repl, data), out_shardings=(data, repl))

    def run(self, params, rest, arrays: dict[str, np.ndarray], *, limit: int = 0,
            baseline: bool = False) -> dict:
        """{"model": ForecastMetrics result, "loss": mean stage-2 metrics, "seconds",
        and with `baseline` "constant_velocity": its result}."""
        model_m = ForecastMetrics(self.task)
        cv_m = ForecastMetrics(self.task) if baseline else None
        sums: dict[str, float] = {}
        batches = 0
        t0 = time.perf_counter()
        for host, real, _ in forecast_inputs.iter_eval_batches(arrays, self.batch_size,
                                                               limit=limit):
            batch = sharding_lib.shard_global_batch(forecast_inputs.batch_fields(host),
                                                    self.mesh)
            out, metrics = self._step(params, rest, batch)
            out = {k: sharding_lib.to_host(v)[:real] for k, v in out.items()}
            metrics = jax.device_get(metrics)
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + float(v)
            batches += 1
            fut, fut_valid = host["fut"][:real], host["fut_valid"][:real]
            agent_type = host["agent_type"][:real]
            model_m.update(pred=out["pred"], fut=fut, fut_valid=fut_valid,
                           agent_type=agent_type, modes=out["modes"])
            if cv_m is not None:
                cv = constant_velocity(hist=host["hist"][:real],
                                       hist_valid=host["hist_valid"][:real],
                                       fut_steps=self.task.fut_steps, dt=self.task.dt)
                cv_m.update(pred=cv, fut=fut, fut_valid=fut_valid, agent_type=agent_type,
                            modes=cv[:, None])
        result = {"model": model_m.result(),
                  "loss": {k: v / max(batches, 1) for k, v in sums.items()},
                  "seconds": time.perf_counter() - t0}
        if cv_m is not None:
            result["constant_velocity"] = cv_m.result()
        return result


# ---------------------------------------------------------------------------- figures
def choose_windows(arrays: dict[str, np.ndarray], n: int) -> list[int]:
    """A few informative windows: lane changes first (spread over the split), then keeps."""
    if n <= 0:
        return []
    lat = arrays["lat"]
    ok = np.flatnonzero(arrays["fut_valid"].all(1))  # whole futures first
    if len(ok) < n:
        ok = np.flatnonzero(arrays["fut_valid"].any(1))
    changes = ok[lat[ok] != 0]
    keeps = ok[lat[ok] == 0]
    pick = []
    for group, count in ((changes, (n + 1) // 2), (keeps, n)):
        if len(group) and len(pick) < n:
            take = min(count, n - len(pick), len(group))
            pick += [int(group[i]) for i in np.linspace(0, len(group) - 1, take).astype(int)]
    return pick[:n]


def _ellipse(ax, mx, my, sx, sy, rho, **kw):
    from matplotlib.patches import Ellipse  # optional heavy dependency (figures)

    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    vals, vecs = np.linalg.eigh(cov)
    vals = np.maximum(vals, 0.0)
    # Plot axes: forward (y) horizontal, lateral (x) vertical -> swap the coordinates.
    v = vecs[:, 1]
    angle = np.degrees(np.arctan2(v[0], v[1]))
    ax.add_patch(Ellipse((my, mx), 2 * np.sqrt(vals[1]), 2 * np.sqrt(vals[0]), angle=angle,
                         **kw))


def save_mode_figures(graphdef, params, rest, arrays, task, indices, out_dir: Path, *,
                      split: str, config) -> list[Path]:
    """PNGs of the predicted modes with 1-sigma ellipses for `indices` windows."""
    import matplotlib  # optional heavy dependency: only figures need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # (after use("Agg"): no display)

    if not indices:
        return []
    host = {k: v[np.asarray(indices)] for k, v in arrays.items()}
    params_h, rest_h = jax.device_get((params, rest))

    @jax.jit
    def forward(p, r, b):
        return nnx.merge(graphdef, p, r)(b)

    outputs = jax.device_get(forward(params_h, rest_h, forecast_inputs.batch_fields(host)))
    traj, mlp = np.asarray(outputs["traj"]), np.asarray(outputs["mode_log_prob"])
    cv = constant_velocity(hist=host["hist"], hist_valid=host["hist_valid"],
                           fut_steps=task.fut_steps, dt=task.dt)
    num_lon = int(config.model.num_lon)
    lon_names = LONGITUDINAL[:num_lon] if num_lon > 1 else ("",)
    paths = []
    out_dir.mkdir(parents=True, exist_ok=True)
    for j, idx in enumerate(indices):
        fig, ax = plt.subplots(figsize=(11, 3.6))
        hv = host["hist_valid"][j]
        for a in range(1, hv.shape[0]):
            if hv[a].any():
                h = host["hist"][j, a][hv[a]]
                ax.plot(h[:, 1], h[:, 0], color="0.65", lw=1)
                ax.plot(h[-1, 1], h[-1, 0], "s", color="0.65", ms=4)
        h = host["hist"][j, 0][hv[0]]
        ax.plot(h[:, 1], h[:, 0], "k-", lw=2, label="history")
        fv = host["fut_valid"][j]
        origin = np.zeros((1, 2), np.float32)  # futures drawn from the target at t0
        f = np.concatenate([origin, host["fut"][j][fv]])
        ax.plot(f[:, 1], f[:, 0], "g-", lw=2, label="ground truth", zorder=5)
        ax.plot(cv[j, :, 1], cv[j, :, 0], "k--", lw=1.0,
                label="constant velocity")
        prob = np.exp(mlp[j])
        order = np.argsort(-prob)
        colors = plt.cm.tab10(np.arange(10))
        for r, m in enumerate(order):
            if r >= 3 and prob[m] < 0.05:
                continue
            t = traj[j, m]
            line = np.concatenate([origin, t[:, :2]])
            lat_name = LATERAL[m // num_lon] if traj.shape[1] > 1 else "single mode"
            lon_name = lon_names[m % num_lon] if traj.shape[1] > 1 else ""
            ax.plot(line[:, 1], line[:, 0], "-", color=colors[r % 10], lw=0.8 + 2.5 * prob[m],
                    label=f"{lat_name} {lon_name} p={prob[m]:.2f}".replace("  ", " "))
            if r < 2:  # 1-sigma ellipses of the two most probable modes
                for s in range(max(0, task.fut_steps // 5 - 1), task.fut_steps,
                               max(1, task.fut_steps // 5)):
                    _ellipse(ax, t[s, 0], t[s, 1], t[s, 2], t[s, 3], t[s, 4],
                             fill=False, ec=colors[r % 10], lw=0.8, alpha=0.8)
        ax.set_xlabel("forward y (m)")
        ax.set_ylabel("lateral x (m, right +)")
        ax.invert_yaxis()  # +x (right) drawn downward, as seen from above driving right
        lat = LATERAL[int(host["lat"][j])]
        ax.set_title(f"{split} window {idx}: true maneuver {lat} / "
                     f"{LONGITUDINAL[int(host['lon'][j])]}")
        ax.legend(fontsize=7, loc="upper left", ncol=2)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = out_dir / f"{split}_window{idx}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


# ---------------------------------------------------------------------------- evaluate
def min_k_table(results: dict[str, dict], k: int) -> str:
    keys = [f"minade_{k}", f"minfde_{k}", f"mr_{k}"]
    head = ["model", f"minADE_{k}", f"minFDE_{k}", f"MR_{k}"]
    rows = [head, ["---"] * 4]
    for name, res in results.items():
        ks = keys if keys[0] in res else [k_ for k_ in res if k_.startswith(("minade_",
                                                                              "minfde_",
                                                                              "mr_"))]
        cells = [name] + ["-" if res.get(x) is None else f"{res[x]:.3f}" for x in ks]
        rows.append(cells + ["-"] * (4 - len(cells)))
    return markdown_table(rows)


def evaluate(workdir: str | Path | None, split: str = "test", *, which: str = "best",
             batch_size: int | None = None, figures: int | None = None,
             top_k: int | None = None, windows: str | None = None, text: str | None = None,
             print_table: bool = True, pretrained: str | Path | None = None,
             out_dir: str | Path | None = None) -> dict:
    """Score `split` with the workdir's best (or newest) checkpoint, or with the
    `pretrained` folder (workdir None); writes to `out_dir` (default WORKDIR/eval or
    PRETRAINED/eval); returns the JSON dict."""
    if pretrained is not None:
        config, graphdef, params, rest, info = pretrained_lib.restore(
            pretrained, windows=windows, text=text, score_without_text=True)
        eval_dir = Path(out_dir) if out_dir else Path(pretrained) / "eval"
    else:
        workdir = Path(workdir)
        config, graphdef, params, rest, info = restore_model(workdir, which=which)
        if windows:
            config.data.windows = windows
        if text:
            config.data.text = text
            config.language.source = "teacher"
        eval_dir = Path(out_dir) if out_dir else workdir / "eval"
    folders = data_folders(config)
    task = forecast_inputs.task_of(folders["windows"])
    arrays = forecast_inputs.forecast_arrays(folders["windows"], folders["text"], split,
                                             slug=folders["slug"],
                                             text_dim=config.model.text_dim)
    mesh = sharding_lib.data_mesh()
    runner = SplitRunner(graphdef, mesh, config, task, top_k=top_k, batch_size=batch_size)
    out = runner.run(params, rest, arrays, baseline=True)
    results = {MODEL_NAME: out["model"], CV_NAME: out["constant_velocity"]}
    table = format_table(results, task)
    mink = min_k_table({MODEL_NAME: out["model"]}, runner.k)
    n = out["model"]["num_windows"]
    report = {"split": split, "task": task.name, "windows": n, **info,
              # fraction of windows with an annotation (the rest have no language input)
              "text_annotated": float(np.mean(arrays["text_valid"])),
              "model": out["model"], "constant_velocity": out["constant_velocity"],
              "loss": out["loss"], "seconds": out["seconds"], "top_k": runner.k,
              "table": table, "min_k_table": mink,
              "workdir": None if workdir is None else str(workdir)}
    nfig = config.eval.get("figures", 4) if figures is None else figures
    if jax.process_index() == 0:
        full = forecast_inputs.forecast_arrays(folders["windows"], folders["text"], split,
                                               slug=folders["slug"],
                                               text_dim=config.model.text_dim)
        pngs = save_mode_figures(graphdef, params, rest, full,
                                 task, choose_windows(full, int(nfig)), eval_dir,
                                 split=split, config=config)
        report["figures"] = [str(p) for p in pngs]
        write_json(eval_dir / f"{split}.json", report)
    if print_table:
        unit = "RMSE (m)" if task.highway else "ADE / FDE (m)"
        print(f"{split} split, {n} windows, {unit}; checkpoint {info['checkpoint']} "
              f"(step {info['step']}):")
        print(table)
        print()
        print(mink)
        print(f"-> {eval_dir / (split + '.json')}")
    return report


def evaluate_text_sources(workdir: str | Path, texts: dict[str, str | Path], *,
                          split: str = "test", which: str = "best",
                          batch_size: int | None = None, print_table: bool = True) -> dict:
    """The model's table once per annotation source, next to constant velocity.

    `texts` maps a name ("teacher", "student") to a text dataset folder with features of
    the same encoder (the run's data.feature_slug). Every source is scored on the same
    windows: those of `split` that *every* source annotates (the student annotates a
    subset on CPU), so the rows differ only in the language input. Writes
    WORKDIR/eval/{split}_text_sources.json."""
    if not texts:
        raise ValueError("no text sources to compare")
    workdir = Path(workdir)
    config, graphdef, params, rest, info = restore_model(workdir, which=which)
    folders = data_folders(config)
    task = forecast_inputs.task_of(folders["windows"])
    per_source = {name: forecast_inputs.forecast_arrays(
        folders["windows"], str(text), split, slug=folders["slug"],
        text_dim=config.model.text_dim) for name, text in texts.items()}
    common = np.logical_and.reduce([a["text_valid"] for a in per_source.values()])
    rows = np.flatnonzero(common)
    if not len(rows):
        raise ValueError(f"no {split} window is annotated by every source: "
                         + ", ".join(f"{n} {texts[n]} ({int(a['text_valid'].sum())})"
                                     for n, a in per_source.items()))
    runner = SplitRunner(graphdef, sharding_lib.data_mesh(), config, task,
                         batch_size=batch_size)
    results, cv = {}, None
    for name, arrays in per_source.items():
        out = runner.run(params, rest, {k: v[rows] for k, v in arrays.items()},
                         baseline=cv is None)
        cv = out.get("constant_velocity", cv)
        results[f"{MODEL_NAME}, {name} annotations"] = out["model"]
    results[CV_NAME] = cv
    table = format_table(results, task)
    report = {"split": split, "task": task.name, "windows": int(len(rows)),
              "window_indices": rows.tolist(), **info,
              "texts": {n: str(t) for n, t in texts.items()}, "results": results,
              "table": table, "workdir": str(workdir)}
    if jax.process_index() == 0:
        write_json(workdir / "eval" / f"{split}_text_sources.json", report)
    if print_table:
        print(f"{split} split, the {len(rows)} windows every source annotates; checkpoint "
              f"{info['checkpoint']} (step {info['step']}):")
        print(table)
    return report


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--workdir", help="a cotdrive_jax.train workdir")
    src.add_argument("--pretrained", help="a pretrained folder (python -m cotdrive_jax."
                     "pretrained): config.json + model.safetensors")
    p.add_argument("--out", default=None, help="eval folder (default WORKDIR/eval or "
                   "PRETRAINED/eval)")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--checkpoint", default="best", choices=("best", "latest"))
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--figures", type=int, default=None, help="PNGs of this many windows")
    p.add_argument("--top-k", type=int, default=None, help="modes for minADE_k etc. "
                   "(default: the config's eval.top_k, 0 = every mode)")
    p.add_argument("--windows", default=None, help="score another prepared windows folder")
    p.add_argument("--text", default=None, help="... with this text dataset folder")
    args = p.parse_args(argv)
    cli_logging.setup()
    try:
        evaluate(args.workdir, args.split, which=args.checkpoint, batch_size=args.batch_size,
                 figures=args.figures, top_k=args.top_k, windows=args.windows, text=args.text,
                 pretrained=args.pretrained, out_dir=args.out)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from e


if __name__ == "__main__":
    main()
