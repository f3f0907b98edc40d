"""Trajectory decoder (docs/design.md 4.6): F_c over H steps -> bivariate Gaussians per mode.

F_t' = MLP over the time axis mapping F_c (B, H, d) to (B, T, d) (a learned H -> T mixing of
steps, ELU, then a per-step feature layer). For every maneuver mode m (one-hot of its
lateral and longitudinal class) and future step t the decoder reads
    [F_t'_t, P_bar_lat, P_bar_lon, H_bar, onehot(m)] -> LSTM (dec_hidden) -> MLP -> 5
(decoder="ensemble"), or the same vector -> MLP -> 5 without the LSTM (decoder="mlp").
Modes are folded into the batch axis (one LSTM scan over B * M rows); the shared part of the
LSTM input projection is computed once and only the one-hot term is per mode. Ensemble "0"
(no classifier) has a single mode and the decoder reads F_t'_t alone.

Outputs per step: mu = anchor + cumsum(delta_scale * raw_xy) (metres, target frame; the
anchor is the constant-velocity rollout of inputs.cv_anchor, or zeros with anchor="zero",
so every mode starts near the origin at t0 and learns a residual), sigma = sigma_min +
softplus(raw) (metres, > 0), rho = rho_max * tanh(raw) (|rho| < 1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from cotdrive_jax.model.layers import LSTM, MLP, Dense, elu, fan_in_uniform, mm


def mode_onehots(num_lat: int, num_lon: int) -> jax.Array:
    """(M, num_lat + num_lon): mode m = lat * num_lon + lon."""
    lat = jnp.repeat(jnp.eye(num_lat), num_lon, axis=0)
    lon = jnp.tile(jnp.eye(num_lon), (num_lat, 1))
    return jnp.concatenate([lat, lon], -1)


class TrajectoryDecoder(nnx.Module):
    def __init__(self, cfg, *, num_modes: int, dtype, rngs: nnx.Rngs):
        d, h, t = cfg.hidden, cfg.hist_steps, cfg.fut_steps
        self.kind = cfg.decoder
        self.num_lat, self.num_lon = cfg.num_lat, cfg.num_lon
        self.multi = num_modes > 1
        self.dtype = jnp.dtype(dtype)
        self.delta_scale = float(cfg.delta_scale)
        self.sigma_min = float(cfg.sigma_min)
        self.rho_max = float(cfg.rho_max)
        self.time_w = nnx.Param(fan_in_uniform(rngs.params(), (h, t)))
        self.time_b = nnx.Param(jnp.zeros((t, 1), jnp.float32))
        self.time_feat = Dense(d, d, dtype=dtype, rngs=rngs)
        n_cond = (cfg.num_lat + cfg.num_lon + 1) if self.multi else 0
        n_mode = cfg.num_lat + cfg.num_lon
        dh = cfg.dec_hidden
        if self.kind == "mlp":
            self.shared = Dense(d + n_cond, dh, dtype=dtype, rngs=rngs)
            self.head = MLP((dh, dh, 5), dtype=dtype, rngs=rngs)
            width = dh
        else:
            self.lstm = LSTM(d + n_cond, dh, dtype=dtype, rngs=rngs)
            self.head = MLP((dh, dh, 5), dtype=dtype, rngs=rngs)
            width = 4 * dh
        if self.multi:
            self.mode_w = nnx.Param(fan_in_uniform(rngs.params(), (n_mode, width)))

    def __call__(self, f_c, cond, anchor):
        """f_c (B, H, d); cond (B, n_cond) or None; anchor (B, T, 2) -> (B, M, T, 5)."""
        # Time-axis MLP: (B, H, d) -> (B, T, d).
        # (XLA:CPU has no bf16 x bf16 -> f32 kernel for this einsum's dot; a plain matmul over
        # the swapped axes has one.)
        f = jnp.swapaxes(mm(jnp.swapaxes(f_c, 1, 2), self.time_w[...], self.dtype), 1, 2)
        f = f + self.time_b[...]
        f = elu(self.time_feat(elu(f)))
        b, t, _ = f.shape
        if self.multi:
            f = jnp.concatenate([f, jnp.broadcast_to(cond[:, None], (b, t, cond.shape[-1]))],
                                -1)
        shared = self.shared(f) if self.kind == "mlp" else self.lstm.wx(f)  # once for all modes

        # Modes folded into the batch, (B, M, T, .): one scan and one head GEMM over B * M
        # rows instead of a vmap over modes, whose batched dots XLA:CPU runs as loops.
        per_mode = None
        if self.multi:
            per_mode = mm(mode_onehots(self.num_lat, self.num_lon), self.mode_w[...],
                          self.dtype)  # (M, width)
        if self.kind == "mlp":
            hs = elu(shared[:, None] if per_mode is None
                     else shared[:, None] + per_mode[None, :, None])
        else:
            hs = self.lstm.scan(shared, per_mode)[0]
            hs = hs[:, None] if per_mode is None else hs
        raw = self.head(hs)  # (B, M, T, 5)
        raw = raw.astype(jnp.float32)
        mu = anchor[:, None] + jnp.cumsum(self.delta_scale * raw[..., :2], axis=2)
        sigma = self.sigma_min + jax.nn.softplus(raw[..., 2:4])
        rho = self.rho_max * jnp.tanh(raw[..., 4:5])
        return jnp.concatenate([mu, sigma, rho], -1)
