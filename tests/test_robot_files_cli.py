"""Robot files (URDF / MJCF) in every command that takes a system (issue 14, item 2), and the named
error of non-physical inertia."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_helpers import assert_one_line_error, run_cli

import sim
from hil_emulator.mcap_io import read_mcap
from sim.datasets import load_dataset
from sim.errors import NonPhysicalInertiaError
from sim.robot_files import DEFAULT_QD_LIMIT_REVOLUTE

# pendulum2's links as a 2-link revolute robot (as in tests/test_sim_dynamics.py), no limits given
URDF = """<?xml version="1.0"?>
<robot name="twolink">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0.5 0 0"/><mass value="{m1}"/>
    <inertia ixx="0.167614" iyy="0.167614" izz="0.167614" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l2"><inertial><origin xyz="1.0 0 0"/><mass value="{m2}"/>
    <inertia ixx="{i2}" iyy="{i2}" izz="{i2}" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="q1" type="continuous"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/></joint>
  <joint name="q2" type="continuous"><parent link="l1"/><child link="l2"/>
    <origin xyz="1.0 0 0"/><axis xyz="0 0 1"/></joint>
</robot>
"""
MJCF = """<mujoco model="twolink"><worldbody>
  <body name="l1"><joint name="q1" type="hinge" axis="0 0 1"/>
    <inertial pos="0.5 0 0" mass="0.75" diaginertia="0.167614 0.167614 0.167614"/>
    <body name="l2" pos="1 0 0"><joint name="q2" type="hinge" axis="0 0 1"/>
      <inertial pos="1 0 0" mass="{m2}" diaginertia="{i2} {i2} {i2}"/></body>
  </body></worldbody></mujoco>
"""
GOOD = {"m1": 0.75, "m2": 0.5, "i2": 0.017615}
SAMPLES = 64
TRACK_S = 0.2  # s of inverse-dynamics tracking on the Newton plant (100 ticks)
TRACK_MAX_ERROR = 0.02  # rad, as the WAM's tracking bound (tests/test_hil_loop.py)


def _robot(tmp_path, kind: str = "urdf", name: str = "twolink", **params) -> str:
    text = (URDF if kind == "urdf" else MJCF).format(**{**GOOD, **params})
    path = tmp_path / f"{name}.{'urdf' if kind == 'urdf' else 'xml'}"
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def urdf(tmp_path_factory):
    return _robot(tmp_path_factory.mktemp("robot"))


@pytest.fixture(scope="module")
def urdf_data(tmp_path_factory, urdf):
    """`delan data generate my.urdf uniform` (run once for the module)."""
    out = tmp_path_factory.mktemp("data") / "r.npz"
    from experiments.cli import main

    assert main(["data", "generate", urdf, "uniform", "--samples", str(SAMPLES), "--out", str(out)]) == 0
    return out


def test_data_generate_uniform_on_a_urdf(urdf_data, urdf):
    ds = load_dataset(urdf_data)
    system = sim.load_system(urdf)
    assert ds.meta["system"] == system.name == str(sim.load_system(urdf).spec.name)
    assert ds.n_samples == SAMPLES and ds.n_dof == 2
    assert np.abs(ds["qd"]).max() <= DEFAULT_QD_LIMIT_REVOLUTE  # the stated default where the file has none
    assert (np.abs(ds["tau"]) <= system.tau_limits).all()


@pytest.mark.parametrize(
    "kind",
    ["uniform", pytest.param("torque-profile", marks=pytest.mark.slow)],  # 2 s simulated in Newton
)
def test_data_generate_on_an_mjcf(tmp_path, capsys, kind):
    robot = _robot(tmp_path, "mjcf")
    extra = ["--samples", "16"] if kind == "uniform" else ["--samples", "1"]
    res = run_cli(capsys, "data", "generate", robot, kind, *extra, "--out", tmp_path / "m.npz")
    assert res.rc == 0, res.err_lines
    assert load_dataset(tmp_path / "m.npz").meta["generator"] == kind


def test_train_on_robot_file_data(tmp_path, capsys, urdf_data, urdf):
    res = run_cli(capsys, "train", "--model", "ffnn", "--data", urdf_data, "--epochs", "1", "--width", "8",
                  "--out", tmp_path / "run", "--no-progress")  # fmt: skip
    assert res.rc == 0, res.err_lines
    from learners.checkpoint import load_checkpoint

    assert load_checkpoint(tmp_path / "run" / "model.ckpt")["config"]["system"] == sim.load_system(urdf).name


def test_train_with_a_robot_file_system(tmp_path, capsys, urdf_data, urdf):
    res = run_cli(capsys, "train", "--model", "ffnn", "--data", urdf_data, "--system", urdf, "--epochs", "1",
                  "--width", "8", "--out", tmp_path / "run", "--no-progress")  # fmt: skip
    assert res.rc == 0, res.err_lines


@pytest.mark.parametrize("kind", ["urdf", "mjcf"])
def test_hil_record_zero_controller_on_a_robot_file(tmp_path, capsys, kind):
    robot = _robot(tmp_path, kind)
    out = tmp_path / "r.mcap"
    res = run_cli(capsys, "hil", "record", "--system", robot, "--controller", "zero", "--duration", "0.05",
                  "--deadline-policy", "log", "--out", out)  # fmt: skip
    assert res.rc == 0, res.err_lines
    log = read_mcap(out)
    assert log.metadata["run"]["system"] == sim.load_system(robot).name and len(log.topic("/sensors")) == 25


def test_hil_record_id_controller_tracks_its_reference_on_a_urdf(tmp_path, capsys, urdf):
    out = tmp_path / "id.mcap"
    res = run_cli(capsys, "hil", "record", "--system", urdf, "--controller", "id", "--duration", str(TRACK_S),
                  "--deadline-policy", "log", "--out", out)  # fmt: skip
    assert res.rc == 0, res.err_lines
    summary = json.loads(res.out.splitlines()[-1])
    assert summary["stop_reason"] is None and summary["ticks"] == round(TRACK_S * 500)
    assert max(summary["max_error_rad"]) < TRACK_MAX_ERROR
    commands = np.array([m.payload["u"] for m in read_mcap(out).topic("/command")])
    assert np.abs(commands).max(0).min() > 0  # both joints driven


LIMITS = '<limit lower="0.5" upper="1.5" effort="10" velocity="3"/>'  # a joint range without 0


def _limited_urdf(tmp_path) -> str:
    text = URDF.format(**GOOD).replace('type="continuous"', 'type="revolute"')
    text = text.replace('<axis xyz="0 0 1"/></joint>', f'<axis xyz="0 0 1"/>{LIMITS}</joint>')
    path = tmp_path / "limited.urdf"
    path.write_text(text)
    return str(path)


def test_limits_in_the_file_are_used(tmp_path):
    s = sim.load_system(_limited_urdf(tmp_path))
    np.testing.assert_allclose(s.q_limits, [[0.5, 1.5], [0.5, 1.5]], rtol=1e-6)
    np.testing.assert_allclose(s.tau_limits, [10.0, 10.0], rtol=1e-6)
    np.testing.assert_allclose(s.qd_limits, [3.0, 3.0], rtol=1e-6)
    assert not s.continuous.any()


def test_record_starts_inside_joint_limits_that_exclude_zero(tmp_path, capsys):
    res = run_cli(capsys, "hil", "record", "--system", _limited_urdf(tmp_path), "--controller", "zero",
                  "--duration", "0.02", "--deadline-policy", "log", "--out", tmp_path / "r.mcap")  # fmt: skip
    assert res.rc == 0, res.err_lines
    assert json.loads(res.out.splitlines()[-1])["stop_reason"] is None


def test_a_file_named_like_a_registered_robot_gets_no_closed_form(tmp_path):
    system = sim.load_system(_robot(tmp_path, name="furuta"))
    assert system.analytic() is None and system.name.endswith("furuta.urdf")


@pytest.mark.parametrize(
    ("kind", "params", "needle"),
    [
        ("urdf", {"m2": -0.5}, "negative mass"),
        ("urdf", {"m2": "nan"}, "non-finite mass"),
        ("urdf", {"i2": -1.0}, "negative principal moment"),
        ("mjcf", {"m2": -0.5}, "negative mass"),  # Newton's MJCF importer would clamp it to 0
        ("mjcf", {"i2": -1.0}, "negative principal moment"),
        ("urdf", {"m2": 0.0, "i2": 0.0}, "singular"),  # a moving link without mass or inertia
    ],
    ids=["urdf-negative-mass", "urdf-nan-mass", "urdf-negative-inertia", "mjcf-negative-mass",
         "mjcf-negative-inertia", "urdf-massless-link"],
)  # fmt: skip
def test_non_physical_inertia_is_a_named_error(tmp_path, kind, params, needle):
    with pytest.raises(NonPhysicalInertiaError, match=needle):
        sim.load_system(_robot(tmp_path, kind, **params))


@pytest.mark.parametrize("command", ["data", "hil"])
def test_non_physical_inertia_in_the_cli_is_one_line(tmp_path, capsys, command):
    robot = _robot(tmp_path, m2=-0.5)
    args = {
        "data": ["data", "generate", robot, "uniform", "--out", tmp_path / "d.npz"],
        "hil": ["hil", "record", "--system", robot, "--controller", "zero", "--out", tmp_path / "r.mcap"],
    }[command]
    assert_one_line_error(run_cli(capsys, *args), "NonPhysicalInertiaError", "'l2'", "negative mass")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["twolink.urdf"]
