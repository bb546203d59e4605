"""Emulator blocks: encoder, sensor link, velocity filter, actuator, stick-slip friction, safety, clock;
the block protocol (declared ports, explicit state, reset)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil_emulator.blocks import (
    DT,
    Actuator,
    Encoder,
    MotorLaw,
    Safety,
    SensorLink,
    StickSlipFriction,
    VelocityFilter,
    counts_per_rev,
)
from hil_emulator.clock import ControllerClock, LatencyModel
from hil_emulator.errors import HilConfigError
from hil_emulator.mcap_io import TICK_NS
from hil_emulator.plant import Plant
from hil_emulator.protocol import Block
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
    """Per system the plant models: sim's rigid-body model (the single-state Warp path) and the
    closed form (a generic DynamicsModel: the batched numpy path)."""
    from sim.rigid_body import rigid_body_model

    out = {}
    for name in ("furuta", "cartpole"):
        system = load_system(name)
        out[name] = {"rigid-body": rigid_body_model(system), "closed-form": system.analytic()}
    return out


@pytest.mark.parametrize("name", sorted(ENCODERS))
@pytest.mark.parametrize("noise", [False, True])
def test_quantiser_outputs_integer_counts(name, noise):
    res = np.array(ENCODERS[name])
    enc = Encoder(res, noise_std=res * 3 if noise else None, seed=3)
    rng = np.random.default_rng(0)
    for q in rng.uniform(-7, 7, size=(200, len(res))):
        out = enc.update(0, {"q": q})
        c, y = out["counts"], out["y"]
        assert c.dtype == np.int64
        np.testing.assert_array_equal(np.rint(y / res).astype(np.int64), c)
        if not noise:
            assert (np.abs(y - q) <= res / 2 + 1e-15).all()


def test_encoder_bias_is_a_calibration_offset():
    res = np.array(ENCODERS["qube"])
    enc = Encoder(res, bias=np.array([0.1, -0.2]))
    y = enc.update(0, {"q": np.zeros(2)})["y"]
    assert np.abs(y - [0.1, -0.2]).max() <= res[0] / 2


def _link_run(link, ticks: int, q, qd) -> list[dict]:
    """The link's output ports over ``ticks`` ticks (``q``, ``qd``: functions of the tick)."""
    return [link.update(k, {"q": q(k), "qd": qd(k)}) for k in range(ticks)]


def test_sensor_link_delay_keeps_sample_stamps():
    link = SensorLink(Encoder(np.array([1e-3])), delay_ticks=3)
    out = _link_run(link, 10, lambda k: np.array([k * 1e-2]), lambda k: np.zeros(1))
    assert [s["delivered"] for s in out[:3]] == [False, False, False]
    for k in range(3, 10):
        assert out[k]["delivered"] and out[k]["stamp_ns"] == (k - 3) * TICK_NS
        assert out[k]["counts"][0] == (k - 3) * 10


def _delivered(out: list[dict]) -> list[tuple[int, dict]]:
    return [(k, s) for k, s in enumerate(out) if s["delivered"]]


def test_sensor_link_drops_and_jitter():
    link = SensorLink(Encoder(np.array([1e-6])), drop_prob=0.2, jitter_ns=50_000, seed=5)
    got = _delivered(_link_run(link, 2000, lambda k: np.array([1.0]), lambda k: np.array([2.0])))
    assert 0.15 < 1 - len(got) / 2000 < 0.25
    d = np.array([s["stamp_ns"] - k * TICK_NS for k, s in got])
    assert np.abs(d).max() <= TICK_NS // 2 and 40_000 < d.std() < 60_000
    # the sample is taken at the jittered time: q(t + d) = q + qd d, within one count
    q = np.array([s["y"][0] for _, s in got])
    assert np.abs(q - (1.0 + 2.0 * d * 1e-9)).max() <= 1e-6


def test_sensor_link_reset_replays_the_same_samples():
    """reset() re-seeds the generators and empties the delay line: the same inputs give the same
    samples again (the episode is re-runnable from its seed)."""
    enc = Encoder(np.array([1e-4, 1e-4]), noise_std=np.array([1e-3, 1e-3]), seed=2)
    link = SensorLink(enc, delay_ticks=2, drop_prob=0.3, jitter_ns=30_000, seed=9)
    q, qd = (lambda k: np.array([0.01 * k, -0.02 * k])), (lambda k: np.array([0.5, -1.0]))
    first = _link_run(link, 200, q, qd)
    link.reset()
    again = _link_run(link, 200, q, qd)
    assert [(s["delivered"], s["stamp_ns"], s["counts"].tolist()) for s in first] == [
        (s["delivered"], s["stamp_ns"], s["counts"].tolist()) for s in again
    ]


def test_velocity_filter_tracks_a_ramp():
    f = VelocityFilter(2, omega=50.0)
    assert (f.update(0, {"stamp_ns": 0, "y": np.zeros(2)})["v"] == 0).all()
    for k in range(1, 400):
        v = f.update(k, {"stamp_ns": k * TICK_NS, "y": np.array([0.5, -2.0]) * k * DT})["v"]
    np.testing.assert_allclose(v, [0.5, -2.0], rtol=FILTER_RTOL)


def test_velocity_filter_matches_continuous_first_order_lag():
    """Tustin is exact for the filter's steady state on a ramp; its step response matches
    w exp(-w t) sampled (the velocity estimate of a position step)."""
    f = VelocityFilter(1, omega=50.0)
    f.update(0, {"stamp_ns": 0, "y": np.zeros(1)})
    out = np.array([f.update(k, {"stamp_ns": k * TICK_NS, "y": np.ones(1)})["v"][0] for k in range(1, 60)])
    t = np.arange(1, 60) * DT
    # discrete impulse response of the Tustin filter against the continuous one (area ~ 1)
    assert abs(out.sum() * DT - 1.0) < 0.05
    assert np.abs(out[5:] - 50.0 * np.exp(-50.0 * (t[5:] - DT / 2))).max() < 0.05 * out[0]


def test_dc_motor_law_saturation_and_dead_band():
    act = Actuator("dc_motor", (0,), 2, u_max=5.0, dead_band=0.2)
    u = act.update(0, {"u": np.array([9.0])})["u_eff"]
    assert u[0] == pytest.approx(4.8)
    tau = act.law.force(u, [3.0, 0.0])
    assert tau[0] == pytest.approx(0.042 * (4.8 - 0.042 * 3.0) / 8.4, rel=1e-12) and tau[1] == 0.0
    assert act.update(1, {"u": np.array([0.1])})["u_eff"][0] == 0.0


def test_ip02_stall_force_matches_the_system_limit():
    law = MotorLaw.of_kind("ip02", (0,), 2)
    assert law.force(np.array([24.0]), [0.0, 0.0])[0] == pytest.approx(R.CP_FORCE_LIMIT, rel=1e-3)


@pytest.mark.parametrize("kind", ["torque", "dc_motor", "ip02"])
def test_motor_law_inverse_round_trips(kind):
    law = MotorLaw.of_kind(kind, (0,), 2)
    qd = np.array([0.7, -1.0])
    u = law.invert(np.array([0.01, 0.0]), qd)
    assert law.force(u, qd)[0] == pytest.approx(0.01, rel=1e-12)


def test_actuator_delay_in_ticks():
    act = Actuator("torque", (0,), 1, u_max=10.0, delay_ticks=2)
    outs = [float(act.update(k, {"u": np.array([float(k + 1)])})["u_eff"][0]) for k in range(5)]
    assert outs == [0.0, 0.0, 1.0, 2.0, 3.0]
    assert act.state.u_held[0] == 3.0  # the held command is public state


def test_actuator_reset_empties_the_delay_line():
    act = Actuator("torque", (0,), 1, u_max=10.0, delay_ticks=2)
    for k in range(4):
        act.update(k, {"u": np.array([5.0])})
    assert act.reset()["u_eff"].tolist() == [0.0] and act.state.u_held.tolist() == [0.0]
    assert float(act.update(0, {"u": np.array([1.0])})["u_eff"][0]) == 0.0  # the queued 5s are gone


PLANT_TICKS = 25  # 50 ms: single-state path vs generic path
PLANT_PATHS_RTOL = 1e-12  # the two paths integrate the same dynamics with the same RK4 (float64)


@pytest.mark.parametrize("name", ["furuta", "cartpole"])
def test_rigid_body_plant_uses_the_single_state_path_and_matches_the_generic_one(models, name):
    """The rigid-body plant (captured Warp graphs) and the same model through sim.integrate.rk4_step
    (batched calls) give the same trajectory, stick-slip friction and motor law included."""
    from hil_emulator.emulator import default_hardware

    system = load_system(name)
    model = models[name]["rigid-body"]
    plants = []
    for path in ("single", "generic"):
        hw = default_hardware(system)
        plant = Plant(model, np.array([0.0, 0.3]), np.zeros(2), substeps=hw.substeps, friction=hw.friction)
        if path == "generic":
            plant.stepper = _generic(model)
        for k in range(PLANT_TICKS):
            plant.step(hw.actuator, np.array([2.0 * math.sin(0.05 * k)]), DT)
        plants.append(plant)
    assert type(plants[0].stepper).__name__ == "SingleStateTree"
    np.testing.assert_allclose(plants[0].q, plants[1].q, rtol=PLANT_PATHS_RTOL, atol=1e-12)
    np.testing.assert_allclose(plants[0].qd, plants[1].qd, rtol=PLANT_PATHS_RTOL, atol=1e-12)


def _generic(model):
    """The plant's generic stepper on ``model``'s batched launches (sim.rigid_body's functions)."""
    from hil_emulator.plant import _GenericStepper
    from sim.rigid_body import forward_dynamics, terms

    class Batched:
        n_dof = model.n_dof

        def forward(self, q, qd, tau):
            return forward_dynamics(model.tree, model.theta, q, qd, tau)

        def mass_matrix(self, q):
            return terms(model.tree, model.theta, q, np.zeros_like(q))[0]

    return _GenericStepper(Batched())


def _hold_plant(model, joint: int, force: float, fs: float):
    friction = StickSlipFriction(F_s=[fs, 0.0], F_c=[0.7 * fs, 0.0], v_s=[0.05, 0.1]) if joint == 0 else None
    plant = Plant(model, np.zeros(2), np.zeros(2), substeps=2, friction=friction)
    act = Actuator("torque", (0,), 2, u_max=1e9)
    for _ in range(HOLD_TICKS):
        plant.step(act, np.array([force]), DT)
    return plant


@pytest.mark.parametrize("plant_model", ["rigid-body", "closed-form"])
@pytest.mark.parametrize(("name", "fs"), [("furuta", 1.5e-3), ("cartpole", 1.2)])
def test_stiction_holds_under_breakaway(models, name, fs, plant_model):
    plant = _hold_plant(models[name][plant_model], 0, 0.8 * fs, fs)
    assert plant.q[0] == 0.0 and plant.qd[0] == 0.0  # exactly at rest, no creep
    assert plant.stuck[0]


@pytest.mark.parametrize("plant_model", ["rigid-body", "closed-form"])
@pytest.mark.parametrize(("name", "fs"), [("furuta", 1.5e-3), ("cartpole", 1.2)])
def test_stiction_breaks_away_above_breakaway(models, name, fs, plant_model):
    plant = _hold_plant(models[name][plant_model], 0, 1.3 * fs, fs)
    assert plant.q[0] > BREAKAWAY_MIN_MOVE and not plant.stuck[0]


def test_stiction_holds_a_coupled_joint_while_the_other_swings(models):
    """The Furuta arm stays put while the pendulum swings (the stuck force includes the coupling)."""
    fr = StickSlipFriction(F_s=[5e-3, 0.0], F_c=[3e-3, 0.0], v_s=[0.05, 0.1])
    plant = Plant(models["furuta"]["rigid-body"], np.array([0.0, 0.3]), np.zeros(2), friction=fr)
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


def _stop(safety: Safety, q, qd, u) -> str | None:
    ports = {"q": np.array(q), "qd": np.array(qd), "u": None if u is None else np.array(u)}
    return safety.update(0, ports)["stop"]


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
    reason = _stop(_safety(), q, qd, u)
    assert (reason is None) if words is None else (words in reason)


def test_safety_command_limit_only_when_enabled():
    assert _stop(_safety(), np.zeros(2), np.zeros(2), [3.0]) is None
    assert "command limit" in _stop(_safety(stop_on_command_limit=True), np.zeros(2), np.zeros(2), [3.0])


# ---------------------------------------------------------------------------------------------- clock

LATENCY_MEAN_NS = 50_000
LATENCY_STD_NS = 10_000
LATENCY_DRAWS = 2000
LATENCY_STAT_RTOL = 0.05  # sample mean / std of 2000 draws against the model's


def test_virtual_clock_reports_the_modelled_time_whatever_was_measured():
    clock = ControllerClock("virtual", LatencyModel(LATENCY_MEAN_NS))
    for measured in (1, 10**9):
        t = clock.update(0, {"measured_ns": measured})
        assert t == {"modelled_ns": LATENCY_MEAN_NS, "measured_ns": measured, "duration_ns": LATENCY_MEAN_NS}


def test_wall_clock_reports_the_measured_time():
    clock = ControllerClock("wall", LatencyModel(LATENCY_MEAN_NS))
    t = clock.update(0, {"measured_ns": 3_000_000})
    assert t["duration_ns"] == 3_000_000 and t["modelled_ns"] == LATENCY_MEAN_NS


def test_sampled_latency_has_its_mean_and_std_and_repeats_after_reset():
    clock = ControllerClock("virtual", LatencyModel(LATENCY_MEAN_NS, LATENCY_STD_NS, seed=4))
    draws = [clock.update(k, {"measured_ns": 0})["modelled_ns"] for k in range(LATENCY_DRAWS)]
    assert np.mean(draws) == pytest.approx(LATENCY_MEAN_NS, rel=LATENCY_STAT_RTOL)
    assert np.std(draws) == pytest.approx(LATENCY_STD_NS, rel=LATENCY_STAT_RTOL)
    clock.reset()
    assert [clock.update(k, {"measured_ns": 0})["modelled_ns"] for k in range(LATENCY_DRAWS)] == draws


def test_clock_rejects_an_unknown_mode():
    with pytest.raises(HilConfigError, match="clock must be"):
        ControllerClock("retry")


@pytest.mark.parametrize("kw", [{"mean_ns": -1}, {"std_ns": math.inf}])
def test_latency_model_rejects_bad_times(kw):
    with pytest.raises(HilConfigError, match="controller latency"):
        LatencyModel(**kw)


# ---------------------------------------------------------------------------------------------- protocol


def _blocks():
    enc = Encoder(np.array(ENCODERS["qube"]))
    return [
        enc,
        SensorLink(enc),
        VelocityFilter(2),
        Actuator("dc_motor", (0,), 2, u_max=5.0),
        _safety(),
        ControllerClock(),
    ]


@pytest.mark.parametrize("block", _blocks(), ids=lambda b: type(b).__name__)
def test_every_block_follows_the_protocol(block):
    """Declared ports, a dataclass state, reset() giving every output port, update giving exactly the
    declared outputs."""
    from dataclasses import is_dataclass

    assert isinstance(block, Block) and is_dataclass(block.state)
    first = block.reset()
    assert set(first) == set(block.outputs)
    inputs = {"q": np.zeros(2), "qd": np.zeros(2), "stamp_ns": 0, "y": np.zeros(2), "u": np.zeros(1)}
    inputs["measured_ns"] = 0
    assert set(block.update(0, {p: inputs[p] for p in block.inputs})) == set(block.outputs)
