"""Teacher backends behind one interface (base.Teacher).

    get_teacher("analytic", **AnalyticParams fields)       offline, deterministic (default)
    get_teacher("openai", base_url=..., model=..., ...)     any OpenAI-compatible endpoint
    get_teacher("local", generate=fn, model_id="...")       the project's own Flax LM

The backends are light (the standard library and this package's text modules); the
local one calls a generate function it is given, so no LM is imported here.
Command lines pass options as `--option KEY=VALUE` (cotdrive_jax.config_loader.option:
`false` is False, numbers and literals parse, JSON objects too, else the text).
"""

from __future__ import annotations

from typing import Any

from cotdrive_jax.text.teachers.analytic import make_analytic_teacher
from cotdrive_jax.text.teachers.base import ChatTeacher, Teacher
from cotdrive_jax.text.teachers.local import make_local_teacher
from cotdrive_jax.text.teachers.openai_chat import make_openai_teacher

TEACHERS = ("analytic", "openai", "local")


def get_teacher(name: str, **options: Any) -> Teacher:
    if name == "analytic":
        return make_analytic_teacher(**options)
    if name == "openai":
        return make_openai_teacher(**options)
    if name == "local":
        return make_local_teacher(**options)
    raise ValueError(f"unknown teacher {name!r}; choose one of {list(TEACHERS)}")


__all__ = ["TEACHERS", "ChatTeacher", "Teacher", "get_teacher"]
