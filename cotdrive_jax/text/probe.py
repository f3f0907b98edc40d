"""Linear probe: what the language features know about the maneuver that the history
does not.

    python -m cotdrive_jax.text.probe --windows W --text T [--text T2 ...] [--slug S]

For each label (lateral, longitudinal) a multinomial logistic regression is fitted on the
train split and scored on the test split (balanced accuracy: mean per-class recall, so
"always keep" scores 1/3) from three inputs:

    history   the target's history (hist_steps x FEATURES of agent 0, zeros where not
              valid, plus the valid mask): what the forecaster's LSTM sees of the target
    F_s       the window's text feature row (MiniLM vector or parsed fields)
    both      the two side by side

F_s above history says the annotation adds what a linear read of the history lacks;
`both` at the level of `history` says it adds nothing a linear model could use. Rows
without an annotation (NaN feature rows) are left out of all three, so they compare on
the same windows. Inputs are standardised with the train split's statistics; classes are
weighted inversely to their train frequency (lane changes are 3-6% of real windows); L2
strength `l2` on the mean loss.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import scipy.optimize

from cotdrive_jax.data import store
from cotdrive_jax.data.feature_tables import load_features
from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL
from cotdrive_jax.text.agreement import agreement

LABELS = {"lat": LATERAL, "lon": LONGITUDINAL}
INPUTS = ("history", "F_s", "both")


def history_inputs(arrays: dict) -> np.ndarray:
    """(N, T * (F + 1)) float32: the target's history features, zeros where not valid,
    and the valid mask."""
    hist = np.asarray(arrays["hist"][:, 0], np.float32)  # (N, T, F)
    valid = np.asarray(arrays["hist_valid"][:, 0], np.float32)  # (N, T)
    hist = np.where(valid[..., None] > 0, hist, 0.0)
    return np.concatenate([hist.reshape(len(hist), -1), valid], axis=1)


def logistic_loss(theta: np.ndarray, x: np.ndarray, onehot: np.ndarray,
                  weight: np.ndarray, l2: float) -> tuple[float, np.ndarray]:
    """(loss, gradient) of the weighted softmax cross-entropy plus 0.5 * l2 * |W|^2, with
    theta = [W (D, k) row-major, b (k,)] and `weight` summing to 1."""
    d, k = x.shape[1], onehot.shape[1]
    w, b = theta[:d * k].reshape(d, k), theta[d * k:]
    z = x @ w + b
    z = z - z.max(1, keepdims=True)
    logp = z - np.log(np.exp(z).sum(1, keepdims=True))
    value = -(weight * (onehot * logp).sum(1)).sum() + 0.5 * l2 * (w ** 2).sum()
    g = (np.exp(logp) - onehot) * weight[:, None]  # d loss / d z
    return float(value), np.concatenate([(x.T @ g + l2 * w).ravel(), g.sum(0)])


def fit_logistic(x: np.ndarray, y: np.ndarray, k: int, *, l2: float = 1e-3,
                 max_iter: int = 500) -> tuple[np.ndarray, np.ndarray]:
    """(W (D, k), b (k,)) of a class-weighted multinomial logistic regression (L-BFGS):
    each class weighs as much in all as any other, however rare."""
    n, d = x.shape
    counts = np.bincount(y, minlength=k).astype(np.float64)
    weight = np.where(counts > 0, n / (k * np.maximum(counts, 1)), 0.0)[y]
    weight /= weight.sum()
    args = (x.astype(np.float64), np.eye(k)[y], weight, l2)
    res = scipy.optimize.minimize(logistic_loss, np.zeros(d * k + k), args=args, jac=True,
                                  method="L-BFGS-B", options={"maxiter": max_iter})
    return res.x[:d * k].reshape(d, k), res.x[d * k:]


def mean_pairwise_cosine(x: np.ndarray, limit: int = 2000) -> float:
    """Mean cosine similarity over distinct pairs of (up to `limit`, spread) rows: near 1,
    the vectors barely tell the windows apart (templated text through a sentence encoder)."""
    x = np.asarray(x, np.float64)[np.unique(np.linspace(0, len(x) - 1, min(limit, len(x)))
                                            .round().astype(np.int64))]
    x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    n = len(x)
    if n < 2:
        return float("nan")
    total = (x.sum(0) ** 2).sum() - n  # sum over i != j of cos(x_i, x_j)
    return round(float(total / (n * (n - 1))), 4)


def _standardise(train: np.ndarray, *others: np.ndarray) -> list[np.ndarray]:
    mean, std = train.mean(0), np.maximum(train.std(0), 1e-6)
    return [(a - mean) / std for a in (train, *others)]


def probe(windows: str | Path, text: str | Path | None, *, slug: str | None = None,
          l2: float = 1e-3) -> dict:
    """{label: {input: {"balanced_accuracy", "kappa", "n"}}} on the test split; with
    `text` None only the history input is probed."""
    data = {s: store.load_split(windows, s) for s in ("train", "test")}
    x_hist, feats, keep = {}, {}, {}
    for s, arrays in data.items():
        x_hist[s] = history_inputs(arrays)
        n = len(x_hist[s])
        keep[s] = np.ones(n, bool)
        if text is not None:
            got = load_features(text, s, slug=slug)[:n]
            table = np.full((n, got.shape[1]), np.nan, np.float32)  # past its end: none
            table[:len(got)] = got
            feats[s] = table
            keep[s] = np.isfinite(table).all(1)
    inputs = {"history": {s: x_hist[s][keep[s]] for s in data}}
    if text is not None:
        inputs["F_s"] = {s: feats[s][keep[s]] for s in data}
        inputs["both"] = {s: np.concatenate([x_hist[s], feats[s]], 1)[keep[s]] for s in data}
    out: dict = {"windows": {s: int(keep[s].sum()) for s in data}, "l2": l2}
    if text is not None:
        out["mean_pairwise_cosine"] = mean_pairwise_cosine(inputs["F_s"]["test"])
    for label, classes in LABELS.items():
        y = {s: np.asarray(data[s][label])[keep[s]].astype(np.int64) for s in data}
        out[label] = {}
        for name, xs in inputs.items():
            tr, te = _standardise(xs["train"], xs["test"])
            w, b = fit_logistic(tr, y["train"], len(classes), l2=l2)
            pred = (te @ w + b).argmax(1)
            a = agreement(true=y["test"], pred=pred, classes=classes)
            out[label][name] = {"balanced_accuracy": round(a.balanced_accuracy, 3),
                                "kappa": round(a.kappa, 3), "n": a.n}
    return out


def format_probe(results: dict[str, dict]) -> str:
    """A markdown table: one row per (text, label), balanced accuracy per input."""
    lines = ["| text | label | history | F_s | both |", "|---|---|---|---|---|"]
    for name, res in results.items():
        for label in LABELS:
            cells = [f"{res[label][i]['balanced_accuracy']:.3f}" if i in res[label] else "-"
                     for i in INPUTS]
            lines.append(f"| {name} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m cotdrive_jax.text.probe",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--windows", required=True, type=Path)
    p.add_argument("--text", action="append", default=[], type=Path,
                   help="text dataset folder with features/ (repeatable)")
    p.add_argument("--slug", default=None, help="features/<slug>/ (where there are several)")
    p.add_argument("--l2", type=float, default=1e-3)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    results = {str(t): probe(args.windows, t, slug=args.slug, l2=args.l2)
               for t in args.text} or {"(none)": probe(args.windows, None, l2=args.l2)}
    print(format_probe(results))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
