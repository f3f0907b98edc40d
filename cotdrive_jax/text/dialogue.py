"""The teacher's four-step dialogue (docs/design.md section 7): messages, running it, parsing.

Steps, in order (`STEPS`): background and statistics -> interaction analysis -> risk
assessment -> prediction. The templates live in `prompts/*.toml` (data, not code): each
step has a title, the fact blocks it shows (facts.describe), a question, its commonsense
knowledge, a worked example, and the headed sections its answer must have. Messages
accumulate (system, user 1, assistant 1, user 2, ...), so each step sees the answers
before it. The last step's answer ends in the final annotation, whose fixed layout is

    Scene: ...
    Interaction: ...
    Risk: <low|medium|high>; ...
    Maneuver: lateral=<keep|left|right>, longitudinal=<keep|decelerate|accelerate>
    Future: 1s (x, y); 2s (x, y); ...        (metres, target frame now)
    Summary: ...

`cot=False` is the single-turn variant (CoT ablation): one user turn asking for the
annotation directly, same layout. A step's answer is `[Name]` headings, each alone on its
line, followed by their content; `parse_step` / `parse_annotation` raise `SectionError`
naming the missing or garbled section, and backends use them (through `validate`) to
reject an answer and ask again.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import re
import string
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL
from cotdrive_jax.text.fact_types import SceneFacts
from cotdrive_jax.text.facts_text import describe

STEPS = ("background", "interaction", "risk", "prediction")
DIRECT = "direct"  # the single-turn (no-CoT) request's key in DialogueResult.answers
ANNOTATION_FIELDS = ("Scene", "Interaction", "Risk", "Maneuver", "Future", "Summary")
RISK_LEVELS = ("low", "medium", "high")
PROMPTS_DIR = Path(__file__).resolve().parent / "prompts"
_STEP_FILES = {**{s: f"{s}.toml" for s in STEPS}, DIRECT: "no_cot.toml"}

Message = dict  # {"role": "system" | "user" | "assistant", "content": str}


class SectionError(ValueError):
    """An answer lacks or garbles a section; `section` names it, `hint` says the layout."""

    def __init__(self, message: str, *, section: str | None = None, hint: str = ""):
        super().__init__(message)
        self.section = section
        self.hint = hint


@runtime_checkable
class ChatBackend(Protocol):
    """A chat model. `chat` answers the last user message of `messages`; given `validate`
    (which raises ValueError, e.g. SectionError, on a bad answer) it appends the rejected
    answer and a correction message (`correction_message`) and asks again, a bounded
    number of times, then raises."""

    name: str
    version: str

    def chat(self, messages: list[Message], *,
             validate: Callable[[str], object] | None = None) -> str: ...


@dataclasses.dataclass
class DialogueResult:
    messages: list[Message]  # the whole conversation, answers included
    answers: dict[str, str]  # step -> answer (STEPS, or {DIRECT: annotation} without CoT)
    annotation: str  # the final annotation (fixed layout)
    teacher: str
    version: str
    cot: bool


# --- templates ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class StepTemplate:
    step: str
    user: string.Template  # the whole user message; only the fact fields remain to fill
    sections: tuple[str, ...]  # the answer's headed sections ((): the bare annotation)
    knowledge: tuple[str, ...]
    example_answer: str
    format: str  # the sentence stating the answer layout (also used in corrections)


@dataclasses.dataclass(frozen=True)
class Prompts:
    system: str
    system_no_cot: str
    correction: string.Template
    layout: string.Template  # annotation layout; $future_layout
    student: string.Template
    steps: dict[str, StepTemplate]
    version: str


def _escape(text: str) -> str:
    return text.replace("$", "$$")


def _load_toml(name: str) -> dict:
    path = PROMPTS_DIR / name
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: prompt template missing") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: not valid TOML: {e}") from None


def _require(d: dict, keys: Sequence[str], name: str) -> None:
    missing = [k for k in keys if k not in d]
    if missing:
        raise ValueError(f"{PROMPTS_DIR / name}: missing keys {missing}")


@functools.cache
def prompts() -> Prompts:
    """The templates, loaded once; `version` is a hash of every prompt file."""
    common = _load_toml("common.toml")
    _require(common, ("system", "system_no_cot", "user", "format_sections",
                      "format_annotation", "correction", "annotation_layout", "student"),
             "common.toml")
    user = string.Template(common["user"])
    steps = {}
    for step, fname in _STEP_FILES.items():
        d = _load_toml(fname)
        _require(d, ("step", "title", "facts", "question", "knowledge", "example_facts",
                     "example_answer") + (("sections",) if step != DIRECT else ()), fname)
        if d["step"] != step:
            raise ValueError(f"{PROMPTS_DIR / fname}: step = {d['step']!r}, expected {step!r}")
        sections = tuple(d.get("sections", ()))
        if step == DIRECT:
            fmt = string.Template(common["format_annotation"]).substitute(
                fields=", ".join(ANNOTATION_FIELDS))
        else:
            fmt = string.Template(common["format_sections"]).substitute(
                sections=", ".join(f"[{s}]" for s in sections))
        knowledge = tuple(d["knowledge"])
        # Fill the static fields now (escaped, so their text is never read as fields);
        # the fact blocks and the layout stay as $fields for render time.
        text = user.safe_substitute(
            title=_escape(d["title"]), facts=d["facts"], question=d["question"],
            knowledge=_escape("\n".join(f"- {k}" for k in knowledge)),
            example_facts=_escape(d["example_facts"].strip()),
            example_answer=_escape(d["example_answer"].strip()), format=_escape(fmt))
        steps[step] = StepTemplate(step=step, user=string.Template(text), sections=sections,
                                   knowledge=knowledge,
                                   example_answer=d["example_answer"].strip(), format=fmt)
    digest = hashlib.sha256()
    for path in sorted(PROMPTS_DIR.glob("*.toml")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return Prompts(system=common["system"], system_no_cot=common["system_no_cot"],
                   correction=string.Template(common["correction"]),
                   layout=string.Template(common["annotation_layout"]),
                   student=string.Template(common["student"]), steps=steps,
                   version="sha256:" + digest.hexdigest()[:12])


def __getattr__(name: str):
    # PROMPT_VERSION is computed from the files on first use, not at import.
    if name == "PROMPT_VERSION":
        return prompts().version
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --- messages ----------------------------------------------------------------------------


def future_layout(horizons: Sequence[int]) -> str:
    return "; ".join(f"{h}s (x, y)" for h in horizons)


def annotation_layout(facts: SceneFacts) -> str:
    return prompts().layout.substitute(future_layout=future_layout(facts.horizons_s))


def _fields(facts: SceneFacts) -> dict[str, str]:
    return {**describe(facts), "layout": annotation_layout(facts)}


def system_message(*, cot: bool = True) -> Message:
    p = prompts()
    return {"role": "system", "content": p.system if cot else p.system_no_cot}


def step_message(step: str, facts: SceneFacts, *,
                 fields: dict[str, str] | None = None) -> Message:
    """The user message of `step` (one of STEPS, or DIRECT) for these facts."""
    spec = _step(step)
    return {"role": "user", "content": spec.user.substitute(fields or _fields(facts))}


def student_prompt(facts: SceneFacts) -> str:
    """The student's single-turn prompt: every fact block and the annotation layout."""
    f = _fields(facts)
    body = "\n".join((f["road"], f["target"], "Other road users (nearest first):",
                      f["agents"], "Gaps and relative speeds to the target:",
                      f["interactions"], "Time to collision and time headway:", f["safety"],
                      "The target's own history:", f["history"],
                      f"Predict its position at: {f['horizons']}."))
    return prompts().student.substitute(facts=body, layout=f["layout"])


def correction_message(error: Exception) -> Message:
    """The user message that sends a rejected answer back, naming what was wrong."""
    hint = getattr(error, "hint", "") or "Follow the requested layout exactly."
    return {"role": "user", "content": prompts().correction.substitute(error=str(error),
                                                                       format=hint)}


def ask_validated(send: Callable[[list[Message]], str], messages: Sequence[Message],
                  validate: Callable[[str], object] | None, *, max_attempts: int = 3) -> str:
    """`send(messages)` until `validate` accepts the answer (the ChatBackend contract):
    each rejected answer goes back with a correction message. Raises SectionError after
    `max_attempts` rejected answers (the last one's error chained)."""
    convo = list(messages)
    last: ValueError | None = None
    for _ in range(max(1, max_attempts)):
        answer = send(convo)
        if validate is None:
            return answer
        try:
            validate(answer)
            return answer
        except ValueError as e:
            last = e
            convo = convo + [{"role": "assistant", "content": answer}, correction_message(e)]
    raise SectionError(f"answer rejected {max_attempts} times; last: {last}",
                       section=getattr(last, "section", None),
                       hint=getattr(last, "hint", "")) from last


def validator(step: str, facts: SceneFacts | None = None) -> Callable[[str], dict]:
    """A `validate` callable for `step`'s answers (checks the Future horizons if facts)."""
    horizons = None if facts is None else tuple(facts.horizons_s)
    return functools.partial(_validate, step, horizons)


def _validate(step: str, horizons, text: str) -> dict:
    return parse_step(step, text, horizons=horizons)


def run_dialogue(backend: ChatBackend, facts: SceneFacts, *, cot: bool = True) -> DialogueResult:
    """Ask `backend` the four steps in order (or the single-turn request), each seeing the
    conversation so far; every answer is validated by the section parser."""
    fields = _fields(facts)
    messages: list[Message] = [system_message(cot=cot)]
    answers: dict[str, str] = {}
    for step in (STEPS if cot else (DIRECT,)):
        messages.append(step_message(step, facts, fields=fields))
        check = validator(step, facts)
        answer = backend.chat(list(messages), validate=check)
        check(answer)  # a backend that ignores `validate` still cannot pass garbage on
        messages.append({"role": "assistant", "content": answer})
        answers[step] = answer
    final = answers["prediction"] if cot else answers[DIRECT]
    return DialogueResult(messages=messages, answers=answers,
                          annotation=annotation_of(final, cot=cot), teacher=backend.name,
                          version=backend.version, cot=cot)


# --- parsing -----------------------------------------------------------------------------

_HEADING = re.compile(r"^[ \t]*[#*]*[ \t]*\[([^\]\n]+)\][ \t]*[*]*[ \t]*$", re.M)
_FIELD = re.compile(r"^\s*\**\s*(" + "|".join(ANNOTATION_FIELDS) + r")\s*\**\s*:\s*(.*)$",
                    re.I)
_MANEUVER = re.compile(r"^lateral\s*=\s*([a-z]+)\s*,\s*longitudinal\s*=\s*([a-z]+)\s*\.?$",
                       re.I)
_POINT = re.compile(r"(\d+(?:\.\d+)?)\s*s\s*\(\s*(-?\d+(?:\.\d+)?)\s*,\s*(-?\d+(?:\.\d+)?)\s*\)")


def _step(step: str) -> StepTemplate:
    steps = prompts().steps
    if step not in steps:
        raise ValueError(f"unknown dialogue step {step!r}; choose one of {list(steps)}")
    return steps[step]


def parse_step(step: str, text: str, *, horizons: Sequence[int] | None = None
               ) -> dict[str, str]:
    """{section: content} of a step's answer (DIRECT: of the annotation). Text before the
    first heading is ignored; a missing, repeated, unexpected, out-of-order or empty
    section raises SectionError naming it. The prediction step's [Annotation] must parse
    with parse_annotation."""
    spec = _step(step)
    if step == DIRECT:
        return parse_annotation(text, horizons=horizons, hint=spec.format)
    expected = spec.sections
    canon = {s.lower(): s for s in expected}
    found = [(m, m.group(1).strip()) for m in _HEADING.finditer(text)]
    names = []
    for _, raw in found:
        name = canon.get(raw.lower())
        if name is None:
            raise SectionError(f"{step} answer: unexpected section [{raw}]; expected "
                               f"{', '.join(f'[{s}]' for s in expected)}", section=raw,
                               hint=spec.format)
        if name in names:
            raise SectionError(f"{step} answer: section [{name}] appears twice",
                               section=name, hint=spec.format)
        names.append(name)
    for name in expected:
        if name not in names:
            raise SectionError(f"{step} answer: missing section [{name}]", section=name,
                               hint=spec.format)
    if tuple(names) != expected:
        wrong = next(a for a, b in zip(names, expected, strict=True) if a != b)
        raise SectionError(f"{step} answer: sections out of order ({', '.join(names)}); "
                           f"expected {', '.join(expected)}", section=wrong, hint=spec.format)
    out = {}
    for i, (m, _) in enumerate(found):
        end = found[i + 1][0].start() if i + 1 < len(found) else len(text)
        content = text[m.end():end].strip()
        if not content:
            raise SectionError(f"{step} answer: section [{names[i]}] is empty",
                               section=names[i], hint=spec.format)
        out[names[i]] = content
    if step == "prediction":
        parse_annotation(out["Annotation"], horizons=horizons, hint=spec.format)
    return out


def parse_annotation(text: str, *, horizons: Sequence[int] | None = None,
                     hint: str = "") -> dict[str, str]:
    """{field: value} of an annotation with the fixed layout (ANNOTATION_FIELDS in order,
    one line each; a wrapped line continues its field). Raises SectionError naming the
    missing or garbled field: Risk must start with low|medium|high, Maneuver be
    `lateral=<LATERAL>, longitudinal=<LONGITUDINAL>`, Future a list of `Ns (x, y)` (at
    exactly `horizons` seconds when given)."""
    hint = hint or prompts().steps[DIRECT].format
    fields: dict[str, str] = {}
    order: list[str] = []
    for line in text.strip().splitlines():
        m = _FIELD.match(line)
        if m:
            name = next(f for f in ANNOTATION_FIELDS if f.lower() == m.group(1).lower())
            if name in fields:
                raise SectionError(f"annotation: field {name} appears twice", section=name,
                                   hint=hint)
            fields[name] = m.group(2).strip()
            order.append(name)
        elif line.strip():
            if not order:
                raise SectionError(f"annotation: text before the Scene field: "
                                   f"{line.strip()[:60]!r}", section="Scene", hint=hint)
            fields[order[-1]] = (fields[order[-1]] + " " + line.strip()).strip()
    for name in ANNOTATION_FIELDS:
        if name not in fields:
            raise SectionError(f"annotation: missing field {name}", section=name, hint=hint)
        if not fields[name]:
            raise SectionError(f"annotation: field {name} is empty", section=name, hint=hint)
    if tuple(order) != ANNOTATION_FIELDS:
        wrong = next(a for a, b in zip(order, ANNOTATION_FIELDS, strict=True) if a != b)
        raise SectionError(f"annotation: fields out of order ({', '.join(order)}); expected "
                           f"{', '.join(ANNOTATION_FIELDS)}", section=wrong, hint=hint)
    _risk_level(fields["Risk"], hint)
    _maneuver(fields["Maneuver"], hint)
    _future(fields["Future"], horizons, hint)
    return fields


def _risk_level(value: str, hint: str) -> str:
    word = re.split(r"[\s;,.:]+", value.strip(), maxsplit=1)[0].lower()
    if word not in RISK_LEVELS:
        raise SectionError(f"annotation: Risk must start with one of {list(RISK_LEVELS)}, "
                           f"got {value[:40]!r}", section="Risk", hint=hint)
    return word


def _maneuver(value: str, hint: str) -> tuple[str, str]:
    m = _MANEUVER.match(value.strip())
    lat, lon = (m.group(1).lower(), m.group(2).lower()) if m else (None, None)
    if lat not in LATERAL or lon not in LONGITUDINAL:
        raise SectionError(f"annotation: Maneuver must be 'lateral=<{'|'.join(LATERAL)}>, "
                           f"longitudinal=<{'|'.join(LONGITUDINAL)}>', got {value[:60]!r}",
                           section="Maneuver", hint=hint)
    return lat, lon


def _future(value: str, horizons, hint: str) -> list[tuple[float, float, float]]:
    points = [(float(a), float(b), float(c)) for a, b, c in _POINT.findall(value)]
    rest = _POINT.sub("", value).replace(";", " ").replace(",", " ").strip()
    if not points or rest:
        raise SectionError(f"annotation: Future must be a list like '1s (x, y); 2s (x, y)', "
                           f"got {value[:60]!r}", section="Future", hint=hint)
    if horizons is not None and [p[0] for p in points] != [float(h) for h in horizons]:
        raise SectionError(f"annotation: Future must give the positions at "
                           f"{', '.join(f'{h}s' for h in horizons)}, got "
                           f"{', '.join(f'{p[0]:g}s' for p in points)}", section="Future",
                           hint=hint)
    return points


def annotation_of(answer: str, *, cot: bool = True) -> str:
    """The final annotation in an answer: the prediction step's [Annotation] section
    (cot) or the whole single-turn answer, normalised to one line per field."""
    text = parse_step("prediction", answer)["Annotation"] if cot else answer
    fields = parse_annotation(text)
    return "\n".join(f"{k}: {fields[k]}" for k in ANNOTATION_FIELDS)


def annotation_maneuver(text: str) -> tuple[str, str]:
    """(lateral, longitudinal) names (tasks.LATERAL / LONGITUDINAL) of an annotation."""
    return _maneuver(parse_annotation(text)["Maneuver"], "")


def annotation_future(text: str) -> list[tuple[float, float, float]]:
    """[(seconds, x, y), ...] of an annotation's Future field."""
    return _future(parse_annotation(text)["Future"], None, "")


def annotation_risk(text: str) -> str:
    """The risk level (RISK_LEVELS) of an annotation."""
    return _risk_level(parse_annotation(text)["Risk"], "")
