"""Shared helpers of the CLI tests: run ``delan`` in-process, small data sets, checkpoints, recordings."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from experiments.cli import main

TINY_SAMPLES = 64  # samples of the small data sets
TINY_TICKS = 60  # ticks of the small synthetic recordings


@dataclass
class CliResult:
    rc: int
    out: str
    err_lines: list[str]

    @property
    def error(self) -> str:
        """The single stderr line (asserts there is exactly one)."""
        assert len(self.err_lines) == 1, self.err_lines
        return self.err_lines[0]


def run_cli(capsys, *argv) -> CliResult:
    """``delan argv`` in this process; stdout and the non-empty stderr lines."""
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return CliResult(rc, cap.out, [line for line in cap.err.splitlines() if line.strip()])


def assert_one_line_error(res: CliResult, *needles: str, rc: int = 2) -> str:
    """Exit code ``rc``, exactly one stderr line, ``delan``'s prefix, no traceback, every needle in it."""
    assert res.rc == rc, (res.rc, res.err_lines)
    line = res.error
    assert line.startswith("delan"), line
    assert "Traceback" not in line
    for needle in needles:
        assert needle in line, (needle, line)
    return line


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative name -> bytes): compare before and after a command."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def save_uniform_set(path: Path, system: str = "pendulum2", samples: int = TINY_SAMPLES, scale=None) -> Path:
    """A small uniform data set of ``system`` at ``path`` (``scale``: multiply tau, e.g. 1e200)."""
    import sim
    from sim.datasets import save_dataset
    from sim.generators import uniform

    ds = uniform(sim.load_system(system), samples, seed=0)
    arrays = dict(ds.arrays)
    if scale is not None:
        arrays["tau"] = arrays["tau"] * scale
    return save_dataset(path, arrays, ds.meta)


def train_tiny_checkpoint(data_path: Path, out: Path) -> Path:
    """A 1-epoch FF-NN checkpoint on ``data_path`` at ``out`` (a few seconds)."""
    from learners.training import Trainer, make_config
    from sim.datasets import load_dataset

    ds = load_dataset(data_path)
    system = ds.meta["system"]
    cfg = make_config(
        system, None, model="ffnn", epochs=1, width=8, depth=1, batch_size=32, progress=False, val_every=0
    )
    Trainer(cfg, ds.arrays, checkpoint_path=out).run()
    return out


def write_recording(path: Path, system: str = "furuta", ticks: int = TINY_TICKS) -> Path:
    """A small synthetic emulator recording (no simulation): /sensors, /command, /truth, 2 DoF."""
    from hil_emulator.mcap_io import TICK_NS
    from hil_emulator.mcap_writer import McapLogWriter

    with McapLogWriter(path, metadata={"run": {"system": system, "seed": "0"}}) as w:
        for k in range(ticks):
            q = [0.001 * k, -0.002 * k]
            t = k * TICK_NS
            w.write("/sensors", t, {"tick": k, "stamp_ns": t, "counts": [k, -2 * k], "q": q})
            w.write("/command", t, {"tick": k, "u": [0.0], "tau_des": [0.0, 0.0]})
            w.write("/truth", t, {"tick": k, "q": q, "qd": [0.5, -1.0], "tau": [0.0, 0.0]})
    return path
