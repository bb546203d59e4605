"""Progress of long work: the sinks, the step costs, the driver's bars off a terminal, and the local
reproduce driver showing an experiment's steps (experiments.progress, experiments.reproduce_all)."""

from __future__ import annotations

import textwrap

import pytest

from experiments import progress as P
from experiments import reproduce_all as R

BAR_REPORTS = 50  # reports well inside one off-TTY interval: the bar draws its first and last line only


def test_file_sink_keeps_the_last_report_and_leaves_no_temporary_file(tmp_path):
    path = tmp_path / "exp" / "progress.json"
    sink = P.FileSink(path)
    sink(1.0, 4.0, "collect")
    sink(2.5, 4.0, "train")
    record = P.read_progress(path)
    assert (record["done"], record["total"], record["what"]) == (2.5, 4.0, "train")
    assert sorted(p.name for p in path.parent.iterdir()) == ["progress.json"]


def test_progress_file_reports_steps_by_cost(tmp_path):
    path = tmp_path / "progress.json"
    steps = P.Steps(P.FileSink(path), {"collect": 1.0, "train": 3.0})
    assert P.read_progress(path) is None
    steps.start("collect")
    steps.finish("collect")
    steps.start("train")
    assert {k: P.read_progress(path)[k] for k in ("done", "total", "what")} == {
        "done": 1.0,
        "total": 4.0,
        "what": "train",
    }
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a progress record"):
        P.read_progress(path)


def test_a_bar_off_a_terminal_prints_at_most_a_line_per_interval(capsys):
    with P.progress_bar("exp", total=1.0) as bar:  # NON_TTY_INTERVAL_S = 30 s: no redraw in between
        sink = P.BarSink(bar)
        for k in range(BAR_REPORTS):
            sink(k + 1, BAR_REPORTS, f"step {k + 1}")
    lines = [line for line in capsys.readouterr().err.replace("\r", "\n").splitlines() if line.strip()]
    assert len(lines) == 2, lines
    assert lines[0].startswith("exp:   0%") and lines[-1].startswith("exp: 100%")
    assert f"step {BAR_REPORTS}" in lines[-1]


TINY_EXPERIMENT = """
    import json
    from experiments.progress import Steps

    def run(folder, quick, progress, report):
        steps = Steps(report, {"collect": 1.0, "fit": 2.0})
        for name in ("collect", "fit"):
            steps.start(name)
            steps.finish(name)
        (folder / "metrics.json").write_text(json.dumps({"quick": quick, "score": 0.5}))
        (folder / "report.md").write_text("# Tiny\\n\\nscore 0.5\\n")
        return {"score": 0.5}
"""


def test_local_reproduce_shows_the_experiments_bar_and_writes_the_report(tmp_path, monkeypatch, capsys):
    (tmp_path / "tiny_experiment.py").write_text(textwrap.dedent(TINY_EXPERIMENT))
    monkeypatch.syspath_prepend(str(tmp_path))
    tiny = {"tiny": "tiny_experiment"}
    lines = []
    metrics = R.run_all(tmp_path / "out", quick=True, engine="local", log=lines.append, experiments=tiny)
    assert metrics == {"tiny": {"quick": True, "score": 0.5}}
    assert lines == ["tiny: running (quick) in this process", "tiny: done (1/1)"]
    err = capsys.readouterr().err.replace("\r", "\n").splitlines()
    assert any(line.startswith("tiny: 100%") and "fit done" in line for line in err), err
    assert "## Tiny" in (tmp_path / "out" / "report.md").read_text()
    R.run_all(tmp_path / "out", quick=True, engine="local", log=lines.append, experiments=tiny)  # skipped
    assert lines[-1] == f"tiny: already done in {tmp_path / 'out' / 'tiny'}"


PARALLEL_EXPERIMENT = """
    import json

    def run(folder, quick, progress, report, processes=1):
        (folder / "metrics.json").write_text(json.dumps({"processes": processes}))
        return {"processes": processes}
"""


def test_reproduce_gives_an_experiment_that_trains_in_processes_the_run_s_workers(tmp_path, monkeypatch):
    """An experiment listed in PROCESS_OPTION gets the run's worker count under its keyword (the model
    prediction trains in that many processes); the others are called without it."""
    (tmp_path / "parallel_experiment.py").write_text(textwrap.dedent(PARALLEL_EXPERIMENT))
    (tmp_path / "tiny_experiment.py").write_text(textwrap.dedent(TINY_EXPERIMENT))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(R.PROCESS_OPTION, "parallel_experiment", "processes")
    both = {"par": "parallel_experiment", "tiny": "tiny_experiment"}
    metrics = R.run_all(tmp_path / "out", quick=True, engine="local", workers=3, log=print, experiments=both)
    assert metrics["par"] == {"processes": 3} and metrics["tiny"]["score"] == 0.5
    assert R.PROCESS_OPTION["experiments.model_prediction"] == "workers"
