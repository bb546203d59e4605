"""Emulator speed and controller latency (not a test: numbers depend on the machine and its load).

    .venv/bin/python -m benchmarks.bench_hil [--duration 10] [--repeats 3] [--wam-duration 1]

Prints one JSON object: per system, the best-of-``repeats`` wall and CPU time of a closed-loop
episode with and without MCAP recording, the real-time factor (simulated / wall seconds), the
controller latency p50/p99 (us) and the swing-up/tracking outcome. CPU time (``process_time``) is the
figure to compare on a shared machine: wall time includes time the process waited for a core.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from hil_emulator.emulator import default_hardware, make_controller, record, run_episode
from sim import load_system


def _episode(system, controller: str, duration: float, out: Path | None):
    t0, c0 = time.perf_counter(), time.process_time()
    if out is None:
        hw = default_hardware(system)
        ctl = make_controller(controller, system.analytic() or system, hw, system.name)
        result = run_episode(system, ctl, hw, duration, deadline_policy="log")
        summary = result.summary()
        summary.update(result.swing_up() if controller == "energy" else result.tracking(ctl.reference))
    else:
        result, summary = record(system, controller, "analytic", duration, out, deadline_policy="log")
    return time.perf_counter() - t0, time.process_time() - c0, result, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--wam-duration", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    report = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, controller, duration in (
            ("furuta", "energy", args.duration),
            ("cartpole", "energy", args.duration),
            ("wam4", "id", args.wam_duration),
        ):
            system = load_system(name)
            row = {"controller": controller, "simulated_s": duration}
            for mode, out in (("no_record", None), ("record", Path(tmp) / f"{name}.mcap")):
                runs = [
                    _episode(system, controller, duration, out)
                    for _ in range(args.repeats if name != "wam4" else 1)
                ]
                wall, cpu, result, summary = min(runs, key=lambda r: r[0])
                row[mode] = {
                    "wall_s": round(wall, 3),
                    "cpu_s": round(min(r[1] for r in runs), 3),
                    "real_time_factor_wall": round(duration / wall, 1),
                    "real_time_factor_cpu": round(duration / min(r[1] for r in runs), 1),
                    "controller_p50_us": round(result.latency["p50_us"], 1),
                    "controller_p99_us": round(result.latency["p99_us"], 1),
                    "deadline_misses": result.deadline_misses,
                }
                for key in ("swing_up", "time_to_upright_s", "rms_error_rad", "max_error_rad"):
                    if key in summary:
                        row[key] = summary[key]
            report[name] = row
    print(json.dumps(report))


if __name__ == "__main__":
    main()
