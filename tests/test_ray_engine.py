"""The Ray engine's start-up: a private loopback instance with token authentication, as a new user's
machine meets it (a clean environment, a fresh HOME with no ~/.ray), and its worker-log capture."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from experiments.progress import read_progress
from experiments.ray_engine import private_instance_env, task_log

ROOT = Path(__file__).resolve().parents[1]
RAY_START_TIMEOUT_S = 180  # a cold Ray start on a loaded 2-core machine takes ~10-30 s


def _clean_env(home: Path, **extra: str) -> dict[str, str]:
    """What a new user's shell gives: PATH and a HOME of its own, nothing of Ray's."""
    return {"PATH": os.defpath, "HOME": str(home), "PYTHONPATH": str(ROOT), **extra}


def _python(code: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=RAY_START_TIMEOUT_S,
    )


def test_private_instance_starts_in_a_clean_environment_and_runs_a_task(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    proc = _python(
        """
        import os
        from experiments.ray_engine import start_ray
        ray = start_ray(2)
        square = ray.remote(lambda x: (x * x, os.getpid()))
        value, pid = ray.get(square.remote(7))
        print("RESULT", value, pid != os.getpid(), os.environ["RAY_AUTH_MODE"])
        ray.shutdown()
        """,
        _clean_env(home),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "RESULT 49 True token" in proc.stdout
    assert not (home / ".ray").exists()  # the private token lives in the environment, not in HOME


def test_ray_imported_before_configuration_is_a_named_error(tmp_path):
    proc = _python(
        """
        import ray
        from experiments.ray_engine import RayStartError, start_ray
        try:
            start_ray(1)
        except RayStartError as exc:
            print("REFUSED", exc)
        """,
        _clean_env(tmp_path),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "REFUSED Ray was imported before its private instance was configured" in proc.stdout


@pytest.mark.parametrize(
    ("environ", "keys"),
    [
        ({}, {"RAY_AUTH_MODE", "RAY_AUTH_TOKEN"}),
        ({"RAY_AUTH_MODE": "disabled"}, set()),
        ({"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": "/x"}, set()),
        ({"RAY_AUTH_TOKEN": "abc"}, {"RAY_AUTH_MODE"}),
    ],
)
def test_private_instance_env_keeps_the_users_choices(environ, keys):
    extra = private_instance_env(environ)
    assert set(extra) == keys
    if "RAY_AUTH_TOKEN" in extra:
        assert (
            len(extra["RAY_AUTH_TOKEN"]) == 64
            and extra["RAY_AUTH_TOKEN"] != private_instance_env({})["RAY_AUTH_TOKEN"]
        )


def test_task_log_captures_c_level_output_and_restores_the_terminal(tmp_path, capfd):
    log = tmp_path / "w" / "worker.log"
    with task_log(log):
        print("from python", flush=True)
        os.write(2, b"from fd 2\n")
    print("after")
    assert log.read_text() == "from python\nfrom fd 2\n"
    assert capfd.readouterr().out == "after\n"


TINY_EXPERIMENT = """
    import json
    from experiments.progress import Steps

    def run(folder, quick, progress, report):
        print("tiny experiment running", flush=True)
        steps = Steps(report, {"collect": 1.0, "fit": 2.0})
        for name in ("collect", "fit"):
            steps.start(name)
            steps.finish(name)
        (folder / "metrics.json").write_text(json.dumps({"score": 0.5}))
        return {"score": 0.5}
"""


@pytest.mark.slow
def test_ray_reproduce_shows_progress_and_keeps_the_worker_output_in_the_run_folder(tmp_path):
    (tmp_path / "tiny_experiment.py").write_text(textwrap.dedent(TINY_EXPERIMENT))
    home = tmp_path / "home"
    home.mkdir()
    out = tmp_path / "out"
    proc = _python(
        f"""
        from experiments.reproduce_all import run_all
        tiny = {{"tiny": "tiny_experiment"}}
        print("METRICS", run_all({str(out)!r}, quick=True, engine="ray", workers=1, experiments=tiny))
        """,
        {**_clean_env(home), "PYTHONPATH": f"{ROOT}{os.pathsep}{tmp_path}"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "METRICS {'tiny': {'score': 0.5}}" in proc.stdout
    assert f"tiny: submitted to Ray; its output goes to {out / 'tiny' / 'worker.log'}" in proc.stdout
    bar_lines = proc.stderr.replace("\r", "\n").splitlines()
    assert any(line.startswith("tiny: 100%") and "done" in line for line in bar_lines), proc.stderr[-2000:]
    assert "tiny experiment running" in (out / "tiny" / "worker.log").read_text()
    record = read_progress(out / "tiny" / "progress.json")
    assert (record["done"], record["total"], record["what"]) == (3.0, 3.0, "fit done")
