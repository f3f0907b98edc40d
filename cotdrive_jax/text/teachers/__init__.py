"""Teacher backends behind one interface (base.Teacher).

    get_teacher("analytic", **AnalyticParams fields)       offline, deterministic (default)
    get_teacher("openai", base_url=..., model=..., ...)     any OpenAI-compatible endpoint
    get_teacher("local", generate=fn, model_id="...")       the project's own Flax LM

Backends are imported on first use, so importing this package pulls in none of them.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from cotdrive_jax.text.teachers.base import ChatTeacher, Teacher

TEACHERS = ("analytic", "openai", "local")


def get_teacher(name: str, **options: Any) -> Teacher:
    if name == "analytic":
        from cotdrive_jax.text.teachers.analytic import make_analytic_teacher

        return make_analytic_teacher(**options)
    if name == "openai":
        from cotdrive_jax.text.teachers.openai_chat import make_openai_teacher

        return make_openai_teacher(**options)
    if name == "local":
        from cotdrive_jax.text.teachers.local import make_local_teacher

        return make_local_teacher(**options)
    raise ValueError(f"unknown teacher {name!r}; choose one of {list(TEACHERS)}")


def parse_options(pairs: Sequence[str]) -> dict[str, Any]:
    """`--option KEY=VALUE` pairs -> keyword options; values parse as JSON where they can."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"--option expects KEY=VALUE, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


__all__ = ["TEACHERS", "ChatTeacher", "Teacher", "get_teacher", "parse_options"]
