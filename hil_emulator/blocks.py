"""Single-purpose emulator blocks with explicit state, each with its update equation.

Conventions: per-joint vectors are float64 ``[n]`` numpy arrays (one robot, no batch axis); time
stamps are integer ns; ``k`` is the 500 Hz tick index, ``T = 2 ms``. Every random block draws from
its own ``numpy.random.Generator`` seeded at construction, so an episode is reproducible.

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
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from hil_emulator.errors import HilConfigError
from hil_emulator.mcap_io import TICK_NS

DT = TICK_NS * 1e-9  # s, one control tick
TWO_PI = 2.0 * math.pi


# ---------------------------------------------------------------------------------------------- sensor


@dataclass
class Encoder:
    """Incremental encoder: ``c_k = round((q_k + bias + w_k) / r)``, ``y_k = r c_k``.

    ``resolution`` r ``[n]`` (rad or m per count), ``bias`` ``[n]`` (calibration offset: where the
    encoder's zero lies, rad or m), ``noise_std`` ``[n]`` (Gaussian w_k before quantisation).
    Counts are int64 and unbounded (continuous joints keep counting through full turns).
    """

    resolution: np.ndarray
    bias: np.ndarray | None = None
    noise_std: np.ndarray | None = None
    seed: int = 0
    rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.resolution = np.asarray(self.resolution, dtype=np.float64)
        n = self.resolution.shape[0]
        self.bias = np.zeros(n) if self.bias is None else np.asarray(self.bias, dtype=np.float64)
        self.noise_std = None if self.noise_std is None else np.asarray(self.noise_std, dtype=np.float64)
        if (self.resolution <= 0).any():
            raise HilConfigError(f"encoder resolution must be > 0, got {self.resolution}")
        self.rng = np.random.default_rng(self.seed)

    def counts(self, q: np.ndarray) -> np.ndarray:
        """Integer counts ``[n]`` (int64) of the true position ``q`` ``[n]``."""
        x = q + self.bias
        if self.noise_std is not None:
            x = x + self.noise_std * self.rng.standard_normal(x.shape[0])
        return np.rint(x / self.resolution).astype(np.int64)

    def position(self, counts: np.ndarray) -> np.ndarray:
        """Measured position ``y = r c`` ``[n]`` (float64)."""
        return counts * self.resolution


def counts_per_rev(n: float) -> float:
    """Resolution (rad/count) of an encoder with ``n`` counts per revolution."""
    return TWO_PI / n


@dataclass
class Sample:
    """A delivered sensor sample: ``tick`` (delivery), ``stamp_ns`` (sample time incl. jitter)."""

    tick: int
    stamp_ns: int
    counts: np.ndarray
    q: np.ndarray


@dataclass
class SensorLink:
    """Sampling jitter, transport delay and drops between the encoder and the controller.

    At tick k the position is sampled at ``t = k T + d_k``, ``d_k ~ N(0, jitter_ns²)`` clipped to
    ``+-T/2`` (first-order: ``q(t) ~ q_k + qd_k d_k``), stamped ``stamp = k T + d_k``, and delivered
    at tick ``k + delay_ticks``; each sample is lost with probability ``drop_prob``. ``push`` returns
    the sample delivered this tick, or None (a gap).
    """

    encoder: Encoder
    delay_ticks: int = 0
    drop_prob: float = 0.0
    jitter_ns: float = 0.0
    seed: int = 1
    queue: deque = field(default_factory=deque, repr=False)
    rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.delay_ticks < 0 or not 0.0 <= self.drop_prob < 1.0 or self.jitter_ns < 0:
            raise HilConfigError("sensor link needs delay_ticks >= 0, 0 <= drop_prob < 1, jitter_ns >= 0")
        self.rng = np.random.default_rng(self.seed)

    def push(self, tick: int, q: np.ndarray, qd: np.ndarray) -> Sample | None:
        d = 0
        if self.jitter_ns > 0:
            d = int(np.clip(round(self.rng.normal(0.0, self.jitter_ns)), -TICK_NS // 2, TICK_NS // 2))
            q = q + qd * (d * 1e-9)
        counts = self.encoder.counts(q)
        dropped = self.drop_prob > 0 and self.rng.random() < self.drop_prob
        if not dropped:
            self.queue.append(
                Sample(tick + self.delay_ticks, tick * TICK_NS + d, counts, self.encoder.position(counts))
            )
        if self.queue and self.queue[0].tick <= tick:
            return self.queue.popleft()
        return None


# ---------------------------------------------------------------------------------------------- filter


@dataclass
class VelocityFilter:
    """Online derivative filter ``G(s) = w s / (s + w)`` (Quanser drivers: w = 50 rad/s), Tustin.

    With ``a = 2 / h`` and ``h`` the time since the previous sample (from the stamps; the nominal
    2 ms when stamps do not increase):
    ``v_k = ((a - w) v_{k-1} + a w (y_k - y_{k-1})) / (a + w)``; first sample: ``v = 0``.
    """

    n: int
    omega: float = 50.0
    v: np.ndarray = field(init=False)
    y_prev: np.ndarray | None = field(init=False, default=None)
    t_prev: int | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.v = np.zeros(self.n)

    def update(self, stamp_ns: int, y: np.ndarray) -> np.ndarray:
        if self.y_prev is None:
            self.y_prev, self.t_prev = y.copy(), stamp_ns
            return self.v.copy()
        dt_ns = stamp_ns - self.t_prev
        h = (dt_ns if dt_ns > 0 else TICK_NS) * 1e-9
        a = 2.0 / h
        self.v = ((a - self.omega) * self.v + (a * self.omega) * (y - self.y_prev)) / (a + self.omega)
        self.y_prev, self.t_prev = y.copy(), stamp_ns
        return self.v.copy()


# ---------------------------------------------------------------------------------------------- actuator


@dataclass
class Actuator:
    """Command path ``u -> delay -> saturation -> dead-band -> force law`` for the actuated joints.

    ``kind``: "torque" (u in N m / N, force = u), "dc_motor" (QUBE: ``tau = k_m (V - k_m qd) / R_m``),
    "ip02" (``F = eta_g K_g eta_m K_t (r_mp V - K_g K_m xd) / (R_m r_mp²)``).
    ``joints``: indices of the actuated joints; ``u_max``: saturation per actuated joint (V or N m);
    ``dead_band``: ``u_eff = sign(u) max(|u| - dead_band, 0)``; ``delay_ticks``: FIFO of commands.
    ``force(u, qd)`` is evaluated at every plant substep (back-EMF uses the current velocity).
    """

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
    queue: deque = field(default_factory=deque, repr=False)
    u_held: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        if self.kind not in ("torque", "dc_motor", "ip02"):
            raise HilConfigError(f"unknown actuator kind {self.kind!r}")
        if self.R_m is None:
            self.R_m = 2.6 if self.kind == "ip02" else 8.4
        self.u_max = np.broadcast_to(np.asarray(self.u_max, dtype=np.float64), (len(self.joints),)).copy()
        self.u_held = np.zeros(len(self.joints))
        self._idx = np.array(self.joints, dtype=np.int64)
        self._g = self._gain()

    def command(self, u: np.ndarray) -> None:
        """Queue a new command (it takes effect ``delay_ticks`` ticks later)."""
        self.queue.append(np.asarray(u, dtype=np.float64).copy())

    def tick(self) -> np.ndarray:
        """Advance one tick: pop the command due now; return the effective (saturated, dead-banded) u."""
        while len(self.queue) > self.delay_ticks:
            self.u_held = self.queue.popleft()
        u = np.clip(self.u_held, -self.u_max, self.u_max)
        if self.dead_band > 0:
            u = np.sign(u) * np.maximum(np.abs(u) - self.dead_band, 0.0)
        return u

    def _gain(self) -> tuple[float, float]:
        """``force = g_u u - g_v qd`` per actuated joint."""
        if self.kind == "dc_motor":
            return self.k_m / self.R_m, self.k_m * self.k_m / self.R_m
        if self.kind == "ip02":
            c = self.eta_g * self.K_g * self.eta_m * self.K_t / (self.R_m * self.r_mp**2)
            return c * self.r_mp, c * self.K_g * self.K_m_ip02
        return 1.0, 0.0

    @property
    def K_m_ip02(self) -> float:
        return self.K_t  # K_m = K_t for the IP02 motor (SI units)

    def force(self, u_eff, qd) -> list[float]:
        """Generalised force (n floats) on the plant from the effective command and the velocity."""
        gu, gv = self._g
        out = [0.0] * self.n
        for i, j in enumerate(self.joints):
            out[j] = gu * float(u_eff[i]) - gv * qd[j]
        return out

    def invert(self, tau: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Command ``u`` (actuated joints) that produces ``tau`` ``[n]`` at velocity ``qd`` (nominal law)."""
        gu, gv = self._gain()
        return (tau[self._idx] + gv * qd[self._idx]) / gu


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
        Python (n is at most a few joints; numpy per-call overhead would dominate).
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
                mag = Fc[j] + (Fs[j] - Fc[j]) * math.exp(-((v / vs[j]) ** 2))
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
class Safety:
    """Hardware limits; ``check`` returns a reason string (episode stops) or None.

    ``q_limits`` ``[n, 2]`` (inf for none), ``qd_limits`` ``[n]``, ``u_limits`` ``[m]`` (command
    limits of the actuated joints, used only when ``stop_on_command_limit``: the WAM driver faults
    on a torque over its limit, the Quanser amplifiers saturate instead).
    """

    q_limits: np.ndarray
    qd_limits: np.ndarray
    u_limits: np.ndarray | None = None
    stop_on_command_limit: bool = False
    joint_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.q_limits = np.asarray(self.q_limits, dtype=np.float64)
        self._lo, self._hi = self.q_limits[:, 0].tolist(), self.q_limits[:, 1].tolist()
        self._vmax = np.asarray(self.qd_limits, dtype=np.float64).tolist()

    def _name(self, j: int) -> str:
        return self.joint_names[j] if j < len(self.joint_names) else f"joint {j}"

    def check(self, q: np.ndarray, qd: np.ndarray, u: np.ndarray | None = None) -> str | None:
        lo, hi, vmax = self._lo, self._hi, self._vmax
        for j, (x, v) in enumerate(zip(q.tolist(), qd.tolist(), strict=True)):
            if not (math.isfinite(x) and math.isfinite(v)):
                return f"plant state is not finite ({self._name(j)})"
            if x < lo[j] or x > hi[j]:
                return f"position limit: {self._name(j)} = {x:.4g} outside [{lo[j]:.4g}, {hi[j]:.4g}]"
            if abs(v) > vmax[j]:
                return f"velocity limit: |{self._name(j)}'| = {abs(v):.4g} > {vmax[j]:.4g}"
        if self.stop_on_command_limit and u is not None and self.u_limits is not None:
            for j, x in enumerate(np.asarray(u).tolist()):
                if not abs(x) <= self.u_limits[j]:
                    return f"command limit: |u[{j}]| = {abs(x):.4g} > {self.u_limits[j]:.4g}"
        return None


# ---------------------------------------------------------------------------------------------- clock


@dataclass
class DeadlineClock:
    """Counts controller calls over ``deadline_ns`` (2 ms); ``policy`` for a late result:

    "hold": the late command is discarded, the actuator keeps the previous one;
    "skip": the late command is applied, the next controller call is skipped (the loop catches up);
    "log": only counted and logged, the late command is applied (deterministic emulation on a
    loaded machine).
    """

    deadline_ns: int = TICK_NS
    policy: str = "hold"
    durations_ns: list[int] = field(default_factory=list)
    misses: int = 0
    skip_next: bool = False

    def __post_init__(self) -> None:
        if self.policy not in ("hold", "skip", "log"):
            raise HilConfigError(f"deadline policy must be 'hold', 'skip' or 'log', got {self.policy!r}")

    def record(self, duration_ns: int) -> bool:
        """Log one call; True if it missed the deadline."""
        self.durations_ns.append(duration_ns)
        miss = duration_ns > self.deadline_ns
        if miss:
            self.misses += 1
        return miss

    def latency_us(self) -> dict[str, float]:
        if not self.durations_ns:
            return {"p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan")}
        d = np.asarray(self.durations_ns) * 1e-3
        return {
            "p50_us": float(np.percentile(d, 50)),
            "p99_us": float(np.percentile(d, 99)),
            "max_us": float(d.max()),
        }
