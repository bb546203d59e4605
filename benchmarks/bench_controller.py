"""Controller step latency per model kind (not a test: the numbers depend on the machine and its load).

    .venv/bin/python -m benchmarks.bench_controller [--steps 2000] [--rounds 5] [--widths 64,128]

Times ``controller.step`` -- everything the controller computes per 2 ms tick, model calls included --
for the energy swing-up on the Furuta pendulum and the PD + inverse-dynamics controller on the 4-DoF
WAM, with each model kind's ``DynamicsModel`` view (``model.dynamics(0)``, one seed of the stack):
``analytic`` (the closed-form model; for the WAM its float64 rigid-body model), ``sysid`` (the
registry's system identification at its nominal parameters), ``delan-structured`` (as the control
experiments train it: learned viscous + Coulomb friction and a torque scale around the structured
Lagrangian), ``delan-structured-bare``, ``hnn-structured``, ``delan-blackbox``, ``hnn-blackbox`` and
``ffnn`` (networks of ``--widths`` units, depth 2, untrained: the latency does not depend on the
weights), ``delan-ensemble8`` (the mean of an 8-seed stack, ``learners.ensemble.EnsembleDynamics``:
one Warp call for all seeds) beside ``delan-seed-of-8`` (one seed of that stack alone), and ``none``
(a model that returns zeros: the controller's own cost).

The Furuta controller is built on the analytic model (gains, LQR) and then runs its swing-up branch on
the model under test -- per step one ``sim.protocol.terms_at`` (the affine inverse and the energy at
one state: one captured kernel call for the Warp-backed models, the batched protocol for the others)
-- on a synthetic sample stream away from upright (as ``experiments.energy_control.step_latency``); the FF-NN
has no energy, so the swing-up is not applicable to it. The WAM controller (``make_controller("id")``)
is fed its own reference with a small offset.

Per (controller, model): ``--rounds`` rounds of ``--steps`` steps, interleaved over the models so that
machine load hits all alike; p50 / p99 / max (us) of the round with the lowest p99, wall
(``perf_counter_ns``) and on-CPU (``thread_time_ns``: without the time the thread waited for a core --
the figure to compare on a shared machine); a round stops after ``--budget`` seconds once it has 200
steps (the slowest models take milliseconds per step). Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable

import numpy as np

from benchmarks.environment import cpu_model
from experiments.cli import configure_process

# what an untrained model may raise at some states (a singular Hessian, a failed eigensolver): reported
# in the table; anything else (an import, a bug) is an error of the benchmark
MODEL_ERRORS = (ArithmeticError, RuntimeError, ValueError, np.linalg.LinAlgError)
ENSEMBLE_SEEDS = 8  # seeds of the ensemble rows
MIN_STEPS = 200  # steps of a round at least (a round is cut at --budget seconds after these)
CONTINUOUS = {"furuta": [False, True], "wam4": [False] * 4}
DELAN_FRICTION = dict(viscous=True, coulomb=True, v_eps=0.02, sign="tanh3")  # the control experiments'
LEARNED = (
    "delan-structured",
    "delan-structured-bare",
    "hnn-structured",
    "delan-blackbox",
    "hnn-blackbox",
    "ffnn",
)


class ZeroModel:
    """A DynamicsModel that costs nothing: zeros (H = I, V rising to upright for the swing-up)."""

    def __init__(self, n: int):
        self.n_dof = n

    def inverse(self, q, qd, qdd):
        return np.asarray(qdd, dtype=np.float64).copy()

    def forward(self, q, qd, tau):
        return np.asarray(tau, dtype=np.float64).copy()

    def mass_matrix(self, q):
        return np.broadcast_to(np.eye(self.n_dof), (len(q), self.n_dof, self.n_dof)).copy()

    def energy(self, q, qd):
        return np.zeros(len(q)), -np.cos(np.asarray(q)[:, -1])

    def inverse_at(self, q, qd, qdd):  # the single-state methods (sim.protocol): the controller's cost
        return list(qdd)

    def terms_at(self, q, qd, qd_energy):
        n = self.n_dof
        return [[float(i == j) for j in range(n)] for i in range(n)], [0.0] * n, 0.0, -math.cos(q[-1])


def learned(name: str, system: str, width: int, seeds: int = 2):
    """``name`` (a LEARNED kind) for ``system``: untrained, float32 weights as ``delan train`` makes
    them, ``seeds`` stacked; ``delan-structured`` with the control experiments' friction and a torque
    scale."""
    import torch

    from learners.models.actuation import FrictionConfig, wrap_model
    from learners.registry import build_model

    n = len(CONTINUOUS[system])
    base = "delan-structured" if name.startswith("delan-structured") else name
    kw = dict(width=width, depth=2, activation="softplus", continuous=CONTINUOUS[system], dtype=torch.float32)
    model = build_model(base, n, list(range(seeds)), **kw)
    if name == "delan-structured":
        model = wrap_model(model, FrictionConfig(**DELAN_FRICTION), tau_scale=0.01)
    return model


def ensemble(system: str, width: int):
    """The seeds' mean of an untrained ENSEMBLE_SEEDS-seed bare DeLaN (learners.ensemble.EnsembleDynamics)."""
    from learners.ensemble import EnsembleDynamics

    return EnsembleDynamics(learned("delan-structured-bare", system, width, ENSEMBLE_SEEDS))


def analytic(system):
    """The closed-form model, else the float64 rigid-body model of the system (the WAM)."""
    from sim.rigid_body import rigid_body_model

    model = system.analytic()
    return model if model is not None else rigid_body_model(system)


def sysid(system):
    from learners.registry import build_model

    return build_model("sysid", system.n_dof, [0], system=system.name)


def energy_controller(system, model):
    from hil_emulator import default_hardware, make_controller

    ctl = make_controller("energy", system.analytic(), default_hardware(system), system.name)
    ctl.model = model
    return ctl


def id_controller(system, model):
    from hil_emulator import default_hardware, make_controller

    return make_controller("id", model, default_hardware(system), system.name)


def samples(system, steps: int) -> list[np.ndarray]:
    """The measured positions fed to the controller: Furuta away from upright (swing-up branch),
    WAM the controller's own reference with a small offset."""
    if system.name == "furuta":
        return [np.array([0.3 * math.sin(0.01 * k), 1.5 * math.sin(0.013 * k)]) for k in range(steps)]
    ref = id_controller(system, ZeroModel(system.n_dof)).reference
    return [ref(k * 2e-3)[0] + 1e-3 * np.sin(np.arange(system.n_dof) + k) for k in range(steps)]


def time_round(ctl, qs: list[np.ndarray], budget_s: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """Wall and on-CPU time (us) of each ``ctl.step`` over the samples, after a reset; a round stops
    after ``budget_s`` seconds (at least MIN_STEPS steps) for the slow models."""
    ctl.reset()
    wall, cpu = [], []
    stop = time.perf_counter() + budget_s
    for k, q in enumerate(qs):
        c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
        ctl.step(k * 2_000_000, q)
        wall.append(time.perf_counter_ns() - t0)
        cpu.append(time.thread_time_ns() - c0)
        if k >= MIN_STEPS and time.perf_counter() > stop:
            break
    return np.asarray(wall) / 1e3, np.asarray(cpu) / 1e3


def _stats(x: np.ndarray) -> dict[str, float]:
    return {
        k: round(float(v), 1) for k, v in zip(("p50", "p99"), np.percentile(x, [50, 99]), strict=True)
    } | {"max": round(float(x.max()), 1)}


def measure(
    controllers: dict[str, Callable], qs: list[np.ndarray], rounds: int, budget_s: float = math.inf
) -> dict[str, dict[str, dict[str, float]]]:
    """Best-of-``rounds`` (lowest p99) wall and CPU statistics per controller, rounds interleaved."""
    built, best = {}, {}

    def failed(key: str, exc: Exception) -> None:  # a model that fails at these states is a result
        best[key] = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"}
        built.pop(key, None)

    for key, make in controllers.items():
        try:
            built[key] = make()
            time_round(built[key], qs[:50])  # warm-up: captures, caches, first-call allocations
        except MODEL_ERRORS as exc:
            failed(key, exc)
    for _ in range(rounds):
        for key, ctl in list(built.items()):
            try:
                wall, cpu = time_round(ctl, qs, budget_s)
            except MODEL_ERRORS as exc:
                failed(key, exc)
                continue
            for kind, x in (("wall", wall), ("cpu", cpu)):
                st = _stats(x) | {"steps": len(x)}
                old = best.setdefault(key, {}).get(kind)
                if old is None or st["p99"] < old["p99"]:
                    best[key][kind] = st
    return best


def controllers_for(system, width_list: list[int], extra: dict[str, Callable] | None = None) -> dict:
    """{model label: controller factory} for the system's controller and every model kind."""
    make = energy_controller if system.name == "furuta" else id_controller
    out: dict[str, Callable] = {
        "none": lambda: make(system, ZeroModel(system.n_dof)),
        "analytic": lambda: make(system, analytic(system)),
        "sysid": lambda: make(system, sysid(system).dynamics(0)),
    }
    for width in width_list:
        for name in LEARNED:
            if name == "ffnn" and system.name == "furuta":
                continue  # no energy: the swing-up is not applicable
            out[f"{name} w{width}"] = lambda n=name, w=width: make(
                system, learned(n, system.name, w).dynamics(0)
            )
        # the ensemble: the mean of ENSEMBLE_SEEDS seeds in one Warp call, beside one of its seeds alone
        out[f"delan-ensemble{ENSEMBLE_SEEDS} w{width}"] = lambda w=width: make(
            system, ensemble(system.name, w)
        )
        out[f"delan-seed-of-{ENSEMBLE_SEEDS} w{width}"] = lambda w=width: make(
            system, learned("delan-structured-bare", system.name, w, ENSEMBLE_SEEDS).dynamics(0)
        )
    for key, factory in (extra or {}).items():
        out[key] = lambda f=factory: make(system, f(system))
    return out


def run(
    steps: int,
    rounds: int,
    widths: list[int],
    budget_s: float = math.inf,
    extra: dict | None = None,
    progress: bool = False,
) -> dict:
    """The benchmark (module docstring); ``extra``: {system name: {label: system -> model}}."""
    import torch

    from sim import load_system

    torch.set_num_threads(1)
    report: dict = {
        "cpu": cpu_model(),
        "steps": steps,
        "rounds": rounds,
        "budget_s": budget_s,
        "controllers": {},
    }
    for name, label in (("furuta", "energy swing-up (furuta)"), ("wam4", "inverse dynamics (wam4)")):
        system = load_system(name)
        ctls = controllers_for(system, widths, (extra or {}).get(name))
        report["controllers"][label] = measure(ctls, samples(system, steps), rounds, budget_s)
        if progress:
            print_table({**report, "controllers": {label: report["controllers"][label]}}, flush=True)
    return report


def print_table(report: dict, flush: bool = False) -> None:
    print(f"CPU: {report['cpu']}; best of {report['rounds']} rounds of up to {report['steps']} steps; us")
    print("| controller | model | steps | wall p50 | wall p99 | wall max | cpu p50 | cpu p99 | cpu max |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label, rows in report["controllers"].items():
        for model, st in rows.items():
            if "error" in st:
                print(f"| {label} | {model} | {st['error']} |")
                continue
            w, c = st["wall"], st["cpu"]
            cells = [w["steps"], w["p50"], w["p99"], w["max"], c["p50"], c["p99"], c["max"]]
            print(f"| {label} | {model} | " + " | ".join(str(x) for x in cells) + " |", flush=flush)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000, help="controller steps per round")
    ap.add_argument("--rounds", type=int, default=5, help="rounds per model (the best is reported)")
    ap.add_argument("--widths", default="64,128", help="hidden units of the learned models (comma list)")
    ap.add_argument("--budget", type=float, default=5.0, help="seconds per round at most (after 200 steps)")
    args = ap.parse_args()
    configure_process()
    report = run(args.steps, args.rounds, [int(w) for w in args.widths.split(",")], args.budget)
    print_table(report)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
