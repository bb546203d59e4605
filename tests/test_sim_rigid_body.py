"""sim's float64 rigid-body dynamics (kinematic tree + Warp kernels) against Newton, the closed forms,
the Euler-Lagrange equations of its own energy, and itself (single state vs batch, regressor)."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

import sim
from sim import robots as R
from sim.errors import NonFiniteError, ShapeError, UnsupportedJointError
from sim.integrate import rk4_step
from sim.kinematic_tree import PARAMS_PER_BODY, body_params, split_body_params, tree_from_model
from sim.rigid_body import RigidBodyModel, energy, inverse_dynamics, regressor, rigid_body_model

# Newton evaluates in float32 (~1e-7 relative per operation): agreement ~1e-6 (measured <= 1.3e-6, wam4 c)
NEWTON_REL_TOL = 1e-5
# Newton stores COMs, inertias and transforms in float32: the tree read from a model agrees with the
# float64 closed form to a few float32 ulps (measured <= 5e-7); the same tree with the float64
# constants of sim/robots.py to rounding (measured ~5e-16)
ANALYTIC_REL_TOL = 3e-6
EXACT_REL_TOL = 1e-12
SAME_PATH_ATOL = 0.0  # single-state graphs and batched launches run the same kernel on the same inputs
ROUNDING_REL_TOL = 1e-12  # two float64 computations of the same quantity (regressor, RK4 stages)
# Euler-Lagrange from central differences of the tree's own energy (step FD_STEP): truncation ~h^2
FD_STEP = 1e-5
EULER_LAGRANGE_REL_TOL = 1e-7

SYSTEMS = ["pendulum2", "cartpole", "furuta", "wam4", "robot-file"]
CLOSED_FORM = ["pendulum2", "cartpole", "furuta"]

# a 3-DoF arm with a prismatic joint, offsets, tilted axes and full inertia tensors (URDF)
ARM_URDF = """<?xml version="1.0"?>
<robot name="arm3">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0.1 0.02 0.05"/><mass value="2.0"/>
    <inertia ixx="0.05" iyy="0.06" izz="0.04" ixy="0.004" ixz="-0.002" iyz="0.001"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0.0 0.05 0.1"/><mass value="1.0"/>
    <inertia ixx="0.02" iyy="0.025" izz="0.015" ixy="0.001" ixz="0" iyz="-0.002"/></inertial></link>
  <link name="l3"><inertial><origin xyz="0.0 0.0 -0.2"/><mass value="0.5"/>
    <inertia ixx="0.01" iyy="0.012" izz="0.004" ixy="0" ixz="0.0005" iyz="0"/></inertial></link>
  <joint name="yaw" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="50" velocity="3"/></joint>
  <joint name="slide" type="prismatic"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.3 0 0.1" rpy="0.4 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-0.2" upper="0.2" effort="50" velocity="1"/></joint>
  <joint name="pitch" type="revolute"><parent link="l2"/><child link="l3"/>
    <origin xyz="0 0.1 0" rpy="0 0.3 0.2"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="20" velocity="3"/></joint>
</robot>
"""


@pytest.fixture(scope="module")
def systems(tmp_path_factory):
    path = tmp_path_factory.mktemp("robots") / "arm3.urdf"
    path.write_text(ARM_URDF)
    out = {name: sim.load_system(name) for name in SYSTEMS[:4]}
    out["robot-file"] = sim.load_system(path)
    return out


def _states(system, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q in the joint box (+-pi continuous), qd in +-qd_limits, qdd in +-5 qd_limits (1/s)."""
    rng = np.random.default_rng(seed)
    lim = system.q_limits.copy()
    lim[system.continuous] = [-np.pi, np.pi]
    lim = np.clip(lim, -np.pi, np.pi)
    q = rng.uniform(lim[:, 0], lim[:, 1], (n, system.n_dof))
    qd = rng.uniform(-system.qd_limits, system.qd_limits, (n, system.n_dof))
    qdd = rng.uniform(-5 * system.qd_limits, 5 * system.qd_limits, (n, system.n_dof))
    return q, qd, qdd


def _rel(a, b) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


def _term(model, what: str, q, qd, qdd):
    return {
        "H": lambda: model.mass_matrix(q),
        "c": lambda: model.coriolis(q, qd),
        "g": lambda: model.gravity(q),
        "inverse": lambda: model.inverse(q, qd, qdd),
        "forward": lambda: model.forward(q, qd, qdd),
        "T": lambda: model.energy(q, qd)[0],
        "V": lambda: model.energy(q, qd)[1],
    }[what]()


TERMS = ["H", "c", "g", "inverse", "forward", "T", "V"]


# ---- ground truth ----------------------------------------------------------------------------------
@pytest.mark.parametrize("what", TERMS)
@pytest.mark.parametrize("name", SYSTEMS)
def test_matches_newton(systems, name, what):
    system = systems[name]  # with damping: forward / inverse include D qd
    q, qd, qdd = _states(system, 64, seed=1)
    got = _term(rigid_body_model(system), what, q, qd, qdd)
    assert _rel(got, _term(system, what, q, qd, qdd)) < NEWTON_REL_TOL


@pytest.mark.parametrize("what", TERMS)
@pytest.mark.parametrize("name", CLOSED_FORM)
def test_matches_closed_form(systems, name, what):
    system = systems[name]
    q, qd, qdd = _states(system, 64, seed=2)
    got = _term(rigid_body_model(system), what, q, qd, qdd)
    assert _rel(got, _term(system.analytic(), what, q, qd, qdd)) < ANALYTIC_REL_TOL


def _float64_model(name: str) -> RigidBodyModel:
    """The Newton tree with its float32 values replaced by the float64 constants of sim/robots.py."""
    tree = rigid_body_model(sim.load_system(name)).tree
    t_p, diag = tree.t_p.copy(), np.diag
    if name == "pendulum2":
        bodies = [
            body_params(R.P2_M1, [R.P2_R1, 0, 0], diag([R.P2_I1] * 3)),
            body_params(R.P2_M2, [R.P2_R2, 0, 0], diag([R.P2_I2] * 3)),
        ]
        g, arm = [0.0, -R.P2_GRAVITY, 0.0], [0.0, 0.0]
    elif name == "cartpole":
        J = R.CP_POLE_INERTIA
        bodies = [
            body_params(R.CP_CART_MASS, [0, 0, 0], 1e-3 * np.eye(3)),
            body_params(R.CP_POLE_MASS, [0, 0, -R.CP_POLE_HALF], diag([J, J, 1e-3 * J])),
        ]
        g, arm = [0.0, 0.0, -R.CP_GRAVITY], [R.CP_ARMATURE, 0.0]
    else:
        Jr, Jp = R.FU_ARM_INERTIA, R.FU_PEND_INERTIA
        bodies = [
            body_params(R.FU_ARM_MASS, [0, 0, 0], diag([1e-3 * Jr, Jr, Jr])),
            body_params(R.FU_PEND_MASS, [0, 0, -R.FU_PEND_LENGTH / 2], diag([Jp, Jp, R.FU_PEND_AXIAL])),
        ]
        g, arm = [0.0, 0.0, -R.FU_GRAVITY], [0.0, 0.0]
        t_p[1, 0] = R.FU_ARM_LENGTH
    tree = dataclasses.replace(
        tree, theta_bodies=np.stack(bodies), t_p=t_p, gravity=np.array(g), armature=np.array(arm)
    )
    return RigidBodyModel(tree, tree.theta0)


@pytest.mark.parametrize("what", ["H", "c", "g", "inverse", "V"])
@pytest.mark.parametrize("name", CLOSED_FORM)
def test_float64_constants_match_closed_form_exactly(systems, name, what):
    system = systems[name]
    q, qd, qdd = _states(system, 64, seed=3)
    got = _term(_float64_model(name), what, q, qd, qdd)
    assert _rel(got, _term(system.analytic(), what, q, qd, qdd)) < EXACT_REL_TOL


# ---- its own consistency ---------------------------------------------------------------------------
def _fd_euler_lagrange(model: RigidBodyModel, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """``tau = H qdd + c + g + D qd`` from the energy alone: H_ij by polarisation of T (quadratic in qd),
    dH/dq and g = dV/dq by central differences, c from the Christoffel symbols."""
    n, h = q.shape[1], FD_STEP
    eye = np.eye(n)

    def H_of(qq):
        T = lambda v: energy(model.tree, model.theta, qq, v)[0]  # noqa: E731
        cols = [[T(np.broadcast_to(eye[i] + eye[j], qq.shape)) for j in range(n)] for i in range(n)]
        t_i = [T(np.broadcast_to(eye[i], qq.shape)) for i in range(n)]
        return np.stack(
            [np.stack([cols[i][j] - t_i[i] - t_i[j] for j in range(n)], -1) for i in range(n)], -2
        )

    H = H_of(q)
    dH = np.stack([(H_of(q + h * eye[k]) - H_of(q - h * eye[k])) / (2 * h) for k in range(n)], -1)
    V = lambda qq: energy(model.tree, model.theta, qq, np.zeros_like(qq))[1]  # noqa: E731
    g = np.stack([(V(q + h * eye[k]) - V(q - h * eye[k])) / (2 * h) for k in range(n)], -1)
    c = np.einsum("bijk,bj,bk->bi", dH - 0.5 * np.transpose(dH, (0, 3, 1, 2)), qd, qd)
    return np.einsum("bij,bj->bi", H, qdd) + c + g + model.damping * qd


@pytest.mark.parametrize("name", SYSTEMS)
def test_inverse_dynamics_satisfies_euler_lagrange_of_the_energy(systems, name):
    model = rigid_body_model(systems[name])
    q, qd, qdd = _states(systems[name], 16, seed=4)
    assert _rel(model.inverse(q, qd, qdd), _fd_euler_lagrange(model, q, qd, qdd)) < EULER_LAGRANGE_REL_TOL


@pytest.mark.parametrize("name", SYSTEMS)
def test_forward_inverts_inverse(systems, name):
    model = rigid_body_model(systems[name])
    q, qd, qdd = _states(systems[name], 64, seed=5)
    assert _rel(model.forward(q, qd, model.inverse(q, qd, qdd)), qdd) < ROUNDING_REL_TOL * 1e2


@pytest.mark.parametrize("what", TERMS)
@pytest.mark.parametrize("name", ["furuta", "wam4"])
def test_single_state_path_equals_the_batch(systems, name, what):
    """State by state (captured graphs, up to SMALL_BATCH states) vs one batched launch (more)."""
    model = rigid_body_model(systems[name])
    B = 2 * RigidBodyModel.SMALL_BATCH
    q, qd, qdd = _states(systems[name], B, seed=6)
    one = np.stack([_term(model, what, q[i : i + 1], qd[i : i + 1], qdd[i : i + 1])[0] for i in range(B)])
    np.testing.assert_allclose(one, _term(model, what, q, qd, qdd), rtol=0, atol=SAME_PATH_ATOL)


def test_single_state_path_works_off_the_main_thread(systems):
    """Warp graphs are captured on the main thread only; another thread gets plain launches."""
    model = rigid_body_model(systems["wam4"])
    q, qd, tau = _states(systems["wam4"], 1, seed=7)
    out = {}
    worker = threading.Thread(target=lambda: out.update(qdd=model.forward(q, qd, tau)))
    worker.start()
    worker.join()
    np.testing.assert_allclose(out["qdd"], model.forward(q, qd, tau), rtol=0, atol=SAME_PATH_ATOL)


@pytest.mark.parametrize("name", SYSTEMS)
def test_rk4_kernel_equals_rk4_on_the_forward_model(systems, name):
    model = rigid_body_model(systems[name])
    q, qd, tau = _states(systems[name], 4, seed=8)
    q_ref, qd_ref = rk4_step(model, q, qd, tau, 1e-3)
    one = model.single_state()
    for i in range(4):
        q1, qd1 = one.rk4(q[i], qd[i], tau[i], 1e-3)
        assert _rel(q1, q_ref[i]) < ROUNDING_REL_TOL and _rel(qd1, qd_ref[i]) < ROUNDING_REL_TOL


def _perturbed(theta: np.ndarray, n_bodies: int, seed: int) -> np.ndarray:
    """Physically consistent parameters off the nominal ones (masses, COMs, inertias, armature, damping)."""
    rng = np.random.default_rng(seed)
    th = theta.copy()
    for b in range(n_bodies):
        sl = slice(PARAMS_PER_BODY * b, PARAMS_PER_BODY * (b + 1))
        if th[sl][0] == 0.0:  # a massless body (a robot file's base link)
            continue
        m, c, Ic = split_body_params(th[sl])
        th[sl] = body_params(
            m * rng.uniform(0.6, 1.5), c + 0.01 * rng.normal(size=3), Ic * rng.uniform(0.6, 1.5)
        )
    k = PARAMS_PER_BODY * n_bodies
    th[k:] = th[k:] * rng.uniform(0.5, 2.0, th[k:].shape) + 1e-3 * rng.uniform(0, 1, th[k:].shape)
    return th


@pytest.mark.parametrize("name", SYSTEMS)
def test_regressor_is_linear_in_theta(systems, name):
    tree = rigid_body_model(systems[name]).tree
    q, qd, qdd = _states(systems[name], 32, seed=9)
    A = regressor(tree, q, qd, qdd)
    assert A.shape == (32, tree.n_dof, tree.n_params)
    thetas = np.stack([_perturbed(tree.theta0, tree.n_bodies, seed=s) for s in range(32)])  # one per state
    got = np.einsum("bnp,bp->bn", A, thetas)
    assert _rel(got, inverse_dynamics(tree, thetas, q, qd, qdd)) < ROUNDING_REL_TOL


# ---- trees read from Newton models -------------------------------------------------------------------
def _fixed_joint_spec() -> R.RobotSpec:
    """revolute (z) -> fixed (offset, tilted) -> prismatic (x) -> revolute (y): a tree with a rigid link."""
    import newton
    import warp as wp

    def build():
        b = newton.ModelBuilder(up_axis=newton.Axis.Z, gravity=(0.0, 0.0, -9.81))

        def link(m, c, d):
            return b.add_link(
                mass=m, com=wp.vec3(*c), inertia=wp.mat33(d[0], 0.005, 0.0, 0.005, d[1], 0.0, 0.0, 0.0, d[2])
            )

        tilt = wp.quat_from_axis_angle(wp.vec3(1.0, 0.0, 0.0), 0.4)
        l1 = link(2.0, (0.1, 0, 0), (0.1, 0.2, 0.25))
        l2 = link(1.0, (0, 0.05, 0.1), (0.05, 0.06, 0.04))
        l3 = link(0.7, (0.02, 0, 0), (0.03, 0.03, 0.02))
        l4 = link(0.5, (0, 0, -0.2), (0.02, 0.025, 0.015))
        joints = [
            b.add_joint_revolute(-1, l1, axis=newton.Axis.Z, label="a"),
            b.add_joint_fixed(l1, l2, parent_xform=wp.transform(wp.vec3(0.3, 0.0, 0.1), tilt), label="rigid"),
            b.add_joint_prismatic(l2, l3, axis=newton.Axis.X, armature=0.1, label="b"),
            b.add_joint_revolute(
                l3, l4, parent_xform=wp.transform(wp.vec3(0.0, 0.1, 0.0), tilt), axis=newton.Axis.Y, label="c"
            ),
        ]
        b.add_articulation(joints, label="fixed-chain")
        return b

    n = 3
    return R.RobotSpec(
        name="fixed-chain",
        joint_names=("a", "b", "c"),
        q_limits=np.array([[-3.0, 3.0]] * n),
        qd_limits=np.full(n, 2.0),
        tau_limits=np.full(n, 10.0),
        actuated=np.ones(n, bool),
        continuous=np.zeros(n, bool),
        damping=np.zeros(n),
        gravity=9.81,
        build=build,
    )


@pytest.mark.parametrize("what", ["H", "inverse", "forward", "V"])
def test_fixed_joints_are_rigid_attachments(what):
    from sim.newton_system import NewtonSystem

    spec = _fixed_joint_spec()
    system = NewtonSystem(spec, damping=False)
    model = rigid_body_model(spec)
    assert (model.tree.n_dof, model.tree.n_bodies) == (3, 4)
    q, qd, qdd = _states(system, 64, seed=10)
    assert _rel(_term(model, what, q, qd, qdd), _term(system, what, q, qd, qdd)) < NEWTON_REL_TOL


def test_unsupported_joint_type_is_named():
    import newton
    import warp as wp

    b = newton.ModelBuilder()
    link = b.add_link(mass=1.0, inertia=wp.mat33(0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.1))
    j = b.add_joint_ball(-1, link, label="shoulder")
    b.add_articulation([j])
    with pytest.raises(UnsupportedJointError, match="'shoulder'.*BALL"):
        tree_from_model(b.finalize(device="cpu"), "ball-robot")


@pytest.mark.parametrize(
    ("args", "error", "words"),
    [
        ((np.zeros((4, 3)), np.zeros((4, 3))), ShapeError, "q must have shape"),
        ((np.zeros((2, 2)), np.zeros((3, 2))), ShapeError, "qd has batch size 3"),
        ((np.array([[0.0, np.nan]]), np.zeros((1, 2))), NonFiniteError, "q holds a non-finite"),
    ],
)
def test_bad_states_raise_named_errors(systems, args, error, words):
    with pytest.raises(error, match=words):
        rigid_body_model(systems["furuta"]).coriolis(*args)


def test_model_pickles_as_tree_and_parameters(systems):
    import pickle

    model = rigid_body_model(systems["wam4"])
    q, qd, tau = _states(systems["wam4"], 3, seed=12)
    np.testing.assert_array_equal(
        pickle.loads(pickle.dumps(model)).forward(q, qd, tau), model.forward(q, qd, tau)
    )
