"""Wall time of a fixed 8-task sweep: the local engine (one process) vs Ray with 2 workers.

    python -m benchmarks.sweep [--epochs N] [--json PATH]

Both runs use fresh output folders, so no task is skipped; Ray's start-up is included in its time.
On 2 cores the ideal ratio is 2.0; Warp and torch are pinned to one thread per task.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

SWEEP = """
[sweep]
name = "bench"
seeds = [0, 1, 2, 3]
[grid]
system = ["pendulum2"]
model = ["delan-structured", "ffnn"]
dataset = ["character"]
[grid.hparams]
width = [32, 48, 64, 96]
[fixed]
epochs = {epochs}
"""


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=200)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    from experiments import ray_engine
    from experiments.cli import configure_process
    from experiments.sweep import load_sweep_config, run_sweep

    configure_process()

    tmp = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    cfg_path = tmp / "sweep.toml"
    cfg_path.write_text(SWEEP.format(epochs=args.epochs))
    cfg = load_sweep_config(cfg_path)
    # warm the Warp kernel cache and the data so neither engine pays compilation
    warm = tmp / "warm.toml"
    warm.write_text(SWEEP.format(epochs=1).replace("[32, 48, 64, 96]", "[8]"))
    run_sweep(load_sweep_config(warm), tmp / "warm")

    t0 = time.perf_counter()
    local = run_sweep(cfg, tmp / "local")
    t_local = time.perf_counter() - t0
    t0 = time.perf_counter()
    remote = run_sweep(cfg, tmp / "ray", engine="ray", workers=2)
    t_ray = time.perf_counter() - t0
    ray_engine.shutdown()
    same = {r["task_id"]: r["metrics"] for r in local.records} == {
        r["task_id"]: r["metrics"] for r in remote.records
    }
    result = {
        "tasks": len(local.records),
        "local_s": round(t_local, 2),
        "ray_2_workers_s": round(t_ray, 2),
        "speed_up": round(t_local / t_ray, 3),
        "identical_metrics": same,
        "failed": len(local.failed) + len(remote.failed),
    }
    print(json.dumps(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
