"""Single-purpose emulator blocks with explicit state, each with its update equation.

Every block follows :class:`hil_emulator.protocol.Block`: declared ``inputs`` / ``outputs`` port
names, one state dataclass (``state``), ``reset() -> initial outputs`` and
``update(tick, inputs) -> outputs``. Parameters are set at construction and not changed by
``update``; the motor law (:class:`MotorLaw`) and the stick-slip friction (:class:`StickSlipFriction`)
are immutable laws that the plant evaluates at every substep, not clocked blocks.

Conventions: per-joint vectors are float64 ``[n]`` numpy arrays (one robot; fleet mode adds a leading
episode axis); time stamps are integer ns; ``k`` is the 500 Hz tick index, ``T = 2 ms``. Every
random block draws from its own ``numpy.random.Generator`` in its state, seeded from the block's
``seed`` by ``reset()`` (and at construction), so an episode is reproducible.

Parameter sources (Quanser):
- QUBE-Servo 2 (Quanser "QUBE-Servo 2 User Manual" / courseware model): encoders 2048 counts/rev
  (quadrature, both joints); motor R_m = 8.4 ohm, k_t = k_m = 0.042 N m/A (V s/rad); amplifier +-5 V
  (``sim.robots.FU_TORQUE_LIMIT`` is the matching stall torque).
- IP02 (Quanser "IP02 Linear Motion Servo Plant User Manual", also used by IAS ``quanser_robots``):
  cart encoder 2.275e-5 m/count, pendulum encoder 4096 counts/rev; K_g = 3.71, K_t = K_m = 0.00767,
  R_m = 2.6 ohm, r_mp = 6.35e-3 m, eta_g = 0.9, eta_m = 0.69; +-24 V (stall force 25.7 N =
  ``sim.robots.CP_FORCE_LIMIT``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from hil_emulator.errors import HilConfigError
from hil_emulator.mcap_io import TICK_NS
from hil_emulator.protocol import Ports
from hil_emulator.streams import ChunkedDraws

DT = TICK_NS * 1e-9  # s, one control tick
TWO_PI = 2.0 * math.pi


# ---------------------------------------------------------------------------------------------- sensor


@dataclass
class EncoderState:
    """The encoder's noise stream (None without noise): standard normals ``[1, n]`` per tick from the
    generator seeded with the encoder's ``seed`` (:class:`hil_emulator.streams.ChunkedDraws`)."""

    noise: ChunkedDraws | None


@dataclass
class Encoder:
    """Incremental encoder (quantiser): ``c_k = round((q_k + bias + w_k) / r)``, ``y_k = r c_k``.

    Ports: ``q`` ``[n]`` (true position) -> ``counts`` ``[n]`` int64, ``y`` ``[n]`` (measured position).
    ``resolution`` r ``[n]`` (rad or m per count), ``bias`` ``[n]`` (calibration offset: where the
    encoder's zero lies, rad or m), ``noise_std`` ``[n]`` (Gaussian w_k before quantisation, drawn
    from the state's generator). Counts are int64 and unbounded (continuous joints keep counting
    through full turns).
    """

    inputs: ClassVar[tuple[str, ...]] = ("q",)
    outputs: ClassVar[tuple[str, ...]] = ("counts", "y")

    resolution: np.ndarray
    bias: np.ndarray | None = None
    noise_std: np.ndarray | None = None
    seed: int = 0
    state: EncoderState = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.resolution = np.asarray(self.resolution, dtype=np.float64)
        n = self.resolution.shape[0]
        self.bias = np.zeros(n) if self.bias is None else np.asarray(self.bias, dtype=np.float64)
        self.noise_std = None if self.noise_std is None else np.asarray(self.noise_std, dtype=np.float64)
        if (self.resolution <= 0).any():
            raise HilConfigError(f"encoder resolution must be > 0, got {self.resolution}")
        self.reset()

    def reset(self) -> dict[str, Any]:
        n = self.resolution.shape[0]
        noise = None
        if self.noise_std is not None:
            noise = ChunkedDraws([np.random.default_rng(self.seed)], n, "normal")
        self.state = EncoderState(noise)
        return {"counts": np.zeros(n, dtype=np.int64), "y": np.zeros(n)}

    def update(self, tick: int, inputs: Ports) -> dict[str, Any]:
        x = inputs["q"] + self.bias
        if self.state.noise is not None:
            x = x + self.noise_std * self.state.noise.next()[0]
        counts = np.rint(x / self.resolution).astype(np.int64)
        return {"counts": counts, "y": self.position(counts)}

    def position(self, counts: np.ndarray) -> np.ndarray:
        """Measured position ``y = r c`` ``[n]`` (float64) of integer ``counts``."""
        return counts * self.resolution


def jitter_ticks_ns(d: float) -> int:
    """A sampling-time offset (ns, float) rounded half-to-even and clipped to +-T/2."""
    return int(np.clip(round(d), -TICK_NS // 2, TICK_NS // 2))


def counts_per_rev(n: float) -> float:
    """Resolution (rad/count) of an encoder with ``n`` counts per revolution."""
    return TWO_PI / n


@dataclass
class SensorLinkState:
    """Samples in flight: a ring of ``delay_ticks + 1`` slots (``stamp_ns [D+1]``, ``counts [D+1, n]``,
    ``y [D+1, n]``, ``valid [D+1]``: False for a dropped sample or a slot not yet written), the
    number of samples taken so far, and the streams of jitter (standard normals) and drops (uniforms),
    both from the generator seeded with the link's ``seed`` (None where the link has neither)."""

    jitter: ChunkedDraws | None
    drop: ChunkedDraws | None
    stamp_ns: np.ndarray
    counts: np.ndarray
    y: np.ndarray
    valid: np.ndarray
    taken: int = 0


@dataclass
class SensorLink:
    """Sampling jitter, quantisation (its :class:`Encoder`), transport delay and drops between the
    plant and the controller.

    Ports: ``q``, ``qd`` ``[n]`` (plant state at tick k) -> ``delivered`` (bool), ``stamp_ns`` (int),
    ``counts`` ``[n]``, ``y`` ``[n]`` (the sample delivered this tick; stale values when
    ``delivered`` is False). At tick k the position is sampled at ``t = k T + d_k``,
    ``d_k ~ N(0, jitter_ns²)`` rounded and clipped to ``+-T/2`` (first-order: ``q(t) ~ q_k + qd_k d_k``),
    quantised, stamped ``k T + d_k`` and delivered at tick ``k + delay_ticks``; each sample is lost
    with probability ``drop_prob``. Jitter and drops come from the link's generator, in chunks
    (:mod:`hil_emulator.streams`), the encoder noise from the encoder's.
    """

    inputs: ClassVar[tuple[str, ...]] = ("q", "qd")
    outputs: ClassVar[tuple[str, ...]] = ("delivered", "stamp_ns", "counts", "y")

    encoder: Encoder
    delay_ticks: int = 0
    drop_prob: float = 0.0
    jitter_ns: float = 0.0
    seed: int = 1
    state: SensorLinkState = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.delay_ticks < 0 or not 0.0 <= self.drop_prob < 1.0 or self.jitter_ns < 0:
            raise HilConfigError("sensor link needs delay_ticks >= 0, 0 <= drop_prob < 1, jitter_ns >= 0")
        self.reset()

    def reset(self) -> dict[str, Any]:
        self.encoder.reset()
        slots, n = self.delay_ticks + 1, self.encoder.resolution.shape[0]
        rng = [np.random.default_rng(self.seed)]
        self.state = SensorLinkState(
            ChunkedDraws(rng, 1, "normal") if self.jitter_ns > 0 else None,
            ChunkedDraws(rng, 1, "uniform") if self.drop_prob > 0 else None,
            np.zeros(slots, dtype=np.int64),
            np.zeros((slots, n), dtype=np.int64),
            np.zeros((slots, n)),
            np.zeros(slots, dtype=bool),
        )
        return {"delivered": False, "stamp_ns": 0, "counts": self.state.counts[0].copy(), "y": np.zeros(n)}

    def update(self, tick: int, inputs: Ports) -> dict[str, Any]:
        st = self.state
        q = inputs["q"]
        d = 0
        if st.jitter is not None:
            d = jitter_ticks_ns(self.jitter_ns * float(st.jitter.next()[0, 0]))
            q = q + inputs["qd"] * (d * 1e-9)
        enc = self.encoder.update(tick, {"q": q})
        dropped = st.drop is not None and float(st.drop.next()[0, 0]) < self.drop_prob
        slots = self.delay_ticks + 1
        i = st.taken % slots
        st.stamp_ns[i] = tick * TICK_NS + d
        st.counts[i] = enc["counts"]
        st.y[i] = enc["y"]
        st.valid[i] = not dropped
        j = (st.taken - self.delay_ticks) % slots  # the slot of the sample taken delay_ticks ago
        delivered = st.taken >= self.delay_ticks and bool(st.valid[j])
        st.taken += 1
        return {
            "delivered": delivered,
            "stamp_ns": int(st.stamp_ns[j]),
            "counts": st.counts[j].copy(),
            "y": st.y[j].copy(),
        }


# ---------------------------------------------------------------------------------------------- filter


@dataclass
class VelocityFilterState:
    """Last estimate ``v [n]`` and the previous sample (``y_prev [n]``, ``t_prev`` ns; None before the
    first), as lists of floats (the filter runs in the controller's tick: scalar Python, no numpy
    per-operation overhead)."""

    v: list[float]
    y_prev: list[float] | None = None
    t_prev: int | None = None


@dataclass
class VelocityFilter:
    """Online derivative filter ``G(s) = w s / (s + w)`` (Quanser drivers: w = 50 rad/s), Tustin.

    Ports: ``stamp_ns`` (int), ``y`` ``[n]`` -> ``v`` ``[n]`` (rad/s or m/s). With ``a = 2 / h`` and
    ``h`` the time since the previous sample (from the stamps; the nominal 2 ms when stamps do not
    increase): ``v_k = ((a - w) v_{k-1} + a w (y_k - y_{k-1})) / (a + w)``; first sample: ``v = 0``.
    Part of a controller (it filters the samples the controller is given). :meth:`estimate` is the
    same update on lists of floats (the controllers' path: ~1 us instead of ~10 with numpy at n <= 7).
    """

    inputs: ClassVar[tuple[str, ...]] = ("stamp_ns", "y")
    outputs: ClassVar[tuple[str, ...]] = ("v",)

    n: int
    omega: float = 50.0
    state: VelocityFilterState = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> dict[str, Any]:
        self.state = VelocityFilterState([0.0] * self.n)
        return {"v": np.zeros(self.n)}

    def update(self, tick: int, inputs: Ports) -> dict[str, Any]:
        return {"v": np.array(self.estimate(inputs["stamp_ns"], np.asarray(inputs["y"]).tolist()))}

    def estimate(self, stamp_ns: int, y: list[float]) -> list[float]:
        """The new estimate ``v`` (a new list) from sample ``y`` (n floats) at ``stamp_ns``."""
        st = self.state
        if st.y_prev is None:
            st.y_prev, st.t_prev = list(y), stamp_ns
            return list(st.v)
        dt_ns = stamp_ns - st.t_prev
        h = (dt_ns if dt_ns > 0 else TICK_NS) * 1e-9
        a = 2.0 / h
        c_v, c_y, den = a - self.omega, a * self.omega, a + self.omega
        st.v = [(c_v * v + c_y * (yi - yp)) / den for v, yi, yp in zip(st.v, y, st.y_prev, strict=True)]
        st.y_prev, st.t_prev = list(y), stamp_ns
        return list(st.v)


# ---------------------------------------------------------------------------------------------- actuator

ACTUATOR_KINDS = ("torque", "dc_motor", "ip02")


@dataclass(frozen=True)
class MotorLaw:
    """The voltage -> force law of the actuated joints: ``force_j = g_u u_i - g_v qd_j`` for actuated
    joint ``j = joints[i]`` (0 on the others), and its inverse.

    ``kind`` "torque" (``g_u = 1``, ``g_v = 0``: u in N m / N), "dc_motor" (QUBE:
    ``tau = k_m (V - k_m qd) / R_m``), "ip02" (``F = eta_g K_g eta_m K_t (r_mp V - K_g K_m xd) /
    (R_m r_mp²)``); see :meth:`of_kind`. ``n`` joints in all. Immutable: the plant evaluates
    :meth:`force` at every substep (back-EMF at the current velocity), a controller inverts its
    nominal law (:meth:`invert`).
    """

    kind: str
    joints: tuple[int, ...]
    n: int
    g_u: float  # N m (or N) per unit command
    g_v: float  # N m s/rad (or N s/m) of back-EMF damping

    @classmethod
    def of_kind(
        cls,
        kind: str,
        joints: tuple[int, ...],
        n: int,
        *,
        R_m: float | None = None,
        k_m: float = 0.042,
        K_g: float = 3.71,
        K_t: float = 0.00767,
        r_mp: float = 6.35e-3,
        eta_g: float = 0.9,
        eta_m: float = 0.69,
    ) -> MotorLaw:
        """The law of a ``kind`` with its motor constants (SI; ``R_m`` default 8.4 ohm QUBE, 2.6 ohm
        IP02; the IP02's K_m equals its K_t)."""
        if kind not in ACTUATOR_KINDS:
            raise HilConfigError(f"unknown actuator kind {kind!r} ({', '.join(ACTUATOR_KINDS)})")
        joints = tuple(int(j) for j in joints)
        if kind == "dc_motor":
            r = 8.4 if R_m is None else R_m
            return cls(kind, joints, n, k_m / r, k_m * k_m / r)
        if kind == "ip02":
            r = 2.6 if R_m is None else R_m
            c = eta_g * K_g * eta_m * K_t / (r * r_mp**2)
            return cls(kind, joints, n, c * r_mp, c * K_g * K_t)
        return cls(kind, joints, n, 1.0, 0.0)

    def force(self, u_eff, qd) -> list[float]:
        """Generalised force (n floats) from the effective command ``u_eff [m]`` at velocity ``qd [n]``
        (scalar Python: it runs at every plant substep)."""
        gu, gv = self.g_u, self.g_v
        out = [0.0] * self.n
        for i, j in enumerate(self.joints):
            out[j] = gu * float(u_eff[i]) - gv * qd[j]
        return out

    def invert(self, tau, qd) -> np.ndarray:
        """Command ``u [m]`` that produces ``tau [n]`` on the actuated joints at velocity ``qd [n]``
        (arrays or sequences of floats)."""
        gu, gv = self.g_u, self.g_v
        return np.array([(float(tau[j]) + gv * float(qd[j])) / gu for j in self.joints])


@dataclass
class ActuatorState:
    """The commands in flight (``pending [delay_ticks, m]``, a ring whose ``head`` is the oldest) and
    the command held now (``u_held [m]``, before saturation)."""

    pending: np.ndarray
    head: int
    u_held: np.ndarray


@dataclass
class Actuator:
    """Command path ``u -> delay -> saturation -> dead-band`` of the actuated joints; the plant turns
    the effective command into a force with :attr:`law` (:class:`MotorLaw`) at every substep.

    Ports: ``u`` ``[m]`` (the command sent this tick) -> ``u_eff`` ``[m]`` (V or N m / N):
    ``u_held,k = u_{k - delay_ticks}`` (0 before the first), ``u_eff = clip(u_held, +-u_max)`` and then
    ``sign(u) max(|u| - dead_band, 0)``. ``kind``, ``joints``, ``n`` and the motor constants make the
    law (:meth:`MotorLaw.of_kind`); ``u_max``: saturation per actuated joint.
    """

    inputs: ClassVar[tuple[str, ...]] = ("u",)
    outputs: ClassVar[tuple[str, ...]] = ("u_eff",)

    kind: str
    joints: tuple[int, ...]
    n: int
    u_max: np.ndarray
    dead_band: float = 0.0
    delay_ticks: int = 0
    R_m: float | None = None  # ohm; default 8.4 (QUBE) or 2.6 (IP02)
    k_m: float = 0.042
    K_g: float = 3.71
    K_t: float = 0.00767
    r_mp: float = 6.35e-3
    eta_g: float = 0.9
    eta_m: float = 0.69
    law: MotorLaw = field(init=False)
    state: ActuatorState = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.delay_ticks < 0 or self.dead_band < 0:
            raise HilConfigError("actuator needs delay_ticks >= 0 and dead_band >= 0")
        constants = {k: getattr(self, k) for k in ("R_m", "k_m", "K_g", "K_t", "r_mp", "eta_g", "eta_m")}
        self.law = MotorLaw.of_kind(self.kind, self.joints, self.n, **constants)
        self.joints = self.law.joints
        self.u_max = np.broadcast_to(np.asarray(self.u_max, dtype=np.float64), (len(self.joints),)).copy()
        self.reset()

    def reset(self) -> dict[str, Any]:
        m = len(self.joints)
        self.state = ActuatorState(np.zeros((self.delay_ticks, m)), 0, np.zeros(m))
        return {"u_eff": np.zeros(m)}

    def update(self, tick: int, inputs: Ports) -> dict[str, Any]:
        st = self.state
        u = np.array(inputs["u"], dtype=np.float64)
        if self.delay_ticks:
            st.u_held = st.pending[st.head].copy()
            st.pending[st.head] = u
            st.head = (st.head + 1) % self.delay_ticks
        else:
            st.u_held = u
        u_eff = np.clip(st.u_held, -self.u_max, self.u_max)
        if self.dead_band > 0:
            u_eff = np.sign(u_eff) * np.maximum(np.abs(u_eff) - self.dead_band, 0.0)
        return {"u_eff": u_eff}

    def force(self, u_eff, qd) -> list[float]:
        """The motor law's force (:meth:`MotorLaw.force`), for a plant stepped with this actuator."""
        return self.law.force(u_eff, qd)


# ---------------------------------------------------------------------------------------------- friction


@dataclass
class StickSlipFriction:
    """Karnopp stick-slip with Stribeck slip friction, per joint (added to the plant's viscous D qd).

    Slip (``|qd| >= dv``): ``f = -sign(qd) (F_c + (F_s - F_c) exp(-(qd / v_s)²))``.
    Stick zone (``|qd| < dv``): the joint is held (``qd := 0``, position frozen) when the friction
    needed to keep the stuck set S still -- ``f*_S = -(A_SS)^-1 qdd0_S`` with ``qdd0`` the
    acceleration without stick friction and ``A = H^-1`` -- satisfies ``|f*| <= F_s``; otherwise it
    breaks away with ``f = sign(f*) F_s`` and keeps its velocity.
    Joints with ``F_s = 0`` have no stiction. Units N m (rad joints) or N (prismatic).
    """

    F_s: np.ndarray
    F_c: np.ndarray
    v_s: np.ndarray
    dv: float = 1e-3

    def __post_init__(self) -> None:
        self.F_s = np.asarray(self.F_s, dtype=np.float64)
        self.F_c = np.asarray(self.F_c, dtype=np.float64)
        self.v_s = np.asarray(self.v_s, dtype=np.float64)
        if (self.F_c > self.F_s).any() or (self.F_c < 0).any() or (self.v_s <= 0).any():
            raise HilConfigError("friction needs 0 <= F_c <= F_s and v_s > 0")
        self._fs, self._fc, self._vs = self.F_s.tolist(), self.F_c.tolist(), self.v_s.tolist()

    def slip(self, qd: np.ndarray) -> np.ndarray:
        """Slip friction ``[n]`` at velocity ``qd`` (the Stribeck curve; 0 where ``F_s = 0``)."""
        return -np.sign(qd) * (self.F_c + (self.F_s - self.F_c) * np.exp(-((qd / self.v_s) ** 2)))

    def resolve(self, plant_dyn, q, qd, tau) -> tuple[list[float], list[float], list[int]]:
        """Friction ``f``, the velocity with stuck joints zeroed, and the stuck joint indices.

        ``q, qd, tau``: sequences of n floats. ``plant_dyn`` provides ``forward1(q, qd, tau) -> qdd``
        and ``minv1(q) -> H^-1`` (``[n]``, ``[n][n]``), the plant's dynamics for one state. Scalar
        Python (n is at most a few joints; numpy per-call overhead would dominate), except the
        Stribeck exponential: numpy's exp (its SIMD exp differs from ``math.exp`` in the last bit, and a
        fleet evaluates the same law on arrays, :func:`hil_emulator.fleet.friction_step`).
        """
        n = len(qd)
        Fs, Fc, vs, dv = self._fs, self._fc, self._vs, self.dv
        qd_in = qd
        qd = list(qd)
        f = [0.0] * n
        zone = []
        for j in range(n):
            v = qd[j]
            if Fs[j] > 0.0 and -dv < v < dv:
                zone.append(j)
                qd[j] = 0.0
            elif v != 0.0:
                mag = Fc[j] + (Fs[j] - Fc[j]) * float(np.exp(-((v / vs[j]) ** 2)))
                f[j] = -mag if v > 0.0 else mag
        if not zone:
            return f, qd, []
        minv = plant_dyn.minv1(q)
        while zone:  # shrink the stuck set until every stuck joint holds
            qdd0 = plant_dyn.forward1(q, qd, [tau[j] + f[j] for j in range(n)])
            if len(zone) == 1:
                j = zone[0]
                f_star = [-qdd0[j] / minv[j][j]]
            else:
                a = np.array([[minv[i][j] for j in zone] for i in zone])
                f_star = [float(x) for x in np.linalg.solve(a, -np.array([qdd0[i] for i in zone]))]
            excess = [abs(fs) - Fs[j] for fs, j in zip(f_star, zone, strict=True)]
            w = max(range(len(zone)), key=excess.__getitem__)
            if excess[w] <= 0.0:
                for fs, j in zip(f_star, zone, strict=True):
                    f[j] = fs
                return f, qd, zone
            j = zone.pop(w)  # breaks away: static friction saturates, still opposing the motion
            f[j] = Fs[j] if f_star[w] > 0.0 else -Fs[j]
            qd[j] = float(qd_in[j])  # keeps its velocity, so it can leave the dead-band
        return f, qd, []


# ---------------------------------------------------------------------------------------------- safety


@dataclass
class SafetyState:
    """Safety has no state (its limits are parameters); the dataclass keeps the protocol uniform."""


@dataclass
class Safety:
    """Hardware limits. Ports: ``q``, ``qd`` ``[n]`` (plant state), ``u`` ``[m]`` (the controller's
    last command) -> ``stop``: the reason the episode stops (str) or None.

    ``q_limits`` ``[n, 2]`` (inf for none), ``qd_limits`` ``[n]``, ``u_limits`` ``[m]`` (command
    limits of the actuated joints, used only when ``stop_on_command_limit``: the WAM driver faults
    on a torque over its limit, the Quanser amplifiers saturate instead).
    """

    inputs: ClassVar[tuple[str, ...]] = ("q", "qd", "u")
    outputs: ClassVar[tuple[str, ...]] = ("stop",)

    q_limits: np.ndarray
    qd_limits: np.ndarray
    u_limits: np.ndarray | None = None
    stop_on_command_limit: bool = False
    joint_names: tuple[str, ...] = ()
    state: SafetyState = field(default_factory=SafetyState, init=False, repr=False)

    def __post_init__(self) -> None:
        self.q_limits = np.asarray(self.q_limits, dtype=np.float64)
        self._lo, self._hi = self.q_limits[:, 0].tolist(), self.q_limits[:, 1].tolist()
        self._vmax = np.asarray(self.qd_limits, dtype=np.float64).tolist()

    def _name(self, j: int) -> str:
        return self.joint_names[j] if j < len(self.joint_names) else f"joint {j}"

    def reset(self) -> dict[str, Any]:
        return {"stop": None}

    def update(self, tick: int, inputs: Ports) -> dict[str, Any]:
        q, qd, u = inputs["q"], inputs["qd"], inputs["u"]
        lo, hi, vmax = self._lo, self._hi, self._vmax
        for j, (x, v) in enumerate(zip(q.tolist(), qd.tolist(), strict=True)):
            if not (math.isfinite(x) and math.isfinite(v)):
                return {"stop": f"plant state is not finite ({self._name(j)})"}
            if x < lo[j] or x > hi[j]:
                return {
                    "stop": f"position limit: {self._name(j)} = {x:.4g} outside [{lo[j]:.4g}, {hi[j]:.4g}]"
                }
            if abs(v) > vmax[j]:
                return {"stop": f"velocity limit: |{self._name(j)}'| = {abs(v):.4g} > {vmax[j]:.4g}"}
        if self.stop_on_command_limit and u is not None and self.u_limits is not None:
            for j, x in enumerate(np.asarray(u).tolist()):
                if not abs(x) <= self.u_limits[j]:
                    return {"stop": f"command limit: |u[{j}]| = {abs(x):.4g} > {self.u_limits[j]:.4g}"}
        return {"stop": None}
