"""Record mode (closed loop -> MCAP) and replay mode (a recording's ``/sensors`` -> a controller).

Both run the one tick function, :func:`hil_emulator.loop.run_tick` (the tick order is documented
there): :func:`record` the closed loop of :func:`hil_emulator.loop.run_episode` into a recording
with the run's settings as metadata; :func:`replay` the recorded sensor stream through a controller
-- the sensor stage is the recording (:class:`RecordedSensors`), and there is no actuator, safety or
plant. The controller's clock is the run's (:mod:`hil_emulator.clock`): virtual by default, so a
recording is bit-reproducible on any machine, and a replay of it with the same clock, latency model
and deadline policy skips exactly the calls the recording skipped.

The hardware (:mod:`hil_emulator.hardware`), the controller models (:mod:`hil_emulator.models`) and
the loop's names are importable from here too.
"""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from hil_emulator.clock import ControllerClock, LatencyModel, latency_us
from hil_emulator.controllers import InverseDynamicsController
from hil_emulator.errors import HilConfigError, McapReadError, McapSchemaError
from hil_emulator.hardware import (  # noqa: F401 - re-exported: the emulator's front door
    CONTROLLERS,
    QUANSER,
    Hardware,
    default_hardware,
    id_gains,
    joint_reference,
    make_controller,
)
from hil_emulator.loop import (  # noqa: F401 - re-exported
    ControllerStage,
    EpisodeResult,
    Loop,
    TopicLog,
    initial_state,
    run_episode,
    run_tick,
)
from hil_emulator.mcap_io import LENIENT_SCHEMAS, TICK_NS, TOPIC_SCHEMAS, McapMessage, read_mcap
from hil_emulator.mcap_writer import McapLogWriter
from hil_emulator.models import load_model, resolve_model  # noqa: F401 - re-exported
from hil_emulator.protocol import Ports
from hil_emulator.supervisor import UncertaintySupervisor, fallback_s
from hil_emulator.supervisor import supervise as supervised
from sim.errors import DelanError, InterruptedRunError

LATENCY_SEED_OFFSET = 2  # the latency model's generator: run seed + 2 (encoder: seed, sensor link: seed + 1)
REPLAY_POLICY = "log"  # the deadline policy of a replay whose recording names none


# ---------------------------------------------------------------------------------------------- record


def build_controller(
    system,
    controller_kind: str,
    model_spec: str,
    hardware: Hardware,
    seed_index: int | None = None,
    ensemble: bool = False,
    supervise: float | None = None,
    fallback: str = "hold",
) -> tuple[object, dict[str, str]]:
    """The controller of ``delan hil record|replay`` and the run-metadata entries that describe it:
    ``controller_kind`` on the model ``model_spec`` (:func:`hil_emulator.models.load_model`: seed
    ``seed_index`` of a checkpoint, or with ``ensemble`` the mean of all its seeds) and, with
    ``supervise`` (a threshold on the ensemble's uncertainty), under the uncertainty supervisor with
    that ``fallback`` (:func:`hil_emulator.supervisor.supervise`)."""
    model, meta = load_model(model_spec, system, seed_index, ensemble)
    controller = make_controller(controller_kind, model, hardware, system.name)
    if supervise is not None:
        if not ensemble:
            raise HilConfigError("the supervisor watches an ensemble: give --ensemble with --supervise")
        controller = supervised(controller, model, hardware.actuator.law, supervise, fallback)
        meta = {**meta, "supervisor_threshold": repr(float(supervise)), "supervisor_fallback": fallback}
    return controller, meta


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
    clock: str = "virtual",
    latency: LatencyModel | None = None,
    deadline_ns: int = TICK_NS,
    seed_index: int | None = None,
    ensemble: bool = False,
    supervise: float | None = None,
    fallback: str = "hold",
    nominal: Hardware | None = None,
    faults=None,
) -> tuple[EpisodeResult, dict]:
    """Closed-loop episode recorded to ``out_path``; returns the result and its one-line summary dict.

    ``nominal``: the hardware the controller is built for (its motor law is the one the controller
    inverts; default ``hardware``: a fleet's re-run episode has randomised hardware and a controller
    built for the nominal one). ``faults``: one episode's fault schedule (a fleet episode's,
    :meth:`hil_emulator.faults.FaultSchedule.episode`).

    ``model_spec`` names the controller's model (:func:`hil_emulator.models.load_model`; a
    checkpoint's seed ``seed_index``, or its seeds' ``ensemble``; ``supervise``, ``fallback``: the
    uncertainty supervisor, :func:`build_controller`); ``clock`` ("virtual" or "wall") and
    ``latency`` (default: the fixed :data:`~hil_emulator.clock.DEFAULT_LATENCY_NS`, generator seeded
    ``seed + 2``) make the
    controller's clock; ``deadline_ns`` and ``deadline_policy`` its deadline. The recording is written
    under ``<out_path>.tmp`` and renamed into place when it is finished; it holds the run's settings
    (metadata ``run``: system, controller, model, clock, latency model, deadline, hardware) and its
    summary (metadata ``result``). The episode starts where :func:`_start` says. On an error the
    partial recording stays in ``<out_path>.tmp`` and ``out_path`` is untouched; on SIGINT the
    recording up to the interrupt is finished into ``out_path`` and
    :class:`~sim.errors.InterruptedRunError` is raised.
    """
    hw = hardware or default_hardware(system, seed=seed)
    controller, model_meta = build_controller(
        system, controller_kind, model_spec, nominal or hw, seed_index, ensemble, supervise, fallback
    )
    lat = latency if latency is not None else LatencyModel(seed=seed + LATENCY_SEED_OFFSET)
    ctl_clock = ControllerClock(clock, lat)
    base = controller.controller if isinstance(controller, UncertaintySupervisor) else controller
    q0 = _start(system, base, nominal or hw)
    meta = {
        "run": {
            "system": system.name,
            "controller": controller_kind,
            **model_meta,
            "duration_s": str(duration_s),
            "seed": str(seed),
            "substeps": str(hw.substeps),
            "deadline_policy": deadline_policy,
            "deadline_ns": str(deadline_ns),
            **ctl_clock.metadata(),
            "tick_ns": str(TICK_NS),
            "encoder_resolution": json_list(hw.encoder.resolution),
            "actuator": hw.actuator.kind,
            "friction": str(hw.friction is not None),
        }
    }
    with McapLogWriter(out_path, metadata=meta) as writer:
        try:
            result = run_episode(
                system,
                controller,
                hw,
                duration_s,
                writer=writer,
                plant_model=plant_model,
                q0=q0,
                deadline_ns=deadline_ns,
                deadline_policy=deadline_policy,
                clock=ctl_clock,
                faults=faults,
            )
        except KeyboardInterrupt:
            writer.add_metadata("result", {"interrupted": "true"})
            writer.close()
            raise InterruptedRunError(
                f"interrupted; the recording up to the interrupt is finished in {out_path}"
            ) from None
        except DelanError as exc:
            if writer.partial_path not in str(exc):
                exc.add_note(f"the partial recording is kept in {writer.partial_path}")
            raise
        summary = {}
        if controller_kind == "energy":
            summary.update(result.swing_up())
        elif controller_kind == "id":
            summary.update(result.tracking(base.reference))
        if base is not controller:  # supervised: how long the fallback ran
            summary["supervisor_fallback_s"] = fallback_s(result.events, result.ticks, TICK_NS * 1e-9)
        summary.update(result.summary())
        writer.add_metadata("result", {k: json_value(v) for k, v in summary.items()})
    summary["out"] = str(out_path)
    return result, summary


def _start(system, controller, hw: Hardware) -> np.ndarray | None:
    """The recorded episode's start: an inverse-dynamics controller's reference at t = 0; the middle
    of the joint ranges where the usual start (:func:`initial_state`) is outside them (a robot file
    whose joint limits exclude 0); else None (:func:`initial_state`)."""
    if isinstance(controller, InverseDynamicsController):
        return controller.reference(0.0)[0]
    q, _ = initial_state(system.name, system.n_dof)
    lim = hw.safety.q_limits
    if ((q < lim[:, 0]) | (q > lim[:, 1])).any():
        return joint_reference(lim).center
    return None


# ---------------------------------------------------------------------------------------------- replay


@dataclass
class RecordedSensorsState:
    """Index of the next recorded sample."""

    next: int = 0


class RecordedSensors:
    """A recording's ``/sensors`` as the sensor stage of a replay: each ``update`` delivers the next
    recorded sample. Ports: none -> ``delivered``, ``stamp_ns``, ``counts``, ``y`` (as
    :class:`~hil_emulator.blocks.SensorLink`'s). ``messages``: the recording's ``/sensors`` in log-time
    order (``stamp_ns`` and ``q`` required; ``counts`` where recorded)."""

    inputs: ClassVar[tuple[str, ...]] = ()
    outputs: ClassVar[tuple[str, ...]] = ("delivered", "stamp_ns", "counts", "y")

    def __init__(self, messages: list[McapMessage]):
        self.samples = [
            (
                int(m.payload["stamp_ns"]),
                np.asarray(m.payload.get("counts", []), dtype=np.int64),
                np.asarray(m.payload["q"], dtype=np.float64),
            )
            for m in messages
        ]
        self.state = RecordedSensorsState()

    def reset(self) -> dict[str, Any]:
        self.state = RecordedSensorsState()
        stamp, counts, y = self.samples[0]
        return {"delivered": False, "stamp_ns": stamp, "counts": counts, "y": y}

    def update(self, tick: int, inputs: Ports) -> dict[str, Any]:
        stamp, counts, y = self.samples[self.state.next]
        self.state.next += 1
        return {"delivered": True, "stamp_ns": stamp, "counts": counts, "y": y}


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
    controller_calls: int = 0
    clock: str = "virtual"
    rms_diff: float = 0.0  # over every compared command entry (0 where bit-exact)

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
            "rms_diff": self.rms_diff,
            "missing_in_recording": self.missing_in_recording,
            "clock": self.clock,
            "controller_calls": self.controller_calls,
            "deadline_misses": self.deadline_misses,
            "latency_p50_us": round(self.latency["p50_us"], 2),
            "latency_p99_us": round(self.latency["p99_us"], 2),
            "sensor_gaps": self.gaps,
            "max_gap_ticks": self.max_gap_ticks,
            "stamp_jitter_std_ns": round(self.stamp_jitter_ns, 1),
        }


def replay(
    in_path,
    controller,
    out_path=None,
    deadline_ns: int | None = None,
    any_schema: bool = False,
    *,
    clock: str | None = None,
    latency: LatencyModel | None = None,
    policy: str | None = None,
) -> ReplayResult:
    """Feed the ``/sensors`` of a recording to ``controller`` in log-time order (gaps and jitter as
    recorded) through :func:`~hil_emulator.loop.run_tick`, write ``/sensors``, ``/command``,
    ``/controller/timing`` (and ``/events``) to ``out_path`` (optional) and compare the new commands
    with the recorded ``/command`` at the same log times (bit for bit).

    The controller's clock, latency model, deadline and policy default to the recording's (its
    ``run`` metadata), else to the virtual clock, :class:`~hil_emulator.clock.LatencyModel`'s default,
    one tick and "log"; with the recording's virtual clock the replay skips the calls the recording
    skipped (policy "skip"). A command the replay computes where the recording has none counts as
    ``missing_in_recording``. ``any_schema``: accept other recorders' schema names as long as
    ``/sensors`` carries ``stamp_ns`` and ``q`` (:data:`~hil_emulator.mcap_io.LENIENT_SCHEMAS`).
    """
    expect = LENIENT_SCHEMAS if any_schema else TOPIC_SCHEMAS
    log = read_mcap(in_path, topics=("/sensors", "/command"), expect=expect)
    sensors = log.topic("/sensors")
    if not sensors:
        raise McapSchemaError("recording has no /sensors messages", topic="/sensors", path=str(in_path))
    run = log.metadata.get("run", {})
    try:
        deadline = int(run.get("deadline_ns", TICK_NS)) if deadline_ns is None else deadline_ns
    except ValueError:
        raise HilConfigError(
            f"the recording's deadline_ns metadata is not an integer: {run['deadline_ns']!r}"
        ) from None
    lat = latency or LatencyModel.from_metadata(run) or LatencyModel()
    ctl_clock = ControllerClock(clock or run.get("clock", "virtual"), lat)
    n_u = max((len(m.payload["u"]) for m in log.topic("/command")), default=1)
    stage = ControllerStage(
        controller,
        n_u,
        len(sensors[0].payload["q"]),
        clock=ctl_clock,
        deadline_ns=deadline,
        policy=policy or run.get("deadline_policy", REPLAY_POLICY),
    )
    recorded = {m.log_time: m.payload["u"] for m in log.topic("/command")}
    writer = McapLogWriter(out_path, metadata=log.metadata) if out_path is not None else None
    n_cmp = n_exact = missing = n_entries = 0
    max_diff = sq_sum = 0.0
    with writer if writer is not None else contextlib.nullcontext():
        loop = Loop(RecordedSensors(sensors), stage, TopicLog(writer))
        loop.reset()
        for m in sensors:
            tick = int(m.payload.get("tick", m.log_time // TICK_NS))
            c = run_tick(loop, tick, m.log_time, {}).controller
            if not c["called"]:
                continue
            u_list = [float(x) for x in c["u"]]
            ref = recorded.get(m.log_time)
            if ref is None:
                missing += 1
                continue
            n_cmp += 1
            n_entries += len(u_list)
            if ref == u_list:
                n_exact += 1
            elif len(ref) == len(u_list):
                d = np.abs(np.subtract(ref, u_list))
                max_diff = max(max_diff, float(np.max(d)))
                sq_sum += float(d @ d)
            else:
                max_diff = sq_sum = math.inf
        times = np.array([m.log_time for m in sensors], dtype=np.int64)
        steps = np.diff(times) / TICK_NS
        stamps = np.array([int(m.payload["stamp_ns"]) for m in sensors], dtype=np.int64)
        st = stage.state
        result = ReplayResult(
            len(sensors),
            n_cmp,
            n_exact,
            max_diff,
            missing,
            st.misses,
            latency_us(st.measured_ns),
            int((steps > 1).sum()),
            float(steps.max()) if steps.size else 0.0,
            float(np.std(stamps - times)),
            st.calls,
            ctl_clock.mode,
            math.sqrt(sq_sum / n_entries) if n_entries else 0.0,
        )
        if writer is not None:  # the replay's own result beside the recording's metadata
            writer.add_metadata("replay", {k: json_value(v) for k, v in result.as_dict().items()})
    return result


def replay_corpus(folder, controller_for, any_schema: bool = False, clock: str | None = None) -> list[dict]:
    """:func:`replay` of every ``*.mcap`` under ``folder`` (sorted, recursively): per file its path,
    system and the replay's comparison (:meth:`ReplayResult.as_dict`: max and RMS command difference),
    or ``error`` (one line) for a file that cannot be replayed -- the other files still are.
    ``controller_for(system_name)`` gives the controller for a recording of that system (the name
    comes from the recording's ``run`` metadata)."""
    from sim.errors import DelanError

    files = sorted(Path(folder).rglob("*.mcap"))
    if not files:
        raise HilConfigError(f"no .mcap recordings under {folder}")
    out = []
    for f in files:
        row: dict = {"file": str(f)}
        try:
            name = read_mcap(f, topics=()).metadata.get("run", {}).get("system")
            if name is None:
                raise McapReadError("recording names no system (no 'run' metadata)", path=str(f))
            row["system"] = name
            row.update(replay(f, controller_for(name), any_schema=any_schema, clock=clock).as_dict())
        except DelanError as exc:
            row["error"] = str(exc).splitlines()[0]
        out.append(row)
    return out


# ---------------------------------------------------------------------------------------------- glue


def json_value(v) -> str:
    """A metadata value (MCAP metadata maps strings to strings): strings as they are, else JSON."""
    return v if isinstance(v, str) else json.dumps(v, default=float)


def json_list(a) -> str:
    return "[" + ", ".join(repr(float(x)) for x in a) + "]"
