"""Forecaster ablation switches and ensemble specs: parameter trees and output shapes.

Everything here runs abstractly (nnx.eval_shape / jax.eval_shape): no initialiser or
forward pass is compiled, so the whole file takes a few seconds."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx

from cotdrive_jax.model import ENSEMBLES, Forecaster, num_members, parse_ensemble
from tests.model_fixtures import B, T, make_batch, param_paths, tiny_config


def _top(paths, prefix):
    return {k for k in paths if k.startswith(prefix)}


def _out_shapes(cfg):
    graphdef, state = nnx.split(nnx.eval_shape(lambda: Forecaster(cfg, rngs=nnx.Rngs(0))))
    out = jax.eval_shape(lambda s, b: nnx.merge(graphdef, s)(b), state, make_batch(cfg))
    return {k: v.shape for k, v in out.items()}


@pytest.fixture(scope="module")
def full():
    return param_paths(tiny_config())


def test_parse_ensemble():
    assert parse_ensemble("0") == {}
    assert parse_ensemble("1") == {"mslstm": 1}
    assert parse_ensemble("2") == {"mslstm": 1, "tcn": 1}
    assert parse_ensemble("3") == {"mslstm": 1, "tcn": 1, "attn": 1}
    assert parse_ensemble("3x2") == {"mslstm": 2, "tcn": 2, "attn": 2}
    assert parse_ensemble("3x3") == {"mslstm": 3, "tcn": 3, "attn": 3}
    for bad in ("4", "2x2", "x3", "3x0", "three"):
        with pytest.raises(ValueError):
            parse_ensemble(bad)


@pytest.mark.parametrize("spec", ENSEMBLES)
def test_ensemble_specs(spec, full):
    cfg = tiny_config(ensemble=spec)
    paths = param_paths(cfg)
    counts = parse_ensemble(spec)
    q = sum(counts.values())
    assert num_members(cfg) == q
    for arch in ("mslstm", "tcn", "attn"):
        leaves = _top(paths, f"maneuver/{arch}/")
        if arch in counts:  # one vmapped module: every leaf has the leading member axis
            assert leaves == _top(full, f"maneuver/{arch}/")
            assert {paths[k][0] for k in leaves} == {counts[arch]}
        else:
            assert not leaves
    # Everything outside the ensemble is shared; only the decoder's mode inputs change.
    assert _top(paths, "language/") == _top(full, "language/")
    assert _top(paths, "interaction/") == _top(full, "interaction/")
    assert _top(paths, "cross/") == _top(full, "cross/")
    assert ("decoder/mode_w" in paths) == (q > 0)
    shapes = _out_shapes(cfg)
    m = 9 if q else 1
    assert shapes["traj"] == (B, m, T, 5) and shapes["mode_log_prob"] == (B, m)
    assert shapes["member_lat_log_prob"] == (q, B, 3)
    assert shapes["member_lon_log_prob"] == (q, B, 3)
    assert shapes["lat_log_prob"] == (B, 3) and shapes["entropy"] == (B,)


def test_no_language(full):
    paths = param_paths(tiny_config(use_language=False))
    gone = {k for k in full if "text_norm" in k or k.startswith("cross/wq/")}
    assert gone and not gone & set(paths)
    assert paths["language/fuse/layers/0/kernel"][0] == 16  # F_m from F_t only
    assert full["language/fuse/layers/0/kernel"][0] == 16 + 1 + 8  # [F_s, valid, F_t]
    assert set(full) - set(paths) == gone
    # The forward never reads text fields.
    cfg = tiny_config(use_language=False)
    batch = make_batch(cfg)
    del batch["text_feat"], batch["text_valid"]
    graphdef, state = nnx.split(nnx.eval_shape(lambda: Forecaster(cfg, rngs=nnx.Rngs(0))))
    out = jax.eval_shape(lambda s, b: nnx.merge(graphdef, s)(b), state, batch)
    assert out["traj"].shape == (B, 9, T, 5)


def test_no_interaction(full):
    paths = param_paths(tiny_config(use_interaction=False))
    gone = _top(full, "interaction/layers/")
    assert gone and set(full) - set(paths) == gone
    assert _top(paths, "interaction/") == _top(full, "interaction/embed/") | _top(
        full, "interaction/out/")


def test_interaction_layers_and_heads():
    paths = param_paths(tiny_config(interaction_layers=3))
    layers = {k.split("/")[2] for k in _top(paths, "interaction/layers/")}
    assert layers == {"0", "1", "2"}


def test_cross_mlp(full):
    paths = param_paths(tiny_config(cross="mlp"))
    attn = {k for k in full if k.startswith("cross/") and not k.startswith("cross/norm/")}
    assert attn and not attn & set(paths)
    assert _top(paths, "cross/mlp/")
    assert paths["cross/mlp/layers/0/kernel"][0] == 8 + 2 * 16  # [F_s, F_m, F_p]
    no_lang = param_paths(tiny_config(cross="mlp", use_language=False))
    assert no_lang["cross/mlp/layers/0/kernel"][0] == 2 * 16


def test_decoder_mlp(full):
    cfg = tiny_config(decoder="mlp")
    paths = param_paths(cfg)
    assert not _top(paths, "maneuver/mslstm/") and not _top(paths, "maneuver/tcn/")
    assert _top(paths, "maneuver/mlp/")
    assert not _top(paths, "decoder/lstm/") and _top(paths, "decoder/shared/")
    assert num_members(cfg) == 1
    shapes = _out_shapes(cfg)
    assert shapes["traj"] == (B, 9, T, 5) and shapes["member_lat_log_prob"] == (1, B, 3)


def test_num_lon_two():
    cfg = tiny_config(num_lon=2)
    shapes = _out_shapes(cfg)
    assert shapes["traj"] == (B, 6, T, 5) and shapes["lon_log_prob"] == (B, 2)
    assert shapes["member_lon_log_prob"] == (6, B, 2)


def test_bfloat16_same_tree(full):
    paths = param_paths(tiny_config(dtype="bfloat16"))
    assert paths == full
    state = nnx.state(nnx.eval_shape(lambda: Forecaster(tiny_config(dtype="bfloat16"),
                                                        rngs=nnx.Rngs(0))))
    assert {x.dtype for x in jax.tree.leaves(state)} == {np.dtype("float32")}


@pytest.mark.parametrize("bad", [dict(cross="conv"), dict(decoder="gru"), dict(dtype="fp16"),
                                 dict(ensemble="5"), dict(hidden=15), dict(anchor="linear")])
def test_bad_config(bad):
    with pytest.raises(ValueError):
        nnx.eval_shape(lambda: Forecaster(tiny_config(**bad), rngs=nnx.Rngs(0)))


def test_default_config_size():
    from cotdrive_jax.model import model_config

    cfg = model_config()
    assert (cfg.hidden, cfg.heads, cfg.interaction_layers, cfg.ensemble) == (64, 8, 3, "3x2")
    state = nnx.state(nnx.eval_shape(lambda: Forecaster(cfg, rngs=nnx.Rngs(0))), nnx.Param)
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state))
    assert 200_000 < n < 1_000_000, n
