"""The Newton Warp modules that :mod:`sim` evaluates, and their forward-only compilation.

:class:`sim.newton_system.NewtonSystem` evaluates Newton's forward kinematics and passive inverse
dynamics (``eval_fk``, ``eval_inverse_dynamics_passive``) and never differentiates through them, so
it needs none of the adjoint code Warp generates for Newton's modules by default.
:func:`use_forward_only_newton` turns Warp's ``enable_backward`` off for exactly these modules,
which cuts their first-use compile about 3.5x (measured on this project's 2-core Xeon, cold cache:
articulation 22.3 -> 5.2 s, featherstone kernels 45.9 -> 13.3 s) with bit-identical forward results.

It changes those Newton modules for the whole process (a program that also differentiates through
them would lose their adjoints), so nothing calls it on import: the programs that own their process
call it -- the ``delan`` CLI, the benchmarks and the test suite. A call before Newton is imported
costs nothing: the setting is applied when sim first builds a Newton model
(:func:`apply_requested`, called by :class:`sim.newton_system.NewtonSystem`).
"""

from __future__ import annotations

import importlib
import sys

NEWTON_MODULES = (
    "newton._src.sim.articulation",
    "newton._src.solvers.featherstone.kernels",
    "newton._src.sim.inverse_dynamics",
)
_requested = False


def use_forward_only_newton() -> None:
    """Compile the Newton modules of :data:`NEWTON_MODULES` without adjoints (idempotent): now if
    Newton is imported, else when sim first builds a Newton model.

    Raises:
        ImportError: a module of the list is gone (a Newton release moved it): update the list.
    """
    global _requested
    _requested = True
    if "newton" in sys.modules:
        apply_requested()


def apply_requested() -> None:
    """Apply :func:`use_forward_only_newton` if this process asked for it (before Newton compiles)."""
    if not _requested:
        return
    import warp as wp

    for name in NEWTON_MODULES:
        importlib.import_module(name)
        options = wp.get_module(name).options
        if options.get("enable_backward", True):
            options["enable_backward"] = False
