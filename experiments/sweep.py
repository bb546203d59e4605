"""Sweeps: systems × models × seed groups × hyper-parameters × data sets, run as independent tasks.

A sweep is described in TOML (see ``experiments/configs/sweep-quick.toml``)::

    [sweep]
    name = "quick"
    task = "train-eval"        # the task kind (see experiments.sweep_tasks.TASKS)
    seeds = [0, 1, 2]          # all seeds of a task train stacked, in one Warp/torch launch
    seed_groups = 1            # tasks per cell, each with its own block of seeds
    retries = 2                # re-runs of a task whose worker died (Ray engine)

    [grid]                     # every combination is a cell
    system = ["pendulum2"]
    model = ["delan-structured", "ffnn"]
    dataset = ["character"]
    [grid.hparams]             # swept hyper-parameters (each a list)
    width = [32, 64]

    [fixed]                    # passed to every task unchanged
    epochs = 20

Each task writes ``OUT/tasks/<task_id>/result.json`` atomically, holding its config, metrics and a
SHA-256 of its own content; a re-run verifies every result on disk, skips those that are valid and
recomputes missing or corrupt ones. Tasks are identified by a hash of their config, so a result can
never be counted twice. Engines: ``local`` (in-process, sequential) and ``ray`` (a local Ray
instance on loopback, or a running cluster given by ``--address``). The Ray engine submits the
longest tasks first (:func:`experiments.sweep_tasks.estimate_cost`), so unequal tasks do not leave
one worker idle at the end.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import tempfile
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from sim.errors import DelanError


class SweepConfigError(DelanError):
    """A sweep TOML that is missing, unparsable, or has wrong fields (the message names them)."""


class SweepTaskError(DelanError):
    """One or more tasks of a sweep failed (the message lists them and their errors)."""


@dataclass(frozen=True)
class SweepConfig:
    name: str
    task: str
    seeds: tuple[int, ...]
    seed_groups: int
    retries: int
    grid: dict[str, list]
    hparams: dict[str, list]
    fixed: dict = field(default_factory=dict)


_GRID_KEYS = ("system", "model", "dataset")
WORKER_LOG = "worker.log"  # a Ray task's output, beside its result.json


def load_sweep_config(path: str | Path) -> SweepConfig:
    """Parse and check a sweep TOML; raise :class:`SweepConfigError` naming the problem."""
    path = Path(path)
    if not path.is_file():
        raise SweepConfigError(f"{path}: sweep config not found")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SweepConfigError(f"{path}: invalid TOML ({exc})") from exc
    sweep, grid = raw.get("sweep", {}), dict(raw.get("grid", {}))
    hparams = grid.pop("hparams", {})
    missing = [k for k in _GRID_KEYS if k not in grid]
    if missing:
        raise SweepConfigError(f"{path}: [grid] is missing {missing}")
    unknown = sorted(set(grid) - set(_GRID_KEYS))
    if unknown:
        raise SweepConfigError(
            f"{path}: unknown [grid] keys {unknown} (swept hyper-parameters go in [grid.hparams])"
        )
    for key, values in {**grid, **hparams}.items():
        if not isinstance(values, list) or not values:
            raise SweepConfigError(f"{path}: grid entry {key!r} must be a non-empty list")
    seeds = sweep.get("seeds", [0])
    if not isinstance(seeds, list) or not all(isinstance(s, int) for s in seeds) or not seeds:
        raise SweepConfigError(f"{path}: [sweep] seeds must be a non-empty list of integers")
    return SweepConfig(
        name=str(sweep.get("name", path.stem)),
        task=str(sweep.get("task", "train-eval")),
        seeds=tuple(seeds),
        seed_groups=int(sweep.get("seed_groups", 1)),
        retries=int(sweep.get("retries", 2)),
        grid=grid,
        hparams=hparams,
        fixed=dict(raw.get("fixed", {})),
    )


def expand_cells(cfg: SweepConfig) -> list[dict]:
    """Every task of the sweep: one per grid combination and seed group, in a fixed order."""
    keys = list(_GRID_KEYS)
    hkeys = sorted(cfg.hparams)
    cells = []
    for combo in itertools.product(*(cfg.grid[k] for k in keys), *(cfg.hparams[k] for k in hkeys)):
        base = dict(zip(keys, combo[: len(keys)], strict=True))
        hp = dict(zip(hkeys, combo[len(keys) :], strict=True))
        for group in range(cfg.seed_groups):
            offset = group * len(cfg.seeds)
            seeds = [s + offset for s in cfg.seeds]
            cell = {"task": cfg.task, **base, "hparams": hp, "seeds": seeds, "fixed": cfg.fixed}
            cells.append({**cell, "task_id": task_id(cell)})
    return cells


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def task_id(cell: dict) -> str:
    """A stable id from the task's config (12 hex digits)."""
    body = {k: v for k, v in cell.items() if k != "task_id"}
    return hashlib.sha256(_canonical(body).encode()).hexdigest()[:12]


# ------------------------------------------------------------------ result store
def result_path(out: Path, cell: dict) -> Path:
    return out / "tasks" / cell["task_id"] / "result.json"


def write_result(out: Path, cell: dict, metrics: dict, wall_s: float) -> dict:
    """Write a task's record atomically (temp file + rename) and return it."""
    record = {
        "task_id": cell["task_id"],
        "config": {k: v for k, v in cell.items() if k != "task_id"},
        "metrics": metrics,
        "wall_s": wall_s,
        "pid": os.getpid(),
    }
    record["sha256"] = hashlib.sha256(_canonical(record).encode()).hexdigest()
    path = result_path(out, cell)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(record, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return record


def read_result(out: Path, cell: dict) -> dict | None:
    """The task's valid record, or None if it is missing, unreadable, corrupt or for another config
    (a file that is not JSON, not a JSON object, or has no digest counts as corrupt: it is recomputed)."""
    path = result_path(out, cell)
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or not isinstance(record.get("sha256"), str):
        return None
    digest = record.pop("sha256")
    if hashlib.sha256(_canonical(record).encode()).hexdigest() != digest:
        return None
    if record.get("task_id") != cell["task_id"] or task_id(record.get("config", {})) != cell["task_id"]:
        return None
    record["sha256"] = digest
    return record


# ------------------------------------------------------------------ engines
TaskFn = Callable[[dict, Path], dict]


def execute_task(cell: dict, out: str) -> dict:
    """Run one task and store its result (in this process: the local engine)."""
    from experiments.sweep_tasks import resolve_task

    out_path = Path(out)
    task_dir = result_path(out_path, cell).parent
    task_dir.mkdir(parents=True, exist_ok=True)
    (task_dir / "running.json").write_text(json.dumps({"pid": os.getpid(), "started": time.time()}))
    t0 = time.perf_counter()
    metrics = resolve_task(cell["task"])(cell, task_dir)
    return write_result(out_path, cell, metrics, time.perf_counter() - t0)


def execute_task_logged(cell: dict, out: str) -> dict:
    """:func:`execute_task` in a Ray worker, its output going to ``OUT/tasks/<task_id>/worker.log``."""
    from experiments.cli import configure_process
    from experiments.ray_engine import task_log

    configure_process()  # a Ray worker is a process of its own
    with task_log(result_path(Path(out), cell).parent / WORKER_LOG):
        return execute_task(cell, out)


@dataclass
class SweepOutcome:
    records: list[dict]
    skipped: int
    ran: int
    failed: dict[str, str]


def _progress(total: int, initial: int):
    from experiments.progress import progress_bar

    bar = progress_bar("tasks", total=total, unit="task")
    bar.update(initial)
    return bar


def _run_local(pending: list[dict], out: Path, bar) -> dict[str, str]:
    failed = {}
    for cell in pending:
        bar.set_postfix_str(f"running {cell['task_id']} {cell['model']}")
        try:
            execute_task(cell, str(out))
        except DelanError as exc:  # a task's user-facing error is reported, the sweep goes on
            failed[cell["task_id"]] = f"{type(exc).__name__}: {exc}"
        bar.update(1)
    return failed


def _run_ray(pending: list[dict], out: Path, bar, workers: int, address: str | None, retries: int):
    from experiments.ray_engine import start_ray, task_failure
    from experiments.sweep_tasks import estimate_cost

    ray = start_ray(workers, address)
    remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(execute_task_logged)
    bar.write(f"Ray: {workers} workers; each task's output goes to {out}/tasks/<task_id>/{WORKER_LOG}")
    # longest task first (LPT): the workers finish together instead of one waiting on a late long task
    order = sorted(pending, key=estimate_cost, reverse=True)
    refs = {remote.remote(cell, str(out.resolve())): cell for cell in order}
    failed = {}
    waiting = list(refs)
    while waiting:
        done, waiting = ray.wait(waiting, num_returns=1)
        for ref in done:
            try:
                ray.get(ref)
            except Exception as exc:  # task error, or worker died more than `retries` times: reported
                failed[refs[ref]["task_id"]] = task_failure(exc)
            bar.update(1)
            bar.set_postfix_str(f"running {min(len(waiting), workers)} failed {len(failed)}")
    return failed


def run_sweep(
    cfg: SweepConfig,
    out: str | Path,
    engine: str = "local",
    workers: int = 2,
    address: str | None = None,
) -> SweepOutcome:
    """Run every task of ``cfg`` not already done under ``out``; gather the results.

    Raises:
        SweepConfigError: an unknown engine.
    """
    if engine not in ("local", "ray"):
        raise SweepConfigError(f"unknown engine {engine!r}; use 'local' or 'ray'")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cells = expand_cells(cfg)
    done = {c["task_id"] for c in cells if read_result(out, c) is not None}
    pending = [c for c in cells if c["task_id"] not in done]
    with _progress(len(cells), len(done)) as bar:
        if not pending:
            failed = {}
        elif engine == "local":
            failed = _run_local(pending, out, bar)
        else:
            failed = _run_ray(pending, out, bar, workers, address, cfg.retries)
    records = []
    for cell in cells:
        record = read_result(out, cell)
        if record is None and cell["task_id"] not in failed:
            failed[cell["task_id"]] = "no valid result after the run"
        if record is not None:
            records.append(record)
    return SweepOutcome(records=records, skipped=len(done), ran=len(pending), failed=failed)
