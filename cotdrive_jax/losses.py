"""Training losses (docs/design.md section 5): pure, keyword-only, masked, jittable jnp functions.

Units: positions, means and standard deviations are metres in the target frame; losses are
nats. Trajectory parameters are the decoder's `traj` array, last axis
(mu_x, mu_y, sigma_x, sigma_y, rho), for every maneuver mode; mode index
m = lat * num_lon + lon (model contract). `distillation_loss` is stage 1's: the student
LM's token loss, nats per target token.

Conventions (ours, where the paper leaves them open):
- The bivariate Gaussian NLL keeps log(2 pi) and the correct cross term
  -2 rho dx dy / (sx sy) (the paper's printed formula drops the 2).
- sigma is floored at SIGMA_MIN and |rho| clipped at RHO_MAX inside the NLL, so a
  degenerate prediction gives a large but finite loss and finite gradients (the model
  already keeps sigma > 0 and |rho| < 1; the clip is a guard).
- "Masked mean over valid future steps" is pooled over the batch: sum of the per-step NLL
  over every valid (window, step) / number of valid (window, step) pairs (CS-LSTM's
  maskedNLL). Each valid step weighs the same; a window with no valid future step (padding)
  contributes nothing; a batch with none gives 0, never NaN.
- Masked future targets may hold anything (even NaN): they are replaced before the
  arithmetic so neither the value nor the gradient sees them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

LOG_2PI = math.log(2.0 * math.pi)
SIGMA_MIN = 1e-3  # metres: floor on sigma_x, sigma_y inside the NLL
RHO_MAX = 0.999  # |rho| clipped to this inside the NLL (1 - rho^2 >= ~2e-3)
ALPHA = 0.5  # stage-2 weight of the trajectory term (paper)


def bivariate_nll(*, params, target):
    """Per-step negative log density of a bivariate Gaussian, nats.

    params (..., 5): mu_x, mu_y (m), sigma_x, sigma_y (m), rho; target (..., 2) x, y (m).
    Returns (...):
        log(2 pi sx sy sqrt(1 - rho^2))
        + [dx^2/sx^2 - 2 rho dx dy / (sx sy) + dy^2/sy^2] / (2 (1 - rho^2)),
    dx = x - mu_x, dy = y - mu_y, with sx, sy floored at SIGMA_MIN and rho clipped to
    [-RHO_MAX, RHO_MAX].
    """
    params = jnp.asarray(params, jnp.float32)
    target = jnp.asarray(target, jnp.float32)
    sx = jnp.maximum(params[..., 2], SIGMA_MIN)
    sy = jnp.maximum(params[..., 3], SIGMA_MIN)
    rho = jnp.clip(params[..., 4], -RHO_MAX, RHO_MAX)
    zx = (target[..., 0] - params[..., 0]) / sx
    zy = (target[..., 1] - params[..., 1]) / sy
    one_m_r2 = 1.0 - rho * rho
    quad = (zx * zx - 2.0 * rho * zx * zy + zy * zy) / (2.0 * one_m_r2)
    return LOG_2PI + jnp.log(sx) + jnp.log(sy) + 0.5 * jnp.log(one_m_r2) + quad


def mode_index(*, lat, lon, num_lon: int):
    """Mode index lat * num_lon + lon, (B,) int32. num_lon=2 folds accelerate (2) into keep."""
    lat = jnp.asarray(lat, jnp.int32)
    lon = fold_lon(lon=lon, num_lon=num_lon)
    return lat * num_lon + lon


def fold_lon(*, lon, num_lon: int):
    """Longitudinal labels for a classifier of `num_lon` classes (3, or 2 = CS-LSTM's)."""
    lon = jnp.asarray(lon, jnp.int32)
    if num_lon == 2:
        return jnp.where(lon == 2, 0, lon)
    if num_lon != 3:
        raise ValueError(f"num_lon must be 2 or 3, got {num_lon}")
    return lon


def _step_nll(traj, fut, fut_valid):
    """(B, M, T) per-step NLL with masked targets replaced by the means (finite)."""
    valid = jnp.asarray(fut_valid, bool)
    fut = jnp.asarray(fut, jnp.float32)
    safe = jnp.where(valid[:, None, :, None], fut[:, None], traj[..., :2])
    nll = bivariate_nll(params=traj, target=safe)
    return jnp.where(valid[:, None, :], nll, 0.0)


def trajectory_nll(*, traj, fut, fut_valid, mode):
    """Teacher-forced NLL (nats per valid step): mode `mode` (B,) of traj (B, M, T, 5).

    fut (B, T, 2) metres, fut_valid (B, T) bool. Pooled masked mean over valid steps.
    """
    traj = jnp.asarray(traj, jnp.float32)
    mode = jnp.asarray(mode, jnp.int32)
    chosen = jnp.take_along_axis(traj, mode[:, None, None, None], axis=1)  # (B, 1, T, 5)
    nll = _step_nll(chosen, fut, fut_valid)[:, 0]
    count = jnp.sum(jnp.asarray(fut_valid, jnp.float32))
    return jnp.sum(nll) / jnp.maximum(count, 1.0)


def mixture_nll(*, traj, mode_log_prob, fut, fut_valid):
    """Mixture NLL, nats per valid step (pooled like trajectory_nll).

    Per window b: -logsumexp_m(log P(m) + sum_{t valid} log N(fut_t; traj_mt)), a joint
    density over the window's valid steps; summed over windows and divided by the number of
    valid (window, step) pairs, so it is on the same per-step scale as trajectory_nll (equal
    to it when one mode has probability 1). mode_log_prob (B, M) is normalised here
    (log_softmax), so logits work too. Windows with no valid step contribute nothing.
    """
    traj = jnp.asarray(traj, jnp.float32)
    log_p = jax.nn.log_softmax(jnp.asarray(mode_log_prob, jnp.float32), axis=-1)
    seq_ll = -jnp.sum(_step_nll(traj, fut, fut_valid), axis=-1)  # (B, M)
    window_nll = -jax.nn.logsumexp(log_p + seq_ll, axis=-1)  # (B,)
    valid = jnp.asarray(fut_valid, bool)
    has_any = jnp.any(valid, axis=-1)
    count = jnp.sum(valid.astype(jnp.float32))
    return jnp.sum(jnp.where(has_any, window_nll, 0.0)) / jnp.maximum(count, 1.0)


def maneuver_ce(*, log_prob, label, mask=None):
    """Mean cross-entropy (nats) of log_prob (..., C) against integer label.

    label broadcasts against log_prob's leading axes, so member log-probs (Q, B, C) with
    labels (B,) give the mean over members and windows. log_prob is normalised here
    (log_softmax: log-probabilities pass through unchanged, logits work). mask (same
    leading shape as label, bool) drops windows; an empty selection (mask all False, or
    Q = 0 members) gives 0.
    """
    log_prob = jax.nn.log_softmax(jnp.asarray(log_prob, jnp.float32), axis=-1)
    label = jnp.asarray(label, jnp.int32)
    lead = log_prob.shape[:-1]
    label = jnp.broadcast_to(label, lead)
    w = jnp.ones(lead, jnp.float32) if mask is None else jnp.broadcast_to(
        jnp.asarray(mask, jnp.float32), lead)
    picked = jnp.take_along_axis(log_prob, label[..., None], axis=-1)[..., 0]
    return -jnp.sum(picked * w) / jnp.maximum(jnp.sum(w), 1.0)


def _accuracy(log_prob, label, mask):
    hit = (jnp.argmax(log_prob, axis=-1) == label).astype(jnp.float32)
    w = mask.astype(jnp.float32)
    return jnp.sum(hit * w) / jnp.maximum(jnp.sum(w), 1.0)


def stage2_loss(*, outputs, batch, alpha: float = ALPHA, num_lon: int):
    """Stage-2 loss alpha * traj + (1 - alpha) * mane, and a dict of scalar metrics.

    outputs: the Forecaster's dict (traj, mode_log_prob, lat/lon_log_prob,
    member_lat/lon_log_prob); batch: fut, fut_valid, lat, lon.
    - traj: trajectory_nll of the ground-truth maneuver's mode (teacher forcing, CS-LSTM).
    - mane = CE(P_bar_lat, lat) + CE(P_bar_lon, lon)
             + mean_q [CE(P_q_lat, lat) + CE(P_q_lon, lon)]
      (the ensemble mean plus every member's own term, averaged over the Q members, so each
      member also learns on its own). Means over windows with a valid future step.
    - Ensemble "0" (mode_log_prob has one mode): no maneuver classifier, so loss is the
      trajectory NLL of mode 0 alone (not scaled by alpha), mane_ce reported as 0.
    Metrics: loss, traj_nll, mane_ce, mix_nll, lat_ce, lon_ce, member_ce, lat_acc, lon_acc.
    """
    traj = outputs["traj"]
    num_modes = traj.shape[1]
    fut, fut_valid = batch["fut"], batch["fut_valid"]
    window_ok = jnp.any(jnp.asarray(fut_valid, bool), axis=-1)
    mix = mixture_nll(traj=traj, mode_log_prob=outputs["mode_log_prob"], fut=fut,
                      fut_valid=fut_valid)
    zero = jnp.zeros((), jnp.float32)
    if num_modes == 1:
        traj_nll = trajectory_nll(traj=traj, fut=fut, fut_valid=fut_valid,
                                  mode=jnp.zeros(traj.shape[0], jnp.int32))
        return traj_nll, {"loss": traj_nll, "traj_nll": traj_nll, "mane_ce": zero,
                          "mix_nll": mix, "lat_ce": zero, "lon_ce": zero,
                          "member_ce": zero, "lat_acc": zero, "lon_acc": zero}
    lat_lp, lon_lp = outputs["lat_log_prob"], outputs["lon_log_prob"]
    num_lat = lat_lp.shape[-1]
    if lon_lp.shape[-1] != num_lon or num_lat * num_lon != num_modes:
        raise ValueError(f"outputs have {num_modes} modes, {num_lat} lateral and "
                         f"{lon_lp.shape[-1]} longitudinal classes; num_lon={num_lon}")
    lat = jnp.asarray(batch["lat"], jnp.int32)
    lon = fold_lon(lon=batch["lon"], num_lon=num_lon)
    traj_nll = trajectory_nll(traj=traj, fut=fut, fut_valid=fut_valid,
                              mode=mode_index(lat=lat, lon=lon, num_lon=num_lon))
    lat_ce = maneuver_ce(log_prob=lat_lp, label=lat, mask=window_ok)
    lon_ce = maneuver_ce(log_prob=lon_lp, label=lon, mask=window_ok)
    member_ce = zero
    if "member_lat_log_prob" in outputs:
        member_ce = member_ce + maneuver_ce(log_prob=outputs["member_lat_log_prob"],
                                            label=lat, mask=window_ok)
    if "member_lon_log_prob" in outputs:
        member_ce = member_ce + maneuver_ce(log_prob=outputs["member_lon_log_prob"],
                                            label=lon, mask=window_ok)
    mane = lat_ce + lon_ce + member_ce
    loss = alpha * traj_nll + (1.0 - alpha) * mane
    return loss, {"loss": loss, "traj_nll": traj_nll, "mane_ce": mane, "mix_nll": mix,
                  "lat_ce": lat_ce, "lon_ce": lon_ce, "member_ce": member_ce,
                  "lat_acc": _accuracy(lat_lp, lat, window_ok),
                  "lon_acc": _accuracy(lon_lp, lon, window_ok)}


# --------------------------------------------------------------------------- stage 1


class DistillationLoss(NamedTuple):
    """distillation_loss's parts: total, ce, kd (nats per target token, or sums with
    reduction="sum") and count (the sum of the weights, the number of target tokens)."""

    total: jax.Array
    ce: jax.Array
    kd: jax.Array
    count: jax.Array


def distillation_loss(*, logits, targets, weights, teacher_logits=None,
                      temperature: float = 1.0, kd_weight: float = 0.0,
                      reduction: str = "mean") -> DistillationLoss:
    """Token cross-entropy plus an optional soft-target KD term (Hinton et al. 2015), nats.

    logits (..., V) the student's; targets (...) int token ids; weights (...) the loss mask
    (1 = a target token, 0 = ignored; other values scale the token); teacher_logits
    (..., V) on the same tokens, or None. With z_i, t_i the student's and teacher's logits
    at token i, w_i its weight, T = temperature, a = kd_weight (Python floats):
        ce_i  = logsumexp(z_i) - z_i[target_i]                  (the token NLL)
        kd_i  = T^2 KL(softmax(t_i / T) || softmax(z_i / T))
              = T^2 sum_v p_iv (log p_iv - log q_iv),   p = softmax(t/T), q = softmax(z/T)
        N     = max(sum_i w_i, 1)
        ce    = sum_i w_i ce_i / N,   kd = sum_i w_i kd_i / N   (per target token means)
        total = (1 - a) ce + a kd      (teacher given)
        total = ce, kd = 0             (no teacher: plain SFT, paper eq. 10)
    The T^2 keeps the KD gradient's size roughly independent of T (Hinton et al.); the
    teacher is a constant (stop_gradient). float32 arithmetic. reduction="sum" gives the
    sums over the tokens (no division by N) for a caller that adds them over chunks of a
    sequence and divides by max(count, 1) itself. Ignored tokens' logits must be finite
    (they are multiplied by 0).
    """
    if reduction not in ("mean", "sum"):
        raise ValueError(f"reduction={reduction!r}: choose 'mean' or 'sum'")
    kd_weight, temperature = float(kd_weight), float(temperature)
    if not 0.0 <= kd_weight <= 1.0 or not temperature > 0.0:
        raise ValueError(f"kd_weight={kd_weight} must be in [0, 1] and temperature="
                         f"{temperature} > 0")
    logits = jnp.asarray(logits, jnp.float32)
    w = jnp.asarray(weights, jnp.float32)
    lse = jax.nn.logsumexp(logits, axis=-1)
    picked = jnp.take_along_axis(logits, jnp.asarray(targets, jnp.int32)[..., None],
                                 axis=-1)[..., 0]
    ce = jnp.sum((lse - picked) * w)
    count = jnp.sum(w)
    if teacher_logits is None:
        if kd_weight:
            raise ValueError(f"kd_weight={kd_weight} needs teacher_logits")
        total, kd = ce, jnp.zeros((), jnp.float32)
    else:
        teacher_logits = jax.lax.stop_gradient(jnp.asarray(teacher_logits, jnp.float32))
        if teacher_logits.shape != logits.shape:
            raise ValueError(f"teacher logits {teacher_logits.shape} and student logits "
                             f"{logits.shape} differ (vocabularies {teacher_logits.shape[-1]} "
                             f"and {logits.shape[-1]}): KD needs the same tokens")
        log_p = jax.nn.log_softmax(teacher_logits / temperature, axis=-1)
        log_q = jax.nn.log_softmax(logits / temperature, axis=-1)
        p = jnp.exp(log_p)
        kl = jnp.sum(jnp.where(p > 0, p * (log_p - log_q), 0.0), axis=-1)
        kd = temperature * temperature * jnp.sum(kl * w)
        total = (1.0 - kd_weight) * ce + kd_weight * kd
    if reduction == "mean":
        n = jnp.maximum(count, 1.0)
        total, ce, kd = total / n, ce / n, kd / n
    return DistillationLoss(total=total, ce=ce, kd=kd, count=count)
