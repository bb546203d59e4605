"""Ensembles of the stacked seeds (learners.ensemble) and the calibration metrics (learners.metrics):
known answers for the metrics (hand-computed AUROC, scipy's Spearman, a spread that is the error's own
scale), the ensemble statistics against the seeds evaluated one by one, and the spread of a trained
ensemble growing out of its training domain."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
import torch

from learners.ensemble import ensemble_rollout, ensemble_stats, evaluate_ensemble, sample_error, sample_spread
from learners.metrics import auroc, calibration, reliability, seed_predictions, spearman, top_fraction
from learners.models.base import SeedDynamics
from learners.registry import build_model

EXACT = 1e-12  # closed-form metric values, statistics of the same numbers
SEED_RTOL = 1e-10  # the stacked evaluation vs one seed at a time (float64)
SEEDS = [3, 5, 7, 9]
MODELS = ["delan-structured", "hnn-structured", "ffnn", "delan-blackbox"]
TRAIN_SAMPLES, TRAIN_EPOCHS = 2000, 20  # the CLI test's small trained ensemble
OOD_SPREAD_RATIO = 2.0  # its spread beyond the data / in the data, at least (measured ~10)


def _model(name: str):
    kw = dict(width=16, depth=2, activation="softplus", continuous=[False, True], dtype=torch.float64)
    return build_model(name, 2, SEEDS, **kw)


def _arrays(b: int = 12, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    q, qd, qdd = (rng.normal(size=(b, 2)) for _ in range(3))
    return {"q": q, "qd": qd, "qdd": qdd, "tau": rng.normal(size=(b, 2))}


# ---------------------------------------------------------------------------------------------- metrics
def test_auroc_known_values():
    # the textbook case: 3 of 4 positive-negative pairs ordered correctly
    assert auroc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1], bool)) == pytest.approx(
        0.75, abs=EXACT
    )
    x = np.arange(10.0)
    assert auroc(x, x >= 7) == pytest.approx(1.0, abs=EXACT)
    assert auroc(-x, x >= 7) == pytest.approx(0.0, abs=EXACT)
    assert auroc(np.ones(10), x >= 7) == pytest.approx(0.5, abs=EXACT)  # all tied
    assert np.isnan(auroc(x, np.zeros(10, bool)))


def test_spearman_equals_scipy_with_ties_and_is_rank_invariant():
    rng = np.random.default_rng(1)
    x, y = rng.integers(0, 5, 50).astype(float), rng.normal(size=50)
    assert spearman(x, y) == pytest.approx(scipy.stats.spearmanr(x, y).statistic, abs=EXACT)
    assert spearman(y, np.exp(3 * y)) == pytest.approx(1.0, abs=EXACT)
    assert spearman(y, -y) == pytest.approx(-1.0, abs=EXACT)
    assert np.isnan(spearman(np.ones(5), y[:5]))


def test_top_fraction_takes_exactly_the_largest():
    e = np.array([0.3, 5.0, 0.1, 2.0, 0.2, 9.0, 0.0, 1.0, 0.4, 0.5, 0.6])
    top = top_fraction(e, 0.2)  # ceil(0.2 * 11) = 3
    assert top.sum() == 3 and set(np.flatnonzero(top)) == {1, 3, 5}
    with pytest.raises(ValueError, match="fraction"):
        top_fraction(e, 1.0)


def test_reliability_bins_cover_every_sample_in_spread_order():
    rng = np.random.default_rng(2)
    s = rng.uniform(size=103)
    table = reliability(s, 2.0 * s, bins=10)
    assert sum(table["count"]) == 103 and len(table["count"]) == 10
    assert np.all(np.diff(table["spread_mean"]) > 0)
    np.testing.assert_allclose(table["error_mean"], 2.0 * np.asarray(table["spread_mean"]), rtol=EXACT)


def test_calibration_of_a_spread_that_is_the_errors_scale():
    """Errors drawn with the spread as their scale (spread times a chi-square(1) draw: the squared
    error of a Gaussian of that variance): the spread ranks them through the heavy-tailed noise
    (measured Spearman 0.376, AUROC 0.750 at this seed), the binned mean error equals the spread
    (E chi2_1 = 1, 2000 samples a bin: 3 % noise); errors independent of the spread: chance."""
    rng = np.random.default_rng(3)
    spread = rng.uniform(0.01, 1.0, 20_000)
    informative = calibration(spread, spread * rng.chisquare(1, spread.size))
    blind = calibration(spread, rng.chisquare(1, spread.size))
    assert informative["spearman"] > 0.3 and informative["auroc"] > 0.7
    assert abs(blind["spearman"]) < 0.03 and abs(blind["auroc"] - 0.5) < 0.03
    bins = informative["reliability"]
    np.testing.assert_allclose(bins["error_mean"], bins["spread_mean"], rtol=0.1)  # E[chi2_1] = 1


def test_calibration_leaves_out_non_finite_samples_and_refuses_bad_shapes():
    res = calibration(np.array([0.1, np.nan, 0.3, 0.2]), np.array([1.0, 2.0, np.inf, 0.5]))
    assert res["samples"] == 2 and res["invalid"] == 2
    undefined = calibration(np.full(5, np.nan), np.ones(5))  # e.g. a forward map undefined everywhere
    assert undefined["samples"] == 0 and undefined["invalid"] == 5 and np.isnan(undefined["auroc"])
    with pytest.raises(ValueError, match="one shape"):
        calibration(np.zeros(3), np.zeros(4))


# ---------------------------------------------------------------------------------------------- ensembles
@pytest.mark.parametrize("name", MODELS)
def test_ensemble_statistics_equal_the_seeds_one_by_one(name):
    model = _model(name)
    arrays = _arrays()
    pred = seed_predictions(model, arrays)
    stats = ensemble_stats(pred)
    q, qd, qdd, tau = (arrays[k] for k in ("q", "qd", "qdd", "tau"))
    one = [SeedDynamics(model, k) for k in range(len(SEEDS))]
    seeds_tau = np.stack([d.inverse(q, qd, qdd) for d in one])
    np.testing.assert_allclose(pred["tau"], seeds_tau, rtol=SEED_RTOL, atol=SEED_RTOL)
    np.testing.assert_allclose(stats["tau"]["mean"], seeds_tau.mean(0), rtol=SEED_RTOL, atol=SEED_RTOL)
    np.testing.assert_allclose(stats["tau"]["std"], seeds_tau.std(0), rtol=SEED_RTOL, atol=SEED_RTOL)
    seeds_h = np.stack([d.mass_matrix(q) for d in one])
    np.testing.assert_allclose(stats["H"]["mean"], seeds_h.mean(0), rtol=SEED_RTOL, atol=SEED_RTOL)
    assert ("T" in pred) == (name != "ffnn") and pred["tau"].shape == (len(SEEDS), len(q), 2)
    if name != "ffnn":
        t, v = zip(*(d.energy(q, qd) for d in one), strict=True)
        np.testing.assert_allclose(stats["V"]["std"], np.std(v, axis=0), rtol=SEED_RTOL, atol=SEED_RTOL)
    del tau


def test_spread_and_error_are_the_normalised_variance_and_the_ensemble_means_error():
    pred = np.array([[[1.0, 0.0]], [[3.0, 2.0]]])  # S = 2, B = 1, n = 2
    target, scale = np.array([[1.0, 1.0]]), np.array([1.0, 4.0])
    assert sample_spread(pred, scale)[0] == pytest.approx((1.0 + 1.0 / 4.0) / 2.0, abs=EXACT)
    assert sample_error(pred, target, scale)[0] == pytest.approx((1.0 + 0.0) / 2.0, abs=EXACT)


def test_spread_and_error_leave_out_the_seeds_that_do_not_predict_a_state():
    """A black-box forward map may be undefined for some seeds at a state: the others make the
    ensemble there; with fewer than two, the state has no spread."""
    pred = np.array([[[1.0], [np.nan]], [[3.0], [2.0]], [[5.0], [4.0]]])  # S = 3, B = 2, n = 1
    spread = sample_spread(pred, np.ones(1))
    error = sample_error(pred, np.zeros((2, 1)), np.ones(1))
    np.testing.assert_allclose(spread, [np.var([1.0, 3.0, 5.0]), np.var([2.0, 4.0])], rtol=EXACT)
    np.testing.assert_allclose(error, [9.0, 9.0], rtol=EXACT)
    lonely = np.array([[[1.0]], [[np.nan]]])
    assert np.isnan(sample_spread(lonely, np.ones(1))[0]) and np.isnan(
        sample_error(lonely, np.zeros((1, 1)), np.ones(1))[0]
    )


def test_identical_seeds_have_zero_spread():
    model = _model("delan-structured")
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(p[:1].expand_as(p))
    res = evaluate_ensemble(model, _arrays())
    assert res["mean_spread"] == pytest.approx(0.0, abs=EXACT)
    assert res["ensemble_error"] == pytest.approx(res["seed_nmse"]["mean"], rel=1e-9)


def test_evaluate_ensemble_refuses_one_seed_and_unknown_quantities():
    with pytest.raises(ValueError, match="at least 2 seeds"):
        evaluate_ensemble(build_model("delan-structured", 2, [0], width=16), _arrays())
    with pytest.raises(ValueError, match="unknown quantity"):
        evaluate_ensemble(_model("delan-structured"), _arrays(), quantity="jerk")


def test_ensemble_rollout_statistics_over_the_seeds():
    model = _model("delan-structured")
    rng = np.random.default_rng(4)
    q0, qd0 = rng.normal(size=(3, 2)), 0.1 * rng.normal(size=(3, 2))
    out = ensemble_rollout(model, q0, qd0, np.zeros((3, 20, 2)), dt=0.01)
    assert out["q_mean"].shape == (3, 21, 2) and out["q_spread"].shape == (3, 21)
    np.testing.assert_allclose(out["q_mean"], out["seeds_q"].mean(0), rtol=EXACT, atol=EXACT)
    assert out["q_spread"][:, 0] == pytest.approx(0.0, abs=EXACT)  # every seed starts at q0
    assert np.all(out["q_spread"][:, -1] > 0)


# ---------------------------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A 3-seed structured DeLaN trained briefly on a small pendulum2 uniform set (~10 s)."""
    import sim
    from experiments.model_prediction import UNIFORM_QDD_LIMITS
    from learners.training import Trainer, make_config
    from sim.datasets import load_dataset, save_dataset
    from sim.generators import uniform

    d = tmp_path_factory.mktemp("ensemble")
    ds = uniform(sim.load_system("pendulum2"), TRAIN_SAMPLES, seed=0, qdd_limits=UNIFORM_QDD_LIMITS)
    data = save_dataset(d / "p2.npz", ds.arrays, ds.meta)
    cfg = make_config(
        "pendulum2", None, model="delan-structured", epochs=TRAIN_EPOCHS, width=32, depth=2,
        seeds=[0, 1, 2], progress=False, val_every=0,
    )  # fmt: skip
    Trainer(cfg, load_dataset(data).arrays, checkpoint_path=d / "model.ckpt").run()
    return {"data": data, "ckpt": d / "model.ckpt", "dir": d}


def test_evaluate_ensemble_cli_writes_calibration_and_the_per_state_statistics(capsys, trained):
    import json

    from cli_helpers import run_cli

    from learners.training import load_trained
    from sim.datasets import load_dataset

    out, npz = trained["dir"] / "m.json", trained["dir"] / "ens.npz"
    res = run_cli(
        capsys, "evaluate", trained["ckpt"], "--data", trained["data"], "--ensemble",
        "--ensemble-npz", npz, "--out", out,
    )  # fmt: skip
    assert res.rc == 0, res.err_lines
    report = json.loads(out.read_text())["ensemble"]
    assert set(report) == {"beyond_factor", "tau", "qdd"} and report["beyond_factor"] == 2.0
    for quantity in ("tau", "qdd"):
        ens = report[quantity]
        assert set(ens) == {"in_domain", "beyond", "mixed"}
        for block in ens.values():
            assert block["quantity"] == quantity and block["seeds"] == 3
            assert 0.0 <= block["auroc"] <= 1.0 and sum(block["reliability"]["count"]) > 0
        # a trained ensemble disagrees more away from its data (measured ~10x at these sizes)
        assert ens["beyond"]["mean_spread"] > OOD_SPREAD_RATIO * ens["in_domain"]["mean_spread"]
        assert ens["beyond"]["mean_error"] > ens["in_domain"]["mean_error"]
    model, _ = load_trained(trained["ckpt"])
    stats = ensemble_stats(seed_predictions(model, load_dataset(trained["data"]).arrays))
    with np.load(npz) as f:
        for key in ("tau", "H", "V"):
            np.testing.assert_array_equal(f[f"{key}_mean"], stats[key]["mean"])
            np.testing.assert_array_equal(f[f"{key}_std"], stats[key]["std"])


def test_ensemble_npz_needs_ensemble(capsys, trained):
    from cli_helpers import assert_one_line_error, run_cli

    res = run_cli(capsys, "evaluate", trained["ckpt"], "--data", trained["data"], "--ensemble-npz", "x.npz")
    assert_one_line_error(res, "--ensemble-npz needs --ensemble")
