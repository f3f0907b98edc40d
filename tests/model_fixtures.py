"""Tiny forecaster configs and random model batches shared by the model tests (no tests)."""

from __future__ import annotations

import jax
import numpy as np
from flax import nnx

from cotdrive_jax.model import Forecaster, model_config

B, A, H, T, D = 4, 3, 4, 3, 8


def tiny_config(**overrides):
    cfg = model_config()
    cfg.dtype = "float32"  # parity tests compare float32; bf16 tests ask for it
    cfg.update(hist_steps=H, fut_steps=T, num_agents=A, text_dim=D, hidden=16, heads=2,
               cross_heads=2, interaction_layers=1, ffn_mult=2, cls_hidden=8, cls_heads=2,
               dec_hidden=16, mslstm_scales=(1, 2), tcn_dilations=(1, 2), ensemble="3x2")
    cfg.update(overrides)
    return cfg


def make_batch(cfg=None, *, b=B, seed=0) -> dict:
    """Random window batch: ~30% padding, the target always present at t0, one window
    without text. Values are O(1-30) like real target-frame data."""
    cfg = cfg or tiny_config()
    rng = np.random.default_rng(seed)
    a, h = cfg.num_agents, cfg.hist_steps
    hist = rng.normal(size=(b, a, h, 6)).astype(np.float32)
    hist[..., 1] *= 20.0  # longitudinal metres
    hist[..., 3] = 20.0 + 5.0 * hist[..., 3]  # speeds
    hist[:, 0, -1, :2] = 0.0  # target at the origin at t0
    valid = rng.random((b, a, h)) > 0.3
    valid[:, 0, -1] = True
    lane_valid = valid & (rng.random((b, a, h)) > 0.2)
    text_valid = np.ones((b,), bool)
    text_valid[-1] = False
    text = rng.normal(size=(b, cfg.text_dim)).astype(np.float32)
    text[~text_valid] = 0.0
    return {
        "hist": hist, "hist_valid": valid, "lane_valid": lane_valid,
        "agent_valid": valid[:, :, -1],
        "agent_type": rng.integers(0, 7, (b, a)).astype(np.int8),
        "agent_size": (1.0 + 4.0 * rng.random((b, a, 2))).astype(np.float32),
        "text_feat": text, "text_valid": text_valid,
    }


def build(cfg, seed=0):
    """(model, graphdef, state, jitted forward(state, batch))."""
    model = Forecaster(cfg, rngs=nnx.Rngs(seed))
    graphdef, state = nnx.split(model)
    fwd = jax.jit(lambda st, batch: nnx.merge(graphdef, st)(batch))
    return model, graphdef, state, fwd


def abstract_state(cfg):
    """Parameter shapes without running any initialiser (nnx.eval_shape)."""
    return nnx.state(nnx.eval_shape(lambda: Forecaster(cfg, rngs=nnx.Rngs(0))))


def param_paths(cfg) -> dict[str, tuple[int, ...]]:
    flat = jax.tree_util.tree_flatten_with_path(abstract_state(cfg))[0]
    out = {}
    for path, leaf in flat:
        keys = [str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path]
        keys = [k for k in keys if k != "value"]
        out["/".join(keys)] = tuple(leaf.shape)
    return out
