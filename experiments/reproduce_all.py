"""`delan reproduce all`: every experiment of the paper into one report folder.

Each experiment is a module with ``run(out_dir, quick=..., progress=..., report=...) -> metrics``
writing its own run folder (``metrics.json``, ``report.md``, PNG figures) and reporting its progress
through ``report(done, total, what)`` (:mod:`experiments.progress`). ``run_all`` runs them into
``OUT/<experiment>/`` -- in this process (``engine="local"``) or as parallel Ray tasks
(``engine="ray"``, one experiment per worker) -- then writes ``OUT/metrics.json`` (each experiment's
metrics under its name) and ``OUT/report.md`` (each experiment's report, in order, with links to its
figures). An experiment whose run folder already holds a valid ``metrics.json`` from an earlier,
identical call is not run again.

The driver shows one progress bar per experiment (step, percentage, elapsed and estimated time
left) with either engine. A Ray worker writes its progress to ``OUT/<experiment>/progress.json``,
which the driver polls, and its output (Python, Warp, Newton) to ``OUT/<experiment>/worker.log``,
which the driver names when the experiment starts.
"""

from __future__ import annotations

import importlib
import json
import time
from pathlib import Path

from experiments.progress import BarSink, FileSink, progress_bar, read_progress
from sim.errors import DelanError
from sim.outputs import write_text_atomic

EXPERIMENTS: dict[str, str] = {
    "model-prediction": "experiments.model_prediction",
    "inverse-dynamics-control": "experiments.inverse_dynamics_control",
    "energy-control": "experiments.energy_control",
}
# modules whose run() trains in several processes, and its keyword for their count, which is given the
# run's worker count (the model prediction's ~1200 core-seconds of quick training would otherwise run on
# one core, the other idle once the control experiments end)
PROCESS_OPTION: dict[str, str] = {"experiments.model_prediction": "workers"}
POLL_S = 1.0  # s between the driver's looks at the workers' progress files
PROGRESS_FILE = "progress.json"
WORKER_LOG = "worker.log"


class ExperimentError(DelanError):
    """An experiment of `reproduce all` failed (the message names it and the cause)."""


def _done(folder: Path, quick: bool) -> bool:
    stamp = folder / "done.json"
    try:
        info = json.loads(stamp.read_text())
        json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and info.get("quick") == quick


def run_experiment(name: str, module: str, out: str, quick: bool, report=None, options=None) -> dict:
    """Run experiment ``name`` (``module.run``, given ``options`` as keywords) into ``out/name`` and
    stamp it done; returns its metrics. ``report`` (default: ``out/name/progress.json``) receives its
    progress."""
    folder = Path(out) / name
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    report = report or FileSink(folder / PROGRESS_FILE)
    run = importlib.import_module(module).run
    metrics = run(folder, quick=quick, progress=False, report=report, **(options or {}))
    wall = time.perf_counter() - t0
    write_text_atomic(folder / "done.json", json.dumps({"quick": quick, "wall_s": wall}))
    return metrics


def run_experiment_logged(name: str, module: str, out: str, quick: bool, options=None) -> dict:
    """:func:`run_experiment` with this process's output in ``out/name/worker.log`` (Ray workers)."""
    from experiments.cli import configure_process
    from experiments.ray_engine import task_log

    configure_process()  # a Ray worker is a process of its own
    with task_log(Path(out) / name / WORKER_LOG):
        return run_experiment(name, module, out, quick, options=options)


def run_all(
    out: str | Path,
    quick: bool = True,
    engine: str = "local",
    workers: int = 2,
    address: str | None = None,
    log=print,
    overwrite: bool = False,
    experiments: dict[str, str] | None = None,
) -> dict:
    """Run every experiment into ``out/<name>`` (those already done there are skipped
    unless ``overwrite``) and write the combined report; returns the combined metrics.
    ``experiments``: name -> module with ``run(folder, quick, progress, report)`` (default
    :data:`EXPERIMENTS`, the paper's). ``workers``: Ray's workers for a local instance, and the
    processes of the experiments that train in several (:data:`PROCESS_OPTION`).

    Raises:
        ExperimentError: an unknown engine, or an experiment failed (the others still ran).
    """
    if engine not in ("local", "ray"):
        raise ExperimentError(f"unknown engine {engine!r}; use 'local' or 'ray'")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    experiments = EXPERIMENTS if experiments is None else experiments
    names = list(experiments)
    todo = [n for n in names if overwrite or not _done(out / n, quick)]
    for name in sorted(set(names) - set(todo)):
        log(f"{name}: already done in {out / name}")
    options = {n: {PROCESS_OPTION[experiments[n]]: workers} for n in todo if experiments[n] in PROCESS_OPTION}
    if engine == "local":
        errors = _run_local({n: experiments[n] for n in todo}, out, quick, log, options)
    else:
        errors = _run_ray({n: experiments[n] for n in todo}, out, quick, workers, address, log, options)
    summary = write_summary(out, names, quick)
    if errors:
        raise ExperimentError("; ".join(f"{n} failed: {e}" for n, e in errors.items()))
    return summary


def _run_local(todo: dict[str, str], out: Path, quick: bool, log, options: dict) -> dict[str, str]:
    errors: dict[str, str] = {}
    for i, name in enumerate(todo):
        log(f"{name}: running ({'quick' if quick else 'full'}) in this process")
        with progress_bar(name, total=1.0, position=0) as bar:
            try:
                run_experiment(name, todo[name], str(out), quick, BarSink(bar), options.get(name))
            except DelanError as exc:  # a user-facing failure: report it, run the other experiments
                errors[name] = f"{type(exc).__name__}: {exc}"
        log(f"{name}: {'failed' if name in errors else 'done'} ({i + 1}/{len(todo)})")
    return errors


def _worker_failure(exc: BaseException, log_path: Path) -> str:
    """One line naming a Ray task's failure (the worker's own exception where Ray gives it); the
    whole remote traceback is appended to the worker's log."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as f:
        f.write(f"\n--- the task failed (as the driver saw it) ---\n{exc}\n")
    from experiments.ray_engine import task_failure

    return f"{task_failure(exc)} (log: {log_path})"


def _run_ray(
    todo: dict[str, str], out: Path, quick: bool, workers: int, address: str | None, log, options: dict
) -> dict:
    from experiments.ray_engine import start_ray

    ray = start_ray(workers, address)
    remote = ray.remote(num_cpus=1, max_retries=1)(run_experiment_logged)
    for name in todo:  # a stale progress file from an earlier run would show as this run's progress
        (out / name / PROGRESS_FILE).unlink(missing_ok=True)
        log(f"{name}: submitted to Ray; its output goes to {out / name / WORKER_LOG}")
    refs = {
        remote.remote(name, module, str(out.resolve()), quick, options.get(name)): name
        for name, module in todo.items()
    }
    bars = {name: progress_bar(name, total=1.0, position=i) for i, name in enumerate(todo)}
    errors: dict[str, str] = {}
    waiting = list(refs)
    try:
        while waiting:
            done, waiting = ray.wait(waiting, num_returns=len(waiting), timeout=POLL_S)
            for name, bar in bars.items():
                record = read_progress(out / name / PROGRESS_FILE)
                if record is not None:
                    BarSink(bar)(record["done"], record["total"], record["what"])
            for ref in done:
                name = refs[ref]
                try:
                    ray.get(ref)
                except Exception as exc:  # Ray wraps any worker error: reported per experiment, never dropped
                    errors[name] = _worker_failure(exc, out / name / WORKER_LOG)
                bars[name].set_postfix_str("failed" if name in errors else "done")
                bars[name].refresh()
    finally:
        for bar in bars.values():
            bar.close()
    for name in todo:
        log(f"{name}: {'failed: ' + errors[name] if name in errors else 'done'}")
    return errors


def write_summary(out: Path, names: list[str], quick: bool) -> dict:
    """Combine the experiments' metrics and reports into ``out/metrics.json`` and ``out/report.md``."""
    metrics, sections = {}, []
    for name in names:
        folder = out / name
        try:
            metrics[name] = json.loads((folder / "metrics.json").read_text())
        except (OSError, ValueError):
            metrics[name] = None
            sections.append(f"## {name}\n\nnot available (the experiment did not finish).\n")
            continue
        report = (folder / "report.md").read_text() if (folder / "report.md").exists() else ""
        # demote the experiment's headings one level and point its figure links into its folder
        body = "\n".join(("#" + line) if line.startswith("#") else line for line in report.splitlines())
        body = body.replace("](", f"]({name}/").replace(f"]({name}/http", "](http")
        figures = sorted(p.name for p in folder.glob("*.png") if f"{name}/{p.name}" not in body)
        links = "\n".join(f"![{f}]({name}/{f})" for f in figures)
        sections.append(f"## {name}\n\n{body}\n\n{links}\n")
    write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=1))
    head = f"# Reproduction of Lutter & Peters ({'quick' if quick else 'full'} presets)\n"
    write_text_atomic(out / "report.md", head + "\n" + "\n".join(sections))
    return metrics
