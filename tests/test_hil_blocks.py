"""Emulator blocks: encoder, sensor link, velocity filter, actuator, stick-slip friction, safety, clock."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil_emulator.blocks import (
    DT,
    Actuator,
    DeadlineClock,
    Encoder,
    Safety,
    SensorLink,
    StickSlipFriction,
    VelocityFilter,
    counts_per_rev,
)
from hil_emulator.errors import HilConfigError
from hil_emulator.mcap_io import TICK_NS
from hil_emulator.plant import FAST_FIT_RTOL, FastQ2Model, Plant
from sim import load_system
from sim import robots as R

ENCODERS = {  # system -> resolution per joint (rad or m per count)
    "qube": [counts_per_rev(2048), counts_per_rev(2048)],
    "ip02": [2.275e-5, counts_per_rev(4096)],
    "wam": [counts_per_rev(4096 * 40)] * 4,
}
FILTER_RTOL = 1e-9  # ramp velocity after 0.8 s of the 50 rad/s filter
HOLD_TICKS = 500  # 1 s at rest under a sub-breakaway force
BREAKAWAY_MIN_MOVE = 1e-3  # rad or m moved in 1 s above breakaway


@pytest.fixture(scope="module")
def models():
    return {name: load_system(name).analytic() for name in ("furuta", "cartpole", "pendulum2")}


@pytest.mark.parametrize("name", sorted(ENCODERS))
@pytest.mark.parametrize("noise", [False, True])
def test_quantiser_outputs_integer_counts(name, noise):
    res = np.array(ENCODERS[name])
    enc = Encoder(res, noise_std=res * 3 if noise else None, seed=3)
    rng = np.random.default_rng(0)
    for q in rng.uniform(-7, 7, size=(200, len(res))):
        c = enc.counts(q)
        assert c.dtype == np.int64
        y = enc.position(c)
        np.testing.assert_array_equal(np.rint(y / res).astype(np.int64), c)
        if not noise:
            assert (np.abs(y - q) <= res / 2 + 1e-15).all()


def test_encoder_bias_is_a_calibration_offset():
    res = np.array(ENCODERS["qube"])
    enc = Encoder(res, bias=np.array([0.1, -0.2]))
    y = enc.position(enc.counts(np.zeros(2)))
    assert np.abs(y - [0.1, -0.2]).max() <= res[0] / 2


def test_sensor_link_delay_keeps_sample_stamps():
    link = SensorLink(Encoder(np.array([1e-3])), delay_ticks=3)
    out = [link.push(k, np.array([k * 1e-2]), np.zeros(1)) for k in range(10)]
    assert out[:3] == [None, None, None]
    for k in range(3, 10):
        assert out[k].tick == k and out[k].stamp_ns == (k - 3) * TICK_NS
        assert out[k].counts[0] == (k - 3) * 10


def test_sensor_link_drops_and_jitter():
    link = SensorLink(Encoder(np.array([1e-6])), drop_prob=0.2, jitter_ns=50_000, seed=5)
    out = [link.push(k, np.array([1.0]), np.array([2.0])) for k in range(2000)]
    got = [s for s in out if s is not None]
    assert 0.15 < 1 - len(got) / 2000 < 0.25
    d = np.array([s.stamp_ns - s.tick * TICK_NS for s in got])
    assert np.abs(d).max() <= TICK_NS // 2 and 40_000 < d.std() < 60_000
    # the sample is taken at the jittered time: q(t + d) = q + qd d, within one count
    q = np.array([s.q[0] for s in got])
    assert np.abs(q - (1.0 + 2.0 * d * 1e-9)).max() <= 1e-6


def test_velocity_filter_tracks_a_ramp():
    f = VelocityFilter(2, omega=50.0)
    assert (f.update(0, np.zeros(2)) == 0).all()
    for k in range(1, 400):
        v = f.update(k * TICK_NS, np.array([0.5, -2.0]) * k * DT)
    np.testing.assert_allclose(v, [0.5, -2.0], rtol=FILTER_RTOL)


def test_velocity_filter_matches_continuous_first_order_lag():
    """Tustin is exact for the filter's steady state on a ramp; its step response matches
    w exp(-w t) sampled (the velocity estimate of a position step)."""
    f = VelocityFilter(1, omega=50.0)
    f.update(0, np.zeros(1))
    out = np.array([f.update(k * TICK_NS, np.ones(1))[0] for k in range(1, 60)])
    t = np.arange(1, 60) * DT
    # discrete impulse response of the Tustin filter against the continuous one (area ~ 1)
    assert abs(out.sum() * DT - 1.0) < 0.05
    assert np.abs(out[5:] - 50.0 * np.exp(-50.0 * (t[5:] - DT / 2))).max() < 0.05 * out[0]


def test_dc_motor_law_saturation_and_dead_band():
    act = Actuator("dc_motor", (0,), 2, u_max=5.0, dead_band=0.2)
    act.command(np.array([9.0]))
    u = act.tick()
    assert u[0] == pytest.approx(4.8)
    tau = act.force(u, [3.0, 0.0])
    assert tau[0] == pytest.approx(0.042 * (4.8 - 0.042 * 3.0) / 8.4, rel=1e-12) and tau[1] == 0.0
    act.command(np.array([0.1]))
    assert act.tick()[0] == 0.0


def test_ip02_stall_force_matches_the_system_limit():
    act = Actuator("ip02", (0,), 2, u_max=24.0)
    assert act.force(np.array([24.0]), [0.0, 0.0])[0] == pytest.approx(R.CP_FORCE_LIMIT, rel=1e-3)


@pytest.mark.parametrize("kind", ["torque", "dc_motor", "ip02"])
def test_actuator_inverse_round_trips(kind):
    act = Actuator(kind, (0,), 2, u_max=1e9)
    qd = np.array([0.7, -1.0])
    u = act.invert(np.array([0.01, 0.0]), qd)
    assert act.force(u, qd)[0] == pytest.approx(0.01, rel=1e-12)


def test_actuator_delay_in_ticks():
    act = Actuator("torque", (0,), 1, u_max=10.0, delay_ticks=2)
    outs = []
    for k in range(5):
        act.command(np.array([float(k + 1)]))
        outs.append(float(act.tick()[0]))
    assert outs == [0.0, 0.0, 1.0, 2.0, 3.0]


@pytest.mark.parametrize("name", ["furuta", "cartpole"])
def test_fast_plant_model_matches_the_analytic_model(models, name):
    fast = FastQ2Model.identify(models[name])
    assert fast is not None
    rng = np.random.default_rng(1)
    q, qd, tau = rng.normal(size=(3, 50, 2)) * 2
    ref = models[name].forward(q, qd, tau)
    got = np.array([fast.forward1(q[i], qd[i], tau[i]) for i in range(50)])
    np.testing.assert_allclose(got, ref, rtol=FAST_FIT_RTOL, atol=FAST_FIT_RTOL * np.abs(ref).max())


def test_fast_plant_model_refuses_other_forms(models):
    assert FastQ2Model.identify(models["pendulum2"]) is None


def _hold_plant(model, joint: int, force: float, fast: bool, fs: float):
    friction = StickSlipFriction(F_s=[fs, 0.0], F_c=[0.7 * fs, 0.0], v_s=[0.05, 0.1]) if joint == 0 else None
    plant = Plant(model, np.zeros(2), np.zeros(2), substeps=2, friction=friction, fast=fast)
    act = Actuator("torque", (0,), 2, u_max=1e9)
    for _ in range(HOLD_TICKS):
        plant.step(act, np.array([force]), DT)
    return plant


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize(("name", "fs"), [("furuta", 1.5e-3), ("cartpole", 1.2)])
def test_stiction_holds_under_breakaway(models, name, fs, fast):
    plant = _hold_plant(models[name], 0, 0.8 * fs, fast, fs)
    assert plant.q[0] == 0.0 and plant.qd[0] == 0.0  # exactly at rest, no creep
    assert plant.stuck[0]


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize(("name", "fs"), [("furuta", 1.5e-3), ("cartpole", 1.2)])
def test_stiction_breaks_away_above_breakaway(models, name, fs, fast):
    plant = _hold_plant(models[name], 0, 1.3 * fs, fast, fs)
    assert plant.q[0] > BREAKAWAY_MIN_MOVE and not plant.stuck[0]


def test_stiction_holds_a_coupled_joint_while_the_other_swings(models):
    """The Furuta arm stays put while the pendulum swings (the stuck force includes the coupling)."""
    fr = StickSlipFriction(F_s=[5e-3, 0.0], F_c=[3e-3, 0.0], v_s=[0.05, 0.1])
    plant = Plant(models["furuta"], np.array([0.0, 0.3]), np.zeros(2), friction=fr)
    act = Actuator("torque", (0,), 2, u_max=1.0)
    for _ in range(HOLD_TICKS):
        plant.step(act, np.zeros(1), DT)
    assert plant.q[0] == 0.0 and abs(plant.q[1]) > 0.05


def test_slip_friction_is_stribeck():
    fr = StickSlipFriction(F_s=[2.0], F_c=[1.0], v_s=[0.1])
    f = fr.slip(np.array([1e-4]))[0], fr.slip(np.array([0.1]))[0], fr.slip(np.array([-5.0]))[0]
    assert f[0] == pytest.approx(-2.0, rel=1e-5)
    assert f[1] == pytest.approx(-(1.0 + math.exp(-1.0)))
    assert f[2] == pytest.approx(1.0)


def test_friction_rejects_bad_parameters():
    with pytest.raises(HilConfigError):
        StickSlipFriction(F_s=[1.0], F_c=[2.0], v_s=[0.1])


def _safety(**kw):
    return Safety(
        q_limits=np.array([[-1.0, 1.0], [-np.inf, np.inf]]),
        qd_limits=np.array([5.0, 10.0]),
        u_limits=np.array([2.0]),
        joint_names=("arm", "pole"),
        **kw,
    )


@pytest.mark.parametrize(
    ("q", "qd", "u", "words"),
    [
        ([1.5, 0.0], [0.0, 0.0], None, "position limit: arm"),
        ([0.0, 9.0], [0.0, 11.0], None, "velocity limit: |pole'|"),
        ([np.nan, 0.0], [0.0, 0.0], None, "not finite"),
        ([0.0, 100.0], [4.9, -9.9], [1.9], None),
    ],
)
def test_safety_reasons(q, qd, u, words):
    reason = _safety().check(np.array(q), np.array(qd), None if u is None else np.array(u))
    assert (reason is None) if words is None else (words in reason)


def test_safety_command_limit_only_when_enabled():
    assert _safety().check(np.zeros(2), np.zeros(2), np.array([3.0])) is None
    assert "command limit" in _safety(stop_on_command_limit=True).check(
        np.zeros(2), np.zeros(2), np.array([3.0])
    )


def test_deadline_clock_counts_misses():
    clock = DeadlineClock()
    assert not clock.record(1_999_999) and clock.record(2_000_001)
    assert clock.misses == 1 and clock.latency_us()["max_us"] == pytest.approx(2000.001)
    with pytest.raises(HilConfigError):
        DeadlineClock(policy="retry")
