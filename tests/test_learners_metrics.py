"""Metrics: nMSE, valid prediction time presets, energy drift, and the model-prediction contract."""

from __future__ import annotations

import json

import numpy as np
import pytest
from figure_checks import assert_png_size

from experiments import model_prediction_report as mpr
from learners.metrics import (
    NATIVE_INVERSE_KEYS,
    energy_drift,
    energy_tracking_error,
    inverse_metrics,
    nmse,
    rollout,
    stacked_tau_nmse,
    summarize,
    valid_prediction_time,
)
from learners.registry import build_model

EXACT_NMSE = 1e-12  # system identification with the true parameters
ENERGY_TRACK_TOL = 1e-5  # J: the true model vs its own energy (README constants rounded)
PARALLEL_RTOL = 1e-4  # worker-process training vs in-process (torch thread counts differ)
STAT_RTOL = 1e-12  # a stored mean / std vs the same statistic of its stored per-seed values
DT = 0.01


def _truth():
    import sim

    return sim.load_system("pendulum2", damping=False).analytic()


def test_nmse_is_normalised_per_joint():
    rng = np.random.default_rng(0)
    target = rng.normal(size=(1000, 2)) * np.array([1.0, 100.0])
    pred = target[None] + 0.1 * np.array([1.0, 100.0])  # same relative error on both joints
    np.testing.assert_allclose(nmse(pred, target), [0.01], rtol=0.05)  # 0.1^2 / var 1 on each joint
    np.testing.assert_allclose(nmse(target[None], target), [0.0])


def test_summarize_ignores_nan_seeds():
    s = summarize([1.0, 3.0, np.nan])
    assert s == {"mean": 2.0, "std": 1.0, "per_seed": [1.0, 3.0, None]}


def test_vpt_paper_preset_first_crossing():
    T = 100
    q_true = np.zeros((1, T + 1, 2))
    q_pred = np.zeros((2, 1, T + 1, 2))
    q_pred[0, 0, 40:, 0] = 0.2  # squared error 0.04 > 1e-2 from step 40
    q_pred[1, 0, :, 0] = 0.09  # squared error 0.0081 < 1e-2: never
    vpt = valid_prediction_time(q_pred, q_true, DT, "paper")
    np.testing.assert_allclose(vpt[:, 0], [0.40, (T + 1) * DT])


def test_vpt_botev_preset_and_divergence():
    T = 50
    q_true = np.ones((1, T + 1, 1))
    qd_true = np.zeros((1, T + 1, 1))
    q_pred = np.ones((2, 1, T + 1, 1))
    q_pred[0, 0, 10:] = 1.06  # |dx| / (|x_hat| + |x|) = 0.06 / 2.06 = 0.029 > 0.025
    q_pred[1, 0, 20:] = np.nan  # a diverged rollout ends the valid time
    vpt = valid_prediction_time(q_pred, q_true, DT, "botev", q_pred * 0, qd_true)
    np.testing.assert_allclose(vpt[:, 0], [0.10, 0.20])


def test_energy_drift():
    e = np.array([[[1.0, 1.1, 0.7, 1.0]]])
    np.testing.assert_allclose(energy_drift(e), [[0.3]])


def test_true_parameters_give_exact_metrics_and_conserved_energy():
    truth = _truth()
    model = build_model("sysid", 2, [0, 1])
    rng = np.random.default_rng(0)
    q, qd, qdd = (rng.uniform(-2, 2, (200, 2)) for _ in range(3))
    test = dict(
        q=q,
        qd=qd,
        qdd=qdd,
        tau=truth.inverse(q, qd, qdd),
        m=np.einsum("bij,bj->bi", truth.mass_matrix(q), qdd),
        c=truth.coriolis(q, qd),
        g=truth.gravity(q),
    )
    res = inverse_metrics(model, test)
    for key in ("tau_nmse", "inertial_nmse", "coriolis_nmse", "gravity_nmse", "state_error"):
        assert res[key].max() < EXACT_NMSE * 1e3, key  # README constants are rounded to 1e-6
    ro = rollout(model, q[:2], np.zeros((2, 2)), np.zeros((2, 100, 2)), DT, substeps=2)
    assert ro["q"].shape == (2, 2, 101, 2) and ro["valid"].all()
    assert energy_drift(ro["energy"]).max() < 1e-6


def _phase_space_test_set(n: int = 300) -> dict:
    """True pendulum states with the momentum p = M q̇ and its rate ṗ = M q̈ + Ṁ q̇ (Ṁ by a central
    difference of M along q̇), as the model-prediction data sets store them."""
    truth = _truth()
    rng = np.random.default_rng(1)
    q, qd, qdd = (rng.uniform(-2, 2, (n, 2)) for _ in range(3))
    h = 1e-6
    m_dot = (truth.mass_matrix(q + h * qd) - truth.mass_matrix(q - h * qd)) / (2 * h)
    p = np.einsum("bij,bj->bi", truth.mass_matrix(q), qd)
    pdot = np.einsum("bij,bj->bi", truth.mass_matrix(q), qdd) + np.einsum("bij,bj->bi", m_dot, qd)
    return dict(q=q, qd=qd, qdd=qdd, p=p, pdot=pdot, tau=truth.inverse(q, qd, qdd))


def test_native_torque_of_a_hamiltonian_model_reads_p_and_pdot_not_qd_and_qdd():
    """The paper's protocol: a Hamiltonian model's torque from the observed (q, p, ṗ). Scrambling q̇
    and q̈ changes the (q, q̇, q̈) torque nMSE and leaves the native one bit-identical."""
    model = build_model("hnn-blackbox", 2, [0, 1])
    test = _phase_space_test_set()
    scrambled = dict(test, qd=test["qd"][::-1].copy(), qdd=-test["qdd"])
    a, b = inverse_metrics(model, test), inverse_metrics(model, scrambled)
    np.testing.assert_array_equal(a["tau_native_nmse"], b["tau_native_nmse"])
    assert not np.allclose(a["tau_nmse"], b["tau_nmse"])
    np.testing.assert_array_equal(a["tau_native_nmse"], stacked_tau_nmse(model, test, native=True))


def test_native_torque_of_a_lagrangian_model_is_its_torque():
    model = build_model("sysid", 2, [0])
    res = inverse_metrics(model, _phase_space_test_set())
    np.testing.assert_array_equal(res["tau_native_nmse"], res["tau_nmse"])
    assert res["tau_native_nmse"][0] < EXACT_NMSE * 1e3  # the true parameters


@pytest.mark.parametrize("missing", NATIVE_INVERSE_KEYS[1:])
def test_native_torque_without_the_momentum_names_the_missing_array(missing):
    from sim.errors import DatasetError

    model = build_model("hnn-blackbox", 2, [0])
    test = _phase_space_test_set(20)
    del test[missing]
    with pytest.raises(DatasetError, match=f"'{missing}'"):
        stacked_tau_nmse(model, test, native=True)
    assert "tau_native_nmse" not in inverse_metrics(model, test)  # absent, not a wrong value


def test_energy_tracking_is_zero_for_the_true_model_and_sees_a_wrong_mass():
    """sysid at the true parameters tracks the true energy up to a constant; a scaled-up
    mass matrix (kinetic energy off by 10 %) shows up as a tracking error."""
    truth = _truth()
    model = build_model("sysid", 2, [0])
    rng = np.random.default_rng(1)
    q, qd = rng.uniform(-2, 2, (3, 50, 2)), rng.uniform(-3, 3, (3, 50, 2))
    kin, pot = truth.energy(q.reshape(-1, 2), qd.reshape(-1, 2))
    energy = (kin + pot).reshape(3, 50)
    assert energy_tracking_error(model, q, qd, energy + 7.0).max() < ENERGY_TRACK_TOL
    wrong = energy_tracking_error(model, q, qd, (1.1 * kin + pot).reshape(3, 50))
    assert wrong.min() > 100 * ENERGY_TRACK_TOL


@pytest.mark.slow
def test_model_prediction_parallel_workers_equal_one_process(tmp_path):
    """Training and evaluating in worker processes gives the one-process run."""
    from experiments.model_prediction import quick_preset, run

    preset = quick_preset(seeds=2)
    preset.epochs = {"character": {"ffnn": 2, "sysid": 1}}
    preset.refine = {"character": {"ffnn": 3}}
    kw = dict(preset=preset, models=("ffnn", "sysid"), datasets=("character",), progress=False)
    one = run(tmp_path / "one", log=lambda *_: None, **kw)
    two = run(tmp_path / "two", log=lambda *_: None, workers=2, **kw)
    for name in ("ffnn", "sysid"):
        a, b = one["character"][name]["tau_nmse"]["per_seed"], two["character"][name]["tau_nmse"]["per_seed"]
        assert np.allclose(a, b, rtol=PARALLEL_RTOL, atol=0.0), (name, a, b)
    timings = json.loads((tmp_path / "two" / "run.json").read_text())["timings"]["character"]
    assert timings["ffnn"]["trained_in_worker"] and timings["ffnn"]["epochs"] == 2


@pytest.mark.slow
def test_model_prediction_raises_a_worker_s_error(tmp_path):
    """A job that fails in its worker raises its own error, with its message, in the main process."""
    from experiments.model_prediction import quick_preset, run
    from learners.errors import ConfigError

    preset = quick_preset(seeds=2)
    preset.epochs = {"character": {"ffnn": 2, "sysid": 1}}
    preset.lr = -1.0  # refused by every job's TrainConfig
    kw = dict(preset=preset, models=("ffnn", "sysid"), datasets=("character",), progress=False)
    with pytest.raises(ConfigError, match="lr_min must be in"):
        run(tmp_path, log=lambda *_: None, workers=2, **kw)


@pytest.mark.slow
def test_model_prediction_writes_the_contract(tmp_path):
    """Tiny budgets, two fast models: the run folder holds metrics.json in the documented layout."""
    from experiments.model_prediction import quick_preset, run

    preset = quick_preset(seeds=2)
    preset.epochs = {"character": {"ffnn": 2, "sysid": 1}, "uniform": {"ffnn": 1, "sysid": 1}}
    preset.refine = {"character": {"ffnn": 3}}
    preset.uniform_samples, preset.uniform_test_samples = 500, 200
    preset.substeps_character = preset.substeps_uniform = 1
    run(tmp_path, preset=preset, models=("ffnn", "sysid"), progress=False, log=lambda *_: None)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics) == {"character", "uniform"}
    for ds in metrics.values():
        assert set(ds) == {"ffnn", "sysid"}
        for m in ds.values():
            keys = ("tau_nmse", "tau_native_nmse", "inertial_nmse", "coriolis_nmse", "gravity_nmse")
            for key in (*keys, "state_error", "vpt_s"):
                per_seed = np.array([np.nan if v is None else v for v in m[key]["per_seed"]], dtype=float)
                assert len(per_seed) == 2 and np.isfinite(per_seed).any(), key
                assert m[key]["mean"] == pytest.approx(np.nanmean(per_seed), rel=STAT_RTOL), key
                assert m[key]["std"] == pytest.approx(np.nanstd(per_seed), rel=STAT_RTOL, abs=0.0), key
    assert metrics["character"]["sysid"]["tau_nmse"]["mean"] < 1e-8
    vpt = metrics["uniform"]["sysid"]["vpt_s"]
    assert vpt["mean"] == pytest.approx(8.0, abs=0.05)
    report = (tmp_path / "report.md").read_text()
    assert "2.2e-06" in report  # the paper's ffnn character value beside ours
    assert f"{vpt['mean']:.2f} ± {vpt['std']:.2f}" in report  # our value in the table
    assert_png_size(tmp_path / "fig_inverse_character.png", mpr.INVERSE_FIGSIZE, mpr.INVERSE_DPI)
    rollout_size = (
        mpr.FIGURE_WIDTH,
        mpr.ROLLOUT_PANEL_HEIGHT * 2 * mpr.ROLLOUT_TRAJECTORIES,
    )  # >= 2 test trajectories
    for ds in ("character", "uniform"):
        assert_png_size(tmp_path / f"fig_rollout_{ds}.png", rollout_size, mpr.ROLLOUT_DPI)
        assert (tmp_path / f"fig_budget_{ds}.png").is_file()
    assert "## Training budget (character)" in report
    curve = json.loads((tmp_path / "run.json").read_text())["timings"]["character"]["ffnn"]["budget_curve"]
    assert [p[0] for p in curve["adam"]] == [1, 2] and curve["lbfgs"][-1][0] <= 3


@pytest.mark.parametrize("name", ["delan-structured", "hnn-structured"])
def test_warp_rollout_agrees_with_torch_rk4(name):
    import torch

    model = build_model(name, 2, [0, 1], width=16, continuous=[True, True], dtype=torch.float64)
    rng = np.random.default_rng(0)
    q0, qd0, tau = rng.normal(size=(2, 2)), np.zeros((2, 2)), 0.1 * rng.normal(size=(2, 20, 2))
    fast = rollout(model, q0, qd0, tau, 0.02, substeps=2)
    ref = rollout(model, q0, qd0, tau, 0.02, substeps=2, backend="torch")
    np.testing.assert_allclose(fast["q"], ref["q"], atol=1e-10)
    np.testing.assert_allclose(fast["energy"], ref["energy"], atol=1e-10)


def test_budget_points_are_log_spaced_and_end_at_the_budget():
    from learners.metrics import budget_points

    assert budget_points(1000, 4) == [1, 10, 100, 1000]
    assert budget_points(3, 12) == [1, 2, 3]
    assert budget_points(0, 5) == [] and budget_points(10, 0) == []


@pytest.mark.parametrize(
    ("values", "ratio", "flat"),
    [
        ([1.0, 1e-1, 1e-2, 1e-3, 1e-4], 1e-2, False),  # a power law: 100x over the last half (log)
        ([1.0, 1e-1, 1e-2, 1e-2, 1e-2], 1.0, True),  # flattened at the midpoint
        ([1.0, 0.9, 0.8, 0.7, 0.6], 0.75, True),
    ],
)
def test_plateau_measures_the_fall_over_the_last_half_of_a_log_budget(values, ratio, flat):
    from learners.metrics import plateau

    steps = [1, 10, 100, 1000, 10000]  # the tail's start is step 100 (log midpoint)
    got = plateau(steps, values)
    assert got["ratio"] == pytest.approx(ratio, rel=1e-12) and got["flat"] is flat


def test_plateau_of_a_broken_curve_is_not_flat():
    from learners.metrics import plateau

    assert plateau([1, 10], [1.0, float("nan")])["flat"] is False
    assert plateau([5], [1.0])["flat"] is False


def test_nmse_of_a_seed_without_a_valid_prediction_is_nan():
    """A seed that predicted nothing valid gets NaN (left out of the mean), never a perfect 0."""
    target = np.array([[1.0, 2.0], [3.0, 5.0], [0.0, 1.0]])
    pred = np.stack([target + 0.1, np.zeros_like(target)])
    valid = np.array([[True, True, False], [False, False, False]])
    got = nmse(pred, target, valid)
    var = np.var(target, axis=0)
    assert got[0] == pytest.approx(np.mean(0.01 / var), rel=1e-12) and np.isnan(got[1])
    assert summarize(got)["per_seed"][1] is None and summarize(got)["mean"] == got[0]


def test_budget_report_takes_a_step_where_every_seed_diverged():
    """A budget point at which no seed has a value (a diverged black-box model) gives a NaN median,
    no numpy warning (warnings are errors here), and the table and the figure still come out; the
    tail keeps two significant digits however steep the fall."""
    nan = float("nan")
    curve = {
        "adam": [[1, [1.0, 2.0]], [2, [nan, nan]], [4, [0.5, 0.7]], [8, [0.4, 0.6]]],
        "lbfgs": [[1, [1e-2, 1e-2]], [10, [1e-3, 1e-3]], [100, [1.2e-6, 1.2e-6]]],
    }
    timings = {"character": {"hnn-blackbox": {"budget_curve": curve}}}
    steps, med = mpr._median_curve(curve["adam"])
    assert np.isnan(med[1]) and med[0] == pytest.approx(1.5)
    row = [line for line in mpr.budget_section(timings) if line.startswith("| black-box Hamiltonian")][0]
    assert "| 0.0012 |" in row  # 1.2e-6 / 1e-3 over the last half of the L-BFGS log budget (10 .. 100)
    mpr.budget_figure("character", mpr._curves(timings, "character"))
