"""Losses against numpy/scipy references: bivariate NLL, masks, mixture NLL, CE, stage 2."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from cotdrive_jax import losses

RNG = np.random.default_rng(0)

# Jitted once per test: one compile is faster than many eager ops on a busy CPU.
bivariate_nll = jax.jit(losses.bivariate_nll)
trajectory_nll = jax.jit(losses.trajectory_nll)
mixture_nll = jax.jit(losses.mixture_nll)
maneuver_ce = jax.jit(losses.maneuver_ce)


def _params(shape, rho_scale=0.9):
    mu = RNG.normal(size=shape + (2,)) * 3.0
    sig = np.exp(RNG.normal(size=shape + (2,)) * 0.5)
    rho = np.tanh(RNG.normal(size=shape + (1,))) * rho_scale
    return np.concatenate([mu, sig, rho], -1).astype(np.float32)


def _scipy_nll(p, x):
    sx, sy, r = p[2], p[3], p[4]
    cov = [[sx * sx, r * sx * sy], [r * sx * sy, sy * sy]]
    return -multivariate_normal(mean=p[:2], cov=cov).logpdf(x)


def test_bivariate_nll_matches_scipy_with_correlation():
    p = _params((40,))
    p[:5, 4] = [0.0, 0.95, -0.95, 0.5, -0.3]
    x = (p[:, :2] + RNG.normal(size=(40, 2)) * 2.0).astype(np.float32)
    got = np.asarray(bivariate_nll(params=p, target=x))
    want = np.array([_scipy_nll(p[i].astype(np.float64), x[i]) for i in range(40)])
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_cross_term_has_factor_two():
    # A printed formula without the 2 on the cross term would differ at rho != 0.
    p = np.array([0.0, 0.0, 1.0, 2.0, 0.6], np.float32)
    x = np.array([1.0, 1.5], np.float32)
    got = float(bivariate_nll(params=p, target=x))
    assert got == pytest.approx(_scipy_nll(p.astype(np.float64), x), abs=1e-5)


def test_gradient_finite_near_rho_clip_and_tiny_sigma():
    x = jnp.array([[3.0, -2.0]] * 4)
    p = jnp.array([[0.0, 0.0, 0.5, 0.5, losses.RHO_MAX - 1e-6],
                   [0.0, 0.0, 0.5, 0.5, 0.999999],
                   [0.0, 0.0, 0.5, 0.5, -1.0],
                   [0.0, 0.0, 1e-6, 0.0, 0.0]])
    g = jax.grad(lambda q: jnp.sum(bivariate_nll(params=q, target=x)))(p)
    assert np.isfinite(np.asarray(g)).all()
    assert np.isfinite(np.asarray(bivariate_nll(params=p, target=x))).all()


def _batch(b=6, m=6, t=5):
    traj = _params((b, m, t))
    fut = (RNG.normal(size=(b, t, 2)) * 3.0).astype(np.float32)
    valid = RNG.random((b, t)) > 0.3
    valid[0] = False  # a padding window
    valid[1] = True
    return traj, fut, valid


def _np_step_nll(traj, fut):
    b, m, t, _ = traj.shape
    out = np.zeros((b, m, t))
    for i in range(b):
        for j in range(m):
            for k in range(t):
                out[i, j, k] = _scipy_nll(traj[i, j, k].astype(np.float64), fut[i, k])
    return out


def test_trajectory_nll_masked_mean_and_masked_targets_ignored():
    traj, fut, valid = _batch()
    mode = np.array([0, 3, 5, 1, 2, 4])
    ref = _np_step_nll(traj, fut)[np.arange(6), mode]
    want = ref[valid].sum() / valid.sum()
    got = float(trajectory_nll(traj=traj, fut=fut, fut_valid=valid, mode=mode))
    assert got == pytest.approx(want, rel=1e-5)
    junk = fut.copy()
    junk[~valid] = np.nan  # masked steps may hold anything
    f = jax.jit(lambda tr, fu: trajectory_nll(traj=tr, fut=fu, fut_valid=valid,
                                                     mode=mode))
    assert float(f(traj, junk)) == pytest.approx(want, rel=1e-5)
    g = jax.grad(f)(jnp.asarray(traj), jnp.asarray(junk))
    assert np.isfinite(np.asarray(g)).all()
    assert np.all(np.asarray(g)[0] == 0)  # the padding window has no say
    empty = trajectory_nll(traj=traj, fut=fut, fut_valid=np.zeros_like(valid),
                                  mode=mode)
    assert float(empty) == 0.0


def test_mixture_nll_vs_numpy_logsumexp():
    traj, fut, valid = _batch()
    logits = RNG.normal(size=(6, 6))
    log_p = logits - logsumexp(logits, axis=-1, keepdims=True)
    step = np.where(valid[:, None], _np_step_nll(traj, fut), 0.0)
    window = -logsumexp(log_p - step.sum(-1), axis=-1)
    want = window[valid.any(-1)].sum() / valid.sum()
    got = float(mixture_nll(traj=traj, mode_log_prob=log_p.astype(np.float32),
                                   fut=fut, fut_valid=valid))
    assert got == pytest.approx(want, rel=1e-5)
    # One certain mode: the mixture equals the teacher-forced NLL of that mode.
    certain = np.full((6, 6), -1e9, np.float32)
    certain[:, 2] = 0.0
    mix = mixture_nll(traj=traj, mode_log_prob=certain, fut=fut, fut_valid=valid)
    tf = trajectory_nll(traj=traj, fut=fut, fut_valid=valid, mode=np.full(6, 2))
    assert float(mix) == pytest.approx(float(tf), rel=1e-5)


def test_maneuver_ce_vs_numpy_members_and_mask():
    logits = RNG.normal(size=(3, 8, 3))
    log_p = logits - logsumexp(logits, axis=-1, keepdims=True)
    label = RNG.integers(0, 3, size=8)
    mask = np.array([1, 1, 0, 1, 1, 1, 0, 1], bool)
    ref = -np.take_along_axis(log_p, np.broadcast_to(label, (3, 8))[..., None], -1)[..., 0]
    got = maneuver_ce(log_prob=log_p[0], label=label)
    assert float(got) == pytest.approx(ref[0].mean(), rel=1e-5)
    got = maneuver_ce(log_prob=log_p, label=label, mask=mask)
    assert float(got) == pytest.approx(ref[:, mask].mean(), rel=1e-5)
    assert float(maneuver_ce(log_prob=logits[0], label=label)) == pytest.approx(
        ref[0].mean(), rel=1e-5)  # logits are normalised too
    none = maneuver_ce(log_prob=np.zeros((0, 8, 3)), label=label)
    assert float(none) == 0.0


def test_mode_index_folds_accelerate_for_two_classes():
    lat, lon = np.array([0, 1, 2, 2]), np.array([0, 1, 2, 1])
    np.testing.assert_array_equal(losses.mode_index(lat=lat, lon=lon, num_lon=3),
                                  [0, 4, 8, 7])
    np.testing.assert_array_equal(losses.mode_index(lat=lat, lon=lon, num_lon=2),
                                  [0, 3, 4, 5])


def _outputs(b, num_lat, num_lon, q, t=5):
    def norm(x):
        return (x - logsumexp(x, axis=-1, keepdims=True)).astype(np.float32)
    lat = norm(RNG.normal(size=(b, num_lat)))
    lon = norm(RNG.normal(size=(b, num_lon)))
    return {"traj": _params((b, num_lat * num_lon, t)),
            "mode_log_prob": (lat[:, :, None] + lon[:, None, :]).reshape(b, -1),
            "lat_log_prob": lat, "lon_log_prob": lon,
            "member_lat_log_prob": norm(RNG.normal(size=(q, b, num_lat))),
            "member_lon_log_prob": norm(RNG.normal(size=(q, b, num_lon)))}


@pytest.mark.parametrize("num_lon", [3, 2])
def test_stage2_loss_composition(num_lon):
    traj, fut, valid = _batch()
    out = _outputs(6, 3, num_lon, q=4)
    batch = {"fut": fut, "fut_valid": valid, "lat": np.array([0, 1, 2, 0, 1, 2], np.int8),
             "lon": np.array([0, 1, 2, 2, 0, 1], np.int8)}
    lon = np.where(batch["lon"] == 2, 0, batch["lon"]) if num_lon == 2 else batch["lon"]
    lat = batch["lat"].astype(int)
    ok = valid.any(-1)
    step = _np_step_nll(out["traj"], fut)[np.arange(6), lat * num_lon + lon]
    traj_nll = step[valid].sum() / valid.sum()

    def ce(lp, y):
        return -np.take_along_axis(lp, np.broadcast_to(y, lp.shape[:-1])[..., None],
                                   -1)[..., 0][..., ok].mean()
    mane = (ce(out["lat_log_prob"], lat) + ce(out["lon_log_prob"], lon)
            + ce(out["member_lat_log_prob"], lat) + ce(out["member_lon_log_prob"], lon))
    fn = jax.jit(lambda o, bt: losses.stage2_loss(outputs=o, batch=bt, num_lon=num_lon))
    loss, metrics = fn(out, batch)
    assert float(metrics["traj_nll"]) == pytest.approx(traj_nll, rel=1e-5)
    assert float(metrics["mane_ce"]) == pytest.approx(mane, rel=1e-5)
    assert float(loss) == pytest.approx(0.5 * traj_nll + 0.5 * mane, rel=1e-5)
    assert {"loss", "traj_nll", "mane_ce", "mix_nll"} <= set(metrics)
    assert all(np.isfinite(float(v)) for v in metrics.values())


def test_stage2_loss_ensemble_zero():
    traj, fut, valid = _batch(m=1)
    out = {"traj": traj, "mode_log_prob": np.zeros((6, 1), np.float32),
           "lat_log_prob": np.full((6, 3), -np.log(3), np.float32),
           "lon_log_prob": np.full((6, 3), -np.log(3), np.float32),
           "member_lat_log_prob": np.zeros((0, 6, 3), np.float32),
           "member_lon_log_prob": np.zeros((0, 6, 3), np.float32)}
    batch = {"fut": fut, "fut_valid": valid, "lat": np.ones(6, np.int8),
             "lon": np.ones(6, np.int8)}
    loss, metrics = jax.jit(lambda o, bt: losses.stage2_loss(outputs=o, batch=bt, num_lon=3))(
        out, batch)
    want = trajectory_nll(traj=traj, fut=fut, fut_valid=valid, mode=np.zeros(6))
    assert float(loss) == pytest.approx(float(want), rel=1e-6)
    assert float(metrics["mane_ce"]) == 0.0
    assert float(metrics["mix_nll"]) == pytest.approx(float(want), rel=1e-5)
