"""Controllers that take any :class:`sim.protocol.DynamicsModel` (analytic, sysid, DeLaN, FF-NN, Newton).

Every controller follows :class:`hil_emulator.protocol.Controller` (``reset()``, ``step``) and sees
what the real robot's driver sees -- a measured position ``q`` ``[n]`` and its time stamp (int ns) per
sensor sample -- and estimates velocities with the online 50 s/(s+50) filter (its own
:class:`~hil_emulator.blocks.VelocityFilter` block). ``step(stamp_ns, q) -> (u, tau_des)``: ``u``
``[m]`` the command of the actuated joints (V for the Quanser amplifiers, N m for the WAM), from
``tau_des`` ``[n]`` (the desired generalised force) through the inverse of the nominal motor law
(``motor``: a :class:`~hil_emulator.blocks.MotorLaw`, e.g. ``hardware.actuator.law``). The
controllers are deterministic: the same sample sequence gives bit-identical commands (replay).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from hil_emulator.blocks import MotorLaw, VelocityFilter
from hil_emulator.errors import EnergyNotAvailableError, HilConfigError
from sim.protocol import inverse_at, terms_at

WAM_KP = (200.0, 300.0, 100.0, 100.0)  # N m / rad (paper / IAS WAM setup)
WAM_KD = (7.0, 15.0, 5.0, 2.5)  # N m s / rad


def _motor(motor) -> MotorLaw:
    """``motor`` if it is a :class:`MotorLaw` (a controller inverts the nominal law, not a block)."""
    if not isinstance(motor, MotorLaw):
        raise HilConfigError(
            "a controller takes the nominal motor law (a MotorLaw, e.g. actuator.law), "
            f"not {type(motor).__name__}"
        )
    return motor


def wrap(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


# ---------------------------------------------------------------------------------------------- reference


@dataclass(frozen=True)
class CosineReference:
    """``q_j(t) = c_j + A_j cos(phi_j(t))``, ``phi_j = 2 pi (f_j t + chirp_j t² / 2)`` (a small chirp).

    Returns position, velocity and acceleration ``[n]`` each; starts at rest at ``c + A``.
    :meth:`at` gives the same as lists of floats (scalar Python: the controller's tick).
    """

    center: np.ndarray
    amplitude: np.ndarray
    freq_hz: np.ndarray
    chirp_hz_per_s: np.ndarray

    def __post_init__(self) -> None:
        cols = (self.center, self.amplitude, self.freq_hz, self.chirp_hz_per_s)
        joints = list(zip(*(np.asarray(c, dtype=np.float64).tolist() for c in cols), strict=True))
        object.__setattr__(self, "_joints", joints)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q, qd, qdd = self.at(float(t))
        return np.array(q), np.array(qd), np.array(qdd)

    def at(self, t: float) -> tuple[list[float], list[float], list[float]]:
        """Position, velocity and acceleration (n floats each) at ``t`` (s)."""
        two_pi = 2.0 * math.pi
        q, qd, qdd = [], [], []
        for c, a, f, ch in self._joints:
            phi = two_pi * (f * t + 0.5 * ch * t * t)
            dphi = two_pi * (f + ch * t)
            cos, sin = math.cos(phi), math.sin(phi)
            q.append(c + a * cos)
            qd.append(-a * sin * dphi)
            qdd.append(-a * (cos * dphi * dphi + sin * (two_pi * ch)))
        return q, qd, qdd

    def batch(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`at` at ``k`` times ``t [k]`` (s): position, velocity, acceleration ``[k, n]`` (the same
        operations elementwise; a fleet's episodes)."""
        two_pi = 2.0 * math.pi
        t = np.asarray(t, dtype=np.float64)[:, None]
        c, a, f, ch = (np.asarray(x, dtype=np.float64)[None] for x in zip(*self._joints, strict=True))
        phi = two_pi * (f * t + 0.5 * ch * t * t)
        dphi = two_pi * (f + ch * t)
        cos, sin = np.cos(phi), np.sin(phi)
        return c + a * cos, -a * sin * dphi, -a * (cos * dphi * dphi + sin * (two_pi * ch))


def wam_reference() -> CosineReference:
    """Default WAM reference: a different frequency per joint around the upright pose, limits respected."""
    return CosineReference(
        center=np.array([0.0, 0.0, 0.0, 1.4]),
        amplitude=np.array([0.5, 0.4, 0.6, 0.5]),
        freq_hz=np.array([0.2, 0.27, 0.33, 0.41]),
        chirp_hz_per_s=np.array([0.01, 0.01, 0.01, 0.01]),
    )


# ---------------------------------------------------------------------------------------------- ID control


class InverseDynamicsController:
    """``tau = Kp (q_d - q) + Kd (qd_d - qd_hat) + model.inverse(q_d, qd_d, qdd_d)`` (PD + feed-forward).

    ``qd_hat`` from the velocity filter; the reference is evaluated at the sample's stamp (t = 0 at
    the first sample); ``u = motor.invert(tau, qd_hat)`` (``u = tau`` for a torque actuator).
    """

    def __init__(
        self,
        model,
        motor: MotorLaw,
        reference: CosineReference | None = None,
        kp=WAM_KP,
        kd=WAM_KD,
        filter_omega: float = 50.0,
    ):
        self.model = model
        self.n = int(model.n_dof)
        self.motor = _motor(motor)
        self.reference = reference if reference is not None else wam_reference()
        self.kp = np.broadcast_to(np.asarray(kp, dtype=np.float64), (self.n,)).copy()
        self.kd = np.broadcast_to(np.asarray(kd, dtype=np.float64), (self.n,)).copy()
        self._kp, self._kd = self.kp.tolist(), self.kd.tolist()
        self.filter_omega = filter_omega
        self.filter = VelocityFilter(self.n, filter_omega)
        self.reset()

    def reset(self) -> None:
        self.filter.reset()
        self.t0: int | None = None

    def step(self, stamp_ns: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.t0 is None:
            self.t0 = stamp_ns
        y = np.asarray(q).tolist()  # scalar Python per tick (numpy costs ~1 us a call at n = 4)
        qd_hat = self.filter.estimate(stamp_ns, y)
        qr, qdr, qddr = self.reference.at((stamp_ns - self.t0) * 1e-9)
        ff = inverse_at(self.model, qr, qdr, qddr)
        tau = [
            kp * (r - x) + kd * (dr - dx) + f
            for kp, kd, r, x, dr, dx, f in zip(self._kp, self._kd, qr, y, qdr, qd_hat, ff, strict=True)
        ]
        return self.motor.invert(tau, qd_hat), np.array(tau)


# ---------------------------------------------------------------------------------------------- swing-up


@dataclass
class SwingUpGains:
    """Energy swing-up + LQR balance gains (units of the actuated joint: rad or m).

    ``a_max``: swing-up acceleration of the actuated joint (rad/s² or m/s²); ``k_energy``:
    a = a_max sat(k_energy ((1 + energy_margin) E_ref - E) / E_ref); ``kp_pos``, ``kd_pos``:
    centring term on the actuated joint (keeps the arm/cart off its limits); ``catch``/``release``:
    |pendulum - upright| (rad) to switch to / back from balance; ``lqr_q``, ``lqr_r``: LQR weights on
    ``[q_a, q_p - pi, qd_a, qd_p]`` and the force.
    """

    a_max: float
    k_energy: float
    kp_pos: float
    kd_pos: float
    catch: float
    release: float
    lqr_q: tuple[float, float, float, float]
    lqr_r: float
    energy_margin: float = 0.0


FURUTA_GAINS = SwingUpGains(
    a_max=70.0,
    k_energy=10.0,
    kp_pos=45.0,
    kd_pos=1.5,
    catch=0.3,
    release=0.7,
    lqr_q=(5.0, 50.0, 0.5, 1.0),
    lqr_r=2000.0,
    energy_margin=0.3,
)
CARTPOLE_GAINS = SwingUpGains(
    a_max=5.0,
    k_energy=10.0,
    kp_pos=6.0,
    kd_pos=4.0,
    catch=0.25,
    release=0.6,
    lqr_q=(100.0, 100.0, 1.0, 1.0),
    lqr_r=0.05,
    energy_margin=0.1,
)


class EnergySwingUpController:
    """Energy swing-up with LQR balance for a 2-DoF pendulum (joint 0 actuated, joint 1 passive).

    Pendulum energy from the model with the actuated joint at rest:
    ``E = T(q, [0, qd_p]) + V(q) - V_down``, target ``E_ref = V_up - V_down`` (upright at
    ``q_p = pi``). With the passive row ``H10 a + H11 qdd_p + b1 = 0`` the energy rate is
    ``dE/dt ~ -H10 qd_p a``, so the swing-up asks for
    ``a = -a_max sat(k_E (E_ref - E) / E_ref) sgn(H10 qd_p) - kp q_a - kd qd_a`` (sgn(0) = +1 kicks
    the pendulum off rest), realised exactly through the model:
    ``qdd_p = -(H10 a + b1) / H11``, ``tau_a = H00 a + H01 qdd_p + b0``, with ``b = inverse(q, qd, 0)``
    and ``H e_j = inverse(q, qd, e_j) - b`` from one model evaluation per step
    (:func:`sim.protocol.terms_at`: one kernel call for the learned models).
    Near upright it switches to LQR on the model's linearisation there (``forward`` by central
    differences, continuous ARE): ``tau_a = -K [q_a, wrap(q_p - pi), qd_a, qd_p]``.
    ``u = motor.invert(tau, qd_hat)`` (the nominal motor law, V).

    Raises EnergyNotAvailableError at construction if the model has no energy (no ``energy`` method,
    or one that raises ``NotImplementedError``) or no usable potential; any other error propagates.
    """

    def __init__(self, model, motor: MotorLaw, gains: SwingUpGains, filter_omega: float = 50.0):
        motor = _motor(motor)
        if int(model.n_dof) != 2 or tuple(motor.joints) != (0,):
            raise HilConfigError("the energy swing-up needs a 2-DoF system with joint 0 actuated")
        self.model = model
        self.motor = motor
        self.gains = gains
        self.filter_omega = filter_omega
        self.filter = VelocityFilter(2, filter_omega)
        energy = getattr(model, "energy", None)
        if energy is None:
            raise EnergyNotAvailableError(
                f"energy not available: {type(model).__name__} has no energy(q, qd); "
                "the energy swing-up needs E(q, qd)"
            )
        try:
            _, v = energy(np.array([[0.0, 0.0], [0.0, math.pi]]), np.zeros((2, 2)))
        except EnergyNotAvailableError:
            raise
        except NotImplementedError as exc:  # the protocol's way of saying "this model has no energy"
            raise EnergyNotAvailableError(
                f"energy not available: {type(model).__name__}.energy is not implemented ({exc}); "
                "the energy swing-up needs E(q, qd)"
            ) from exc
        v = np.asarray(v, dtype=np.float64)
        if v.shape != (2,) or not np.isfinite(v).all() or v[1] <= v[0]:
            raise EnergyNotAvailableError(
                f"energy not available: {type(model).__name__}.energy gives no usable potential "
                f"(V_down={v[0] if v.size else None}, V_up={v[1] if v.size > 1 else None})"
            )
        self.v_down, self.e_ref = float(v[0]), float(v[1] - v[0])
        self.K = self._lqr()
        self.reset()

    @property
    def K(self) -> np.ndarray:
        """LQR gain ``[4]`` on ``[q_a, q_p - pi, qd_a, qd_p]`` (N m or N per unit)."""
        return self._K

    @K.setter
    def K(self, value) -> None:
        self._K = np.asarray(value, dtype=np.float64)
        self.K_list = self._K.tolist()

    def _lqr(self) -> np.ndarray:
        q0 = np.array([0.0, math.pi])
        eps = 1e-6
        A = np.zeros((4, 4))
        A[0, 2] = A[1, 3] = 1.0
        B = np.zeros((4, 1))
        fwd = self.model.forward
        for j in range(4):
            dx = np.zeros(4)
            dx[j] = eps
            qp, qm = q0 + dx[:2], q0 - dx[:2]
            ap = fwd(qp[None], dx[None, 2:], np.zeros((1, 2)))[0]
            am = fwd(qm[None], -dx[None, 2:], np.zeros((1, 2)))[0]
            A[2:, j] = (ap - am) / (2 * eps)
        tp = fwd(q0[None], np.zeros((1, 2)), np.array([[eps, 0.0]]))[0]
        tm = fwd(q0[None], np.zeros((1, 2)), np.array([[-eps, 0.0]]))[0]
        B[2:, 0] = (tp - tm) / (2 * eps)
        Q = np.diag(self.gains.lqr_q)
        R = np.array([[self.gains.lqr_r]])
        try:
            P = scipy.linalg.solve_continuous_are(A, B, Q, R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise HilConfigError(f"LQR at upright failed for this model ({exc})") from None
        return (np.linalg.solve(R, B.T @ P))[0]

    def reset(self) -> None:
        self.filter.reset()
        self.balancing = False
        self.mode_switches = 0

    def energy(self, q: np.ndarray, qd: np.ndarray) -> float:
        """Pendulum energy above hanging (J), from the model, with the actuated joint at rest."""
        _, _, t, v = terms_at(self.model, list(map(float, q)), list(map(float, qd)), [0.0, float(qd[1])])
        return t + v - self.v_down

    def step(self, stamp_ns: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g = self.gains
        y = np.asarray(q).tolist()
        qd = self.filter.estimate(stamp_ns, y)
        qa, qp = y
        va, vp = qd
        err = wrap(qp - math.pi)
        if self.balancing and abs(err) > g.release:
            self.balancing = False
            self.mode_switches += 1
        elif not self.balancing and abs(err) < g.catch:
            self.balancing = True
            self.mode_switches += 1
        if self.balancing:
            k = self.K_list
            tau_a = -(k[0] * qa + k[1] * err + k[2] * va + k[3] * vp)
        else:  # one model evaluation: the affine inverse tau = A qdd + b and the pendulum's energy
            ((h00, h01), (h10, h11)), (b0, b1), t, v = terms_at(self.model, y, qd, [0.0, vp])
            energy = t + v - self.v_down
            e = ((1.0 + g.energy_margin) * self.e_ref - energy) / self.e_ref
            s = 1.0 if h10 * vp >= 0.0 else -1.0
            a = -g.a_max * max(-1.0, min(1.0, g.k_energy * e)) * s - g.kp_pos * qa - g.kd_pos * va
            qdd_p = -(h10 * a + b1) / h11
            tau_a = h00 * a + h01 * qdd_p + b0
        m = self.motor
        return np.array([(tau_a + m.g_v * va) / m.g_u]), np.array([tau_a, 0.0])


class ZeroController:
    """Commands zero (for tests of the plant and sensors)."""

    def __init__(self, motor: MotorLaw, n: int, u: np.ndarray | None = None):
        self.motor, self.n = _motor(motor), n
        self.u = np.zeros(len(self.motor.joints)) if u is None else np.asarray(u, dtype=np.float64)

    def reset(self) -> None:
        pass

    def step(self, stamp_ns: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.u.copy(), np.zeros(self.n)
