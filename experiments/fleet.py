"""``delan hil fleet``: a campaign of randomised, fault-injected controller tests in one process.

Composes :mod:`hil_emulator.campaign` (the episodes' draws, hardware and plants),
:mod:`hil_emulator.fleet` (all episodes stepped together, split over worker processes) and the
single-episode emulator (failed episodes and a few successes re-run alone and recorded to MCAP, which
also checks that the re-run follows the fleet's trajectory). Writes into ``out_dir``:

- ``episodes.csv``: one row per episode (seed, drawn parameters, faults, success, time to upright, peak
  arm angle, stop reason, final energy error, controller calls, deadline overruns);
- ``summary.json``: the success rate with its Wilson 95 % interval, overall, per value or quartile of each
  randomised parameter and with / without each fault; wall time and episodes per second;
- ``report.md`` and figures (success against each parameter, time-to-upright histogram, the worst
  episodes' traces);
- ``mcap/episode_<e>.mcap``: every failed episode and SUCCESS_RERUNS successes re-run alone, faults
  included (replayable alone with ``delan hil replay``).
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

import numpy as np

from hil_emulator.blocks import DT
from hil_emulator.campaign import Campaign, episode, episode_hardware, load_campaign, schedule, wilson
from hil_emulator.emulator import _start, build_controller, record
from hil_emulator.errors import HilConfigError
from hil_emulator.fleet import FleetHardware, FleetResult, run_fleet, swing_up_metrics
from hil_emulator.fleet_controllers import fleet_controller
from hil_emulator.hardware import default_hardware
from hil_emulator.loop import initial_state
from hil_emulator.models import checkpoint_seeds
from sim import load_system
from sim.rigid_body import energy

SUCCESS_RERUNS = 2  # successful ones
WORST_TRACES = 4  # episodes drawn in the traces figure
SEQUENTIAL_SAMPLE = 3  # episodes timed alone (single-episode emulator, no recording) for the comparison
QUARTILES = 4
DISCRETE_CELLS = 8  # a parameter with at most this many distinct values gets a cell per value


def _tracking(result, e: int, reference) -> dict:
    q, _, _ = result.trace(e)
    t = np.arange(q.shape[0]) * DT
    ref = reference.batch(t)[0]
    err = (q - ref)[t >= min(1.0, t[-1] / 2)]
    rms = float(np.sqrt((err**2).mean())) if err.size else math.nan
    return {"success": result.stop_reason[e] is None, "rms_error_rad": rms}


def _energy_error(system, plants, result) -> np.ndarray:
    """Final pendulum energy minus the upright energy (J), per episode, on its own plant (rigid-body
    models of one tree: one batched evaluation of every episode's final and upright state)."""
    tree = plants[0].tree
    if any(p.tree is not tree for p in plants):
        raise HilConfigError("the fleet's plants must share one kinematic tree")
    last = [result.trace(e) for e in range(result.episodes)]
    q = np.array([x[0][-1] for x in last] + [[0.0, math.pi]] * len(plants))
    qd = np.array([x[1][-1] for x in last] + [[0.0, 0.0]] * len(plants))
    theta = np.stack([p.theta for p in plants] * 2)
    t, v = energy(tree, theta, q, qd)
    e = len(plants)
    return t[:e] + v[:e] - v[e:]


def _rows(campaign: Campaign, eps, result, metrics, energy_err, labels) -> list[dict]:
    rows = []
    for e, ep in enumerate(eps):
        row = {"episode": e, "seed": ep.seed, **{k: ep.params[k] for k in campaign.randomize}}
        row["faults"] = ";".join(f"{labels[i]}@{s:.3f}s" for i, s in ep.faults)
        row.update(metrics[e])
        row["stop_reason"] = result.stop_reason[e] or ""
        row["energy_error_J"] = None if not math.isfinite(energy_err[e]) else float(energy_err[e])
        row["controller_calls"] = int(result.controller_calls[e])
        row["deadline_overruns"] = int(result.overruns[e])
        rows.append(row)
    return rows


def _rate(ok: np.ndarray) -> dict:
    k, n = int(ok.sum()), int(ok.size)
    lo, hi = wilson(k, n)
    return {"episodes": n, "successes": k, "rate": k / n if n else None, "wilson95": [lo, hi]}


def _cells(campaign: Campaign, eps, ok: np.ndarray, labels: list[str], groups=None) -> dict:
    """Success per cell of each randomised parameter (one per value of a parameter with at most
    DISCRETE_CELLS values, e.g. delays; else its quartiles), of each of ``groups`` (name -> a value
    per episode, e.g. the model seed) and with / without each fault."""
    cells: dict = {}
    values_of = {name: [ep.params[name] for ep in eps] for name in campaign.randomize}
    for name, x in {**values_of, **(groups or {})}.items():
        x = np.asarray(x, dtype=np.float64)
        values = np.unique(x)
        bins = []
        if len(values) <= DISCRETE_CELLS:
            for v in values:
                bins.append({"low": float(v), "high": float(v), **_rate(ok[x == v])})
        else:
            edges = np.quantile(x, np.linspace(0, 1, QUARTILES + 1))
            for i in range(QUARTILES):
                last = i == QUARTILES - 1
                sel = (x >= edges[i]) & ((x <= edges[i + 1]) if last else (x < edges[i + 1]))
                bins.append({"low": float(edges[i]), "high": float(edges[i + 1]), **_rate(ok[sel])})
        cells[name] = bins
    for i, label in enumerate(labels):
        has = np.array([any(fi == i for fi, _ in ep.faults) for ep in eps])
        cells[f"fault: {label}"] = {"with": _rate(ok[has]), "without": _rate(ok[~has])}
    return cells


def run_campaign(
    system_name: str,
    controller_kind: str,
    model_spec: str,
    episodes: int,
    duration_s: float,
    out_dir: Path,
    *,
    randomize: Path | None = None,
    faults: Path | None = None,
    seed: int | None = None,
    seed_index: int | None = None,
    reruns: int | None = None,
    progress: bool = True,
    workers: int = 2,
    plant: str = "rigid",
    ensemble: bool = False,
) -> dict:
    """Run the campaign (module docstring) and return its summary. ``workers``: processes the
    episodes are split over (contiguous parts, this process runs the first with the progress bar;
    episodes are independent, so the split changes no number); ``plant``: "rigid" (the float64 tree
    kernels, batched) or "newton" (:mod:`hil_emulator.fleet_newton`); ``ensemble``: episode e runs
    seed e mod S of the checkpoint ``model_spec`` (S seeds; the summary gives each seed's success),
    else every episode seed ``seed_index``."""
    from tqdm import tqdm

    system = load_system(system_name)
    campaign = load_campaign(randomize, faults, seed)
    try:
        nominal = default_hardware(system, seed=0, **campaign.hardware)
    except TypeError as exc:
        raise HilConfigError(f"hardware options: {exc}") from None
    n_seeds = checkpoint_seeds(model_spec) if ensemble else None
    if ensemble and seed_index is not None:
        raise HilConfigError("an ensemble campaign runs every seed of the checkpoint: give no seed index")
    seed_of = [e % n_seeds if n_seeds else seed_index for e in range(episodes)]
    ctl, model_meta = build_controller(system, controller_kind, model_spec, nominal, seed_of[0])
    if ensemble:
        model_meta = {**model_meta, "model_seed_index": "e mod S", "model_seeds": str(n_seeds)}
    out_dir = Path(out_dir)  # created once everything is checked
    out_dir.mkdir(parents=True, exist_ok=True)
    ticks = int(round(duration_s / DT))
    plan = _assign(seed_of, max(1, min(workers, episodes)))
    mine = plan[0]  # this process's jobs; the bar follows them (the workers run alike)
    bar = tqdm(total=ticks * len(mine), unit="tick", disable=not progress, desc=f"{episodes} episodes")
    done = [0, 0]  # ticks of finished jobs, ticks shown
    t0 = time.perf_counter()

    def tick(k: int) -> None:
        shown = done[0] + k
        bar.update(shown - done[1])
        done[1] = shown
        rate = episodes * shown / len(mine) * DT / max(time.perf_counter() - t0, 1e-9) / duration_s
        bar.set_postfix(episodes_per_s=f"{rate:.1f}")

    job = (system_name, campaign, controller_kind, model_spec, duration_s, plant)
    with _pool(len(plan) - 1) as pool:  # the workers start first: their imports overlap this part
        futs = [pool.submit(_part, *job, jobs) for jobs in plan[1:]]
        eps = [episode(campaign, e) for e in range(episodes)]
        built = {e: episode_hardware(system, campaign, eps[e]) for _, idx in mine for e in idx}
        parts = []
        for seed, idx in mine:
            c = ctl
            if seed != seed_of[0]:
                c, _ = build_controller(system, controller_kind, model_spec, nominal, seed)
            jobs_eps, jobs_built = [eps[e] for e in idx], [built[e] for e in idx]
            res = _run_part(system, c, nominal, campaign, jobs_eps, duration_s, plant, tick, jobs_built)
            parts.append((idx, res))
            done[0] += ticks
        result = FleetResult.merge([*parts, *(p for f in futs for p in f.result())])
    bar.close()
    fleet_wall = time.perf_counter() - t0
    built = [built.get(e) or episode_hardware(system, campaign, eps[e]) for e in range(episodes)]
    metrics, energy_err = _metrics(system, controller_kind, ctl, result, [b[1] for b in built])
    labels = [fs.fault.label for fs in campaign.faults]
    rows = _rows(campaign, eps, result, metrics, energy_err, labels)
    if ensemble:
        for r in rows:
            r["model_seed_index"] = seed_of[r["episode"]]
    ok = np.array([r["success"] for r in rows])
    reran = _rerun(
        system_name, campaign, controller_kind, model_spec, seed_of, duration_s, result, ok, reruns,
        out_dir, workers,
    )  # fmt: skip
    sequential = _sequential_s(system, ctl, built[:SEQUENTIAL_SAMPLE], nominal, duration_s) * episodes
    summary = {
        "system": system.name,
        "controller": controller_kind,
        **model_meta,
        "episodes": episodes,
        "duration_s": duration_s,
        "plant": plant,
        "seed": campaign.seed,
        "randomized": sorted(campaign.randomize),
        "faults": labels,
        "success": _rate(ok),
        "cells": _cells(campaign, eps, ok, labels, {"model seed": seed_of} if ensemble else {}),
        "fleet_wall_s": round(fleet_wall, 2),
        "episodes_per_s": round(episodes / fleet_wall, 2),
        "real_time_factor": round(episodes * duration_s / fleet_wall, 1),
        "sequential_estimate_s": round(sequential, 1),
        "speedup_vs_sequential": round(sequential / fleet_wall, 2),
        "reruns": reran,
    }
    _write(out_dir, rows, summary)
    from experiments.fleet_report import write_report

    write_report(out_dir, summary, rows, result, eps, WORST_TRACES)
    return summary


def _metrics(system, kind: str, ctl, result: FleetResult, plants) -> tuple[list[dict], np.ndarray]:
    """Per episode its success and measures (a swing-up's or a tracker's), and the final energy error
    (J; NaN for a tracker)."""
    if kind == "energy":
        metrics = swing_up_metrics(result)
        for m in metrics:
            m["success"] = m.pop("swing_up")
        return metrics, _energy_error(system, plants, result)
    ref = getattr(ctl, "reference", None)
    metrics = [
        _tracking(result, e, ref) if ref is not None else {"success": result.stop_reason[e] is None}
        for e in range(result.episodes)
    ]
    return metrics, np.full(result.episodes, math.nan)


def _run_part(
    system, ctl, nominal, campaign: Campaign, eps, duration_s: float, plant: str, progress=None, built=None
) -> FleetResult:
    """One fleet of the episodes ``eps`` (the campaign's draws; ``built``: their hardware and plants
    if made already) under the controller ``ctl``."""
    built = built or [episode_hardware(system, campaign, ep) for ep in eps]
    fhw = FleetHardware.stack([b[0] for b in built], [b[1] for b in built])
    q0 = _start(system, ctl, nominal)
    if q0 is None:
        q0 = initial_state(system.name, system.n_dof)[0]
    sched = schedule(campaign, eps, system.n_dof, len(fhw.joints))
    fleet = fleet_controller(ctl, len(eps))
    worlds = None
    if plant == "newton":
        from hil_emulator.fleet_newton import NewtonFleetPlant

        worlds = NewtonFleetPlant(fhw, system, q0, np.zeros(system.n_dof))
    return run_fleet(system.name, fhw, fleet, duration_s, q0, faults=sched, progress=progress, plant=worlds)


def _part(
    system_name, campaign, kind, model_spec, duration_s, plant, jobs
) -> list[tuple[list[int], FleetResult]]:
    """A worker process's share of the campaign: ``jobs`` [(model seed index, episode indices)], one
    fleet each."""
    from experiments.cli import configure_process

    configure_process()
    system = load_system(system_name)
    nominal = default_hardware(system, seed=0, **campaign.hardware)
    out = []
    for seed, idx in jobs:
        ctl, _ = build_controller(system, kind, model_spec, nominal, seed)
        eps = [episode(campaign, e) for e in idx]
        out.append((idx, _run_part(system, ctl, nominal, campaign, eps, duration_s, plant)))
    return out


def _assign(seed_of: list, processes: int) -> list[list[tuple[int | None, list[int]]]]:
    """Per process its jobs [(seed index, episodes)]: one model seed for all (contiguous parts), or
    the seeds' groups of episodes dealt out round-robin (their episodes split where there are fewer
    seeds than processes)."""
    seeds = sorted(set(seed_of), key=lambda s: -1 if s is None else s)
    groups = [(s, [e for e, x in enumerate(seed_of) if x == s]) for s in seeds]
    if len(groups) < processes:  # split each group to keep every process busy
        per = -(-processes // len(groups))
        groups = [
            (s, [int(e) for e in part]) for s, idx in groups for part in np.array_split(idx, per) if len(part)
        ]
    plan: list[list] = [[] for _ in range(min(processes, len(groups)))]
    for i, g in enumerate(groups):
        plan[i % len(plan)].append(g)
    return plan


def _sequential_s(system, ctl, built, nominal, duration_s: float) -> float:
    """Mean wall time (s) of one episode run alone by the single-episode emulator (no recording)."""
    from hil_emulator.loop import run_episode

    q0 = _start(system, ctl, nominal)
    walls = []
    for hw, plant in built:
        t = time.perf_counter()
        run_episode(system, ctl, hw, duration_s, plant_model=plant, q0=q0)
        walls.append(time.perf_counter() - t)
    return float(np.mean(walls))


def _pool(workers: int):
    """A spawn-context process pool of ``workers`` (a no-op context for none)."""
    import contextlib
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    if workers <= 0:
        return contextlib.nullcontext(None)
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))


def _rerun(
    system_name, campaign, kind, model_spec, seed_of, duration_s, result, ok, limit, out_dir, workers
) -> list[dict]:
    """Failed episodes (the first ``limit``; None: all) and SUCCESS_RERUNS successes re-run alone by
    the single-episode emulator (their hardware, plant and faults) and recorded, in ``workers``
    processes; each with the largest |q| difference to the fleet's trace (the equivalence)."""
    failed = [e for e in range(len(ok)) if not ok[e]][:limit]
    good = [e for e in range(len(ok)) if ok[e]][:SUCCESS_RERUNS]
    (out_dir / "mcap").mkdir(exist_ok=True)
    jobs = {e: str(out_dir / "mcap" / f"episode_{e}.mcap") for e in failed + good}
    args = (system_name, campaign, kind, model_spec)
    with _pool(0 if workers <= 1 else min(workers, len(jobs))) as pool:  # one: in this process
        if pool is None:
            qs = {e: _rerun_job(*args, seed_of[e], duration_s, e, path) for e, path in jobs.items()}
        else:
            futs = {
                e: pool.submit(_rerun_job, *args, seed_of[e], duration_s, e, path) for e, path in jobs.items()
            }
            qs = {e: f.result() for e, f in futs.items()}
    out = []
    for e, path in jobs.items():
        q_f, _, _ = result.trace(e)
        diff = float(np.abs(qs[e] - q_f).max()) if qs[e].shape == q_f.shape else math.inf
        out.append({"episode": e, "mcap": path, "success": bool(ok[e]), "max_abs_q_diff": diff})
    return out


def _rerun_job(system_name, campaign, kind, model_spec, seed_index, duration_s, e, path) -> np.ndarray:
    """Episode e of the campaign alone, recorded to ``path``; its plant trace ``q``."""
    from experiments.cli import configure_process

    configure_process()
    system = load_system(system_name)
    ep = episode(campaign, e)
    hw, plant = episode_hardware(system, campaign, ep)
    nominal = default_hardware(system, seed=0, **campaign.hardware)
    faults = schedule(campaign, [ep], system.n_dof, len(hw.actuator.joints))
    res, _ = record(
        system, kind, model_spec, duration_s, path, hardware=hw, plant_model=plant, seed=ep.seed,
        seed_index=seed_index, nominal=nominal, faults=faults,
    )  # fmt: skip
    return res.q


def _write(out_dir: Path, rows: list[dict], summary: dict) -> None:
    keys = list(rows[0]) if rows else []
    with open(out_dir / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)

    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list | tuple):
            return [clean(v) for v in x]
        return x

    (out_dir / "summary.json").write_text(json.dumps(clean(summary), indent=2))
