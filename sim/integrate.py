"""Integrators and input checks for any :class:`sim.protocol.DynamicsModel` (numpy, float64)."""

from __future__ import annotations

import numpy as np

from sim.errors import DivergenceError, NonFiniteError, ShapeError
from sim.protocol import DynamicsModel


def check_batch(name: str, x: np.ndarray, n: int, like: np.ndarray | None = None) -> np.ndarray:
    """Return ``x`` as a float64 ``[B, n]`` array, or raise a named :class:`ShapeError`/`NonFiniteError`.

    ``like`` (already checked) fixes the batch size ``B``.
    """
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != n:
        raise ShapeError(f"{name} must have shape [B, {n}], got {list(a.shape)}")
    if like is not None and a.shape[0] != like.shape[0]:
        raise ShapeError(f"{name} has batch size {a.shape[0]}, expected {like.shape[0]}")
    if not np.isfinite(a).all():
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise NonFiniteError(f"{name} holds a non-finite value at index {list(idx)}")
    return a


def rk4_step(
    model: DynamicsModel, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """One classical RK4 step of ``(q, qd)' = (qd, model.forward(q, qd, tau))`` with tau held.

    Shapes ``[B, n]``; returns the new ``(q, qd)``.
    """
    k1q, k1v = qd, model.forward(q, qd, tau)
    k2q, k2v = qd + 0.5 * dt * k1v, model.forward(q + 0.5 * dt * k1q, qd + 0.5 * dt * k1v, tau)
    k3q, k3v = qd + 0.5 * dt * k2v, model.forward(q + 0.5 * dt * k2q, qd + 0.5 * dt * k2v, tau)
    k4q, k4v = qd + dt * k3v, model.forward(q + dt * k3q, qd + dt * k3v, tau)
    q_out = q + dt / 6.0 * (k1q + 2.0 * k2q + 2.0 * k3q + k4q)
    qd_out = qd + dt / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    return q_out, qd_out


def rollout_rk4(
    model: DynamicsModel,
    q0: np.ndarray,
    qd0: np.ndarray,
    tau: np.ndarray,
    dt: float,
    substeps: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """RK4 rollout with zero-order-hold torque.

    Args:
        q0, qd0: ``[B, n]``; tau: ``[B, T, n]``; dt: step (s); substeps: RK4 steps per step.

    Returns:
        ``(q, qd)`` each ``[B, T + 1, n]``.

    Raises:
        DivergenceError: the state became non-finite (names the step and the first sample).
    """
    n = model.n_dof
    q = check_batch("q0", q0, n)
    qd = check_batch("qd0", qd0, n, like=q)
    tau = np.asarray(tau, dtype=np.float64)
    if tau.ndim != 3 or tau.shape[0] != q.shape[0] or tau.shape[2] != n:
        raise ShapeError(f"tau must have shape [{q.shape[0]}, T, {n}], got {list(tau.shape)}")
    if not np.isfinite(tau).all():
        raise NonFiniteError("tau holds a non-finite value")
    if dt <= 0 or substeps < 1:
        raise ValueError(f"dt must be > 0 and substeps >= 1, got dt={dt}, substeps={substeps}")
    steps = tau.shape[1]
    qs = np.empty((q.shape[0], steps + 1, n))
    qds = np.empty_like(qs)
    qs[:, 0], qds[:, 0] = q, qd
    h = dt / substeps
    for t in range(steps):
        for _ in range(substeps):
            try:
                q, qd = rk4_step(model, q, qd, tau[:, t], h)
            except NonFiniteError as exc:
                raise DivergenceError(f"rollout became non-finite in step {t} ({exc})") from exc
        finite = np.isfinite(q).all(axis=1) & np.isfinite(qd).all(axis=1)
        if not finite.all():
            raise DivergenceError(
                f"rollout became non-finite in step {t} (first sample {int(np.argmin(finite))})"
            )
        qs[:, t + 1], qds[:, t + 1] = q, qd
    return qs, qds
