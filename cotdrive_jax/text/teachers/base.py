"""The Teacher protocol, and ChatTeacher: any ChatBackend as a teacher.

A Teacher turns SceneFacts into DialogueResults. `annotate_many` may yield out of order
(each result with its index into the input), so a slow answer does not hold back the
others; callers that need order sort by the index.
"""

from __future__ import annotations

import concurrent.futures as cf
from collections.abc import Iterator, Sequence
from typing import Protocol, runtime_checkable

from cotdrive_jax.text.dialogue import ChatBackend, DialogueResult, run_dialogue
from cotdrive_jax.text.fact_types import SceneFacts


@runtime_checkable
class Teacher(Protocol):
    name: str
    version: str  # changes whenever the answers could (model, prompts, reasoner)

    def annotate(self, facts: SceneFacts, *, cot: bool = True) -> DialogueResult: ...

    def annotate_many(self, facts: Sequence[SceneFacts], *, cot: bool = True
                      ) -> Iterator[tuple[int, DialogueResult]]: ...


class ChatTeacher:
    """A teacher that runs the dialogue against a ChatBackend, `max_concurrency` scenes at
    a time (threads: the backend waits on the network or a device, not the GIL).

    At most 2 x max_concurrency scenes are submitted ahead, so memory stays bounded on a
    long input. The first failure cancels what has not started and is raised (answers
    already given stay in the backend's cache, if it keeps one).
    """

    def __init__(self, backend: ChatBackend, *, max_concurrency: int = 1):
        if int(max_concurrency) < 1:
            raise ValueError(f"max_concurrency must be >= 1, got {max_concurrency!r}")
        self.backend = backend
        self.max_concurrency = int(max_concurrency)
        self.name = backend.name
        self.version = backend.version

    def annotate(self, facts: SceneFacts, *, cot: bool = True) -> DialogueResult:
        return run_dialogue(self.backend, facts, cot=cot)

    def annotate_many(self, facts: Sequence[SceneFacts], *, cot: bool = True
                      ) -> Iterator[tuple[int, DialogueResult]]:
        if self.max_concurrency == 1:
            for i, f in enumerate(facts):
                yield i, self.annotate(f, cot=cot)
            return
        pool = cf.ThreadPoolExecutor(self.max_concurrency, thread_name_prefix="teacher")
        pending: dict[cf.Future, int] = {}
        todo = iter(enumerate(facts))
        try:
            while True:
                while len(pending) < 2 * self.max_concurrency:
                    nxt = next(todo, None)
                    if nxt is None:
                        break
                    pending[pool.submit(self.annotate, nxt[1], cot=cot)] = nxt[0]
                if not pending:
                    return
                done, _ = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    yield i, fut.result()
        finally:
            for fut in pending:
                fut.cancel()
            pool.shutdown(wait=True, cancel_futures=True)
