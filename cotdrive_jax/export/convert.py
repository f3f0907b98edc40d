"""JAX forecaster parameters -> the PyTorch twin's state_dict, by an explicit key table.

`key_table(module)` walks the TorchForecaster built from the same config and gives, for
every torch key, the JAX leaves it is made of and the transform:
- nn.Linear P: weight = P/kernel transposed ((in, out) -> (out, in)), bias = P/bias.
- nn.LayerNorm, MemberLayerNorm P: weight = P/scale, bias = P/bias.
- MemberLinear P (ensemble members' private layers): weight = P/kernel as is (K, in, out).
- nn.LSTM P: weight_ih_l0 = P/wx/kernel.T, weight_hh_l0 = P/wh/kernel.T,
  bias_ih_l0 = P/wx/bias, bias_hh_l0 = zeros (the JAX LSTM has one bias).
- Plain parameters (step_query, pos, time_w, time_b, mode_w): the same path, as is.
Special rules, where the twin vectorises differently from the JAX modules:
- maneuver.{tcn,attn}.inp (one nn.Linear for all K members): the K kernels (K, in, w)
  side by side -> weight (K*w, in).
- maneuver.tcn.convs.i (grouped Conv1d): conv_w/i (K, k, in, out) with the taps reversed
  (JAX tap j reads step t - j*d, torch tap i reads t - (k-1-i)*d) -> (K*out, in, k).
- maneuver.mslstm.lstms.m.s (one nn.LSTM per member and stride): row m of the member
  axis of maneuver/mslstm/lstms/s.
- decoder.lstm with several modes: weight_ih_l0 = [wx/kernel; mode_w].T (the mode
  one-hot is part of the torch LSTM's input).
`torch_state_dict` asserts that every JAX leaf is used exactly once (each member row once
for the per-member rules), that every torch key is produced, and that every shape
matches; errors name the keys.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from cotdrive_jax.dtypes import resolve_dtype
from cotdrive_jax.export import torch_ensemble as te
from cotdrive_jax.export import torch_layers as tl
from cotdrive_jax.export import torch_model as tm


@dataclass(frozen=True)
class Rule:
    torch_key: str
    sources: tuple[tuple[str, int | None], ...]  # (JAX key "a/b/c", member row or None)
    fn: Callable[..., np.ndarray]


def _same(a):
    return a


def _t(a):
    return a.T


def _zeros_like_bias(n: int):
    return lambda: np.zeros((n,), np.float32)


def _concat_members(a):
    """(K, in, w) -> (K*w, in): member q's outputs are rows q*w .. q*w + w - 1."""
    return np.transpose(a, (0, 2, 1)).reshape(-1, a.shape[1])


def _conv_members(w):
    """(K, k, in, out) JAX taps -> grouped Conv1d weight (K*out, in, k), taps reversed."""
    k, ks, cin, cout = w.shape
    return np.transpose(w[:, ::-1], (0, 3, 2, 1)).reshape(k * cout, cin, ks)


def _flat_bias(b):
    return b.reshape(-1)


def _lstm_rules(tkey: str, jkey: str, member: int | None, hidden: int,
                mode_w: str | None = None) -> list[Rule]:
    wx = ((f"{jkey}/wx/kernel", member),)
    if mode_w is not None:  # [W_x; W_mode]: the decoder's mode one-hot joins the input
        ih = Rule(f"{tkey}.weight_ih_l0", wx + ((mode_w, None),),
                  lambda a, m: np.concatenate([a, m], 0).T)
    else:
        ih = Rule(f"{tkey}.weight_ih_l0", wx, _t)
    return [ih,
            Rule(f"{tkey}.weight_hh_l0", ((f"{jkey}/wh/kernel", member),), _t),
            Rule(f"{tkey}.bias_ih_l0", ((f"{jkey}/wx/bias", member),), _same),
            Rule(f"{tkey}.bias_hh_l0", (), _zeros_like_bias(4 * hidden))]


def key_table(module: tm.TorchForecaster) -> list[Rule]:
    """One Rule per torch state_dict key of `module` (see the module docstring)."""
    rules: list[Rule] = []
    seen: set[str] = set()
    mods = dict(module.named_modules())
    for name, mod in mods.items():
        if not name:
            continue
        jax = name.replace(".", "/")
        parent = mods.get(name.rsplit(".", 1)[0]) if "." in name else module
        if isinstance(mod, nn.Linear) and isinstance(parent, te.TCNMembers | te.AttnMembers):
            rules += [Rule(f"{name}.weight", ((f"{jax}/kernel", None),), _concat_members),
                      Rule(f"{name}.bias", ((f"{jax}/bias", None),), _flat_bias)]
        elif isinstance(mod, nn.Linear):
            rules += [Rule(f"{name}.weight", ((f"{jax}/kernel", None),), _t),
                      Rule(f"{name}.bias", ((f"{jax}/bias", None),), _same)]
        elif isinstance(mod, nn.LayerNorm | tl.MemberLayerNorm):
            rules += [Rule(f"{name}.weight", ((f"{jax}/scale", None),), _same),
                      Rule(f"{name}.bias", ((f"{jax}/bias", None),), _same)]
        elif isinstance(mod, tl.MemberLinear):
            rules += [Rule(f"{name}.weight", ((f"{jax}/kernel", None),), _same),
                      Rule(f"{name}.bias", ((f"{jax}/bias", None),), _same)]
        elif isinstance(mod, nn.Conv1d):  # maneuver.tcn.convs.i
            base, i = jax.rsplit("/convs/", 1)
            rules += [Rule(f"{name}.weight", ((f"{base}/conv_w/{i}", None),), _conv_members),
                      Rule(f"{name}.bias", ((f"{base}/conv_b/{i}", None),), _flat_bias)]
        elif isinstance(mod, nn.LSTM) and isinstance(parent, nn.ModuleList) \
                and name.startswith("maneuver.mslstm.lstms."):
            member, scale = name.split(".")[-2:]
            rules += _lstm_rules(name, f"maneuver/mslstm/lstms/{scale}", int(member),
                                 mod.hidden_size)
        elif isinstance(mod, nn.LSTM):
            dec = name == "decoder.lstm" and module.decoder.multi
            rules += _lstm_rules(name, jax, None, mod.hidden_size,
                                 "decoder/mode_w" if dec else None)
        else:  # containers: only their own plain parameters
            for pname, _ in mod.named_parameters(recurse=False):
                rules.append(Rule(f"{name}.{pname}", ((f"{jax}/{pname}", None),), _same))
    for r in rules:
        if r.torch_key in seen:
            raise AssertionError(f"key table: {r.torch_key} has two rules")
        seen.add(r.torch_key)
    return rules


# --------------------------------------------------------------------------- JAX params
def flatten_params(params: Any) -> dict[str, np.ndarray]:
    """nnx.State / nested dict (nnx.to_pure_dict) / flat {"a/b": array} -> flat numpy."""
    if hasattr(params, "to_pure_dict"):  # nnx.State
        params = params.to_pure_dict()
    out: dict[str, np.ndarray] = {}

    def walk(node, prefix):
        if isinstance(node, Mapping):
            for k, v in node.items():
                walk(v, f"{prefix}/{k}" if prefix else str(k))
        elif isinstance(node, list | tuple):
            for i, v in enumerate(node):
                walk(v, f"{prefix}/{i}")
        else:
            value = getattr(node, "value", node)  # an nnx.Variable left in a dict
            out[prefix] = np.asarray(value, dtype=np.float32)

    walk(params, "")
    return out


def model_config_of(config):
    """The model ConfigDict of a full training config (config.model) or the model config."""
    cfg = config["model"] if "model" in config and "hidden" not in config else config
    if cfg.get("dtype") == "auto":  # a config built in Python, not a workdir's (resolved)
        cfg = {**tm.plain_config(cfg), "dtype": resolve_dtype("auto", what="export", backend="cpu")}
    return cfg


def torch_state_dict(params: Any, model_cfg) -> dict[str, torch.Tensor]:
    """The TorchForecaster(model_cfg) state_dict holding the JAX `params` (float32, CPU)."""
    model_cfg = model_config_of(model_cfg)
    flat = flatten_params(params)
    module = tm.TorchForecaster(model_cfg)  # (on the CPU: a first "meta" use imports for s)
    want = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    used: Counter = Counter()
    out: dict[str, torch.Tensor] = {}
    for rule in key_table(module):
        arrays = []
        for key, row in rule.sources:
            if key not in flat:
                raise KeyError(f"JAX params have no {key!r} (needed for torch "
                               f"{rule.torch_key}); the params do not belong to this model "
                               f"config (ensemble={model_cfg['ensemble']!r}, "
                               f"decoder={model_cfg['decoder']!r}, ...)")
            a = flat[key]
            if row is not None:
                if a.ndim == 0 or a.shape[0] <= row:
                    raise ValueError(f"JAX param {key!r} has shape {a.shape}: fewer members "
                                     f"than torch {rule.torch_key} (member {row}) needs; the "
                                     f"params are of another ensemble than "
                                     f"{model_cfg['ensemble']!r}")
                a = a[row]
            used[(key, row)] += 1
            arrays.append(a)
        shapes = [flat[k].shape for k, _ in rule.sources]
        try:
            value = np.asarray(rule.fn(*arrays), np.float32)
        except ValueError as e:
            raise ValueError(f"JAX params {[k for k, _ in rule.sources]} of shapes {shapes} "
                             f"do not convert to torch {rule.torch_key}: {e}") from e
        if rule.torch_key not in want:
            raise AssertionError(f"key table names {rule.torch_key}, not in the torch module")
        if value.shape != want[rule.torch_key]:
            raise ValueError(f"JAX params {[k for k, _ in rule.sources]} of shapes {shapes} "
                             f"give torch {rule.torch_key} shape {value.shape}; the module "
                             f"expects {want[rule.torch_key]}")
        out[rule.torch_key] = torch.from_numpy(np.array(value, np.float32, order="C"))
    _check_usage(flat, used)
    missing = sorted(set(want) - set(out))
    if missing:
        raise AssertionError(f"key table leaves torch keys unset: {missing}")
    return out


def _check_usage(flat: dict[str, np.ndarray], used: Counter) -> None:
    """Every leaf used exactly once: whole, or each of its member rows once."""
    unused, partly, twice = [], [], []
    for key, a in flat.items():
        whole = used.get((key, None), 0)
        rows = [used.get((key, r), 0) for r in range(a.shape[0])] if a.ndim else []
        if (whole == 1 and not any(rows)) or (whole == 0 and rows and min(rows) == 1
                                              and max(rows) == 1):
            continue
        if whole > 1 or max(rows, default=0) > 1 or (whole and any(rows)):
            twice.append(key)
        elif any(rows):
            partly.append(f"{key} (members {[r for r, n in enumerate(rows) if n]} of "
                          f"{len(rows)})")
        else:
            unused.append(key)
    if unused or partly:
        raise ValueError(f"JAX params the torch twin does not use (a model of another config?): "
                         f"{sorted(unused) + sorted(partly)}")
    if twice:
        raise AssertionError(f"key table uses JAX params more than once: {sorted(twice)}")


def build_torch_model(params: Any, config) -> tm.TorchForecaster:
    """TorchForecaster of `config` (a training config or its .model) holding `params`, in
    eval mode on the CPU."""
    model_cfg = model_config_of(config)
    module = tm.TorchForecaster(model_cfg)
    module.load_state_dict(torch_state_dict(params, model_cfg), strict=True)
    return module.eval()


def config_json(config) -> dict:
    """The model config as plain JSON types (tuples -> lists), for config.json."""
    cfg = tm.plain_config(model_config_of(config))
    return {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()}
