"""The four-step dialogue: message order, templates, section parsers, re-asking."""

from __future__ import annotations

import re

import pytest

from cotdrive_jax.data.tasks import LATERAL, LONGITUDINAL, get_task
from cotdrive_jax.text import dialogue
from cotdrive_jax.text.dialogue import DIRECT, STEPS, SectionError
from cotdrive_jax.text.facts import scene_facts
from cotdrive_jax.text.teachers.analytic_answers import answers
from cotdrive_jax.text.teachers.analytic_reasoning import reason
from tests import text_scenes as ts

HIGHWAY = get_task("highway")
URBAN = get_task("urban")
ANNOTATION = """Scene: highway, 2 other road users (2 cars) within 60 m, light traffic.
Interaction: follows car #1 at 20.0 m, -2.0 m/s.
Risk: medium; TTC 10.0 s (car #1), THW 0.80 s, urgency 0.30.
Maneuver: lateral=keep, longitudinal=decelerate
Future: 1s (0.0, 24.0); 2s (0.0, 47.0); 3s (0.0, 69.0); 4s (0.0, 90.0); 5s (0.0, 110.0)
Summary: The target keeps its lane and slows down behind car #1."""


@pytest.fixture(scope="module")
def facts():
    return scene_facts(ts.cut_in(HIGHWAY), HIGHWAY)


class Recorder:
    """A ChatBackend replying with the analytic answers, keeping what it was sent."""

    name, version = "recorder", "1"

    def __init__(self, replies: dict[str, str]):
        self.replies = replies
        self.seen: list[list[dict]] = []

    def chat(self, messages, *, validate=None):
        self.seen.append([dict(m) for m in messages])
        k = sum(m["role"] == "user" for m in messages) - 1
        cot = messages[0]["content"] == dialogue.prompts().system
        reply = self.replies[STEPS[k] if cot else DIRECT]
        if validate is not None:
            validate(reply)
        return reply


def test_steps_run_in_order_and_each_sees_the_answers_before_it(facts):
    replies = answers(facts, reason(facts))
    backend = Recorder(replies)
    result = dialogue.run_dialogue(backend, facts)
    roles = [m["role"] for m in result.messages]
    assert roles == ["system"] + ["user", "assistant"] * 4
    assert list(result.answers) == list(STEPS)
    templates = dialogue.prompts().steps
    for k, step in enumerate(STEPS):
        sent = backend.seen[k]
        assert len(sent) == 2 + 2 * k  # system, then every earlier question and answer
        for j in range(k):
            assert sent[2 + 2 * j]["content"] == replies[STEPS[j]]  # answer j before user k
        user = sent[-1]["content"]
        assert user.startswith(f"Step {k + 1} of 4")
        for bullet in templates[step].knowledge:
            assert bullet in user  # the step's commonsense knowledge
        assert templates[step].example_answer in user  # and its worked example
        for section in templates[step].sections:
            assert f"[{section}]" in user
    assert result.annotation == dialogue.annotation_of(replies["prediction"])
    assert result.teacher == "recorder" and result.cot


def test_step_messages_carry_their_facts(facts):
    msg = {s: dialogue.step_message(s, facts)["content"] for s in (*STEPS, DIRECT)}
    assert "car #1 (4.5 x 1.8 m): left lane" in msg["background"]
    assert "CUT-IN" in msg["interaction"] and "CUT-IN" not in msg["background"]
    assert "TTC" in msg["risk"] and "Predict its position at: 1 s, 2 s, 3 s, 4 s, 5 s" \
        in msg["prediction"]
    assert "Future: 1s (x, y); 2s (x, y); 3s (x, y); 4s (x, y); 5s (x, y)" in msg["prediction"]
    assert "Step" not in msg[DIRECT].splitlines()[0]
    for block in ("car #1 (4.5 x 1.8 m)", "CUT-IN", "TTC", "lateral speed"):
        assert block in msg[DIRECT]
    urban = scene_facts(ts.window(URBAN, ts.Agent(speed=5.0)), URBAN)
    assert "Future: 1s (x, y); 2s (x, y); 3s (x, y)\n" in dialogue.step_message(
        "prediction", urban)["content"]


def test_no_cot_is_one_user_turn_with_the_same_layout(facts):
    replies = answers(facts, reason(facts))
    result = dialogue.run_dialogue(Recorder(replies), facts, cot=False)
    assert [m["role"] for m in result.messages] == ["system", "user", "assistant"]
    assert result.messages[0]["content"] == dialogue.prompts().system_no_cot
    assert list(result.answers) == [DIRECT] and not result.cot
    assert dialogue.parse_annotation(result.annotation)


def test_worked_examples_parse_and_prompt_version_is_a_hash():
    for step, spec in dialogue.prompts().steps.items():
        dialogue.parse_step(step, spec.example_answer)
    assert dialogue.PROMPT_VERSION.startswith("sha256:") and len(dialogue.PROMPT_VERSION) == 19
    with pytest.raises(AttributeError):
        dialogue.NOT_A_NAME  # noqa: B018


def test_student_prompt_has_facts_and_layout(facts):
    text = dialogue.student_prompt(facts)
    assert "CUT-IN" in text and "Maneuver: lateral=<keep|left|right>" in text
    assert "Driving knowledge" not in text  # the teacher's scaffolding is not in it


GOOD_STEP = "Sure.\n[Agents]\n- a car\n[Statistics]\n2 cars\n[Road]\nhighway\n"


def test_parse_step_accepts_valid_and_names_what_is_wrong():
    assert dialogue.parse_step("background", GOOD_STEP) == {
        "Agents": "- a car", "Statistics": "2 cars", "Road": "highway"}
    assert dialogue.parse_step("background", GOOD_STEP.replace("[Road]", "**[road]**"))
    cases = {
        GOOD_STEP.replace("[Road]\nhighway\n", ""): ("missing section [Road]", "Road"),
        GOOD_STEP.replace("[Road]", "[Weather]"): ("unexpected section [Weather]", "Weather"),
        GOOD_STEP.replace("2 cars", ""): ("section [Statistics] is empty", "Statistics"),
        GOOD_STEP + "[Road]\nagain\n": ("appears twice", "Road"),
        "[Statistics]\nx\n[Agents]\ny\n[Road]\nz": ("out of order", "Statistics"),
        "no headings at all": ("missing section [Agents]", "Agents"),
    }
    for text, (message, section) in cases.items():
        with pytest.raises(SectionError, match=re.escape(message)) as e:
            dialogue.parse_step("background", text)
        assert e.value.section == section and "[Agents], [Statistics], [Road]" in e.value.hint
    with pytest.raises(ValueError, match="unknown dialogue step 'weather'"):
        dialogue.parse_step("weather", GOOD_STEP)


def test_prediction_step_requires_a_valid_annotation():
    good = f"[Reasoning]\nbecause\n[Annotation]\n{ANNOTATION}"
    assert dialogue.parse_step("prediction", good)["Annotation"] == ANNOTATION
    with pytest.raises(SectionError, match="Maneuver") as e:
        dialogue.parse_step("prediction", good.replace("lateral=keep", "lateral=swerve"))
    assert e.value.section == "Maneuver"


def test_parse_annotation_fields():
    fields = dialogue.parse_annotation(ANNOTATION, horizons=(1, 2, 3, 4, 5))
    assert list(fields) == list(dialogue.ANNOTATION_FIELDS)
    wrapped = ANNOTATION.replace("Summary: The target", "Summary: The\n  target")
    assert dialogue.parse_annotation(wrapped)["Summary"].startswith("The target keeps")
    bad = {
        ANNOTATION.replace("Risk: medium", "Risk: moderate"): "Risk",
        ANNOTATION.replace("longitudinal=decelerate", "longitudinal=brake"): "Maneuver",
        ANNOTATION.replace("Future: 1s (0.0, 24.0);", "Future: soon (0, 24);"): "Future",
        ANNOTATION.replace("Interaction:", "Interplay:"): "Interaction",
        "Hello!\n" + ANNOTATION: "Scene",
        ANNOTATION.replace("Summary: The target keeps its lane and slows down behind car #1.",
                           "Summary:"): "Summary",
        "\n".join(reversed(ANNOTATION.splitlines())): "Summary",
    }
    for text, section in bad.items():
        with pytest.raises(SectionError) as e:
            dialogue.parse_annotation(text)
        assert e.value.section == section, (section, str(e.value))
    with pytest.raises(SectionError, match="positions at 1s, 2s, 3s, got 1s, 2s, 3s, 4s, 5s"):
        dialogue.parse_annotation(ANNOTATION, horizons=(1, 2, 3))


def test_annotation_field_helpers_round_trip():
    for lat in LATERAL:
        for lon in LONGITUDINAL:
            text = ANNOTATION.replace("lateral=keep, longitudinal=decelerate",
                                      f"lateral={lat}, longitudinal={lon}")
            assert dialogue.annotation_maneuver(text) == (lat, lon)
    assert dialogue.annotation_risk(ANNOTATION) == "medium"
    assert dialogue.annotation_future(ANNOTATION)[1] == (2.0, 0.0, 47.0)


def test_ask_validated_sends_the_bad_answer_back_with_a_correction():
    sent = []
    replies = iter(["garbage", GOOD_STEP])

    def send(messages):
        sent.append(list(messages))
        return next(replies)

    check = dialogue.validator("background")
    start = [{"role": "system", "content": "s"}, {"role": "user", "content": "q"}]
    assert dialogue.ask_validated(send, start, check) == GOOD_STEP
    retry = sent[1]
    assert retry[:2] == start and retry[2] == {"role": "assistant", "content": "garbage"}
    assert retry[3]["role"] == "user" and "missing section [Agents]" in retry[3]["content"]
    assert "[Agents], [Statistics], [Road]" in retry[3]["content"]
    with pytest.raises(SectionError, match="rejected 2 times; last: .*missing section"):
        dialogue.ask_validated(lambda m: "garbage", start, check, max_attempts=2)


def test_run_dialogue_rejects_a_backend_that_ignores_validate(facts):
    class Sloppy:
        name, version = "sloppy", "0"

        def chat(self, messages, *, validate=None):
            return "whatever"

    with pytest.raises(SectionError, match="background answer: missing section"):
        dialogue.run_dialogue(Sloppy(), facts)
