"""`delan reproduce energy-control|inverse-dynamics-control [--quick] --out DIR`.

Wiring: ``experiments/cmd_reproduce.py`` calls ``register_control(rsub)`` with its ``reproduce``
sub-parsers (one line at the end of its ``register``)::

    from experiments.cmd_reproduce_control import register_control; register_control(rsub)

Both refuse an ``--out`` that already holds a run (``metrics.json``) unless ``--overwrite``, and hold
the run folder's lock while they write it (:func:`experiments.cli_checks.locked_run_folder`).
"""

from __future__ import annotations

RUN_MARKERS = ("metrics.json", "report.md")  # files that make a folder a finished experiment run


def register_control(rsub) -> None:
    """Add the two control experiments to the ``reproduce`` sub-parsers ``rsub``."""
    ec = rsub.add_parser(
        "energy-control",
        help="Furuta pendulum + cart-pole: emulator data -> DeLaN / sysid -> energy swing-up over seeds",
    )
    ec.add_argument("--quick", action="store_true", help="small budgets (< 15 min on 2 cores)")
    ec.add_argument("--out", required=True, help="run folder (metrics.json, report.md, PNG figures)")
    ec.add_argument("--seeds", type=int, default=None, help="evaluation seeds (default: 5 quick, 10 full)")
    ec.add_argument("--systems", default=None, help="comma-separated subset: furuta,cartpole")
    ec.add_argument("--no-progress", action="store_true")
    ec.add_argument("--overwrite", action="store_true", help="replace the run in OUT (default: refuse)")
    ec.add_argument("--force", action="store_true", help="allow --seeds above the stated limit")
    ec.set_defaults(func=_energy_control)
    idc = rsub.add_parser(
        "inverse-dynamics-control",
        help="Barrett WAM: 1x cosine data -> analytic/sysid/FF-NN/DeLaN -> ID tracking at 1x..4x",
    )
    idc.add_argument("--quick", action="store_true", help="small budgets (< 15 min on 2 cores)")
    idc.add_argument("--out", required=True, help="run folder (metrics.json, report.md, PNG figures)")
    idc.add_argument(
        "--seeds", type=int, default=None, help="seeds per (model, scale) (default: 2 quick, 5 full)"
    )
    idc.add_argument(
        "--violation",
        default=None,
        help="comma-separated variants: none,motor_encoder (default both; motor_encoder = motor-side "
        "encoders behind compliant cables)",
    )
    idc.add_argument("--no-progress", action="store_true")
    idc.add_argument("--overwrite", action="store_true", help="replace the run in OUT (default: refuse)")
    idc.add_argument("--force", action="store_true", help="allow --seeds above the stated limit")
    idc.set_defaults(func=_inverse_dynamics_control)


def _run_folder(args):
    """Check ``--seeds``; the run folder ``--out``, locked while the experiment writes it (refused if
    it holds a run, unless ``--overwrite``)."""
    from experiments import cli_checks as C

    C.check_int("--seeds", args.seeds, minimum=1, limit="seeds", force=getattr(args, "force", False))
    overwrite = getattr(args, "overwrite", False)
    return C.locked_run_folder("--out", args.out, markers=RUN_MARKERS, overwrite=overwrite, can_resume=False)


def _energy_control(args) -> int:
    from experiments import cli_checks as C
    from experiments.energy_control import SYSTEMS, run

    systems = C.check_names("--systems", args.systems, SYSTEMS, SYSTEMS, "system")
    from experiments.progress import bar_report

    with _run_folder(args) as out, bar_report("energy-control", disable=args.no_progress) as (report, _):
        run(
            out,
            quick=args.quick,
            seeds=args.seeds,
            systems=systems,
            progress=not args.no_progress,
            report=report,
        )
    return 0


def _inverse_dynamics_control(args) -> int:
    from experiments import cli_checks as C
    from experiments.inverse_dynamics_control import VIOLATIONS, run

    variants = C.check_names("--violation", args.violation, VIOLATIONS, None, "violation")
    from experiments.progress import bar_report

    with _run_folder(args) as out, bar_report("id-control", disable=args.no_progress) as (report, _):
        run(
            out,
            quick=args.quick,
            seeds=args.seeds,
            violations=variants,
            progress=not args.no_progress,
            report=report,
        )
    return 0
