"""`LMConfig`: what our Flax decoders need from a Hugging Face `config.json`.

One vocabulary for the four families (`llama`, `qwen2`, `gpt_neo`, `phi`); `from_hf`
reads both the classic field names (`rope_theta`, `rope_scaling`, as on the Hub) and
transformers 5's (`rope_parameters`), and refuses what the decoders do not implement
with an error naming the field. Supported RoPE: `rope_type` "default" and "linear"
(position interpolation); "dynamic", "yarn", "longrope", "llama3" and the rest are
refused. Qwen2's sliding-window layers (`use_sliding_window`, `layer_types`) and
GPT-Neo's local layers become per-layer windows (`layer_windows`).

`hf_config` keeps the source config.json (as JSON text, so the dataclass stays hashable
and can be a static jit argument); `to_hf()` gives it back for export.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from cotdrive_jax.text.hf_weights import read_config_json

FAMILIES = ("llama", "qwen2", "gpt_neo", "phi")
SUPPORTED_ACTS = ("silu", "gelu_new", "gelu_pytorch_tanh", "gelu", "relu")
ROPE_TYPES = ("default", "linear")


@dataclass(frozen=True)
class LMConfig:
    model_type: str
    vocab_size: int
    hidden_size: int
    num_layers: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    intermediate_size: int
    max_position_embeddings: int
    rope_theta: float = 10000.0
    rope_linear_factor: float = 1.0  # rope_type "linear": positions divided by this
    partial_rotary_factor: float = 1.0  # phi: RoPE on the first head_dim * factor dims
    norm_eps: float = 1e-6
    hidden_act: str = "silu"
    tie_word_embeddings: bool = False
    qkv_bias: bool = False  # qwen2, phi; llama with attention_bias
    out_bias: bool = False  # phi, gpt_neo; llama with attention_bias
    mlp_bias: bool = False  # phi, gpt_neo; llama with mlp_bias
    lm_head_bias: bool = False  # phi
    # Per layer: None = global causal attention, w = sliding window of w tokens.
    layer_windows: tuple[int | None, ...] = ()
    bos_token_id: int | None = None
    eos_token_id: int | tuple[int, ...] | None = None
    pad_token_id: int | None = None
    hf_config: str = field(default="", repr=False, compare=False)

    def __post_init__(self):
        if self.model_type not in FAMILIES:
            raise ValueError(f"model_type={self.model_type!r} is not supported; the student "
                             f"LM implements {', '.join(FAMILIES)}")
        if not self.layer_windows:
            object.__setattr__(self, "layer_windows", (None,) * self.num_layers)
        if len(self.layer_windows) != self.num_layers:
            raise ValueError(f"layer_windows has {len(self.layer_windows)} entries for "
                             f"{self.num_layers} layers")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"{self.num_heads} attention heads are not a multiple of "
                             f"{self.num_kv_heads} key/value heads")
        if self.hidden_act not in SUPPORTED_ACTS:
            raise ValueError(f"activation {self.hidden_act!r} not supported "
                             f"(supported: {', '.join(SUPPORTED_ACTS)})")

    # ------------------------------------------------------------------ derived
    @property
    def rotary_dim(self) -> int:
        """Dims of each head that RoPE rotates (0: learned positions, GPT-Neo)."""
        if self.model_type == "gpt_neo":
            return 0
        return int(self.head_dim * self.partial_rotary_factor)

    @property
    def eos_ids(self) -> tuple[int, ...]:
        e = self.eos_token_id
        return () if e is None else (e,) if isinstance(e, int) else tuple(e)

    def replace(self, **kw) -> LMConfig:
        return replace(self, **kw)

    # ------------------------------------------------------------------ HF
    @classmethod
    def from_hf(cls, raw: dict, *, where: str = "config.json") -> LMConfig:
        """Parse a config.json dict; `where` names the file in error messages."""
        kind = raw.get("model_type")
        if kind not in FAMILIES:
            raise ValueError(f"{where}: model_type={kind!r} is not supported; the student LM "
                             f"loads {', '.join(FAMILIES)} folders")

        def need(*keys):
            for k in keys:
                if raw.get(k) is not None:
                    return raw[k]
            raise ValueError(f"{where}: field {keys[0]!r} missing (model_type {kind!r})")

        rope = _rope(raw, where)
        common = dict(
            model_type=kind, vocab_size=int(need("vocab_size")),
            max_position_embeddings=int(need("max_position_embeddings")),
            bos_token_id=raw.get("bos_token_id"),
            eos_token_id=(tuple(raw["eos_token_id"]) if isinstance(raw.get("eos_token_id"),
                                                                   list)
                          else raw.get("eos_token_id")),
            pad_token_id=raw.get("pad_token_id"), hf_config=json.dumps(raw, sort_keys=True))
        if kind == "gpt_neo":
            h, heads, n = int(need("hidden_size")), int(need("num_heads")), int(need("num_layers"))
            layers = raw.get("attention_layers") or _expand_attention_types(
                need("attention_types"))
            if len(layers) != n or set(layers) - {"global", "local"}:
                raise ValueError(f"{where}: attention_layers {layers} do not give 'global'/"
                                 f"'local' for each of the {n} layers")
            window = int(need("window_size"))
            cfg = dict(hidden_size=h, num_layers=n, num_heads=heads, num_kv_heads=heads,
                       head_dim=h // heads, intermediate_size=int(raw.get("intermediate_size")
                                                                 or 4 * h),
                       norm_eps=float(raw.get("layer_norm_epsilon", 1e-5)),
                       hidden_act=raw.get("activation_function", "gelu_new"),
                       tie_word_embeddings=bool(raw.get("tie_word_embeddings", True)),
                       out_bias=True, mlp_bias=True,
                       layer_windows=tuple(window if t == "local" else None for t in layers))
        else:
            h, heads = int(need("hidden_size")), int(need("num_attention_heads"))
            n = int(need("num_hidden_layers"))
            kv = int(raw.get("num_key_value_heads") or heads)
            head_dim = int(raw.get("head_dim") or h // heads)
            cfg = dict(hidden_size=h, num_layers=n, num_heads=heads, num_kv_heads=kv,
                       head_dim=head_dim, intermediate_size=int(need("intermediate_size")),
                       rope_theta=rope["theta"], rope_linear_factor=rope["factor"],
                       hidden_act=raw.get("hidden_act", "silu"))
            if kind == "phi":
                if raw.get("qk_layernorm"):
                    raise ValueError(f"{where}: qk_layernorm=true is not supported")
                cfg.update(norm_eps=float(raw.get("layer_norm_eps", 1e-5)),
                           partial_rotary_factor=rope["partial"],
                           hidden_act=raw.get("hidden_act", "gelu_new"),
                           tie_word_embeddings=bool(raw.get("tie_word_embeddings", False)),
                           qkv_bias=True, out_bias=True, mlp_bias=True, lm_head_bias=True)
            else:
                if raw.get("hidden_act", "silu") != "silu":
                    raise ValueError(f"{where}: hidden_act={raw.get('hidden_act')!r}; llama/"
                                     f"qwen2 MLPs are implemented with silu only")
                bias = bool(raw.get("attention_bias", False))
                cfg.update(norm_eps=float(raw.get("rms_norm_eps", 1e-6)),
                           tie_word_embeddings=bool(raw.get("tie_word_embeddings", False)),
                           qkv_bias=bias or kind == "qwen2", out_bias=bias,
                           mlp_bias=bool(raw.get("mlp_bias", False)),
                           layer_windows=_qwen2_windows(raw, n, where) if kind == "qwen2"
                           else ())
                if raw.get("head_dim") and kind == "qwen2" and head_dim != h // heads:
                    raise ValueError(f"{where}: qwen2 head_dim {head_dim} != hidden/heads")
        return cls(**common, **cfg)

    @classmethod
    def from_folder(cls, folder: str | Path) -> LMConfig:
        path, raw = read_config_json(folder)
        return cls.from_hf(raw, where=str(path))

    def to_hf(self) -> dict:
        """A config.json dict for transformers: the source one, or one built from the fields."""
        if self.hf_config:
            return json.loads(self.hf_config)
        d = dict(model_type=self.model_type, vocab_size=self.vocab_size,
                 hidden_size=self.hidden_size, max_position_embeddings=self.max_position_embeddings,
                 bos_token_id=self.bos_token_id, pad_token_id=self.pad_token_id,
                 eos_token_id=(list(self.eos_token_id) if isinstance(self.eos_token_id, tuple)
                               else self.eos_token_id),
                 tie_word_embeddings=self.tie_word_embeddings)
        if self.model_type == "gpt_neo":
            windows = {w for w in self.layer_windows if w is not None}
            if len(windows) > 1:
                raise ValueError("GPT-Neo has one window_size for all local layers")
            d.update(num_layers=self.num_layers, num_heads=self.num_heads,
                     intermediate_size=self.intermediate_size, window_size=windows.pop()
                     if windows else 256, layer_norm_epsilon=self.norm_eps,
                     activation_function=self.hidden_act,
                     attention_layers=["global" if w is None else "local"
                                       for w in self.layer_windows],
                     attention_types=[[["global" if w is None else "local"], 1]
                                      for w in self.layer_windows])
            return d
        d.update(num_hidden_layers=self.num_layers, num_attention_heads=self.num_heads,
                 num_key_value_heads=self.num_kv_heads, head_dim=self.head_dim,
                 intermediate_size=self.intermediate_size, hidden_act=self.hidden_act,
                 rope_theta=self.rope_theta,
                 rope_scaling=(None if self.rope_linear_factor == 1.0 else
                               {"rope_type": "linear", "factor": self.rope_linear_factor}))
        if self.model_type == "phi":
            d.update(layer_norm_eps=self.norm_eps,
                     partial_rotary_factor=self.partial_rotary_factor)
        else:
            d.update(rms_norm_eps=self.norm_eps, mlp_bias=self.mlp_bias)
            if self.model_type == "llama":
                d.update(attention_bias=self.qkv_bias)
            elif any(w is not None for w in self.layer_windows):
                d.update(use_sliding_window=True,
                         sliding_window=next(w for w in self.layer_windows if w),
                         layer_types=["full_attention" if w is None else "sliding_attention"
                                      for w in self.layer_windows])
        return d

    def summary(self) -> str:
        return ", ".join(f"{f.name}={getattr(self, f.name)}" for f in fields(self)
                         if f.name not in ("hf_config", "layer_windows"))


def _expand_attention_types(types) -> list[str]:
    """GPT-Neo's [[["global", "local"], 12]] -> ["global", "local", ...] (24 entries)."""
    out: list[str] = []
    for pattern, repeat in types:
        out.extend(list(pattern) * int(repeat))
    return out


def _rope(raw: dict, where: str) -> dict:
    """rope theta, linear factor and partial rotary factor, from either config layout."""
    params = dict(raw.get("rope_parameters") or {})
    scaling = raw.get("rope_scaling") or {}
    if scaling and "rope_type" not in params and "type" not in params:
        params.update(scaling)
    kind = params.get("rope_type", params.get("type", "default"))
    if kind not in ROPE_TYPES:
        raise ValueError(f"{where}: RoPE type {kind!r} is not supported (supported: "
                         f"{', '.join(ROPE_TYPES)}; rope_scaling=None is plain RoPE)")
    theta = params.get("rope_theta", raw.get("rope_theta", 10000.0))
    partial = params.get("partial_rotary_factor", raw.get("partial_rotary_factor", 1.0))
    factor = float(params.get("factor", 1.0)) if kind == "linear" else 1.0
    return {"theta": float(theta), "factor": factor, "partial": float(partial)}


def _qwen2_windows(raw: dict, n: int, where: str) -> tuple[int | None, ...]:
    """Qwen2 sliding-window layers, as transformers 5 lays them out (`layer_types`)."""
    window = raw.get("sliding_window") if raw.get("use_sliding_window") else None
    types = raw.get("layer_types")
    if types is None:
        first = raw.get("max_window_layers", n)
        types = ["sliding_attention" if window is not None and i >= first else "full_attention"
                 for i in range(n)]
    if len(types) != n or set(types) - {"full_attention", "sliding_attention"}:
        raise ValueError(f"{where}: layer_types {types} not understood")
    if "sliding_attention" in types and not window:
        raise ValueError(f"{where}: sliding_attention layers without a sliding_window")
    return tuple(int(window) if t == "sliding_attention" else None for t in types)
