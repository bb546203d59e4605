"""The control experiments: models (sysid, WAM RNEA, numpy DeLaN), the emulator paths, the run folders."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch

from experiments import energy_control as ec
from experiments import inverse_dynamics_control as idc
from experiments.control_models import (
    FrictionDelan,
    NumpyDelan,
    Q2SysId,
    WamFast,
    WamRigidBody,
    tau_nmse,
    train_delan,
)
from sim import load_system

NEWTON_RTOL = 1e-5  # Newton evaluates in float32
NUMPY_DELAN_ATOL = 1e-9  # float64 torch reference vs numpy forward mode
FAST_ATOL = 1e-10  # scalar-Python RNEA vs batched numpy RNEA
SYSID_RTOL = 1e-6  # noise-free data: the regression recovers the closed-form constants
UNTRAINED_RATIO = 0.1  # analytic tracking MSE must be 10x below an untrained DeLaN's
TINY = dict(collect_s=12.0, chunk_s=12.0, seeds=1, model_seeds=1, epochs=2, width=16, batch_size=256,
            eval_s={"furuta": 7.0, "cartpole": 7.0}, latency_steps=200)  # fmt: skip


@pytest.fixture(scope="module")
def furuta():
    return load_system("furuta")


@pytest.fixture(scope="module")
def wam():
    return load_system("wam4")


def _states(n, B=12, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.5, 1.5, (B, n)), rng.normal(size=(B, n)), rng.normal(size=(B, n))


# ---------------------------------------------------------------------------------------------- models


@pytest.mark.parametrize("what", ["mass_matrix", "gravity", "inverse", "kinetic"])
def test_wam_rnea_matches_newton(wam, what):
    q, qd, qdd = _states(4)
    m = WamRigidBody()
    if what == "inverse":
        ref, got = wam.inverse(q, qd, qdd), m.inverse(q, qd, qdd)
    elif what == "kinetic":
        ref, got = wam.energy(q, qd)[0], m.energy(q, qd)[0]
    else:
        ref, got = getattr(wam, what)(q), getattr(m, what)(q)
    np.testing.assert_allclose(got, ref, rtol=NEWTON_RTOL, atol=NEWTON_RTOL * np.abs(ref).max())


def test_wam_potential_matches_newton_up_to_a_constant(wam):
    q, qd, _ = _states(4)
    dv = wam.energy(q, qd)[1] - WamRigidBody().energy(q, qd)[1]
    assert np.ptp(dv) < NEWTON_RTOL * 100


@pytest.mark.parametrize("what", ["mass_matrix", "inverse", "forward"])
def test_wam_fast_path_equals_batched(what):
    q, qd, x = _states(4, B=3, seed=1)
    theta = WamRigidBody().theta.copy()
    theta[40:] = [0.3, 0.2, 0.1, 0.05, 0.5, 0.4, 0.3, 0.2]  # friction on
    a, b = WamRigidBody(theta), WamFast(theta)
    args = (q,) if what == "mass_matrix" else (q, qd, x)
    np.testing.assert_allclose(getattr(b, what)(*args), getattr(a, what)(*args), atol=FAST_ATOL)


def test_wam_regressor_is_linear_in_theta():
    q, qd, qdd = _states(4, B=5, seed=2)
    m = WamRigidBody()
    np.testing.assert_allclose(m.regressor(q, qd, qdd) @ m.theta, m.inverse(q, qd, qdd), atol=1e-12)


def test_wam_sysid_fit_reproduces_noise_free_torques():
    theta = WamRigidBody().theta.copy()
    theta[40:] = [0.3, 0.2, 0.1, 0.05, 0.5, 0.4, 0.3, 0.2]
    theta[:40] *= 1.1  # off the nominal prior
    q, qd, qdd = _states(4, B=300, seed=5)
    tau = WamRigidBody(theta).inverse(q, qd, qdd)
    fit = WamFast.fit({"q": q, "qd": qd, "qdd": qdd, "tau": tau}, ridge=1e-12)
    qs, vs, acc = (x[:3] for x in (q, qd, qdd))  # the fitted WamFast's scalar path at B = 3
    np.testing.assert_allclose(fit.inverse(qs, vs, acc), tau[:3], atol=SYSID_RTOL * np.abs(tau).max())


def test_q2_sysid_recovers_the_furuta_constants(furuta):
    an = furuta.analytic()
    q, qd, qdd = _states(2, B=400, seed=3)
    q[:, 1] *= 2.0
    tau = an.inverse(q, qd, qdd)
    fit = Q2SysId.fit({"q": q, "qd": qd, "qdd": qdd, "tau": tau}, ridge=0.0)
    np.testing.assert_allclose(
        fit.inverse(q, qd, qdd), tau, rtol=SYSID_RTOL, atol=SYSID_RTOL * np.abs(tau).max()
    )
    _, v = fit.energy(np.array([[0.0, 0.0], [0.0, math.pi]]), np.zeros((2, 2)))
    _, v_true = an.energy(np.array([[0.0, 0.0], [0.0, math.pi]]), np.zeros((2, 2)))
    assert v[1] - v[0] == pytest.approx(v_true[1] - v_true[0], rel=SYSID_RTOL)


def _delan(n=2, continuous=(False, True)):
    from learners.models.structured import StructuredLagrangian

    inner = StructuredLagrangian(
        n, [3, 4], width=16, depth=2, activation="softplus", continuous=list(continuous), dtype=torch.float64
    )
    model = FrictionDelan(inner, tau_scale=2.5e-4, friction=True)
    with torch.no_grad():
        model.raw_d.fill_(-1.0)
        model.raw_f.fill_(-2.0)
    return model


@pytest.mark.parametrize("what", ["inverse", "forward", "mass_matrix", "gravity", "coriolis", "energy"])
def test_numpy_delan_equals_torch_model(what):
    model = _delan()
    q, qd, x = _states(2, B=6, seed=4)
    ref, got = model.dynamics(1), NumpyDelan(model, 1)
    if what == "forward":
        x = x * 1e-3  # torques of the model's scale
    args = {"mass_matrix": (q,), "gravity": (q,), "coriolis": (q, qd), "energy": (q, qd)}.get(
        what, (q, qd, x)
    )
    a, b = getattr(ref, what)(*args), getattr(got, what)(*args)
    for u, v in zip(a, b, strict=True) if what == "energy" else [(a, b)]:
        np.testing.assert_allclose(v, u, atol=NUMPY_DELAN_ATOL * max(1.0, np.abs(u).max()))


# ------------------------------------------------------------------------------------------ energy control


def test_ffnn_energy_control_is_not_applicable(furuta):
    out = ec.ffnn_not_applicable(furuta)
    assert out["applicable"] is False
    assert "EnergyNotAvailableError" in out["reason"]


def test_tiny_energy_control_run_writes_documented_files(tmp_path):
    m = ec.run(tmp_path, preset=ec.EnergyPreset("tiny", **TINY), systems=("furuta",), progress=False)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    models = saved["systems"]["furuta"]["models"]
    assert set(models) == set(ec.MODELS)
    for name in ("analytic", "sysid", "delan"):
        assert {"success_rate", "time_to_upright_s", "latency_p99_us", "per_seed"} <= set(models[name])
    assert models["ffnn"]["success_rate"] is None and models["ffnn"]["applicable"] is False
    assert models["analytic"]["success_rate"] == 1.0  # the analytic model swings up despite the hardware
    assert saved["latency"]["delan_controller_step_p99_us"] > 0
    assert (tmp_path / "phase_portrait_furuta.png").stat().st_size > 1000
    report = (tmp_path / "report.md").read_text()
    assert "| ffnn | n/a" in report and "## furuta" in report
    assert m["systems"]["furuta"]["data"]["train_samples"] > 1000


def test_sysid_from_emulator_data_swings_up_the_furuta_pendulum(furuta, tmp_path):
    preset = ec.EnergyPreset("t", collect_s=20.0, chunk_s=20.0, seeds=3, eval_s={"furuta": 8.0})
    train, test, _ = ec.collect(furuta, preset, tmp_path)
    sysid = Q2SysId.fit(train)
    assert tau_nmse(sysid, test) < 0.2
    wins = sum(ec.swing_up_episode(furuta, sysid, preset, s)["swing_up"] for s in range(3))
    assert wins >= 2


@pytest.mark.slow
def test_delan_from_emulator_data_swings_up_the_furuta_pendulum(furuta, tmp_path):
    preset = ec.EnergyPreset("t", collect_s=30.0, chunk_s=15.0, seeds=3, eval_s={"furuta": 9.0})
    train, _, _ = ec.collect(furuta, preset, tmp_path)
    sub = {k: v[::2] for k, v in train.items()}
    model, _ = train_delan(
        "furuta", sub, [0], 60, width=64, lr=5e-3, batch_size=256, continuous=[False, True]
    )
    delan = NumpyDelan(model, 0)
    wins = sum(ec.swing_up_episode(furuta, delan, preset, s)["swing_up"] for s in range(3))
    assert wins >= 2


# ---------------------------------------------------------------------------------------------- ID control


def test_analytic_tracking_is_far_better_than_an_untrained_model(wam):
    preset = idc.IdPreset("t", eval_s=2.0)
    plant = WamFast()
    untrained = NumpyDelan(_delan(4, (False,) * 4), 0)
    good = idc.track(wam, plant, plant, 1.0, 0, preset, "none")
    bad = idc.track(wam, plant, untrained, 1.0, 0, preset, "none")
    assert good["stop_reason"] is None
    assert good["mse_joint"] < UNTRAINED_RATIO * bad["mse_joint"]


def test_tiny_id_control_run_writes_documented_files(tmp_path):
    epochs = {"ffnn": 2, "delan": 2}
    preset = idc.IdPreset(
        "tiny",
        collect_s=4.0,
        eval_s=1.0,
        seeds=1,
        model_seeds=1,
        epochs=epochs,
        width=16,
        scales=(1.0, 2.0),
        latency_steps=200,
    )
    idc.run(tmp_path, preset=preset, progress=False)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert set(saved["variants"]) == set(idc.VIOLATIONS)
    for var in idc.VIOLATIONS:
        tr = saved["variants"][var]["tracking"]
        assert set(tr) == set(idc.MODELS)
        for model in idc.MODELS:
            assert set(tr[model]) == {"1x", "2x"}
            assert tr[model]["1x"]["mse_joint"]["mean"] >= 0.0 and "mse_motor" in tr[model]["1x"]
    assert saved["latency"]["delan"]["cpu_p99_us"] > 0
    assert "delan_extrapolates_better_than_ffnn" in saved["findings"]
    assert (tmp_path / "tracking_mse.png").stat().st_size > 1000
    assert "model violation `motor_encoder`" in (tmp_path / "report.md").read_text()


def test_motor_side_link_sees_the_cable_stretch(wam):
    hw = idc._hardware(wam, 0, "none")
    link = idc.MotorSideLink(hw.link, hw.actuator, idc.CABLE_STIFFNESS)
    hw.actuator.u_held = np.array([10.0, -8.0, 4.0, 100.0])  # the last one saturates at 15 N m
    q = np.array([0.1, 0.2, 0.3, 1.0])
    s = link.push(0, q, np.zeros(4))
    tau = np.clip(hw.actuator.u_held, -hw.actuator.u_max, hw.actuator.u_max)
    np.testing.assert_allclose(s.q, q + tau / np.asarray(idc.CABLE_STIFFNESS), atol=1e-4)


def test_reference_scales_velocity():
    r1, r3 = idc.reference("test", 1.0), idc.reference("test", 3.0)
    np.testing.assert_allclose(r3(0.7)[1], 3.0 * r1(2.1)[1], rtol=1e-12)


# ---------------------------------------------------------------------------------------------- CLI


def test_cli_registers_both_experiments():
    from experiments.cmd_reproduce_control import register_control

    p = argparse.ArgumentParser()
    register_control(p.add_subparsers(dest="experiment"))
    a = p.parse_args(["energy-control", "--quick", "--out", "x", "--systems", "furuta"])
    b = p.parse_args(["inverse-dynamics-control", "--out", "y", "--violation", "motor_encoder"])
    assert a.quick and a.systems == "furuta" and callable(a.func)
    assert b.violation == "motor_encoder" and callable(b.func)


def test_cli_rejects_an_unknown_system():
    from experiments.cmd_reproduce_control import _energy_control
    from sim.errors import DelanError

    with pytest.raises(DelanError, match="unknown system"):
        _energy_control(
            argparse.Namespace(systems="pendulum2", seeds=None, out="x", quick=True, no_progress=True)
        )
