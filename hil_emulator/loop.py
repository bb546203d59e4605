"""The clocked 500 Hz loop: the tick order, implemented once (:func:`run_tick`), and the episode.

Tick order (tick k, log time ``k T``, T = 2 ms), the plant's output ports holding x_k at the start:

1. **sensor** (:class:`~hil_emulator.blocks.SensorLink`: jitter, quantise, noise, delay, drop) reads
   the plant's ports; ``/truth`` (x_k and the force applied over the last tick) is logged, then
   ``/sensors`` when a sample is delivered.
2. **controller** (:class:`ControllerStage`, only on a delivered sample): ``controller.step`` with its
   compute time measured and modelled (:class:`~hil_emulator.clock.ControllerClock`); ``/command``
   and ``/controller/timing`` are logged. Over the deadline (on the clock's time): counted, an
   ``/events`` entry, and the policy applies ("hold": keep the previous command; "skip": apply it and
   skip the next call; "log": apply it).
3. **actuator** (:class:`~hil_emulator.blocks.Actuator`): the held command through delay,
   saturation and dead-band.
4. **safety** (:class:`~hil_emulator.blocks.Safety`): joint position/velocity (and, for the WAM,
   command) limits on x_k; a violation ends the episode with a reason logged on ``/events`` -- it is
   a result, not an exception.
5. **plant** (:class:`PlantBlock`): ``substeps`` RK4 steps with the motor law and stick-slip
   friction -> x_{k+1} (a non-finite state ends the episode like a safety stop).

Record mode runs all five stages (:func:`run_episode`); replay mode
(:func:`hil_emulator.emulator.replay`) runs the same :func:`run_tick` with a recording's sensor
stream as the sensor stage and no actuator, safety or plant. Every stage is a block
(:mod:`hil_emulator.protocol`): the tick function hands each one the port values of the stages before
it, and reads nothing else. With the virtual clock (the default) nothing depends on the machine: a
recording is bit-reproducible for a given seed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import numpy as np

from hil_emulator.blocks import DT, MotorLaw, StickSlipFriction
from hil_emulator.clock import ControllerClock, latency_us
from hil_emulator.controllers import wam_reference, wrap
from hil_emulator.errors import HilConfigError
from hil_emulator.mcap_io import TICK_NS
from hil_emulator.mcap_writer import McapLogWriter, json_floats
from hil_emulator.plant import Plant
from hil_emulator.protocol import (
    Block,
    Ports,
    ReportingController,
    check_block,
    check_controller,
    check_wiring,
)
from sim.rigid_body import rigid_body_model

DEADLINE_POLICIES = ("hold", "skip", "log")
UPRIGHT_TOL = 0.2  # rad: the pendulum counts as upright within this of pi
UPRIGHT_HOLD_S = 1.0  # s: a swing-up succeeds if the pendulum stays upright this long until the end


# ---------------------------------------------------------------------------------------------- plant


class PlantBlock:
    """The plant as a block. Ports: ``u_eff`` ``[m]`` (effective command, held over the tick) ->
    ``q``, ``qd`` ``[n]`` (state after the tick), ``tau`` ``[n]`` (actuator force of the last
    substep), ``finite`` (bool: the state is finite).

    ``model``: the plant's DynamicsModel; ``q0``, ``qd0`` ``[n]``: the state ``reset()`` starts from;
    ``substeps`` RK4 steps per tick; ``friction``: stick-slip law or None; ``motor``: the motor law
    evaluated at every substep. The state is the :class:`~hil_emulator.plant.Plant` integrator
    (``q``, ``qd``, ``tau_applied``, ``stuck``), made by ``reset()``.
    """

    inputs: ClassVar[tuple[str, ...]] = ("u_eff",)
    outputs: ClassVar[tuple[str, ...]] = ("q", "qd", "tau", "finite")

    def __init__(self, model, q0, qd0, *, substeps: int, friction: StickSlipFriction | None, motor: MotorLaw):
        self.model, self.substeps, self.friction, self.motor = model, substeps, friction, motor
        self.q0 = np.asarray(q0, dtype=np.float64).copy()
        self.qd0 = np.asarray(qd0, dtype=np.float64).copy()
        self.state: Plant | None = None

    def reset(self) -> dict[str, Any]:
        self.state = Plant(self.model, self.q0, self.qd0, substeps=self.substeps, friction=self.friction)
        return self._ports()

    def update(self, tick: int, inputs: Ports) -> dict[str, Any]:
        self.state.step(self.motor, inputs["u_eff"], DT)
        return self._ports()

    def _ports(self) -> dict[str, Any]:
        p = self.state
        finite = math.isfinite(sum(p.q.tolist()) + sum(p.qd.tolist()))
        return {"q": p.q, "qd": p.qd, "tau": p.tau_applied, "finite": finite}


# ---------------------------------------------------------------------------------------------- controller


@dataclass
class ControllerStageState:
    """The last command computed (``u [m]``, ``tau_des [n]``), the command sent to the actuator
    (``u_hold [m]``), whether the next call is skipped, and per call the clock's durations (ns) and
    the deadline misses."""

    u: np.ndarray
    tau_des: np.ndarray
    u_hold: np.ndarray
    skip_next: bool = False
    misses: int = 0
    modelled_ns: list[int] = field(default_factory=list)
    measured_ns: list[int] = field(default_factory=list)

    @property
    def calls(self) -> int:
        return len(self.measured_ns)


class ControllerStage:
    """A controller, its clock and its deadline as a block.

    Ports: ``delivered``, ``stamp_ns``, ``y`` (the sensor's) -> ``called`` (the controller ran),
    ``skipped`` (a call skipped after a late result), ``u`` ``[m]`` / ``tau_des`` ``[n]`` (the last
    computed command), ``u_hold`` ``[m]`` (the command for the actuator), ``miss`` (this call's result
    was late), ``duration_ns`` / ``modelled_ns`` / ``measured_ns`` (this call's times, 0 when not
    called), and from a :class:`~hil_emulator.protocol.ReportingController`'s ``report()`` after the
    call: ``uncertainty`` (float, None for other controllers or when not called), ``fallback`` (bool)
    and ``events`` (``[(kind, detail)]``). ``deadline_ns`` (default one tick) and ``policy`` in
    :data:`DEADLINE_POLICIES` (see the module docstring); ``m`` actuated joints, ``n`` joints.
    """

    inputs: ClassVar[tuple[str, ...]] = ("delivered", "stamp_ns", "y")
    outputs: ClassVar[tuple[str, ...]] = (
        "called",
        "skipped",
        "u",
        "tau_des",
        "u_hold",
        "miss",
        "duration_ns",
        "modelled_ns",
        "measured_ns",
        "uncertainty",
        "fallback",
        "events",
    )

    def __init__(
        self,
        controller,
        m: int,
        n: int,
        *,
        clock: ControllerClock | None = None,
        deadline_ns: int = TICK_NS,
        policy: str = "hold",
    ):
        if policy not in DEADLINE_POLICIES:
            raise HilConfigError(f"deadline policy must be 'hold', 'skip' or 'log', got {policy!r}")
        if not (isinstance(deadline_ns, int) and deadline_ns > 0):
            raise HilConfigError(f"deadline must be a positive number of ns, got {deadline_ns!r}")
        self.controller = check_controller(controller)
        self.reporting = isinstance(controller, ReportingController)
        self.clock = clock if clock is not None else ControllerClock()
        self.m, self.n, self.deadline_ns, self.policy = m, n, deadline_ns, policy
        self.state: ControllerStageState
        self.reset()

    def reset(self) -> dict[str, Any]:
        self.controller.reset()
        self.clock.reset()
        z = np.zeros(self.m)
        self.state = ControllerStageState(z, np.zeros(self.n), z)
        return self._ports(False, False, False, 0, 0, 0)

    def warm_up(self, stamp_ns: int, y: np.ndarray) -> None:
        """One controller call outside the clock (first Warp/Newton calls compile, capture and
        allocate), then the controller's ``reset()``: its state is as before."""
        self.controller.step(stamp_ns, y)
        self.controller.reset()

    def update(self, tick: int, inputs: Ports) -> dict[str, Any]:
        st = self.state
        if not inputs["delivered"]:
            return self._ports(False, False, False, 0, 0, 0)
        if st.skip_next:
            st.skip_next = False
            return self._ports(False, True, False, 0, 0, 0)
        t0 = time.perf_counter_ns()
        u, tau_des = self.controller.step(inputs["stamp_ns"], inputs["y"])
        measured = time.perf_counter_ns() - t0
        t = self.clock.update(tick, {"measured_ns": measured})
        st.u = np.atleast_1d(np.asarray(u, dtype=np.float64))
        st.tau_des = np.atleast_1d(np.asarray(tau_des, dtype=np.float64))
        st.modelled_ns.append(t["modelled_ns"])
        st.measured_ns.append(measured)
        miss = t["duration_ns"] > self.deadline_ns
        if miss:
            st.misses += 1
            if self.policy != "hold":
                st.u_hold = st.u
                st.skip_next = self.policy == "skip"
        else:
            st.u_hold = st.u
        ports = self._ports(True, False, miss, t["duration_ns"], t["modelled_ns"], measured)
        if self.reporting:
            rep = self.controller.report()
            ports.update(uncertainty=rep["uncertainty"], fallback=rep["fallback"], events=rep["events"])
        return ports

    def _ports(self, called, skipped, miss, duration, modelled, measured) -> dict[str, Any]:
        st = self.state
        return {
            "uncertainty": None,
            "fallback": False,
            "events": [],
            "called": called,
            "skipped": skipped,
            "u": st.u,
            "tau_des": st.tau_des,
            "u_hold": st.u_hold,
            "miss": miss,
            "duration_ns": duration,
            "modelled_ns": modelled,
            "measured_ns": measured,
        }

    def deadline_durations(self) -> list[int]:
        """Per call, the duration the deadline acted on (the clock's mode)."""
        return self.state.modelled_ns if self.clock.mode == "virtual" else self.state.measured_ns


# ---------------------------------------------------------------------------------------------- log


class TopicLog:
    """The loop's topics: ``/truth``, ``/sensors``, ``/command``, ``/controller/timing``,
    ``/controller/uncertainty`` (reporting controllers), ``/events`` to
    an optional :class:`~hil_emulator.mcap_writer.McapLogWriter` (compact JSON, the schemas of
    :data:`~hil_emulator.mcap_io.TOPIC_SCHEMAS`); events are also kept in ``events`` as
    ``(tick, kind, detail)``."""

    def __init__(self, writer: McapLogWriter | None = None):
        self.writer = writer
        self.events: list[tuple[int, str, str]] = []

    def truth(self, k: int, log_time: int, plant: Ports) -> None:
        if self.writer is not None:
            jf = json_floats
            self.writer.write_json(
                "/truth",
                log_time,
                f'{{"tick":{k},"q":{jf(plant["q"].tolist())},"qd":{jf(plant["qd"].tolist())},'
                f'"tau":{jf(plant["tau"].tolist())}}}',
            )

    def sensors(self, k: int, log_time: int, s: Ports) -> None:
        if self.writer is not None:
            self.writer.write_json(
                "/sensors",
                log_time,
                f'{{"tick":{k},"stamp_ns":{s["stamp_ns"]},'
                f'"counts":[{",".join(map(str, s["counts"].tolist()))}],"q":{json_floats(s["y"].tolist())}}}',
            )

    def controller(self, k: int, log_time: int, c: Ports) -> None:
        if self.writer is not None:
            jf = json_floats
            self.writer.write_json(
                "/command",
                log_time,
                f'{{"tick":{k},"u":{jf(c["u"].tolist())},"tau_des":{jf(c["tau_des"].tolist())}}}',
            )
            if c["uncertainty"] is not None:
                self.writer.write_json(
                    "/controller/uncertainty",
                    log_time,
                    f'{{"tick":{k},"uncertainty":{json_floats([c["uncertainty"]])[1:-1]},'
                    f'"fallback":{"true" if c["fallback"] else "false"}}}',
                )
            self.writer.write_json(
                "/controller/timing",
                log_time,
                f'{{"tick":{k},"duration_ns":{c["duration_ns"]},'
                f'"deadline_miss":{"true" if c["miss"] else "false"},'
                f'"modelled_ns":{c["modelled_ns"]},"measured_ns":{c["measured_ns"]}}}',
            )

    def event(self, k: int, log_time: int, kind: str, detail: str) -> None:
        self.events.append((k, kind, detail))
        if self.writer is not None:
            self.writer.write("/events", log_time, {"tick": k, "kind": kind, "detail": detail})


# ---------------------------------------------------------------------------------------------- tick


@dataclass
class Loop:
    """The stages of one loop in tick order (module docstring). ``actuator``, ``safety`` and ``plant``
    come together (record mode) or not at all (replay mode: the sensor stage is a recording)."""

    sensor: Block
    controller: ControllerStage
    log: TopicLog
    actuator: Block | None = None
    safety: Block | None = None
    plant: Block | None = None

    def __post_init__(self) -> None:
        closed = [b is not None for b in (self.actuator, self.safety, self.plant)]
        if any(closed) and not all(closed):
            raise HilConfigError("a closed loop needs an actuator, a safety block and a plant")
        check_block(self.sensor, "sensor")
        if self.plant is not None:
            for role in ("actuator", "safety", "plant"):
                check_block(getattr(self, role), role)
            check_wiring(self.sensor, dict.fromkeys(self.plant.outputs), "sensor")
        else:
            check_wiring(self.sensor, {}, "sensor")

    def reset(self) -> dict[str, Any]:
        """Reset every stage and warm the controller up (at the plant's initial position, or at the
        recording's first sample in replay mode); returns the plant's initial ports (``{}`` in replay
        mode)."""
        sensor = self.sensor.reset()
        self.controller.reset()
        plant: dict[str, Any] = {}
        if self.plant is not None:
            self.actuator.reset()
            self.safety.reset()
            plant = self.plant.reset()
        y0 = plant["q"] if plant else sensor["y"]
        self.controller.warm_up(0, np.asarray(y0, dtype=np.float64))
        return plant


class Tick(NamedTuple):
    """What one tick produced: the plant's ports after it, whether the plant advanced (False in
    replay and on a safety stop), the effective command (None in replay), the stop reason (None: go
    on), and the sensor's and the controller's ports."""

    plant: dict
    advanced: bool
    u_eff: np.ndarray | None
    stop: str | None
    sensor: dict
    controller: dict


def run_tick(loop: Loop, k: int, log_time: int, plant: dict) -> Tick:
    """Tick ``k`` (logged at ``log_time`` ns) in the documented order; ``plant``: the plant's output
    ports at the start of the tick (``{}`` in replay mode)."""
    log = loop.log
    s = loop.sensor.update(k, plant)
    if plant:
        log.truth(k, log_time, plant)
    if s["delivered"]:
        log.sensors(k, log_time, s)
    c = loop.controller.update(k, s)
    if c["skipped"]:
        log.event(k, log_time, "deadline_skip", "controller call skipped after a late result")
    if c["called"]:
        log.controller(k, log_time, c)
        for kind, detail in c["events"]:
            log.event(k, log_time, kind, detail)
        if c["miss"]:
            log.event(
                k,
                log_time,
                "deadline_miss",
                f"controller took {c['duration_ns'] / 1e6:.3f} ms on the {loop.controller.clock.mode} clock "
                f"(policy {loop.controller.policy})",
            )
    if loop.plant is None:
        return Tick(plant, False, None, None, s, c)
    a = loop.actuator.update(k, {"u": c["u_hold"]})
    stop = loop.safety.update(k, {"q": plant["q"], "qd": plant["qd"], "u": c["u"]})["stop"]
    if stop is not None:
        log.event(k, log_time, "safety_stop", stop)
        return Tick(plant, False, a["u_eff"], stop, s, c)
    nxt = loop.plant.update(k, a)
    if not nxt["finite"]:
        stop = f"plant diverged (non-finite state) in tick {k}"
        log.event(k, log_time, "safety_stop", stop)
    return Tick(nxt, True, a["u_eff"], stop, s, c)


# ---------------------------------------------------------------------------------------------- episode


@dataclass
class EpisodeResult:
    """Traces and counters of one episode; ``q``/``qd`` ``[K+1, n]`` plant truth, ``u`` ``[K, m]``.

    ``deadline_misses`` and ``controller_calls`` count on the clock in use (``clock``); ``latency``
    is the measured compute time of the calls (p50/p99/max us), ``modelled_latency`` the modelled one.
    """

    system: str
    ticks: int
    stop_reason: str | None
    q: np.ndarray
    qd: np.ndarray
    u: np.ndarray
    deadline_misses: int
    latency: dict
    wall_s: float
    events: list[tuple[int, str, str]] = field(default_factory=list)
    controller_calls: int = 0
    clock: str = "virtual"
    modelled_latency: dict = field(default_factory=lambda: latency_us([]))

    @property
    def duration_s(self) -> float:
        return self.ticks * DT

    def swing_up(self) -> dict:
        """Swing-up success (:func:`swing_up_of` of the pendulum's trace)."""
        return swing_up_of(self.q[:, 1], self.stop_reason is not None)

    def tracking(self, reference, skip_s: float = 1.0) -> dict:
        """RMS and max position error (rad) against ``reference(t)`` after ``skip_s`` (at most half
        the episode)."""
        t = np.arange(self.q.shape[0]) * DT
        ref = np.stack([reference(ti)[0] for ti in t])
        e = (self.q - ref)[t >= min(skip_s, t[-1] / 2)]
        return {
            "rms_error_rad": [float(x) for x in np.sqrt((e**2).mean(0))],
            "max_error_rad": [float(x) for x in np.abs(e).max(0)],
        }

    def summary(self) -> dict:
        return {
            "system": self.system,
            "ticks": self.ticks,
            "duration_s": round(self.duration_s, 3),
            "stop_reason": self.stop_reason,
            "clock": self.clock,
            "deadline_misses": self.deadline_misses,
            "controller_calls": self.controller_calls,
            "deadline_miss_fraction": (
                round(self.deadline_misses / self.controller_calls, 4) if self.controller_calls else None
            ),
            "latency_p50_us": round(self.latency["p50_us"], 2),
            "latency_p99_us": round(self.latency["p99_us"], 2),
            "modelled_latency_p99_us": round(self.modelled_latency["p99_us"], 2),
            "wall_s": round(self.wall_s, 3),
            "real_time_factor": round(self.duration_s / self.wall_s, 2) if self.wall_s > 0 else None,
        }


def swing_up_of(q_pendulum: np.ndarray, stopped: bool) -> dict:
    """Swing-up success of a pendulum trace ``[K+1]`` (rad): upright (|q_p - pi| < UPRIGHT_TOL) for the
    final >= UPRIGHT_HOLD_S of the episode and no stop; the time it got there and the final error."""
    err = np.abs(np.array([wrap(a - math.pi) for a in q_pendulum.tolist()]))
    up = err < UPRIGHT_TOL
    if up.all():
        first = 0
    elif up[-1]:
        first = int(np.flatnonzero(~up)[-1]) + 1
    else:
        first = None
    ok = first is not None and (len(up) - first) * DT >= UPRIGHT_HOLD_S and not stopped
    return {
        "swing_up": bool(ok),
        "time_to_upright_s": None if first is None else round(first * DT, 3),
        "final_angle_error_rad": float(err[-1]),
    }


def initial_state(system_name: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """At rest: pendulums hanging, WAM at its reference start."""
    if system_name == "wam4":
        q0, _, _ = wam_reference()(0.0)
        return q0, np.zeros(n)
    return np.zeros(n), np.zeros(n)


def run_episode(
    system,
    controller,
    hardware,
    duration_s: float,
    *,
    plant_model=None,
    writer: McapLogWriter | None = None,
    q0=None,
    qd0=None,
    deadline_ns: int = TICK_NS,
    deadline_policy: str = "hold",
    clock: ControllerClock | None = None,
    faults=None,
) -> EpisodeResult:
    """Run the closed loop for ``duration_s`` (see the module docstring for the tick order).

    ``hardware``: a :class:`hil_emulator.hardware.Hardware` (its blocks are reset first, so the same
    hardware gives the same episode again); ``controller``: a
    :class:`~hil_emulator.protocol.Controller` (reset first, and warmed up by one call outside the
    clock); ``plant_model``: the plant's DynamicsModel (default the robot's float64 rigid-body model,
    :func:`sim.rigid_body.rigid_body_model`, integrated on its single-state path); ``writer``:
    record every topic; ``q0``/``qd0``: the start (default :func:`initial_state`); ``clock``: the
    controller's clock (default virtual with the default latency); ``faults``: one episode's
    :class:`~hil_emulator.faults.FaultSchedule` (E = 1) on the sensor, actuator and clock, as a fleet
    applies it. Returns an :class:`EpisodeResult`.
    """
    n = system.n_dof
    if plant_model is None:
        plant_model = rigid_body_model(system)
    dq0, dqd0 = initial_state(system.name, n)
    act, link = hardware.actuator, hardware.link
    clock = clock if clock is not None else ControllerClock()
    if faults is not None:
        from hil_emulator.faults import FaultyActuator, FaultyClock, FaultySensor

        act, link = FaultyActuator(act, faults), FaultySensor(link, faults)
        clock = FaultyClock(clock, faults, deadline_ns)
    plant = PlantBlock(
        plant_model,
        dq0 if q0 is None else q0,
        dqd0 if qd0 is None else qd0,
        substeps=hardware.substeps,
        friction=hardware.friction,
        motor=act.law,
    )
    stage = ControllerStage(
        controller, len(act.joints), n, clock=clock, deadline_ns=deadline_ns, policy=deadline_policy
    )
    loop = Loop(link, stage, TopicLog(writer), act, hardware.safety, plant)
    n_ticks = int(round(duration_s / DT))
    qs = np.empty((n_ticks + 1, n))
    qds = np.empty((n_ticks + 1, n))
    us = np.zeros((n_ticks, len(act.joints)))
    ports = loop.reset()
    wall0 = time.perf_counter()
    stop, ticks = None, n_ticks
    for k in range(n_ticks):
        qs[k], qds[k] = ports["q"], ports["qd"]
        t = run_tick(loop, k, k * TICK_NS, ports)
        ports = t.plant
        us[k] = t.u_eff
        if t.stop is not None:
            stop, ticks = t.stop, k + 1 if t.advanced else k
            break
    qs[ticks], qds[ticks] = ports["q"], ports["qd"]
    wall = time.perf_counter() - wall0
    st = stage.state
    return EpisodeResult(
        system.name,
        ticks,
        stop,
        qs[: ticks + 1],
        qds[: ticks + 1],
        us[:ticks],
        st.misses,
        latency_us(st.measured_ns),
        wall,
        loop.log.events,
        st.calls,
        stage.clock.mode,
        latency_us(st.modelled_ns),
    )
