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

from collections.abc import Sequence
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


# ---------------------------------------------------------------------------------------------- one state
# A controller evaluates its model at one state per 2 ms tick, where numpy's per-call overhead (~1 us a
# call at n <= 7) and batch bookkeeping would dominate. A model may offer these two single-state
# methods on lists of floats (the Warp-backed learned models do: one captured kernel call each); the
# functions below use them where they exist and compose the batched protocol otherwise.


def kinetic_energy_at(h: Sequence[Sequence[float]], qd: Sequence[float]) -> float:
    """``1/2 qd^T H qd`` (J) for one state's ``H`` rows (n floats each) and ``qd`` (n floats), in plain
    Python loops (a tick's few numbers: generator expressions and ``zip`` cost microseconds here)."""
    t = 0.0
    for i in range(len(qd)):
        row, acc = h[i], 0.0
        for j in range(len(qd)):
            acc += row[j] * qd[j]
        t += qd[i] * acc
    return 0.5 * t


def kinetic_energy_batch(h: np.ndarray, qd: np.ndarray) -> np.ndarray:
    """:func:`kinetic_energy_at` at B states, ``h [B, n, n]``, ``qd [B, n]`` -> ``[B]`` (J): the same
    operations in the same order, elementwise, so a state gives the same bits alone and in any batch
    (an ``einsum``'s summation order depends on the batch size)."""
    n = qd.shape[-1]
    t = np.zeros(qd.shape[:-1])
    for i in range(n):
        acc = np.zeros(qd.shape[:-1])
        for j in range(n):
            acc = acc + h[..., i, j] * qd[..., j]
        t = t + qd[..., i] * acc
    return 0.5 * t


def inverse_at(model: DynamicsModel, q: list[float], qd: list[float], qdd: list[float]) -> list[float]:
    """``tau`` (n floats) at one state (n floats each): ``model.inverse_at`` if the model has it, else
    :func:`batched_inverse_at`."""
    fast = getattr(model, "inverse_at", None)
    return batched_inverse_at(model, q, qd, qdd) if fast is None else fast(q, qd, qdd)


def batched_inverse_at(
    model: DynamicsModel, q: list[float], qd: list[float], qdd: list[float]
) -> list[float]:
    """``tau`` at one state by the model's batched ``inverse`` (B = 1)."""
    return model.inverse(np.array([q]), np.array([qd]), np.array([qdd]))[0].tolist()


def terms_at(
    model: DynamicsModel, q: list[float], qd: list[float], qd_energy: list[float]
) -> tuple[Sequence[Sequence[float]], Sequence[float], float, float]:
    """``(A, b, T, V)`` at one state: the inverse model's affine form ``inverse(q, qd, qdd) = A qdd + b``
    (``A [n][n]``: H for a model without an actuator map; ``b = inverse(q, qd, 0)``; rows and ``b``
    are sequences of floats: lists or tuples) and the energy
    ``T(q, qd_energy)``, ``V(q)`` (J). ``model.terms_at`` if the model has it (one evaluation), else
    :func:`batched_terms_at`."""
    fast = getattr(model, "terms_at", None)
    return batched_terms_at(model, q, qd, qd_energy) if fast is None else fast(q, qd, qd_energy)


def batched_terms_at(
    model: DynamicsModel, q: list[float], qd: list[float], qd_energy: list[float]
) -> tuple[list[list[float]], list[float], float, float]:
    """:func:`terms_at` by the batched protocol at one state (:func:`batched_terms`: the model's
    ``terms_batch`` where it has one, so one state and a fleet's batch give the same numbers)."""
    a, b, t, v = batched_terms(model, np.array([q]), np.array([qd]), np.array([qd_energy]))
    return a[0].tolist(), b[0].tolist(), float(t[0]), float(v[0])


def batched_terms(
    model: DynamicsModel, q: np.ndarray, qd: np.ndarray, qd_energy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(A [B, n, n], b [B, n], T [B], V [B])`` of :func:`terms_at` at B states ``[B, n]`` (a fleet's):
    ``model.terms_batch`` if the model has it (one evaluation), else :func:`protocol_terms`."""
    fast = getattr(model, "terms_batch", None)
    return protocol_terms(model, q, qd, qd_energy) if fast is None else fast(q, qd, qd_energy)


def protocol_terms(
    model: DynamicsModel, q: np.ndarray, qd: np.ndarray, qd_energy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`batched_terms` by the batched protocol: one ``inverse`` at the (n + 1) B states with
    accelerations 0, e_1 .. e_n (A's columns are the differences to b) and one ``energy`` at
    ``(q, qd_energy)``. One implementation for one state (:func:`batched_terms_at`) and for a fleet's
    states, so both give the same numbers."""
    q, qd = np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64)
    k, n = q.shape
    acc = np.vstack([np.zeros(n), np.eye(n)])  # [n + 1, n]
    rows = model.inverse(np.repeat(q, n + 1, 0), np.repeat(qd, n + 1, 0), np.tile(acc, (k, 1)))
    rows = np.asarray(rows, dtype=np.float64).reshape(k, n + 1, n)
    b = rows[:, 0]
    a = (rows[:, 1:] - b[:, None, :]).swapaxes(1, 2)  # a[:, i, j] = rows[:, 1 + j, i] - b[:, i]
    t, v = model.energy(q, np.asarray(qd_energy, dtype=np.float64))
    return a, b, np.asarray(t, dtype=np.float64), np.asarray(v, dtype=np.float64)
