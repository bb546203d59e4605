"""Registry of model names -> constructors (one name per model of the paper).

``build_model(name, n_dof, seeds, **options)`` returns a :class:`learners.models.base.StackedModel`.
Options understood by the networks: ``width, depth, activation, continuous`` (per joint, sin/cos
features), ``dtype``; structured models also ``alpha`` (softplus shift), ``eps``, ``shared_trunk``,
``use_warp``; ``sysid`` takes ``system`` (only "pendulum2" has a chain description), ``ridge``,
``consistent`` (physically consistent fit), ``friction`` (viscous columns).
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
    if system != "pendulum2":
        raise ConfigError(f"sysid has a kinematic-chain description only for 'pendulum2', not {system!r}")
    chain, theta0 = pendulum2_chain(friction=bool(options.get("friction", False)))
    if options.get("theta0") is not None:
        theta0 = options["theta0"]
    return SystemIdentification(
        chain,
        theta0,
        seeds,
        dtype=torch.float64,
        ridge=float(options.get("ridge", 1e-6)),
        consistent=bool(options.get("consistent", False)),
    )
