"""Injected faults (after PX4's failure modes) on a fleet's sensors, actuators and controller deadline.

A :class:`Fault` says what fails (``target``: "sensor", "actuator" or "controller"), how (``kind``),
which joint (None: all; sensor joints 0..n-1, actuated joints 0..m-1) and when (``start_s``,
``duration_s``). Kinds:

- sensor: ``stuck`` (the measurement freezes at its value when the fault starts), ``offset`` (``+ value``),
  ``garbage`` (uniform in ``[-value, value]``), ``intermittent`` (samples lost in bursts of
  ``period_ticks``, alternately), ``slow`` (a sample only every ``period_ticks`` ticks), ``off`` (no
  samples);
- actuator: ``stuck`` (the effective command freezes), ``offset``, ``garbage``, ``off`` (zero command);
- controller: ``overrun`` (every call misses its deadline: the previous command is held).

:class:`FaultSchedule` holds, per fault, which episodes have it and their start / end ticks ``[E]``
(drawn per episode by :mod:`hil_emulator.campaign`), and applies them in the fleet's tick order
(:func:`hil_emulator.fleet.run_fleet`): sensor faults on the delivered sample, the overrun on the
controller call, actuator faults on the effective command. ``garbage`` draws from one generator per
episode and fault (seeded from the episode's seed), so an episode is re-runnable alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil_emulator.blocks import DT
from hil_emulator.errors import HilConfigError
from hil_emulator.streams import ChunkedDraws

KINDS = {
    "sensor": ("stuck", "offset", "garbage", "intermittent", "slow", "off"),
    "actuator": ("stuck", "offset", "garbage", "off"),
    "controller": ("overrun",),
}
FAULT_SEED_OFFSET = 1000  # a fault's generator: episode seed + FAULT_SEED_OFFSET + fault index


@dataclass(frozen=True)
class Fault:
    """One fault (module docstring); ``value`` in the joint's units (rad, m, V or N m),
    ``period_ticks`` for ``intermittent`` and ``slow``."""

    target: str
    kind: str
    start_s: float
    duration_s: float
    joint: int | None = None
    value: float = 0.0
    period_ticks: int = 10

    def __post_init__(self) -> None:
        if self.target not in KINDS:
            raise HilConfigError(f"fault target must be one of {sorted(KINDS)}, got {self.target!r}")
        if self.kind not in KINDS[self.target]:
            raise HilConfigError(
                f"a {self.target} fault is one of {', '.join(KINDS[self.target])}, not {self.kind!r}"
            )
        if not (self.start_s >= 0 and self.duration_s > 0):
            raise HilConfigError(
                f"a fault needs start_s >= 0 and duration_s > 0, got {self.start_s}, {self.duration_s}"
            )
        if self.period_ticks < 1:
            raise HilConfigError(f"a fault's period_ticks must be >= 1, got {self.period_ticks}")

    @property
    def label(self) -> str:
        joint = "" if self.joint is None else f"[{self.joint}]"
        return f"{self.target}{joint} {self.kind}"


@dataclass
class _Active:
    fault: Fault
    start: np.ndarray  # [E] tick
    end: np.ndarray  # [E] tick (exclusive)
    held: np.ndarray | None = None  # stuck: the frozen values [E, width]
    noise: ChunkedDraws | None = None  # garbage: uniforms [E, width]


class FaultSchedule:
    """The faults of E episodes: ``faults`` with, per fault, ``mask [E]`` (the episodes that have it)
    and ``start_s [E]``; ``seeds [E]`` the episodes' seeds (for ``garbage``)."""

    def __init__(self, episodes: int, faults=(), masks=(), starts=(), seeds=None, n: int = 0, m: int = 0):
        self.e, self.n, self.m = episodes, n, m
        self.items: list[_Active] = []
        self.seeds = (
            np.zeros(episodes, dtype=np.int64) if seeds is None else np.asarray(seeds, dtype=np.int64)
        )
        for f, mask, start in zip(faults, masks, starts, strict=True):
            mask = np.asarray(mask, dtype=bool)
            s = np.where(mask, np.rint(np.asarray(start, dtype=np.float64) / DT), -1).astype(np.int64)
            end = np.where(mask, s + max(1, int(round(f.duration_s / DT))), -1)
            self.items.append(_Active(f, s, end))
        self.reset()

    def reset(self) -> None:
        """Back to before tick 0: no value held, the garbage streams re-seeded."""
        for i, item in enumerate(self.items):
            f = item.fault
            width = self.n if f.target == "sensor" else self.m
            if f.kind == "garbage":
                rngs = [np.random.default_rng(int(x) + FAULT_SEED_OFFSET + i) for x in self.seeds]
                item.noise = ChunkedDraws(rngs, width, "uniform", item.start >= 0)
            if f.kind == "stuck":
                item.held = np.zeros((self.e, width))

    def episode(self, e: int) -> FaultSchedule:
        """Episode e's faults alone (E = 1): the single-episode emulator's schedule of that episode."""
        out = FaultSchedule(1, n=self.n, m=self.m, seeds=self.seeds[e : e + 1])
        for it in self.items:
            out.items.append(_Active(it.fault, it.start[e : e + 1].copy(), it.end[e : e + 1].copy()))
        out.reset()
        return out

    @classmethod
    def none(cls, episodes: int) -> FaultSchedule:
        return cls(episodes)

    def _active(self, k: int, target: str):
        for it in self.items:
            if it.fault.target == target:
                yield it, (it.start <= k) & (k < it.end)

    @staticmethod
    def _cols(it: _Active, width: int) -> list[int]:
        return list(range(width)) if it.fault.joint is None else [it.fault.joint]

    def _values(self, k: int, it: _Active, on: np.ndarray, x: np.ndarray) -> np.ndarray:
        """``x [E, width]`` with fault ``it`` applied where ``on`` (stuck / offset / garbage / off)."""
        f, cols = it.fault, self._cols(it, x.shape[1])
        x = x.copy()
        if f.kind == "stuck":
            starting = it.start == k
            it.held[starting] = x[starting]
            new = it.held
        elif f.kind == "offset":
            new = x + f.value
        elif f.kind == "garbage":
            new = f.value * (2.0 * it.noise.next() - 1.0)
        else:  # off
            new = np.zeros_like(x)
        for j in cols:
            x[:, j] = np.where(on, new[:, j], x[:, j])
        return x

    def sensor(self, k: int, delivered: np.ndarray, y: np.ndarray, q: np.ndarray):
        """The sample after the sensor faults of tick ``k``: ``(delivered [E], y [E, n])``."""
        for it, on in self._active(k, "sensor"):
            f = it.fault
            if f.kind == "intermittent":
                delivered = delivered & ~(on & (((k - it.start) // f.period_ticks) % 2 == 0))
            elif f.kind == "slow":
                delivered = delivered & ~(on & ((k - it.start) % f.period_ticks != 0))
            elif f.kind == "off":
                delivered = delivered & ~on
            else:
                y = self._values(k, it, on, y)
        return delivered, y

    def overrun(self, k: int) -> np.ndarray:
        """``[E]``: the episodes whose controller call of tick ``k`` misses its deadline."""
        late = np.zeros(self.e, dtype=bool)
        for _, on in self._active(k, "controller"):
            late |= on
        return late

    def actuator(self, k: int, u_eff: np.ndarray) -> np.ndarray:
        """The effective command ``[E, m]`` after the actuator faults of tick ``k``."""
        for it, on in self._active(k, "actuator"):
            u_eff = self._values(k, it, on, u_eff)
        return u_eff


# ------------------------------------------------------------------------------------------ single episode


class FaultySensor:
    """A sensor block (:class:`~hil_emulator.blocks.SensorLink`) with one episode's sensor faults
    applied to its output (the same :class:`FaultSchedule` code as the fleet's, at E = 1)."""

    def __init__(self, link, schedule: FaultSchedule):
        self.link, self.schedule = link, schedule
        self.inputs, self.outputs = link.inputs, link.outputs

    @property
    def state(self):
        return self.link.state

    def reset(self):
        self.schedule.reset()
        return self.link.reset()

    def update(self, tick: int, inputs):
        s = dict(self.link.update(tick, inputs))
        d, y = self.schedule.sensor(tick, np.array([s["delivered"]]), np.asarray(s["y"])[None], None)
        s["delivered"], s["y"] = bool(d[0]), y[0]
        return s


class FaultyActuator:
    """An actuator block with one episode's actuator faults applied to its effective command."""

    def __init__(self, actuator, schedule: FaultSchedule):
        self.actuator, self.schedule = actuator, schedule
        self.inputs, self.outputs = actuator.inputs, actuator.outputs
        self.law = actuator.law
        self.joints = actuator.joints

    @property
    def state(self):
        return self.actuator.state

    def reset(self):
        return self.actuator.reset()

    def update(self, tick: int, inputs):
        a = self.actuator.update(tick, inputs)
        return {"u_eff": self.schedule.actuator(tick, np.asarray(a["u_eff"])[None])[0]}


class FaultyClock:
    """A controller clock (:class:`~hil_emulator.clock.ControllerClock`) whose calls during an
    ``overrun`` fault take longer than the deadline ``deadline_ns`` (on the clock the deadline acts
    on), so the loop's deadline policy applies (the fleet's: "hold", the previous command stays)."""

    def __init__(self, clock, schedule: FaultSchedule, deadline_ns: int):
        self.clock, self.schedule, self.deadline_ns = clock, schedule, deadline_ns
        self.inputs, self.outputs = clock.inputs, clock.outputs

    @property
    def mode(self) -> str:
        return self.clock.mode

    @property
    def state(self):
        return self.clock.state

    def metadata(self) -> dict[str, str]:
        return self.clock.metadata()

    def reset(self):
        return self.clock.reset()

    def update(self, tick: int, inputs):
        t = dict(self.clock.update(tick, inputs))
        if self.schedule.overrun(tick)[0]:
            late = max(t["duration_ns"], self.deadline_ns + 1)
            t["duration_ns"] = late
            t["modelled_ns" if self.mode == "virtual" else "measured_ns"] = late
        return t
