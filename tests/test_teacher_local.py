"""The `local` teacher interface, driven by a tiny fake `generate` callable."""

from __future__ import annotations

import pytest

from cotdrive_jax.data.tasks import get_task
from cotdrive_jax.text import dialogue
from cotdrive_jax.text.dialogue import DIRECT, STEPS, SectionError
from cotdrive_jax.text.facts import scene_facts
from cotdrive_jax.text.teachers import ChatTeacher, Teacher, get_teacher
from cotdrive_jax.text.teachers.analytic import AnalyticTeacher
from cotdrive_jax.text.teachers.analytic_answers import answers
from cotdrive_jax.text.teachers.analytic_reasoning import reason
from cotdrive_jax.text.teachers.local import LocalChatBackend, LocalTeacher
from tests import text_scenes as ts

HIGHWAY = get_task("highway")
CORRECTION = dialogue.correction_message(SectionError("x"))["content"].split(":")[0]


@pytest.fixture(scope="module")
def scenes():
    builders = (ts.cut_in, ts.empty_highway, ts.lane_change_left, ts.braking_behind_slow_leader)
    return [scene_facts(b(HIGHWAY), HIGHWAY) for b in builders]


class FakeLM:
    """generate(batch) -> replies: answers each conversation's current step with the
    analytic teacher's answer for its scene (recognised by its first question), and can
    be told to answer badly the first time for some (scene, step)."""

    def __init__(self, scenes, bad=()):
        self.by_question = {}
        for f in scenes:
            replies = answers(f, reason(f))
            for cot in (True, False):
                first = dialogue.step_message(STEPS[0] if cot else DIRECT, f)["content"]
                self.by_question[first] = replies
        self.bad = set(bad)  # (scene index, step)
        self.index = {dialogue.step_message(STEPS[0], f)["content"]: i
                      for i, f in enumerate(scenes)}
        self.calls: list[list[list[dict]]] = []

    def __call__(self, batch):
        self.calls.append([list(c) for c in batch])
        out = []
        for convo in batch:
            users = [m["content"] for m in convo if m["role"] == "user"]
            replies = self.by_question[users[0]]
            questions = [u for u in users if not u.startswith(CORRECTION)]
            cot = convo[0]["content"] == dialogue.prompts().system
            step = STEPS[len(questions) - 1] if cot else DIRECT
            key = (self.index.get(users[0]), step)
            if key in self.bad and not users[-1].startswith(CORRECTION):
                out.append("I think the car will be fine.")  # no sections at all
            else:
                out.append(replies[step])
        return out


def test_lockstep_batches_one_generate_call_per_step(scenes):
    lm = FakeLM(scenes)
    teacher = get_teacher("local", generate=lm, model_id="fake-lm", batch_size=3)
    assert isinstance(teacher, Teacher) and teacher.name == "local"
    assert teacher.version == f"local:fake-lm+{dialogue.PROMPT_VERSION}"
    got = dict(teacher.annotate_many(scenes))
    assert sorted(got) == [0, 1, 2, 3]
    assert [len(b) for b in lm.calls] == [3, 3, 3, 3, 1, 1, 1, 1]  # 2 batches x 4 steps
    reference = AnalyticTeacher()
    for i, f in enumerate(scenes):
        want = reference.annotate(f)
        assert got[i].annotation == want.annotation
        assert got[i].messages[1:] == want.messages[1:]  # same conversation after system
        assert got[i].teacher == "local" and list(got[i].answers) == list(STEPS)
    # Step k of a batch sees each scene's own earlier answers.
    step3 = lm.calls[2]
    assert all(len(c) == 1 + 2 * 2 + 1 for c in step3)


def test_rejected_answers_are_asked_again_only_for_that_scene(scenes):
    lm = FakeLM(scenes, bad={(1, "risk")})
    teacher = LocalTeacher(lm, model_id="fake-lm", batch_size=4)
    got = dict(teacher.annotate_many(scenes))
    assert [len(b) for b in lm.calls] == [4, 4, 4, 1, 4]  # the re-ask holds scene 1 alone
    retry = lm.calls[3][0]
    assert retry[-2] == {"role": "assistant", "content": "I think the car will be fine."}
    assert "missing section [Collision]" in retry[-1]["content"]
    # The kept conversation has the good answer only, not the rejected one.
    assert got[1].messages == AnalyticTeacher().annotate(scenes[1]).messages
    assert "I think the car" not in " ".join(m["content"] for m in got[1].messages)
    assert got[1].annotation == AnalyticTeacher().annotate(scenes[1]).annotation


def test_always_garbage_fails_clearly(scenes):
    teacher = LocalTeacher(lambda batch: ["no idea"] * len(batch), model_id="bad",
                           max_attempts=2)
    with pytest.raises(SectionError, match="step background: answer rejected 2 times"):
        teacher.annotate(scenes[0])


def test_no_cot_and_single_conversation_backend(scenes):
    lm = FakeLM(scenes)
    direct = LocalTeacher(lm, model_id="fake-lm").annotate(scenes[0], cot=False)
    assert list(direct.answers) == [DIRECT] and not direct.cot
    assert direct.annotation == AnalyticTeacher().annotate(scenes[0]).annotation
    backend = LocalChatBackend(FakeLM(scenes, bad={(2, "interaction")}), model_id="fake-lm")
    teacher = ChatTeacher(backend, max_concurrency=2)
    got = dict(teacher.annotate_many(scenes))
    assert sorted(got) == [0, 1, 2, 3]
    assert got[2].annotation == AnalyticTeacher().annotate(scenes[2]).annotation


def test_bad_generate_and_options_are_clear_errors(scenes):
    with pytest.raises(TypeError, match="needs generate="):
        get_teacher("local", model_id="m")
    with pytest.raises(ValueError, match="needs model_id="):
        get_teacher("local", generate=lambda batch: [])
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        get_teacher("local", generate=lambda b: [], model_id="m", batch_size=0)
    short = LocalTeacher(lambda batch: [], model_id="m")
    with pytest.raises(ValueError, match="generate returned 0 replies for a batch of 1"):
        short.annotate(scenes[0])
    wrong = LocalTeacher(lambda batch: [None] * len(batch), model_id="m")
    with pytest.raises(ValueError, match="returned a NoneType"):
        wrong.annotate(scenes[0])
