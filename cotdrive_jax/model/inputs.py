"""Batch -> normalised per-agent, per-step network inputs, and the constant-velocity anchor.

Per (agent, step) the input vector is, in order (`input_dim(cfg)` entries):
  (f - feature_shift) / feature_scale for the 6 tasks.FEATURES (lane_offset 0 where
  lane_valid is False), position relative to the target at the same step / rel_scale
  (0 where either is missing), that relative-position flag, lane_valid, hist_valid,
  one-hot agent type (7), agent size / size_scale.
Entries where hist_valid is False are exact zeros (a select, so NaN or garbage in padding
cannot leak in). The model reads hist, hist_valid and, when present, lane_valid,
agent_type and agent_size; never fut, fut_valid, lat or lon.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from cotdrive_jax.model.config import NUM_AGENT_TYPES


def input_dim(cfg) -> int:
    return cfg.num_features + 2 + 3 + NUM_AGENT_TYPES + 2


def agent_inputs(batch, cfg) -> jax.Array:
    """(B, A, H, input_dim) float32."""
    hist = jnp.asarray(batch["hist"], jnp.float32)
    hv = jnp.asarray(batch["hist_valid"], bool)
    b, a, h, nf = hist.shape
    lv = jnp.asarray(batch.get("lane_valid", hv), bool) & hv
    shift = jnp.asarray(cfg.feature_shift, jnp.float32)
    scale = jnp.asarray(cfg.feature_scale, jnp.float32)
    f = (hist - shift) / scale
    lane_ok = jnp.zeros((nf,), bool).at[5:].set(True)  # the lane channel(s)
    f = jnp.where(lane_ok & ~lv[..., None], 0.0, f)
    rel_ok = hv & hv[:, :1]
    rel = (hist[..., :2] - hist[:, :1, :, :2]) / jnp.asarray(cfg.rel_scale, jnp.float32)
    rel = jnp.where(rel_ok[..., None], rel, 0.0)
    if "agent_type" in batch:
        types = jnp.clip(jnp.asarray(batch["agent_type"], jnp.int32), 0, NUM_AGENT_TYPES - 1)
        onehot = jax.nn.one_hot(types, NUM_AGENT_TYPES, dtype=jnp.float32)
    else:
        onehot = jnp.zeros((b, a, NUM_AGENT_TYPES), jnp.float32)
    if "agent_size" in batch:
        size = jnp.asarray(batch["agent_size"], jnp.float32) / cfg.size_scale
    else:
        size = jnp.zeros((b, a, 2), jnp.float32)
    static = jnp.broadcast_to(jnp.concatenate([onehot, size], -1)[:, :, None],
                              (b, a, h, NUM_AGENT_TYPES + 2))
    x = jnp.concatenate([f, rel, rel_ok[..., None], lv[..., None], hv[..., None], static], -1)
    x = x.astype(jnp.float32)
    return jnp.where(hv[..., None], x, 0.0)


def cv_anchor(batch, cfg) -> jax.Array:
    """(B, T, 2) constant-velocity rollout of the target from t0 (the frame's origin).

    Velocity per step = (p[H-1] - p[H-1-k]) / k with k = anchor_steps, else k = 1, else 0
    where those history points are missing. Positions are in the target frame, so the
    rollout starts at the origin: anchor[t] = (t + 1) * v.
    """
    b = batch["hist"].shape[0]
    t = cfg.fut_steps
    if cfg.anchor == "zero":
        return jnp.zeros((b, t, 2), jnp.float32)
    p = jnp.asarray(batch["hist"][:, 0, :, :2], jnp.float32)  # (B, H, 2)
    hv = jnp.asarray(batch["hist_valid"][:, 0], bool)
    h = p.shape[1]
    v = jnp.zeros((b, 2), jnp.float32)
    for k in sorted({1, min(cfg.anchor_steps, h - 1)}):  # k = 1 first, the larger overrides
        if k < 1:
            continue
        ok = hv[:, h - 1] & hv[:, h - 1 - k]
        vk = (p[:, h - 1] - p[:, h - 1 - k]) / k
        v = jnp.where(ok[:, None], vk, v)
    steps = jnp.arange(1, t + 1, dtype=jnp.float32)
    return steps[None, :, None] * v[:, None, :]
