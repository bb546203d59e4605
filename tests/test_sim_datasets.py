"""Data sets: generators against the ground truth, round trips, and every kind of bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

import sim
from experiments.cli import main as delan
from sim.datasets import load_dataset, save_dataset
from sim.errors import DatasetError
from sim.generators import character, generate, release, torque_profile, uniform, uniform_test_trajectories

# labels computed by Newton in float32
LABEL_REL_TOL = 5e-6
# the re-derived character set reproduces the shipped q at the 25 Hz knots (spline interpolates)
KNOT_ABS_TOL = 1e-12
# the shipped finite-difference velocities differ from the spline's analytic ones by up to ~0.1 rad/s
FD_VELOCITY_ABS_TOL = 0.25


@pytest.fixture(scope="module")
def pendulum():
    return sim.load_system("pendulum2")


def rel_err(a, b):
    return np.abs(a - b).max() / max(np.abs(b).max(), 1e-12)


def small_set(pendulum):
    return uniform(pendulum, samples=64, seed=3)


def test_uniform_set_spans_the_documented_box(pendulum):
    ds = uniform(pendulum, samples=20_000, seed=1)
    assert ds.n_samples == 20_000 and ds.n_dof == 2
    assert np.all(np.abs(ds["q"]) <= np.pi)
    assert np.allclose(np.abs(ds["q"]).max(axis=0), np.pi, atol=1e-2)
    assert np.all(np.abs(ds["qd"]) <= pendulum.qd_limits)
    assert np.all(np.abs(ds["tau"]) <= pendulum.tau_limits)


def test_uniform_set_labels_are_consistent(pendulum):
    ds = uniform(pendulum, samples=2_000, seed=2)
    assert rel_err(ds["m"] + ds["c"] + ds["g"], ds["tau"]) < 1e-12
    assert rel_err(pendulum.inverse(ds["q"], ds["qd"], ds["qdd"]), ds["tau"]) < LABEL_REL_TOL
    assert rel_err(np.einsum("bij,bj->bi", ds["H"], ds["qd"]), ds["p"]) < 1e-12


def test_uniform_set_sampled_in_acceleration_has_inverse_dynamics_torque(pendulum):
    lim = np.array([35.0, 70.0])
    ds = uniform(pendulum, samples=5_000, seed=3, qdd_limits=lim)
    assert np.all(np.abs(ds["qdd"]) <= lim) and np.allclose(np.abs(ds["qdd"]).max(0), lim, rtol=1e-2)
    assert rel_err(pendulum.inverse(ds["q"], ds["qd"], ds["qdd"]), ds["tau"]) < LABEL_REL_TOL
    assert ds.meta["ranges"]["qdd_abs_max"] == lim.tolist()


@pytest.mark.parametrize("limits", [[35.0], [35.0, -1.0], [35.0, np.nan]])
def test_uniform_set_refuses_bad_acceleration_limits(pendulum, limits):
    with pytest.raises(DatasetError, match="qdd_limits"):
        uniform(pendulum, samples=10, qdd_limits=limits)


def test_uniform_set_in_acceleration_refuses_passive_joints():
    with pytest.raises(DatasetError, match="passive"):
        uniform(sim.load_system("cartpole"), samples=10, qdd_limits=[1.0, 1.0])


def test_uniform_set_pdot_matches_finite_difference_of_momentum(pendulum):
    """pdot = d/dt (H qd) along the sampled state's own motion (qd, qdd)."""
    ds = uniform(pendulum, samples=256, seed=4)
    h = 1e-4
    q, qd, qdd = ds["q"], ds["qd"], ds["qdd"]
    a = pendulum.analytic()

    def p(s):
        return np.einsum("bij,bj->bi", a.mass_matrix(q + s * qd), qd + s * qdd)

    assert rel_err((p(h) - p(-h)) / (2 * h), ds["pdot"]) < 1e-4


def test_round_trip_is_bit_exact(tmp_path, pendulum):
    ds = small_set(pendulum)
    path = save_dataset(tmp_path / "u.npz", ds.arrays, ds.meta)
    back = load_dataset(path)
    assert set(back.arrays) == set(ds.arrays)
    for key, value in ds.arrays.items():
        assert back[key].dtype == value.dtype and np.array_equal(back[key], value)
    assert back.meta["system"] == "pendulum2" and back.meta["n_samples"] == 64


def test_character_set_has_the_papers_split():
    train, test = character().train_test()
    assert (train.n_samples, test.n_samples) == (2459, 454)


def test_rederived_character_set_is_exact_and_passes_through_the_knots(pendulum):
    shipped = character()
    ds = character(pendulum, rate_hz=100.0)
    assert rel_err(pendulum.inverse(ds["q"], ds["qd"], ds["qdd"]), ds["tau"]) < LABEL_REL_TOL
    # every 4th re-derived sample (100 Hz vs 25 Hz) is a knot of the shipped data
    for k in (0, 7):
        mine, theirs = ds["traj_id"] == k, shipped["traj_id"] == k
        q_knots = ds["q"][mine][::4]
        assert np.abs(q_knots - shipped["q"][theirs][: len(q_knots)]).max() < KNOT_ABS_TOL
        qd_knots = ds["qd"][mine][::4][1:-1]
        assert np.abs(qd_knots - shipped["qd"][theirs][1 : len(q_knots) - 1]).max() < FD_VELOCITY_ABS_TOL
    assert ds.train_test()[1].n_samples > 0


def test_shipped_uniform_test_trajectories_have_our_gravity():
    ds = uniform_test_trajectories()
    with np.load(sim.datasets.shipped_path("uniform_test_trajectories.npz")) as f:
        assert rel_err(ds["g"], f["tau_g"]) < LABEL_REL_TOL
    assert sorted(np.unique(ds["traj_id"])) == [0, 1, 2]


@pytest.mark.parametrize("name", ["cartpole", "furuta", "wam4"])
def test_release_trajectories_for_every_system(name):
    s = sim.load_system(name)
    ds = release(s, n_traj=2, duration=0.2, dt=0.02, seed=1)
    assert ds.n_samples == 2 * 10 and np.all(ds["tau"] == 0)
    assert np.all(ds["qd"][ds["t"] == 0] == 0)  # released from rest
    assert rel_err(s.forward(ds["q"], ds["qd"], ds["tau"]), ds["qdd"]) < 1e-9


def test_torque_profile_drives_only_actuated_joints():
    s = sim.load_system("cartpole")
    ds = torque_profile(s, n_traj=2, duration=0.2, seed=2)
    assert np.all(ds["tau"][:, 1] == 0) and np.abs(ds["tau"][:, 0]).max() > 0


def test_unknown_kind_is_named(pendulum):
    with pytest.raises(DatasetError, match="unknown data set kind 'bogus'; known kinds: uniform"):
        generate(pendulum, "bogus")


# ------------------------------------------------------------------ bad input
def test_missing_file(tmp_path):
    with pytest.raises(DatasetError, match="data set file not found"):
        load_dataset(tmp_path / "none.npz")


def test_missing_sidecar(tmp_path, pendulum):
    path = save_dataset(tmp_path / "u.npz", **_parts(small_set(pendulum)))
    path.with_suffix(".json").unlink()
    with pytest.raises(DatasetError, match="sidecar u.json not found"):
        load_dataset(path)


def test_malformed_sidecar(tmp_path, pendulum):
    path = save_dataset(tmp_path / "u.npz", **_parts(small_set(pendulum)))
    path.with_suffix(".json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_dataset(path)


def test_sidecar_missing_metadata(tmp_path, pendulum):
    path = save_dataset(tmp_path / "u.npz", **_parts(small_set(pendulum)))
    side = path.with_suffix(".json")
    meta = json.loads(side.read_text())
    del meta["dt"]
    side.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"metadata is missing \['dt'\]"):
        load_dataset(path)


def test_truncated_archive_fails_the_hash(tmp_path, pendulum):
    path = save_dataset(tmp_path / "u.npz", **_parts(small_set(pendulum)))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="do not match the sidecar's sha256"):
        load_dataset(path)


def test_nan_refused_on_save(tmp_path, pendulum):
    ds = small_set(pendulum)
    arrays = dict(ds.arrays)
    arrays["qdd"] = arrays["qdd"].copy()
    arrays["qdd"][5, 1] = np.nan
    with pytest.raises(DatasetError, match=r"'qdd' holds a non-finite value at index \[5, 1\]"):
        save_dataset(tmp_path / "u.npz", arrays, ds.meta)
    assert not (tmp_path / "u.npz").exists()


def test_wrong_shape_refused(tmp_path, pendulum):
    ds = small_set(pendulum)
    arrays = {**ds.arrays, "tau": ds["tau"][:, :1]}
    with pytest.raises(DatasetError, match=r"'tau' has shape \[64, 1\], expected \[64, 2\]"):
        save_dataset(tmp_path / "u.npz", arrays, ds.meta)


def test_missing_array_refused(tmp_path, pendulum):
    ds = small_set(pendulum)
    arrays = {k: v for k, v in ds.arrays.items() if k != "qdd"}
    with pytest.raises(DatasetError, match="missing required array 'qdd'"):
        save_dataset(tmp_path / "u.npz", arrays, ds.meta)


def test_integer_dtype_refused(tmp_path, pendulum):
    ds = small_set(pendulum)
    arrays = {**ds.arrays, "q": np.zeros((64, 2), dtype=np.int64)}
    with pytest.raises(DatasetError, match="'q' must be floating point"):
        save_dataset(tmp_path / "u.npz", arrays, ds.meta)


def _parts(ds):
    return {"arrays": ds.arrays, "meta": ds.meta}


# ------------------------------------------------------------------ CLI
def test_cli_generate_and_info(tmp_path, capsys):
    out = tmp_path / "u.npz"
    assert delan(["data", "generate", "pendulum2", "uniform", "--samples", "500", "--out", str(out)]) == 0
    assert delan(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out.split("\n", 1)[1])
    assert info["meta"]["n_samples"] == 500 and info["arrays"]["tau"]["shape"] == [500, 2]


def test_cli_reports_bad_input_in_one_line(tmp_path, capsys):
    assert delan(["data", "info", str(tmp_path / "none.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "DatasetError" in err[0] and "not found" in err[0]
