"""Hugging Face BERT / DistilBERT folders -> the parameters of our Flax encoder.

A folder holds `config.json` and either `model.safetensors` or a sharded
`model.safetensors.index.json`. Every source key is mapped by an explicit key table
(`key_table`): each rule names our parameter, the source keys it is built from, the
shapes config.json implies for them, and the transform. Loading asserts that every
source key was used (except the ones listed in IGNORED, which the encoder does not
need) and that every shape matches, so a checkpoint of another layout fails loudly
instead of loading half its weights.

Our parameter layout is the same for both families (DistilBERT is BERT without token
types and with other names): `embeddings.{word,position,token_type}.embedding`,
`embeddings.norm.{scale,bias}` and per layer i `layers.i.{qkv,attn_out,ffn_in,ffn_out}.
{kernel,bias}` and `layers.i.{attn_norm,ffn_norm}.{scale,bias}`. Kernels are (in, out):
the transpose of torch's (out, in). Query, key and value are fused into one (H, 3H)
kernel so each layer does one projection matmul instead of three.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors import safe_open

SUPPORTED_ACTS = ("gelu", "gelu_new", "gelu_pytorch_tanh", "relu")

# Source keys the encoder does not need, matched after the model prefix is removed
# (heads live outside the prefix, so they are matched on the full key too).
IGNORED = (
    (r"pooler\.", "BERT pooler (tanh layer over [CLS]); we pool over tokens"),
    (r"embeddings\.position_ids$", "buffer holding arange(max_positions), not a weight"),
    (r"embeddings\.token_type_ids$", "buffer of zeros, not a weight"),
    (r"cls\.", "BERT pre-training heads (masked LM, next sentence)"),
    (r"vocab_(transform|layer_norm|projector)\.", "DistilBERT masked-LM head"),
    (r"(pre_)?classifier\.", "sequence/token classification head"),
    (r"qa_outputs\.", "question-answering head"),
)
_IGNORED_RE = re.compile("|".join(f"(?:{p})" for p, _ in IGNORED))

# Old TF-converted checkpoints name LayerNorm parameters gamma/beta.
_ALIASES = {".weight": (".weight", ".gamma"), ".bias": (".bias", ".beta")}


@dataclass(frozen=True)
class EncoderConfig:
    """What the Flax encoder needs from config.json, in one vocabulary for both families."""

    model_type: str  # "bert" or "distilbert"
    vocab_size: int
    hidden_size: int
    num_layers: int
    num_heads: int
    intermediate_size: int
    max_positions: int
    type_vocab_size: int  # 0: no token-type embedding (DistilBERT)
    layer_norm_eps: float
    hidden_act: str
    pad_token_id: int

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads


def read_config_json(folder: str | Path, what: str = "model") -> tuple[Path, dict]:
    """(path, parsed `<folder>/config.json`) of an HF folder; errors name the file."""
    path = Path(folder) / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no config.json; {'an' if what[0] in 'aeiou' else 'a'} "
                                f"{what} folder needs config.json and model.safetensors (or "
                                f"model.safetensors.index.json)")
    try:
        return path, json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e


def read_config(folder: str | Path) -> EncoderConfig:
    """Parse `<folder>/config.json`; raise naming the file and field on anything unsupported."""
    path, raw = read_config_json(folder, "encoder")

    def need(key: str):
        if key not in raw:
            raise ValueError(f"{path}: field {key!r} missing")
        return raw[key]

    kind = raw.get("model_type")
    if kind == "bert":
        pet = raw.get("position_embedding_type", "absolute")
        if pet != "absolute":
            raise ValueError(f"{path}: position_embedding_type={pet!r}; only 'absolute' is "
                             f"supported")
        cfg = EncoderConfig(
            model_type="bert", vocab_size=need("vocab_size"), hidden_size=need("hidden_size"),
            num_layers=need("num_hidden_layers"), num_heads=need("num_attention_heads"),
            intermediate_size=need("intermediate_size"),
            max_positions=need("max_position_embeddings"),
            type_vocab_size=raw.get("type_vocab_size", 2),
            layer_norm_eps=float(raw.get("layer_norm_eps", 1e-12)),
            hidden_act=raw.get("hidden_act", "gelu"), pad_token_id=raw.get("pad_token_id") or 0)
    elif kind == "distilbert":
        cfg = EncoderConfig(
            model_type="distilbert", vocab_size=need("vocab_size"), hidden_size=need("dim"),
            num_layers=need("n_layers"), num_heads=need("n_heads"),
            intermediate_size=need("hidden_dim"), max_positions=need("max_position_embeddings"),
            type_vocab_size=0,
            layer_norm_eps=1e-12,  # hard-coded in transformers' DistilBERT, not in config
            hidden_act=raw.get("activation", "gelu"), pad_token_id=raw.get("pad_token_id") or 0)
    else:
        raise ValueError(f"{path}: model_type={kind!r} is not supported; the text encoder "
                         f"loads 'bert' (BERT, MiniLM) and 'distilbert' folders")
    if cfg.hidden_act not in SUPPORTED_ACTS:
        raise ValueError(f"{path}: activation {cfg.hidden_act!r} not supported "
                         f"(supported: {', '.join(SUPPORTED_ACTS)})")
    if cfg.hidden_size % cfg.num_heads:
        raise ValueError(f"{path}: hidden size {cfg.hidden_size} is not a multiple of the "
                         f"{cfg.num_heads} attention heads")
    return cfg


@dataclass(frozen=True)
class Rule:
    """One parameter of ours, built from `sources` (keys without the model prefix)."""

    target: str
    sources: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]  # expected shape of each source, from config.json
    transform: str  # "copy" | "linear" (transpose) | "fused_linear" (transpose + concat)


def key_table(cfg: EncoderConfig) -> list[Rule]:
    """Every parameter of the encoder and where it comes from in a HF checkpoint."""
    h, inter = cfg.hidden_size, cfg.intermediate_size
    rules: list[Rule] = []

    def add(target, sources, shapes, transform="copy"):
        rules.append(Rule(target, tuple(sources), tuple(shapes), transform))

    def linear(target, src, n_in, n_out):
        add(f"{target}.kernel", [f"{src}.weight"], [(n_out, n_in)], "linear")
        add(f"{target}.bias", [f"{src}.bias"], [(n_out,)])

    def norm(target, src):
        add(f"{target}.scale", [f"{src}.weight"], [(h,)])
        add(f"{target}.bias", [f"{src}.bias"], [(h,)])

    add("embeddings.word.embedding", ["embeddings.word_embeddings.weight"],
        [(cfg.vocab_size, h)])
    add("embeddings.position.embedding", ["embeddings.position_embeddings.weight"],
        [(cfg.max_positions, h)])
    if cfg.type_vocab_size:
        add("embeddings.token_type.embedding", ["embeddings.token_type_embeddings.weight"],
            [(cfg.type_vocab_size, h)])
    norm("embeddings.norm", "embeddings.LayerNorm")

    for i in range(cfg.num_layers):
        ours = f"layers.{i}"
        if cfg.model_type == "bert":
            src = f"encoder.layer.{i}"
            qkv = [f"{src}.attention.self.{n}" for n in ("query", "key", "value")]
            names = dict(attn_out=f"{src}.attention.output.dense",
                         attn_norm=f"{src}.attention.output.LayerNorm",
                         ffn_in=f"{src}.intermediate.dense", ffn_out=f"{src}.output.dense",
                         ffn_norm=f"{src}.output.LayerNorm")
        else:
            src = f"transformer.layer.{i}"
            qkv = [f"{src}.attention.{n}" for n in ("q_lin", "k_lin", "v_lin")]
            names = dict(attn_out=f"{src}.attention.out_lin", attn_norm=f"{src}.sa_layer_norm",
                         ffn_in=f"{src}.ffn.lin1", ffn_out=f"{src}.ffn.lin2",
                         ffn_norm=f"{src}.output_layer_norm")
        add(f"{ours}.qkv.kernel", [f"{s}.weight" for s in qkv], [(h, h)] * 3, "fused_linear")
        add(f"{ours}.qkv.bias", [f"{s}.bias" for s in qkv], [(h,)] * 3, "fused_linear")
        linear(f"{ours}.attn_out", names["attn_out"], h, h)
        norm(f"{ours}.attn_norm", names["attn_norm"])
        linear(f"{ours}.ffn_in", names["ffn_in"], h, inter)
        linear(f"{ours}.ffn_out", names["ffn_out"], inter, h)
        norm(f"{ours}.ffn_norm", names["ffn_norm"])
    return rules


class SafetensorsFolder:
    """The tensors of a folder's safetensors file(s), by key, read on demand."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        single = self.folder / "model.safetensors"
        index = self.folder / "model.safetensors.index.json"
        if single.is_file():
            files = {single.name: None}
        elif index.is_file():
            try:
                weight_map = json.loads(index.read_text())["weight_map"]
            except (json.JSONDecodeError, KeyError) as e:
                raise ValueError(f"{index}: not a safetensors index (needs 'weight_map')") from e
            files = dict.fromkeys(sorted(set(weight_map.values())))
        else:
            raise FileNotFoundError(f"{self.folder}: neither model.safetensors nor "
                                    f"model.safetensors.index.json found (only safetensors "
                                    f"weights are read)")
        self.file_of: dict[str, Path] = {}
        self._handles = {}
        for name in files:
            path = self.folder / name
            if not path.is_file():
                raise FileNotFoundError(f"{index}: lists shard {name}, which is missing")
            handle = safe_open(str(path), framework="np")
            self._handles[path] = handle
            for key in handle.keys():
                if key in self.file_of:
                    raise ValueError(f"{path}: key {key!r} also in {self.file_of[key]}")
                self.file_of[key] = path

    @property
    def where(self) -> str:
        return str(self.folder)

    def keys(self) -> Iterable[str]:
        return self.file_of.keys()

    def file(self, key: str) -> str:
        return str(self.file_of[key])

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self._handles[self.file_of[key]].get_slice(key).get_shape())

    def get(self, key: str) -> np.ndarray:
        # bf16/fp16 checkpoints are widened: the encoder keeps float32 masters.
        return np.asarray(self._handles[self.file_of[key]].get_tensor(key), dtype=np.float32)


def _detect_prefix(src: SafetensorsFolder, cfg: EncoderConfig) -> str:
    for prefix in ("", f"{cfg.model_type}."):
        if f"{prefix}embeddings.word_embeddings.weight" in src.file_of:
            return prefix
    sample = sorted(src.keys())[:5]
    raise KeyError(f"{src.folder}: no 'embeddings.word_embeddings.weight' (with or "
                   f"without the '{cfg.model_type}.' prefix) for model_type "
                   f"{cfg.model_type!r}; keys start like {sample}")


def _resolve(src: SafetensorsFolder, key: str) -> str | None:
    stem, dot, last = key.rpartition(".")
    for alt in _ALIASES.get(f"{dot}{last}", (f"{dot}{last}",)):
        if f"{stem}{alt}" in src.file_of:
            return f"{stem}{alt}"
    return None


def apply_transform(kind: str, parts: list[np.ndarray]) -> np.ndarray:
    """Our parameter from its source tensors by a Rule's transform."""
    if kind == "copy":
        return parts[0]
    if kind == "linear":
        return np.ascontiguousarray(parts[0].T)
    if kind == "fused_linear":  # e.g. q, k, v side by side along the output axis
        return np.ascontiguousarray(np.concatenate([p.T if p.ndim == 2 else p for p in parts],
                                                   axis=-1))
    raise ValueError(f"unknown transform {kind!r}")


def params_from_table(src, rules: Iterable[Rule], *, table: str,
                      ignored: Callable[[str], bool],
                      resolve: Callable[[str], str | None] | None = None,
                      key_error: type[Exception] = KeyError,
                      shape_error: type[Exception] = ValueError, missing_hint: str = "",
                      shape_hint: str = "") -> dict[str, np.ndarray]:
    """{our parameter path: float32 array} of the source tensors, by a key table.

    `src` has keys(), shape(key), get(key), file(key) (the file holding key) and `where`
    (its folder, or a name). `resolve` maps a rule's source key to the stored one (None:
    absent; default: the key itself). Every rule's keys must be there with the shapes the
    rule gives, and every stored key must be used by a rule unless `ignored(key)`, so a
    checkpoint of another layout fails loudly instead of loading half its weights. A
    missing or unused key raises `key_error` naming the folder and key (the `table` key
    table and its files for unused keys), a wrong shape `shape_error` naming file and key.
    """
    present = set(src.keys())
    if resolve is None:
        def resolve(key):
            return key if key in present else None
    used: set[str] = set()
    params: dict[str, np.ndarray] = {}
    for rule in rules:
        parts = []
        for name, shape in zip(rule.sources, rule.shapes, strict=True):
            key = resolve(name)
            if key is None:
                raise key_error(f"{src.where}: weight {name!r} (for our {rule.target}) not "
                                f"found{missing_hint}")
            got = tuple(src.shape(key))
            if got != tuple(shape):
                raise shape_error(f"{src.file(key)}: key {key!r} has shape {got}, but "
                                  f"config.json implies {tuple(shape)}{shape_hint}")
            used.add(key)
            parts.append(src.get(key))
        params[rule.target] = apply_transform(rule.transform, parts)
    unused = sorted(k for k in present - used if not ignored(k))
    if unused:
        files = sorted({Path(src.file(k)).name for k in unused})
        raise key_error(f"{src.where}: {len(unused)} source key(s) not used by the {table} "
                        f"key table (in {files}): {unused[:8]}; a layout this table does not "
                        f"know would load wrongly, so it is refused")
    return params


def load_params(folder: str | Path) -> tuple[EncoderConfig, dict[str, np.ndarray]]:
    """Read a HF folder into (config, {our parameter path: float32 array}).

    Raises KeyError naming the folder and key for a missing or an unused source key, and
    ValueError naming the file and key for a shape that config.json does not imply.
    """
    cfg = read_config(folder)
    src = SafetensorsFolder(folder)
    prefix = _detect_prefix(src, cfg)

    def ignored(key: str) -> bool:
        return bool(_IGNORED_RE.match(key[len(prefix):] if key.startswith(prefix) else key))

    rules = [Rule(r.target, tuple(prefix + k for k in r.sources), r.shapes, r.transform)
             for r in key_table(cfg)]
    params = params_from_table(src, rules, table=cfg.model_type, ignored=ignored,
                               resolve=lambda key: _resolve(src, key),
                               missing_hint=" in the safetensors files")
    return cfg, params
