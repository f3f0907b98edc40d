"""Forecaster configuration (docs/design.md section 4) and the ensemble specs.

`model_config()` returns the paper's default (highway task shapes: 16 history points,
25 future points, target + 8 neighbours, MiniLM's 384-d F_s). Training fills
hist_steps / fut_steps / num_agents / text_dim from the data.

Input scaling: every per-step agent feature f (tasks.FEATURES: x, y, heading, speed,
accel, lane_offset) enters the network as (f - feature_shift) / feature_scale, positions
relative to the target at the same frame as d / rel_scale, agent sizes as size /
size_scale. Defaults are sized for highway metres (lateral x within ~±10 m, longitudinal y
within ~±150 m, speeds 10-35 m/s, lane offsets in lanes); urban data fit them too (values
stay O(1-10)). Padding (hist_valid False) enters as exact zeros, whatever the array holds.
"""

from __future__ import annotations

import re

import ml_collections

# Maneuver-classifier architectures, in member order (docs/design.md section 4.5).
ARCHS = ("mslstm", "tcn", "attn")
ENSEMBLES = ("0", "1", "2", "3", "3x2", "3x3")
NUM_AGENT_TYPES = 7  # tracks.AgentType 0..6


def model_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    # Shapes (train fills these from the data's task meta).
    c.hist_steps = 16
    c.fut_steps = 25
    c.num_agents = 9
    c.num_features = 6
    c.text_dim = 384
    # Widths (paper Sec. IV-B: interaction hidden 64, 8 heads, 3 layers).
    c.hidden = 64
    c.heads = 8
    c.interaction_layers = 3
    c.ffn_mult = 2  # interaction-layer FFN width = ffn_mult * hidden
    c.cross_heads = 8  # heads of the cross-modal attention (1 = the paper's formula)
    c.cls_hidden = 32  # width of each maneuver classifier
    c.cls_heads = 4  # the self-attention classifier's heads (paper: 4)
    c.mslstm_scales = (1, 2, 4)  # MS-LSTM: one LSTM per temporal stride
    c.tcn_kernel = 3
    c.tcn_dilations = (1, 2, 4)
    c.dec_hidden = 64  # trajectory decoder LSTM width
    # Maneuvers: modes M = num_lat * num_lon, mode m = lat * num_lon + lon.
    c.num_lat = 3
    c.num_lon = 3
    c.ensemble = "3x2"
    # Ablation switches (paper's component table).
    c.use_language = True
    c.use_interaction = True
    c.cross = "attention"  # "attention" | "mlp"
    c.decoder = "ensemble"  # "ensemble" | "mlp"
    # "auto" | "float32" | "bfloat16" (bf16 matmuls, f32 params and outputs). "auto": bf16
    # where the machine has native bf16, float32 elsewhere (cotdrive_jax.dtypes); train.py
    # writes the resolved choice into the workdir's config.json.
    c.dtype = "auto"
    # Trajectory parameterisation (see decoder.py).
    c.anchor = "cv"  # "cv": means are residuals on a constant-velocity rollout; "zero"
    c.anchor_steps = 2  # CV velocity = mean displacement over the last anchor_steps steps
    c.delta_scale = 0.5  # metres per unit of the decoder's per-step residual output
    c.sigma_min = 0.05  # metres; sigma = sigma_min + softplus(raw)
    c.rho_max = 0.99  # rho = rho_max * tanh(raw)
    # Input normalisation constants (module docstring).
    c.feature_shift = (0.0, 0.0, 0.0, 15.0, 0.0, 0.0)
    c.feature_scale = (5.0, 20.0, 0.3, 10.0, 2.0, 1.0)
    c.rel_scale = (5.0, 20.0)
    c.size_scale = 5.0
    return c


def parse_ensemble(spec: str) -> dict[str, int]:
    """"0" -> {}, "1" -> MS-LSTM, "2" -> MS-LSTM + TCN, "3" -> all three x1, "3xK" -> all xK."""
    spec = str(spec).strip().lower()
    m = re.fullmatch(r"([0-3])(?:x([1-9]))?", spec)
    if not m or (m.group(2) and m.group(1) != "3"):
        raise ValueError(f"ensemble {spec!r}: choose one of {ENSEMBLES}")
    n_arch, k = int(m.group(1)), int(m.group(2) or 1)
    return {a: k for a in ARCHS[:n_arch]}


def num_members(cfg) -> int:
    """Q: classifier members producing maneuver probabilities (1 for the MLP decoder)."""
    if cfg.decoder == "mlp":
        return 1
    return sum(parse_ensemble(cfg.ensemble).values())


def num_modes(cfg) -> int:
    return cfg.num_lat * cfg.num_lon if num_members(cfg) else 1


def validate(cfg) -> None:
    if cfg.cross not in ("attention", "mlp"):
        raise ValueError(f"cross {cfg.cross!r}: 'attention' or 'mlp'")
    if cfg.decoder not in ("ensemble", "mlp"):
        raise ValueError(f"decoder {cfg.decoder!r}: 'ensemble' or 'mlp'")
    if cfg.dtype not in ("auto", "float32", "bfloat16"):
        raise ValueError(f"dtype {cfg.dtype!r}: 'auto', 'float32' or 'bfloat16'")
    if cfg.anchor not in ("cv", "zero"):
        raise ValueError(f"anchor {cfg.anchor!r}: 'cv' or 'zero'")
    parse_ensemble(cfg.ensemble)
    for name, width, heads in (("hidden", cfg.hidden, cfg.heads),
                               ("hidden", cfg.hidden, cfg.cross_heads),
                               ("cls_hidden", cfg.cls_hidden, cfg.cls_heads)):
        if width % heads:
            raise ValueError(f"{name}={width} is not divisible by {heads} heads")
    if len(cfg.feature_scale) != cfg.num_features or len(cfg.feature_shift) != cfg.num_features:
        raise ValueError("feature_scale/feature_shift need one entry per feature")
