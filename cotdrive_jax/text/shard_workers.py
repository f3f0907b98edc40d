"""Shards of a job (K/N) and spawned worker processes, for the teacher and encoder passes.

    k, n = parse_shard("2/8")              # --shard K/N -> (K, N), 0 <= K < N
    run_workers(target, jobs)              # target(job) per job, each in its own process

`text.build_dataset --shard/--workers` and `text.features --shard/--workers` split their
work this way (docs/text_at_scale.md).
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Sequence


def parse_shard(text: str) -> tuple[int, int]:
    """"K/N" -> (K, N) with 0 <= K < N."""
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard expects K/N (e.g. 0/4), got {text!r}") from None
    return check_shard((k, n))


def check_shard(shard: Sequence[int]) -> tuple[int, int]:
    k, n = (int(x) for x in shard)
    if n < 1 or not 0 <= k < n:
        raise ValueError(f"shard {k}/{n}: need 0 <= K < N")
    return k, n


class WorkersFailed(RuntimeError):
    """A worker process exited non-zero (its own error went to stderr first)."""


def run_workers(target, jobs: Sequence[dict]) -> None:
    """Run target(job) for each job in its own spawned process; raise if any fails."""
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=target, args=(job,), name=f"shard-{i}")
             for i, job in enumerate(jobs)]
    try:
        for p in procs:
            p.start()
        for p in procs:
            p.join()
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join()
    bad = [f"{p.name} (exit {p.exitcode})" for p in procs if p.exitcode != 0]
    if bad:
        raise WorkersFailed(f"worker processes failed: {', '.join(bad)}; rerun to resume "
                           f"(finished work is kept)")
