"""`delan reproduce all`: every experiment of the paper into one report folder.

Each experiment is a module with ``run(out_dir, quick=..., progress=...) -> metrics`` writing its own
run folder (``metrics.json``, ``report.md``, PNG figures). ``run_all`` runs them into
``OUT/<experiment>/`` — in this process (``engine="local"``) or as parallel Ray tasks
(``engine="ray"``, one experiment per worker) — then writes ``OUT/metrics.json`` (each experiment's
metrics under its name) and ``OUT/report.md`` (each experiment's report, in order, with links to its
figures). An experiment whose run folder already holds a valid ``metrics.json`` from an earlier,
identical call is not run again.
"""

from __future__ import annotations

import importlib
import json
import time
from pathlib import Path

from sim.errors import DelanError

EXPERIMENTS: dict[str, str] = {
    "model-prediction": "experiments.model_prediction",
    "inverse-dynamics-control": "experiments.inverse_dynamics_control",
    "energy-control": "experiments.energy_control",
}


class ExperimentError(DelanError):
    """An experiment of `reproduce all` failed (the message names it and the cause)."""


def _done(folder: Path, quick: bool) -> bool:
    stamp = folder / "done.json"
    try:
        info = json.loads(stamp.read_text())
        json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return False
    return info.get("quick") == quick


def run_experiment(name: str, out: str, quick: bool) -> dict:
    """Run one experiment into ``out/name`` and stamp it done; returns its metrics."""
    folder = Path(out) / name
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    module = importlib.import_module(EXPERIMENTS[name])
    metrics = module.run(folder, quick=quick, progress=False)
    wall = time.perf_counter() - t0
    (folder / "done.json").write_text(json.dumps({"quick": quick, "wall_s": wall}))
    return metrics


def available() -> list[str]:
    """Experiments whose module is installed (all three once every issue has landed)."""
    names = []
    for name, module in EXPERIMENTS.items():
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            continue
        names.append(name)
    return names


def run_all(
    out: str | Path,
    quick: bool = True,
    engine: str = "local",
    workers: int = 2,
    address: str | None = None,
    log=print,
) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = available()
    todo = [n for n in names if not _done(out / n, quick)]
    for name in sorted(set(names) - set(todo)):
        log(f"{name}: already done in {out / name}")
    errors: dict[str, str] = {}
    if engine == "local":
        for name in todo:
            log(f"{name}: running ({'quick' if quick else 'full'})")
            try:
                run_experiment(name, str(out), quick)
            except Exception as exc:  # report every failing experiment, keep the others
                errors[name] = f"{type(exc).__name__}: {exc}"
    elif engine == "ray":
        errors = _run_ray(todo, out, quick, workers, address, log)
    else:
        raise ExperimentError(f"unknown engine {engine!r}; use 'local' or 'ray'")
    summary = write_summary(out, names, quick)
    if errors:
        raise ExperimentError("; ".join(f"{n} failed: {e}" for n, e in errors.items()))
    return summary


def _run_ray(todo: list[str], out: Path, quick: bool, workers: int, address: str | None, log) -> dict:
    from experiments.sweep import start_ray

    ray = start_ray(workers, address)
    remote = ray.remote(num_cpus=1, max_retries=1)(run_experiment)
    refs = {remote.remote(name, str(out.resolve()), quick): name for name in todo}
    errors = {}
    for ref, name in refs.items():
        try:
            ray.get(ref)
            log(f"{name}: done")
        except Exception as exc:
            errors[name] = f"{type(exc).__name__}: {str(exc).splitlines()[0]}"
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
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    head = f"# Reproduction of Lutter & Peters ({'quick' if quick else 'full'} presets)\n"
    (out / "report.md").write_text(head + "\n" + "\n".join(sections))
    return metrics
