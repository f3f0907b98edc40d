"""How well a teacher's predicted maneuver agrees with the ground-truth labels.

    python -m cotdrive_jax.text.agreement --windows DIR --split test [--limit N]
        [--teacher analytic] [--option KEY=VALUE ...] [--no-cot] [--json OUT]

Annotates windows of a prepared split (all, or `--limit` spread evenly over it), reads
each annotation's Maneuver line back with the dialogue parser, and prints per direction
(lateral, longitudinal): accuracy, balanced accuracy (mean per-class recall over the
classes present), Cohen's kappa, per-class recall, the confusion matrix, and the
baselines: the majority class (its accuracy; balanced accuracy 1/k; kappa 0) and chance
(guessing with the label frequencies: accuracy sum p_i^2; balanced accuracy 1/k). Also the
RMSE of the annotation's Future points against the true future at each horizon, beside
the constant-velocity baseline, and annotations/s (facts + full dialogue, one process).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cotdrive_jax import config_loader
from cotdrive_jax.baselines import constant_velocity
from cotdrive_jax.data import store
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL, TaskSpec
from cotdrive_jax.io_utils import write_json
from cotdrive_jax.text.dialogue import annotation_future, annotation_maneuver
from cotdrive_jax.text.facts import facts_from_split
from cotdrive_jax.text.teachers import get_teacher
from cotdrive_jax.text.teachers.analytic import with_default_map


@dataclasses.dataclass(frozen=True)
class Agreement:
    classes: tuple[str, ...]
    confusion: np.ndarray  # (true, predicted) counts
    accuracy: float
    balanced_accuracy: float
    kappa: float
    recall: tuple[float | None, ...]  # per class; None where the class never occurs
    majority_class: str
    majority_accuracy: float
    chance_accuracy: float  # guessing with the label frequencies
    chance_balanced_accuracy: float  # 1 / number of classes present

    @property
    def n(self) -> int:
        return int(self.confusion.sum())

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["confusion"] = self.confusion.tolist()
        d["n"] = self.n
        return d


def agreement(*, true: Sequence[int], pred: Sequence[int], classes: Sequence[str]) -> Agreement:
    """Agreement of predicted with true class indices (into `classes`)."""
    true = np.asarray(true, np.int64)
    pred = np.asarray(pred, np.int64)
    k = len(classes)
    if true.shape != pred.shape or true.ndim != 1 or len(true) == 0:
        raise ValueError(f"true and pred must be equal-length 1-D, non-empty; got "
                         f"{true.shape} and {pred.shape}")
    for name, a in (("true", true), ("pred", pred)):
        if a.min() < 0 or a.max() >= k:
            raise ValueError(f"{name} holds class indices outside 0..{k - 1}")
    conf = np.zeros((k, k), np.int64)
    np.add.at(conf, (true, pred), 1)
    n = conf.sum()
    support = conf.sum(1)
    present = support > 0
    recall = np.where(present, np.diag(conf) / np.maximum(support, 1), np.nan)
    po = np.trace(conf) / n
    pe = float((conf.sum(0) * support).sum()) / n ** 2
    kappa = (po - pe) / (1 - pe) if pe < 1 else 0.0
    freq = support / n
    return Agreement(
        classes=tuple(classes), confusion=conf, accuracy=float(po),
        balanced_accuracy=float(np.nanmean(recall)), kappa=float(kappa),
        recall=tuple(None if np.isnan(r) else float(r) for r in recall),
        majority_class=classes[int(np.argmax(support))],
        majority_accuracy=float(freq.max()), chance_accuracy=float((freq ** 2).sum()),
        chance_balanced_accuracy=1.0 / int(present.sum()))


def spread_indices(n: int, limit: int | None) -> np.ndarray:
    """All rows, or `limit` rows spread evenly over the split (so over its recordings)."""
    if limit is None or limit >= n:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max(limit, 1)).round().astype(np.int64))


def evaluate_teacher(teacher, arrays: dict[str, np.ndarray], task: TaskSpec,
                     indices: Sequence[int], *, cot: bool = True) -> dict:
    """Annotate `indices` of a split and compare with its labels and futures."""
    indices = np.asarray(indices, np.int64)
    t0 = time.perf_counter()
    facts = facts_from_split(arrays, task, indices)
    annotations: list[str | None] = [None] * len(facts)
    for k, result in teacher.annotate_many(facts, cot=cot):
        annotations[k] = result.annotation
    seconds = time.perf_counter() - t0
    lat, lon = zip(*(annotation_maneuver(a) for a in annotations), strict=True)
    report = {
        "teacher": teacher.name, "teacher_version": teacher.version, "cot": cot,
        "task": task.name, "windows": len(indices), "seconds": round(seconds, 3),
        "annotations_per_s": round(len(indices) / seconds, 1),
        "lateral": agreement(true=arrays["lat"][indices],
                             pred=[LATERAL.index(x) for x in lat], classes=LATERAL),
        "longitudinal": agreement(true=arrays["lon"][indices],
                                  pred=[LONGITUDINAL.index(x) for x in lon],
                                  classes=LONGITUDINAL),
        "future_rmse_m": _future_rmse(arrays, task, indices, facts, annotations),
    }
    return report


def _future_rmse(arrays, task, indices, facts, annotations) -> dict[str, dict[str, float]]:
    """RMSE (m) of the annotation's Future points at each horizon, and of evaluate's
    constant-velocity baseline (baselines.constant_velocity: the very function the
    teacher's facts take their constant velocity from), over windows valid there."""

    out = {}
    points = [annotation_future(a) for a in annotations]
    cv_all = constant_velocity(hist=arrays["hist"][indices],
                               hist_valid=arrays["hist_valid"][indices],
                               fut_steps=task.fut_steps, dt=task.dt)
    for j, (h, _, _) in enumerate(points[0]):
        step = int(round(h * task.rate_hz)) - 1
        if step >= task.fut_steps:
            continue
        ok = arrays["fut_valid"][indices, step]
        if not ok.any():
            continue
        true = arrays["fut"][indices, step][ok]
        pred = np.array([[p[j][1], p[j][2]] for p in points])[ok]
        cv = cv_all[:, step][ok]
        out[f"{h:g}s"] = {
            "teacher": round(float(np.sqrt(((pred - true) ** 2).sum(1).mean())), 3),
            "constant_velocity": round(float(np.sqrt(((cv - true) ** 2).sum(1).mean())), 3),
            "n": int(ok.sum())}
    return out


def format_report(report: dict) -> str:
    lines = [f"{report['teacher']} ({report['teacher_version']}, "
             f"{'CoT' if report['cot'] else 'no CoT'}) on {report['windows']} "
             f"{report['task']} windows: {report['annotations_per_s']} annotations/s", ""]
    head = (f"{'':13}{'n':>6}{'acc':>7}{'bal.acc':>9}{'kappa':>7}  "
            f"{'majority acc':>12}{'chance acc':>11}{'chance bal':>11}")
    lines.append(head)
    for name in ("lateral", "longitudinal"):
        a: Agreement = report[name]
        lines.append(f"{name:13}{a.n:>6}{a.accuracy:>7.3f}{a.balanced_accuracy:>9.3f}"
                     f"{a.kappa:>7.3f}  {a.majority_accuracy:>12.3f}{a.chance_accuracy:>11.3f}"
                     f"{a.chance_balanced_accuracy:>11.3f}")
    for name in ("lateral", "longitudinal"):
        a = report[name]
        lines += ["", f"{name}: recall " + ", ".join(
            f"{c} {'-' if r is None else f'{r:.3f}'}" for c, r in zip(a.classes, a.recall,
                                                                     strict=True)),
                  f"  confusion (rows true, columns predicted: {', '.join(a.classes)})"]
        lines += [f"  {c:>11} " + " ".join(f"{v:>6}" for v in row)
                  for c, row in zip(a.classes, a.confusion.tolist(), strict=True)]
    if report["future_rmse_m"]:
        rm = report["future_rmse_m"]
        lines += ["", "future RMSE (m)    " + "".join(f"{h:>7}" for h in rm),
                  "  teacher          " + "".join(f"{v['teacher']:>7.2f}" for v in rm.values()),
                  "  constant velocity" + "".join(f"{v['constant_velocity']:>7.2f}"
                                                  for v in rm.values()),
                  "  (constant velocity: baselines.constant_velocity, as evaluate's baseline)"]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m cotdrive_jax.text.agreement",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--windows", required=True, help="prepared windows directory")
    ap.add_argument("--split", default="test")
    ap.add_argument("--limit", type=int, default=None, help="windows, spread over the split")
    ap.add_argument("--teacher", default="analytic")
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    type=config_loader.option,
                    help="teacher option (true/false, a number, a literal or JSON, else "
                         "text)")
    ap.add_argument("--no-cot", action="store_true", help="the single-turn variant")
    ap.add_argument("--json", type=Path, default=None, help="also write the report here")
    args = ap.parse_args(argv)

    task = store.task_from_meta(store.load_meta(args.windows))
    arrays = store.load_split(args.windows, args.split)

    # The analytic teacher gets map=<--windows> where the windows have a lanelet map
    # (CommonRoad), as in build_dataset; --option map=False: the history-only teacher.
    teacher = get_teacher(args.teacher, **with_default_map(
        args.teacher, dict(args.option), args.windows))
    indices = spread_indices(len(arrays["lat"]), args.limit)
    report = evaluate_teacher(teacher, arrays, task, indices, cot=not args.no_cot)
    report.update(windows_dir=str(args.windows), split=args.split)
    print(format_report(report))
    if args.json is not None:

        write_json(args.json, {k: (v.to_dict() if isinstance(v, Agreement) else v)
                               for k, v in report.items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
