"""`delan reproduce model-prediction|energy-control|inverse-dynamics-control|all [--quick] --out DIR`."""

from __future__ import annotations


def register(sub) -> None:
    rep = sub.add_parser("reproduce", help="reproduce an experiment of the paper")
    rsub = rep.add_subparsers(dest="experiment", required=True)
    mp = rsub.add_parser("model-prediction", help="2-link pendulum: character and uniform sets, all models")
    mp.add_argument("--quick", action="store_true", help="small budgets (< 10 min on 2 cores)")
    mp.add_argument("--out", required=True, help="run folder (metrics.json, report.md, PNG figures)")
    mp.add_argument("--seeds", type=int, default=None, help="seeds per model (default: 10; 3 with --quick)")
    mp.add_argument("--models", default=None, help="comma-separated subset of the models")
    mp.add_argument("--datasets", default=None, help="comma-separated subset: character,uniform")
    mp.add_argument("--no-progress", action="store_true")
    mp.add_argument("--resume", action="store_true", help="reuse/continue the checkpoints in OUT")
    mp.add_argument("--overwrite", action="store_true", help="replace the run in OUT (default: refuse)")
    mp.add_argument("--force", action="store_true", help="allow --seeds above the stated limit")
    mp.add_argument("--workers", type=int, default=1, help="train the models in this many processes")
    mp.set_defaults(func=_model_prediction)

    from experiments.cmd_reproduce_control import register_control

    register_control(rsub)

    everything = rsub.add_parser("all", help="every experiment of the paper into one report folder")
    everything.add_argument("--quick", action="store_true", help="the quick presets of every experiment")
    everything.add_argument("--out", default="runs/reproduce-quick", help="report folder")
    everything.add_argument("--engine", choices=("local", "ray"), default="local")
    everything.add_argument("--workers", type=int, default=2, help="Ray workers for a local instance")
    everything.add_argument("--address", default=None, help="join a running Ray cluster")
    everything.add_argument(
        "--overwrite", action="store_true", help="rerun every experiment (default: skip those done in OUT)"
    )
    everything.set_defaults(func=_all)


def _model_prediction(args) -> int:
    from experiments import cli_checks as C
    from experiments.model_prediction import DATASETS, MODELS, run
    from experiments.progress import bar_report

    models = C.check_names("--models", args.models, MODELS, MODELS, "model")
    datasets = C.check_names("--datasets", args.datasets, DATASETS, DATASETS, "data set")
    C.check_int("--seeds", args.seeds, minimum=1, limit="seeds", force=args.force)
    C.check_int("--workers", args.workers, minimum=1, maximum=64)
    markers = ("checkpoints", "metrics.json", "report.md")  # --resume continues from the checkpoints
    folder = C.locked_run_folder(
        "--out", args.out, markers=markers, resume=args.resume, overwrite=args.overwrite
    )
    with folder as out, bar_report("model-prediction", disable=args.no_progress) as (report, log):
        run(
            out,
            quick=args.quick,
            seeds=args.seeds,
            models=models,
            datasets=datasets,
            progress=not args.no_progress,
            resume=args.resume,
            workers=args.workers,
            report=report,
            log=log,
        )
    return 0


def _all(args) -> int:
    from experiments import cli_checks as C
    from experiments.reproduce_all import run_all
    from sim.outputs import RunLock

    C.check_int("--workers", args.workers, minimum=1, maximum=64)
    out = C.check_output_dir("--out", args.out)
    with RunLock(out):  # experiments already done in OUT are skipped (their done.json), not replaced
        run_all(
            out,
            quick=args.quick,
            engine=args.engine,
            workers=args.workers,
            address=args.address,
            overwrite=args.overwrite,
        )
    print(f"report: {out}/report.md")
    return 0
