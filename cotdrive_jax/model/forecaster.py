"""CoT-Drive forecaster (docs/design.md section 4): the four parts wired together.

    model = Forecaster(model_config(), rngs=nnx.Rngs(0))
    out = model(batch)          # deterministic (no dropout), jittable, static shapes

batch: the window fields (hist, hist_valid, lane_valid, agent_type, agent_size; others are
ignored; fut/fut_valid/lat/lon are never read) plus text_feat (B, D) and text_valid (B,).
Outputs, all float32 (also with dtype="bfloat16"):
  traj (B, M, T, 5)  mu_x, mu_y, sigma_x, sigma_y (m, > 0), rho (|rho| < 1) of every mode;
                     M = num_lat * num_lon, mode m = lat * num_lon + lon (M = 1 for "0")
  mode_log_prob (B, M)  log mean_q P_q(lat) P_q(lon) (zeros (B, 1) for "0")
  lat_log_prob (B, num_lat), lon_log_prob (B, num_lon)  log P_bar (uniform for "0")
  member_lat_log_prob (Q, B, num_lat), member_lon_log_prob (Q, B, num_lon)  per member
  entropy (B,)  H_bar (ensemble.py)

Pretrained folders (config.json + model.safetensors + README.md, model/pretrained.py):
    model.save_pretrained("out/forecaster")
    model = Forecaster.from_pretrained("out/forecaster")
"""

from __future__ import annotations

import jax.numpy as jnp
import ml_collections
from flax import nnx

from cotdrive_jax.dtypes import resolve_dtype
from cotdrive_jax.model import config as config_lib
from cotdrive_jax.model import pretrained as pretrained_lib
from cotdrive_jax.model.crossmodal import CrossModal
from cotdrive_jax.model.decoder import TrajectoryDecoder
from cotdrive_jax.model.ensemble import ManeuverEnsemble, MLPClassifier, aggregate
from cotdrive_jax.model.inputs import agent_inputs, cv_anchor
from cotdrive_jax.model.interaction import InteractionEncoder
from cotdrive_jax.model.language import LanguageEncoder, text_features, with_text
from cotdrive_jax.model.layers import DTYPES


class Forecaster(nnx.Module):
    def __init__(self, cfg, *, rngs: nnx.Rngs):
        config_lib.validate(cfg)
        self.cfg = ml_collections.FrozenConfigDict(cfg)  # static, hashable
        dtype = DTYPES[resolve_dtype(cfg.dtype, what="forecaster")]
        self.num_members = config_lib.num_members(cfg)
        self.num_modes = config_lib.num_modes(cfg)
        self.language = LanguageEncoder(cfg, dtype=dtype, rngs=rngs)
        self.interaction = InteractionEncoder(cfg, dtype=dtype, rngs=rngs)
        self.cross = CrossModal(cfg, dtype=dtype, rngs=rngs)
        if cfg.decoder == "mlp":
            self.maneuver = MLPClassifier(cfg, dtype=dtype, rngs=rngs)
        elif self.num_members:
            self.maneuver = ManeuverEnsemble(cfg, dtype=dtype, rngs=rngs)
        else:
            self.maneuver = None
        self.decoder = TrajectoryDecoder(cfg, num_modes=self.num_modes, dtype=dtype, rngs=rngs)

    def __call__(self, batch: dict) -> dict:
        cfg = self.cfg
        hist = batch["hist"]
        b, a, h, nf = hist.shape
        if (h, nf) != (cfg.hist_steps, cfg.num_features):
            raise ValueError(f"hist has shape {hist.shape}; config expects "
                             f"(B, A, {cfg.hist_steps}, {cfg.num_features})")
        if cfg.use_language:
            feat, tvalid = text_features(batch, cfg)  # (checks text_dim)
        valid = jnp.asarray(batch["hist_valid"], bool)
        x = agent_inputs(batch, cfg)
        step_valid = valid[:, 0]
        if cfg.use_language:
            f_s, _, f_m = self.language(x[:, 0], feat, tvalid)
        else:
            f_s, _, f_m = self.language(x[:, 0])
        f_p = self.interaction(x, valid)
        f_c = self.cross(f_s, f_m, f_p, step_valid)
        if self.maneuver is None:
            logits = jnp.zeros((0, b, cfg.num_lat + cfg.num_lon), jnp.float32)
        else:
            logits = self.maneuver(f_c, step_valid)
        out = aggregate(logits, cfg.num_lat, cfg.num_lon)
        cond = None
        if self.num_modes > 1:
            cond = jnp.concatenate([jnp.exp(out["lat_log_prob"]), jnp.exp(out["lon_log_prob"]),
                                    out["entropy"][:, None]], -1)
        out["traj"] = self.decoder(f_c, cond, cv_anchor(batch, cfg))
        return {k: v.astype(jnp.float32) for k, v in out.items()}

    @classmethod
    def from_pretrained(cls, folder) -> Forecaster:
        """The model of a pretrained folder (model/pretrained.py), every variable loaded;
        a missing, extra or misshapen tensor is a ValueError naming it."""
        cfg = pretrained_lib.model_config(pretrained_lib.read_config(folder))
        tensors = pretrained_lib.read_tensors(folder)
        graphdef, state = nnx.split(nnx.eval_shape(lambda: cls(cfg, rngs=nnx.Rngs(0))))
        return nnx.merge(graphdef, pretrained_lib.fill_state(state, tensors))

    def save_pretrained(self, folder, *, meta: dict | None = None,
                        card: str | None = None):
        """Write config.json + model.safetensors (+ README.md `card`) to `folder`; `meta`:
        more config.json keys (cotdrive_jax.pretrained adds task, text encoder, source)."""
        return pretrained_lib.save(folder, self.cfg, nnx.state(self), meta=meta, card=card)

    def forecast_text(self, batch: dict, texts, encoder, **kw) -> dict:
        """Forward pass from raw annotation strings (encoded here with the frozen encoder)."""
        return self(with_text(batch, texts, encoder, **kw))
