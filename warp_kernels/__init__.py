"""Warp kernels and thin launchers: batched DeLaN/HNN dynamics, RK4 rollouts, gradients (bottom layer).

The names of ``__all__`` are the package's front door: :class:`StructuredModel` (forward, inverse,
energy and their VJPs on ``wp.array`` s ``[S, B, n]``), :class:`MLPSpec` and the parameter layout,
:func:`rollout` / :func:`rollout_vjp` / :func:`rollout_closed_loop` / :func:`prepare_rollout`.
Plain ``wp.array`` s in and out: nothing here imports torch or Newton.

The exports are imported eagerly: Warp is this package's one dependency, and a lazy (PEP 562)
export of the function :func:`rollout` could not shadow the submodule :mod:`warp_kernels.rollout` of
the same name once that is imported. So ``warp_kernels.rollout`` is the function; the module's other
names come with ``from warp_kernels.rollout import ...``. Importing defines the kernels; Warp
compiles a kernel module on its first launch.
"""

from __future__ import annotations

from warp_kernels.errors import KernelError, KernelShapeError
from warp_kernels.rollout import (
    METHODS,
    Controller,
    prepare_rollout,
    rollout,
    rollout_closed_loop,
    rollout_vjp,
)
from warp_kernels.spec import ACTIVATIONS, MAX_DOF, MLPSpec, param_names, param_shapes
from warp_kernels.structured import KINDS, StructuredModel

__all__ = [
    "ACTIVATIONS",
    "KINDS",
    "MAX_DOF",
    "METHODS",
    "Controller",
    "KernelError",
    "KernelShapeError",
    "MLPSpec",
    "StructuredModel",
    "param_names",
    "param_shapes",
    "prepare_rollout",
    "rollout",
    "rollout_closed_loop",
    "rollout_vjp",
]
