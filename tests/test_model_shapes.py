"""Forecaster: output contract, masks, padding, ensemble members, bf16, gradients, raw text.

One tiny model (hidden 16, 1 interaction layer, H=4, T=3, 3 agents) and one jitted forward
serve most tests, so the file compiles only three programs (f32 forward, bf16 forward,
gradient)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from cotdrive_jax.model import Forecaster, text_inputs, with_text
from cotdrive_jax.model.inputs import agent_inputs, cv_anchor
from tests.model_fixtures import A, B, D, H, T, build, make_batch, tiny_config


def _loss(out):
    """Touches every output, so its gradient reaches every parameter."""
    return (jnp.square(out["traj"]).mean() - out["mode_log_prob"].mean()
            - out["member_lat_log_prob"].mean() + out["entropy"].mean())


@pytest.fixture(scope="module")
def tiny():
    """(cfg, model, graphdef, state, step): `step(params, rest, batch) -> ((loss, outputs),
    grads)`, one jitted program for the forward and its gradient (one compile, not two)."""
    cfg = tiny_config()
    model, graphdef, state, _ = build(cfg)

    def loss(params, rest, batch):
        out = nnx.merge(graphdef, params, rest)(batch)
        return _loss(out), out

    return cfg, model, graphdef, state, jax.jit(jax.value_and_grad(loss, has_aux=True))


def _step(tiny, batch):
    state, step = tiny[3], tiny[4]
    params, rest = state.split(nnx.Param, ...)
    return jax.tree.map(np.asarray, step(params, rest, batch))


def _run(tiny, batch):
    return _step(tiny, batch)[0][1]


def test_output_contract(tiny):
    cfg = tiny[0]
    out = _run(tiny, make_batch(cfg))
    m, q = cfg.num_lat * cfg.num_lon, 6
    shapes = {"traj": (B, m, T, 5), "mode_log_prob": (B, m), "lat_log_prob": (B, 3),
              "lon_log_prob": (B, 3), "member_lat_log_prob": (q, B, 3),
              "member_lon_log_prob": (q, B, 3), "entropy": (B,)}
    assert {k: v.shape for k, v in out.items()} == shapes
    for v in out.values():
        assert v.dtype == np.float32 and np.isfinite(v).all()
    traj = out["traj"]
    assert (traj[..., 2:4] > 0).all() and (np.abs(traj[..., 4]) < 1).all()
    # Probabilities normalise; the joint P_bar(m), m = lat * num_lon + lon, is the members'
    # mean of P_q(lat) P_q(lon), and its marginals are the lateral / longitudinal P_bar.
    for k in ("mode_log_prob", "lat_log_prob", "lon_log_prob"):
        np.testing.assert_allclose(np.exp(out[k]).sum(-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.exp(out["member_lat_log_prob"]).sum(-1), 1.0, atol=1e-5)
    pj = (np.exp(out["member_lat_log_prob"])[:, :, :, None]
          * np.exp(out["member_lon_log_prob"])[:, :, None, :]).mean(0)
    np.testing.assert_allclose(np.exp(out["mode_log_prob"]), pj.reshape(B, m), atol=1e-5)
    np.testing.assert_allclose(pj.sum(2), np.exp(out["lat_log_prob"]), atol=1e-5)
    np.testing.assert_allclose(pj.sum(1), np.exp(out["lon_log_prob"]), atol=1e-5)
    # P_bar is the members' mean; H_bar = -(1/Q) sum_q sum_c P_bar log P_q, both factors.
    for f in ("lat", "lon"):
        members = out[f"member_{f}_log_prob"]
        np.testing.assert_allclose(np.exp(out[f"{f}_log_prob"]), np.exp(members).mean(0),
                                   atol=1e-5)
    ent = sum(-(np.exp(out[f"{f}_log_prob"])[None] * out[f"member_{f}_log_prob"]).sum(-1)
              .mean(0) for f in ("lat", "lon"))
    np.testing.assert_allclose(out["entropy"], ent, rtol=1e-5, atol=1e-6)
    assert (out["entropy"] >= 0).all()


def test_modes_differ_and_start_near_origin(tiny):
    cfg = tiny[0]
    batch = make_batch(cfg)
    out = _run(tiny, batch)
    mu = out["traj"][..., :2]
    assert np.abs(mu[:, 0] - mu[:, 1]).max() > 1e-4  # the mode one-hot matters
    # mu = CV anchor + cumulative residual: the first step stays near the anchor's.
    anchor = np.asarray(cv_anchor(batch, cfg))
    assert np.abs(mu[:, :, 0] - anchor[:, None, 0]).max() < 5 * cfg.delta_scale


def _perturb_padding(batch, rng):
    """Garbage (NaN, huge values, random types/sizes) everywhere the masks say 'missing'."""
    b = {k: np.array(v, copy=True) for k, v in batch.items()}
    hv, lv = b["hist_valid"], b["lane_valid"]
    noise = rng.normal(size=b["hist"].shape).astype(np.float32) * 1e3
    b["hist"] = np.where(hv[..., None], b["hist"], noise)
    b["hist"][~hv] = np.where(rng.random(b["hist"][~hv].shape) < 0.3, np.nan, b["hist"][~hv])
    b["hist"][..., 5] = np.where(lv, b["hist"][..., 5], np.nan)
    never = ~hv.any(-1)  # agents missing at every step
    b["agent_type"] = np.where(never, rng.integers(0, 7, never.shape), b["agent_type"]) \
        .astype(np.int8)
    b["agent_size"] = np.where(never[..., None], 1e4, b["agent_size"]).astype(np.float32)
    b["text_feat"][~b["text_valid"]] = np.nan
    return b


def test_padding_does_not_change_outputs(tiny):
    cfg = tiny[0]
    batch = make_batch(cfg, seed=1)
    batch["hist_valid"][0, 2] = False  # one agent missing entirely
    batch["hist_valid"][1, 0, :2] = False  # target's early history missing
    batch["lane_valid"] &= batch["hist_valid"]
    ref = _run(tiny, batch)
    out = _run(tiny, _perturb_padding(batch, np.random.default_rng(0)))
    for k in ref:
        np.testing.assert_allclose(out[k], ref[k], rtol=1e-5, atol=1e-5, err_msg=k)


def test_real_entries_do_change_outputs(tiny):
    cfg = tiny[0]
    batch = make_batch(cfg, seed=1)
    ref = _run(tiny, batch)
    moved = {k: np.array(v, copy=True) for k, v in batch.items()}
    i = np.argwhere(batch["hist_valid"][:, 1:])[0]  # a valid neighbour step
    moved["hist"][i[0], 1 + i[1], i[2], :2] += 3.0
    assert np.abs(_run(tiny, moved)["traj"][i[0]] - ref["traj"][i[0]]).max() > 1e-6
    texted = {k: np.array(v, copy=True) for k, v in batch.items()}
    texted["text_feat"][0] = np.random.default_rng(5).normal(size=cfg.text_dim)
    assert np.abs(_run(tiny, texted)["traj"][0] - ref["traj"][0]).max() > 1e-6


def test_no_nan_when_neighbours_or_frames_are_missing(tiny):
    cfg = tiny[0]
    batch = make_batch(cfg, seed=2)
    batch["hist_valid"][:, 1:] = False  # no neighbours at all
    batch["hist_valid"][0, 0, :-1] = False  # window 0: only the target at t0
    batch["hist_valid"][1] = False  # window 1: nothing valid at all (padding-only frames)
    batch["lane_valid"] &= batch["hist_valid"]
    batch["text_valid"][:] = False
    batch["text_feat"][:] = 0.0
    out = _run(tiny, _perturb_padding(batch, np.random.default_rng(1)))
    for k, v in out.items():
        assert np.isfinite(v).all(), k


def test_inputs_zero_on_padding():
    cfg = tiny_config()
    batch = make_batch(cfg)
    x = np.asarray(agent_inputs(_perturb_padding(batch, np.random.default_rng(2)), cfg))
    assert x.shape[:3] == (B, A, H) and np.isfinite(x).all()
    assert (x[~batch["hist_valid"]] == 0).all()


def test_cv_anchor_extrapolates_constant_velocity():
    cfg = tiny_config(anchor_steps=2)
    batch = make_batch(cfg)
    v = np.array([0.3, 4.0], np.float32)  # metres per step
    batch["hist"][:, 0, :, :2] = (np.arange(H) - (H - 1))[:, None] * v
    batch["hist_valid"][:, 0] = True
    batch["hist_valid"][1, 0, H - 3] = False  # k=2 point missing: falls back to k=1
    anchor = np.asarray(cv_anchor(batch, cfg))
    np.testing.assert_allclose(anchor, np.arange(1, T + 1)[None, :, None] * v * np.ones(
        (B, 1, 1)), rtol=1e-5)
    batch["hist_valid"][2, 0, H - 2] = False  # no previous point at all: standing still
    batch["hist_valid"][2, 0, H - 3] = False
    assert (np.asarray(cv_anchor(batch, cfg))[2] == 0).all()


def test_ensemble_members_differ(tiny):
    cfg, model = tiny[0], tiny[1]
    for arch in ("mslstm", "tcn", "attn"):
        flat = jax.tree_util.tree_flatten_with_path(
            nnx.state(getattr(model.maneuver, arch), nnx.Param))[0]
        assert all(x.shape[0] == 2 for _, x in flat)
        # Randomly initialised leaves (biases and norms start at constants, equal by design).
        diff = [float(np.abs(np.asarray(x[0]) - np.asarray(x[1])).max()) for _, x in flat
                if np.unique(np.asarray(x[0])).size > 2]
        assert diff and min(diff) > 1e-4, arch
    out = _run(tiny, make_batch(cfg))
    lat = out["member_lat_log_prob"]
    for i in range(lat.shape[0]):
        for j in range(i):
            assert np.abs(lat[i] - lat[j]).max() > 1e-5, (i, j)


def test_bfloat16_compute_float32_outputs(tiny):
    cfg, state = tiny[0], tiny[3]
    bcfg = tiny_config(dtype="bfloat16")
    bgraph, bstate = nnx.split(nnx.eval_shape(lambda: Forecaster(bcfg, rngs=nnx.Rngs(0))))
    # Parameters stay float32 and the tree is the f32 model's: the f32 weights load as is.
    for x, y in zip(jax.tree.leaves(bstate), jax.tree.leaves(state), strict=True):
        assert x.dtype == y.dtype == jnp.float32 and x.shape == y.shape
    batch = make_batch(cfg)
    out = jax.tree.map(np.asarray, jax.jit(lambda s, b: nnx.merge(bgraph, s)(b))(state, batch))
    ref = _run(tiny, batch)
    for k, v in out.items():
        assert v.dtype == np.float32 and np.isfinite(v).all(), k
    np.testing.assert_allclose(out["traj"][..., :2], ref["traj"][..., :2], atol=0.3)
    np.testing.assert_allclose(out["mode_log_prob"], ref["mode_log_prob"], atol=0.1)


def test_gradients_finite_and_reach_every_part(tiny):
    cfg = tiny[0]
    (loss, _), grads = _step(tiny, make_batch(cfg, seed=3))
    assert np.isfinite(loss)
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    zero = []
    for path, g in flat:
        g = np.asarray(g)
        assert np.isfinite(g).all(), jax.tree_util.keystr(path)
        if not np.abs(g).max() > 0:
            zero.append(jax.tree_util.keystr(path))
    assert not zero, zero
    for part in ("language", "interaction", "cross", "maneuver", "decoder"):
        assert any(part in jax.tree_util.keystr(p) for p, _ in flat)


class _FakeEncoder:
    """Stands in for text.encoder.TextEncoder: a deterministic hash-seeded vector per text."""

    def __init__(self, dim):
        self.dim = dim
        self.calls = []

    def encode(self, texts, *, batch_size=64, on_batch=None):
        self.calls.append(list(texts))
        out = [np.random.default_rng(abs(hash(t)) % 2**32).normal(size=self.dim) for t in texts]
        return np.asarray(out, np.float32).reshape(len(texts), self.dim)


def test_raw_text_entry_point(tiny):
    cfg = tiny[0]
    enc = _FakeEncoder(D)
    texts = ["The ego keeps its lane.", None, "  ", "A truck cuts in from the left."]
    fields = text_inputs(texts, enc)
    assert fields["text_feat"].shape == (4, D) and fields["text_feat"].dtype == np.float32
    assert fields["text_valid"].tolist() == [True, False, False, True]
    assert enc.calls == [[texts[0], texts[3]]]  # missing texts are never encoded
    assert (fields["text_feat"][1:3] == 0).all()
    batch = make_batch(cfg)
    joined = with_text(batch, texts, enc)
    assert joined["hist"] is batch["hist"] and joined["text_valid"].tolist() == \
        fields["text_valid"].tolist()
    out = _run(tiny, joined)
    assert all(np.isfinite(v).all() for v in out.values())
    # forecast_text = self(with_text(...)); checked on a stand-in `self` (no eager forward).
    seen = Forecaster.forecast_text(lambda b: b, batch, texts, enc)
    np.testing.assert_array_equal(seen["text_feat"], fields["text_feat"])
    assert text_inputs([None], enc)["text_feat"].shape == (1, D)


def test_rejects_wrong_shapes(tiny):
    cfg, model = tiny[0], tiny[1]
    batch = make_batch(cfg)
    batch["hist"] = batch["hist"][:, :, 1:]
    batch["hist_valid"] = batch["hist_valid"][:, :, 1:]
    with pytest.raises(ValueError, match="hist"):
        model(batch)
    batch = make_batch(cfg)
    batch["text_feat"] = batch["text_feat"][:, :3]
    with pytest.raises(ValueError, match="text_dim"):
        model(batch)
