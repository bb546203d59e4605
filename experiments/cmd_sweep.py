"""`delan sweep CONFIG [--engine local|ray] [--address ADDR] [--workers N] --out DIR`."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("sweep", help="run a sweep of train/evaluate tasks (local or on Ray)")
    p.add_argument("config", help="sweep TOML (e.g. experiments/configs/sweep-quick.toml)")
    p.add_argument("--engine", choices=("local", "ray"), default="local")
    p.add_argument(
        "--address", default=None, help="join a running Ray cluster (default: start one on loopback)"
    )
    p.add_argument("--workers", type=int, default=2, help="Ray workers for a local instance")
    p.add_argument("--out", required=True, help="sweep folder (results.json, report.md, tasks/)")
    p.set_defaults(func=_sweep)


MAX_WORKERS = 256  # Ray workers of a local instance


def _sweep(args) -> int:
    from experiments import cli_checks as C
    from experiments.sweep import SweepTaskError, load_sweep_config, run_sweep
    from experiments.sweep_report import write_report
    from sim.outputs import RunLock

    C.check_int("--workers", args.workers, minimum=1, maximum=MAX_WORKERS)
    out = C.check_output_dir("--out", args.out)  # a sweep folder is resumed: its done tasks are skipped

    cfg = load_sweep_config(args.config)
    with RunLock(out):  # one sweep writes a folder at a time (a second one gets RunLockedError)
        outcome = run_sweep(cfg, out, engine=args.engine, workers=args.workers, address=args.address)
        results, report = write_report(out, outcome.records, outcome.failed, cfg.name)
    if outcome.ran == 0 and not outcome.failed:
        print(f"all {outcome.skipped} tasks were already done; nothing to run")
    summary = {
        "tasks": len(outcome.records) + len(outcome.failed),
        "done": len(outcome.records),
        "skipped": outcome.skipped,
        "ran": outcome.ran,
        "failed": len(outcome.failed),
        "results": str(results),
        "report": str(report),
    }
    print(json.dumps(summary))
    if outcome.failed:
        raise SweepTaskError(
            f"{len(outcome.failed)} task(s) failed: "
            + "; ".join(f"{tid}: {err}" for tid, err in sorted(outcome.failed.items()))
        )
    return 0
