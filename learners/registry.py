"""Registry of model names -> constructors (one name per model of the paper).

``build_model(name, n_dof, seeds, **options)`` returns a :class:`learners.models.base.StackedModel`.
Options understood by the networks: ``width, depth, activation, continuous`` (per joint, sin/cos
features), ``dtype``; structured models also ``alpha`` (softplus shift), ``eps``, ``shared_trunk``,
``use_warp``; ``sysid`` takes ``system`` ("pendulum2": the paper's planar chain; any other name or robot file
``sim.load_system`` knows: the kinematic tree of its Newton model, :mod:`learners.sysid_tree`),
``ridge``, ``consistent`` (physically consistent fit), ``friction`` (viscous columns; default: off
for pendulum2, on for a tree whose system has damping), ``theta0``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from learners.errors import UnknownModelError
from learners.models.base import StackedModel

MODEL_NAMES = ("delan-structured", "delan-blackbox", "hnn-structured", "hnn-blackbox", "ffnn", "sysid")
NETWORK_OPTIONS = ("width", "depth", "activation", "continuous", "dtype")
STRUCTURED_OPTIONS = ("alpha", "eps", "shared_trunk", "use_warp")


def _pick(options: dict, keys: Sequence[str]) -> dict:
    return {k: options[k] for k in keys if k in options and options[k] is not None}


def build_model(name: str, n_dof: int, seeds: Sequence[int], **options) -> StackedModel:
    """Construct model ``name`` for ``n_dof`` joints with one weight set per seed in ``seeds``."""
    if name not in MODEL_NAMES:
        raise UnknownModelError(f"unknown model {name!r}; known: {', '.join(MODEL_NAMES)}")
    if isinstance(options.get("dtype"), str):
        options["dtype"] = getattr(torch, options["dtype"])
    net = _pick(options, NETWORK_OPTIONS)
    if name == "delan-structured":
        from learners.models.structured import StructuredLagrangian

        return StructuredLagrangian(n_dof, seeds, **net, **_pick(options, STRUCTURED_OPTIONS))
    if name == "hnn-structured":
        from learners.models.structured import StructuredHamiltonian

        return StructuredHamiltonian(n_dof, seeds, **net, **_pick(options, STRUCTURED_OPTIONS))
    if name == "delan-blackbox":
        from learners.models.blackbox import BlackBoxLagrangian

        return BlackBoxLagrangian(n_dof, seeds, **net)
    if name == "hnn-blackbox":
        from learners.models.blackbox import BlackBoxHamiltonian

        return BlackBoxHamiltonian(n_dof, seeds, **net)
    if name == "ffnn":
        from learners.models.ffnn import FeedForward

        return FeedForward(n_dof, seeds, **net)
    from learners.errors import ConfigError
    from learners.sysid import SystemIdentification, pendulum2_chain

    system = options.get("system", "pendulum2")
    friction = options.get("friction")
    if system == "pendulum2":  # the planar chain: its theta0 reproduces the paper's data exactly
        description, theta0 = pendulum2_chain(friction=bool(friction))
    else:  # any system sim.load_system knows: the kinematic tree of its Newton model
        from learners.sysid_tree import tree_from_system

        # default (friction None): viscous columns where the system has damping
        description = tree_from_system(system, friction=None if friction is None else bool(friction))
        theta0 = description.theta0
    if description.n_dof != n_dof:
        raise ConfigError(f"sysid: system {system!r} has {description.n_dof} DoF, not {n_dof}")
    if options.get("theta0") is not None:
        theta0 = options["theta0"]
    return SystemIdentification(
        description,
        theta0,
        seeds,
        dtype=torch.float64,
        ridge=float(options.get("ridge", 1e-6)),
        consistent=bool(options.get("consistent", False)),
    )
