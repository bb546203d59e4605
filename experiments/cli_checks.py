"""Checks of the ``delan`` arguments, shared by every command (one place; the commands call these).

Each check runs before any work or write and raises a :class:`~sim.errors.DelanError` that names the
option, so the CLI prints one line and exits 2: ranges and finiteness (:func:`check_int`,
:func:`check_float`, :func:`check_seed`), sizes with a stated upper bound that ``--force`` passes
(:data:`LIMITS`), output files and run folders (:func:`check_output_file`, :func:`check_run_folder`,
:func:`check_no_partial`), and the free space an output will need (:func:`require_free_space`).
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator
from pathlib import Path

from sim.errors import ArgumentError, LimitExceededError, RunExistsError, RunLockedError
from sim.outputs import PartialFile, RunLock, partial_path, require_free_space
from sim.outputs import check_output_dir as _check_dir
from sim.outputs import check_output_file as _check_file

__all__ = [
    "LIMITS",
    "MAX_SEED",
    "check_float",
    "check_int",
    "check_output_dir",
    "check_no_partial",
    "check_not_same_file",
    "check_output_file",
    "check_run_folder",
    "check_seed",
    "check_system",
    "locked_run_folder",
    "recording_bytes",
    "require_free_space",
]

MAX_SEED = 2**32 - 1  # seeds are 0..MAX_SEED, as learners.training.MAX_SEED (not imported here: torch)

#: size option -> (upper bound, unit): past it a command refuses unless ``--force`` is given
LIMITS: dict[str, tuple[float, str]] = {
    "samples": (1_000_000, "samples"),  # a uniform set: ~0.4 GB at 4 DoF
    "trajectories": (1_000, "trajectories"),  # release / torque-profile sets
    "rate": (2_000.0, "Hz"),  # re-derived character set: ~2 M samples at 2 kHz
    "seeds": (4_096, "seeds"),  # trained stacked in one model
    "epochs": (100_000, "epochs"),
    "width": (4_096, "units"),
    "depth": (16, "layers"),
    "history": (1_000, "pairs"),  # L-BFGS memory: seeds x 2 history x parameters float64 values
    "duration": (600.0, "s"),  # an HIL recording: ~0.2 GB at 2 DoF (see recording_bytes)
    "substeps": (100, "substeps"),
    "episodes": (16_384, "episodes"),  # a fleet: traces of ~0.8 GB at 2 DoF and 10 s
}
MAX_DELAY_TICKS = 500  # sensor / actuator delay, ticks (1 s)
# MCAP bytes per 2 ms tick, constant + per DoF: 800 at 2 DoF, ~1.3x the 626 measured for furuta
RECORDING_BYTES_PER_TICK = (400, 200)


def _limit(option: str, value: float, limit: str | None, force: bool) -> None:
    if limit is None:
        return
    bound, unit = LIMITS[limit]
    if value > bound and not force:
        raise LimitExceededError(
            f"{option} {value:g} is above the limit of {bound:g} {unit}; pass --force to run it anyway"
        )


def check_int(
    option: str,
    value: int | None,
    *,
    minimum: int | None = None,
    maximum: int | None = None,
    limit: str | None = None,
    force: bool = False,
) -> int | None:
    """``value`` (None passes) in ``[minimum, maximum]``, and at most ``LIMITS[limit]`` unless ``force``."""
    if value is None:
        return None
    if minimum is not None and value < minimum:
        raise ArgumentError(f"{option} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ArgumentError(f"{option} must be <= {maximum}, got {value}")
    _limit(option, value, limit, force)
    return value


def check_float(
    option: str,
    value: float | None,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    above: float | None = None,
    below: float | None = None,
    limit: str | None = None,
    force: bool = False,
) -> float | None:
    """A finite ``value`` (None passes) with ``minimum <= value <= maximum``, ``above < value < below``,
    and at most ``LIMITS[limit]`` unless ``force``."""
    if value is None:
        return None
    if not math.isfinite(value):
        raise ArgumentError(f"{option} must be a finite number, got {value}")
    for ok, text in (
        (minimum is None or value >= minimum, f">= {minimum:g}" if minimum is not None else ""),
        (maximum is None or value <= maximum, f"<= {maximum:g}" if maximum is not None else ""),
        (above is None or value > above, f"> {above:g}" if above is not None else ""),
        (below is None or value < below, f"< {below:g}" if below is not None else ""),
    ):
        if not ok:
            raise ArgumentError(f"{option} must be {text}, got {value:g}")
    _limit(option, value, limit, force)
    return value


def check_seed(option: str, value: int | None) -> int | None:
    """A seed in ``0..MAX_SEED`` (None passes)."""
    return check_int(option, value, minimum=0, maximum=MAX_SEED)


def check_system(option: str, value: str | None) -> str | None:
    """A system argument that names something (None passes): the name or path itself is checked by
    ``sim.load_system``."""
    if value is not None and not value.strip():
        raise ArgumentError(f"{option}: empty system name (pendulum2, cartpole, furuta, wam4, a robot file)")
    return value


def check_names(
    option: str, value: str | None, known: tuple[str, ...], default: tuple[str, ...] | None, what: str
):
    """The names of the comma-separated ``value`` (``default`` when the option is not given), each one
    of ``known``; raises ArgumentError naming the option, the unknown ``what`` (e.g. "system") names
    and the known ones."""
    if value is None:
        return default
    names = tuple(value.split(","))
    bad = [n for n in names if n not in known]
    if bad:
        unknown = ", ".join(map(repr, bad))
        raise ArgumentError(f"{option}: unknown {what}(s) {unknown}; known: {', '.join(known)}")
    return names


def check_output_file(option: str, path: str | os.PathLike | None, suffix: str | None = None) -> Path | None:
    """An output file that can be written (None passes): see :func:`sim.outputs.check_output_file`."""
    if path is None:
        return None
    return _check_file(path, what=option, suffix=suffix)


def check_output_dir(option: str, path: str | os.PathLike) -> Path:
    """An output folder that exists writable or can be created: see :func:`sim.outputs.check_output_dir`."""
    return _check_dir(path, what=option)


def check_not_same_file(in_option: str, in_path, out_option: str, out_path) -> None:
    """Refuse an output that would replace the command's own input."""
    if out_path is None or in_path is None:
        return
    a, b = Path(in_path), Path(out_path)
    same = a.exists() and b.exists() and os.path.samefile(a, b)
    if same or a.absolute() == b.absolute():
        raise ArgumentError(f"{out_option} {out_path} is the {in_option} file: it would be replaced")


def check_no_partial(option: str, path: str | os.PathLike | None) -> None:
    """Refuse to start a recording over the partial file ``<path>.tmp`` of an earlier run: a killed
    run's data are salvageable there (``delan hil salvage``), and a live one is still writing it."""
    if path is None:
        return
    tmp = partial_path(path)
    if not tmp.exists():
        return
    try:  # locked by a live writer?
        live = PartialFile.is_locked(tmp)
    except OSError:
        live = False
    if live:
        raise RunLockedError(f"{option} {path} is being written by another process ({tmp} is locked)")
    raise RunExistsError(
        f"{option} {path}: {tmp} holds the partial recording of an earlier run; salvage it "
        f"(delan hil salvage --in {tmp} --out ...) or delete it"
    )


def check_run_folder(
    option: str,
    path: str | os.PathLike,
    *,
    markers: tuple[str, ...],
    resume: bool = False,
    overwrite: bool = False,
    can_resume: bool = True,
) -> Path:
    """A run folder that can be written: refuses one that holds a run (any of ``markers``) unless
    ``resume`` or ``overwrite``, and ``resume`` of a folder without ``markers[0]``. ``can_resume``:
    whether the command has ``--resume`` (named in the message)."""
    p = check_output_dir(option, path)
    if resume and overwrite:
        raise ArgumentError("--resume continues a run and --overwrite replaces it: pass one of them")
    found = [m for m in markers if (p / m).exists()]
    if resume and not (p / markers[0]).exists():
        raise ArgumentError(f"--resume: {p} holds no {markers[0]} to resume")
    if found and not (resume or overwrite):
        hint = "pass --overwrite to replace it"
        if can_resume:
            hint = "pass --resume to continue it or --overwrite to replace it"
        raise RunExistsError(f"{option} {p} already holds a run ({', '.join(found)}); {hint}")
    return p


@contextlib.contextmanager
def locked_run_folder(
    option: str,
    path: str | os.PathLike,
    *,
    markers: tuple[str, ...],
    resume: bool = False,
    overwrite: bool = False,
    can_resume: bool = True,
) -> Iterator[Path]:
    """:func:`check_run_folder`, then hold the folder's :class:`~sim.outputs.RunLock` while the block
    writes it (checked again under the lock: no other writer can start in between). A second process
    gets :class:`~sim.errors.RunLockedError`. Yields the folder."""
    folder = dict(markers=markers, resume=resume, overwrite=overwrite, can_resume=can_resume)
    p = check_run_folder(option, path, **folder)
    with RunLock(p):
        check_run_folder(option, p, **folder)
        yield p


def recording_bytes(n_dof: int, duration_s: float) -> int:
    """Estimated size (bytes) of an emulator recording of ``duration_s`` at 500 Hz for ``n_dof`` joints."""
    per_tick = RECORDING_BYTES_PER_TICK[0] + RECORDING_BYTES_PER_TICK[1] * n_dof
    return int(per_tick * duration_s * 500)
