"""The controller's clock: a modelled compute time (virtual, the default) beside the measured one.

Every controller call gets two durations: ``measured_ns`` (``time.perf_counter_ns`` around
``controller.step``: what this machine took, under whatever load it has) and ``modelled_ns`` (drawn
from the run's :class:`LatencyModel`: what the controller is declared to take). The clock's ``mode``
picks the one the deadline acts on:

- ``"virtual"`` (default): the deadline policy sees ``modelled_ns``. Nothing the loop does depends
  on the machine, so a recording is bit-reproducible on any machine and under any load; a controller
  modelled as too slow (``mean_ns`` over the 2 ms deadline) still misses its deadlines.
- ``"wall"``: the deadline policy sees ``measured_ns`` (hardware-like timing; a recording then
  depends on the machine's load).

Both are logged per call on ``/controller/timing`` (``modelled_ns``, ``measured_ns``, and
``duration_ns``: the one the deadline saw); the latency model is written to the run's MCAP metadata.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from hil_emulator.errors import HilConfigError
from hil_emulator.protocol import Ports

CLOCKS = ("virtual", "wall")
DEFAULT_LATENCY_NS = 100_000  # modelled compute time of one controller call (100 us, fixed)
MAX_LATENCY_NS = 10**10  # 10 s: a modelled latency beyond this is a unit mistake


@dataclass(frozen=True)
class LatencyModel:
    """Modelled compute time of one controller call, ns: ``max(0, round(mean_ns + std_ns z))`` with
    ``z ~ N(0, 1)`` from a generator seeded with ``seed`` (one draw per call); ``std_ns = 0`` is a
    fixed latency (no draws)."""

    mean_ns: int = DEFAULT_LATENCY_NS
    std_ns: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("mean_ns", "std_ns"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and 0 <= v <= MAX_LATENCY_NS):
                raise HilConfigError(
                    f"controller latency {name} must be in [0, {MAX_LATENCY_NS}] ns, got {v!r}"
                )
        object.__setattr__(self, "mean_ns", int(round(self.mean_ns)))
        object.__setattr__(self, "std_ns", int(round(self.std_ns)))

    def metadata(self) -> dict[str, str]:
        """The run-metadata entries of this model (MCAP metadata maps str to str)."""
        return {
            "latency_mean_ns": str(self.mean_ns),
            "latency_std_ns": str(self.std_ns),
            "latency_seed": str(self.seed),
        }

    @classmethod
    def from_metadata(cls, run: dict[str, str]) -> LatencyModel | None:
        """The model a recording's run metadata names, or None when it names none."""
        if "latency_mean_ns" not in run:
            return None
        try:
            return cls(
                int(run["latency_mean_ns"]),
                int(run.get("latency_std_ns", "0")),
                int(run.get("latency_seed", "0")),
            )
        except ValueError as exc:
            raise HilConfigError(
                f"the recording's controller latency metadata is not valid ({exc})"
            ) from None


@dataclass
class ClockState:
    """The latency model's generator."""

    rng: np.random.Generator


@dataclass
class ControllerClock:
    """Times controller calls (module docstring). Ports: ``measured_ns`` (int) -> ``modelled_ns``,
    ``measured_ns``, ``duration_ns`` (the one of ``mode``; all int ns)."""

    inputs: ClassVar[tuple[str, ...]] = ("measured_ns",)
    outputs: ClassVar[tuple[str, ...]] = ("modelled_ns", "measured_ns", "duration_ns")

    mode: str = "virtual"
    latency: LatencyModel = field(default_factory=LatencyModel)
    state: ClockState = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.mode not in CLOCKS:
            raise HilConfigError(f"clock must be {' or '.join(map(repr, CLOCKS))}, got {self.mode!r}")
        self.reset()

    def reset(self) -> dict[str, Any]:
        self.state = ClockState(np.random.default_rng(self.latency.seed))
        return {"modelled_ns": 0, "measured_ns": 0, "duration_ns": 0}

    def update(self, tick: int, inputs: Ports) -> dict[str, Any]:
        lat = self.latency
        modelled = lat.mean_ns
        if lat.std_ns:
            modelled = max(0, int(round(lat.mean_ns + lat.std_ns * self.state.rng.standard_normal())))
        measured = int(inputs["measured_ns"])
        return {
            "modelled_ns": modelled,
            "measured_ns": measured,
            "duration_ns": modelled if self.mode == "virtual" else measured,
        }

    def metadata(self) -> dict[str, str]:
        """The run-metadata entries of this clock (mode and latency model)."""
        return {"clock": self.mode, **self.latency.metadata()}


def latency_us(durations_ns) -> dict[str, float]:
    """p50, p99 and max (us) of durations in ns (NaN for none)."""
    if len(durations_ns) == 0:
        return {"p50_us": float("nan"), "p99_us": float("nan"), "max_us": float("nan")}
    d = np.asarray(durations_ns, dtype=np.float64) * 1e-3
    return {
        "p50_us": float(np.percentile(d, 50)),
        "p99_us": float(np.percentile(d, 99)),
        "max_us": float(d.max()),
    }


def deadline_health(misses: int, calls: int, max_fraction: float) -> str | None:
    """Why a run with ``misses`` late results out of ``calls`` controller calls fails its deadline
    health (more than ``max_fraction`` late, or no call at all), or None when it passes."""
    if calls == 0:
        return "the controller was never called (no sensor sample reached it)"
    if misses > max_fraction * calls:
        return (
            f"the controller missed {misses} of {calls} deadlines ({100.0 * misses / calls:.1f} %), "
            f"more than the allowed {100.0 * max_fraction:g} %"
        )
    return None
