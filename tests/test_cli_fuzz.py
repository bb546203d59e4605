"""CLI fuzz (issue 14): every sub-command with generated bad arguments.

For each option of each sub-command, the bad values are generated from a pool of hostile strings
(non-numbers, empty, NaN, infinities, out-of-range and huge numbers) filtered by the option's valid
range; names, paths and inputs get their own bad values. Every case must exit 2 with exactly one line
on stderr that names the option (or the bad value), and leave every file at ``--out`` as it was. The
cases run in-process and are all rejected before any work, so the whole module takes seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pytest
from cli_helpers import assert_one_line_error, run_cli, save_uniform_set, snapshot, train_tiny_checkpoint
from cli_helpers import write_recording as _write_recording

import experiments
from experiments.cli_checks import LIMITS, MAX_SEED

INT_POOL = ("-1", "0", "abc", "1.5", "", "99999999999999999999", "-99999999999999999999")
FLOAT_POOL = ("nan", "inf", "-inf", "-1", "0", "abc", "", "1e400", "-1e-300")
NAME_POOL = ("bogus", "")
SENTINEL = b"an output that must not change"
UNWRITABLE = "/proc/delan-fuzz/x"  # no process can create files there


@dataclass(frozen=True)
class Int:
    """An integer option valid in ``lo..hi`` (``hi`` None: unbounded)."""

    lo: int
    hi: float | None = None


@dataclass(frozen=True)
class Float:
    """A finite float option valid in ``[lo, hi]`` (open ends where stated)."""

    lo: float
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False


def _bad_int(v: str, spec: Int) -> bool:
    try:
        x = int(v)
    except ValueError:
        return True
    return x < spec.lo or (spec.hi is not None and x > spec.hi)


def _bad_float(v: str, spec: Float) -> bool:
    try:
        x = float(v)
    except ValueError:
        return True
    if not math.isfinite(x):
        return True
    low = x <= spec.lo if spec.lo_open else x < spec.lo
    high = spec.hi is not None and (x >= spec.hi if spec.hi_open else x > spec.hi)
    return low or high


def bad_values(spec) -> list[str]:
    """The values of the pools that ``spec`` rejects (so a test can fail if a bad value is accepted);
    ``"name"``: a choice or a registry name; a tuple: its own bad values."""
    if isinstance(spec, Int):
        return [v for v in INT_POOL if _bad_int(v, spec)]
    if isinstance(spec, Float):
        return [v for v in FLOAT_POOL if _bad_float(v, spec)]
    return list(NAME_POOL if spec == "name" else spec)


def _limit(name: str) -> float:
    return LIMITS[name][0]


TRAIN = ["train", "--model", "ffnn", "--data", "{tiny}", "--out", "{run}"]
RECORD = ["hil", "record", "--system", "furuta", "--controller", "zero", "--duration", "0.1"]
REPLAY = ["hil", "replay", "--controller", "zero"]
FLEET = [
    "hil",
    "fleet",
    "--system",
    "furuta",
    "--controller",
    "zero",
    "--episodes",
    "2",
    "--duration",
    "0.01",
]

# sub-command -> (valid argv template, {option: spec}); "{...}" are filled in per case (see _fill)
COMMANDS: dict[str, tuple[list[str], dict[str, object]]] = {
    "data-generate": (
        ["data", "generate", "pendulum2", "uniform", "--out", "{out_npz}"],
        {"--samples": Int(1, _limit("samples")), "--seed": Int(0, MAX_SEED), "--rate": Float(0, 2000, True)},
    ),
    "train": (
        [*TRAIN, "--no-progress"],
        {
            "--seeds": Int(1, _limit("seeds")),
            "--epochs": Int(1, _limit("epochs")),
            "--width": Int(1, _limit("width")),
            "--depth": Int(1, _limit("depth")),
            "--batch-size": Int(1),
            "--checkpoint-every": Int(0),
            "--val-every": Int(0),
            "--patience": Int(0),
            "--refine-iters": Int(0),
            "--refine-samples": Int(0),
            "--refine-history": Int(1, _limit("history")),
            "--samples": Int(10**30),  # only with --dataset uniform: any value is refused with --data
            "--data-seed": Int(10**30),  # the same
            "--lr": Float(0, None, True),
            "--lr-min": Float(0, None, True),
            "--weight-decay": Float(0),
            "--alpha": Float(0, None, True),
            "--eps": Float(0, None, True),
            "--actuator-penalty": Float(0),
            "--model": "name",
            "--activation": "name",
            "--lr-schedule": "name",
            "--loss": "name",
            "--friction": ("bogus", "viscous,bogus"),  # empty: no friction terms (valid)
            "--actuator": "name",
            "--dtype": "name",
        },
    ),
    "evaluate": (
        ["evaluate", "{ckpt}", "--data", "{tiny}", "--out", "{out_json}"],
        {"--samples": Int(10**30), "--data-seed": Int(10**30), "--beyond": Float(1, 100, lo_open=True)},
    ),
    "rollout": (
        ["rollout", "{ckpt}", "--out", "{out_npz}"],
        {"--substeps": Int(1, 1000), "--dataset": "name"},
    ),
    "hil-record": (
        [*RECORD, "--out", "{out_mcap}"],
        {
            "--duration": Float(0.002, _limit("duration")),
            "--seed": Int(0, MAX_SEED),
            "--substeps": Int(1, _limit("substeps")),
            "--sensor-delay": Int(0, 500),
            "--actuator-delay": Int(0, 500),
            "--drop": Float(0, 1, hi_open=True),
            "--jitter-ns": Float(0, 2e6),
            "--max-miss-fraction": Float(0, 1),
            "--controller": "name",
            "--supervise": Float(0, None, lo_open=True),
            "--fallback": "name",
            "--plant": "name",
            "--deadline-policy": "name",
            "--model": "name",
            "--system": "name",
        },
    ),
    "hil-replay": (
        [*REPLAY, "--in", "{rec}", "--system", "furuta", "--out", "{out_mcap}"],
        {
            "--max-miss-fraction": Float(0, 1),
            "--controller": "name",
            "--model": "name",
            "--system": "name",
            "--supervise": Float(0, None, lo_open=True),
            "--fallback": "name",
        },
    ),
    "hil-fleet": (
        [*FLEET, "--out", "{run}"],
        {
            "--episodes": Int(1, _limit("episodes")),
            "--duration": Float(0.002, _limit("duration")),
            "--seed": Int(0, MAX_SEED),
            "--seed-index": Int(0),
            "--reruns": Int(0),
            "--workers": Int(1, 256),
            "--plant": "name",
            "--controller": "name",
            "--model": "name",
            "--system": "name",
        },
    ),
    "hil-salvage": (["hil", "salvage", "--in", "{rec}", "--out", "{out_mcap}"], {}),
    "hil-dataset": (
        ["hil", "dataset", "--in", "{rec}", "--out", "{out_npz}"],
        {"--cutoff-hz": Float(0, 250, True, True)},
    ),
    "sweep": (["sweep", "{sweep_config}", "--out", "{run}"], {"--workers": Int(1, 256), "--engine": "name"}),
    "energy-control": (
        ["reproduce", "energy-control", "--quick", "--out", "{run}"],
        {"--seeds": Int(1, _limit("seeds")), "--systems": "name"},
    ),
    "inverse-dynamics-control": (
        ["reproduce", "inverse-dynamics-control", "--quick", "--out", "{run}"],
        {"--seeds": Int(1, _limit("seeds")), "--violation": "name"},
    ),
}
# where a command's output goes: bad --out values for a file (suffix) or a run folder
FILE_OUT = {"data-generate": ".npz", "rollout": ".npz", "hil-dataset": ".npz", "evaluate": ".json",
            "hil-record": ".mcap", "hil-replay": ".mcap", "hil-salvage": ".mcap"}  # fmt: skip
RUN_OUT = ("train", "sweep", "energy-control", "inverse-dynamics-control", "hil-fleet")


def _option_cases():
    for cmd, (_, options) in COMMANDS.items():
        for opt, spec in options.items():
            for value in bad_values(spec):
                needles = (opt, opt.lstrip("-").replace("-", "_"))  # CLI or config-field name
                yield pytest.param(cmd, [f"{opt}={value}"], needles, id=f"{cmd} {opt}={value!r}")


def _out_cases():
    for cmd, suffix in FILE_OUT.items():
        for bad in ("{a_dir}", "/dev/null", UNWRITABLE + suffix, "{out_dir}/no-suffix"):
            if bad.endswith("no-suffix") and suffix in (".json", ".mcap"):
                continue  # any name is a valid JSON / MCAP target
            yield pytest.param(cmd, ["--out", bad], ("--out",), id=f"{cmd} --out {bad}")
    for cmd in RUN_OUT:
        for bad in ("{a_file}", UNWRITABLE):
            yield pytest.param(cmd, ["--out", bad], ("--out",), id=f"{cmd} --out {bad}")
    for cmd in ("hil-replay", "hil-salvage"):
        yield pytest.param(cmd, ["--out", "{rec}"], ("--out",), id=f"{cmd} --out=--in")
    yield pytest.param("evaluate", ["--out", "{ckpt}"], ("--out",), id="evaluate --out=checkpoint")
    partial = ["--out", "{partial_target}"]  # an earlier run's partial recording beside it
    yield pytest.param("hil-record", partial, ("--out", ".tmp"), id="hil-record partial")


# whole argv templates with a bad input, and a needle of their one line
INPUT_CASES = [
    (["data", "generate", "mars", "uniform", "--out", "{out_npz}"], "mars"),
    (["data", "generate", "{missing}.urdf", "uniform", "--out", "{out_npz}"], "robot file not found"),
    (["data", "generate", "pendulum2", "bogus", "--out", "{out_npz}"], "bogus"),
    (["data", "info", "{missing}.npz"], "not found"),
    (["data", "info", "{sidecar_list}"], "JSON object"),
    (["data", "info", "{sidecar_null}"], "JSON object"),
    (["data", "info", "{garbage}.npz"], "garbage"),
    (["data", "info", "{tiny_json}"], "sidecar"),
    (["train", "--model", "ffnn", "--data", "{missing}.npz", "--out", "{run}"], "not found"),
    ([*TRAIN, "--system", "mars"], "mars"),
    ([*TRAIN, "--config", "{missing}.toml"], "missing"),
    ([*TRAIN, "--config", "{bad_toml}"], "width"),
    ([*TRAIN, "--resume", "--overwrite"], "--resume"),
    ([*TRAIN, "--resume"], "--resume"),
    (["evaluate", "{missing}.ckpt", "--data", "{tiny}", "--out", "{out_json}"], "does not exist"),
    (["evaluate", "{garbage}.npz", "--data", "{tiny}", "--out", "{out_json}"], "not a delan checkpoint"),
    (["rollout", "{missing}.ckpt", "--out", "{out_npz}"], "does not exist"),
    ([*REPLAY, "--in", "{missing}.mcap", "--out", "{out_mcap}"], "cannot read"),
    ([*REPLAY, "--in", "{garbage}.npz", "--out", "{out_mcap}"], "not an MCAP"),
    (["hil", "salvage", "--in", "{missing}.mcap", "--out", "{out_mcap}"], "cannot read"),
    ([*FLEET, "--randomize", "{missing}.toml", "--out", "{run}"], "not found"),
    ([*FLEET, "--faults", "{bad_toml}", "--out", "{run}"], "fault file"),
    ([*FLEET, "--system", "wam4", "--controller", "energy", "--out", "{run}"], "furuta and cartpole"),
    ([*FLEET, "--ensemble", "--out", "{run}"], "is none"),
    (["hil", "dataset", "--in", "{missing}.mcap", "--out", "{out_npz}"], "cannot read"),
    (["sweep", "{missing}.toml", "--out", "{run}"], "not found"),
    # commands whose range checks are not in this module's care: parse-level errors only
    (["reproduce", "model-prediction", "--quick", "--out", "{run}", "--seeds=abc"], "--seeds"),
    (["reproduce", "model-prediction", "--quick", "--out", "{run}", "--workers=1.5"], "--workers"),
    (["reproduce", "all", "--quick", "--out", "{run}", "--engine=bogus"], "--engine"),
    (["bogus"], "bogus"),
    ([], "required"),
]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Valid and broken inputs, shared by every case (never written by a case)."""
    d = tmp_path_factory.mktemp("inputs")
    tiny = save_uniform_set(d / "tiny.npz")
    for name, text in (("list", "[1, 2]"), ("null", "null")):
        (d / f"{name}.npz").write_bytes(tiny.read_bytes())
        (d / f"{name}.json").write_text(text)
    (d / "garbage.npz").write_bytes(b"garbage, not an archive")
    (d / "garbage.json").write_text("{}")
    (d / "bad.toml").write_text('[train]\nwidth = "abc"\n')
    return {
        "tiny": tiny,
        "tiny_json": tiny.with_suffix(".json"),
        "ckpt": train_tiny_checkpoint(tiny, d / "model.ckpt"),
        "rec": _write_recording(d / "rec.mcap"),
        "sidecar_list": d / "list.npz",
        "sidecar_null": d / "null.npz",
        "garbage": d / "garbage",
        "bad_toml": d / "bad.toml",
        "missing": d / "missing",
        "sweep_config": Path(experiments.__file__).parent / "configs" / "sweep-quick.toml",
    }


def _outputs(folder: Path) -> dict[str, Path]:
    """Existing output targets with sentinel contents, a folder, a file, and the absent run folder."""
    paths = {
        "out_npz": folder / "out.npz",
        "out_json": folder / "out.json",
        "out_mcap": folder / "out.mcap",
        "a_file": folder / "a-file",
        "partial_target": folder / "p.mcap",
    }
    for p in paths.values():
        p.write_bytes(SENTINEL)
    (folder / "p.mcap.tmp").write_bytes(SENTINEL)  # an earlier run's partial recording
    (folder / "a-dir").mkdir()
    return {**paths, "a_dir": folder / "a-dir", "out_dir": folder, "run": folder / "run"}


def _fill(args: list[str], values: dict[str, Path]) -> list[str]:
    return [a.format(**{k: str(v) for k, v in values.items()}) for a in args]


def _check(capsys, tmp_path, inputs, argv: list[str], needles) -> None:
    outs = _outputs(tmp_path)
    before = snapshot(tmp_path)
    res = run_cli(capsys, *_fill(argv, {**inputs, **outs}))
    line = assert_one_line_error(res)
    assert any(n.format(**{k: str(v) for k, v in {**inputs, **outs}.items()}) in line for n in needles), line
    assert snapshot(tmp_path) == before and not outs["run"].exists()


@pytest.mark.parametrize(("cmd", "extra", "needles"), [*_option_cases(), *_out_cases()])
def test_bad_option_is_one_line_and_changes_nothing(capsys, tmp_path, inputs, cmd, extra, needles):
    argv, _ = COMMANDS[cmd]
    if extra[0] == "--out":  # replace the template's --out
        i = argv.index("--out")
        argv = [*argv[:i], "--out", extra[1], *argv[i + 2 :]]
        extra = []
    _check(capsys, tmp_path, inputs, [*argv, *extra], needles)


@pytest.mark.parametrize(("argv", "needle"), INPUT_CASES, ids=[" ".join(a)[:60] for a, _ in INPUT_CASES])
def test_bad_input_is_one_line_and_changes_nothing(capsys, tmp_path, inputs, argv, needle):
    _check(capsys, tmp_path, inputs, argv, (needle,))


def test_every_command_is_fuzzed():
    """A new sub-command must get its cases here (the test fails until it has)."""
    from experiments.cli import build_parser

    def leaves(parser, prefix=()):
        import argparse

        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            yield " ".join(prefix)
        for a in subs:
            for name, sp in a.choices.items():
                yield from leaves(sp, (*prefix, name))

    def command(argv: list[str]) -> str:
        return " ".join(argv[: 2 if argv[0] in ("data", "hil", "reproduce") else 1])

    fuzzed = {command(a) for a, _ in COMMANDS.values()} | {command(a) for a, _ in INPUT_CASES if a}
    assert set(leaves(build_parser())) - fuzzed == set()
