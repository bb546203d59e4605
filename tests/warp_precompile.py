"""Compile (or load from the cache) the Warp modules named on the command line, in this process.

``python tests/warp_precompile.py MODULE...`` -- what ``tests/conftest.py`` runs, one process per
core, before the xdist workers start: Warp's code generation is Python and holds the GIL, so only
processes compile in parallel. Prints one ``module seconds`` line per module; exits non-zero (with
Warp's error) when a module does not build.
"""

from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def compile_modules(names: list[str]) -> dict[str, float]:
    """Import and load each module of ``names`` on the CPU; returns the seconds each took."""
    sys.path.insert(0, str(ROOT))
    import warp as wp

    from experiments.cli import configure_process
    from sim.newton_options import apply_requested

    configure_process()  # the CLI's and the workers' settings: the same module hashes
    for name in names:
        importlib.import_module(name)
    apply_requested()  # the Newton modules are imported now: their options must be set before loading
    seconds = {}
    for name in names:
        t0 = time.perf_counter()
        wp.force_load(device="cpu", modules=[wp.get_module(name)])
        seconds[name] = time.perf_counter() - t0
    return seconds


if __name__ == "__main__":
    for module, s in compile_modules(sys.argv[1:]).items():
        print(f"{module} {s:.1f}", flush=True)
