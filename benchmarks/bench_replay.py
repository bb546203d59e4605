"""Replay cost of fixed Warp launches on the CPU: Warp's graph replay against the direct replay
(``warp_kernels.replay.DirectReplay``) of the same launches (not a test: the numbers depend on the
machine and its load).

    .venv/bin/python -m benchmarks.bench_replay [--calls 500] [--rounds 10]

Per call: the captured controller call of a float64 structured DeLaN (width 64, one seed, B = 1:
``StructuredModel.recorded_control``, what a controller replays every 2 ms tick) of the Furuta pendulum
and of the 4-DoF WAM, and the float64 rigid-body plant's RK4 step (``SingleStateTree.rk4``, what the
emulator integrates every substep, Python around the call included). Each is replayed two ways, the
same launches on the same buffers: a Warp graph (``wp.capture_launch``) and the direct replay, in
``--rounds`` rounds of ``--calls`` calls of each, interleaved so that this VM's swings of load hit
both alike (not call by call: alternating the two mechanisms call by call slows both ~10x on the
project's Xeon, some state of Warp's graph replay the next direct call pays for); p50 / p99 (us)
over all rounds. Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from collections.abc import Callable

import numpy as np

from benchmarks.environment import cpu_model
from experiments.cli import configure_process


def _time_round(variants: dict[str, Callable[[], object]], calls: int, times: dict[str, list[int]]) -> None:
    """``calls`` calls of each variant in turn, appended to ``times`` (ns)."""
    for key, fn in variants.items():
        for _ in range(calls):
            t0 = time.perf_counter_ns()
            fn()
            times[key].append(time.perf_counter_ns() - t0)


def _variants_control(system: str) -> dict[str, Callable[[], object]]:
    import warp as wp

    from benchmarks.bench_controller import learned
    from warp_kernels.replay import capture_graph

    dyn = learned("delan-structured-bare", system, 64).dynamics(0)
    call = dyn._captured[1].call  # the controller's B = 1 call (a direct replay on the CPU)
    model = dyn.warp_model  # the one-seed model it was recorded on (its buffers, its weights)

    def control() -> None:
        model.control(call.q, call.qd, call.qdd, call.tau, call.outputs)

    return {"graph": functools.partial(wp.capture_launch, capture_graph("cpu", control)), "direct": call.run}


def _variants_plant(system: str) -> dict[str, Callable[[], object]]:
    import warp as wp

    from sim import load_system
    from sim.rigid_body import rigid_body_model
    from warp_kernels.replay import capture_graph

    one = rigid_body_model(load_system(system)).single_state()
    direct, n = one._rk4, one.n_dof
    graph = capture_graph("cpu", direct.launch.launch)  # the recorded launch
    q, qd, tau = [0.1] * n, [0.2] * n, [0.3] * n

    def step(replay: Callable[[], object]) -> Callable[[], object]:
        def run() -> object:
            one._rk4 = replay
            return one.rk4(q, qd, tau, 1e-3)

        return run

    return {"graph": step(functools.partial(wp.capture_launch, graph)), "direct": step(direct)}


def run(calls: int, rounds: int) -> dict:
    """The benchmark (module docstring)."""
    import torch

    torch.set_num_threads(1)
    report: dict = {"cpu": cpu_model(), "calls": calls, "rounds": rounds, "rows": {}}
    cases = {
        "DeLaN control call, furuta": lambda: _variants_control("furuta"),
        "DeLaN control call, wam4": lambda: _variants_control("wam4"),
        "rigid-body plant RK4 step, furuta": lambda: _variants_plant("furuta"),
        "rigid-body plant RK4 step, wam4": lambda: _variants_plant("wam4"),
    }
    for label, make in cases.items():
        variants = make()
        times: dict[str, list[int]] = {k: [] for k in variants}
        _time_round(variants, 50, times)  # warm-up
        times = {k: [] for k in variants}
        for _ in range(rounds):
            _time_round(variants, calls, times)
        report["rows"][label] = {}
        for key, ns in times.items():
            p50, p99 = np.percentile(np.asarray(ns) / 1e3, [50, 99])
            report["rows"][label][key] = {"p50": round(float(p50), 2), "p99": round(float(p99), 2)}
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=500, help="calls per round and variant")
    ap.add_argument("--rounds", type=int, default=10, help="interleaved rounds")
    args = ap.parse_args()
    configure_process()
    report = run(args.calls, args.rounds)
    print(f"CPU: {report['cpu']}; {report['rounds']} rounds of {report['calls']} calls per variant; us")
    print("| call | replay | p50 | p99 |")
    print("|---|---|---|---|")
    for label, row in report["rows"].items():
        for key, st in row.items():
            print(f"| {label} | {key} | {st['p50']} | {st['p99']} |")
    print(json.dumps(report))


if __name__ == "__main__":
    main()
