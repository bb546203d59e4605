"""The emulated plant: a DynamicsModel integrated with RK4 substeps, stick-slip friction per substep.

Per substep of length ``h = T / substeps`` (actuator command ``u_eff`` held over the tick):

    tau_m = actuator.force(u_eff, qd)                       # motor law, back-EMF at the current qd
    f, qd, stuck = friction.resolve(forward, q, qd, tau_m)  # Karnopp: stuck joints get qd = 0
    (q, qd) <- RK4(q, qd; qdd = forward(q, qd, tau_m + f), h)
    q[stuck] <- q_before[stuck];  qd[stuck] <- 0            # a stuck joint does not creep

``forward`` is the plant model (default: the system's closed-form ``analytic()`` model, or the Newton
system itself for ``wam4``). For 2-DoF models of the form shared by the Furuta pendulum and the
cart-pole -- ``H = [[h0 + h1 sin² q2, b cos q2], [b cos q2, d]]``, ``g = [0, k sin q2]``, viscous D --
:class:`FastQ2Model` identifies those five constants from the model itself (checked to 1e-9 against
``model.forward`` at random states, else not used) and evaluates the same dynamics in scalar Python,
about 20x cheaper per call than batched numpy at B = 1. That is what makes the emulator run faster
than real time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hil_emulator.blocks import Actuator, StickSlipFriction
from sim.errors import NonFiniteError

FAST_FIT_RTOL = 1e-9  # relative agreement FastQ2Model must reach with the model it replaces


class FastQ2Model:
    """Scalar closed form of a 2-DoF model whose H and g depend on q2 only (see module docstring).

    Coriolis from the Christoffel symbols: ``c1 = 2 h1 s c qd1 qd2 - b s qd2²``,
    ``c2 = -h1 s c qd1²`` (``s, c = sin q2, cos q2``).
    """

    def __init__(self, h0: float, h1: float, b: float, d: float, k: float, damping: np.ndarray):
        self.h0, self.h1, self.b, self.d, self.k = h0, h1, b, d, k
        self.d1, self.d2 = float(damping[0]), float(damping[1])
        self.n_dof = 2

    @classmethod
    def identify(cls, model) -> FastQ2Model | None:
        """Fit the constants from ``model.mass_matrix``/``gravity``; None if the model is not of this form."""
        if getattr(model, "n_dof", None) != 2:
            return None
        try:
            q2 = np.array([0.0, 0.7, 1.9, -2.4])
            q = np.stack([np.array([0.3, -1.1, 2.0, 0.4]), q2], -1)
            H = model.mass_matrix(q)
            g = model.gravity(q)
            s = np.sin(q2)
            h0, h1 = float(H[0, 0, 0]), float(H[1, 0, 0] - H[0, 0, 0]) / s[1] ** 2
            b, d = float(H[0, 0, 1]), float(H[0, 1, 1])
            k = float(g[1, 1] / s[1])
            damping = np.asarray(getattr(model, "damping", np.zeros(2)), dtype=np.float64)
            fast = cls(h0, h1, b, d, k, damping)
            rng = np.random.default_rng(0)
            qs, qds, taus = rng.normal(size=(8, 2)) * 2, rng.normal(size=(8, 2)) * 3, rng.normal(size=(8, 2))
            ref = model.forward(qs, qds, taus)
            got = np.array([fast.accel(*qs[i], *qds[i], *taus[i]) for i in range(8)])
            if not np.allclose(got, ref, rtol=FAST_FIT_RTOL, atol=FAST_FIT_RTOL * np.abs(ref).max()):
                return None
            return fast
        except Exception:  # any model that does not fit this form simply gets the generic path
            return None

    def accel(self, q1: float, q2: float, v1: float, v2: float, t1: float, t2: float) -> tuple[float, float]:
        s, c = math.sin(q2), math.cos(q2)
        h1sc = self.h1 * s * c
        H11 = self.h0 + self.h1 * s * s
        H12 = self.b * c
        H22 = self.d
        r1 = t1 - (2.0 * h1sc * v1 * v2 - self.b * s * v2 * v2) - self.d1 * v1
        r2 = t2 + h1sc * v1 * v1 - self.k * s - self.d2 * v2
        det = H11 * H22 - H12 * H12
        return (H22 * r1 - H12 * r2) / det, (H11 * r2 - H12 * r1) / det

    def forward1(self, q, qd, tau) -> tuple[float, float]:
        return self.accel(q[0], q[1], qd[0], qd[1], tau[0], tau[1])

    def minv1(self, q) -> tuple[tuple[float, float], tuple[float, float]]:
        s, c = math.sin(q[1]), math.cos(q[1])
        H11, H12, H22 = self.h0 + self.h1 * s * s, self.b * c, self.d
        det = H11 * H22 - H12 * H12
        return (H22 / det, -H12 / det), (-H12 / det, H11 / det)

    def rk4(self, q, qd, tau, h: float) -> tuple[list[float], list[float]]:
        """One RK4 step of length ``h`` with ``tau`` held; sequences of 2 floats in and out."""
        q1, q2, v1, v2 = float(q[0]), float(q[1]), float(qd[0]), float(qd[1])
        t1, t2 = float(tau[0]), float(tau[1])
        f = self.accel
        a1, a2 = f(q1, q2, v1, v2, t1, t2)
        hh = 0.5 * h
        b1, b2 = f(q1 + hh * v1, q2 + hh * v2, v1 + hh * a1, v2 + hh * a2, t1, t2)
        k2q1, k2q2 = v1 + hh * a1, v2 + hh * a2
        c1, c2 = f(q1 + hh * k2q1, q2 + hh * k2q2, v1 + hh * b1, v2 + hh * b2, t1, t2)
        k3q1, k3q2 = v1 + hh * b1, v2 + hh * b2
        d1, d2 = f(q1 + h * k3q1, q2 + h * k3q2, v1 + h * c1, v2 + h * c2, t1, t2)
        k4q1, k4q2 = v1 + h * c1, v2 + h * c2
        h6 = h / 6.0
        return (
            [
                q1 + h6 * (v1 + 2.0 * k2q1 + 2.0 * k3q1 + k4q1),
                q2 + h6 * (v2 + 2.0 * k2q2 + 2.0 * k3q2 + k4q2),
            ],
            [v1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1), v2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)],
        )


class _GenericStepper:
    """RK4 through any DynamicsModel at batch size 1 (``sim.integrate.rk4_step``)."""

    def __init__(self, model):
        self.model = model
        self.n_dof = model.n_dof

    def forward1(self, q, qd, tau) -> np.ndarray:
        return self.model.forward(np.asarray(q)[None], np.asarray(qd)[None], np.asarray(tau)[None])[0]

    def minv1(self, q) -> np.ndarray:
        return np.linalg.inv(self.model.mass_matrix(np.asarray(q)[None])[0])

    def rk4(self, q, qd, tau, h: float) -> tuple[list[float], list[float]]:
        from sim.integrate import rk4_step

        qn, qdn = rk4_step(self.model, np.asarray(q)[None], np.asarray(qd)[None], np.asarray(tau)[None], h)
        return qn[0].tolist(), qdn[0].tolist()


@dataclass
class Plant:
    """Plant state ``q, qd`` ``[n]`` and its integration (see the module docstring for the update).

    ``model``: the DynamicsModel; ``substeps``: RK4 steps per 2 ms tick; ``friction``: optional
    :class:`StickSlipFriction`; ``fast``: use :class:`FastQ2Model` when the model fits it.
    After ``step``: ``tau_applied`` is the actuator force of the last substep and ``stuck`` the mask.
    """

    model: object
    q: np.ndarray
    qd: np.ndarray
    substeps: int = 2
    friction: StickSlipFriction | None = None
    fast: bool = True

    def __post_init__(self) -> None:
        self.q = np.asarray(self.q, dtype=np.float64).copy()
        self.qd = np.asarray(self.qd, dtype=np.float64).copy()
        fast = FastQ2Model.identify(self.model) if self.fast else None
        self.stepper = fast if fast is not None else _GenericStepper(self.model)
        self.is_fast = fast is not None
        self.tau_applied = np.zeros_like(self.q)
        self.friction_force = np.zeros_like(self.q)
        self.stuck = np.zeros(self.q.shape[0], dtype=bool)

    @property
    def forward1(self) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
        return self.stepper.forward1

    def step(self, actuator: Actuator, u_eff: np.ndarray, dt: float) -> None:
        """Advance one tick of ``dt`` seconds with the effective command ``u_eff`` held."""
        h = dt / self.substeps
        q, qd = self.q.tolist(), self.qd.tolist()
        n = len(q)
        tau = f = [0.0] * n
        stuck: list[int] = []
        for _ in range(self.substeps):
            tau = actuator.force(u_eff, qd)
            if self.friction is not None:
                f, qd, stuck = self.friction.resolve(self.stepper, q, qd, tau)
                total = [tau[j] + f[j] for j in range(n)]
            else:
                total = tau
            try:
                q_new, qd_new = self.stepper.rk4(q, qd, total, h)
            except (NonFiniteError, FloatingPointError, ZeroDivisionError, OverflowError):
                q_new, qd_new = [math.nan] * n, [math.nan] * n  # the loop stops on a non-finite state
            for j in stuck:
                q_new[j] = q[j]
                qd_new[j] = 0.0
            q, qd = q_new, qd_new
        self.q, self.qd = np.array(q), np.array(qd)
        self.tau_applied = np.array(tau)
        self.friction_force = np.array(f)
        self.stuck = np.zeros(n, dtype=bool)
        self.stuck[stuck] = True
