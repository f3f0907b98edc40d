"""Plain SUMO files: XML lines, number formats, Poisson departures, the .sumocfg.

The scenario modules (sumo_highway.py, sumo_urban.py) write their nodes, edges,
connections and routes with these; sumo_scenarios.py runs netconvert on them.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def write_xml(lines: list[str], path: Path) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def fmt(x: float, nd: int = 2) -> str:
    return f"{x:.{nd}f}"


def poisson_times(rng: np.random.Generator, rate_per_s: float, duration: float) -> np.ndarray:
    """Arrival times of a Poisson process on [0, duration), rounded to 0.1 s."""
    if rate_per_s <= 0:
        return np.zeros(0)
    n_max = int(rate_per_s * duration * 1.5 + 50)
    t = np.cumsum(rng.exponential(1.0 / rate_per_s, n_max))
    while t[-1] < duration:  # rare: extend
        t = np.r_[t, t[-1] + np.cumsum(rng.exponential(1.0 / rate_per_s, n_max))]
    return np.round(t[t < duration], 1)


def write_sumocfg(path: Path, net: Path, routes: Path, *, step_length: float, seed: int,
                  end: float, additional: list[Path] = ()) -> Path:
    """A .sumocfg naming the files (relative to its folder) and the run options."""
    path = Path(path)
    rel = lambda p: os.path.relpath(p, path.parent)  # noqa: E731
    add = ""
    if additional:
        add = f'    <additional-files value="{",".join(rel(p) for p in additional)}"/>\n'
    path.write_text(
        "<configuration>\n"
        "  <input>\n"
        f'    <net-file value="{rel(net)}"/>\n'
        f'    <route-files value="{rel(routes)}"/>\n'
        f"{add}"
        "  </input>\n"
        "  <time>\n"
        '    <begin value="0"/>\n'
        f'    <end value="{end:.1f}"/>\n'
        f'    <step-length value="{step_length}"/>\n'
        "  </time>\n"
        "  <random_number>\n"
        f'    <seed value="{int(seed) % (2**31 - 1)}"/>\n'
        "  </random_number>\n"
        "</configuration>\n"
    )
    return path
