"""``ffnn``: the paper's feed-forward baseline, two separate stacked networks.

forward net:  [z(q), qd, tau] -> qdd        inverse net:  [z(q), qd, qdd] -> tau
The two nets share nothing, so forward and inverse need not be consistent (the paper's point).
Components use "f^-1 at structured points" (see :mod:`learners.models.base`); ``energy`` raises
:class:`learners.errors.EnergyNotAvailableError`. ``dynamics(k)`` is the numpy view of seed k
(:class:`learners.models.views.FeedForwardDynamics`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from learners.errors import EnergyNotAvailableError
from learners.models.base import StackedModel
from learners.models.views import FeedForwardDynamics
from learners.nets import FeatureTransform, StackedMLP, seed_generators


class FeedForward(StackedModel):
    name = "ffnn"
    coords = "qd"
    has_energy = False

    def __init__(
        self,
        n_dof: int,
        seeds: Sequence[int],
        width: int = 64,
        depth: int = 2,
        activation: str = "tanh",
        continuous: Sequence[bool] | None = None,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__(n_dof, seeds, dtype)
        self.features = FeatureTransform(continuous if continuous is not None else [False] * n_dof)
        gens = seed_generators(self.seeds)
        d = self.features.dim + 2 * n_dof
        self.forward_net = StackedMLP(d, n_dof, width, depth, activation, gens, dtype)
        self.inverse_net = StackedMLP(d, n_dof, width, depth, activation, gens, dtype)
        self.config = dict(
            width=width, depth=depth, activation=activation, continuous=self.features.continuous
        )

    def fit_scales(self, arrays: dict[str, np.ndarray]) -> None:
        ones = np.ones(self.features.dim)

        def sd(k):
            s = np.std(arrays[k], axis=0)
            return np.where(s > 0, s, 1.0)

        self.forward_net.set_scales(np.concatenate([ones, sd("qd"), sd("tau")]), sd("qdd"))
        self.inverse_net.set_scales(np.concatenate([ones, sd("qd"), sd("qdd")]), sd("tau"))

    def forward_t(self, q, qd, tau):
        q, qd, tau = self._t(q), self._t(qd), self._t(tau)
        z, _ = self.features.transform(q)
        qdd = self.forward_net(torch.cat([z, qd, tau], -1))
        return qdd, torch.isfinite(qdd).all(-1)

    def inverse_t(self, q, qd, qdd):
        q, qd, qdd = self._t(q), self._t(qd), self._t(qdd)
        z, _ = self.features.transform(q)
        return self.inverse_net(torch.cat([z, qd, qdd], -1))

    def dynamics(self, seed_index: int | None = None) -> FeedForwardDynamics:
        """The float64 numpy DynamicsModel of one seed (or all): the two networks in plain numpy
        (:class:`learners.models.views.FeedForwardDynamics`: a snapshot of the weights)."""
        return FeedForwardDynamics(self, seed_index)

    def energy_t(self, q, qd):
        raise EnergyNotAvailableError(
            "ffnn (feed-forward baseline) has no energy model: it learns forward and inverse maps only"
        )
