"""Emulator speed and controller latency (not a test: numbers depend on the machine and its load).

    .venv/bin/python -m benchmarks.bench_hil [--duration 10] [--repeats 3] [--wam-duration 1]
                                             [--plant-ticks 2000] [--only plant|episode]

Prints one JSON object with two sections:

- ``plant``: per robot and plant model, the emulator plant alone at batch 1 -- ``Plant.step`` with the
  robot's default hardware (its RK4 substeps, stick-slip friction and motor law) for ``plant-ticks``
  2 ms ticks, driven by a PD hold of a slow cosine around the start state (fully actuated robots) or
  a 0.5 Hz sine command at 30 % of the actuator limit (the Quanser systems), recorded once and
  replayed so that only ``Plant.step`` is timed; ticks per second and
  the real-time factor (simulated / elapsed seconds), best of ``repeats``. Plants: ``rigid-body``
  (:func:`sim.rigid_body.rigid_body_model`, the emulator's plant), ``newton`` (the Newton system,
  fewer ticks) and, where the robot has one, ``closed-form`` (:mod:`sim.analytic` through the
  generic batched stepper).
- ``episode``: per system, the best-of-``repeats`` wall and CPU time of a closed-loop episode with
  and without MCAP recording (the rigid-body plant and, for the controller, the closed-form model or,
  for wam4, the rigid-body one; the recording goes through :func:`hil_emulator.emulator.record`, i.e.
  the CLI's defaults), the real-time factor, the controller latency p50/p99 (us) and the outcome.

CPU time (``process_time``) is the figure to compare on a shared machine: wall time includes time the
process waited for a core. The real-time factor target of the emulator plant is >= 20 at batch 1.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments.cli import configure_process
from hil_emulator.blocks import DT
from hil_emulator.emulator import (
    default_hardware,
    initial_state,
    make_controller,
    record,
    resolve_model,
    run_episode,
)
from hil_emulator.plant import Plant
from sim import load_system
from sim.rigid_body import rigid_body_model

PLANT_ROBOTS = ("pendulum2", "cartpole", "furuta", "wam4")
NEWTON_TICKS = 100  # Newton's plant runs at ~0.1x real time
PD_BANDWIDTH = 2.0 * math.pi * 2.0  # rad/s: the PD hold of the fully actuated robots
REF_AMPLITUDE, REF_HZ = 0.2, 0.25  # rad, Hz: its reference around the start state


def _drive(system, hw, q0: np.ndarray):
    """``u(k, q, qd)`` for tick k: a PD hold of a cosine with the start state's gravity torque (fully
    actuated robots), else a sine."""
    act = hw.actuator
    if act.kind == "torque" and len(act.joints) == system.n_dof:
        h = np.diag(rigid_body_model(system).mass_matrix(q0[None])[0])
        kp, kd = h * PD_BANDWIDTH**2, 2.0 * h * PD_BANDWIDTH
        g = rigid_body_model(system).gravity(q0[None])[0]

        def u(k, q, qd):
            ref = q0 + REF_AMPLITUDE * (1.0 - math.cos(2 * math.pi * REF_HZ * k * DT))
            return np.clip(g + kp * (ref - q) - kd * qd, -act.u_max, act.u_max)

        return u
    amp = 0.3 * act.u_max

    def u(k, q, qd):
        return amp * math.sin(2 * math.pi * 0.5 * k * DT)

    return u


def _new_plant(system, model) -> tuple[Plant, object]:
    hw = default_hardware(system)
    q0, qd0 = initial_state(system.name, system.n_dof)
    return Plant(model, q0, qd0, substeps=hw.substeps, friction=hw.friction), hw


def _plant_run(system, model, ticks: int) -> tuple[float, float, Plant]:
    """(CPU s, wall s, final plant) of ``ticks`` plant ticks. The drive's commands are recorded in a
    closed-loop pass first and replayed on a fresh plant (the same trajectory: the plant is
    deterministic), so the clock sees ``Plant.step`` alone."""
    plant, hw = _new_plant(system, model)
    u = _drive(system, hw, plant.q.copy())
    commands = []
    for k in range(ticks):
        commands.append(u(k, plant.q, plant.qd))
        plant.step(hw.actuator, commands[-1], DT)
    plant, hw = _new_plant(system, model)
    plant.step(hw.actuator, commands[0], DT)  # first calls outside the clock
    plant, hw = _new_plant(system, model)
    act, step = hw.actuator, plant.step
    c0, t0 = time.process_time(), time.perf_counter()
    for command in commands:
        step(act, command, DT)
    return time.process_time() - c0, time.perf_counter() - t0, plant


def bench_plants(ticks: int, repeats: int) -> dict:
    out: dict = {}
    for name in PLANT_ROBOTS:
        system = load_system(name)
        plants = {"rigid-body": rigid_body_model(system), "newton": system}
        if system.analytic() is not None:
            plants["closed-form"] = system.analytic()
        row = {}
        for label, model in plants.items():
            n_ticks = NEWTON_TICKS if label == "newton" else ticks
            runs = [_plant_run(system, model, n_ticks) for _ in range(repeats if label != "newton" else 1)]
            cpu, wall = min(r[0] for r in runs), min(r[1] for r in runs)
            plant = runs[-1][2]
            row[label] = {
                "ticks": n_ticks,
                "ticks_per_s_cpu": round(n_ticks / cpu),
                "real_time_factor_cpu": round(n_ticks * DT / cpu, 1),
                "real_time_factor_wall": round(n_ticks * DT / wall, 1),
                "us_per_tick_cpu": round(1e6 * cpu / n_ticks, 1),
                "substeps": plant.substeps,
                "final_q": [round(x, 3) for x in plant.q.tolist()],
            }
        out[name] = row
    return out


def _episode(system, controller: str, duration: float, out: Path | None):
    t0, c0 = time.perf_counter(), time.process_time()
    if out is None:
        hw = default_hardware(system)
        plant = rigid_body_model(system)
        ctl = make_controller(controller, resolve_model("analytic", system), hw, system.name)
        result = run_episode(system, ctl, hw, duration, plant_model=plant, deadline_policy="log")
        summary = result.summary()
        summary.update(result.swing_up() if controller == "energy" else result.tracking(ctl.reference))
    else:
        result, summary = record(system, controller, "analytic", duration, out, deadline_policy="log")
    return time.perf_counter() - t0, time.process_time() - c0, result, summary


def bench_episodes(duration: float, wam_duration: float, repeats: int) -> dict:
    report = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, controller, dur in (
            ("furuta", "energy", duration),
            ("cartpole", "energy", duration),
            ("wam4", "id", wam_duration),
        ):
            system = load_system(name)
            row = {"controller": controller, "simulated_s": dur}
            for mode, out in (("no_record", None), ("record", Path(tmp) / f"{name}.mcap")):
                runs = [
                    _episode(system, controller, dur, out) for _ in range(repeats if name != "wam4" else 1)
                ]
                wall, cpu, result, summary = min(runs, key=lambda r: r[0])
                row[mode] = {
                    "wall_s": round(wall, 3),
                    "cpu_s": round(min(r[1] for r in runs), 3),
                    "real_time_factor_wall": round(dur / wall, 1),
                    "real_time_factor_cpu": round(dur / min(r[1] for r in runs), 1),
                    "controller_p50_us": round(result.latency["p50_us"], 1),
                    "controller_p99_us": round(result.latency["p99_us"], 1),
                    "deadline_misses": result.deadline_misses,
                }
                for key in ("swing_up", "time_to_upright_s", "rms_error_rad", "max_error_rad"):
                    if key in summary:
                        row[key] = summary[key]
            report[name] = row
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--wam-duration", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--plant-ticks", type=int, default=2000)
    ap.add_argument("--only", choices=("plant", "episode"), default=None)
    args = ap.parse_args()
    configure_process()
    report = {}
    if args.only in (None, "plant"):
        report["plant"] = bench_plants(args.plant_ticks, args.repeats)
    if args.only in (None, "episode"):
        report["episode"] = bench_episodes(args.duration, args.wam_duration, args.repeats)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
