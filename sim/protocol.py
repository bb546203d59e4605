"""The `DynamicsModel` protocol shared by ground truth, system identification and learned models.

All arrays are numpy (float64 by default) with a leading batch axis ``B``; ``n`` is the number of
degrees of freedom. Units are SI: rad / m, rad/s / m/s, N·m / N, J.

    tau = H(q) qdd + c(q, qd) + g(q)

- ``mass_matrix(q) -> [B, n, n]``  H(q), symmetric positive definite
- ``coriolis(q, qd) -> [B, n]``    c(q, qd) = C(q, qd) qd (Coriolis and centrifugal)
- ``gravity(q) -> [B, n]``         g(q) = dV/dq
- ``forward(q, qd, tau) -> [B, n]``   qdd = H^-1 (tau - c - g)
- ``inverse(q, qd, qdd) -> [B, n]``   tau
- ``energy(q, qd) -> ([B], [B])``     (kinetic T, potential V)
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class DynamicsModel(Protocol):
    n_dof: int

    def mass_matrix(self, q: np.ndarray) -> np.ndarray: ...

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray: ...

    def gravity(self, q: np.ndarray) -> np.ndarray: ...

    def forward(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray: ...

    def inverse(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray: ...

    def energy(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...
