"""Base class of every learned model, and its numpy ``DynamicsModel`` views.

A :class:`StackedModel` holds S seeds at once. Its torch API works on ``[S, B, n]`` tensors
(a ``[B, n]`` input is broadcast to every seed) and is what losses, training, rollouts and metrics use:

- ``inverse_t(q, qd, qdd) -> tau``, ``forward_t(q, qd, tau) -> (qdd, valid [S,B] bool)``
- ``mass_matrix_t(q) -> [S,B,n,n]``, ``gravity_t(q)``, ``coriolis_t(q, qd)``, ``energy_t(q, qd) -> (T, V)``
- native state for rollouts: ``coords`` is ``"qd"`` (Lagrangian, FF-NN: state ``(q, qd)``) or ``"p"``
  (Hamiltonian: state ``(q, p)``); ``to_native(q, qd)``, ``velocity(q, v)``, ``rhs_t(q, v, tau) ->
  (qdot, vdot, valid)``.

Components default to the paper's "f^-1 at structured points" rule, which is exact for any model
that is linear in qdd and quadratic in qd: ``g = f^-1(q, 0, 0)``, ``c = f^-1(q, qd, 0) - g``,
``H e_i = f^-1(q, 0, e_i) - g``. Structured models override them with their own closed forms.

numpy views implementing :class:`sim.protocol.DynamicsModel` (float64 numpy out), by ``model.dynamics``:
one seed (``dynamics(seed_index)``, ``[B, n]`` in and out) or all (``dynamics()``, ``[B, n]`` or
``[S, B, n]`` in, ``[S, B, n]`` out). Each model returns its own fastest path (the structured models
their Warp control call, the FF-NN plain numpy, friction / actuator wrappers around their inner
model's: :mod:`learners.models.views`); the default here is the torch model itself:
- :class:`SeedDynamics`: one seed (evaluates all S seeds in one batched call and returns the one).
- :class:`StackedDynamics`: all seeds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from learners.errors import SingularHessianError


class StackedModel(torch.nn.Module):
    """Common machinery; subclasses implement ``inverse_t``, ``forward_t`` and the energies."""

    name = "base"
    coords = "qd"
    has_energy = True

    def __init__(self, n_dof: int, seeds: Sequence[int], dtype: torch.dtype = torch.float32):
        super().__init__()
        self.n_dof = int(n_dof)
        self.seeds = [int(s) for s in seeds]
        self.S = len(self.seeds)
        self.dtype = dtype

    # ---- helpers -------------------------------------------------------------------------
    def _t(self, x) -> torch.Tensor:
        """Tensor of the model's dtype with a leading seed axis (``[B,n]`` broadcast to ``[S,B,n]``)."""
        x = torch.as_tensor(x, dtype=self.dtype)
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.S, *x.shape)
        return x

    def fit_scales(self, arrays: dict[str, np.ndarray]) -> None:
        """Set fixed input/output scalings from training data (no-op unless overridden)."""

    # ---- structured points (generic) --------------------------------------------------------
    def gravity_t(self, q: torch.Tensor) -> torch.Tensor:
        z = torch.zeros_like(q)
        return self.inverse_t(q, z, z)

    def coriolis_t(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        z = torch.zeros_like(q)
        return self.inverse_t(q, qd, z) - self.inverse_t(q, z, z)

    def mass_matrix_t(self, q: torch.Tensor) -> torch.Tensor:
        n = self.n_dof
        S, B, _ = q.shape
        z = torch.zeros_like(q)
        eye = torch.eye(n, dtype=q.dtype)
        # evaluate f^-1(q, 0, e_i) for all i in one batch of size n*B
        qq = q.repeat_interleave(n, dim=1)
        ee = eye.repeat(B, 1).unsqueeze(0).expand(S, B * n, n)
        cols = self.inverse_t(qq, torch.zeros_like(qq), ee).reshape(S, B, n, n)  # [..., i, :] = H e_i
        g = self.inverse_t(q, z, z)
        return (cols - g.unsqueeze(2)).transpose(2, 3)

    def inertial_t(self, q: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        """Inertial torque ``H(q) qdd = f^-1(q, 0, qdd) - g``."""
        z = torch.zeros_like(q)
        return self.inverse_t(q, z, qdd) - self.inverse_t(q, z, z)

    # ---- native rollout coordinates (Lagrangian default) ------------------------------------
    def to_native(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        return qd

    def velocity(self, q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return v

    def rhs_t(self, q: torch.Tensor, v: torch.Tensor, tau: torch.Tensor):
        qdd, valid = self.forward_t(q, v, tau)
        return v, qdd, valid

    def energy_t(self, q: torch.Tensor, qd: torch.Tensor):
        raise NotImplementedError

    # ---- numpy views -----------------------------------------------------------------------
    def dynamics(self, seed_index: int | None = None):
        """A float64 numpy ``DynamicsModel``: one seed (``[B,n]`` out) or, with ``None``, all
        (``[S,B,n]``). Models with a faster single-state path override this (module docstring)."""
        return StackedDynamics(self) if seed_index is None else SeedDynamics(self, seed_index)


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().to(torch.float64).cpu().numpy()


class StackedDynamics:
    """All seeds of a :class:`StackedModel` as a numpy DynamicsModel with a leading seed axis.

    ``forward`` raises :class:`SingularHessianError` (with the per-sample ``mask``) when the model's
    forward map is undefined at some samples (black-box Lagrangian); ``forward_checked`` returns
    ``(qdd, valid)`` instead, with NaN rows exactly where ``valid`` is False.
    """

    def __init__(self, model: StackedModel):
        self.model = model
        self.n_dof = model.n_dof

    def _out(self, x: torch.Tensor) -> np.ndarray:
        return _np(x)

    def _in(self, x) -> torch.Tensor:
        return self.model._t(np.asarray(x, dtype=np.float64))

    def mass_matrix(self, q):
        with torch.no_grad():
            return self._out(self.model.mass_matrix_t(self._in(q)))

    def coriolis(self, q, qd):
        with torch.no_grad():
            return self._out(self.model.coriolis_t(self._in(q), self._in(qd)))

    def gravity(self, q):
        with torch.no_grad():
            return self._out(self.model.gravity_t(self._in(q)))

    def inverse(self, q, qd, qdd):
        with torch.no_grad():
            return self._out(self.model.inverse_t(self._in(q), self._in(qd), self._in(qdd)))

    def forward_checked(self, q, qd, tau):
        with torch.no_grad():
            qdd, valid = self.model.forward_t(self._in(q), self._in(qd), self._in(tau))
        return self._out(qdd), self._out(valid).astype(bool)

    def forward(self, q, qd, tau):
        qdd, valid = self.forward_checked(q, qd, tau)
        if not valid.all():
            bad = np.argwhere(~valid)
            raise SingularHessianError(
                f"{self.model.name}: the Hessian d2L/dqd2 is singular or indefinite at {len(bad)} of "
                f"{valid.size} samples (first [seed, sample] indices: {bad[:5].tolist()}); "
                "use forward_checked() for the per-sample mask",
                mask=self._squeeze_mask(~valid),
            )
        return qdd

    def _squeeze_mask(self, m):
        return m

    def energy(self, q, qd):
        with torch.no_grad():
            T, V = self.model.energy_t(self._in(q), self._in(qd))
        return self._out(T), self._out(V)


class SeedDynamics(StackedDynamics):
    """Seed ``seed_index`` of a :class:`StackedModel` as a numpy DynamicsModel (``[B, n]`` in/out).

    Evaluates all S seeds (one batched call) and returns the requested one.
    """

    def __init__(self, model: StackedModel, seed_index: int):
        super().__init__(model)
        if not -model.S <= seed_index < model.S:
            raise IndexError(f"seed index {seed_index} out of range for {model.S} seeds")
        self.seed_index = seed_index

    def _in(self, x) -> torch.Tensor:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2:
            raise ValueError(f"expected a [B, n] array, got shape {x.shape}")
        return self.model._t(x)

    def _out(self, x: torch.Tensor) -> np.ndarray:
        return _np(x[self.seed_index])

    def _squeeze_mask(self, m):
        return m
