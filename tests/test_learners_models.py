"""Models: forward/inverse consistency, protocol views, singular Hessians, sysid recovery."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learners.errors import EnergyNotAvailableError, SingularHessianError, UnknownModelError
from learners.registry import MODEL_NAMES, build_model
from learners.sysid import SystemIdentification, pendulum2_chain, regressor
from sim.protocol import DynamicsModel

IDENTITY_TOL = 1e-9  # forward o inverse in float64
SYSID_PRED_TOL = 1e-10  # relative torque error of the recovered parameters
README_TOL = 1e-5  # README constants are rounded to 6 digits
TANH_TOL = {torch.float32: 2.5e-7, torch.float64: 5e-16}  # learners.nets.tanh vs torch.tanh (2 ulp of 1)
SEEDS = [3, 5, 7]
PHYSICS_MODELS = ["delan-structured", "hnn-structured", "delan-blackbox", "hnn-blackbox", "sysid"]


def _states(S=len(SEEDS), B=16, scale=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [scale * torch.randn(S, B, 2, generator=g, dtype=torch.float64) for _ in range(3)]


def _model(name, **kw):
    return build_model(name, 2, SEEDS, width=16, depth=2, continuous=[True, True], dtype=torch.float64, **kw)


@pytest.mark.parametrize("name", PHYSICS_MODELS)
def test_forward_inverse_identity(name):
    model = _model(name)
    q, qd, tau = _states()
    if name == "hnn-blackbox":  # an untrained H has bounded dH/dp: pick qd in its range, qd = H_p(q, p)
        qd = model.velocity(q, 0.1 * qd).detach()
    with torch.no_grad():
        qdd, valid = model.forward_t(q, qd, tau)
        assert valid.float().mean() > 0.1, "too few samples with a defined forward map"
        tau2 = model.inverse_t(q, qd, qdd)
    err = (tau2 - tau)[valid].abs().max().item()
    assert err < IDENTITY_TOL * (1 + tau.abs().max().item())


def test_ffnn_has_two_independent_nets_and_no_energy():
    model = _model("ffnn")
    fwd = {id(p) for p in model.forward_net.parameters()}
    inv = {id(p) for p in model.inverse_net.parameters()}
    assert fwd and inv and not fwd & inv
    with pytest.raises(EnergyNotAvailableError):
        model.dynamics(0).energy(np.zeros((2, 2)), np.zeros((2, 2)))


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_seed_view_is_a_dynamics_model_matching_the_stack(name):
    model = _model(name)
    view = model.dynamics(1)
    assert isinstance(view, DynamicsModel)
    q, qd, qdd = (x[0].numpy() for x in _states())
    tau_all = model.dynamics().inverse(q, qd, qdd)
    tau_1 = view.inverse(q, qd, qdd)
    assert tau_all.shape == (len(SEEDS), 16, 2) and tau_1.shape == (16, 2)
    np.testing.assert_allclose(tau_1, tau_all[1], rtol=0, atol=1e-12)
    H = view.mass_matrix(q)
    assert H.shape == (16, 2, 2)
    if name not in ("delan-structured", "hnn-structured", "sysid"):
        return  # black-box maps are not quadratic in qd / linear in qdd before training
    # the inverse model of a mechanical system decomposes: tau = H qdd + c + g
    np.testing.assert_allclose(
        np.einsum("bij,bj->bi", H, qdd) + view.coriolis(q, qd) + view.gravity(q), tau_1, atol=1e-8
    )


def test_stacked_seeds_have_independent_initialisations():
    a = _model("delan-blackbox")
    b = build_model("delan-blackbox", 2, [5], width=16, depth=2, continuous=[True, True], dtype=torch.float64)
    wa, wb = a.net.weights[0].detach(), b.net.weights[0].detach()
    assert torch.equal(wa[1], wb[0])  # seed 5 is seed 5, stacked or alone
    assert not torch.equal(wa[0], wa[1])


def test_blackbox_lagrangian_reports_singular_hessian_per_sample():
    model = _model("delan-blackbox")
    with torch.no_grad():  # L independent of qd: d2L/dqd2 = 0 everywhere
        model.net.weights[0][:, 4:, :] = 0.0
    q, qd, tau = (x[0].numpy() for x in _states())
    qdd, valid = model.dynamics().forward_checked(q, qd, tau)
    assert not valid.any()
    assert np.isnan(qdd).all() and not np.isinf(qdd).any()
    with pytest.raises(SingularHessianError) as exc:
        model.dynamics(0).forward(q, qd, tau)
    assert exc.value.mask.shape == (16,) and exc.value.mask.all()


def test_unknown_model_name_lists_the_known_ones():
    with pytest.raises(UnknownModelError, match="delan-structured"):
        build_model("delan", 2, [0])


def test_pendulum2_chain_reproduces_the_reference_dynamics():
    import sim

    truth = sim.load_system("pendulum2", damping=False).analytic()
    chain, theta0 = pendulum2_chain()
    model = SystemIdentification(chain, theta0).dynamics(0)
    q, qd, qdd = (x[0].numpy() for x in _states(seed=1))
    np.testing.assert_allclose(model.inverse(q, qd, qdd), truth.inverse(q, qd, qdd), atol=README_TOL)
    np.testing.assert_allclose(model.mass_matrix(q), truth.mass_matrix(q), atol=README_TOL)
    T, V = model.energy(q, qd)
    Tt, Vt = truth.energy(q, qd)
    np.testing.assert_allclose(T, Tt, atol=README_TOL)
    np.testing.assert_allclose(V - V[0], Vt - Vt[0], atol=README_TOL)


@pytest.mark.parametrize("consistent", [False, True])
def test_sysid_recovers_known_parameters_on_synthetic_data(consistent):
    chain, theta0 = pendulum2_chain(friction=True)
    theta_true = np.array([1.3, 0.4, 0.05, 0.5, 0.7, 0.45, -0.02, 0.4, 0.1, 0.05])  # consistent: Io >= m|c|^2
    rng = np.random.default_rng(0)
    q, qd, qdd = (rng.uniform(-3, 3, (400, 2)) for _ in range(3))
    A = regressor(chain, q, qd, qdd)
    tau = A @ theta_true
    model = SystemIdentification(chain, theta0, ridge=1e-9, consistent=consistent)
    theta = model.fit({"q": q, "qd": qd, "qdd": qdd, "tau": tau})
    pred = model.dynamics(0).inverse(q, qd, qdd)
    assert np.abs(pred - tau).max() < (1e-6 if consistent else SYSID_PRED_TOL) * np.abs(tau).max()
    # identifiable part of theta is recovered exactly: project onto the row space of A
    Af = A.reshape(-1, chain.n_params)
    _, s, vt = np.linalg.svd(Af, full_matrices=False)
    rows = vt[s > 1e-8 * s[0]]
    np.testing.assert_allclose(rows @ theta, rows @ theta_true, atol=1e-5 if consistent else 1e-9)
    if consistent:
        m = theta[[0, 4]]
        assert (m > 0).all()


def test_warp_bridge_agrees_with_reference():
    ref = _model("delan-structured", use_warp=False)
    fast = _model("delan-structured", use_warp=True)
    fast.load_state_dict(ref.state_dict())
    q, qd, qdd = _states(B=4)
    np.testing.assert_allclose(
        fast.inverse_t(q, qd, qdd).detach(), ref.inverse_t(q, qd, qdd).detach(), atol=1e-10
    )
    np.testing.assert_allclose(
        fast.forward_t(q, qd, qdd)[0].detach(), ref.forward_t(q, qd, qdd)[0].detach(), atol=1e-10
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_hidden_layer_tanh_equals_torch_tanh_and_its_derivatives(dtype):
    """learners.nets.tanh (2 sigmoid(2a) - 1): values within 2 ulp of 1 of torch.tanh over the range
    where tanh saturates, the first and second derivatives those of tanh (gradcheck in float64)."""
    from learners.nets import tanh

    a = torch.linspace(-12.0, 12.0, 20001, dtype=dtype)
    assert (tanh(a) - torch.tanh(a)).abs().max().item() <= TANH_TOL[dtype]
    assert tanh(torch.zeros(3, dtype=dtype)).abs().max().item() == 0.0  # odd: exactly 0 at 0
    x = torch.linspace(-3.0, 3.0, 7, dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(tanh(x).sum(), x, create_graph=True)
    torch.testing.assert_close(g, 1.0 - torch.tanh(x) ** 2, rtol=1e-14, atol=1e-15)
    assert torch.autograd.gradcheck(tanh, (x,)) and torch.autograd.gradgradcheck(tanh, (x,))


@pytest.mark.parametrize("activation", ["tanh", "softplus", "sigmoid"])
@pytest.mark.parametrize("depth", [1, 3])
def test_mlp_gradient_and_hessian_vector_product_equal_autograd(activation: str, depth: int):
    """StackedMLP.gradient_hvp (hand-written reverse pass and its tangent) against torch's double
    backward, with input / output scales set."""
    from learners.nets import StackedMLP, seed_generators

    net = StackedMLP(5, 1, 12, depth, activation, seed_generators([3, 4]), torch.float64)
    net.set_scales(in_scale=torch.linspace(0.5, 2.0, 5), out_scale=torch.tensor([1.7]))
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(2, 6, 5, generator=gen, dtype=torch.float64).requires_grad_(True)
    u = torch.randn(2, 6, 5, generator=gen, dtype=torch.float64)
    y, g, hu = net.gradient_hvp(x, u)
    (g_ref,) = torch.autograd.grad(net(x).sum(), x, create_graph=True)
    (hu_ref,) = torch.autograd.grad((g_ref * u).sum(), x)
    np.testing.assert_allclose(y.detach(), net(x)[..., 0].detach(), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(g.detach(), g_ref.detach(), rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(hu.detach(), hu_ref, rtol=1e-12, atol=1e-13)
    assert net.gradient_hvp(x)[2] is None
    np.testing.assert_allclose(net.gradient_hvp(x)[1].detach(), g_ref.detach(), rtol=1e-12, atol=1e-13)


def test_blackbox_lagrangian_residual_equals_its_full_hessian_form():
    """inverse_t (one Hessian-vector product) equals L_vv qdd + L_vq qd - L_q from the full Hessian."""
    model = build_model(
        "delan-blackbox", 3, [0, 1], width=16, depth=3, continuous=[True, False, True], dtype=torch.float64
    )
    gen = torch.Generator().manual_seed(2)
    q, qd, qdd = (torch.randn(2, 7, 3, generator=gen, dtype=torch.float64) for _ in range(3))
    _, L_q, _, L_vv, L_vq = model._derivs(q, qd, True)
    want = (L_vv @ qdd.unsqueeze(-1) + L_vq @ qd.unsqueeze(-1)).squeeze(-1) - L_q
    np.testing.assert_allclose(model.inverse_t(q, qd, qdd).detach(), want.detach(), atol=1e-13)
