"""`delan reproduce energy-control|inverse-dynamics-control [--quick] --out DIR`.

Wiring: ``experiments/cmd_reproduce.py`` calls ``register_control(rsub)`` with its ``reproduce``
sub-parsers (one line at the end of its ``register``)::

    from experiments.cmd_reproduce_control import register_control; register_control(rsub)
"""

from __future__ import annotations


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
    idc.set_defaults(func=_inverse_dynamics_control)


def _energy_control(args) -> int:
    from experiments.energy_control import SYSTEMS, run
    from learners.errors import ConfigError

    systems = tuple(args.systems.split(",")) if args.systems else SYSTEMS
    bad = [s for s in systems if s not in SYSTEMS]
    if bad:
        raise ConfigError(
            f"unknown system(s) for energy control: {', '.join(bad)}; known: {', '.join(SYSTEMS)}"
        )
    if args.seeds is not None and args.seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    run(args.out, quick=args.quick, seeds=args.seeds, systems=systems, progress=not args.no_progress)
    return 0


def _inverse_dynamics_control(args) -> int:
    from experiments.inverse_dynamics_control import VIOLATIONS, run
    from learners.errors import ConfigError

    variants = tuple(args.violation.split(",")) if args.violation else None
    bad = [v for v in variants or () if v not in VIOLATIONS]
    if bad:
        raise ConfigError(f"unknown violation(s): {', '.join(bad)}; known: {', '.join(VIOLATIONS)}")
    if args.seeds is not None and args.seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    run(args.out, quick=args.quick, seeds=args.seeds, violations=variants, progress=not args.no_progress)
    return 0
