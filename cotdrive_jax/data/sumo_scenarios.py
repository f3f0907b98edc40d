"""SUMO for the simulated scenes: finding it, and building the scenarios' networks.

Nothing here runs a simulation (that is `simulate.py`). Two scenarios, each a module of
plain SUMO files: the highway (sumo_highway.py: `HighwayLayout`, `HighwayDemand`, two
carriageways as in a highD recording) and the intersection (sumo_urban.py:
`UrbanLayout`, `UrbanDemand`). `write_highway_network` / `write_urban_network` run
`netconvert` on their XML; `write_sumocfg` (sumo_files.py) and `sumo_command` make the
run's config and command line.

Binaries are found via the `sumo` package (eclipse-sumo wheel), then $SUMO_HOME/bin, then
PATH; `find_binary` raises `SumoNotFoundError` saying how to install them.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import subprocess
from pathlib import Path

from cotdrive_jax.data.sumo_files import write_sumocfg, write_xml
from cotdrive_jax.data.sumo_highway import (
    HighwayDemand,
    HighwayLayout,
    highway_network_xml,
    write_highway_routes,
)
from cotdrive_jax.data.sumo_urban import (
    ARMS,
    UrbanDemand,
    UrbanLayout,
    urban_network_xml,
    write_urban_routes,
)

# The scenarios' names are reachable here too (`sumo_scenarios.HighwayLayout`, ...): the
# tests and the simulator's callers use them through this module.
__all__ = ["ARMS", "INSTALL_HINT", "HighwayDemand", "HighwayLayout", "SumoNotFoundError",
           "UrbanDemand", "UrbanLayout", "find_binary", "import_libsumo", "run_tool",
           "sumo_command", "sumo_homes", "sumo_version", "write_highway_network",
           "write_highway_routes", "write_sumocfg", "write_urban_network",
           "write_urban_routes"]

INSTALL_HINT = (
    "install SUMO with `pip install eclipse-sumo libsumo` (or a system SUMO and set "
    "SUMO_HOME to its folder)"
)


class SumoNotFoundError(RuntimeError):
    """SUMO binaries or libsumo could not be found."""


def _sumo_package_home() -> str | None:
    """SUMO_HOME of the eclipse-sumo wheel (`import sumo`), None if not installed."""
    try:
        import sumo  # the eclipse-sumo wheel; why deferred: optional, found only when asked
    except ImportError:
        return None
    home = getattr(sumo, "SUMO_HOME", None)
    return str(home) if home else None


def sumo_homes() -> list[Path]:
    """Candidate SUMO homes, in lookup order: the sumo package, then $SUMO_HOME."""
    homes = []
    pkg = _sumo_package_home()
    if pkg:
        homes.append(Path(pkg))
    env = os.environ.get("SUMO_HOME")
    if env:
        homes.append(Path(env))
    return homes


def find_binary(name: str) -> str:
    """Absolute path of a SUMO binary (`sumo`, `netconvert`, ...)."""
    for home in sumo_homes():
        for cand in (home / "bin" / name, home / "bin" / f"{name}.exe"):
            if cand.is_file() and os.access(cand, os.X_OK):
                return str(cand)
    found = shutil.which(name)
    if found:
        return found
    env = os.environ.get("SUMO_HOME")
    where = f"SUMO_HOME={env!r} has no bin/{name}" if env else "SUMO_HOME is unset"
    raise SumoNotFoundError(
        f"SUMO binary {name!r} not found: the `sumo` python package (eclipse-sumo) is not "
        f"installed or has no binaries, {where}, and {name!r} is not on PATH; "
        f"{INSTALL_HINT}"
    )


def import_libsumo():
    """Import libsumo quietly (its import prints a pyarrow version note to stdout)."""
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import libsumo  # why: optional (the simulator), imported when a run starts
    except ImportError as e:
        raise SumoNotFoundError(f"libsumo is not importable ({e}); {INSTALL_HINT}") from e
    return libsumo


def sumo_version() -> str:
    """SUMO version string of libsumo, e.g. '1.28.0'."""
    libsumo = import_libsumo()
    return str(libsumo.getVersion()[1]).replace("SUMO", "").strip()


def run_tool(args: list[str], cwd: str | os.PathLike | None = None) -> None:
    """Run a SUMO command-line tool; raise with its output on failure."""
    proc = subprocess.run(args, cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(
            f"{Path(args[0]).name} failed (exit {proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
        )


def write_highway_network(layout: HighwayLayout, workdir: Path) -> Path:
    """Plain nodes/edges/connections XML (`highway_network_xml`) -> `highway.net.xml`
    via netconvert."""
    return _netconvert(Path(workdir), "highway", *highway_network_xml(layout))


def write_urban_network(layout: UrbanLayout, workdir: Path) -> Path:
    """The intersection's XML and options (`urban_network_xml`) -> `urban.net.xml` via
    netconvert."""
    nodes, edges, cons, options = urban_network_xml(layout)
    return _netconvert(Path(workdir), "urban", nodes, edges, cons, *options)


def _netconvert(workdir: Path, name: str, nodes, edges, cons, *options: str) -> Path:
    """Write NAME.nod/.edg/.con.xml and build NAME.net.xml from them with netconvert."""
    nod = write_xml(nodes, workdir / f"{name}.nod.xml")
    edg = write_xml(edges, workdir / f"{name}.edg.xml")
    con = write_xml(cons, workdir / f"{name}.con.xml")
    net = workdir / f"{name}.net.xml"
    run_tool([find_binary("netconvert"), "-n", str(nod), "-e", str(edg), "-x", str(con),
              "-o", str(net), "--offset.disable-normalization", "true",
              "--no-turnarounds", "true", *options, "--no-warnings", "true"])
    return net


def sumo_command(cfg: Path, *, lanechange_duration: float | None = None) -> list[str]:
    """The command line for libsumo.start: quiet, single-threaded, deterministic."""
    cmd = [find_binary("sumo"), "-c", str(cfg), "--no-step-log", "true",
           "--no-warnings", "true", "--duration-log.disable", "true",
           "--threads", "1", "--xml-validation", "never"]
    if lanechange_duration:
        # Continuous lane changes (lateral motion over this many seconds) instead of
        # SUMO's default jump to the next lane within one step.
        cmd += ["--lanechange.duration", str(lanechange_duration)]
    return cmd
