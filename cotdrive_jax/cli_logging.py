"""Logging for the command-line entry points: one format, no backend-probe noise."""

from __future__ import annotations

import logging

FORMAT = "%(asctime)s %(name)s %(message)s"
# JAX logs "Unable to initialize backend 'tpu'" (and the like) at INFO on every machine
# without that accelerator, and orbax (through absl) logs dozens of INFO lines per
# checkpoint save: true, but not news, and they bury the progress bars. Warnings and
# errors still show.
QUIET = ("jax._src.xla_bridge", "absl")


def setup(*, fmt: str = FORMAT, force: bool = False) -> None:
    """INFO logging to stderr in `fmt`, with JAX's backend probe kept quiet."""
    logging.basicConfig(level=logging.INFO, format=fmt, force=force)
    for name in QUIET:
        logging.getLogger(name).setLevel(logging.WARNING)
