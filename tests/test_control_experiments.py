"""The control experiments: DeLaN training, sysid from emulator data, the emulator paths, the run folders
(the rigid-body models and the sysid fit have their golden tests in test_sim_rigid_body.py and
test_learners_sysid.py)."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
import torch
from figure_checks import assert_png_shows, assert_png_size, errorbar_series

from experiments import control_report as cr
from experiments import energy_control as ec
from experiments import inverse_dynamics_control as idc
from experiments.control_training import fit_sysid, train_delan
from hil_emulator import TICK_NS
from learners.metrics import PASSIVE_VAR_FLOOR, tau_nmse
from sim import analytic_model, load_system
from sim.rigid_body import rigid_body_model

UNTRAINED_RATIO = 0.1  # analytic tracking MSE must be 10x below an untrained DeLaN's
STAT_RTOL = 1e-12  # a stored mean / std vs the same statistic of its stored per-seed values
ORBIT_RTOL = 1e-9  # the plotted E* orbit's energy vs E* (float64 closed form)
TICK_S = TICK_NS * 1e-9  # one control tick
DEADLINE_US = TICK_NS * 1e-3  # the controller's deadline: one tick
P99_MISS_SHARE = 0.01  # with p99 under the deadline, at most this share of the calls (+ 1) misses it
TINY = dict(collect_s=12.0, chunk_s=12.0, seeds=1, model_seeds=1, epochs=2, width=16, batch_size=256,
            eval_s={"furuta": 7.0, "cartpole": 7.0}, latency_steps=200)  # fmt: skip


@pytest.fixture(scope="module")
def furuta():
    return load_system("furuta")


@pytest.fixture(scope="module")
def wam():
    return load_system("wam4")


def _assert_stats_of_per_seed(stats: dict, n_seeds: int) -> None:
    """``{"mean", "std", "per_seed"}`` holds ``n_seeds`` finite values and their mean and std."""
    per_seed = stats["per_seed"]
    assert len(per_seed) == n_seeds and np.isfinite(per_seed).all()
    assert stats["mean"] == pytest.approx(np.mean(per_seed), rel=STAT_RTOL)
    assert stats["std"] == pytest.approx(np.std(per_seed), rel=STAT_RTOL, abs=0.0)


def _assert_loop_latency(p50_us: float, p99_us: float, misses: int, calls: int) -> None:
    """In-loop controller latency percentiles (µs) agree with the deadline misses of ``calls`` calls."""
    assert np.isfinite([p50_us, p99_us]).all() and 0.0 < p50_us <= p99_us
    if p99_us < DEADLINE_US:
        assert misses <= P99_MISS_SHARE * calls + 1, (misses, calls, p99_us)
    if p50_us > DEADLINE_US:
        assert misses >= calls / 2, (misses, calls, p50_us)


def _assert_episode_timing(episode: dict, eval_s: float) -> None:
    """One swing-up episode: a controller call per tick (no drops), all inside the episode's wall time,
    so half the ticks' worth of p50 latency fits in it."""
    ticks = round(eval_s / TICK_S)
    _assert_loop_latency(
        episode["latency_p50_us"], episode["latency_p99_us"], episode["deadline_misses"], ticks
    )
    assert np.isfinite(episode["wall_s"])
    if episode["stop_reason"] is None:  # every tick ran
        assert ticks / 2 * episode["latency_p50_us"] * 1e-6 <= episode["wall_s"]


def _assert_step_latency(latency: dict, steps: int) -> None:
    """A controller-step benchmark of ``steps`` steps: finite, ordered percentiles (µs)."""
    assert latency["n"] == steps
    for clock in ("wall", "cpu"):
        p50, p99 = latency[f"{clock}_p50_us"], latency[f"{clock}_p99_us"]
        assert np.isfinite([p50, p99]).all() and 0.0 < p50 <= p99, (clock, p50, p99)


# ---------------------------------------------------------------------------------------------- models


def _delan(n=2, continuous=(False, True)):
    """An untrained DeLaN as train_delan builds it: learned friction and a torque scale."""
    from learners.models.actuation import FrictionConfig, wrap_model
    from learners.models.structured import StructuredLagrangian

    inner = StructuredLagrangian(
        n, [3, 4], width=16, depth=2, activation="softplus", continuous=list(continuous), dtype=torch.float64
    )
    friction = FrictionConfig(viscous=True, coulomb=True, v_eps=0.02, sign="tanh3", init_viscous=0.3)
    return wrap_model(inner, friction, tau_scale=2.5e-4)


# ------------------------------------------------------------------------------------------ energy control


def test_ffnn_energy_control_is_not_applicable(furuta):
    out = ec.ffnn_not_applicable(furuta)
    assert out["applicable"] is False
    assert "EnergyNotAvailableError" in out["reason"]


def test_tiny_energy_control_run_writes_documented_files(tmp_path):
    m = ec.run(tmp_path, preset=ec.EnergyPreset("tiny", **TINY), systems=("furuta",), progress=False)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved == json.loads(json.dumps(m, default=float))
    furuta = saved["systems"]["furuta"]
    models = furuta["models"]
    assert set(models) == set(ec.MODELS)
    for name in ("analytic", "sysid", "delan"):
        r, episodes = models[name], models[name]["per_seed"]
        wins = [e["swing_up"] for e in episodes]
        assert r["seeds"] == len(episodes) == TINY["seeds"]
        assert r["successes"] == sum(wins) and r["success_rate"] == sum(wins) / len(wins)
        times = [e["time_to_upright_s"] for e in episodes if e["swing_up"]]
        assert r["time_to_upright_s"]["mean"] == (
            pytest.approx(np.mean(times), rel=STAT_RTOL) if times else None
        )
        assert r["latency_p99_us"] == max(e["latency_p99_us"] for e in episodes)
        assert r["deadline_misses"] == sum(e["deadline_misses"] for e in episodes)
        for e in episodes:
            _assert_episode_timing(e, TINY["eval_s"]["furuta"])
    assert models["ffnn"]["success_rate"] is None and models["ffnn"]["applicable"] is False
    assert models["analytic"]["success_rate"] == 1.0  # the analytic model swings up despite the hardware
    for bench in furuta["step_latency"].values():
        _assert_step_latency(bench, TINY["latency_steps"])
    lat = saved["latency"]
    assert lat["delan_controller_step_p99_us"] == furuta["step_latency"]["delan"]["wall_p99_us"]
    assert lat["delan_controller_step_cpu_p99_us"] == furuta["step_latency"]["delan"]["cpu_p99_us"]
    assert lat["delan_in_loop_p99_us"] == models["delan"]["latency_p99_us"]
    assert lat["deadline_us"] == DEADLINE_US
    data = furuta["data"]
    assert data["recorded_s"] == pytest.approx(sum(c["duration_s"] for c in data["chunks"]))
    assert data["recorded_s"] >= TINY["collect_s"] - TICK_S / 2
    samples = data["train_samples"] + data["test_samples"]
    assert data["train_samples"] == int((1.0 - ec.TEST_FRACTION) * samples)
    assert samples <= round(data["recorded_s"] / TICK_S)  # at most one sample per tick
    portrait = cr.phase_portrait_figure("furuta", dict.fromkeys(("analytic", "sysid", "delan")), saved)
    assert_png_size(tmp_path / "phase_portrait_furuta.png", tuple(portrait.get_size_inches()), cr.FIGURE_DPI)
    report = (tmp_path / "report.md").read_text()
    assert "| ffnn | n/a" in report and "## furuta" in report
    for name in ("analytic", "sysid", "delan"):
        assert f"| {name} | {models[name]['successes']}/{models[name]['seeds']} |" in report


def test_phase_portrait_plots_each_trace_over_the_upright_energy_orbit():
    rng = np.random.default_rng(0)
    trace = {"q": rng.uniform(-7.0, 7.0, (50, 2)), "qd": rng.normal(size=(50, 2))}
    tally = {"analytic": {"successes": 3, "seeds": 4}, "delan": {"successes": 0, "seeds": 4}}
    fig = cr.phase_portrait_figure(
        "furuta", {"analytic": trace, "delan": None}, {"systems": {"furuta": {"models": tally}}}
    )
    with_trace, without = fig.axes
    assert [ax.get_title() for ax in fig.axes] == [
        "furuta / analytic: 3/4 swing-ups",
        "furuta / delan: 0/4 swing-ups",
    ]
    (points,) = with_trace.collections
    np.testing.assert_array_equal(
        points.get_offsets(), np.stack([np.mod(trace["q"][:, 1], 2 * math.pi), trace["qd"][:, 1]], -1)
    )
    assert len(without.collections) == 0  # no trace, no points
    an = analytic_model("furuta")
    _, v = an.energy(np.array([[0.0, 0.0], [0.0, math.pi]]), np.zeros((2, 2)))
    e_up = v[1] - v[0]  # E*: the upright pendulum at rest, above hanging at rest
    for ax in fig.axes:
        upper, lower = ax.lines
        angle, speed = upper.get_xdata(), upper.get_ydata()
        np.testing.assert_array_equal(lower.get_ydata(), -speed)
        kin, pot = an.energy(
            np.stack([np.zeros_like(angle), angle], -1), np.stack([np.zeros_like(speed), speed], -1)
        )
        np.testing.assert_allclose(kin + pot - v[0], e_up, rtol=ORBIT_RTOL)  # the arm at rest on the orbit
        assert angle.min() == 0.0 and angle.max() == pytest.approx(2 * math.pi)


def test_sysid_from_emulator_data_swings_up_the_furuta_pendulum(furuta, tmp_path):
    preset = ec.EnergyPreset("t", collect_s=20.0, chunk_s=20.0, seeds=3, eval_s={"furuta": 8.0})
    train, test, _ = ec.collect(furuta, preset, tmp_path)
    sysid = fit_sysid("furuta", train).dynamics(0)
    assert tau_nmse(sysid, test, PASSIVE_VAR_FLOOR) < 0.2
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
    delan = model.dynamics(0)
    wins = sum(ec.swing_up_episode(furuta, delan, preset, s)["swing_up"] for s in range(3))
    assert wins >= 2


# ---------------------------------------------------------------------------------------------- ID control


def test_analytic_tracking_is_far_better_than_an_untrained_model(wam):
    preset = idc.IdPreset("t", eval_s=2.0)
    plant = rigid_body_model(wam)
    untrained = _delan(4, (False,) * 4).dynamics(0)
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
            for r in tr[model].values():
                _assert_stats_of_per_seed(r["mse_joint"], preset.seeds)
                _assert_stats_of_per_seed(r["mse_motor"], preset.seeds)
                if var == "none":  # a rigid drive: the motor side is the joint side
                    assert r["mse_motor"] == r["mse_joint"]
                else:  # the cable stretch separates them
                    assert r["mse_motor"]["per_seed"] != r["mse_joint"]["per_seed"]
                assert r["safety_stops"] == len(r["stop_reasons"])
                calls = preset.seeds * round(preset.eval_s / TICK_S)  # at most: a safety stop ends a run
                _assert_loop_latency(r["latency_p50_us"], r["latency_p99_us"], r["deadline_misses"], calls)
    lat = saved["latency"]
    assert set(lat) == {"analytic", "ffnn", "delan", "deadline_us"} and lat["deadline_us"] == DEADLINE_US
    for model in ("analytic", "ffnn", "delan"):
        _assert_step_latency(lat[model], preset.latency_steps)
    nominal = saved["variants"]["none"]["tracking"]

    def mse(model, scale):
        return nominal[model][scale]["mse_joint"]["mean"]

    found = saved["findings"]
    assert found["delan_extrapolates_better_than_ffnn"] == (mse("delan", "2x") < mse("ffnn", "2x"))
    assert found["delan_better_than_ffnn_at_train_velocity"] == (mse("delan", "1x") < mse("ffnn", "1x"))
    assert found["delan_growth"] == pytest.approx(mse("delan", "2x") / mse("delan", "1x"), rel=STAT_RTOL)
    fig = cr.tracking_figure(saved)
    for ax, var in zip(fig.axes, saved["variants"], strict=True):
        key = "mse_joint" if var == "none" else "mse_motor"  # what the controller sees
        series = errorbar_series(ax)
        assert list(series) == list(idc.MODELS)
        for model, (x, y, ends) in series.items():
            stats = [saved["variants"][var]["tracking"][model][s][key] for s in ("1x", "2x")]
            assert x == [1.0, 2.0]
            assert y == [st["mean"] for st in stats]
            assert ends == [(st["mean"] - st["std"], st["mean"] + st["std"]) for st in stats]
    assert_png_shows(tmp_path / "tracking_mse.png", fig, cr.FIGURE_DPI)
    assert "model violation `motor_encoder`" in (tmp_path / "report.md").read_text()


def test_motor_side_link_sees_the_cable_stretch(wam):
    hw = idc._hardware(wam, 0, "none")
    link = idc.MotorSideLink(hw.link, idc.CABLE_STIFFNESS)
    tau = np.array([10.0, -8.0, 4.0, 15.0])  # the plant's tau port: the torque applied over the last tick
    q = np.array([0.1, 0.2, 0.3, 1.0])
    s = link.update(0, {"q": q, "qd": np.zeros(4), "tau": tau})
    np.testing.assert_allclose(s["y"], q + tau / np.asarray(idc.CABLE_STIFFNESS), atol=1e-4)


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


def test_tiny_id_control_run_with_an_ensemble_reports_the_supervisor_and_calibration(tmp_path):
    """With two DeLaN seeds the run also tracks with their ensemble mean and under the uncertainty
    supervisor (threshold from the spread's calibration on the 1x test split), reports the time spent
    in the fallback beside the threshold, and the spread's calibration on the 1x test split, a 2x
    recording and both mixed."""
    preset = idc.IdPreset(
        "tiny",
        collect_s=4.0,
        eval_s=1.0,
        seeds=1,
        model_seeds=2,
        epochs={"ffnn": 2, "delan": 2},
        width=16,
        scales=(1.0, 2.0),
        violations=("none",),
        latency_steps=200,
    )
    idc.run(tmp_path, preset=preset, progress=False, models=("analytic", "delan"))
    saved = json.loads((tmp_path / "metrics.json").read_text())
    tr = saved["variants"]["none"]["tracking"]
    assert set(tr) == {"analytic", "delan", "delan-ensemble", "delan-supervised"}
    for r in tr["delan-supervised"].values():
        _assert_stats_of_per_seed(r["fallback_s"], preset.seeds)
        assert 0.0 <= r["fallback_s"]["mean"] <= preset.eval_s and r["threshold"] > 0
    assert "fallback_s" not in tr["delan-ensemble"]["1x"]
    _assert_step_latency(saved["latency"]["delan-ensemble"], preset.latency_steps)
    report = (tmp_path / "report.md").read_text()
    assert "Uncertainty supervisor" in report and "delan-supervised: time in fallback" in report
    assert "| delan-ensemble MSE, no supervisor |" in report
    assert "| delan-ensemble | " in report.split("## Controller-step latency")[1]
    cal = saved["variants"]["none"]["calibration"]
    assert set(cal) == {"delan"} and set(cal["delan"]) == {"1x", "2x", "1x+2x"}
    sizes = {k: c["samples"] for k, c in cal["delan"].items()}
    assert sizes["1x+2x"] == sizes["1x"] + sizes["2x"] > 0
    for c in cal["delan"].values():
        assert 0.0 <= c["auroc"] <= 1.0 and -1.0 <= c["spearman"] <= 1.0 and c["mean_spread"] > 0
    assert "Ensemble calibration (2 seeds)" in report
    assert "| delan | " in report.split("Ensemble calibration")[1]
