"""``delan hil fleet``: a campaign of randomised, fault-injected controller tests in one process.

Composes :mod:`hil_emulator.campaign` (the episodes' draws, hardware and plants),
:mod:`hil_emulator.fleet` (all episodes stepped together) and the single-episode emulator (failed
episodes and a few successes re-run alone and recorded to MCAP, which also checks that the re-run
follows the fleet's trajectory). Writes into ``out_dir``:

- ``episodes.csv``: one row per episode (seed, drawn parameters, faults, success, time to upright, peak
  arm angle, stop reason, final energy error, controller calls, deadline overruns);
- ``summary.json``: the success rate with its Wilson 95 % interval, overall, per quartile of each
  randomised parameter and with / without each fault; wall time and episodes per second;
- ``report.md`` and figures (success against each parameter, time-to-upright histogram, the worst
  episodes' traces);
- ``mcap/episode_<e>.mcap`` for the re-run episodes (replayable alone with ``delan hil replay``).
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
from hil_emulator.fleet import FleetHardware, run_fleet, swing_up_metrics
from hil_emulator.fleet_controllers import fleet_controller
from hil_emulator.hardware import default_hardware
from hil_emulator.loop import initial_state
from sim import load_system

MAX_RERUNS = 20  # failed episodes re-run alone and recorded (at most)
SUCCESS_RERUNS = 2  # successful ones
WORST_TRACES = 4  # episodes drawn in the traces figure
QUARTILES = 4


def _tracking(result, e: int, reference) -> dict:
    q, _, _ = result.trace(e)
    t = np.arange(q.shape[0]) * DT
    ref = reference.batch(t)[0]
    err = (q - ref)[t >= min(1.0, t[-1] / 2)]
    rms = float(np.sqrt((err**2).mean())) if err.size else math.nan
    return {"success": result.stop_reason[e] is None, "rms_error_rad": rms}


def _energy_error(system, plants, result) -> np.ndarray:
    """Final pendulum energy minus the upright energy (J), per episode, on its own plant."""
    out = np.full(result.episodes, math.nan)
    up = np.array([[0.0, math.pi]])
    for e, p in enumerate(plants):
        q, qd, _ = result.trace(e)
        t, v = p.energy(q[-1:], qd[-1:])
        _, v_up = p.energy(up, np.zeros((1, 2)))
        out[e] = float(t[0] + v[0] - v_up[0])
    return out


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


def _cells(campaign: Campaign, eps, ok: np.ndarray, labels: list[str]) -> dict:
    """Success per quartile of each randomised parameter and with / without each fault."""
    cells: dict = {}
    for name in campaign.randomize:
        x = np.array([ep.params[name] for ep in eps])
        edges = np.unique(np.quantile(x, np.linspace(0, 1, QUARTILES + 1)))
        bins = []
        for i in range(len(edges) - 1):
            sel = (x >= edges[i]) & ((x < edges[i + 1]) if i < len(edges) - 2 else (x <= edges[i + 1]))
            bins.append({"low": float(edges[i]), "high": float(edges[i + 1]), **_rate(ok[sel])})
        if len(edges) == 1:
            bins.append({"low": float(edges[0]), "high": float(edges[0]), **_rate(ok)})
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
    reruns: int = MAX_RERUNS,
    progress: bool = True,
) -> dict:
    """Run the campaign (module docstring) and return its summary."""
    from tqdm import tqdm

    system = load_system(system_name)
    campaign = load_campaign(randomize, faults, seed)
    try:
        nominal = default_hardware(system, seed=0, **campaign.hardware)
    except TypeError as exc:
        raise HilConfigError(f"hardware options: {exc}") from None
    ctl, model_meta = build_controller(system, controller_kind, model_spec, nominal, seed_index)
    t0 = time.perf_counter()
    eps = [episode(campaign, e) for e in range(episodes)]
    built = [episode_hardware(system, campaign, ep) for ep in eps]
    hws, plants = [b[0] for b in built], [b[1] for b in built]
    out_dir = Path(out_dir)  # created once everything is checked
    out_dir.mkdir(parents=True, exist_ok=True)
    fhw = FleetHardware.stack(hws, plants)
    q0 = _start(system, ctl, nominal)
    if q0 is None:
        q0 = initial_state(system.name, system.n_dof)[0]
    sched = schedule(campaign, eps, system.n_dof, len(fhw.joints))
    ticks = int(round(duration_s / DT))
    bar = tqdm(total=ticks, unit="tick", disable=not progress, desc=f"{episodes} episodes")
    last = [0]

    def tick(k: int) -> None:
        bar.update(k - last[0])
        last[0] = k
        bar.set_postfix(
            episodes_per_s=f"{episodes * k * DT / max(time.perf_counter() - t0, 1e-9) / duration_s:.1f}"
        )

    result = run_fleet(
        system.name, fhw, fleet_controller(ctl, episodes), duration_s, q0, faults=sched, progress=tick
    )
    bar.close()
    fleet_wall = time.perf_counter() - t0
    if controller_kind == "energy":
        metrics = swing_up_metrics(result)
        for m in metrics:
            m["success"] = m.pop("swing_up")
        energy_err = _energy_error(system, plants, result)
    else:
        ref = getattr(ctl, "reference", None)
        metrics = [
            _tracking(result, e, ref) if ref is not None else {"success": result.stop_reason[e] is None}
            for e in range(episodes)
        ]
        energy_err = np.full(episodes, math.nan)
    labels = sched.labels()
    rows = _rows(campaign, eps, result, metrics, energy_err, labels)
    ok = np.array([r["success"] for r in rows])
    reran = _rerun(
        system,
        controller_kind,
        model_spec,
        seed_index,
        duration_s,
        eps,
        built,
        nominal,
        result,
        ok,
        reruns,
        out_dir,
    )
    summary = {
        "system": system.name,
        "controller": controller_kind,
        **model_meta,
        "episodes": episodes,
        "duration_s": duration_s,
        "seed": campaign.seed,
        "randomized": sorted(campaign.randomize),
        "faults": labels,
        "success": _rate(ok),
        "cells": _cells(campaign, eps, ok, labels),
        "fleet_wall_s": round(fleet_wall, 2),
        "episodes_per_s": round(episodes / fleet_wall, 2),
        "real_time_factor": round(episodes * duration_s / fleet_wall, 1),
        "reruns": reran,
    }
    _write(out_dir, rows, summary)
    from experiments.fleet_report import write_report

    write_report(out_dir, summary, rows, result, eps, WORST_TRACES)
    return summary


def _rerun(
    system, kind, model_spec, seed_index, duration_s, eps, built, nominal, result, ok, limit, out_dir
) -> list[dict]:
    """Failed episodes (at most ``limit``) and SUCCESS_RERUNS successes without faults, re-run alone
    and recorded; each with the largest |q| difference to the fleet's trace (the equivalence)."""
    failed = [e for e in range(len(eps)) if not ok[e] and not eps[e].faults][:limit]
    good = [e for e in range(len(eps)) if ok[e] and not eps[e].faults][:SUCCESS_RERUNS]
    out = []
    (out_dir / "mcap").mkdir(exist_ok=True)
    for e in failed + good:
        hw, plant = built[e]
        path = out_dir / "mcap" / f"episode_{e}.mcap"
        res, _ = record(
            system,
            kind,
            model_spec,
            duration_s,
            path,
            hardware=hw,
            plant_model=plant,
            seed=eps[e].seed,
            seed_index=seed_index,
            nominal=nominal,
        )
        q_f, _, _ = result.trace(e)
        same_len = res.q.shape == q_f.shape
        diff = float(np.abs(res.q - q_f).max()) if same_len else math.inf
        out.append({"episode": e, "mcap": str(path), "success": bool(ok[e]), "max_abs_q_diff": diff})
    return out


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
