"""Fleet mode: E episodes stepped together equal E single-episode runs bit for bit (float64 rigid-body
plant, closed-form / rigid-body controller models), a campaign is reproducible from its seed, faults
act where and when declared, and bad campaign files are named errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hil_emulator.campaign import (
    Campaign,
    Distribution,
    FaultSpec,
    episode,
    episode_hardware,
    load_campaign,
    schedule,
    wilson,
)
from hil_emulator.errors import HilConfigError
from hil_emulator.faults import Fault, FaultSchedule
from hil_emulator.fleet import FleetHardware, run_fleet
from hil_emulator.fleet_controllers import fleet_controller
from hil_emulator.hardware import default_hardware, make_controller
from hil_emulator.loop import initial_state, run_episode
from hil_emulator.streams import ChunkedDraws
from sim import load_system

SHORT_S = 0.6  # s per equivalence episode (300 ticks: the start in stiction, the first swings)
WILSON_TOL = 5e-4  # the published 3-decimal Wilson bounds
NEWTON_FORWARD_RTOL = 5e-6  # Newton's float32 terms with per-world parameters vs the float64 tree's
NEWTON_Q_TOL = (
    1e-5  # rad: Newton-plant fleet vs rigid-plant fleet, 0.2 s closed loop (measured 1.6e-7 at 0.5 s)
)
TERMS_BATCH_RTOL = 1e-12  # a learned model's one-evaluation terms_batch vs the protocol's n + 1 inverses
WARP_MODEL_Q_TOL = 1e-9  # rad: batched vs single-state float64 kernels of a learned model, 0.3 s closed loop

RANDOM = {
    "mass": Distribution("uniform", (0.9, 1.1)),
    "length": Distribution("uniform", (0.9, 1.1)),
    "friction": Distribution("uniform", (0.7, 1.3)),
    "sensor_delay": Distribution("integers", (0, 2)),
    "drop_prob": Distribution("fixed", (0.05,)),
    "jitter_ns": Distribution("fixed", (20_000.0,)),
    "motor_resistance": Distribution("uniform", (0.9, 1.1)),
}


def _campaign(seed: int = 3, faults=()) -> Campaign:
    return Campaign(seed=seed, randomize=RANDOM, hardware={"noise": True}, faults=tuple(faults))


def _fleet(system_name: str, kind: str, campaign: Campaign, episodes: int, duration: float):
    """A fleet of ``episodes`` of the campaign under the controller ``kind`` on the system's nominal
    model; returns (system, the single-episode controller, [(hardware, plant)], q0, FleetResult)."""
    system = load_system(system_name)
    eps = [episode(campaign, e) for e in range(episodes)]
    built = [episode_hardware(system, campaign, ep) for ep in eps]
    nominal = default_hardware(system, seed=0, **campaign.hardware)
    model = system.analytic() if system.analytic() is not None else None
    if model is None:
        from sim.rigid_body import rigid_body_model

        model = rigid_body_model(system)
    ctl = make_controller(kind, model, nominal, system.name)
    fhw = FleetHardware.stack([b[0] for b in built], [b[1] for b in built])
    q0 = ctl.reference(0.0)[0] if kind == "id" else initial_state(system.name, system.n_dof)[0]
    sched = schedule(campaign, eps, system.n_dof, len(fhw.joints))
    result = run_fleet(system.name, fhw, fleet_controller(ctl, episodes), duration, q0, faults=sched)
    return system, ctl, built, q0, result


@pytest.mark.parametrize("system_name", ["furuta", "cartpole"])
def test_fleet_episode_equals_single_episode_energy(system_name):
    system, ctl, built, q0, result = _fleet(system_name, "energy", _campaign(), 3, SHORT_S)
    for e, (hw, plant) in enumerate(built):
        single = run_episode(system, ctl, hw, SHORT_S, plant_model=plant, q0=q0)
        q, qd, u = result.trace(e)
        assert single.stop_reason == result.stop_reason[e]
        np.testing.assert_array_equal(single.q, q)
        np.testing.assert_array_equal(single.qd, qd)
        np.testing.assert_array_equal(single.u, u)
        assert single.controller_calls == result.controller_calls[e]


def test_fleet_energy_error_is_each_episodes_own_plant():
    """The report's final energy error (one batched evaluation of every episode's final and upright
    state, each with its randomised parameters) equals each plant's own energy, episode by episode."""
    from experiments.fleet import _energy_error

    system, _, built, _, result = _fleet("furuta", "energy", _campaign(), 3, SHORT_S)
    plants = [b[1] for b in built]
    got = _energy_error(system, plants, result)
    for e, plant in enumerate(plants):
        q, qd, _ = result.trace(e)
        t, v = plant.energy(q[-1:], qd[-1:])
        _, v_up = plant.energy(np.array([[0.0, math.pi]]), np.zeros((1, 2)))
        assert got[e] == pytest.approx(t[0] + v[0] - v_up[0], rel=1e-12, abs=1e-12)
    assert len(set(got.tolist())) == len(plants)  # the episodes' parameters differ


FAULTS = (
    FaultSpec(Fault("sensor", "stuck", start_s=0.1, duration_s=0.05, joint=1), 1.0, (0.05, 0.2)),
    FaultSpec(Fault("sensor", "garbage", start_s=0.2, duration_s=0.02, joint=0, value=0.3), 0.7),
    FaultSpec(Fault("sensor", "intermittent", start_s=0.3, duration_s=0.1, period_ticks=3), 0.7),
    FaultSpec(Fault("actuator", "offset", start_s=0.25, duration_s=0.1, value=0.5), 0.7),
    FaultSpec(Fault("controller", "overrun", start_s=0.4, duration_s=0.05), 0.7),
)


def test_fleet_episode_with_faults_equals_single_episode_with_its_faults():
    camp = _campaign(faults=FAULTS)
    system, ctl, built, q0, result = _fleet("furuta", "energy", camp, 4, SHORT_S)
    for e, (hw, plant) in enumerate(built):
        ep = episode(camp, e)
        faults = schedule(camp, [ep], 2, 1)
        single = run_episode(system, ctl, hw, SHORT_S, plant_model=plant, q0=q0, faults=faults)
        np.testing.assert_array_equal(single.q, result.trace(e)[0])
        assert single.deadline_misses == result.overruns[e]
    assert result.overruns.sum() > 0  # the overrun fault acted in some episode


def test_fleet_safety_stop_equals_the_single_episodes():
    from dataclasses import replace

    system = load_system("furuta")
    camp = _campaign()
    built = [episode_hardware(system, camp, episode(camp, e)) for e in range(3)]
    low = [np.array([2.0, 2.0]), np.array([50.0, 50.0]), np.array([3.0, 50.0])]  # rad/s: two stop early
    built = [
        (replace(hw, safety=replace(hw.safety, qd_limits=v)), p)
        for (hw, p), v in zip(built, low, strict=True)
    ]
    ctl = make_controller("energy", system.analytic(), default_hardware(system, seed=0, noise=True), "furuta")
    fhw = FleetHardware.stack([b[0] for b in built], [b[1] for b in built])
    res = run_fleet("furuta", fhw, fleet_controller(ctl, 3), SHORT_S, np.zeros(2))
    assert res.stop_reason[0] and res.stop_reason[1] is None and res.stop_reason[2]
    for e, (hw, plant) in enumerate(built):
        single = run_episode(system, ctl, hw, SHORT_S, plant_model=plant, q0=np.zeros(2))
        assert single.stop_reason == res.stop_reason[e] and single.ticks == res.ticks[e]
        np.testing.assert_array_equal(single.q, res.trace(e)[0])
        np.testing.assert_array_equal(single.u, res.trace(e)[2])


def test_fleet_episode_equals_single_episode_wam_tracking():
    system, ctl, built, q0, result = _fleet("wam4", "id", _campaign(), 2, 0.3)
    for e, (hw, plant) in enumerate(built):
        single = run_episode(system, ctl, hw, 0.3, plant_model=plant, q0=q0)
        np.testing.assert_array_equal(single.q, result.trace(e)[0])


def test_fleet_with_a_learned_warp_model_follows_the_single_episode():
    import torch

    from learners.registry import build_model

    system = load_system("wam4")
    camp = _campaign()
    eps = [episode(camp, e) for e in range(2)]
    built = [episode_hardware(system, camp, ep) for ep in eps]
    kw = dict(width=16, depth=2, activation="softplus", continuous=[False] * 4, dtype=torch.float32)
    model = build_model("delan-structured", 4, [0], **kw).dynamics(0)  # untrained: ID needs no energy
    ctl = make_controller("id", model, default_hardware(system, seed=0, noise=True), "wam4")
    fhw = FleetHardware.stack([b[0] for b in built], [b[1] for b in built])
    q0 = ctl.reference(0.0)[0]
    res = run_fleet("wam4", fhw, fleet_controller(ctl, 2), 0.3, q0)
    for e, (hw, plant) in enumerate(built):
        single = run_episode(system, ctl, hw, 0.3, plant_model=plant, q0=q0)
        q = res.trace(e)[0]
        assert single.q.shape == q.shape
        assert np.abs(single.q - q).max() < WARP_MODEL_Q_TOL


@pytest.mark.parametrize("system_name", ["furuta", "cartpole", "wam4"])
def test_newton_worlds_take_each_episodes_parameters(system_name):
    from hil_emulator.fleet_newton import NewtonWorlds

    system = load_system(system_name)
    camp = Campaign(seed=1, randomize={k: RANDOM[k] for k in ("mass", "length")})
    built = [episode_hardware(system, camp, episode(camp, e)) for e in range(4)]
    fhw = FleetHardware.stack([b[0] for b in built], [b[1] for b in built])
    rng = np.random.default_rng(0)
    q, qd, tau = (rng.uniform(-1, 1, (4, system.n_dof)) for _ in range(3))
    got = NewtonWorlds(system, fhw.tree, fhw.theta).forward(q, qd, 0.1 * tau)
    ref = np.concatenate(
        [p.forward(q[i : i + 1], qd[i : i + 1], 0.1 * tau[i : i + 1]) for i, (_, p) in enumerate(built)]
    )
    assert np.abs(got - ref).max() <= NEWTON_FORWARD_RTOL * np.abs(ref).max()


def test_newton_worlds_evaluate_selected_worlds_with_the_bits_of_all():
    from hil_emulator.fleet_newton import NewtonWorlds

    system = load_system("furuta")
    camp = Campaign(seed=1, randomize={k: RANDOM[k] for k in ("mass", "length")})
    built = [episode_hardware(system, camp, episode(camp, e)) for e in range(5)]
    fhw = FleetHardware.stack([b[0] for b in built], [b[1] for b in built])
    worlds = NewtonWorlds(system, fhw.tree, fhw.theta)
    rng = np.random.default_rng(2)
    q, qd, tau = (rng.uniform(-1, 1, (5, 2)) for _ in range(3))
    rows = np.array([1, 4])
    every = worlds.forward(q, qd, tau)  # (replayed from its second call on: run it twice)
    every = worlds.forward(q, qd, tau)
    some = worlds.forward(q[rows], qd[rows], tau[rows], rows)
    np.testing.assert_array_equal(some, every[rows])
    h_some = worlds.terms(q[rows], qd[rows], rows)[0]
    assert not worlds.H.numpy()[[0, 2, 3]].any()  # the others were not evaluated
    np.testing.assert_array_equal(h_some, worlds.terms(q, qd)[0][rows])


def test_newton_plant_fleet_follows_the_rigid_plant_fleet():
    from hil_emulator.fleet_newton import NewtonFleetPlant

    system, ctl, built, q0, rigid = _fleet("furuta", "energy", _campaign(), 2, 0.2)
    fhw = FleetHardware.stack([b[0] for b in built], [b[1] for b in built])
    plant = NewtonFleetPlant(fhw, system, q0, np.zeros(2))
    newton = run_fleet("furuta", fhw, fleet_controller(ctl, 2), 0.2, q0, plant=plant)
    assert np.abs(newton.q - rigid.q).max() < NEWTON_Q_TOL


@pytest.mark.parametrize("plant", ["rigid", "newton"])
def test_a_fleet_whose_every_episode_stopped_runs_to_the_end_frozen(plant):
    from dataclasses import replace

    from hil_emulator.fleet_newton import NewtonFleetPlant

    system = load_system("furuta")
    camp = _campaign()
    built = [episode_hardware(system, camp, episode(camp, e)) for e in range(2)]
    slow = np.array([2.0, 2.0])  # rad/s: both stop within the first swing
    built = [(replace(hw, safety=replace(hw.safety, qd_limits=slow)), p) for hw, p in built]
    ctl = make_controller("energy", system.analytic(), default_hardware(system, seed=0, noise=True), "furuta")
    fhw = FleetHardware.stack([b[0] for b in built], [b[1] for b in built])
    worlds = NewtonFleetPlant(fhw, system, np.zeros(2), np.zeros(2)) if plant == "newton" else None
    res = run_fleet("furuta", fhw, fleet_controller(ctl, 2), SHORT_S, np.zeros(2), plant=worlds)
    assert all(res.stop_reason) and res.ticks.max() < res.q.shape[0] - 1
    for e in range(2):
        q = res.trace(e)[0]
        np.testing.assert_array_equal(
            res.q[res.ticks[e] :, e], np.broadcast_to(q[-1], res.q[res.ticks[e] :, e].shape)
        )


def test_newton_plant_fleet_evaluates_the_running_episodes_as_alone():
    """Two of three episodes stop early; the third, on Newton's worlds, follows a fleet of itself alone
    bit for bit (a stopped world is held, a running one's float32 numbers do not depend on the others)."""
    from dataclasses import replace

    from hil_emulator.fleet_newton import NewtonFleetPlant

    system = load_system("furuta")
    camp = _campaign()
    built = [episode_hardware(system, camp, episode(camp, e)) for e in range(3)]
    low = [np.array([2.0, 2.0]), np.array([50.0, 50.0]), np.array([3.0, 50.0])]  # rad/s: 0 and 2 stop
    built = [
        (replace(hw, safety=replace(hw.safety, qd_limits=v)), p)
        for (hw, p), v in zip(built, low, strict=True)
    ]
    ctl = make_controller("energy", system.analytic(), default_hardware(system, seed=0, noise=True), "furuta")

    def newton_fleet(parts):
        fhw = FleetHardware.stack([b[0] for b in parts], [b[1] for b in parts])
        plant = NewtonFleetPlant(fhw, system, np.zeros(2), np.zeros(2))
        return run_fleet("furuta", fhw, fleet_controller(ctl, len(parts)), 0.2, np.zeros(2), plant=plant)

    three, alone = newton_fleet(built), newton_fleet(built[1:2])
    assert three.stop_reason[0] and three.stop_reason[1] is None and three.stop_reason[2]
    np.testing.assert_array_equal(three.trace(1)[0], alone.trace(0)[0])
    np.testing.assert_array_equal(three.trace(1)[2], alone.trace(0)[2])


@pytest.mark.parametrize("name", ["delan-structured", "delan-structured-bare", "hnn-structured"])
def test_learned_terms_batch_equals_the_protocol(name):
    from benchmarks.bench_controller import learned
    from sim.protocol import batched_terms, protocol_terms

    model = learned(name, "furuta", 16).dynamics(0)
    rng = np.random.default_rng(0)
    q, qd = rng.uniform(-1, 1, (40, 2)), rng.uniform(-1, 1, (40, 2))  # 40 > the captured batch sizes
    qe = qd * [0.0, 1.0]
    for got, ref in zip(batched_terms(model, q, qd, qe), protocol_terms(model, q, qd, qe), strict=True):
        assert np.abs(got - ref).max() <= TERMS_BATCH_RTOL * np.abs(ref).max()


def test_fleet_episodes_differ_and_rerun_from_seed():
    _, _, _, _, a = _fleet("furuta", "energy", _campaign(seed=5), 3, 0.3)
    _, _, _, _, b = _fleet("furuta", "energy", _campaign(seed=5), 3, 0.3)
    _, _, _, _, c = _fleet("furuta", "energy", _campaign(seed=6), 3, 0.3)
    np.testing.assert_array_equal(a.q, b.q)
    assert not np.array_equal(a.q[-1, 0], a.q[-1, 1])  # episodes draw their own hardware
    assert not np.array_equal(a.q, c.q)


def test_campaign_episode_is_its_own_draw():
    camp = _campaign(seed=9)
    assert episode(camp, 7) == episode(camp, 7)
    assert episode(camp, 7).params != episode(camp, 8).params


def test_chunked_draws_are_the_per_tick_stream():
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    d = ChunkedDraws([rng_a], 3, "normal", chunk=7)
    rows = np.array([d.next()[0].copy() for _ in range(20)])
    np.testing.assert_array_equal(rows, np.array([rng_b.standard_normal(3) for _ in range(20)]))


def test_wilson_interval_published_values():
    lo, hi = wilson(8, 10)  # Wilson (1927) score interval, 95 %: 0.490 - 0.943
    assert abs(lo - 0.490) < WILSON_TOL and abs(hi - 0.943) < WILSON_TOL
    assert wilson(0, 20)[0] == 0.0 and wilson(20, 20)[1] == 1.0
    assert all(math.isnan(x) for x in wilson(0, 0))


def _schedule(fault: Fault, e: int = 2) -> FaultSchedule:
    return FaultSchedule(e, [fault], [np.array([True, False])], [np.full(e, fault.start_s)], [0, 1], 2, 1)


def test_stuck_sensor_holds_its_value_in_the_window_only():
    s = _schedule(Fault("sensor", "stuck", start_s=0.01, duration_s=0.01, joint=1))  # ticks 5..9
    ys = []
    for k in range(14):
        y = np.full((2, 2), float(k))
        _, y = s.sensor(k, np.ones(2, dtype=bool), y, y)
        ys.append(y)
    ys = np.array(ys)
    np.testing.assert_array_equal(ys[5:10, 0, 1], 5.0)  # frozen at the value at the fault's start
    np.testing.assert_array_equal(ys[:, 0, 0], np.arange(14))  # the other joint untouched
    np.testing.assert_array_equal(ys[10:, 0, 1], np.arange(10, 14))  # released
    np.testing.assert_array_equal(ys[:, 1, 1], np.arange(14))  # the episode without the fault


@pytest.mark.parametrize(
    ("kind", "expect"),
    [
        ("off", [0] * 10),
        ("intermittent", [0, 0, 1, 1] * 2 + [0, 0]),
        ("slow", [1, 0, 0, 1, 0, 0, 1, 0, 0, 1]),
    ],
)
def test_sensor_sample_faults_drop_the_declared_ticks(kind, expect):
    s = _schedule(
        Fault("sensor", kind, start_s=0.0, duration_s=0.02, period_ticks=2 if kind != "slow" else 3)
    )
    got = [int(s.sensor(k, np.ones(2, dtype=bool), np.zeros((2, 2)), None)[0][0]) for k in range(10)]
    assert got == expect


def test_overrun_holds_the_command_and_is_counted():
    camp = _campaign(faults=[FaultSpec(Fault("controller", "overrun", start_s=0.1, duration_s=0.05))])
    _, _, _, _, res = _fleet("furuta", "energy", camp, 2, 0.3)
    calls_in_window = 25  # 0.05 s of ticks; the drops (5 %) and the delays take a few away
    assert all(0 < o <= calls_in_window for o in res.overruns)


def test_actuator_off_applies_zero_command():
    camp = _campaign(faults=[FaultSpec(Fault("actuator", "off", start_s=0.1, duration_s=0.1))])
    _, _, _, _, res = _fleet("furuta", "energy", camp, 2, 0.3)
    np.testing.assert_array_equal(res.u[50:100], 0.0)
    assert np.abs(res.u[100:]).max() > 0


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[randomize.mas]\ndist = 'uniform'\nlow = 1\nhigh = 2\n", "unknown parameter"),
        ("[randomize.mass]\ndist = 'beta'\n", "unknown distribution"),
        ("[randomize.mass]\ndist = 'uniform'\nlow = 2\n", "takes low, high"),
        ("[randomize.mass]\ndist = 'uniform'\nlow = 2\nhigh = 1\n", "high < low"),
        ("[hardware]\nnoize = true\n", "unknown option"),
        ("seed = [1\n", "not valid TOML"),
    ],
)
def test_bad_randomisation_file_is_a_named_error(tmp_path: Path, text, needle):
    f = tmp_path / "r.toml"
    f.write_text(text)
    with pytest.raises(HilConfigError, match=needle):
        load_campaign(f)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[[fault]]\ntarget = 'sensor'\nkind = 'melted'\nstart_s = 1\nduration_s = 1\n", "not 'melted'"),
        ("[[fault]]\ntarget = 'gps'\nkind = 'off'\nstart_s = 1\nduration_s = 1\n", "fault target"),
        ("[[fault]]\ntarget = 'sensor'\nkind = 'off'\nstart_s = 1\nduration_s = 0\n", "duration_s > 0"),
        (
            "[[fault]]\ntarget = 'sensor'\nkind = 'off'\nstart_s = 1\nduration_s = 1\ncolour = 2\n",
            "unknown field",
        ),
    ],
)
def test_bad_fault_file_is_a_named_error(tmp_path: Path, text, needle):
    f = tmp_path / "f.toml"
    f.write_text(text)
    with pytest.raises(HilConfigError, match=needle):
        load_campaign(None, f)


def test_fleet_cli_writes_outputs_and_rerun_mcaps_match(tmp_path: Path, capsys):
    from experiments.cli import main

    rand = tmp_path / "r.toml"
    rand.write_text(
        "seed = 2\n[hardware]\nnoise = true\n[randomize.mass]\ndist = 'uniform'\nlow = 0.8\nhigh = 1.2\n"
    )
    out = tmp_path / "fleet"
    args = [
        "hil",
        "fleet",
        "--system",
        "furuta",
        "--controller",
        "energy",
        "--episodes",
        "4",
        "--duration",
        "0.5",
    ]
    code = main([*args, "--randomize", str(rand), "--reruns", "1", "--no-progress", "--out", str(out)])
    assert code in (0, None)
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["episodes"] == 4
    summary = json.loads((out / "summary.json").read_text())
    assert summary["success"]["episodes"] == 4 and "mass" in summary["cells"]
    assert (out / "episodes.csv").read_text().count("\n") == 5
    assert (out / "report.md").exists()
    assert summary["reruns"] and all(r["max_abs_q_diff"] == 0.0 for r in summary["reruns"])
    assert all(Path(r["mcap"]).exists() for r in summary["reruns"])


def test_corpus_replay_reports_every_file(tmp_path: Path, capsys):
    from experiments.cli import main

    folder = tmp_path / "corpus"
    base = ["hil", "fleet", "--system", "furuta", "--controller", "energy", "--episodes", "2"]
    assert main([*base, "--duration", "0.3", "--reruns", "2", "--no-progress", "--out", str(folder)]) == 0
    replay = ["hil", "replay", "--in", str(folder), "--controller", "energy", "--require-identical"]
    capsys.readouterr()
    assert main([*replay, "--model", "analytic"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert lines[-1]["files"] == 2 and lines[-1]["identical"] == 2
    assert main([*replay, "--model", "rigid"]) == 1  # another model: every log shows the change
    rows = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()][:-1]
    assert all(0 < r["max_abs_diff"] < 1e-6 and 0 < r["rms_diff"] <= r["max_abs_diff"] for r in rows)
    (folder / "mcap" / "broken.mcap").write_bytes(b"not an mcap")
    assert main([*replay, "--model", "analytic"]) == 1
    out = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert out[-1]["errors"] == 1 and out[-1]["identical"] == 2
    assert "broken.mcap" in next(r["file"] for r in out[:-1] if r["error"])


@pytest.mark.parametrize("name", ["fleet-furuta", "fleet-cartpole", "fleet-wam-payload", "fleet-faults"])
def test_shipped_campaign_files_load(name):
    import experiments

    path = Path(experiments.__file__).parent / "configs" / f"{name}.toml"
    camp = load_campaign(None, path) if name == "fleet-faults" else load_campaign(path)
    assert camp.faults if name == "fleet-faults" else camp.randomize


def test_report_cells_per_value_of_a_discrete_parameter_and_per_quartile_otherwise():
    from experiments.fleet import _cells

    camp = Campaign(randomize={"sensor_delay": RANDOM["sensor_delay"], "mass": RANDOM["mass"]})
    eps = [episode(camp, e) for e in range(40)]
    ok = np.array([ep.params["sensor_delay"] == 0 for ep in eps])
    cells = _cells(camp, eps, ok, [])
    delay = {c["low"]: c for c in cells["sensor_delay"]}
    assert sorted(delay) == [0.0, 1.0, 2.0]
    assert delay[0.0]["rate"] == 1.0 and delay[1.0]["rate"] == delay[2.0]["rate"] == 0.0
    assert len(cells["mass"]) == 4 and sum(c["episodes"] for c in cells["mass"]) == 40


def test_ensemble_campaign_runs_seed_e_mod_s_and_reruns_each_with_its_seed(tmp_path: Path):
    from cli_helpers import save_uniform_set

    from experiments.fleet import run_campaign
    from learners.training import Trainer, make_config
    from sim.datasets import load_dataset

    data = load_dataset(save_uniform_set(tmp_path / "wam.npz", "wam4", samples=64))
    ckpt = tmp_path / "model.ckpt"
    cfg = make_config(
        "wam4", None, model="delan-structured", seeds=[0, 1], epochs=1, width=16, depth=2,
        batch_size=32, progress=False, val_every=0,
    )  # fmt: skip
    Trainer(cfg, data.arrays, checkpoint_path=ckpt).run()
    s = run_campaign(
        "wam4", "id", str(ckpt), 4, 0.2, tmp_path / "fleet", ensemble=True, progress=False, workers=1
    )
    assert s["model_seeds"] == "2" and [c["low"] for c in s["cells"]["model seed"]] == [0.0, 1.0]
    rows = (tmp_path / "fleet" / "episodes.csv").read_text().splitlines()
    col = rows[0].split(",").index("model_seed_index")
    assert [int(float(r.split(",")[col])) for r in rows[1:]] == [0, 1, 0, 1]
    assert s["reruns"] and all(r["max_abs_q_diff"] < WARP_MODEL_Q_TOL for r in s["reruns"])
    assert "| model seed | 1 |" in (tmp_path / "fleet" / "report.md").read_text()
