"""One config loader and one KEY=VALUE grammar for every command line.

A config is a Python file defining `get_config(arg=None) -> ml_collections.ConfigDict`
(and optionally `sweep(add)`). A spec names one and the text after its colon is `arg`:

    configs/highd.py:tiny        a file (the repo's configs/ holds the packaged ones)
    highd:tiny                   a packaged config by name (cotdrive_jax/configs/highd.py)
    /any/where/my_config.py      any file of that shape

A path `configs/NAME.py` that is not on disk (an installed package, another working
directory) is the packaged config NAME. Overrides are `KEY=VALUE` with a dotted KEY:

    --set train.epochs=2 --set model.use_language=false --set data.buckets=(256,512)
    --config.train.epochs=2      ml_collections' flag syntax, the same override

VALUE is typed by the field it replaces: bool fields take true/false/yes/no/on/off/1/0,
int/float/str fields their type, tuple/list fields a Python literal, an unset placeholder
field its declared type (or none). An unknown KEY is an error naming the nearest key.
Options without a typed default (reader and teacher `--option KEY=VALUE`) are guessed
by `parse_value`: true/false, none/null, Python literals (2.5, (1, 2), 'x'), JSON
({"a": true}), else the text itself. The config args after the colon (`tiny,epochs=3`)
use the same value grammar (`parse_arg`).
"""

from __future__ import annotations

import argparse
import ast
import difflib
import importlib.util
import json
from collections.abc import Iterable, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import ml_collections

TRUE = ("true", "yes", "on", "1")
FALSE = ("false", "no", "off", "0")
NONE = ("none", "null")
_LITERALS = (bool, int, float, str, list, tuple, dict, type(None))


# ------------------------------------------------------------------------------- values
def parse_value(text: str) -> Any:
    """An untyped option value: true/false and none/null (any case), a Python literal,
    JSON, else the text itself. `"false"` is False, `"2.5"` 2.5, `"(1,2)"` (1, 2)."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low in NONE:
        return None
    try:
        value = ast.literal_eval(text.strip())
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        try:
            value = json.loads(text)
        except (json.JSONDecodeError, RecursionError):
            return text
    return value if isinstance(value, _LITERALS) else text


_SAMPLE = {bool: False, int: 0, float: 0.0, str: "", tuple: (), list: []}


def convert(key: str, text: str, default: Any, kind: type | None = None) -> Any:
    """`text` typed as `default` (the field's value now; `kind`: a placeholder's type).

    Raises ValueError naming `key` when the text is not of that type."""
    if isinstance(default, ml_collections.ConfigDict | dict):
        raise ValueError(f"{key} is a group of fields ({', '.join(sorted(default))}); set "
                         f"them one by one ({key}.FIELD=VALUE)")
    if default is None:
        if text.strip().lower() in NONE:
            return None
        if kind in _SAMPLE:
            return convert(key, text, _SAMPLE[kind])
        return parse_value(text)
    want = type(default)
    bad = ValueError(f"{key} takes a value of type {want.__name__}"
                     f"{' (true/false)' if want is bool else ''}, not {text!r}")
    if isinstance(default, bool):
        low = text.strip().lower()
        if low in TRUE or low in FALSE:
            return low in TRUE
        raise bad
    if isinstance(default, int):
        try:
            return int(text.strip())
        except ValueError:
            raise bad from None
    if isinstance(default, float):
        try:
            return float(text.strip())
        except ValueError:
            raise bad from None
    if isinstance(default, str):
        return text
    if isinstance(default, tuple | list):
        value = parse_value(text)
        if not isinstance(value, tuple | list):
            raise ValueError(f"{key} takes a {want.__name__} (a Python literal such as "
                             f"(1, 2) or ['a', 'b']), not {text!r}")
        return want(value)
    return parse_value(text)


def split_pair(item: str, what: str = "--set") -> tuple[str, str]:
    """`"a.b=1"` -> ("a.b", "1"); ValueError without `=` or a key."""
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"{what} {item!r}: expected KEY=VALUE")
    return key.strip(), value


def option(item: str) -> tuple[str, Any]:
    """argparse `type=` of a repeatable `--option KEY=VALUE` (reader and teacher options):
    (KEY, parse_value(VALUE)); `dict(args.option)` gives the options."""
    try:
        key, value = split_pair(item, "--option")
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return key, parse_value(value)


def parse_options(pairs: Iterable[str], what: str = "--option") -> dict[str, Any]:
    """`["a=1", "b=false"]` -> {"a": 1, "b": False} (values by `parse_value`)."""
    out: dict[str, Any] = {}
    for item in pairs:
        key, value = split_pair(item, what)
        out[key] = parse_value(value)
    return out


# ---------------------------------------------------------------------------- overrides
def _keys(node, prefix: str = "") -> list[str]:
    out = []
    for k, v in node.items():
        out.append(prefix + k)
        if isinstance(v, ml_collections.ConfigDict):
            out += _keys(v, f"{prefix}{k}.")
    return out


def nearest(key: str, known: Sequence[str], cutoff: float = 0.6) -> str:
    """"; did you mean 'x'?" for the closest of `known` ("" when none is close)."""
    match = difflib.get_close_matches(key, list(known), n=1, cutoff=cutoff)
    return f"; did you mean {match[0]!r}?" if match else ""


def _nearest_key(config, parts: list[str], depth: int, node) -> str:
    """The hint for `parts` whose `parts[depth]` is not in `node`: a sibling of that
    name (`train.epoch` -> train.epochs, `trian.lr` -> train.lr), else a field of that
    name elsewhere (`epochs` -> train.epochs), else the closest dotted key."""
    prefix, rest = parts[:depth], parts[depth + 1:]
    sibling = difflib.get_close_matches(parts[depth], list(node), n=1, cutoff=0.6)
    if sibling:
        return f"; did you mean {'.'.join(prefix + sibling + rest)!r}?"
    keys = _keys(config)
    if not rest:
        leaves = [k for k in keys if k.rsplit(".", 1)[-1] == parts[depth]]
        if leaves:
            return f"; did you mean {leaves[0]!r}?"
    hint = nearest(".".join(parts), keys, cutoff=0.8)
    return hint or (f"; the fields of {'.'.join(prefix) or 'the config'}: "
                    f"{', '.join(sorted(node))}")


def apply_override(config: ml_collections.ConfigDict, item: str, what: str = "--set"
                   ) -> None:
    """Set `"train.epochs=2"` in `config`, typed by the field (module docstring)."""
    key, text = split_pair(item, what)
    *path, leaf = key.split(".")
    node = config
    for depth, part in enumerate(path + [leaf]):
        if not isinstance(node, ml_collections.ConfigDict):
            raise ValueError(f"{what} {item!r}: {'.'.join(path[:depth])} is a value, not a "
                             f"group of fields")
        if part not in node:
            raise ValueError(f"{what} {item!r}: the config has no field {key!r}"
                             f"{_nearest_key(config, path + [leaf], depth, node)}")
        if depth < len(path):
            node = node[part]
    old = node[leaf]
    kind = None
    if old is None:  # an unset placeholder(int) knows its type; a plain None does not
        try:
            kind = node.get_ref(leaf).get_type()
        except ValueError:
            kind = None
    try:
        node[leaf] = convert(key, text, old, kind)
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        raise ValueError(f"{what} {item!r}: {e}") from None


def apply_overrides(config: ml_collections.ConfigDict, items: Iterable[str],
                    what: str = "--set") -> ml_collections.ConfigDict:
    for item in items:
        apply_override(config, item, what)
    return config


def parse_arg(arg: str | None, *, lazy: bool = False, **spec) -> ml_collections.ConfigDict:
    """A config's colon arg: `"tiny,ensemble=3x3"` -> ConfigDict(tiny=True, ensemble="3x3",
    ...). `spec` gives every known key with a default that types its value (`convert`);
    a bare word is `word=True` (bool keys only). An unknown key is an error naming the
    nearest known one unless `lazy`, in which case its value is `parse_value`'s guess."""
    res = ml_collections.ConfigDict(dict(spec))
    for part in (arg or "").split(","):
        part = part.strip()
        if not part:
            continue
        key, eq, value = part.partition("=")
        key = key.strip()
        if key not in spec:
            if not lazy:
                raise ValueError(f"config arg {key!r} unknown{nearest(key, list(spec))} "
                                 f"known: {sorted(spec)}")
            res[key] = parse_value(value) if eq else True
        elif not eq:
            if not isinstance(spec[key], bool):
                raise ValueError(f"config arg {key!r} needs a value ({key}=...)")
            res[key] = True
        else:
            try:
                res[key] = convert(key, value.strip(), spec[key])
            except ValueError as e:
                raise ValueError(f"config arg {part!r}: {e}") from None
    return res


# ------------------------------------------------------------------------------ loading
def configs_dir() -> Path:
    """The packaged configs (cotdrive_jax/configs/; the repo's configs/ points there)."""
    return Path(str(resources.files("cotdrive_jax") / "configs"))


def config_names() -> list[str]:
    return sorted(p.stem for p in configs_dir().glob("*.py")
                  if not p.stem.startswith("_") and p.stem != "common")


def resolve_config(path: str | Path) -> Path:
    """The config file a spec's path part names: a file on disk, else a packaged config
    by name (`highd`, `highd.py`, or `configs/highd.py` when no such file is here)."""
    p = Path(path)
    if p.is_file():
        return p
    text = str(path)
    packaged = configs_dir() / (p.name if p.suffix == ".py" else f"{p.name}.py")
    if p.parent.name in ("", "configs") and (p.suffix in ("", ".py")) and packaged.is_file() \
            and p.stem in config_names():
        return packaged
    names = config_names()
    raise FileNotFoundError(f"config {text}: no such file, nor a packaged config of that "
                            f"name{nearest(p.stem, names)} (packaged: {', '.join(names)})")


def split_spec(spec: str | Path) -> tuple[str, str | None]:
    """`"configs/highd.py:tiny"` -> ("configs/highd.py", "tiny")."""
    path, _, arg = str(spec).partition(":")
    return path, (arg or None)


def load_config_module(path: str | Path):
    """The config file (or packaged name) as a module, executed from its path."""
    file = resolve_config(path)
    spec = importlib.util.spec_from_file_location(f"cotdrive_config_{file.stem}", file)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not callable(getattr(module, "get_config", None)):
        raise ValueError(f"{file}: a config file must define get_config(arg)")
    return module


def load_config(spec: str | Path, overrides: Iterable[str] = (), *, what: str = "--set"
                ) -> ml_collections.ConfigDict:
    """`"configs/highd.py:tiny,ensemble=3x3"` (or `"highd:tiny"`) -> that file's
    get_config("tiny,ensemble=3x3"), with `overrides` ("KEY=VALUE") applied."""
    path, arg = split_spec(spec)
    config = load_config_module(path).get_config(arg)
    return apply_overrides(config, overrides, what)


def absolute_spec(spec: str) -> str:
    """The spec with its file resolved to an absolute path (for a child process that runs
    in another directory); a packaged name stays a name."""
    path, arg = split_spec(spec)
    file = resolve_config(path)
    if file.parent == configs_dir() and not Path(path).is_file():
        return spec
    return str(file.resolve()) + (f":{arg}" if arg else "")


# ------------------------------------------------------------------------ command lines
def add_config_flags(parser: argparse.ArgumentParser, *, flag: str = "--config",
                     set_flag: str = "--set", default: str | None = None,
                     what: str = "config") -> None:
    """`--config FILE[:ARG]|NAME[:ARG]` and a repeatable `--set KEY=VALUE`."""
    parser.add_argument(flag, required=default is None, default=default,
                        metavar="FILE[:ARG]",
                        help=f"{what}: a config file or a packaged config's name "
                             f"({', '.join(config_names())}), then :ARG"
                             + (f" (default {default})" if default else ""))
    parser.add_argument(set_flag, action="append", default=[], metavar="KEY=VALUE",
                        help=f"{what} override, typed by the field, e.g. "
                             f"{set_flag} train.epochs=2 (repeatable; also "
                             f"{flag}.KEY=VALUE)")


def dotted_flags(argv: Sequence[str], flag: str = "--config", set_flag: str = "--set"
                 ) -> list[str]:
    """ml_collections' `--config.KEY=VALUE` / `--config.KEY VALUE` as `--set KEY=VALUE`."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a.startswith(flag + "."):
            key, eq, value = a[len(flag) + 1:].partition("=")
            if not eq:
                value = next(it, None)
                if value is None:
                    raise SystemExit(f"{a}: expected {a}=VALUE")
            out += [set_flag, f"{key}={value}"]
        else:
            out.append(a)
    return out
