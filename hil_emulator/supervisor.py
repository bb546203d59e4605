"""A supervisor that knows when the model is guessing: it watches the ensemble's spread every call and
switches the robot to a declared fallback when the spread passes a threshold set from in-domain data.

:class:`UncertaintySupervisor` wraps a controller whose model is an
:class:`~learners.ensemble.EnsembleDynamics` (the controller acts on the seeds' mean) and follows the
:class:`~hil_emulator.protocol.ReportingController` protocol: after each ``step`` the loop reads
``report()`` -- the call's ``uncertainty`` (logged on ``/controller/uncertainty``), whether the fallback
is engaged, and the events of the call (logged on ``/events``).

Per call, in order: the inner controller's step (it evaluates the ensemble at its own state and keeps
its filters running); the supervisor's velocity filter; then, if the fallback is not engaged and the
ensemble's ``uncertainty`` has exceeded ``threshold`` for ``persist`` consecutive calls, the fallback
engages and latches for the rest of the episode (a model found guessing is not trusted again without
a human): ``"hold"`` -- PD to the measured position at the trip, ``tau = Kp (q_hold - q) - Kd qd_hat``
through the nominal motor law; ``"zero"`` -- zero command. Deterministic: a recording replays bit for
bit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hil_emulator.blocks import MotorLaw, VelocityFilter
from hil_emulator.errors import HilConfigError

FALLBACKS = ("hold", "zero")
FALLBACK_EVENT = "supervisor_fallback"  # the /events kind of the switch


@dataclass
class SupervisorState:
    """Consecutive calls over the threshold, whether the fallback is engaged (and since which
    position), the last call's uncertainty and its events ``(kind, detail)``."""

    over: int = 0
    engaged: bool = False
    q_hold: list[float] | None = None
    uncertainty: float = 0.0
    calls: int = 0
    fallback_calls: int = 0
    events: list[tuple[str, str]] = field(default_factory=list)


class UncertaintySupervisor:
    """``controller`` (its model ``ensemble``) with an uncertainty watch and a ``fallback`` (module
    docstring). ``threshold``: on ``ensemble.uncertainty`` (e.g. from
    :func:`learners.ensemble.tolerance_threshold` or ``uncertainty_threshold``); ``persist`` calls
    over it to trip; ``kp``, ``kd`` ``[n]``: the hold's PD gains (N m / rad, N m s / rad);
    ``motor``: the nominal motor law."""

    def __init__(
        self,
        controller: Any,
        ensemble: Any,
        threshold: float,
        motor: MotorLaw,
        fallback: str = "hold",
        kp=None,
        kd=None,
        persist: int = 3,
        filter_omega: float = 50.0,
    ):
        if fallback not in FALLBACKS:
            raise HilConfigError(f"fallback must be one of {', '.join(FALLBACKS)}, got {fallback!r}")
        if not (np.isfinite(threshold) and threshold > 0):
            raise HilConfigError(f"the supervisor's threshold must be a positive number, got {threshold}")
        if not (isinstance(persist, int) and persist >= 1):
            raise HilConfigError(f"persist must be a positive number of calls, got {persist!r}")
        if not hasattr(ensemble, "uncertainty"):
            raise HilConfigError(f"the supervisor watches an ensemble model, not {type(ensemble).__name__}")
        n = int(ensemble.n_dof)
        if fallback == "hold" and (kp is None or kd is None):
            raise HilConfigError("the hold fallback needs its PD gains kp and kd")
        self.controller, self.ensemble, self.motor = controller, ensemble, motor
        self.threshold, self.fallback, self.persist = float(threshold), fallback, persist
        self.kp = [0.0] * n if kp is None else np.broadcast_to(np.asarray(kp, float), (n,)).tolist()
        self.kd = [0.0] * n if kd is None else np.broadcast_to(np.asarray(kd, float), (n,)).tolist()
        self.filter = VelocityFilter(n, filter_omega)
        self.n = n
        self.state = SupervisorState()

    def reset(self) -> None:
        self.controller.reset()
        self.filter.reset()
        self.state = SupervisorState()

    def step(self, stamp_ns: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        st = self.state
        st.events = []
        st.calls += 1
        u, tau = self.controller.step(stamp_ns, q)
        y = np.asarray(q).tolist()
        qd = self.filter.estimate(stamp_ns, y)
        st.uncertainty = float(self.ensemble.uncertainty)
        if not st.engaged:
            st.over = st.over + 1 if st.uncertainty > self.threshold else 0
            if st.over >= self.persist:
                st.engaged, st.q_hold = True, y
                st.events.append(
                    (
                        FALLBACK_EVENT,
                        f"model uncertainty {st.uncertainty:.4g} > {self.threshold:.4g} for {st.over} calls: "
                        f"{self.fallback}",
                    )
                )
        if not st.engaged:
            return u, tau
        st.fallback_calls += 1
        if self.fallback == "zero":
            tau_f = [0.0] * self.n
        else:
            tau_f = [
                kp * (h - x) - kd * v
                for kp, kd, h, x, v in zip(self.kp, self.kd, st.q_hold, y, qd, strict=True)
            ]
        return self.motor.invert(tau_f, qd), np.array(tau_f)

    def report(self) -> dict[str, Any]:
        """The last call's ``uncertainty``, ``fallback`` (engaged) and ``events`` ``[(kind, detail)]``."""
        st = self.state
        return {"uncertainty": st.uncertainty, "fallback": st.engaged, "events": list(st.events)}


def supervise(
    controller: Any, model: Any, motor: MotorLaw, threshold: float, fallback: str = "hold", persist: int = 3
):
    """``controller`` under an :class:`UncertaintySupervisor` watching ``model`` (an ensemble); the hold
    fallback takes the controller's own PD gains (``kp``, ``kd``: the inverse-dynamics controller's),
    so a controller without them can only fall back to zero (HilConfigError otherwise)."""
    kp, kd = getattr(controller, "kp", None), getattr(controller, "kd", None)
    if fallback == "hold" and (kp is None or kd is None):
        raise HilConfigError(
            f"the hold fallback uses the controller's PD gains; {type(controller).__name__} has none "
            "(use the zero fallback)"
        )
    return UncertaintySupervisor(controller, model, threshold, motor, fallback, kp, kd, persist)


def fallback_s(events: list[tuple[int, str, str]], ticks: int, tick_s: float) -> float:
    """Time (s) an episode of ``ticks`` ticks of ``tick_s`` spent in the supervisor's fallback, from its
    ``events`` ``(tick, kind, detail)`` (the fallback latches at its first switch)."""
    trips = [k for k, kind, _ in events if kind == FALLBACK_EVENT]
    return (ticks - trips[0]) * tick_s if trips else 0.0
