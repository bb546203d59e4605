"""Ground-truth dynamics of the target robots: Newton against closed forms and physics invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest

import sim
from sim.datasets import shipped_path
from sim.errors import NonFiniteError, RobotFileError, ShapeError, UnknownSystemError
from sim.robots import WAM_COM, WAM_DH_A, WAM_DH_ALPHA, WAM_DH_D, WAM_GRAVITY, WAM_MASS

# Newton evaluates in float32: agreement with float64 closed forms is limited to ~1e-6 relative.
NEWTON_REL_TOL = 5e-6
# Christoffel check from central differences of float32 H (step 1e-2 rad): truncation + rounding.
CHRISTOFFEL_REL_TOL = 2e-3
# forward(inverse(qdd)) = qdd: float32 terms, float64 solve.
IDENTITY_REL_TOL = 1e-9
# |E(t) - E(0)| at 2 ms with tau = 0 and no damping (J), per simulated duration (s):
# 10 s (2 states, slow step) measured ~1e-8 .. 2.4e-4; 1 s (16 states) measured 7.2e-8 (furuta),
# 5.8e-7 (cartpole), 6.4e-6 (pendulum2), 3.8e-5 (wam4).
ENERGY_DRIFT_TOL = {
    10.0: {"pendulum2": 1e-4, "cartpole": 2e-5, "furuta": 1e-6, "wam4": 1e-3},
    1.0: {"pendulum2": 3e-5, "cartpole": 3e-6, "furuta": 4e-7, "wam4": 2e-4},
}
ENERGY_BATCH = {10.0: 2, 1.0: 16}  # states per run (Newton's cost per step hardly depends on it)
# power balance: |ΔE - ∫ qdᵀ(tau - D qd) dt| relative to the work done, over 0.1 s (trapezoid, 0.5 ms).
POWER_REL_TOL = 5e-5  # measured 4e-6 .. 1.1e-5

SYSTEMS = ("pendulum2", "cartpole", "furuta", "wam4")
CLOSED_FORM = ("pendulum2", "cartpole", "furuta")


@pytest.fixture(scope="module")
def systems():
    return {name: sim.load_system(name) for name in SYSTEMS}


def random_states(system, batch: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    lim = system.q_limits.copy()
    lim[system.continuous] = [-math.pi, math.pi]
    q = rng.uniform(lim[:, 0], lim[:, 1], (batch, system.n_dof))
    qd = rng.uniform(-1, 1, (batch, system.n_dof)) * system.qd_limits * 0.3
    qdd = rng.normal(size=(batch, system.n_dof))
    return q, qd, qdd


def rel_err(a, b):
    return np.abs(a - b).max() / max(np.abs(b).max(), 1e-12)


def test_pendulum2_reproduces_reference_formulas(systems):
    s = systems["pendulum2"]
    q, qd, _ = random_states(s, 512)
    q1, q2 = q[:, 0], q[:, 1]
    H = s.mass_matrix(q)
    assert rel_err(H[:, 0, 0], 1.372729 + np.cos(q2)) < NEWTON_REL_TOL
    assert rel_err(H[:, 0, 1], 0.517615 + 0.5 * np.cos(q2)) < NEWTON_REL_TOL
    assert rel_err(H[:, 1, 1], np.full_like(q2, 0.517615)) < NEWTON_REL_TOL
    g = s.gravity(q)
    assert rel_err(g[:, 0], 2.625 * np.cos(q1) + 1.5 * np.cos(q1 + q2)) < NEWTON_REL_TOL
    assert rel_err(g[:, 1], 1.5 * np.cos(q1 + q2)) < NEWTON_REL_TOL
    c = s.coriolis(q, qd)
    c1 = -0.5 * np.sin(q2) * (2 * qd[:, 0] * qd[:, 1] + qd[:, 1] ** 2)
    assert rel_err(c, np.stack([c1, 0.5 * np.sin(q2) * qd[:, 0] ** 2], -1)) < NEWTON_REL_TOL
    _, V = s.energy(q, qd)
    assert rel_err(V, 2.625 * np.sin(q1) + 1.5 * np.sin(q1 + q2)) < NEWTON_REL_TOL


@pytest.mark.parametrize("name", CLOSED_FORM)
@pytest.mark.parametrize("term", ["H", "c", "g", "T", "V"])
def test_newton_matches_closed_form(systems, name, term):
    s = systems[name]
    a = s.analytic()
    q, qd, _ = random_states(s, 512, seed=1)
    newton_val = {
        "H": lambda m: m.mass_matrix(q),
        "c": lambda m: m.coriolis(q, qd),
        "g": lambda m: m.gravity(q),
        "T": lambda m: m.energy(q, qd)[0],
        "V": lambda m: m.energy(q, qd)[1],
    }[term]
    assert rel_err(newton_val(s), newton_val(a)) < NEWTON_REL_TOL


def test_wam4_coriolis_is_christoffel_form_of_H(systems):
    s = systems["wam4"]
    q, qd, _ = random_states(s, 64, seed=2)
    n, h = s.n_dof, 1e-2
    dH = np.stack(
        [
            (s.mass_matrix(q + h * np.eye(n)[k]) - s.mass_matrix(q - h * np.eye(n)[k])) / (2 * h)
            for k in range(n)
        ],
        axis=-1,
    )  # dH[b, i, j, k] = dH_ij/dq_k
    christoffel = dH - 0.5 * np.transpose(dH, (0, 3, 1, 2))
    c_fd = np.einsum("bijk,bj,bk->bi", christoffel, qd, qd)
    assert rel_err(s.coriolis(q, qd), c_fd) < CHRISTOFFEL_REL_TOL


def _dh(a, d, alpha, theta):
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]]
    )


def test_wam4_potential_matches_dh_kinematics(systems):
    """V(q) from Newton equals Σ m_i g z_i with COMs placed by libbarrett's DH chain."""
    s = systems["wam4"]
    q, qd, _ = random_states(s, 16, seed=3)
    expected = []
    for qi in q:
        T, v = np.eye(4), 0.0
        for i in range(4):
            T = T @ _dh(WAM_DH_A[i], WAM_DH_D[i], WAM_DH_ALPHA[i], qi[i])
            v += WAM_MASS[i] * WAM_GRAVITY * (T @ np.array([*WAM_COM[i], 1.0]))[2]
        expected.append(v)
    _, V = s.energy(q, qd)
    assert np.abs(V - np.array(expected)).max() < 1e-5 * 40  # float32 positions of ~40 J


@pytest.mark.parametrize("name", SYSTEMS)
def test_mass_matrix_symmetric_positive_definite(systems, name):
    s = systems[name]
    q, _, _ = random_states(s, 1000, seed=4)
    H = s.mass_matrix(q)
    assert np.abs(H - np.transpose(H, (0, 2, 1))).max() <= 1e-6 * np.abs(H).max()
    assert np.linalg.eigvalsh(H).min() > 0


@pytest.mark.parametrize("name", SYSTEMS)
def test_forward_inverts_inverse(systems, name):
    s = systems[name]
    q, qd, qdd = random_states(s, 256, seed=5)
    tau = s.inverse(q, qd, qdd)
    assert rel_err(s.forward(q, qd, tau), qdd) < IDENTITY_REL_TOL


@pytest.mark.parametrize("duration_s", [1.0, pytest.param(10.0, marks=pytest.mark.slow)])
@pytest.mark.parametrize("name", SYSTEMS)
def test_energy_conserved_without_torque_or_damping(systems, name, duration_s):
    s = systems[name].with_damping(False)
    batch = ENERGY_BATCH[duration_s]
    q0, qd0, _ = random_states(s, batch, seed=6)
    steps = round(duration_s / 0.002)
    q, qd = s.simulate(q0, qd0, np.zeros((batch, steps, s.n_dof)), 0.002)
    T, V = s.energy(q.reshape(-1, s.n_dof), qd.reshape(-1, s.n_dof))
    E = (T + V).reshape(batch, steps + 1)
    assert np.abs(E - E[:, :1]).max() < ENERGY_DRIFT_TOL[duration_s][name]


@pytest.mark.parametrize("name", SYSTEMS)
@pytest.mark.parametrize("damping", [False, True])
def test_power_balance(systems, name, damping):
    """E(T) - E(0) = ∫ qdᵀ (tau - D qd) dt along a driven trajectory."""
    s = systems[name].with_damping(damping)
    n, steps, dt = s.n_dof, 50, 0.002
    q0, qd0, _ = random_states(s, 2, seed=7)
    t = np.arange(steps) * dt
    tau = np.zeros((2, steps, n))
    tau[:, :, :] = 0.2 * np.maximum(s.tau_limits, 0.05) * np.sin(30.0 * t)[None, :, None]
    # the power integral uses the trapezoid rule on a 4x finer simulation grid
    fine = 4
    tau_f = np.repeat(tau, fine, axis=1)
    q, qd = s.simulate(q0, qd0, tau_f, dt / fine)
    T, V = s.energy(q.reshape(-1, n), qd.reshape(-1, n))
    E = (T + V).reshape(2, -1)
    power = np.einsum("bti,bti->bt", qd[:, :-1], tau_f) - np.einsum(
        "bti,i,bti->bt", qd[:, :-1], s.damping, qd[:, :-1]
    )
    power_end = np.einsum("bti,bti->bt", qd[:, 1:], tau_f) - np.einsum(
        "bti,i,bti->bt", qd[:, 1:], s.damping, qd[:, 1:]
    )
    work = 0.5 * (power + power_end).sum(axis=1) * (dt / fine)  # trapezoid on the fine grid
    assert np.abs((E[:, -1] - E[:, 0]) - work).max() < POWER_REL_TOL * np.abs(work).max()


def test_character_set_torque_equals_inverse_dynamics(systems):
    with np.load(shipped_path("character_trajectories.npz")) as f:
        q, qd, qdd, tau = f["qp"], f["qv"], f["qa"], f["tau"]
    assert rel_err(systems["pendulum2"].inverse(q, qd, qdd), tau) < NEWTON_REL_TOL


def test_unknown_system_lists_known_names():
    with pytest.raises(UnknownSystemError, match="known systems: cartpole, furuta, pendulum2, wam4"):
        sim.load_system("pendulum3")


def test_missing_robot_file_is_named(tmp_path):
    with pytest.raises(RobotFileError, match="nope.urdf: robot file not found"):
        sim.load_system(tmp_path / "nope.urdf")


def test_malformed_robot_file_is_named(tmp_path):
    path = tmp_path / "broken.urdf"
    path.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(RobotFileError, match="broken.urdf"):
        sim.load_system(path)


TWO_LINK_URDF = """<?xml version="1.0"?>
<robot name="twolink">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0.5 0 0"/><mass value="0.75"/>
    <inertia ixx="0.167614" iyy="0.167614" izz="0.167614" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l2"><inertial><origin xyz="1.0 0 0"/><mass value="0.5"/>
    <inertia ixx="0.017615" iyy="0.017615" izz="0.017615" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="q1" type="continuous"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/></joint>
  <joint name="q2" type="continuous"><parent link="l1"/><child link="l2"/>
    <origin xyz="1.0 0 0"/><axis xyz="0 0 1"/></joint>
</robot>
"""


TWO_LINK_MJCF = """<mujoco model="twolink"><worldbody>
  <body name="l1"><joint name="q1" type="hinge" axis="0 0 1"/>
    <inertial pos="0.5 0 0" mass="0.75" diaginertia="0.167614 0.167614 0.167614"/>
    <body name="l2" pos="1 0 0"><joint name="q2" type="hinge" axis="0 0 1"/>
      <inertial pos="1 0 0" mass="0.5" diaginertia="0.017615 0.017615 0.017615"/></body>
  </body></worldbody></mujoco>
"""


@pytest.mark.parametrize(
    ("filename", "text"), [("twolink.urdf", TWO_LINK_URDF), ("twolink.xml", TWO_LINK_MJCF)]
)
def test_robot_file_loads_through_the_same_interface(tmp_path, systems, filename, text):
    """A URDF/MJCF copy of pendulum2's links gives pendulum2's mass matrix (gravity-independent)."""
    path = tmp_path / filename
    path.write_text(text)
    s = sim.load_system(path)
    assert s.n_dof == 2 and s.joint_names == ("q1", "q2")
    q, qd, qdd = random_states(systems["pendulum2"], 64, seed=8)
    assert rel_err(s.mass_matrix(q), systems["pendulum2"].mass_matrix(q)) < NEWTON_REL_TOL
    assert rel_err(s.forward(q, qd, s.inverse(q, qd, qdd)), qdd) < IDENTITY_REL_TOL


@pytest.mark.parametrize(
    ("args", "error"),
    [
        ((np.zeros((4, 3)),), ShapeError),
        ((np.zeros(2),), ShapeError),
        ((np.array([[0.0, np.nan]]),), NonFiniteError),
    ],
)
def test_bad_state_input_raises_named_error(systems, args, error):
    with pytest.raises(error, match="q"):
        systems["pendulum2"].mass_matrix(*args)


def test_batch_size_mismatch_raises(systems):
    with pytest.raises(ShapeError, match="qd has batch size 3, expected 2"):
        systems["pendulum2"].coriolis(np.zeros((2, 2)), np.zeros((3, 2)))


def test_batches_larger_than_a_chunk_agree_with_single_evaluations():
    s = sim.load_system("furuta", chunk=64)
    q, qd, _ = random_states(s, 200, seed=9)
    big = s.coriolis(q, qd)
    single = np.concatenate([s.coriolis(q[i : i + 1], qd[i : i + 1]) for i in range(0, 200, 37)])
    assert np.array_equal(big[::37], single)


@pytest.mark.parametrize("name", SYSTEMS)
def test_the_captured_newton_evaluation_is_its_launches_bit_for_bit(systems, name):
    """NewtonSystem replays a captured graph of Newton's launches after its first evaluation: the
    replay gives the plain launches' bits, state after state (Newton's scratch lives with the graph)."""
    import gc

    system = systems[name]
    system.terms(*random_states(system, 8, seed=5)[:2])  # the first evaluation captures
    t = system._replica(8).terms
    for seed in range(3):
        q, qd, _ = random_states(system, 8, seed=30 + seed)
        t.q[:], t.qd[:] = q.reshape(-1), qd.reshape(-1)
        t._launch(with_coriolis=True)  # plain launches
        want = [a.numpy().copy() for a in (t.H, t.c, t.g, t.state.body_q)]
        gc.collect()  # any scratch the graph did not hold would be freed (and reused) here
        t.H.zero_(), t.c.zero_(), t.g.zero_()
        got = system.terms(q, qd)
        for key, w in zip(("H", "c", "g"), want[:3], strict=True):
            np.testing.assert_array_equal(got[key], w.reshape(got[key].shape).astype(np.float64), err_msg=key)
        np.testing.assert_array_equal(t.state.body_q.numpy(), want[3])
