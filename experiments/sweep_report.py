"""Gather a sweep's task records into ``results.json``, ``report.md`` (mean ± std over seeds) and
``fig_sweep.png`` (the paper's bar layout: tau nMSE on a log axis and VPT per cell, error bars over seeds)."""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sim.outputs import save_figure_atomic, write_text_atomic

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def _per_seed_values(metric) -> list[float] | None:
    """Per-seed values of a metric stored as ``{"per_seed": [...]}``, a list, or a number."""
    if isinstance(metric, dict) and "per_seed" in metric:
        return [float(v) for v in metric["per_seed"]]
    if isinstance(metric, list) and all(isinstance(v, int | float) for v in metric):
        return [float(v) for v in metric]
    if isinstance(metric, int | float):
        return [float(metric)]
    return None


def _fmt(values: list[float]) -> str:
    a = np.asarray(values, dtype=float)
    finite = a[np.isfinite(a)]
    if finite.size == 0:
        return "n/a"
    mean, std = float(finite.mean()), float(finite.std())
    digits = 2 if abs(mean) >= 1e-2 and abs(mean) < 1e3 else None
    text = f"{mean:.{digits}f} ± {std:.{digits}f}" if digits else f"{mean:.2e} ± {std:.1e}"
    if finite.size < a.size:
        text += f" ({a.size - finite.size} non-finite)"
    return text


def group_key(record: dict) -> tuple:
    cfg = record["config"]
    hp = ", ".join(f"{k}={v}" for k, v in sorted(cfg.get("hparams", {}).items()))
    return (cfg["system"], cfg["dataset"], cfg["model"], hp)


def summarise(records: list[dict]) -> dict[tuple, dict[str, list[float]]]:
    """Per (system, dataset, model, hparams): each metric's per-seed values over all seed groups."""
    table: dict[tuple, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for record in records:
        for name, metric in record["metrics"].items():
            values = _per_seed_values(metric)
            if values is not None:
                table[group_key(record)][name].extend(values)
    return table


def write_report(out: Path, records: list[dict], failed: dict[str, str], title: str) -> tuple[Path, Path]:
    """Write ``out/results.json`` (the task records) and ``out/report.md``; return both paths."""
    out = Path(out)
    results = out / "results.json"
    write_text_atomic(results, json.dumps(sorted(records, key=lambda r: r["task_id"]), indent=1))
    table = summarise(records)
    metrics = sorted({m for per in table.values() for m in per})
    lines = [f"# Sweep {title}", "", f"{len(records)} tasks done, {len(failed)} failed.", ""]
    if table:
        lines.append("| system | data set | model | hyper-parameters | seeds | " + " | ".join(metrics) + " |")
        lines.append("|" + "---|" * (5 + len(metrics)))
        for key in sorted(table):
            per = table[key]
            n_seeds = max((len(v) for v in per.values()), default=0)
            cells = [_fmt(per[m]) if m in per else "—" for m in metrics]
            lines.append("| " + " | ".join([*key[:3], key[3] or "—", str(n_seeds), *cells]) + " |")
    if failed:
        lines += ["", "## Failed tasks", ""] + [f"- `{tid}`: {err}" for tid, err in sorted(failed.items())]
    fig = write_figure(out / "fig_sweep.png", table)
    if fig is not None:
        lines += ["", f"![{fig.name}]({fig.name})"]
    wall = [r.get("wall_s", math.nan) for r in records]
    if wall:
        lines += ["", f"Task wall time: total {np.nansum(wall):.1f} s, max {np.nanmax(wall):.1f} s."]
    report = out / "report.md"
    write_text_atomic(report, "\n".join(lines) + "\n")
    return results, report


FIGURE_METRICS = (("tau_nmse", "τ nMSE", True), ("vpt_s", "VPT [s]", False))
FIGURE_DPI = 90


def sweep_figure(table: dict) -> Figure | None:
    """Bars of tau nMSE (log) and VPT per (system, data set, model, hyper-parameters), mean ± std over
    the finite per-seed values (a NaN bar where a cell has none); None when no cell holds either metric."""
    keys = [k for k in sorted(table) if any(m in table[k] for m, _, _ in FIGURE_METRICS)]
    if not keys:
        return None
    from matplotlib.figure import Figure

    labels = [" / ".join(x for x in (k[2], k[3], k[1]) if x) for k in keys]  # model / hparams / data set
    fig = Figure(figsize=(5 + 0.5 * len(keys), 4))
    axes = fig.subplots(1, len(FIGURE_METRICS), squeeze=False)
    for ax, (metric, title, log) in zip(axes[0], FIGURE_METRICS, strict=True):
        stats = []
        for k in keys:
            a = np.asarray(table[k].get(metric, []), dtype=float)
            a = a[np.isfinite(a)]
            stats.append((a.mean(), a.std()) if a.size else (np.nan, 0.0))
        mean, std = (np.array(v) for v in zip(*stats, strict=True))
        ax.bar(range(len(keys)), mean, yerr=std, capsize=3, color="tab:blue", alpha=0.8)
        ax.set_xticks(range(len(keys)), labels, rotation=60, ha="right", fontsize=7)
        ax.set_title(title)
        if log and np.any(mean > 0):
            ax.set_yscale("log")
    fig.tight_layout()
    return fig


def write_figure(path: Path, table: dict) -> Path | None:
    """:func:`sweep_figure` saved as a PNG at :data:`FIGURE_DPI`; None (no file) when there is no figure."""
    fig = sweep_figure(table)
    if fig is None:
        return None
    save_figure_atomic(fig, path, FIGURE_DPI)
    return path
