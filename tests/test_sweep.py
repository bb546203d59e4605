"""Sweeps: local and Ray engines agree, a killed worker is retried, finished work is never redone."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from figure_checks import assert_png_shows, bars

from experiments import ray_engine
from experiments.sweep import SweepConfigError, expand_cells, load_sweep_config, read_result, run_sweep

ROOT = Path(__file__).resolve().parents[1]
FIGURE_RTOL = 1e-12  # a plotted bar vs the same statistic of the per-seed values in results.json

SYSID_SWEEP = """
[sweep]
name = "t"
seeds = [0, 1]
seed_groups = 2
[grid]
system = ["pendulum2"]
model = ["sysid"]
dataset = ["character"]
[fixed]
epochs = 1
"""

TRAIN_SWEEP = """
[sweep]
name = "t"
seeds = [0, 1]
retries = 2
[grid]
system = ["pendulum2"]
model = ["ffnn", "delan-structured"]
dataset = ["character"]
[grid.hparams]
width = [16]
[fixed]
epochs = EPOCHS
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(text)
    return path


def metrics_by_task(records):
    return {r["task_id"]: r["metrics"] for r in records}


def test_cells_cover_the_grid_and_seed_groups(tmp_path):
    cfg = load_sweep_config(write(tmp_path, TRAIN_SWEEP.replace("EPOCHS", "3")))
    cells = expand_cells(cfg)
    assert [c["model"] for c in cells] == ["ffnn", "delan-structured"]
    assert len({c["task_id"] for c in cells}) == 2
    cfg2 = load_sweep_config(write(tmp_path, SYSID_SWEEP))
    assert [c["seeds"] for c in expand_cells(cfg2)] == [[0, 1], [2, 3]]


def test_rerun_does_no_work_and_a_corrupt_result_is_recomputed(tmp_path):
    cfg = load_sweep_config(write(tmp_path, SYSID_SWEEP))
    first = run_sweep(cfg, tmp_path / "out")
    assert (first.ran, first.skipped, first.failed) == (2, 0, {})
    again = run_sweep(cfg, tmp_path / "out")
    assert (again.ran, again.skipped) == (0, 2)
    cell = expand_cells(cfg)[1]
    path = tmp_path / "out" / "tasks" / cell["task_id"] / "result.json"
    path.write_text(path.read_text().replace('"mean"', '"maen"', 1))
    assert read_result(tmp_path / "out", cell) is None
    repaired = run_sweep(cfg, tmp_path / "out")
    assert (repaired.ran, repaired.skipped) == (1, 1)
    assert metrics_by_task(repaired.records) == metrics_by_task(first.records)


def test_report_has_the_table_and_the_figure(tmp_path):
    from experiments.sweep_report import FIGURE_DPI, summarise, sweep_figure, write_report

    cfg = load_sweep_config(write(tmp_path, SYSID_SWEEP))
    outcome = run_sweep(cfg, tmp_path / "out")
    results, report = write_report(tmp_path / "out", outcome.records, outcome.failed, cfg.name)
    text = report.read_text()
    assert "| pendulum2 | character | sysid | — | 4 |" in text  # two seed groups of two seeds
    assert "![fig_sweep.png](fig_sweep.png)" in text
    records = json.loads(results.read_text())
    assert len(records) == 2
    fig = sweep_figure(summarise(records))
    for ax, metric, scale in zip(fig.axes, ("tau_nmse", "vpt_s"), ("log", "linear"), strict=True):
        per_seed = [v for r in records for v in r["metrics"][metric]["per_seed"]]
        mean, std = np.mean(per_seed), np.std(per_seed)
        heights, ends = bars(ax)
        assert heights == pytest.approx([mean], rel=FIGURE_RTOL), metric
        assert ends == [
            (pytest.approx(mean - std, rel=FIGURE_RTOL), pytest.approx(mean + std, rel=FIGURE_RTOL))
        ]
        assert [t.get_text() for t in ax.get_xticklabels()] == ["sysid / character"]
        assert ax.get_yscale() == scale
    assert_png_shows(tmp_path / "out" / "fig_sweep.png", fig, FIGURE_DPI)


def test_sweep_figure_plots_mean_and_std_of_the_finite_seeds_per_cell():
    from experiments.sweep_report import sweep_figure

    ffnn, sysid = ("pendulum2", "character", "ffnn", "width=16"), ("pendulum2", "character", "sysid", "")
    table = {sysid: {"tau_nmse": [1e-9, 3e-9]}, ffnn: {"tau_nmse": [1e-3, 3e-3, np.nan], "vpt_s": [1.0, 2.5]}}
    tau_ax, vpt_ax = sweep_figure(table).axes
    heights, ends = bars(tau_ax)
    assert heights == pytest.approx([2e-3, 2e-9], rel=FIGURE_RTOL)  # the NaN seed left out
    np.testing.assert_allclose(ends, [(1e-3, 3e-3), (1e-9, 3e-9)], rtol=FIGURE_RTOL)  # mean -+ std
    assert [t.get_text() for t in tau_ax.get_xticklabels()] == [
        "ffnn / width=16 / character",
        "sysid / character",
    ]
    heights, ends = bars(vpt_ax)
    assert heights[0] == pytest.approx(1.75, rel=FIGURE_RTOL) and np.isnan(heights[1])  # sysid: no VPT
    assert ends[0] == pytest.approx((1.0, 2.5), rel=FIGURE_RTOL)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "[sweep]\nname = 'x'\n[grid]\nsystem = ['pendulum2']\n",
            r"\[grid\] is missing \['model', 'dataset'\]",
        ),
        ("[grid\n", "invalid TOML"),
        (
            "[grid]\nsystem=['pendulum2']\nmodel=[]\ndataset=['character']\n",
            "'model' must be a non-empty list",
        ),
        (
            "[grid]\nsystem=['p']\nmodel=['m']\ndataset=['d']\nwidth=[1]\n",
            r"unknown \[grid\] keys \['width'\]",
        ),
    ],
)
def test_bad_config_is_named(tmp_path, text, message):
    with pytest.raises(SweepConfigError, match=message):
        load_sweep_config(write(tmp_path, text))


def test_unknown_engine_is_named(tmp_path):
    cfg = load_sweep_config(write(tmp_path, SYSID_SWEEP))
    with pytest.raises(SweepConfigError, match="unknown engine 'dask'"):
        run_sweep(cfg, tmp_path / "out", engine="dask")


@pytest.mark.slow
def test_ray_engine_gives_the_local_engines_numbers(tmp_path):
    cfg = load_sweep_config(write(tmp_path, TRAIN_SWEEP.replace("EPOCHS", "3")))
    local = run_sweep(cfg, tmp_path / "local")
    try:
        remote = run_sweep(cfg, tmp_path / "ray", engine="ray", workers=2)
    finally:
        ray_engine.shutdown()
    assert not local.failed and not remote.failed
    assert metrics_by_task(remote.records) == metrics_by_task(local.records)
    assert {r["pid"] for r in remote.records}.isdisjoint({os.getpid()})


@pytest.mark.slow
def test_killed_worker_is_retried_without_duplicates(tmp_path):
    config = write(tmp_path, TRAIN_SWEEP.replace("EPOCHS", "400"))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "experiments.cli", "sweep", str(config), "--engine", "ray", "--workers", "2",
           "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = None
    deadline = time.time() + 240
    while killed is None and time.time() < deadline and proc.poll() is None:
        for marker in out.glob("tasks/*/running.json"):
            if not (marker.parent / "result.json").exists():
                pid = json.loads(marker.read_text())["pid"]
                os.kill(pid, signal.SIGKILL)
                killed = (marker.parent.name, pid)
                break
        time.sleep(0.2)
    output, _ = proc.communicate(timeout=600)
    assert killed is not None, output
    assert proc.returncode == 0, output
    records = json.loads((out / "results.json").read_text())
    assert len(records) == 2 and len({r["task_id"] for r in records}) == 2
    retried = next(r for r in records if r["task_id"] == killed[0])
    assert retried["pid"] != killed[1]
