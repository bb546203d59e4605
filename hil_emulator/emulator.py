"""The clocked 500 Hz loop, record mode (closed loop -> MCAP) and replay mode (MCAP -> controller).

Tick order (tick k, t = k T, T = 2 ms), with the plant state x_k at the start of the tick:

1. **sensor**: ``SensorLink.push`` samples x_k (jitter, encoder quantisation, noise), queues it
   for ``delay_ticks`` and may drop it; ``/truth`` (x_k and the force applied over the last tick)
   is logged, then ``/sensors`` when a sample is delivered.
2. **controller** (only when a sample is delivered): ``controller.step(stamp_ns, q)`` timed with
   ``perf_counter_ns``; ``/command`` and ``/controller/timing`` are logged. Over the 2 ms deadline:
   counted, an ``/events`` entry, and the policy applies ("hold": keep the previous command;
   "skip": apply it and skip the next call).
3. **actuator**: the held command goes through delay, saturation and dead-band.
4. **safety**: joint position/velocity (and, for the WAM, command) limits; a violation ends the
   episode with a reason logged on ``/events`` -- it is a result, not an exception.
5. **plant**: ``substeps`` RK4 steps with the motor law and stick-slip friction -> x_{k+1}
   (a non-finite state ends the episode like a safety stop).

All log times are ``k * TICK_NS``: a recording is bit-reproducible for a given seed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from hil_emulator.blocks import (
    DT,
    Actuator,
    DeadlineClock,
    Encoder,
    Safety,
    SensorLink,
    StickSlipFriction,
    counts_per_rev,
)
from hil_emulator.controllers import (
    CARTPOLE_GAINS,
    FURUTA_GAINS,
    EnergySwingUpController,
    InverseDynamicsController,
    ZeroController,
    wam_reference,
    wrap,
)
from hil_emulator.errors import HilConfigError, McapSchemaError
from hil_emulator.mcap_io import (
    LENIENT_SCHEMAS,
    TICK_NS,
    TOPIC_SCHEMAS,
    McapLogWriter,
    json_floats,
    read_mcap,
)
from hil_emulator.plant import Plant

QUANSER = ("furuta", "cartpole")
UPRIGHT_TOL = 0.2  # rad: the pendulum counts as upright within this of pi
UPRIGHT_HOLD_S = 1.0  # s: a swing-up succeeds if the pendulum stays upright this long until the end


@dataclass
class Hardware:
    """The emulated hardware of one system (all blocks); see :func:`default_hardware`."""

    encoder: Encoder
    link: SensorLink
    actuator: Actuator
    friction: StickSlipFriction | None
    safety: Safety
    substeps: int = 2


def default_hardware(
    system,
    *,
    seed: int = 0,
    noise: bool = False,
    sensor_delay_ticks: int = 0,
    drop_prob: float = 0.0,
    jitter_ns: float = 0.0,
    actuator_delay_ticks: int = 0,
    friction: bool = True,
    encoder_counts_per_rev: float | None = None,
    substeps: int | None = None,
) -> Hardware:
    """Hardware blocks for ``system`` (a :class:`sim.newton_system.NewtonSystem`).

    furuta (QUBE-Servo 2): 2048 counts/rev both joints, DC motor +-5 V, 0.05 V dead-band, arm stiction
    F_s = 1.5 mN m (F_c 1.0, v_s 0.1 rad/s), pendulum bearing F_s = 10 uN m.
    cartpole (IP02): 2.275e-5 m/count cart, 4096 counts/rev pendulum, IP02 motor +-24 V, 0.1 V
    dead-band, cart stiction F_s = 1.2 N (F_c 0.8 N, v_s 0.02 m/s), pendulum F_s = 0.1 mN m.
    wam4 / others: ``encoder_counts_per_rev`` (default 4096 x 40, a motor encoder behind ~40:1
    cable drives), torque actuator at ``tau_limits`` with a faulting limit (as libbarrett), joint
    stiction F_s = (1.0, 1.0, 0.5, 0.3) N m (F_c = 0.7 F_s, v_s 0.05 rad/s).
    The friction values are chosen (no published stiction figures); the motor values are Quanser's.
    ``substeps`` (RK4 per tick) defaults to 2 for the Quanser systems, 1 otherwise (Newton plant).
    """
    name = system.name
    n = system.n_dof
    act_j = tuple(int(j) for j in np.flatnonzero(system.actuated))
    if name == "furuta":
        res = np.full(2, counts_per_rev(2048))
        act = Actuator("dc_motor", act_j, n, u_max=5.0, dead_band=0.05, delay_ticks=actuator_delay_ticks)
        fr = StickSlipFriction(F_s=[1.5e-3, 1e-5], F_c=[1.0e-3, 0.7e-5], v_s=[0.1, 0.1], dv=1e-3)
        noise_std = np.array([1e-4, 1e-4])
    elif name == "cartpole":
        res = np.array([2.275e-5, counts_per_rev(4096)])
        act = Actuator("ip02", act_j, n, u_max=24.0, dead_band=0.1, delay_ticks=actuator_delay_ticks)
        fr = StickSlipFriction(F_s=[1.2, 1e-4], F_c=[0.8, 0.7e-4], v_s=[0.02, 0.1], dv=1e-3)
        noise_std = np.array([1e-5, 1e-4])
    else:
        res = np.full(n, counts_per_rev(encoder_counts_per_rev or 4096 * 40))
        lim = np.where(np.isfinite(system.tau_limits), system.tau_limits, 1e9)[list(act_j)]
        act = Actuator("torque", act_j, n, u_max=lim, delay_ticks=actuator_delay_ticks)
        fs = np.resize(np.array([1.0, 1.0, 0.5, 0.3]), n)
        fr = StickSlipFriction(F_s=fs, F_c=0.7 * fs, v_s=np.full(n, 0.05), dv=1e-3)
        noise_std = np.full(n, 1e-5)
    if encoder_counts_per_rev is not None and name in QUANSER:
        res = np.where(system.continuous | (np.arange(n) > 0), counts_per_rev(encoder_counts_per_rev), res)
    enc = Encoder(res, noise_std=noise_std if noise else None, seed=seed)
    link = SensorLink(
        enc, delay_ticks=sensor_delay_ticks, drop_prob=drop_prob, jitter_ns=jitter_ns, seed=seed + 1
    )
    safety = Safety(
        q_limits=np.asarray(system.q_limits, dtype=np.float64),
        qd_limits=np.asarray(system.qd_limits, dtype=np.float64),
        u_limits=act.u_max.copy(),
        stop_on_command_limit=name not in QUANSER,
        joint_names=tuple(system.joint_names),
    )
    if substeps is None:
        substeps = 2 if name in QUANSER else 1
    return Hardware(enc, link, act, fr if friction else None, safety, substeps)


def make_controller(kind: str, model, hardware: Hardware, system_name: str):
    """``kind`` in {"energy", "id", "zero"}; ``model`` is the controller's DynamicsModel."""
    nominal = Actuator(
        hardware.actuator.kind, hardware.actuator.joints, hardware.actuator.n, u_max=hardware.actuator.u_max
    )
    if kind == "energy":
        gains = {"furuta": FURUTA_GAINS, "cartpole": CARTPOLE_GAINS}.get(system_name)
        if gains is None:
            raise HilConfigError(
                f"the energy swing-up is defined for furuta and cartpole, not {system_name!r}"
            )
        return EnergySwingUpController(model, nominal, gains)
    if kind == "id":
        ref = wam_reference() if system_name == "wam4" else None
        if ref is None:
            raise HilConfigError(
                f"the inverse-dynamics controller's reference is defined for wam4, not {system_name!r}"
            )
        return InverseDynamicsController(model, nominal, ref)
    if kind == "zero":
        return ZeroController(nominal, hardware.actuator.n)
    raise HilConfigError(f"unknown controller {kind!r} (energy, id, zero)")


def initial_state(system_name: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """At rest: pendulums hanging, WAM at its reference start."""
    if system_name == "wam4":
        q0, _, _ = wam_reference()(0.0)
        return q0, np.zeros(n)
    return np.zeros(n), np.zeros(n)


@dataclass
class EpisodeResult:
    """Traces and counters of one episode; ``q``/``qd`` ``[K+1, n]`` plant truth, ``u`` ``[K, m]``."""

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

    @property
    def duration_s(self) -> float:
        return self.ticks * DT

    def swing_up(self) -> dict:
        """Swing-up success: upright (|q_p - pi| < 0.2 rad) for the final >= 1 s of the episode."""
        err = np.abs(np.array([wrap(a - math.pi) for a in self.q[:, 1]]))
        up = err < UPRIGHT_TOL
        if up.all():
            first = 0
        elif up[-1]:
            first = int(np.flatnonzero(~up)[-1]) + 1
        else:
            first = None
        ok = first is not None and (len(up) - first) * DT >= UPRIGHT_HOLD_S and self.stop_reason is None
        return {
            "swing_up": bool(ok),
            "time_to_upright_s": None if first is None else round(first * DT, 3),
            "final_angle_error_rad": float(err[-1]),
        }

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
        d = {
            "system": self.system,
            "ticks": self.ticks,
            "duration_s": round(self.duration_s, 3),
            "stop_reason": self.stop_reason,
            "deadline_misses": self.deadline_misses,
            "latency_p50_us": round(self.latency["p50_us"], 2),
            "latency_p99_us": round(self.latency["p99_us"], 2),
            "wall_s": round(self.wall_s, 3),
            "real_time_factor": round(self.duration_s / self.wall_s, 2) if self.wall_s > 0 else None,
        }
        return d


def warm_up(controller, q: np.ndarray) -> None:
    """Evaluate the controller's model once before the clock starts (first Newton/Warp calls compile
    and allocate); the controller's own state is not touched."""
    model = getattr(controller, "model", None)
    if model is not None:
        z = np.zeros((1, q.shape[0]))
        model.inverse(q[None], z, z)
        model.mass_matrix(q[None])


def _floats(a: np.ndarray) -> list[float]:
    return [float(x) for x in a]


def run_episode(
    system,
    controller,
    hardware: Hardware,
    duration_s: float,
    *,
    plant_model=None,
    writer: McapLogWriter | None = None,
    q0=None,
    qd0=None,
    deadline_ns: int = TICK_NS,
    deadline_policy: str = "hold",
) -> EpisodeResult:
    """Run the closed loop for ``duration_s`` (see the module docstring for the tick order).

    ``plant_model``: the plant's DynamicsModel (default ``system.analytic()``, else ``system``).
    ``writer``: record every topic. The controller is ``reset()`` first (when it has one); the
    hardware blocks keep state (queues, random generators): use a fresh :func:`default_hardware`
    per episode. Returns an :class:`EpisodeResult`.
    """
    n = system.n_dof
    if plant_model is None:
        plant_model = system.analytic() or system
    dq0, dqd0 = initial_state(system.name, n)
    plant = Plant(
        plant_model,
        dq0 if q0 is None else q0,
        dqd0 if qd0 is None else qd0,
        substeps=hardware.substeps,
        friction=hardware.friction,
    )
    link, act, safety = hardware.link, hardware.actuator, hardware.safety
    clock = DeadlineClock(deadline_ns=deadline_ns, policy=deadline_policy)
    n_ticks = int(round(duration_s / DT))
    qs = np.empty((n_ticks + 1, n))
    qds = np.empty((n_ticks + 1, n))
    us = np.zeros((n_ticks, len(act.joints)))
    events: list[tuple[int, str, str]] = []
    u_hold = np.zeros(len(act.joints))
    u_last = u_hold
    stop = None
    if hasattr(controller, "reset"):
        controller.reset()
    warm_up(controller, plant.q)
    jf = json_floats
    perf = time.perf_counter_ns
    wall0 = time.perf_counter()
    k = 0

    def event(kk: int, kind: str, detail: str) -> None:
        events.append((kk, kind, detail))
        if writer is not None:
            writer.write("/events", kk * TICK_NS, {"tick": kk, "kind": kind, "detail": detail})

    for k in range(n_ticks):
        lt = k * TICK_NS
        qs[k], qds[k] = plant.q, plant.qd
        # 1. sensor
        sample = link.push(k, plant.q, plant.qd)
        if writer is not None:
            writer.write_json(
                "/truth",
                lt,
                f'{{"tick":{k},"q":{jf(plant.q.tolist())},"qd":{jf(plant.qd.tolist())},'
                f'"tau":{jf(plant.tau_applied.tolist())}}}',
            )
            if sample is not None:
                writer.write_json(
                    "/sensors",
                    lt,
                    f'{{"tick":{k},"stamp_ns":{sample.stamp_ns},'
                    f'"counts":[{",".join(map(str, sample.counts.tolist()))}],"q":{jf(sample.q.tolist())}}}',
                )
        # 2. controller
        if sample is not None:
            if clock.skip_next:
                clock.skip_next = False
                event(k, "deadline_skip", "controller call skipped after a late result")
            else:
                t0 = perf()
                u, tau_des = controller.step(sample.stamp_ns, sample.q)
                dur = perf() - t0
                miss = clock.record(dur)
                u_last = u
                if writer is not None:
                    writer.write_json(
                        "/command",
                        lt,
                        f'{{"tick":{k},"u":{jf(np.asarray(u, dtype=np.float64).tolist())},'
                        f'"tau_des":{jf(np.asarray(tau_des, dtype=np.float64).tolist())}}}',
                    )
                    writer.write_json(
                        "/controller/timing",
                        lt,
                        f'{{"tick":{k},"duration_ns":{dur},"deadline_miss":{"true" if miss else "false"}}}',
                    )
                if miss:
                    event(k, "deadline_miss", f"controller took {dur / 1e6:.3f} ms (policy {clock.policy})")
                    if clock.policy in ("skip", "log"):
                        u_hold = u
                        clock.skip_next = clock.policy == "skip"
                else:
                    u_hold = u
        # 3. actuator
        act.command(u_hold)
        u_eff = act.tick()
        us[k] = u_eff
        # 4. safety
        stop = safety.check(plant.q, plant.qd, u_last)
        if stop is not None:
            event(k, "safety_stop", stop)
            break
        # 5. plant
        plant.step(act, u_eff, DT)
        if not math.isfinite(sum(plant.q.tolist()) + sum(plant.qd.tolist())):
            stop = f"plant diverged (non-finite state) in tick {k}"
            event(k, "safety_stop", stop)
            k += 1
            break
    else:
        k = n_ticks
    ticks = k
    qs[ticks], qds[ticks] = plant.q, plant.qd
    wall = time.perf_counter() - wall0
    return EpisodeResult(
        system.name,
        ticks,
        stop,
        qs[: ticks + 1],
        qds[: ticks + 1],
        us[:ticks],
        clock.misses,
        clock.latency_us(),
        wall,
        events,
    )


# ---------------------------------------------------------------------------------------------- replay


@dataclass
class ReplayResult:
    """Commands recomputed from a recording's ``/sensors`` and their comparison with ``/command``."""

    n_samples: int
    n_compared: int
    n_bit_exact: int
    max_abs_diff: float
    missing_in_recording: int
    deadline_misses: int
    latency: dict
    gaps: int
    max_gap_ticks: float
    stamp_jitter_ns: float

    @property
    def identical(self) -> bool:
        return self.n_compared > 0 and self.n_bit_exact == self.n_compared and self.missing_in_recording == 0

    def as_dict(self) -> dict:
        return {
            "samples": self.n_samples,
            "compared": self.n_compared,
            "bit_exact": self.n_bit_exact,
            "identical": self.identical,
            "max_abs_diff": self.max_abs_diff,
            "missing_in_recording": self.missing_in_recording,
            "deadline_misses": self.deadline_misses,
            "latency_p50_us": round(self.latency["p50_us"], 2),
            "latency_p99_us": round(self.latency["p99_us"], 2),
            "sensor_gaps": self.gaps,
            "max_gap_ticks": self.max_gap_ticks,
            "stamp_jitter_std_ns": round(self.stamp_jitter_ns, 1),
        }


def replay(
    in_path, controller, out_path=None, deadline_ns: int = TICK_NS, any_schema: bool = False
) -> ReplayResult:
    """Feed the ``/sensors`` of a recording to ``controller`` in log-time order (gaps and jitter as
    recorded), write ``/sensors``, ``/command``, ``/controller/timing`` to ``out_path`` (optional) and
    compare the new commands with the recorded ``/command`` at the same log times (bit for bit). The
    controller is ``reset()`` first. Ticks where the recorder skipped the call (policy "skip") count
    as ``missing_in_recording``. ``any_schema``: accept other recorders' schema names as long as
    ``/sensors`` carries ``stamp_ns`` and ``q`` (:data:`~hil_emulator.mcap_io.LENIENT_SCHEMAS`).
    """
    expect = LENIENT_SCHEMAS if any_schema else TOPIC_SCHEMAS
    log = read_mcap(in_path, topics=("/sensors", "/command"), expect=expect)
    sensors = log.topic("/sensors")
    if not sensors:
        raise McapSchemaError("recording has no /sensors messages", topic="/sensors", path=str(in_path))
    recorded = {m.log_time: m.payload["u"] for m in log.topic("/command")}
    clock = DeadlineClock(deadline_ns=deadline_ns)
    if hasattr(controller, "reset"):
        controller.reset()
    warm_up(controller, np.asarray(sensors[0].payload["q"], dtype=np.float64))
    writer = McapLogWriter(out_path, metadata=log.metadata) if out_path is not None else None
    n_cmp = n_exact = missing = 0
    max_diff = 0.0
    perf = time.perf_counter_ns
    try:
        for m in sensors:
            q = np.asarray(m.payload["q"], dtype=np.float64)
            stamp = int(m.payload["stamp_ns"])
            t0 = perf()
            u, tau_des = controller.step(stamp, q)
            dur = perf() - t0
            miss = clock.record(dur)
            u_list = _floats(np.atleast_1d(u))
            if writer is not None:
                tick = m.payload.get("tick", m.log_time // TICK_NS)
                counts = m.payload.get("counts", [])
                writer.write(
                    "/sensors",
                    m.log_time,
                    {"tick": tick, "stamp_ns": stamp, "counts": counts, "q": m.payload["q"]},
                )
                writer.write("/command", m.log_time, {"tick": tick, "u": u_list, "tau_des": _floats(tau_des)})
                writer.write(
                    "/controller/timing",
                    m.log_time,
                    {"tick": tick, "duration_ns": int(dur), "deadline_miss": miss},
                )
            ref = recorded.get(m.log_time)
            if ref is None:
                missing += 1
                continue
            n_cmp += 1
            if ref == u_list:
                n_exact += 1
            elif len(ref) == len(u_list):
                max_diff = max(max_diff, float(np.max(np.abs(np.subtract(ref, u_list)))))
            else:
                max_diff = math.inf
    finally:
        if writer is not None:
            writer.close()
    times = np.array([m.log_time for m in sensors], dtype=np.int64)
    steps = np.diff(times) / TICK_NS
    stamps = np.array([int(m.payload["stamp_ns"]) for m in sensors], dtype=np.int64)
    jitter = float(np.std(stamps - times)) if len(times) else 0.0
    return ReplayResult(
        len(sensors),
        n_cmp,
        n_exact,
        max_diff,
        missing,
        clock.misses,
        clock.latency_us(),
        int((steps > 1).sum()),
        float(steps.max()) if steps.size else 0.0,
        jitter,
    )


# ---------------------------------------------------------------------------------------------- glue


def resolve_model(spec: str, system):
    """``"analytic"``: the closed-form model (the Newton system where there is none, e.g. wam4);
    ``"newton"``: the Newton system; ``"module:factory"``: ``factory(system) -> DynamicsModel``
    (e.g. a learned model loader)."""
    if spec == "analytic":
        return system.analytic() or system
    if spec == "newton":
        return system
    if ":" in spec:
        import importlib

        mod, _, attr = spec.partition(":")
        try:
            factory = getattr(importlib.import_module(mod), attr)
        except (ImportError, AttributeError) as exc:
            raise HilConfigError(f"cannot load model factory {spec!r} ({exc})") from None
        return factory(system)
    raise HilConfigError(f"unknown model {spec!r} (analytic, newton, or module:factory)")


def record(
    system,
    controller_kind: str,
    model_spec: str,
    duration_s: float,
    out_path,
    *,
    hardware: Hardware | None = None,
    deadline_policy: str = "hold",
    seed: int = 0,
    plant_model=None,
) -> tuple[EpisodeResult, dict]:
    """Closed-loop episode recorded to ``out_path``; returns the result and its one-line summary dict."""
    hw = hardware or default_hardware(system, seed=seed)
    model = resolve_model(model_spec, system)
    controller = make_controller(controller_kind, model, hw, system.name)
    meta = {
        "run": {
            "system": system.name,
            "controller": controller_kind,
            "model": model_spec,
            "duration_s": str(duration_s),
            "seed": str(seed),
            "substeps": str(hw.substeps),
            "deadline_policy": deadline_policy,
            "tick_ns": str(TICK_NS),
            "encoder_resolution": json_list(hw.encoder.resolution),
            "actuator": hw.actuator.kind,
            "friction": str(hw.friction is not None),
        }
    }
    with McapLogWriter(out_path, metadata=meta) as writer:
        result = run_episode(
            system,
            controller,
            hw,
            duration_s,
            writer=writer,
            plant_model=plant_model,
            deadline_policy=deadline_policy,
        )
    summary = {}
    if controller_kind == "energy":
        summary.update(result.swing_up())
    elif controller_kind == "id":
        summary.update(result.tracking(controller.reference))
    summary.update(result.summary())
    summary["out"] = str(out_path)
    return result, summary


def json_list(a) -> str:
    return "[" + ", ".join(repr(float(x)) for x in a) + "]"
