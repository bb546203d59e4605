"""``delan hil record|replay|salvage|dataset``: emulated hardware-in-the-loop with MCAP logs.

    delan hil record --system furuta --controller energy --model analytic --duration 10 --out F.mcap
    delan hil record --system furuta --controller energy --model runs/x/model.ckpt --out G.mcap
    delan hil replay --in F.mcap --controller energy --model analytic --out G.mcap
    delan hil replay --in DIR --controller energy --model runs/x/model.ckpt   # every recording under DIR
    delan hil salvage --in BROKEN.mcap --out OK.mcap
    delan hil dataset --in F.mcap --out F.npz
    delan hil fleet --system furuta --controller energy --episodes 1024 --randomize R.toml --out DIR

Each prints a one-line JSON summary as its last line. Unreadable input or a bad argument exits 2
with one line naming the problem (``delan --debug ...`` or ``... --debug`` shows the traceback);
every argument and output path is checked before the run starts. A recording is written under
``OUT.tmp`` and renamed to ``OUT`` when finished (``OUT`` is untouched by a failed run; a killed run's
``OUT.tmp`` is salvageable). The summary states the controller's deadline misses; ``record`` exits 1
(after the summary) when it missed more than ``--max-miss-fraction`` of them (default 5 % under the
"hold" and "skip" policies, where late results change the run; ``replay`` checks only when the option
is given). SIGINT finishes the recording up to the interrupt and exits 130.

``--model`` is ``analytic``, ``newton``, ``PATH.ckpt`` (a checkpoint of ``delan train`` or ``delan
reproduce``, or its run folder; ``--seed-index K`` picks seed K of it, default 0; a checkpoint of
another system is a one-line error) or ``module:factory``. The controller's clock is virtual by default
(``--clock virtual``): its compute time is modelled (``--latency-us``, ``--latency-std-us``), so a
recording is the same on any machine under any load; ``--clock wall`` puts the measured time under the
deadline instead. ``/controller/timing`` records both times either way.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

_CONTROLLERS = ("energy", "id", "zero")
FALLBACKS = ("hold", "zero")  # hil_emulator.supervisor.FALLBACKS (not imported: the CLI starts light)
_CLOCKS = ("virtual", "wall")
MAX_LATENCY_US = 1e6  # modelled controller latency, us (1 s: anything above is a unit mistake)
_MODEL_HELP = "analytic | rigid | newton | PATH.ckpt (or a run folder) | module:factory"
MAX_JITTER_NS = 2_000_000  # sampling jitter std at most one tick (ns)
NYQUIST_HZ = 250.0  # of the 500 Hz recordings (hil dataset --cutoff-hz)
DEFAULT_MAX_MISS_FRACTION = 0.05  # record ("hold"/"skip") exits 1 when more deadlines are missed


def _json_default(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return str(x)


def _print(summary: dict) -> None:
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in summary.items()}
    print(json.dumps(clean, default=_json_default, allow_nan=False))


def _check_mcap_out(args, option: str = "--out") -> None:
    """The output recording: writable, not the input, no partial file of an earlier run in the way
    (unless that partial file is the input: ``hil salvage --in OUT.tmp --out OUT``)."""
    from experiments import cli_checks as C
    from sim.outputs import partial_path

    C.check_output_file(option, args.out)
    source = getattr(args, "input", None)
    C.check_not_same_file("--in", source, option, args.out)
    if source is None or partial_path(args.out).absolute() != Path(source).absolute():
        C.check_no_partial(option, args.out)


def _miss_fraction(args, policy: str | None) -> float | None:
    """The deadline-health threshold of a run: ``--max-miss-fraction``, else the default where late
    results change what the run does (record with the "hold" or "skip" policy), else None (no check:
    "log" applies every late result, and a replay only compares commands)."""
    from experiments import cli_checks as C

    C.check_float("--max-miss-fraction", args.max_miss_fraction, minimum=0.0, maximum=1.0)
    if args.max_miss_fraction is not None:
        return args.max_miss_fraction
    return DEFAULT_MAX_MISS_FRACTION if policy in ("hold", "skip") else None


def _health(summary: dict, misses: int, calls: int, max_fraction: float | None) -> str | None:
    """Add the deadline check to ``summary``; returns the problem when the run fails it."""
    from hil_emulator.clock import deadline_health

    problem = None if max_fraction is None else deadline_health(misses, calls, max_fraction)
    summary["deadline_check"] = {"max_miss_fraction": max_fraction, "passed": problem is None}
    return problem


def _fail_health(problem: str | None, out) -> None:
    from hil_emulator.errors import DeadlineHealthError

    if problem is not None:
        kept = f"; the recording is kept in {out}" if out else ""
        raise DeadlineHealthError(f"{problem} (--max-miss-fraction){kept}")


def _record(args) -> int:
    from experiments import cli_checks as C
    from hil_emulator.blocks import DT
    from hil_emulator.emulator import default_hardware, record
    from hil_emulator.errors import HilConfigError
    from sim import load_system

    C.check_system("--system", args.system)
    C.check_float("--duration", args.duration, minimum=DT, limit="duration", force=args.force)
    C.check_seed("--seed", args.seed)
    C.check_int("--substeps", args.substeps, minimum=1, limit="substeps", force=args.force)
    C.check_int("--sensor-delay", args.sensor_delay, minimum=0, maximum=C.MAX_DELAY_TICKS)
    C.check_int("--actuator-delay", args.actuator_delay, minimum=0, maximum=C.MAX_DELAY_TICKS)
    C.check_float("--drop", args.drop, minimum=0.0, below=1.0)
    C.check_float("--jitter-ns", args.jitter_ns, minimum=0.0, maximum=MAX_JITTER_NS)
    C.check_int("--seed-index", args.seed_index, minimum=0)
    C.check_float("--supervise", args.supervise, above=0.0)
    latency = _latency(args)
    max_fraction = _miss_fraction(args, args.deadline_policy)
    _check_mcap_out(args)
    system = load_system(args.system)
    C.require_free_space(args.out, C.recording_bytes(system.n_dof, args.duration), "--out")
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
    plant_model = {"rigid": None, "analytic": system.analytic(), "newton": system}[args.plant]
    if args.plant == "analytic" and plant_model is None:
        raise HilConfigError(
            f"--plant analytic: {system.name} has no closed-form model (use --plant rigid or newton)"
        )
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
        clock=args.clock,
        latency=latency,
        seed_index=args.seed_index,
        ensemble=args.ensemble,
        supervise=args.supervise,
        fallback=args.fallback,
    )
    problem = _health(summary, summary["deadline_misses"], summary["controller_calls"], max_fraction)
    _print(summary)
    _fail_health(problem, args.out)
    return 0


def _latency(args):
    """The modelled controller latency of ``--latency-us`` / ``--latency-std-us`` (generator seeded
    from ``--seed``), or None when neither is given (the emulator's default)."""
    from experiments import cli_checks as C

    C.check_float("--latency-us", args.latency_us, minimum=0.0, maximum=MAX_LATENCY_US)
    C.check_float("--latency-std-us", args.latency_std_us, minimum=0.0, maximum=MAX_LATENCY_US)
    if args.latency_us is None and args.latency_std_us is None:
        return None
    from hil_emulator.clock import DEFAULT_LATENCY_NS, LatencyModel
    from hil_emulator.emulator import LATENCY_SEED_OFFSET

    mean_ns = DEFAULT_LATENCY_NS if args.latency_us is None else round(args.latency_us * 1e3)
    std_ns = round((args.latency_std_us or 0.0) * 1e3)
    return LatencyModel(mean_ns, std_ns, seed=(args.seed or 0) + LATENCY_SEED_OFFSET)


def _replay(args) -> int:
    from experiments import cli_checks as C
    from hil_emulator.emulator import build_controller, default_hardware, replay
    from hil_emulator.errors import McapReadError
    from hil_emulator.mcap_io import read_mcap
    from sim import load_system

    C.check_system("--system", args.system)
    C.check_int("--seed-index", args.seed_index, minimum=0)
    C.check_float("--supervise", args.supervise, above=0.0)
    max_fraction = _miss_fraction(args, None)
    if Path(args.input).is_dir():
        return _replay_corpus(args)
    if args.out is not None:
        _check_mcap_out(args)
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
    controller, _ = build_controller(
        system, args.controller, args.model, hw, args.seed_index, args.ensemble, args.supervise, args.fallback
    )
    result = replay(args.input, controller, args.out, any_schema=args.any_schema, clock=args.clock)
    summary = {"system": system.name, **result.as_dict(), "out": args.out}
    problem = _health(summary, result.deadline_misses, result.controller_calls, max_fraction)
    _print(summary)
    _fail_health(problem, args.out)
    return 0 if (result.identical or not args.require_identical) else 1


def _fleet(args) -> int:
    from experiments import cli_checks as C
    from experiments.fleet import run_campaign

    C.check_system("--system", args.system)
    C.check_int("--episodes", args.episodes, minimum=1, limit="episodes", force=args.force)
    C.check_float("--duration", args.duration, minimum=0.002, limit="duration", force=args.force)
    C.check_seed("--seed", args.seed)
    C.check_int("--seed-index", args.seed_index, minimum=0)
    C.check_int("--reruns", args.reruns, minimum=0)
    C.check_int("--workers", args.workers, minimum=1, maximum=256)
    C.check_output_dir("--out", args.out)
    summary = run_campaign(
        args.system,
        args.controller,
        args.model,
        args.episodes,
        args.duration,
        Path(args.out),
        randomize=None if args.randomize is None else Path(args.randomize),
        faults=None if args.faults is None else Path(args.faults),
        seed=args.seed,
        seed_index=args.seed_index,
        reruns=args.reruns,
        progress=not args.no_progress,
        workers=args.workers,
        plant=args.plant,
        ensemble=args.ensemble,
    )
    rate = summary["success"]
    _print(
        {
            "system": summary["system"],
            "controller": summary["controller"],
            "model": summary.get("model"),
            "episodes": summary["episodes"],
            "success_rate": rate["rate"],
            "success_wilson95": rate["wilson95"],
            "fleet_wall_s": summary["fleet_wall_s"],
            "episodes_per_s": summary["episodes_per_s"],
            "out": args.out,
        }
    )
    return 0


def _replay_corpus(args) -> int:
    """``--in DIR``: every recording under DIR against the controller; one line per file, then the
    summary (exit 1 with ``--require-identical`` unless every file replays bit for bit)."""
    from experiments import cli_checks as C
    from hil_emulator.emulator import build_controller, default_hardware, replay_corpus
    from sim import load_system

    if args.out is not None:
        C.check_output_file("--out", args.out, suffix=".json")
    controllers: dict = {}

    def controller_for(name: str):
        if name not in controllers:
            system = load_system(args.system or name)
            controllers[name], _ = build_controller(
                system,
                args.controller,
                args.model,
                default_hardware(system),
                args.seed_index,
                args.ensemble,
                args.supervise,
                args.fallback,
            )
        return controllers[name]

    rows = replay_corpus(args.input, controller_for, any_schema=args.any_schema, clock=args.clock)
    for r in rows:
        _print({k: r.get(k) for k in ("file", "system", "identical", "max_abs_diff", "rms_diff", "error")})
    failed = [r["file"] for r in rows if "error" in r]
    differ = [r["file"] for r in rows if "error" not in r and not r["identical"]]
    finite = [r["max_abs_diff"] for r in rows if "error" not in r and math.isfinite(r["max_abs_diff"])]
    summary = {
        "files": len(rows),
        "identical": len(rows) - len(failed) - len(differ),
        "different": len(differ),
        "errors": len(failed),
        "worst_max_abs_diff": max(finite, default=0.0),
        "out": args.out,
    }
    if args.out is not None:
        Path(args.out).write_text(
            json.dumps({"summary": summary, "files": rows}, indent=2, default=_json_default)
        )
    _print(summary)
    return 1 if (args.require_identical and (failed or differ)) else 0


def _salvage(args) -> int:
    from hil_emulator.mcap_salvage import salvage

    _check_mcap_out(args)
    report = salvage(args.input, args.out)
    _print({**report.as_dict(), "out": args.out})
    return 0


def _dataset(args) -> int:
    from experiments import cli_checks as C
    from hil_emulator.pipeline import save_mcap_dataset

    C.check_float("--cutoff-hz", args.cutoff_hz, above=0.0, below=NYQUIST_HZ)
    out = C.check_output_file("--out", args.out, suffix=".npz")
    C.check_output_file("--out", out.with_suffix(".json"))
    C.check_not_same_file("--in", args.input, "--out", args.out)
    meta = save_mcap_dataset(args.input, args.out, cutoff_hz=args.cutoff_hz, any_schema=args.any_schema)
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

    def seed_index(sp):
        sp.add_argument(
            "--seed-index",
            type=int,
            default=None,
            help="with a checkpoint --model: the seed of its stacked model to run (default 0)",
        )

    def ensemble(sp):
        sp.add_argument(
            "--ensemble",
            action="store_true",
            help="with a checkpoint --model: the mean of all its seeds (their spread is the uncertainty)",
        )
        sp.add_argument(
            "--supervise",
            type=float,
            default=None,
            metavar="THRESHOLD",
            help="with --ensemble: fall back once the seeds' torque spread (max over joints, N m) passes "
            "THRESHOLD for 3 calls; /controller/uncertainty logs it, /events the switch",
        )
        sp.add_argument(
            "--fallback", choices=FALLBACKS, default="hold", help="--supervise: hold position (PD) or zero"
        )

    def max_miss(sp):
        sp.add_argument(
            "--max-miss-fraction",
            type=float,
            default=None,
            help="exit 1 (after the summary) if the controller misses more than this fraction of its "
            f"2 ms deadlines (default {DEFAULT_MAX_MISS_FRACTION} for record with --deadline-policy hold "
            "or skip, where late results change the run; otherwise no check)",
        )

    r = sub.add_parser("record", help="run the closed loop and record every topic to MCAP")
    r.add_argument("--system", required=True, help="furuta, cartpole, wam4, pendulum2 or a robot file")
    r.add_argument("--controller", required=True, choices=_CONTROLLERS)
    r.add_argument("--model", default="analytic", help=f"the controller's model: {_MODEL_HELP}")
    seed_index(r)
    ensemble(r)
    r.add_argument("--duration", type=float, default=10.0, help="seconds (500 ticks per second)")
    r.add_argument("--out", required=True, help="output .mcap")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument(
        "--plant",
        choices=("rigid", "analytic", "newton"),
        default="rigid",
        help="plant model: the float64 rigid-body model (default, fastest), the closed form, or Newton",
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
    r.add_argument(
        "--clock",
        choices=_CLOCKS,
        default="virtual",
        help="the time the deadline acts on: the modelled compute time (virtual, reproducible on any "
        "machine) or the measured one (wall); both are logged",
    )
    r.add_argument(
        "--latency-us",
        type=float,
        default=None,
        help="modelled compute time of a controller call, us (default: the emulator's, a fixed 100 us)",
    )
    r.add_argument(
        "--latency-std-us",
        type=float,
        default=None,
        help="standard deviation of the modelled compute time, us (sampled per call; default 0: fixed)",
    )
    max_miss(r)
    r.add_argument("--force", action="store_true", help="allow a --duration or --substeps above the limits")
    common(r)
    r.set_defaults(func=_record)

    p2 = sub.add_parser("replay", help="feed a recording's /sensors to a controller and compare commands")
    p2.add_argument(
        "--in", dest="input", required=True, help="recorded .mcap, or a folder: every .mcap under it"
    )
    p2.add_argument("--controller", required=True, choices=_CONTROLLERS)
    p2.add_argument("--model", default="analytic", help=f"the controller's model: {_MODEL_HELP}")
    seed_index(p2)
    ensemble(p2)
    p2.add_argument(
        "--clock",
        choices=_CLOCKS,
        default=None,
        help="the controller's clock (default: the recording's, virtual for a recording that names none)",
    )
    p2.add_argument("--system", default=None, help="default: the system named in the recording")
    p2.add_argument(
        "--out",
        default=None,
        help="write /sensors, /command, /controller/timing here (a folder --in: the per-file report .json)",
    )
    p2.add_argument(
        "--require-identical", action="store_true", help="exit 1 unless commands match bit for bit"
    )
    p2.add_argument(
        "--any-schema",
        action="store_true",
        help="accept other recorders' schema names (a real-robot log whose /sensors has stamp_ns and q)",
    )
    max_miss(p2)
    common(p2)
    p2.set_defaults(func=_replay)

    f = sub.add_parser(
        "fleet", help="N randomised, fault-injected episodes stepped together; success rates with intervals"
    )
    f.add_argument("--system", required=True, help="furuta, cartpole, wam4, pendulum2 or a robot file")
    f.add_argument("--controller", required=True, choices=_CONTROLLERS)
    f.add_argument("--model", default="analytic", help=f"the controller's model: {_MODEL_HELP}")
    seed_index(f)
    f.add_argument(
        "--ensemble",
        action="store_true",
        help="with a checkpoint --model of S seeds: episode e runs seed e mod S (success per seed)",
    )
    f.add_argument("--episodes", type=int, default=64)
    f.add_argument("--duration", type=float, default=10.0, help="seconds per episode")
    f.add_argument("--randomize", default=None, help="randomisation TOML (hil_emulator.campaign)")
    f.add_argument("--faults", default=None, help="fault-injection TOML ([[fault]] tables)")
    f.add_argument("--seed", type=int, default=None, help="campaign seed (default: the file's, else 0)")
    f.add_argument(
        "--reruns",
        type=int,
        default=None,
        help="re-run alone and record to MCAP the first K failed episodes (default: every one)",
    )
    f.add_argument(
        "--out", required=True, help="output folder (episodes.csv, summary.json, report.md, mcap/)"
    )
    f.add_argument(
        "--workers",
        type=int,
        default=2,
        help="processes the episodes are split over (the numbers do not change)",
    )
    f.add_argument(
        "--plant",
        choices=("rigid", "newton"),
        default="rigid",
        help="the episodes' plant: the float64 rigid-body kernels (default) or Newton's replicated worlds",
    )
    f.add_argument("--no-progress", action="store_true", help="no progress bar")
    f.add_argument("--force", action="store_true", help="allow runs beyond the usual size limits")
    common(f)
    f.set_defaults(func=_fleet)

    s = sub.add_parser("salvage", help="recover every intact chunk of a broken MCAP")
    s.add_argument("--in", dest="input", required=True)
    s.add_argument("--out", required=True)
    common(s)
    s.set_defaults(func=_salvage)

    d = sub.add_parser("dataset", help="MCAP -> zero-phase low-pass -> finite differences -> data set")
    d.add_argument("--in", dest="input", required=True)
    d.add_argument("--out", required=True, help="data set .npz (sidecar .json beside it)")
    d.add_argument("--cutoff-hz", type=float, default=20.0)
    d.add_argument("--any-schema", action="store_true", help="accept other recorders' schema names")
    common(d)
    d.set_defaults(func=_dataset)
