"""``delan hil record|replay|salvage|dataset``: emulated hardware-in-the-loop with MCAP logs.

    delan hil record --system furuta --controller energy --model analytic --duration 10 --out F.mcap
    delan hil replay --in F.mcap --controller energy --model analytic --out G.mcap
    delan hil salvage --in BROKEN.mcap --out OK.mcap
    delan hil dataset --in F.mcap --out F.npz

Each prints a one-line JSON summary as its last line. Unreadable input exits non-zero (2) with one
line naming the problem (``delan --debug ...`` or ``... --debug`` shows the traceback).
"""

from __future__ import annotations

import argparse
import json
import math

_CONTROLLERS = ("energy", "id", "zero")


def _json_default(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return str(x)


def _print(summary: dict) -> None:
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in summary.items()}
    print(json.dumps(clean, default=_json_default, allow_nan=False))


def _os_error(exc: OSError, what: str):
    from hil_emulator.errors import HilError

    return HilError(f"cannot {what}: {exc.strerror or exc} ({exc.filename or ''})".replace(" ()", ""))


def _record(args) -> int:
    from hil_emulator.emulator import default_hardware, record
    from sim import load_system

    system = load_system(args.system)
    hw = default_hardware(
        system,
        seed=args.seed,
        noise=args.noise,
        sensor_delay_ticks=args.sensor_delay,
        drop_prob=args.drop,
        jitter_ns=args.jitter_ns,
        actuator_delay_ticks=args.actuator_delay,
        friction=not args.no_friction,
        substeps=args.substeps,
    )
    plant_model = system if args.plant == "newton" else None
    try:
        _, summary = record(
            system,
            args.controller,
            args.model,
            args.duration,
            args.out,
            hardware=hw,
            deadline_policy=args.deadline_policy,
            seed=args.seed,
            plant_model=plant_model,
        )
    except OSError as exc:
        raise _os_error(exc, f"write {args.out}") from None
    _print(summary)
    return 0


def _replay(args) -> int:
    from hil_emulator.emulator import default_hardware, make_controller, replay, resolve_model
    from hil_emulator.errors import McapReadError
    from hil_emulator.mcap_io import read_mcap
    from sim import load_system

    name = args.system
    if name is None:
        log = read_mcap(args.input, topics=())
        name = log.metadata.get("run", {}).get("system")
        if name is None:
            raise McapReadError(
                "recording names no system (no 'run' metadata); pass --system", path=args.input
            )
    system = load_system(name)
    hw = default_hardware(system)
    controller = make_controller(args.controller, resolve_model(args.model, system), hw, system.name)
    try:
        result = replay(args.input, controller, args.out, any_schema=args.any_schema)
    except OSError as exc:
        raise _os_error(exc, f"write {args.out}") from None
    summary = {"system": system.name, **result.as_dict(), "out": args.out}
    _print(summary)
    return 0 if (result.identical or not args.require_identical) else 1


def _salvage(args) -> int:
    from hil_emulator.mcap_salvage import salvage

    try:
        report = salvage(args.input, args.out)
    except OSError as exc:
        raise _os_error(exc, f"write {args.out}") from None
    _print({**report.as_dict(), "out": args.out})
    return 0


def _dataset(args) -> int:
    from hil_emulator.pipeline import save_mcap_dataset

    try:
        meta = save_mcap_dataset(args.input, args.out, cutoff_hz=args.cutoff_hz, any_schema=args.any_schema)
    except OSError as exc:
        raise _os_error(exc, f"write {args.out}") from None
    _print(
        {
            "out": args.out,
            "cutoff_hz": meta["cutoff_hz"],
            "filled_gaps": meta["filled_gaps"],
            "tau_source": meta["tau_source"],
        }
    )
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("hil", help="emulated hardware-in-the-loop: record, replay, salvage MCAP logs")
    sub = p.add_subparsers(dest="hil_command", required=True)

    def common(sp):
        sp.add_argument(
            "--debug", action="store_true", default=argparse.SUPPRESS, help="show full tracebacks on errors"
        )

    r = sub.add_parser("record", help="run the closed loop and record every topic to MCAP")
    r.add_argument("--system", required=True, help="furuta, cartpole, wam4, pendulum2 or a robot file")
    r.add_argument("--controller", required=True, choices=_CONTROLLERS)
    r.add_argument("--model", default="analytic", help="analytic | newton | module:factory")
    r.add_argument("--duration", type=float, default=10.0, help="seconds (500 ticks per second)")
    r.add_argument("--out", required=True, help="output .mcap")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument(
        "--plant",
        choices=("analytic", "newton"),
        default="analytic",
        help="plant model (default: closed form where there is one, else Newton)",
    )
    r.add_argument(
        "--substeps", type=int, default=None, help="RK4 substeps per tick (default 2 Quanser, 1 WAM)"
    )
    r.add_argument("--noise", action="store_true", help="Gaussian encoder noise before quantisation")
    r.add_argument("--sensor-delay", type=int, default=0, help="sensor delay (ticks)")
    r.add_argument("--actuator-delay", type=int, default=0, help="actuator delay (ticks)")
    r.add_argument("--drop", type=float, default=0.0, help="sensor sample drop probability")
    r.add_argument("--jitter-ns", type=float, default=0.0, help="sampling jitter std (ns)")
    r.add_argument("--no-friction", action="store_true", help="no stiction/Stribeck friction")
    r.add_argument("--deadline-policy", choices=("hold", "skip", "log"), default="hold")
    common(r)
    r.set_defaults(func=_record)

    p2 = sub.add_parser("replay", help="feed a recording's /sensors to a controller and compare commands")
    p2.add_argument("--in", dest="input", required=True, help="recorded .mcap")
    p2.add_argument("--controller", required=True, choices=_CONTROLLERS)
    p2.add_argument("--model", default="analytic")
    p2.add_argument("--system", default=None, help="default: the system named in the recording")
    p2.add_argument("--out", default=None, help="write /sensors, /command, /controller/timing here")
    p2.add_argument(
        "--require-identical", action="store_true", help="exit 1 unless commands match bit for bit"
    )
    p2.add_argument(
        "--any-schema",
        action="store_true",
        help="accept other recorders' schema names (a real-robot log whose /sensors has stamp_ns and q)",
    )
    common(p2)
    p2.set_defaults(func=_replay)

    s = sub.add_parser("salvage", help="recover every intact chunk of a broken MCAP")
    s.add_argument("--in", dest="input", required=True)
    s.add_argument("--out", required=True)
    common(s)
    s.set_defaults(func=_salvage)

    d = sub.add_parser("dataset", help="MCAP -> zero-phase low-pass -> finite differences -> data set")
    d.add_argument("--in", dest="input", required=True)
    d.add_argument("--out", required=True, help="data set path (sim.datasets.save_dataset)")
    d.add_argument("--cutoff-hz", type=float, default=20.0)
    d.add_argument("--any-schema", action="store_true", help="accept other recorders' schema names")
    common(d)
    d.set_defaults(func=_dataset)
