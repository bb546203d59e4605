"""sysid on kinematic trees read from Newton models: RNEA vs closed form / Newton / Euler-Lagrange,
linearity of the regressor, ridge and physically consistent fits, errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import sim
from learners.errors import ConfigError, UnsupportedJointError
from learners.registry import build_model
from learners.sysid import PlanarChain, SystemIdentification
from learners.sysid_tree import (
    PARAMS_PER_BODY,
    KinematicTree,
    body_params,
    split_body_params,
    tree_from_model,
    tree_from_system,
)
from sim import robots as R
from sim.errors import UnknownSystemError
from sim.generators import uniform

# Newton stores COMs, inertias, joint transforms and gravity in float32 (masses in float64), so theta0
# and the kinematics read from a model are float32-accurate: against the float64 closed form the tree
# agrees to a few float32 ulps (measured <= 5.5e-8 relative, furuta), not to 1e-10; the same tree with
# the float64 constants of sim/robots.py agrees to rounding (EXACT_REL_TOL)
ANALYTIC_REL_TOL = 3e-7
EXACT_REL_TOL = 1e-12  # the same tree with the float64 constants of sim/robots.py (measured ~5e-16)
NEWTON_REL_TOL = 1e-5  # Newton computes in float32 (measured <= 7e-7 relative)
LINEAR_REL_TOL = 1e-12  # A theta vs the RNEA at theta: float64 rounding only
EULER_LAGRANGE_REL_TOL = 1e-10  # RNEA vs autograd Euler-Lagrange of the tree's own energy (float64)
FIT_NMSE_TOL = 1e-8  # held-out tau nMSE of the ridge fit on noise-free float64 closed-form data
# Newton's float32 labels add ~1e-7 relative noise (measured nMSE 5e-12 on uniform() data): still far
# below this; kept as its own name because the floor is set by float32, not by the fit
NEWTON_FIT_NMSE_TOL = 1e-8
# L-BFGS on log-Cholesky pseudo-inertias through the many unidentifiable (flat) directions converges
# slowly for the 4-body WAM (measured 1e-9, single starts up to 1e-7); 2-DoF systems 1e-16 .. 1e-10
CONSISTENT_NMSE_TOL = 1e-6
N_TRAIN, N_TEST = 400, 300

SYSTEMS = ["pendulum2", "cartpole", "furuta", "wam4"]
CLOSED_FORM = ["pendulum2", "cartpole", "furuta"]
FIT_CASES = [("pendulum2", "analytic"), ("cartpole", "analytic"), ("furuta", "analytic"), ("wam4", "newton"),
             ("furuta", "newton")]  # fmt: skip


def _states(system, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q in the joint box (+-pi continuous), qd in +-qd_limits, qdd in +-5 qd_limits (1/s)."""
    rng = np.random.default_rng(seed)
    lim = system.q_limits.copy()
    lim[system.continuous] = [-np.pi, np.pi]
    q = rng.uniform(lim[:, 0], lim[:, 1], (n, system.n_dof))
    qd = rng.uniform(-system.qd_limits, system.qd_limits, (n, system.n_dof))
    qdd = rng.uniform(-5 * system.qd_limits, 5 * system.qd_limits, (n, system.n_dof))
    return q, qd, qdd


def _rel(a, b) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


def _nmse(pred: np.ndarray, tau: np.ndarray) -> float:
    return float(((pred - tau) ** 2).mean(0).sum() / tau.var(0).sum())


def _tau(tree: KinematicTree, theta, q, qd, qdd) -> np.ndarray:
    return tree.inverse_dynamics(torch.as_tensor(theta), q, qd, qdd).numpy()


def _perturbed_prior(tree: KinematicTree, seed: int = 3) -> np.ndarray:
    """A wrong but physically consistent prior: masses x[0.6, 1.5], shifted COMs, rotated and scaled
    COM inertias, armature / friction x[0.5, 2] + [0, 1e-3]."""
    rng = np.random.default_rng(seed)
    th = tree.theta0.copy()
    for b in range(tree.n_dof):
        sl = slice(PARAMS_PER_BODY * b, PARAMS_PER_BODY * (b + 1))
        m, c, Ic = split_body_params(th[sl])
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        Ic = R @ (Ic * rng.uniform(0.6, 1.5) + 0.1 * np.trace(Ic) * np.eye(3)) @ R.T
        th[sl] = body_params(
            m * rng.uniform(0.6, 1.5), c + 0.3 * np.linalg.norm(c) * rng.normal(size=3) + 0.01, Ic
        )
    k = PARAMS_PER_BODY * tree.n_dof
    th[k:] = th[k:] * rng.uniform(0.5, 2.0, th[k:].shape) + 1e-3 * rng.uniform(0, 1, th[k:].shape)
    return th


def _data(name: str, source: str, n: int, seed: int) -> dict[str, np.ndarray]:
    """Noise-free labelled samples, with damping: closed form (float64) or Newton (float32 inside)."""
    system = sim.load_system(name)
    if source == "newton":
        return uniform(system, n, seed).arrays
    q, qd, qdd = _states(system, n, seed)
    return {"q": q, "qd": qd, "qdd": qdd, "tau": system.analytic().inverse(q, qd, qdd)}


@pytest.fixture(scope="module", params=SYSTEMS)
def tree(request) -> KinematicTree:
    return tree_from_system(request.param, friction=True)


# ---- the RNEA ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", CLOSED_FORM)
def test_tree_matches_closed_form(name):
    system = sim.load_system(name)  # damping on: theta0's friction entries are the nominal damping
    tree = tree_from_system(name, friction=True)
    q, qd, qdd = _states(system, 200, seed=1)
    assert _rel(_tau(tree, tree.theta0, q, qd, qdd), system.analytic().inverse(q, qd, qdd)) < ANALYTIC_REL_TOL


def _float64_tree(name: str) -> KinematicTree:
    """The Newton tree with its float32 values replaced by the float64 constants of sim/robots.py."""
    tree = tree_from_system(name, friction=True)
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
    return dataclasses.replace(
        tree,
        theta_bodies=np.stack(bodies),
        t_p=t_p,
        gravity=np.array(g),
        armature_nominal=np.array(arm),
        damping_nominal=R.ROBOTS[name].damping,
    )


@pytest.mark.parametrize("name", CLOSED_FORM)
def test_tree_with_float64_constants_matches_closed_form_exactly(name):
    system = sim.load_system(name)
    tree = _float64_tree(name)
    q, qd, qdd = _states(system, 200, seed=1)
    assert _rel(_tau(tree, tree.theta0, q, qd, qdd), system.analytic().inverse(q, qd, qdd)) < EXACT_REL_TOL


@pytest.mark.parametrize("name", SYSTEMS)
def test_tree_matches_newton_inverse(name):
    system = sim.load_system(name, damping=False)
    tree = tree_from_system(name)
    q, qd, qdd = _states(system, 200, seed=2)
    assert _rel(_tau(tree, tree.theta0, q, qd, qdd), system.inverse(q, qd, qdd)) < NEWTON_REL_TOL


@pytest.mark.parametrize("name", SYSTEMS)
def test_tree_energy_matches_newton(name):
    system = sim.load_system(name, damping=False)
    tree = tree_from_system(name)
    q, qd, _ = _states(system, 200, seed=3)
    T, V = (x.numpy() for x in tree.energy(torch.as_tensor(tree.theta0), q, qd))
    Tn, Vn = system.energy(q, qd)
    assert _rel(T, Tn) < NEWTON_REL_TOL
    assert _rel(V, Vn) < NEWTON_REL_TOL  # same zero as Newton: V = -sum m g . p_com


def test_rnea_satisfies_euler_lagrange(tree):
    """tau = d/dt dL/dqd - dL/dq + D qd with L = T - V from the tree's own (forward-kinematics) energy."""
    th = torch.as_tensor(tree.theta0)
    system = sim.load_system(tree.name)
    q, qd, qdd = (torch.as_tensor(x) for x in _states(system, 16, seed=4))

    def lagrangian(qq, vv):
        T, V = tree.energy(th, qq, vv)
        return T - V

    d_qd = torch.func.grad(lagrangian, argnums=1)
    M = torch.func.vmap(torch.func.jacrev(d_qd, argnums=1))(q, qd)  # d2L/dqd2
    C = torch.func.vmap(torch.func.jacrev(d_qd, argnums=0))(q, qd)  # d2L/dqd dq
    dL = torch.func.vmap(torch.func.grad(lagrangian, argnums=0))(q, qd)
    friction = th[-tree.n_dof :] * qd
    tau_el = (M @ qdd[..., None] + C @ qd[..., None])[..., 0] - dL + friction
    assert _rel(_tau(tree, th, q, qd, qdd), tau_el) < EULER_LAGRANGE_REL_TOL


def test_mass_matrix_is_the_kinetic_energy_hessian(tree):
    th = torch.as_tensor(tree.theta0)
    q, qd, _ = _states(sim.load_system(tree.name), 50, seed=5)
    H = tree.mass_matrix(th, q).numpy()
    T = tree.energy(th, q, qd)[0].numpy()
    assert _rel(0.5 * np.einsum("bi,bij,bj->b", qd, H, qd), T) < LINEAR_REL_TOL
    np.testing.assert_allclose(H, np.transpose(H, (0, 2, 1)), atol=LINEAR_REL_TOL * np.abs(H).max())


def test_regressor_is_linear_in_theta(tree):
    q, qd, qdd = _states(sim.load_system(tree.name), 100, seed=6)
    A = tree.regressor(q, qd, qdd)
    assert A.shape == (100, tree.n_dof, tree.n_params)
    for theta in (tree.theta0, _perturbed_prior(tree)):
        tau = _tau(tree, theta, q, qd, qdd)
        assert _rel(A @ theta, tau) < LINEAR_REL_TOL


def test_inverse_dynamics_broadcasts_theta_against_states(tree):
    q, qd, qdd = _states(sim.load_system(tree.name), 30, seed=7)
    thetas = np.stack([tree.theta0, _perturbed_prior(tree)])  # [S=2, P]
    stacked = _tau(tree, thetas[:, None, :], q, qd, qdd)  # [2, B, n]
    assert stacked.shape == (2, 30, tree.n_dof)
    for s in range(2):
        np.testing.assert_allclose(
            stacked[s], _tau(tree, thetas[s], q, qd, qdd), rtol=0, atol=1e-14 * np.abs(stacked).max()
        )


# ---- fits ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name,source", FIT_CASES)
def test_ridge_fit_reproduces_held_out_torques(name, source):
    tree = tree_from_system(name, friction=True)
    model = SystemIdentification(tree, _perturbed_prior(tree), ridge=1e-6)
    model.fit(_data(name, source, N_TRAIN, seed=0))
    test = _data(name, source, N_TEST, seed=1)
    pred = model.dynamics(0).inverse(test["q"], test["qd"], test["qdd"])
    assert _nmse(pred, test["tau"]) < (NEWTON_FIT_NMSE_TOL if source == "newton" else FIT_NMSE_TOL)


@pytest.mark.parametrize("name,source", FIT_CASES[:4])
def test_consistent_fit_is_physical_and_fits(name, source):
    tree = tree_from_system(name, friction=True)
    model = SystemIdentification(tree, _perturbed_prior(tree), ridge=1e-6, consistent=True)
    theta = model.fit(_data(name, source, N_TRAIN, seed=0))
    for b in range(tree.n_dof):
        m, _, Ic = split_body_params(theta[PARAMS_PER_BODY * b : PARAMS_PER_BODY * (b + 1)])
        eig = np.linalg.eigvalsh(Ic)
        assert m > 0
        assert eig.min() > 0
        assert 2 * eig.max() <= eig.sum() * (1 + 1e-9)  # triangle inequality of a real body
    assert (theta[PARAMS_PER_BODY * tree.n_dof :] >= 0).all()  # armature, friction
    test = _data(name, source, N_TEST, seed=1)
    pred = model.dynamics(0).inverse(test["q"], test["qd"], test["qdd"])
    assert _nmse(pred, test["tau"]) < CONSISTENT_NMSE_TOL


# ---- registry and errors ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["cartpole", "furuta", "wam4"])
def test_registry_builds_the_newton_tree_with_damping(name):
    system = sim.load_system(name)
    model = build_model("sysid", system.n_dof, [0, 1], system=name)
    assert isinstance(model.description, KinematicTree)
    q, qd, qdd = _states(system, 100, seed=8)
    assert _rel(model.dynamics(1).inverse(q, qd, qdd), system.inverse(q, qd, qdd)) < NEWTON_REL_TOL


def test_registry_keeps_the_planar_chain_for_pendulum2():
    assert isinstance(build_model("sysid", 2, [0], system="pendulum2").description, PlanarChain)


def test_registry_rejects_unknown_system_and_wrong_dof():
    with pytest.raises(UnknownSystemError, match="known systems"):
        build_model("sysid", 2, [0], system="no-such-robot")
    with pytest.raises(ConfigError, match="4 DoF"):
        build_model("sysid", 2, [0], system="wam4")


def test_unsupported_joint_type_is_named():
    import newton
    import warp as wp

    b = newton.ModelBuilder()
    link = b.add_link(mass=1.0, inertia=wp.mat33(0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.1))
    j = b.add_joint_ball(-1, link, label="shoulder")
    b.add_articulation([j])
    with pytest.raises(UnsupportedJointError, match="'shoulder'.*BALL"):
        tree_from_model(b.finalize(device="cpu"), "ball-robot")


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


def test_fixed_joints_are_rigid_attachments():
    from sim.newton_system import NewtonSystem

    spec = _fixed_joint_spec()
    system = NewtonSystem(spec, damping=False)
    tree = tree_from_model(spec.build().finalize(device="cpu"), spec.name)
    assert (tree.n_dof, tree.n_bodies) == (3, 4)
    q, qd, qdd = _states(system, 100, seed=9)
    assert _rel(_tau(tree, tree.theta0, q, qd, qdd), system.inverse(q, qd, qdd)) < NEWTON_REL_TOL
    assert (
        _rel(tree.energy(torch.as_tensor(tree.theta0), q, qd)[1].numpy(), system.energy(q, qd)[1])
        < NEWTON_REL_TOL
    )
