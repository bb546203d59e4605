"""Suite-wide set-up: Warp's configuration for tests, and a cold Warp kernel cache filled on both cores.

The suite runs on pytest-xdist workers (``-n 2`` in pyproject.toml). Each Warp module compiles on
first use (seconds to tens of seconds cold) and the cache under ``~/.cache/warp`` is shared by the
workers (Warp builds into a private folder and renames it into place, so concurrent builds are
safe). Left to themselves, both workers would compile the same big modules at the same time, and
threads do not help (Warp's code generation is Python, under the GIL). Instead the xdist controller
compiles every module the suite uses first, in one process per core
(``tests/warp_precompile.py``), longest first onto the process with the least work, and the workers
start with a warm cache. With a warm cache this costs the time to load the modules (~5 s).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

# The project's kernel modules and the Newton modules sim evaluates, with their cold compile time
# (seconds, measured on the 2-core Intel Xeon @ 2.00GHz, two at a time): the partition's weights.
WARP_MODULES = {
    "warp_kernels.kernels": 27.8,
    "warp_kernels.network_bwd_kernels": 21.9,
    "warp_kernels.tree_dynamics": 18.5,
    "warp_kernels.row_kernels": 18.0,
    "warp_kernels.lane_dynamics": 14.3,
    "newton._src.solvers.featherstone.kernels": 13.7,
    "warp_kernels.network_kernels": 11.2,
    "newton._src.sim.articulation": 7.8,
    "warp_kernels.hamiltonian_kernels": 2.6,
    "newton._src.sim.inverse_dynamics": 0.4,
    "warp_kernels.fastmath": 0.1,
    "warp_kernels.cholesky": 0.1,
}
COMPILE_PROCESSES = 2  # the CI machine's cores
PRECOMPILE = Path(__file__).with_name("warp_precompile.py")


def _configure_warp() -> None:
    """What every process of the suite (controller and workers) sets before its first Warp use: the
    CLI's settings (quiet Warp, forward-only Newton modules)."""
    from experiments.cli import configure_process

    configure_process()


def partition(costs: dict[str, float], parts: int) -> list[list[str]]:
    """Longest-processing-time-first: each module, longest first, to the part with the least work."""
    loads = [[0.0, []] for _ in range(parts)]
    for name in sorted(costs, key=costs.get, reverse=True):
        part = min(loads, key=lambda p: p[0])
        part[0] += costs[name]
        part[1].append(name)
    return [names for _, names in loads if names]


def _compile_suite_modules() -> float:
    """Compile (or load from the cache) every module of :data:`WARP_MODULES`, one process per part;
    returns the wall time. A module that does not build stops the session with Warp's error."""
    t0 = time.perf_counter()
    procs = [
        subprocess.Popen(
            [sys.executable, str(PRECOMPILE), *names],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for names in partition(WARP_MODULES, COMPILE_PROCESSES)
    ]
    for proc in procs:
        out, err = proc.communicate()
        if proc.returncode != 0:
            raise RuntimeError(f"Warp pre-compile {proc.args[2:]} failed (exit {proc.returncode}):\n{err}")
    return time.perf_counter() - t0


def pytest_configure(config) -> None:
    if hasattr(config, "workerinput"):  # an xdist worker: the controller has filled the cache
        _configure_warp()
        return
    if getattr(config.option, "numprocesses", None):  # the xdist controller
        config._warp_compile_s = _compile_suite_modules()
    _configure_warp()


def pytest_report_header(config) -> str | None:
    wall = getattr(config, "_warp_compile_s", None)
    if wall is None:
        return None
    n = len(WARP_MODULES)
    return f"warp: {n} kernel modules ready in {wall:.1f} s ({COMPILE_PROCESSES} compile processes)"
