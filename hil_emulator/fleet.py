"""Fleet mode: E emulated episodes stepped together, tick by tick, on arrays with a leading episode axis.

Each episode is a :class:`~hil_emulator.hardware.Hardware` (its own encoder, link, actuator, friction
and safety parameters and seeds) and a float64 rigid-body plant (:class:`sim.rigid_body.RigidBodyModel`:
the robot's tree with the episode's parameters ``theta``). :class:`FleetHardware` stacks E of them into
arrays; :func:`run_fleet` then runs the single-episode tick order (:mod:`hil_emulator.loop`) for all
episodes at once:

1. **sensor** -- jitter, quantisation, encoder noise, delay, drops (the laws and the chunked random
   streams of :class:`~hil_emulator.blocks.SensorLink`, per episode; :mod:`hil_emulator.streams`);
   then the injected sensor faults (:class:`~hil_emulator.faults.FaultSchedule`);
2. **controller** -- one batched call for the episodes with a delivered sample
   (:mod:`hil_emulator.fleet_controllers`; a learned model evaluates all of them in one launch); an
   injected deadline overrun keeps the previous command (the ``hold`` policy);
3. **actuator** -- delay, saturation, dead-band; then the injected actuator faults;
4. **safety** -- position / velocity (/ command) limits; a stopped episode is frozen and keeps its
   reason;
5. **plant** -- ``substeps`` RK4 steps of the batched float64 Warp tree kernel
   (:func:`warp_kernels.tree_launcher.TreeDynamics.rk4_step`, one parameter row per episode), the
   motor law and Karnopp stick-slip friction (:meth:`FleetHardware.friction_step`) per substep.

The controller's clock is virtual with a fixed modelled latency under the deadline (the
single-episode default), so a fleet is bit-reproducible from its seeds. Equivalence: with the same
hardware, plant and controller, episode e of a fleet follows the single-episode emulator's
trajectory bit for bit when the controller's model evaluates the same way batched and alone (the
closed-form and rigid-body models; a Warp-backed learned model runs a batched kernel in the fleet and a
single-state kernel alone: equal to float64 rounding, see ``tests/test_hil_fleet.py``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from hil_emulator.blocks import DT, jitter_ticks_ns
from hil_emulator.errors import HilConfigError
from hil_emulator.faults import FaultSchedule
from hil_emulator.hardware import Hardware
from hil_emulator.loop import swing_up_of
from hil_emulator.mcap_io import TICK_NS
from hil_emulator.streams import ChunkedDraws
from sim.rigid_body import RigidBodyModel, launcher


def _stack(rows, dtype=np.float64) -> np.ndarray:
    return np.stack([np.asarray(r, dtype=dtype) for r in rows])


# ---------------------------------------------------------------------------------------------- hardware


@dataclass
class FleetHardware:
    """E episodes' hardware and plants as arrays (built by :meth:`stack`; read-only afterwards).

    Sensor: ``resolution, bias, noise_std [E, n]`` (``has_noise [E]``), ``sensor_delay [E]`` ticks,
    ``drop_prob, jitter_ns [E]``, ``encoder_seed, link_seed [E]``. Actuator: ``joints`` (actuated),
    ``u_max [E, m]``, ``dead_band [E]``, ``actuator_delay`` (ticks, one for all episodes), motor law
    ``g_u, g_v [E]``. Friction: ``F_s, F_c, v_s [E, n]``, ``dv`` (one for all; ``F_s = 0`` everywhere
    without friction). Safety: ``q_lo, q_hi [E, n]``, ``qd_max [E, n]``, ``u_limit [E, m]`` with
    ``stop_on_command_limit`` (a vectorised screen), ``safety`` the episodes' Safety blocks (which
    word the reasons). Plant: ``theta [E, P]`` of one tree, ``substeps``.
    """

    n: int
    joints: tuple[int, ...]
    resolution: np.ndarray
    bias: np.ndarray
    noise_std: np.ndarray
    has_noise: np.ndarray
    sensor_delay: np.ndarray
    drop_prob: np.ndarray
    jitter_ns: np.ndarray
    encoder_seed: np.ndarray
    link_seed: np.ndarray
    u_max: np.ndarray
    dead_band: np.ndarray
    actuator_delay: int
    g_u: np.ndarray
    g_v: np.ndarray
    F_s: np.ndarray
    F_c: np.ndarray
    v_s: np.ndarray
    dv: float
    q_lo: np.ndarray
    q_hi: np.ndarray
    qd_max: np.ndarray
    u_limit: np.ndarray
    stop_on_command_limit: bool
    safety: tuple
    theta: np.ndarray
    tree: object
    substeps: int

    @property
    def episodes(self) -> int:
        return self.theta.shape[0]

    @classmethod
    def stack(cls, hardware: list[Hardware], plants: list[RigidBodyModel]) -> FleetHardware:
        """The arrays of E episodes' ``hardware`` and rigid-body ``plants`` (one tree for all)."""
        if not hardware or len(hardware) != len(plants):
            raise HilConfigError("a fleet needs one hardware and one plant per episode (and at least one)")
        tree = plants[0].tree
        if any(p.tree is not tree for p in plants) or any(not isinstance(p, RigidBodyModel) for p in plants):
            raise HilConfigError("a fleet's plants are one robot's rigid-body model with per-episode theta")
        h0 = hardware[0]
        n = h0.actuator.n
        same = [
            (h.actuator.joints, h.actuator.kind, h.actuator.delay_ticks, h.substeps, h.friction is None)
            for h in hardware
        ]
        if len(set(same)) != 1:
            raise HilConfigError(
                "a fleet's episodes share the actuated joints, actuator kind and delay, substeps and "
                "whether there is friction"
            )
        zeros = np.zeros(n)
        fr = [h.friction for h in hardware]
        safety = [h.safety for h in hardware]
        lims = [
            s.u_limits if s.u_limits is not None else np.full(len(h0.actuator.joints), np.inf) for s in safety
        ]
        return cls(
            n=n,
            joints=tuple(h0.actuator.joints),
            resolution=_stack(h.encoder.resolution for h in hardware),
            bias=_stack(h.encoder.bias for h in hardware),
            noise_std=_stack(zeros if h.encoder.noise_std is None else h.encoder.noise_std for h in hardware),
            has_noise=np.array([h.encoder.noise_std is not None for h in hardware]),
            sensor_delay=np.array([h.link.delay_ticks for h in hardware], dtype=np.int64),
            drop_prob=np.array([h.link.drop_prob for h in hardware]),
            jitter_ns=np.array([h.link.jitter_ns for h in hardware]),
            encoder_seed=np.array([h.encoder.seed for h in hardware], dtype=np.int64),
            link_seed=np.array([h.link.seed for h in hardware], dtype=np.int64),
            u_max=_stack(h.actuator.u_max for h in hardware),
            dead_band=np.array([h.actuator.dead_band for h in hardware]),
            actuator_delay=int(h0.actuator.delay_ticks),
            g_u=np.array([h.actuator.law.g_u for h in hardware]),
            g_v=np.array([h.actuator.law.g_v for h in hardware]),
            F_s=_stack(zeros if f is None else f.F_s for f in fr),
            F_c=_stack(zeros if f is None else f.F_c for f in fr),
            v_s=_stack(np.ones(n) if f is None else f.v_s for f in fr),
            dv=float(fr[0].dv) if fr[0] is not None else 0.0,
            q_lo=_stack(s.q_limits[:, 0] for s in safety),
            q_hi=_stack(s.q_limits[:, 1] for s in safety),
            qd_max=_stack(np.broadcast_to(s.qd_limits, (n,)) for s in safety),
            u_limit=_stack(lims),
            stop_on_command_limit=bool(safety[0].stop_on_command_limit),
            safety=tuple(safety),
            theta=_stack(p.theta for p in plants),
            tree=tree,
            substeps=int(h0.substeps),
        )


# ---------------------------------------------------------------------------------------------- sensor


@dataclass
class FleetSensorState:
    """Samples in flight per episode (rings ``[S, E, ...]`` with ``S = max delay + 1``), the number
    taken, and the streams (encoder noise ``[E, n]``; jitter and drops ``[E, 1]`` per tick)."""

    stamp_ns: np.ndarray
    counts: np.ndarray
    y: np.ndarray
    valid: np.ndarray
    noise: ChunkedDraws
    jitter: ChunkedDraws
    drop: ChunkedDraws
    taken: int = 0


class FleetSensor:
    """:class:`~hil_emulator.blocks.SensorLink` and its :class:`~hil_emulator.blocks.Encoder` on E
    episodes: ``update(tick, q [E, n], qd [E, n]) -> (delivered [E], stamp_ns [E], counts, y [E, n])``,
    the same update equations and per-episode random streams."""

    def __init__(self, hw: FleetHardware):
        self.hw = hw
        self.reset()

    def reset(self) -> None:
        hw = self.hw
        e, n = hw.episodes, hw.n
        slots = int(hw.sensor_delay.max()) + 1
        enc = [np.random.default_rng(int(s)) for s in hw.encoder_seed]
        link = [np.random.default_rng(int(s)) for s in hw.link_seed]
        self.state = FleetSensorState(
            np.zeros((slots, e), dtype=np.int64),
            np.zeros((slots, e, n), dtype=np.int64),
            np.zeros((slots, e, n)),
            np.zeros((slots, e), dtype=bool),
            ChunkedDraws(enc, n, "normal", hw.has_noise),
            ChunkedDraws(link, 1, "normal", hw.jitter_ns > 0),
            ChunkedDraws(link, 1, "uniform", hw.drop_prob > 0),
        )
        self._rows = np.arange(e)

    def update(self, tick: int, q: np.ndarray, qd: np.ndarray):
        hw, st = self.hw, self.state
        z = st.jitter.next()[:, 0]
        d = np.zeros(hw.episodes, dtype=np.int64)
        for e in np.flatnonzero(hw.jitter_ns > 0):  # the link's rounding, episode by episode
            d[e] = jitter_ticks_ns(hw.jitter_ns[e] * float(z[e]))
        q = np.where((d != 0)[:, None], q + qd * (d * 1e-9)[:, None], q)
        x = q + hw.bias
        noise = st.noise.next()
        x = np.where(hw.has_noise[:, None], x + hw.noise_std * noise, x)
        counts = np.rint(x / hw.resolution).astype(np.int64)
        y = counts * hw.resolution
        u = st.drop.next()[:, 0]
        dropped = (hw.drop_prob > 0) & (u < hw.drop_prob)
        slots = st.stamp_ns.shape[0]
        i = st.taken % slots
        st.stamp_ns[i] = tick * TICK_NS + d
        st.counts[i] = counts
        st.y[i] = y
        st.valid[i] = ~dropped
        j = (st.taken - hw.sensor_delay) % slots
        r = self._rows
        delivered = (st.taken >= hw.sensor_delay) & st.valid[j, r]
        st.taken += 1
        return delivered, st.stamp_ns[j, r], st.counts[j, r], st.y[j, r]


# ---------------------------------------------------------------------------------------------- actuator


class FleetActuator:
    """:class:`~hil_emulator.blocks.Actuator` on E episodes: ``update(u [E, m]) -> u_eff [E, m]``
    (delay, saturation, dead-band)."""

    def __init__(self, hw: FleetHardware):
        self.hw = hw
        self.reset()

    def reset(self) -> None:
        hw = self.hw
        self.pending = np.zeros((hw.actuator_delay, hw.episodes, len(hw.joints)))
        self.head = 0

    def update(self, u: np.ndarray) -> np.ndarray:
        hw = self.hw
        u = np.array(u, dtype=np.float64)
        if hw.actuator_delay:
            held = self.pending[self.head].copy()
            self.pending[self.head] = u
            self.head = (self.head + 1) % hw.actuator_delay
        else:
            held = u
        u_eff = np.clip(held, -hw.u_max, hw.u_max)
        band = hw.dead_band[:, None]
        return np.where(band > 0, np.sign(u_eff) * np.maximum(np.abs(u_eff) - band, 0.0), u_eff)


# ---------------------------------------------------------------------------------------------- safety


def safety_stops(
    hw: FleetHardware, q: np.ndarray, qd: np.ndarray, u: np.ndarray, running: np.ndarray | None = None
) -> list[str | None]:
    """Per episode the :class:`~hil_emulator.blocks.Safety` stop reason at ``(q, qd)`` with the last
    command ``u`` (None: go on; always None for an episode not ``running [E]``, stopped already): a
    vectorised screen, then the episode's Safety block for the flagged."""
    finite = np.isfinite(q) & np.isfinite(qd)
    bad = ~finite | (q < hw.q_lo) | (q > hw.q_hi) | (np.abs(qd) > hw.qd_max)
    flagged = bad.any(1)
    if hw.stop_on_command_limit:
        flagged |= ~(np.abs(u) <= hw.u_limit).all(1)
    if running is not None:
        flagged &= running
    out: list[str | None] = [None] * q.shape[0]
    for e in np.flatnonzero(flagged):  # the episode's own Safety block words the reason
        out[e] = hw.safety[e].update(0, {"q": q[e], "qd": qd[e], "u": u[e]})["stop"]
    return out


# ---------------------------------------------------------------------------------------------- plant


class _RowBuffers:
    """Float64 Warp arrays of E rows with their numpy views; a kernel runs on the first k rows
    (``views(k)``, cached per k), filled with the k episodes it evaluates."""

    def __init__(self, shapes: dict[str, tuple[int, ...]]):
        import warp as wp

        self.arrays = {k: wp.zeros(s, dtype=wp.float64, device="cpu") for k, s in shapes.items()}
        self.np = {k: a.numpy() for k, a in self.arrays.items()}
        self._views: dict[int, dict] = {}

    def views(self, k: int) -> dict:
        if k not in self._views:
            self._views[k] = {name: a[:k] for name, a in self.arrays.items()}
        return self._views[k]


class FleetPlant:
    """The E plants: state ``q, qd [E, n]`` advanced by :meth:`step` (module docstring, stage 5) with
    the batched float64 tree kernels; episodes not ``active`` keep their state and are not evaluated
    (each episode's numbers do not depend on which others are in the batch)."""

    def __init__(self, hw: FleetHardware, q0: np.ndarray, qd0: np.ndarray):
        import warp as wp

        self.hw = hw
        self.dyn = launcher(hw.tree)
        e, n, p = hw.episodes, hw.n, hw.theta.shape[1]
        self.q0 = np.broadcast_to(np.asarray(q0, dtype=np.float64), (e, n)).copy()
        self.qd0 = np.broadcast_to(np.asarray(qd0, dtype=np.float64), (e, n)).copy()
        self._work = self.dyn.new_work(e)  # rows 0..k-1 serve a launch on k episodes
        state = {"theta": (e, p), "q": (e, n), "qd": (e, n), "tau": (e, n)}
        self._step_bufs = _RowBuffers({**state, "q_out": (e, n), "qd_out": (e, n)})
        self._fwd_bufs = _RowBuffers({**state, "qdd": (e, n), "minv": (e, n, n)})
        self._step_rows: np.ndarray | None = None  # the episodes whose theta _step_bufs holds
        self._h = wp.zeros(1, dtype=wp.float64, device="cpu")
        self._h.numpy()[0] = DT / hw.substeps
        self.reset()

    def reset(self) -> None:
        self.q, self.qd = self.q0.copy(), self.qd0.copy()
        self.tau = np.zeros_like(self.q)

    def _rk4(self, rows: np.ndarray, q, qd, tau) -> tuple[np.ndarray, np.ndarray]:
        """One RK4 substep of episodes ``rows [k]`` from ``(q, qd) [k, n]`` with ``tau`` held."""
        k, buf = len(rows), self._step_bufs
        if self._step_rows is None or not np.array_equal(rows, self._step_rows):
            buf.np["theta"][:k] = self.hw.theta[rows]
            self._step_rows = rows.copy()
        buf.np["q"][:k], buf.np["qd"][:k], buf.np["tau"][:k] = q, qd, tau
        v = buf.views(k)
        self.dyn.rk4_step(v["theta"], v["q"], v["qd"], v["tau"], self._h, v["q_out"], v["qd_out"], self._work)
        return buf.np["q_out"][:k].copy(), buf.np["qd_out"][:k].copy()

    def forward(self, rows: np.ndarray, q, qd, tau) -> tuple[np.ndarray, np.ndarray]:
        """``(qdd [k, n], H^-1 [k, n, n])`` of episodes ``rows`` at ``(q, qd, tau) [k, n]``."""
        k, buf = len(rows), self._fwd_bufs
        buf.np["theta"][:k] = self.hw.theta[rows]
        buf.np["q"][:k], buf.np["qd"][:k], buf.np["tau"][:k] = q, qd, tau
        v = buf.views(k)
        self.dyn.forward(v["theta"], v["q"], v["qd"], v["tau"], v["qdd"], v["minv"], self._work)
        return buf.np["qdd"][:k].copy(), buf.np["minv"][:k].copy()

    def step(self, u_eff: np.ndarray, active: np.ndarray) -> None:
        """One tick with the effective command ``u_eff [E, m]`` held; only ``active [E]`` episodes move
        (and are evaluated)."""
        hw = self.hw
        rows = np.flatnonzero(active)
        if not len(rows):  # every episode stopped: nothing moves
            self.tau = np.zeros_like(self.q)
            return
        q, qd = self.q[rows], self.qd[rows]
        j = list(hw.joints)
        tau = np.zeros_like(q)
        for _ in range(hw.substeps):
            tau = np.zeros_like(q)
            tau[:, j] = hw.g_u[rows, None] * u_eff[rows] - hw.g_v[rows, None] * qd[:, j]
            f, qd_f, stuck = friction_step(self, rows, q, qd, tau)
            q_new, qd_new = self._rk4(rows, q, qd_f, tau + f)
            q = np.where(stuck, q, q_new)
            qd = np.where(stuck, 0.0, qd_new)
        self.q, self.qd = self.q.copy(), self.qd.copy()
        self.q[rows], self.qd[rows] = q, qd
        self.tau = np.zeros_like(self.q)
        self.tau[rows] = tau


def _slip(v: np.ndarray, fs: np.ndarray, fc: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """The Stribeck slip friction ``-sign(v) (F_c + (F_s - F_c) exp(-(v / v_s)^2))`` elementwise (the
    single-episode law's operations, numpy's exp as there)."""
    mag = fc + (fs - fc) * np.exp(-((v / vs) ** 2))
    return np.where(v > 0.0, -mag, mag)


def friction_step(plant: FleetPlant, episodes: np.ndarray, q: np.ndarray, qd: np.ndarray, tau: np.ndarray):
    """:meth:`~hil_emulator.blocks.StickSlipFriction.resolve` on the episodes ``episodes [k]`` at
    ``(q, qd, tau) [k, n]``: ``(f, qd, stuck)`` ``[k, n]`` (friction, velocity with stuck joints zeroed,
    the stuck mask), the same law and the same shrinking of the stuck set, with H^-1 and the
    accelerations from the batched forward kernel."""
    hw = plant.hw
    fs, fc, vs = hw.F_s[episodes], hw.F_c[episodes], hw.v_s[episodes]
    zone = (fs > 0.0) & (-hw.dv < qd) & (qd < hw.dv)
    qd_in = qd
    qd = np.where(zone, 0.0, qd)
    f = np.zeros_like(qd)
    slip = ~zone & (qd != 0.0)
    f[slip] = _slip(qd[slip], fs[slip], fc[slip], vs[slip])
    stuck = np.zeros_like(zone)
    rows = np.flatnonzero(zone.any(1))
    while len(rows):
        qdd0, minv = plant.forward(episodes[rows], q[rows], qd[rows], tau[rows] + f[rows])
        z = zone[rows]
        f_star = np.zeros_like(qdd0)
        for pattern in {tuple(r) for r in z.tolist()}:  # one solve per stuck set, as the law solves it
            sel = (z == pattern).all(1)
            idx = np.flatnonzero(pattern)
            if len(idx) == 1:
                f_star[sel, idx[0]] = -qdd0[sel, idx[0]] / minv[sel, idx[0], idx[0]]
            else:
                a = minv[sel][:, idx][:, :, idx]
                f_star[np.ix_(sel, idx)] = np.linalg.solve(a, -qdd0[sel][:, idx][..., None])[..., 0]
        excess = np.where(z, np.abs(f_star) - fs[rows], -np.inf)
        w = np.argmax(excess, axis=1)
        holds = excess[np.arange(len(rows)), w] <= 0.0
        done = rows[holds]
        f[done] = np.where(zone[done], f_star[holds], f[done])
        stuck[done] = zone[done]
        br, bw = rows[~holds], w[~holds]  # breaks away: static friction saturates, opposing the motion
        f[br, bw] = np.where(f_star[~holds, bw] > 0.0, fs[br, bw], -fs[br, bw])
        qd[br, bw] = qd_in[br, bw]
        zone[br, bw] = False
        rows = br[zone[br].any(1)]
    return f, qd, stuck


# ---------------------------------------------------------------------------------------------- loop


@dataclass
class FleetResult:
    """Traces of E episodes: ``q, qd [K+1, E, n]`` plant truth (frozen after a stop), ``u [K, E, m]``
    effective commands; per episode ``ticks [E]`` (ticks run), ``stop_reason`` (None: ran to the end),
    ``controller_calls, overruns [E]``; ``wall_s`` of the loop."""

    system: str
    q: np.ndarray
    qd: np.ndarray
    u: np.ndarray
    ticks: np.ndarray
    stop_reason: list[str | None]
    controller_calls: np.ndarray
    overruns: np.ndarray
    wall_s: float
    events: list[tuple[int, int, str, str]] = field(default_factory=list)  # (episode, tick, kind, detail)

    @property
    def episodes(self) -> int:
        return self.q.shape[1]

    @classmethod
    def merge(cls, parts: list[tuple[list[int], FleetResult]]) -> FleetResult:
        """The results of fleets run apart (parts of one campaign: each with its campaign episode
        indices), as one in episode-index order; ``wall_s`` the longest part's."""
        if len(parts) == 1 and parts[0][0] == sorted(parts[0][0]):
            return parts[0][1]
        index = np.concatenate([np.asarray(i, dtype=np.int64) for i, _ in parts])
        order = np.argsort(index, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))  # position of each part row in the merged result
        results = [r for _, r in parts]
        offsets = np.cumsum([0] + [r.episodes for r in results[:-1]])
        events = sorted(
            (int(rank[int(e) + int(o)]), k, kind, d)
            for r, o in zip(results, offsets, strict=True)
            for e, k, kind, d in r.events
        )
        reasons = [x for r in results for x in r.stop_reason]
        return cls(
            results[0].system,
            np.concatenate([r.q for r in results], axis=1)[:, order],
            np.concatenate([r.qd for r in results], axis=1)[:, order],
            np.concatenate([r.u for r in results], axis=1)[:, order],
            np.concatenate([r.ticks for r in results])[order],
            [reasons[i] for i in order],
            np.concatenate([r.controller_calls for r in results])[order],
            np.concatenate([r.overruns for r in results])[order],
            max(r.wall_s for r in results),
            events,
        )

    def trace(self, e: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Episode e's ``q, qd [ticks+1, n]`` and ``u [ticks, m]`` (as the single-episode result's)."""
        k = int(self.ticks[e])
        return self.q[: k + 1, e], self.qd[: k + 1, e], self.u[:k, e]


def run_fleet(
    system_name: str,
    hw: FleetHardware,
    controller,
    duration_s: float,
    q0: np.ndarray,
    qd0: np.ndarray | None = None,
    faults: FaultSchedule | None = None,
    progress=None,
    plant: FleetPlant | None = None,
) -> FleetResult:
    """Run E episodes together for ``duration_s`` (module docstring). ``controller``: a fleet
    controller (:mod:`hil_emulator.fleet_controllers`) for ``hw.episodes`` episodes; ``q0``, ``qd0``:
    the start (``[n]`` or ``[E, n]``); ``faults``: injected faults; ``progress``: called with the
    number of ticks done every 50 ticks; ``plant``: the plant (default :class:`FleetPlant` from ``q0``,
    ``qd0``; e.g. :class:`hil_emulator.fleet_newton.NewtonFleetPlant`), reset before the run."""
    e, n, m = hw.episodes, hw.n, len(hw.joints)
    faults = faults or FaultSchedule.none(e)
    sensor, actuator = FleetSensor(hw), FleetActuator(hw)
    if plant is None:
        plant = FleetPlant(hw, q0, np.zeros(n) if qd0 is None else qd0)
    plant.reset()
    controller.reset()
    controller.warm_up(plant.q)
    k_ticks = int(round(duration_s / DT))
    qs, qds = np.empty((k_ticks + 1, e, n)), np.empty((k_ticks + 1, e, n))
    us = np.zeros((k_ticks, e, m))
    u_cmd, u_hold = np.zeros((e, m)), np.zeros((e, m))
    running = np.ones(e, dtype=bool)
    ticks = np.full(e, k_ticks, dtype=np.int64)
    reasons: list[str | None] = [None] * e
    calls, overruns = np.zeros(e, dtype=np.int64), np.zeros(e, dtype=np.int64)
    events: list[tuple[int, int, str, str]] = []
    wall0 = time.perf_counter()
    for k in range(k_ticks):
        qs[k], qds[k] = plant.q, plant.qd
        delivered, stamp, _, y = sensor.update(k, plant.q, plant.qd)
        delivered, y = faults.sensor(k, delivered, y, plant.q)
        call = delivered & running
        if call.any():
            rows = np.flatnonzero(call)
            u_cmd[rows] = controller.step(rows, stamp[rows], y[rows])
            calls[rows] += 1
            late = faults.overrun(k)[rows]
            overruns[rows[late]] += 1
            u_hold[rows[~late]] = u_cmd[rows[~late]]
        u_eff = faults.actuator(k, actuator.update(u_hold))
        for i, reason in enumerate(safety_stops(hw, plant.q, plant.qd, u_cmd, running)):
            if reason is not None:
                running[i], ticks[i], reasons[i] = False, k, reason
                events.append((i, k, "safety_stop", reason))
        us[k] = np.where(running[:, None], u_eff, 0.0)
        was = running.copy()
        plant.step(u_eff, running)
        bad = was & ~np.isfinite(plant.q + plant.qd).all(1)
        for i in np.flatnonzero(bad):
            running[i], ticks[i] = False, k + 1
            reasons[i] = f"plant diverged (non-finite state) in tick {k}"
            events.append((int(i), k, "safety_stop", reasons[i]))
        if progress is not None and (k + 1) % 50 == 0:
            progress(k + 1)
    qs[k_ticks], qds[k_ticks] = plant.q, plant.qd
    return FleetResult(
        system_name,
        qs,
        qds,
        us,
        ticks,
        reasons,
        calls,
        overruns,
        time.perf_counter() - wall0,
        events,
    )


def swing_up_metrics(result: FleetResult) -> list[dict]:
    """Per episode the single-episode swing-up criterion (:func:`hil_emulator.loop.swing_up_of`) and
    the peak |arm| (joint 0) excursion (rad or m)."""
    out = []
    for e in range(result.episodes):
        q, _, _ = result.trace(e)
        m = swing_up_of(q[:, 1], result.stop_reason[e] is not None)
        out.append({**m, "peak_arm_rad": float(np.abs(q[:, 0]).max())})
    return out
