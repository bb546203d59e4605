"""The emulated plant: a DynamicsModel integrated with RK4 substeps, stick-slip friction per substep.

Per substep of length ``h = T / substeps`` (actuator command ``u_eff`` held over the tick):

    tau_m = actuator.force(u_eff, qd)                       # motor law, back-EMF at the current qd
    f, qd, stuck = friction.resolve(forward, q, qd, tau_m)  # Karnopp: stuck joints get qd = 0
    (q, qd) <- RK4(q, qd; qdd = forward(q, qd, tau_m + f), h)
    q[stuck] <- q_before[stuck];  qd[stuck] <- 0            # a stuck joint does not creep

``forward`` is the plant model. A robot's own rigid-body dynamics (:class:`sim.rigid_body.RigidBodyModel`,
:func:`sim.rigid_body.rigid_body_model`) is integrated through its single-state path: the RK4 step, the
forward dynamics and H^-1 that the friction needs are direct replays of recorded float64 Warp
launches (:meth:`sim.rigid_body.RigidBodyModel.single_state`, ~8-10 us per RK4 step), which is what makes the
emulator run far faster than real time. Any other DynamicsModel (Newton's, a learned model) is
integrated by ``sim.integrate.rk4_step`` on ``[1, n]`` batches (the model's own speed).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hil_emulator.blocks import Actuator, StickSlipFriction
from sim.errors import NonFiniteError
from sim.rigid_body import RigidBodyModel


class _GenericStepper:
    """RK4 through any DynamicsModel at batch size 1 (``sim.integrate.rk4_step``); the interface of
    :class:`warp_kernels.tree_launcher.SingleStateTree` that the plant and the friction use."""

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

    ``model``: the DynamicsModel (a :class:`sim.rigid_body.RigidBodyModel` runs on its single-state
    path, any other through ``sim.integrate.rk4_step``); ``substeps``: RK4 steps per 2 ms tick;
    ``friction``: optional :class:`StickSlipFriction`. After ``step``: ``tau_applied`` is the actuator
    force of the last substep and ``stuck`` the mask.
    """

    model: object
    q: np.ndarray
    qd: np.ndarray
    substeps: int = 2
    friction: StickSlipFriction | None = None

    def __post_init__(self) -> None:
        self.q = np.asarray(self.q, dtype=np.float64).copy()
        self.qd = np.asarray(self.qd, dtype=np.float64).copy()
        if isinstance(self.model, RigidBodyModel):
            self.stepper = self.model.single_state()
        else:
            self.stepper = _GenericStepper(self.model)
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
        # one conversion for the four result vectors (fresh each tick: callers may keep the last ones)
        self.q, self.qd, self.tau_applied, self.friction_force = np.array((q, qd, tau, f))
        self.stuck = np.zeros(n, dtype=bool)
        if stuck:
            self.stuck[stuck] = True
