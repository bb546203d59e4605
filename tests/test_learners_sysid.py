"""sysid on kinematic trees (sim's rigid-body regressor plus friction columns): the description's
dynamics against Newton, linearity of the regressor and its Coulomb column, ridge and physically
consistent fits (the Quanser and WAM configurations included), the fast numpy view, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import sim
from learners.errors import ConfigError
from learners.models.actuation import smooth_sign
from learners.registry import build_model
from learners.sysid import PlanarChain, SystemIdentification
from learners.sysid_tree import COULOMB_V_EPS, TreeRegressor, tree_from_system
from sim.errors import UnknownSystemError
from sim.generators import uniform
from sim.kinematic_tree import PARAMS_PER_BODY, body_params, split_body_params

NEWTON_REL_TOL = 1e-5  # Newton computes in float32 (measured <= 1.3e-6 relative)
LINEAR_REL_TOL = 1e-12  # A theta vs the inverse dynamics at theta: float64 rounding only
VIEW_REL_TOL = 1e-12  # the numpy view vs the torch model: the same float64 computation
FIT_NMSE_TOL = 1e-8  # held-out tau nMSE of the ridge fit on noise-free float64 closed-form data
# Newton's float32 labels add ~1e-7 relative noise (measured nMSE 5e-12 on uniform() data): still far
# below this; kept as its own name because the floor is set by float32, not by the fit
NEWTON_FIT_NMSE_TOL = 1e-8
# L-BFGS on log-Cholesky pseudo-inertias through the many unidentifiable (flat) directions converges
# slowly for the 4-body WAM (measured 1e-9, single starts up to 1e-7); 2-DoF systems 1e-16 .. 1e-10
CONSISTENT_NMSE_TOL = 1e-6
# noise-free data with Coulomb friction: the fitted model reproduces the torques (measured ~1e-12)
FRICTION_FIT_REL_TOL = 1e-6
N_TRAIN, N_TEST = 400, 300

SYSTEMS = ["pendulum2", "cartpole", "furuta", "wam4"]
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


def _tau(desc: TreeRegressor, theta, q, qd, qdd) -> np.ndarray:
    return desc.inverse_dynamics(torch.as_tensor(theta), q, qd, qdd).numpy()


def _perturbed_prior(desc: TreeRegressor, seed: int = 3) -> np.ndarray:
    """A wrong but physically consistent prior: masses x[0.6, 1.5], shifted COMs, rotated and scaled
    COM inertias, armature / friction x[0.5, 2] + [0, 1e-3]."""
    rng = np.random.default_rng(seed)
    th = desc.theta0.copy()
    for b in range(desc.n_bodies):
        sl = slice(PARAMS_PER_BODY * b, PARAMS_PER_BODY * (b + 1))
        m, c, Ic = split_body_params(th[sl])
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        Ic = R @ (Ic * rng.uniform(0.6, 1.5) + 0.1 * np.trace(Ic) * np.eye(3)) @ R.T
        th[sl] = body_params(
            m * rng.uniform(0.6, 1.5), c + 0.3 * np.linalg.norm(c) * rng.normal(size=3) + 0.01, Ic
        )
    k = PARAMS_PER_BODY * desc.n_bodies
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
def desc(request) -> TreeRegressor:
    return tree_from_system(request.param, friction=True, coulomb=True)


# ---- the description's dynamics -----------------------------------------------------------------------
@pytest.mark.parametrize("name", SYSTEMS)
def test_description_matches_newton_inverse(name):
    system = sim.load_system(name)
    desc = tree_from_system(name, friction=True, coulomb=True)  # nominal: the system's damping, no Coulomb
    q, qd, qdd = _states(system, 200, seed=2)
    assert _rel(_tau(desc, desc.theta0, q, qd, qdd), system.inverse(q, qd, qdd)) < NEWTON_REL_TOL


@pytest.mark.parametrize("name", SYSTEMS)
def test_potential_matches_newton(name):
    system = sim.load_system(name)
    desc = tree_from_system(name)
    q, qd, _ = _states(system, 50, seed=3)
    assert (
        _rel(desc.potential(torch.as_tensor(desc.theta0), q).numpy(), system.energy(q, qd)[1])
        < NEWTON_REL_TOL
    )


def test_regressor_is_linear_in_theta(desc):
    q, qd, qdd = _states(sim.load_system(desc.name), 100, seed=6)
    A = desc.regressor(q, qd, qdd)
    assert A.shape == (100, desc.n_dof, desc.n_params)
    for theta in (desc.theta0, _perturbed_prior(desc)):
        assert _rel(A @ theta, _tau(desc, theta, q, qd, qdd)) < LINEAR_REL_TOL


def test_coulomb_column_is_the_smooth_sign(desc):
    q, qd, qdd = _states(sim.load_system(desc.name), 20, seed=7)
    A = desc.regressor(q, qd, qdd)
    n = desc.n_dof
    expected = np.eye(n) * smooth_sign(qd, COULOMB_V_EPS, "tanh3")[:, None, :]
    np.testing.assert_array_equal(A[..., -n:], expected)


def test_inverse_dynamics_broadcasts_theta_against_states(desc):
    q, qd, qdd = _states(sim.load_system(desc.name), 30, seed=7)
    thetas = np.stack([desc.theta0, _perturbed_prior(desc)])  # [S=2, P]
    stacked = _tau(desc, thetas[:, None, :], q, qd, qdd)  # [2, B, n]
    assert stacked.shape == (2, 30, desc.n_dof)
    for s in range(2):
        np.testing.assert_allclose(
            stacked[s], _tau(desc, thetas[s], q, qd, qdd), rtol=0, atol=1e-14 * np.abs(stacked).max()
        )


@pytest.mark.parametrize("what", ["inverse", "forward", "energy"])
def test_numpy_view_equals_the_torch_model(desc, what):
    model = SystemIdentification(desc, _perturbed_prior(desc), seeds=[0, 1])
    q, qd, qdd = _states(sim.load_system(desc.name), 20, seed=8)
    view, generic = model.dynamics(1), super(SystemIdentification, model).dynamics(1)
    args = (q, qd) if what == "energy" else (q, qd, qdd)
    got, ref = getattr(view, what)(*args), getattr(generic, what)(*args)
    assert _rel(np.asarray(got), np.asarray(ref)) < VIEW_REL_TOL


# ---- fits ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name,source", FIT_CASES)
def test_ridge_fit_reproduces_held_out_torques(name, source):
    desc = tree_from_system(name, friction=True)
    model = SystemIdentification(desc, _perturbed_prior(desc), ridge=1e-6)
    model.fit(_data(name, source, N_TRAIN, seed=0))
    test = _data(name, source, N_TEST, seed=1)
    pred = model.dynamics(0).inverse(test["q"], test["qd"], test["qdd"])
    assert _nmse(pred, test["tau"]) < (NEWTON_FIT_NMSE_TOL if source == "newton" else FIT_NMSE_TOL)


# L-BFGS through the flat directions: 15-50 s on 2 cores except the cart-pole (~1 s)
CONSISTENT_CASES = [
    c if c[0] == "cartpole" else pytest.param(*c, marks=pytest.mark.slow) for c in FIT_CASES[:4]
]


@pytest.mark.parametrize("name,source", CONSISTENT_CASES)
def test_consistent_fit_is_physical_and_fits(name, source):
    desc = tree_from_system(name, friction=True)
    model = SystemIdentification(desc, _perturbed_prior(desc), ridge=1e-6, consistent=True)
    theta = model.fit(_data(name, source, N_TRAIN, seed=0))
    for b in range(desc.n_bodies):
        m, _, Ic = split_body_params(theta[PARAMS_PER_BODY * b : PARAMS_PER_BODY * (b + 1)])
        eig = np.linalg.eigvalsh(Ic)
        assert m > 0
        assert eig.min() > 0
        assert 2 * eig.max() <= eig.sum() * (1 + 1e-9)  # triangle inequality of a real body
    assert (theta[PARAMS_PER_BODY * desc.n_bodies :] >= 0).all()  # armature, friction
    test = _data(name, source, N_TEST, seed=1)
    pred = model.dynamics(0).inverse(test["q"], test["qd"], test["qdd"])
    assert _nmse(pred, test["tau"]) < CONSISTENT_NMSE_TOL


def _friction_truth(desc: TreeRegressor, seed: int) -> np.ndarray:
    """Parameters off the nominal ones with viscous and Coulomb friction on every joint."""
    theta = _perturbed_prior(desc, seed)
    n = desc.n_dof
    theta[-2 * n :] = np.linspace(0.05, 0.3, 2 * n)  # viscous, then Coulomb
    return theta


@pytest.mark.parametrize(
    ("name", "weights"), [("furuta", None), ("cartpole", None), ("wam4", "std")]
)  # the control experiments' configurations: Quanser unweighted, WAM rows by 1/std(tau_j)
def test_friction_fit_reproduces_noise_free_torques(name, weights):
    desc = tree_from_system(name, friction=True, coulomb=True)
    truth = _friction_truth(desc, seed=4)
    q, qd, qdd = _states(sim.load_system(name), N_TRAIN, seed=5)
    tau = desc.dynamics(truth).inverse(q, qd, qdd)
    model = SystemIdentification(desc, desc.theta0, ridge=1e-9, joint_weights=weights)
    model.fit({"q": q, "qd": qd, "qdd": qdd, "tau": tau})
    q, qd, qdd = _states(sim.load_system(name), N_TEST, seed=6)
    fitted = model.dynamics(0)
    assert _rel(fitted.inverse(q, qd, qdd), desc.dynamics(truth).inverse(q, qd, qdd)) < FRICTION_FIT_REL_TOL


def test_quanser_configuration_recovers_the_pendulum_energy():
    """Fitted on noise-free closed-form torques, the Furuta sysid has the true upright energy (what the
    energy swing-up needs: V(up) - V(down) is identifiable from the gravity torque alone)."""
    system = sim.load_system("furuta")
    desc = tree_from_system("furuta", friction=True, coulomb=True)
    model = SystemIdentification(desc, _perturbed_prior(desc, seed=2), ridge=1e-9)
    model.fit(_data("furuta", "analytic", N_TRAIN, seed=0))
    ends = np.array([[0.0, 0.0], [0.0, math.pi]])
    _, v = model.dynamics(0).energy(ends, np.zeros((2, 2)))
    _, v_true = system.analytic().energy(ends, np.zeros((2, 2)))
    assert v[1] - v[0] == pytest.approx(v_true[1] - v_true[0], rel=FRICTION_FIT_REL_TOL)


def test_std_weights_balance_the_joints():
    desc = tree_from_system("wam4")
    model = SystemIdentification(desc, desc.theta0, joint_weights="std")
    tau = np.array([[1.0, 0.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0]]) * np.array([10.0, 1.0, 1e-6, 0.5])
    tau[:, 1:] += np.array([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0]]) * np.array([1.0, 1e-6, 0.5])
    w = model._weights(tau)
    np.testing.assert_allclose(w * np.std(tau, 0), [1.0, 1.0, 1e-6 / 0.1, 1.0], rtol=1e-12)


def test_bad_joint_weights_are_rejected():
    desc = tree_from_system("furuta")
    with pytest.raises(ConfigError, match="joint_weights"):
        SystemIdentification(desc, desc.theta0, joint_weights="variance")
    with pytest.raises(ConfigError, match="2 positive numbers"):
        SystemIdentification(desc, desc.theta0, joint_weights=[1.0, -1.0])


def test_bad_coulomb_width_is_a_config_error():
    with pytest.raises(ConfigError, match="v_eps"):
        tree_from_system("furuta", coulomb=True, coulomb_v_eps=0.0)


# ---- registry and errors ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["cartpole", "furuta", "wam4"])
def test_registry_builds_the_newton_tree_with_damping(name):
    system = sim.load_system(name)
    model = build_model("sysid", system.n_dof, [0, 1], system=name)
    assert isinstance(model.description, TreeRegressor)
    q, qd, qdd = _states(system, 100, seed=8)
    assert _rel(model.dynamics(1).inverse(q, qd, qdd), system.inverse(q, qd, qdd)) < NEWTON_REL_TOL


def test_registry_keeps_the_planar_chain_for_pendulum2():
    assert isinstance(build_model("sysid", 2, [0], system="pendulum2").description, PlanarChain)


def test_registry_rejects_unknown_system_and_wrong_dof():
    with pytest.raises(UnknownSystemError, match="known systems"):
        build_model("sysid", 2, [0], system="no-such-robot")
    with pytest.raises(ConfigError, match="4 DoF"):
        build_model("sysid", 2, [0], system="wam4")
