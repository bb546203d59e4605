"""Uncertainty in the loop: the ensemble model (learners.ensemble.EnsembleDynamics), its threshold from
in-domain data, and the supervisor block (hil_emulator.supervisor) that switches to a fallback; its
topic, events and a bit-identical replay."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hil_emulator import default_hardware
from hil_emulator.controllers import WAM_KD, WAM_KP, InverseDynamicsController, wam_reference
from hil_emulator.emulator import replay
from hil_emulator.errors import HilConfigError
from hil_emulator.loop import run_episode
from hil_emulator.mcap_io import read_mcap
from hil_emulator.mcap_writer import McapLogWriter
from hil_emulator.supervisor import UncertaintySupervisor
from learners.ensemble import EnsembleDynamics, tolerance_threshold, uncertainty_threshold
from learners.registry import build_model
from sim import load_system
from sim.protocol import inverse_at, terms_at

SEEDS = [0, 1, 2]
MEAN_RTOL = 1e-12  # the ensemble's mean vs the mean of the seeds' own views (float64)
EPISODE_S = 0.2


@pytest.fixture(scope="module")
def wam():
    return load_system("wam4")


def _stack(n: int = 4, continuous=None, seeds=SEEDS):
    kw = dict(width=16, depth=2, activation="softplus", dtype=torch.float64)
    return build_model("delan-structured", n, seeds, continuous=continuous or [False] * n, **kw)


def _states(b: int, n: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=(b, n)) for _ in range(3)]


class _Scripted:
    """A stand-in ensemble whose uncertainty follows a script (one value per call)."""

    def __init__(self, values, n=4):
        self.values, self.n_dof, self.k, self.uncertainty = list(values), n, 0, 0.0

    def inverse_at(self, q, qd, qdd):
        self.uncertainty = self.values[min(self.k, len(self.values) - 1)]
        self.k += 1
        return [0.0] * self.n_dof


# ---------------------------------------------------------------------------------------------- ensemble
def test_ensemble_model_is_the_mean_of_the_seeds_and_reports_their_spread():
    model = _stack()
    ens = EnsembleDynamics(model, tau_scale=[2.0, 1.0, 1.0, 1.0])
    q, qd, qdd = _states(5)
    seeds = np.stack([model.dynamics(k).inverse(q, qd, qdd) for k in range(len(SEEDS))])
    np.testing.assert_allclose(ens.inverse(q, qd, qdd), seeds.mean(0), rtol=MEAN_RTOL, atol=MEAN_RTOL)
    np.testing.assert_allclose(ens.last_std, seeds.std(0), rtol=MEAN_RTOL, atol=MEAN_RTOL)
    tau = inverse_at(ens, q[0].tolist(), qd[0].tolist(), qdd[0].tolist())
    np.testing.assert_allclose(tau, seeds[:, 0].mean(0), rtol=MEAN_RTOL, atol=MEAN_RTOL)
    want = (seeds[:, 0].std(0) / [2.0, 1.0, 1.0, 1.0]).max()
    assert ens.uncertainty == pytest.approx(want, rel=MEAN_RTOL)


def test_ensemble_terms_at_one_state_are_the_seeds_mean():
    model = _stack(2, [False, True])
    ens = EnsembleDynamics(model)
    q, qd, _ = _states(1, 2, seed=1)
    a, b, t, v = terms_at(ens, q[0].tolist(), qd[0].tolist(), [0.0, float(qd[0, 1])])
    per_seed = [
        terms_at(model.dynamics(k), q[0].tolist(), qd[0].tolist(), [0.0, float(qd[0, 1])]) for k in range(3)
    ]
    np.testing.assert_allclose(a, np.mean([p[0] for p in per_seed], 0), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b, np.mean([p[1] for p in per_seed], 0), rtol=1e-9, atol=1e-12)
    assert v == pytest.approx(np.mean([p[3] for p in per_seed]), rel=1e-9)
    assert ens.uncertainty == pytest.approx(np.std([p[1] for p in per_seed], 0).max(), rel=1e-9)
    assert t == pytest.approx(np.mean([p[2] for p in per_seed]), rel=1e-9)


def test_threshold_is_the_in_domain_quantile_of_the_uncertainty():
    model = _stack()
    ens = EnsembleDynamics(model)
    q, qd, qdd = _states(200, seed=2)
    thr = uncertainty_threshold(ens, {"q": q, "qd": qd, "qdd": qdd}, quantile=0.9)
    per_state = []
    for i in range(200):
        inverse_at(ens, q[i].tolist(), qd[i].tolist(), qdd[i].tolist())
        per_state.append(ens.uncertainty)
    assert thr == pytest.approx(np.quantile(per_state, 0.9), rel=1e-9)


def _labelled(ens, b: int, k_true: float, tol, seed: int = 3):
    """States whose torque labels sit k_true tolerances per unit of uncertainty from the seeds' mean
    (on joint 1), and the states' uncertainties."""
    q, qd, qdd = _states(b, seed=seed)
    tau = np.asarray(ens.all.inverse(q, qd, qdd))
    u = ens.uncertainties(tau.std(axis=0))
    label = tau.mean(axis=0)
    label[:, 1] += k_true * u * np.asarray(tol)[1]
    return {"q": q, "qd": qd, "qdd": qdd, "tau": label}, u


@pytest.mark.parametrize("top", [0.1, 1.0])
def test_tolerance_threshold_is_the_spread_that_predicts_one_tolerance(top: float):
    """Errors in proportion to the spread (k_true tolerances per unit): the threshold is 1 / k_true."""
    ens = EnsembleDynamics(_stack(), tau_scale=[2.0, 1.0, 1.0, 1.0])
    tol = [10.0, 15.0, 5.0, 5.0]
    data, _ = _labelled(ens, 200, 40.0, tol)
    assert tolerance_threshold(ens, data, tol, top=top) == pytest.approx(1.0 / 40.0, rel=1e-9)


def test_tolerance_threshold_ignores_the_noise_floor_of_the_least_uncertain_states():
    ens = EnsembleDynamics(_stack())
    tol = [10.0, 15.0, 5.0, 5.0]
    data, u = _labelled(ens, 200, 40.0, tol)
    low = np.argsort(u)[:100]
    data["tau"][low, 0] += 50.0  # label noise far above the model's error where it is most certain
    assert tolerance_threshold(ens, data, tol, top=0.1) == pytest.approx(1.0 / 40.0, rel=1e-9)


def test_ensemble_needs_two_seeds():
    with pytest.raises(ValueError, match="at least 2 seeds"):
        EnsembleDynamics(_stack(seeds=[0]))


# ---------------------------------------------------------------------------------------------- supervisor
def _supervised(wam, values, fallback="hold", persist=3):
    hw = default_hardware(wam)
    ens = _Scripted(values)
    ctl = InverseDynamicsController(ens, hw.actuator.law, wam_reference())
    return UncertaintySupervisor(ctl, ens, 1.0, hw.actuator.law, fallback, WAM_KP, WAM_KD, persist)


def test_supervisor_trips_after_persist_calls_over_the_threshold_and_latches(wam):
    sup = _supervised(wam, [0.5, 2.0, 2.0, 0.5, 2.0, 2.0, 2.0, 0.1, 0.1])
    q = wam_reference()(0.0)[0]
    engaged, events = [], []
    for k in range(9):
        sup.step(k * 2_000_000, q + 0.01 * k)
        rep = sup.report()
        engaged.append(rep["fallback"])
        events += rep["events"]
    # calls 2, 3 over then one under (reset), then 5, 6, 7 over: trips at call 7 and stays engaged
    assert engaged == [False] * 6 + [True] * 3
    assert len(events) == 1 and events[0][0] == "supervisor_fallback" and "hold" in events[0][1]


@pytest.mark.parametrize("fallback", ["hold", "zero"])
def test_fallback_command(wam, fallback):
    sup = _supervised(wam, [5.0], fallback, persist=1)
    q0 = wam_reference()(0.0)[0]
    sup.step(0, q0)  # trips at the first call: hold at q0
    q1 = q0 + np.array([0.01, -0.02, 0.0, 0.03])
    u, tau = sup.step(2_000_000, q1)
    if fallback == "zero":
        assert not u.any() and not tau.any()
    else:
        qd = sup.filter.state.v
        want = np.asarray(WAM_KP) * (q0 - q1) - np.asarray(WAM_KD) * np.asarray(qd)
        np.testing.assert_array_equal(tau, want)


def test_supervisor_refuses_bad_settings(wam):
    hw = default_hardware(wam)
    ens = _Scripted([0.0])
    ctl = InverseDynamicsController(ens, hw.actuator.law)
    for kw, match in (
        ({"fallback": "brake"}, "fallback"),
        ({"threshold": 0.0}, "threshold"),
        ({"persist": 0}, "persist"),
    ):
        args = {"threshold": 1.0, "fallback": "hold", "kp": WAM_KP, "kd": WAM_KD, **kw}
        with pytest.raises(HilConfigError, match=match):
            UncertaintySupervisor(ctl, ens, args.pop("threshold"), hw.actuator.law, **args)
    with pytest.raises(HilConfigError, match="ensemble"):
        UncertaintySupervisor(ctl, object(), 1.0, hw.actuator.law, "zero")


def _episode(wam, path, threshold):
    model = _stack()
    hw = default_hardware(wam, seed=3, noise=True)
    ens = EnsembleDynamics(model)
    ref = wam_reference()
    ctl = UncertaintySupervisor(
        InverseDynamicsController(ens, hw.actuator.law, ref),
        ens,
        threshold,
        hw.actuator.law,
        "hold",
        WAM_KP,
        WAM_KD,
    )
    with McapLogWriter(path, metadata={"run": {"system": "wam4"}}) as w:
        res = run_episode(wam, ctl, hw, EPISODE_S, writer=w, q0=ref(0.0)[0], deadline_policy="log")
    return res, ctl


def test_supervised_episode_logs_uncertainty_and_the_fallback_and_replays_bit_for_bit(wam, tmp_path):
    rec = tmp_path / "sup.mcap"
    res, ctl = _episode(wam, rec, threshold=1e-9)  # an untrained ensemble: over at once
    log = read_mcap(rec)
    unc = log.topic("/controller/uncertainty")
    assert len(unc) == len(log.topic("/command")) > 0
    assert all(m.payload["uncertainty"] > 0 for m in unc)
    flags = [m.payload["fallback"] for m in unc]
    assert flags[:2] == [False, False] and all(flags[2:])  # persist 3: engaged from the third call
    assert [m.payload["kind"] for m in log.topic("/events")].count("supervisor_fallback") == 1
    assert any(kind == "supervisor_fallback" for _, kind, _ in res.events)
    again = replay(rec, ctl, tmp_path / "rep.mcap")
    assert again.identical and again.n_compared == len(log.topic("/command"))
    rep = read_mcap(tmp_path / "rep.mcap").topic("/controller/uncertainty")
    assert [m.payload for m in rep] == [m.payload for m in unc]


def test_a_high_threshold_never_trips(wam, tmp_path):
    res, ctl = _episode(wam, tmp_path / "free.mcap", threshold=1e9)
    assert ctl.state.fallback_calls == 0 and not any(k == "supervisor_fallback" for _, k, _ in res.events)


# ---------------------------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def wam_ckpt(tmp_path_factory):
    """A 2-seed structured DeLaN of the WAM, one epoch on a small uniform set."""
    from cli_helpers import save_uniform_set

    from learners.training import Trainer, make_config
    from sim.datasets import load_dataset

    d = tmp_path_factory.mktemp("wam_ckpt")
    data = save_uniform_set(d / "wam.npz", system="wam4", samples=256)
    cfg = make_config(
        "wam4", None, model="delan-structured", epochs=1, width=16, depth=2, seeds=[0, 1], progress=False,
        val_every=0,
    )  # fmt: skip
    Trainer(cfg, load_dataset(data).arrays, checkpoint_path=d / "model.ckpt").run()
    return d / "model.ckpt"


def test_cli_records_and_replays_a_supervised_ensemble(tmp_path, capsys, wam_ckpt):
    from cli_helpers import run_cli

    rec = tmp_path / "sup.mcap"
    args = ["--controller", "id", "--model", wam_ckpt, "--ensemble", "--supervise", "1e-9"]
    res = run_cli(capsys, "hil", "record", "--system", "wam4", *args, "--duration", "0.1", "--out", rec)
    assert res.rc == 0, res.err_lines
    log = read_mcap(rec)
    assert (
        log.metadata["run"]["model_ensemble"] == "2" and log.metadata["run"]["supervisor_fallback"] == "hold"
    )
    assert log.topic("/controller/uncertainty")[-1].payload["fallback"] is True
    assert "supervisor_fallback" in [m.payload["kind"] for m in log.topic("/events")]
    res = run_cli(capsys, "hil", "replay", "--in", rec, *args, "--require-identical")
    assert res.rc == 0, res.err_lines


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--model", "analytic", "--ensemble"], "ensemble is the seeds of a checkpoint"),
        (["--supervise", "0.5"], "give --ensemble with --supervise"),
        (["--ensemble", "--seed-index", "1"], "no seed index"),
    ],
)
def test_cli_refuses_an_ensemble_or_supervisor_it_cannot_build(tmp_path, capsys, wam_ckpt, extra, needle):
    from cli_helpers import assert_one_line_error, run_cli

    out = tmp_path / "x.mcap"
    args = ["hil", "record", "--system", "wam4", "--controller", "id", "--model", wam_ckpt, *extra]
    assert_one_line_error(run_cli(capsys, *args, "--duration", "0.1", "--out", out), needle)
    assert not out.exists()
