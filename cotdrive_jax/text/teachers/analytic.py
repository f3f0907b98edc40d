"""The analytic teacher: a deterministic reasoner that answers the four-step dialogue.

    teacher = get_teacher("analytic", lane_cue_mps=0.6, map=WINDOWS_DIR)
    result = teacher.annotate(facts, cot=True)      # a dialogue.DialogueResult

It reads only `SceneFacts` (history), reasons about the scene (analytic_reasoning.py:
car following and lane choice in analytic_lanes.py, risk, the maneuver and future
coordinates) and answers each step with numbers and the rule that produced them
(analytic_answers.py), so its annotations are a real, checkable description of the
scene. Same facts -> byte-identical answers. Its parameters (analytic_params.py) were
fitted on real traffic (text/calibrate.py); agreement.py measures the test splits. With
map facts (option map=DIR, text/map_facts.py) it also knows the lanelet network.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Iterator, Sequence
from pathlib import Path

from cotdrive_jax.text.dialogue import DIRECT, STEPS, DialogueResult, prompts, run_dialogue
from cotdrive_jax.text.fact_types import SceneFacts
from cotdrive_jax.text.map_facts import (
    MapFacts,
    load_map_index,
    map_disabled,
    windows_have_map,
)
from cotdrive_jax.text.teachers.analytic_answers import answers
from cotdrive_jax.text.teachers.analytic_params import (
    AnalyticParams,
    load_params,
    params_from_dict,
)
from cotdrive_jax.text.teachers.analytic_reasoning import reason, reason_direct

# calibrate.py reaches AnalyticParams, params_from_dict, load_map_index and reason through
# this module (`analytic.X`).
__all__ = ["VERSION", "AnalyticParams", "AnalyticTeacher", "load_map_index",
           "make_analytic_teacher", "params_from_dict", "reason", "with_default_map"]

VERSION = "6"  # bump when the reasoning or its wording changes (part of teacher.version)


class _Scripted:
    """A ChatBackend that replies to user turn k with the k-th prepared answer."""

    def __init__(self, name: str, version: str, replies: dict[str, str], cot: bool):
        self.name, self.version = name, version
        self._order = [replies[s] for s in (STEPS if cot else (DIRECT,))]

    def chat(self, messages, *, validate=None) -> str:
        k = sum(m["role"] == "user" for m in messages) - 1
        answer = self._order[k]
        if validate is not None:
            validate(answer)  # a template drift is a bug here: fail loudly, never re-ask
        return answer


class AnalyticTeacher:
    """Teacher protocol: deterministic, offline, fast; `params` tune the reasoner."""

    name = "analytic"

    def __init__(self, params: AnalyticParams | None = None, *, map_dir=None):
        self.params = params or AnalyticParams()
        self.map_index = load_map_index(map_dir) if map_dir else None
        # The parameters are part of the version: other options, other annotations.
        digest = hashlib.sha256(repr(dataclasses.asdict(self.params)).encode()).hexdigest()
        self.version = (f"analytic-{VERSION}+{prompts().version}+params:{digest[:8]}"
                        + ("+map" if self.map_index else ""))

    def road_map(self, facts: SceneFacts) -> MapFacts | None:
        return self.map_index.for_facts(facts) if self.map_index else None

    def annotate(self, facts: SceneFacts, *, cot: bool = True) -> DialogueResult:
        r = (reason(facts, self.params, self.road_map(facts)) if cot
             else reason_direct(facts, self.params))
        backend = _Scripted(self.name, self.version, answers(facts, r, self.params), cot)
        return run_dialogue(backend, facts, cot=cot)

    def annotate_many(self, facts: Sequence[SceneFacts], *, cot: bool = True
                      ) -> Iterator[tuple[int, DialogueResult]]:
        # CPU-bound pure Python: threads would only contend for the GIL; in input order.
        for i, f in enumerate(facts):
            yield i, self.annotate(f, cot=cot)


def make_analytic_teacher(**options) -> AnalyticTeacher:
    """get_teacher("analytic", **options): options are AnalyticParams fields, plus
    `params=FILE` (a calibration JSON, applied first; fields given beside it win) and
    `map=DIR` (the prepared windows folder: map facts from its lanelet networks;
    absent / False (also the string "False"): the history-only teacher). build_dataset
    and agreement add `map=` their --windows folder by default (`with_default_map`)."""
    params_file = options.pop("params", None)
    map_dir = options.pop("map", None)
    fields = load_params(params_file) if params_file else {}
    fields.update(options)
    return AnalyticTeacher(params_from_dict(fields),
                           map_dir=None if map_disabled(map_dir) else map_dir)


def with_default_map(teacher_name: str, options: dict, windows) -> dict:
    """The analytic teacher's options with `map=<windows>` added where none is given and
    the windows came from a source with a lanelet network (CommonRoad; meta.json
    `source`): map context on by default where there is a map. `map=False` keeps the
    history-only teacher; other teachers and map-less sources (highD, SUMO, NGSIM csv,
    ApolloScape) are left as they are."""
    if teacher_name != "analytic" or "map" in options or not windows_have_map(windows):
        return dict(options)
    return {**options, "map": str(Path(windows).resolve())}
