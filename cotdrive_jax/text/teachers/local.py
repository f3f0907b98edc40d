"""The `local` teacher: any causal LM of the project's own (Flax) LM stack.

The LM stack is reached through one callable, so this module needs nothing of it:

    generate(batch: Sequence[list[Message]]) -> list[str]

takes a batch of conversations (each a list of {"role", "content"} messages ending in a
user turn) and returns one assistant reply per conversation, in order. It owns
everything model-side: the chat template, tokenisation, padding, sampling settings and
the maximum answer length. It should be deterministic for a fixed model and settings
(greedy decoding), because `model_id` (with the prompt version) is what tells one
teacher's annotations from another's.

`LocalTeacher` runs many dialogues in lockstep: step k of every scene in a batch is one
`generate` call, so a batched decoder is used at its batch size; answers the section
parser rejects are sent back with a correction (again batched), at most `max_attempts`
answers per step, then that scene fails with SectionError. `LocalChatBackend` is the
same model as a plain ChatBackend (one conversation per call), for ChatTeacher or
run_dialogue.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Protocol, runtime_checkable

from cotdrive_jax.text import dialogue
from cotdrive_jax.text.dialogue import DialogueResult, Message, SectionError
from cotdrive_jax.text.fact_types import SceneFacts


@runtime_checkable
class GenerateFn(Protocol):
    def __call__(self, batch: Sequence[list[Message]]) -> list[str]: ...


def _generate_checked(generate: GenerateFn, batch: list[list[Message]]) -> list[str]:
    replies = generate(batch)
    if not isinstance(replies, list | tuple) or len(replies) != len(batch):
        got = len(replies) if isinstance(replies, list | tuple) else type(replies).__name__
        raise ValueError(f"generate returned {got} replies for a batch of {len(batch)}; "
                         f"it must return one str per conversation")
    for i, r in enumerate(replies):
        if not isinstance(r, str):
            raise ValueError(f"generate returned a {type(r).__name__} for conversation {i}; "
                             f"replies must be str")
    return list(replies)


def _version(model_id: str) -> str:
    return f"local:{model_id}+{dialogue.prompts().version}"


class LocalChatBackend:
    """ChatBackend over `generate`, one conversation per call."""

    def __init__(self, generate: GenerateFn, *, model_id: str, max_attempts: int = 3):
        _check(generate, model_id, max_attempts)
        self.generate = generate
        self.name = "local"
        self.version = _version(model_id)
        self.max_attempts = int(max_attempts)

    def chat(self, messages: list[Message], *,
             validate: Callable[[str], object] | None = None) -> str:
        return dialogue.ask_validated(lambda m: _generate_checked(self.generate, [m])[0],
                                      messages, validate, max_attempts=self.max_attempts)


class LocalTeacher:
    """Teacher over `generate`, `batch_size` dialogues in lockstep."""

    def __init__(self, generate: GenerateFn, *, model_id: str, batch_size: int = 8,
                 max_attempts: int = 3):
        _check(generate, model_id, max_attempts)
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size!r}")
        self.generate = generate
        self.name = "local"
        self.version = _version(model_id)
        self.batch_size = int(batch_size)
        self.max_attempts = int(max_attempts)

    def annotate(self, facts: SceneFacts, *, cot: bool = True) -> DialogueResult:
        return self._batch([facts], cot)[0]

    def annotate_many(self, facts: Sequence[SceneFacts], *, cot: bool = True
                      ) -> Iterator[tuple[int, DialogueResult]]:
        for start in range(0, len(facts), self.batch_size):
            chunk = facts[start:start + self.batch_size]
            for k, result in enumerate(self._batch(chunk, cot)):
                yield start + k, result

    def _batch(self, facts: Sequence[SceneFacts], cot: bool) -> list[DialogueResult]:
        steps = dialogue.STEPS if cot else (dialogue.DIRECT,)
        convos = [[dialogue.system_message(cot=cot)] for _ in facts]
        answers: list[dict[str, str]] = [{} for _ in facts]
        for step in steps:
            for convo, f in zip(convos, facts, strict=True):
                convo.append(dialogue.step_message(step, f))
            checks = [dialogue.validator(step, f) for f in facts]
            # Each scene asks with its conversation; a rejected answer appends itself and
            # a correction to that scene's retry conversation only.
            asking = {i: list(c) for i, c in enumerate(convos)}
            errors: dict[int, ValueError] = {}
            for _ in range(self.max_attempts):
                if not asking:
                    break
                order = sorted(asking)
                replies = _generate_checked(self.generate, [asking[i] for i in order])
                for i, reply in zip(order, replies, strict=True):
                    try:
                        checks[i](reply)
                    except ValueError as e:
                        errors[i] = e
                        asking[i] = asking[i] + [{"role": "assistant", "content": reply},
                                                 dialogue.correction_message(e)]
                        continue
                    del asking[i]
                    errors.pop(i, None)
                    convos[i].append({"role": "assistant", "content": reply})
                    answers[i][step] = reply
            if asking:
                i = min(asking)
                raise SectionError(f"scene {i} of the batch, step {step}: answer rejected "
                                   f"{self.max_attempts} times; last: {errors[i]}",
                                   section=getattr(errors[i], "section", None),
                                   hint=getattr(errors[i], "hint", "")) from errors[i]
        final = "prediction" if cot else dialogue.DIRECT
        return [DialogueResult(messages=c, answers=a,
                               annotation=dialogue.annotation_of(a[final], cot=cot),
                               teacher=self.name, version=self.version, cot=cot)
                for c, a in zip(convos, answers, strict=True)]


def _check(generate, model_id, max_attempts) -> None:
    if not callable(generate):
        raise TypeError(f"the local teacher needs generate=<callable(batch of message lists) "
                        f"-> list of str>, got {type(generate).__name__}")
    if not isinstance(model_id, str) or not model_id:
        raise ValueError("the local teacher needs model_id=<name of the model and its "
                         "settings> (it goes into the teacher version)")
    if int(max_attempts) < 1:
        raise ValueError(f"max_attempts must be >= 1, got {max_attempts!r}")


def make_local_teacher(*, generate: GenerateFn | None = None, model_id: str | None = None,
                       batch_size: int = 8, max_attempts: int = 3) -> LocalTeacher:
    """get_teacher("local", generate=fn, model_id="...")."""
    if generate is None:
        raise TypeError("get_teacher('local') needs generate=<callable(batch of message "
                        "lists) -> list of str> from the Flax LM stack")
    return LocalTeacher(generate, model_id=model_id or "", batch_size=batch_size,
                        max_attempts=max_attempts)
