"""Deep ensemble of maneuver classifiers (docs/design.md section 4.5) and its aggregation.

Three architectures read F_c (B, H, hidden) and give lateral and longitudinal logits:
- MS-LSTM: one LSTM per temporal stride s in `mslstm_scales` over the steps
  H-1, H-1-s, ... (t0 always included); last hidden states concatenated -> MLP.
- TCN: stacked residual dilated causal 1-D convolutions (kernel `tcn_kernel`, dilations
  `tcn_dilations`), each one matmul over the k taps side by side, the last one at t0
  only; the t0 output -> MLP.
- Attention: learned step embedding + one post-LN layer of `cls_heads`-head
  self-attention over the H steps (missing steps masked); masked mean -> MLP.
The K members of one architecture are ONE module whose parameters carry a leading
member axis: built by `nnx.vmap` over the constructor with split rngs (so they start
different) and called by `nnx.vmap(in_axes=(0, None, None))`; no Python loop over members.

Aggregation (per factor, lateral and longitudinal): P_bar = mean_q P_q and
    H_bar = -(1/Q) sum_q sum_c P_bar(c) log P_q(c)
summed over the two factors. With joint modes m = (lat, lon), P_q(m) = P_q(lat) P_q(lon)
for each member and P_bar(m) = mean_q P_q(m) (mode_log_prob; not P_bar_lat * P_bar_lon,
which differs with more than one member), this sum is exactly docs/design.md's H_bar over joint
modes: log P_q(m) splits into the two factors, and P_bar(m)'s marginals are P_bar_lat and
P_bar_lon.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from cotdrive_jax.model.config import parse_ensemble
from cotdrive_jax.model.layers import (
    LSTM,
    MLP,
    Dense,
    TransformerLayer,
    elu,
    fan_in_uniform,
    mm,
    uniform_init,
)


class MSLSTM(nnx.Module):
    def __init__(self, cfg, *, dtype, rngs: nnx.Rngs):
        c = cfg.cls_hidden
        self.scales = tuple(int(s) for s in cfg.mslstm_scales)
        self.lstms = nnx.List([LSTM(cfg.hidden, c, dtype=dtype, rngs=rngs)
                               for _ in self.scales])
        self.head = MLP((c * len(self.scales), c, cfg.num_lat + cfg.num_lon), dtype=dtype,
                        rngs=rngs)

    def __call__(self, x, valid):
        h = x.shape[1]
        last = []
        for s, lstm in zip(self.scales, self.lstms, strict=True):
            idx = list(range(h - 1, -1, -s))[::-1]  # static strided steps ending at t0
            last.append(lstm(x[:, jnp.asarray(idx)])[1])
        return self.head(jnp.concatenate(last, -1))


class TCN(nnx.Module):
    def __init__(self, cfg, *, dtype, rngs: nnx.Rngs):
        c, k = cfg.cls_hidden, cfg.tcn_kernel
        self.kernel_size = k
        self.dilations = tuple(int(d) for d in cfg.tcn_dilations)
        self.inp = Dense(cfg.hidden, c, dtype=dtype, rngs=rngs)
        self.conv_w = nnx.List([nnx.Param(fan_in_uniform(rngs.params(), (k, c, c)))
                                for _ in self.dilations])
        self.conv_b = nnx.List([nnx.Param(jnp.zeros((c,), jnp.float32))
                                for _ in self.dilations])
        self.head = MLP((c, c, cfg.num_lat + cfg.num_lon), dtype=dtype, rngs=rngs)
        self.dtype = jnp.dtype(dtype)

    def __call__(self, x, valid):
        y = elu(self.inp(x))  # (B, H, c)
        h, k = y.shape[1], self.kernel_size
        layers = list(zip(self.dilations, self.conv_w, self.conv_b, strict=True))
        for i, (d, w, bias) in enumerate(layers):
            w = w[...].reshape(k * w.shape[1], w.shape[2])  # taps stacked: rows of tap j
            pad = jnp.pad(y, ((0, 0), ((k - 1) * d, 0), (0, 0)))
            # Causal: output t sees inputs t - j*d, j = 0..k-1 (tap j reads the shifted
            # copy); the k taps side by side, so each layer is one matmul.
            if i == len(layers) - 1:  # the head reads the last step only
                taps = jnp.concatenate([pad[:, (k - 1 - j) * d + h - 1] for j in range(k)], -1)
                return self.head(y[:, -1] + elu(mm(taps, w, self.dtype) + bias[...]))
            taps = jnp.concatenate([pad[:, (k - 1 - j) * d:(k - 1 - j) * d + h]
                                    for j in range(k)], -1)
            y = y + elu(mm(taps, w, self.dtype) + bias[...])
        return self.head(y[:, -1])


class AttnClassifier(nnx.Module):
    def __init__(self, cfg, *, dtype, rngs: nnx.Rngs):
        c = cfg.cls_hidden
        self.inp = Dense(cfg.hidden, c, dtype=dtype, rngs=rngs)
        self.pos = nnx.Param(uniform_init(0.1)(rngs.params(), (cfg.hist_steps, c)))
        self.layer = TransformerLayer(c, cfg.cls_heads, 2 * c, dtype=dtype, rngs=rngs)
        self.head = MLP((c, c, cfg.num_lat + cfg.num_lon), dtype=dtype, rngs=rngs)

    def __call__(self, x, valid):
        y = self.layer(self.inp(x) + self.pos[...][None], valid)
        w = valid.astype(jnp.float32)[..., None]
        pooled = (y * w).sum(1) / jnp.maximum(w.sum(1), 1.0)
        return self.head(pooled)


CLASSIFIERS = {"mslstm": MSLSTM, "tcn": TCN, "attn": AttnClassifier}


def _vmapped_members(cls, n: int, cfg, dtype, rngs: nnx.Rngs):
    @nnx.split_rngs(splits=n)
    @nnx.vmap(in_axes=(0,), out_axes=0)
    def create(r):
        return cls(cfg, dtype=dtype, rngs=r)

    return create(rngs)


@nnx.vmap(in_axes=(0, None, None), out_axes=0)
def _run_members(members, x, valid):
    return members(x, valid)


class ManeuverEnsemble(nnx.Module):
    """Members of `cfg.ensemble`, ordered as config.ARCHS; logits (Q, B, num_lat + num_lon)."""

    def __init__(self, cfg, *, dtype, rngs: nnx.Rngs):
        self.counts = parse_ensemble(cfg.ensemble)
        for arch, n in self.counts.items():
            setattr(self, arch, _vmapped_members(CLASSIFIERS[arch], n, cfg, dtype, rngs))

    def __call__(self, x, valid):
        outs = [_run_members(getattr(self, arch), x, valid) for arch in self.counts]
        return jnp.concatenate(outs, 0)


class MLPClassifier(nnx.Module):
    """decoder="mlp": one plain MLP over the flattened F_c (a single member)."""

    def __init__(self, cfg, *, dtype, rngs: nnx.Rngs):
        self.mlp = MLP((cfg.hist_steps * cfg.hidden, cfg.cls_hidden,
                        cfg.num_lat + cfg.num_lon), dtype=dtype, rngs=rngs)

    def __call__(self, x, valid):
        return self.mlp(x.reshape(x.shape[0], -1))[None]


def aggregate(logits, num_lat: int, num_lon: int) -> dict:
    """Member logits (Q, B, num_lat + num_lon) -> the contract's probability outputs."""
    q, b = logits.shape[:2]
    if q == 0:
        return {
            "member_lat_log_prob": jnp.zeros((0, b, num_lat), jnp.float32),
            "member_lon_log_prob": jnp.zeros((0, b, num_lon), jnp.float32),
            "lat_log_prob": jnp.full((b, num_lat), -math.log(num_lat), jnp.float32),
            "lon_log_prob": jnp.full((b, num_lon), -math.log(num_lon), jnp.float32),
            "mode_log_prob": jnp.zeros((b, 1), jnp.float32),
            "entropy": jnp.zeros((b,), jnp.float32),
        }
    logits = logits.astype(jnp.float32)
    lat_q = jax.nn.log_softmax(logits[..., :num_lat], -1)
    lon_q = jax.nn.log_softmax(logits[..., num_lat:], -1)
    lat = jax.nn.logsumexp(lat_q, 0) - math.log(q)  # log mean_q P_q
    lon = jax.nn.logsumexp(lon_q, 0) - math.log(q)
    entropy = -(jnp.exp(lat)[None] * lat_q).sum(-1).mean(0) \
        - (jnp.exp(lon)[None] * lon_q).sum(-1).mean(0)
    # P_bar over joint modes (docs/design.md section 4.5): the mean of each member's joint
    # P_q(lat) P_q(lon); its marginals are exactly lat and lon above.
    joint = lat_q[:, :, :, None] + lon_q[:, :, None, :]
    mode = (jax.nn.logsumexp(joint, 0) - math.log(q)).reshape(b, num_lat * num_lon)
    return {"member_lat_log_prob": lat_q, "member_lon_log_prob": lon_q,
            "lat_log_prob": lat, "lon_log_prob": lon, "mode_log_prob": mode,
            "entropy": entropy}
