"""glibc malloc set to keep freed memory for reuse, for the training entry points.

Why: XLA:CPU allocates each executable run's temporaries (~230 MB for the paper-size
forecaster's train step) with malloc and frees them at the end of the step. glibc's
defaults hand any block over 32 MiB (the dynamic mmap threshold's ceiling) back to the
kernel on free, and XLA's pool threads allocate from per-thread arenas whose heaps are
at most 64 MiB, so larger blocks always came from fresh mmaps: every step page-faulted
its temporaries in again (~57,500 minor faults per step, measured with
bench/forecaster_profile.py; without them the train step on the forecaster bench's
batches went from 320-367 to 244-252 ms on a 2-core AMD EPYC).

`keep_freed_memory()` is the same as starting the process with MALLOC_ARENA_MAX=1
MALLOC_MMAP_THRESHOLD_=1073741824 MALLOC_TRIM_THRESHOLD_=1073741824: one arena (so the
pool threads' blocks come from the main heap too), and blocks up to 1 GiB are neither
mmapped nor trimmed. The cost: the process keeps its peak of freed blocks resident
(the step's temporaries, once), instead of returning them between steps.
COTDRIVE_MALLOC_REUSE=0 leaves malloc alone; on a C library other than glibc it is a
no-op with a logged note.
"""

from __future__ import annotations

import ctypes
import logging
import os

log = logging.getLogger(__name__)

# mallopt parameter numbers, from glibc's malloc.h.
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_ARENA_MAX = -1, -3, -8
KEEP_BYTES = 1 << 30  # blocks up to 1 GiB are reused rather than unmapped
_done: list[bool] = []


def keep_freed_memory() -> bool:
    """Sets glibc malloc to reuse freed blocks (see the module docstring); True when set.

    Call it before JAX creates its thread pool (before the first computation) so that
    the pool's threads share the one arena. Calling it again is a no-op."""
    if _done:
        return _done[0]
    ok = False
    if os.environ.get("COTDRIVE_MALLOC_REUSE", "1") == "0":
        log.info("malloc left at its defaults (COTDRIVE_MALLOC_REUSE=0)")
    elif not _is_glibc():
        log.info("malloc left at its defaults: the C library is not glibc")
    else:
        libc = ctypes.CDLL(None)  # the process's own symbols: the glibc it runs on
        settings = ((M_ARENA_MAX, 1), (M_MMAP_THRESHOLD, KEEP_BYTES),
                    (M_TRIM_THRESHOLD, KEEP_BYTES))
        ok = all(libc.mallopt(option, value) == 1 for option, value in settings)
        if not ok:
            log.info("malloc left (partly) at its defaults: glibc refused a mallopt setting")
    _done.append(ok)
    return ok


def _is_glibc() -> bool:
    try:
        return os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc")
    except (ValueError, OSError, AttributeError):
        return False
