"""The controllers of :mod:`hil_emulator.controllers` on a fleet's E episodes: one batched model call
per tick for every episode with a delivered sample.

A fleet controller is made from the single-episode controller (:func:`fleet_controller`): the same
model, gains, LQR gain, reference and nominal motor law; its per-episode state (the velocity filter,
the swing-up / balance mode, the reference's start) lives in arrays ``[E, ...]``. Interface:
``reset()``, ``warm_up(q [E, n])`` (one call outside the loop, then ``reset``), and
``step(rows [k], stamp_ns [k], y [k, n]) -> u [k, m]`` for the episodes ``rows`` that got a sample this
tick. The arithmetic is the single-episode controller's, operation by operation, on arrays; the model
is evaluated through the batched protocol (:func:`sim.protocol.batched_terms`,
``model.inverse``), so a model that evaluates the same batched and alone gives the same commands.
"""

from __future__ import annotations

import math

import numpy as np

from hil_emulator.controllers import EnergySwingUpController, InverseDynamicsController, ZeroController
from hil_emulator.errors import HilConfigError
from hil_emulator.mcap_io import TICK_NS
from sim.protocol import batched_terms


class FleetVelocityFilter:
    """:class:`~hil_emulator.blocks.VelocityFilter` (Tustin ``w s / (s + w)``) per episode: ``v``,
    ``y_prev [E, n]``, ``t_prev [E]`` ns, ``started [E]``."""

    def __init__(self, episodes: int, n: int, omega: float):
        self.e, self.n, self.omega = episodes, n, float(omega)
        self.reset()

    def reset(self) -> None:
        self.v = np.zeros((self.e, self.n))
        self.y_prev = np.zeros((self.e, self.n))
        self.t_prev = np.zeros(self.e, dtype=np.int64)
        self.started = np.zeros(self.e, dtype=bool)

    def estimate(self, rows: np.ndarray, stamp_ns: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The new estimates ``[k, n]`` of episodes ``rows`` from samples ``y [k, n]`` at ``stamp_ns [k]``."""
        new = ~self.started[rows]
        dt_ns = stamp_ns - self.t_prev[rows]
        h = np.where(dt_ns > 0, dt_ns, TICK_NS) * 1e-9
        a = 2.0 / h
        c_v, c_y, den = a - self.omega, a * self.omega, a + self.omega
        v = (c_v[:, None] * self.v[rows] + c_y[:, None] * (y - self.y_prev[rows])) / den[:, None]
        v = np.where(new[:, None], self.v[rows], v)
        self.v[rows] = v
        self.y_prev[rows] = y
        self.t_prev[rows] = stamp_ns
        self.started[rows] = True
        return v.copy()


def _wrap(a: np.ndarray) -> np.ndarray:
    """:func:`hil_emulator.controllers.wrap` elementwise."""
    return np.mod(a + math.pi, 2.0 * math.pi) - math.pi


class FleetEnergySwingUp:
    """:class:`~hil_emulator.controllers.EnergySwingUpController` on E episodes."""

    def __init__(self, ctl: EnergySwingUpController, episodes: int):
        self.ctl, self.e = ctl, episodes
        self.filter = FleetVelocityFilter(episodes, 2, ctl.filter_omega)
        self.reset()

    def reset(self) -> None:
        self.filter.reset()
        self.balancing = np.zeros(self.e, dtype=bool)
        self.mode_switches = np.zeros(self.e, dtype=np.int64)

    def warm_up(self, q: np.ndarray) -> None:
        rows = np.arange(self.e)
        self.step(rows, np.zeros(self.e, dtype=np.int64), np.asarray(q, dtype=np.float64))
        self.reset()

    def step(self, rows: np.ndarray, stamp_ns: np.ndarray, y: np.ndarray) -> np.ndarray:
        c, g = self.ctl, self.ctl.gains
        qd = self.filter.estimate(rows, stamp_ns, y)
        qa, qp, va, vp = y[:, 0], y[:, 1], qd[:, 0], qd[:, 1]
        err = _wrap(qp - math.pi)
        bal = self.balancing[rows]
        release = bal & (np.abs(err) > g.release)
        catch = ~bal & ~release & (np.abs(err) < g.catch)
        bal = (bal & ~release) | catch
        self.balancing[rows] = bal
        self.mode_switches[rows] += release | catch
        k = c.K_list
        tau_a = -(k[0] * qa + k[1] * err + k[2] * va + k[3] * vp)
        swing = np.flatnonzero(~bal)
        if len(swing):
            y_s, qd_s = y[swing], qd[swing]
            qd_e = np.stack([np.zeros(len(swing)), qd_s[:, 1]], 1)
            h, b, t, v = batched_terms(c.model, y_s, qd_s, qd_e)
            energy = t + v - c.v_down
            e = ((1.0 + g.energy_margin) * c.e_ref - energy) / c.e_ref
            s = np.where(h[:, 1, 0] * qd_s[:, 1] >= 0.0, 1.0, -1.0)
            sat = np.maximum(-1.0, np.minimum(1.0, g.k_energy * e))
            a = -g.a_max * sat * s - g.kp_pos * y_s[:, 0] - g.kd_pos * qd_s[:, 0]
            qdd_p = -(h[:, 1, 0] * a + b[:, 1]) / h[:, 1, 1]
            tau_a[swing] = h[:, 0, 0] * a + h[:, 0, 1] * qdd_p + b[:, 0]
        m = c.motor
        return ((tau_a + m.g_v * va) / m.g_u)[:, None]


class FleetInverseDynamics:
    """:class:`~hil_emulator.controllers.InverseDynamicsController` (PD + the model's inverse dynamics
    along the reference) on E episodes; each episode's reference starts at its first sample."""

    def __init__(self, ctl: InverseDynamicsController, episodes: int):
        self.ctl, self.e = ctl, episodes
        self.filter = FleetVelocityFilter(episodes, ctl.n, ctl.filter_omega)
        self.reset()

    def reset(self) -> None:
        self.filter.reset()
        self.t0 = np.zeros(self.e, dtype=np.int64)
        self.started = np.zeros(self.e, dtype=bool)

    def warm_up(self, q: np.ndarray) -> None:
        self.step(np.arange(self.e), np.zeros(self.e, dtype=np.int64), np.asarray(q, dtype=np.float64))
        self.reset()

    def step(self, rows: np.ndarray, stamp_ns: np.ndarray, y: np.ndarray) -> np.ndarray:
        c = self.ctl
        first = ~self.started[rows]
        self.t0[rows[first]] = stamp_ns[first]
        self.started[rows] = True
        qd_hat = self.filter.estimate(rows, stamp_ns, y)
        qr, qdr, qddr = c.reference.batch((stamp_ns - self.t0[rows]) * 1e-9)
        ff = np.asarray(c.model.inverse(qr, qdr, qddr), dtype=np.float64)
        tau = c.kp * (qr - y) + c.kd * (qdr - qd_hat) + ff
        m, j = c.motor, list(c.motor.joints)
        return (tau[:, j] + m.g_v * qd_hat[:, j]) / m.g_u


class FleetZero:
    """:class:`~hil_emulator.controllers.ZeroController` on E episodes."""

    def __init__(self, ctl: ZeroController, episodes: int):
        self.u = ctl.u

    def reset(self) -> None:
        pass

    def warm_up(self, q: np.ndarray) -> None:
        pass

    def step(self, rows: np.ndarray, stamp_ns: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self.u, (len(rows), len(self.u))).copy()


def fleet_controller(ctl, episodes: int):
    """The fleet form of a single-episode controller (energy swing-up, inverse dynamics, zero)."""
    for single, fleet in (
        (EnergySwingUpController, FleetEnergySwingUp),
        (InverseDynamicsController, FleetInverseDynamics),
        (ZeroController, FleetZero),
    ):
        if isinstance(ctl, single):
            return fleet(ctl, episodes)
    raise HilConfigError(f"no fleet form of the controller {type(ctl).__name__}")
