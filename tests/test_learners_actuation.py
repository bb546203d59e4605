"""Friction and actuator models: non-negative dissipative friction, forward/inverse consistency
through the wrapper, recovery of known friction by training, the black-box actuator's penalty,
seed independence, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learners.checkpoint import load_checkpoint, save_checkpoint
from learners.errors import ConfigError
from learners.models.actuation import (
    AUTO_TAU_SCALE,
    SMOOTH_SIGNS,
    Actuated,
    FrictionConfig,
    StackedFriction,
    friction_force,
    friction_force_at,
    joint_friction_terms,
    smooth_sign,
    wrap_model,
)
from learners.models.base import StackedModel
from learners.registry import build_model
from sim.protocol import DynamicsModel

IDENTITY_TOL = 1e-9  # forward o inverse through the wrapper, float64 (relative to max |u|)
DECOMP_TOL = 1e-9  # u = H qdd + c + g + f(qd) of the white-box wrapper
NATIVE_TOL = 1e-9  # Hamiltonian native equations vs the inner model with tau - f
RECOVERY_RTOL = 1e-3  # relative error of recovered viscous / Coulomb coefficients (measured ~2e-7)
STRIBECK_RTOL = 2e-2  # relative error of recovered Stribeck coefficients (measured <= 2e-3)
RECOVERY_STEPS = 400  # full-batch Adam steps of the viscous + Coulomb fit
STRIBECK_STEPS = 800  # ... of the Stribeck fit (a narrow valley between Coulomb and stiction)
ROUNDTRIP_TOL = 0.0  # state_dict round trip is exact
FLOAT_LAW_RTOL = 1e-15  # the friction law on floats (math) vs numpy (its own tanh / exp): ulps
ENERGY_TOL = 1e-8  # energy drift of the frictionless inner model over the rollout (measured ~1e-10)
ROLLOUT_STEPS, ROLLOUT_DT = 25, 0.02  # unforced rollouts (s)
SEEDS = [0, 1]
N_DOF = 2
ALL_TERMS = FrictionConfig(viscous=True, coulomb=True, stiction=True)
ALL_KEYS = ("viscous", "coulomb", "stiction")
PHYSICS = ["delan-structured", "delan-blackbox", "hnn-structured", "hnn-blackbox"]


def _inner(name="delan-structured", seeds=SEEDS):
    return build_model(name, N_DOF, seeds, width=8, depth=2, continuous=[True, True], dtype=torch.float64)


def _states(B=32, seed=0, S=len(SEEDS)):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(S, B, N_DOF, generator=g, dtype=torch.float64) for _ in range(3)]


def _perturb_actuator(model: Actuated, scale=0.2, seed=1):
    """Make G(q) != I: random output layer of the G network."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in (model.g_net.weights[-1], model.g_net.biases[-1]):
            p.copy_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))


def _set_coefficients(fr: StackedFriction, **values):
    """Set softplus-parametrised coefficients, e.g. ``viscous=[[...], [...]]`` ([S, n])."""
    with torch.no_grad():
        for k, v in values.items():
            v = torch.as_tensor(v, dtype=torch.float64)
            getattr(fr, f"raw_{k}").copy_(v + torch.log(-torch.expm1(-v)))


# ---- friction -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cfg",
    [
        FrictionConfig(viscous=True, coulomb=False),
        FrictionConfig(viscous=False, coulomb=True),
        FrictionConfig(viscous=False, coulomb=False, stiction=True),
        FrictionConfig(viscous=False, coulomb=False, stribeck=True),
        ALL_TERMS,
    ],
    ids=["viscous", "coulomb", "stiction", "stribeck", "all"],
)
def test_friction_is_nonnegative_and_opposes_motion(cfg):
    fr = StackedFriction(cfg, N_DOF, len(SEEDS), torch.float64)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():  # random raw parameters, including very negative ones
        for n, p in fr.named_parameters():
            if n != "raw_stribeck_velocity":
                p.copy_(3.0 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    assert all((c >= 0).all() for c in fr.coefficients().values())
    if "static" in fr.coefficients():
        co = fr.coefficients()
        assert (co["static"] >= co.get("coulomb", torch.zeros(()))).all()  # F_s >= F_c
    qd = torch.linspace(-5, 5, 201, dtype=torch.float64).reshape(1, -1, 1).expand(len(SEEDS), -1, N_DOF)
    f = fr(qd)
    power = f * qd  # the force on the system is -f: dissipated power -f.qd <= 0
    assert (power >= 0).all()
    slow = torch.tensor([-0.05, -0.01, 0.01, 0.05], dtype=torch.float64)  # |qd| <= v_s: all terms act
    slow = slow.reshape(1, -1, 1).expand(len(SEEDS), -1, N_DOF)
    assert (fr(slow) * slow > 0).all()
    assert torch.equal(f[qd == 0], torch.zeros_like(f[qd == 0]))  # smooth: zero at rest
    # odd in qd and differentiable at rest
    torch.testing.assert_close(fr(-qd), -f, rtol=0, atol=1e-15)
    qd0 = torch.zeros(len(SEEDS), 1, N_DOF, dtype=torch.float64, requires_grad=True)
    (slope,) = torch.autograd.grad(fr(qd0).sum(), qd0)
    assert torch.isfinite(slope).all() and (slope > 0).all()


def test_friction_coefficients_are_softplus_of_raw_and_only_active_terms_have_parameters():
    fr = StackedFriction(FrictionConfig(viscous=True, coulomb=False), N_DOF, 3, torch.float64)
    assert sorted(n for n, _ in fr.named_parameters()) == ["raw_viscous"]
    assert fr.raw_viscous.shape == (3, N_DOF)
    torch.testing.assert_close(
        fr.coefficients()["viscous"], torch.full((3, N_DOF), 0.01, dtype=torch.float64)
    )


def test_friction_config_from_terms_and_errors():
    cfg = FrictionConfig.from_terms("viscous, stribeck", v_eps=0.05)
    assert cfg.use_viscous and cfg.use_coulomb and cfg.use_stiction and cfg.v_eps == 0.05
    assert not FrictionConfig.from_terms([]).enabled
    with pytest.raises(ConfigError, match="unknown friction term"):
        FrictionConfig.from_terms("viscous,drag")
    with pytest.raises(ConfigError, match="v_eps"):
        FrictionConfig(v_eps=0.0)


# ---- wrapper ------------------------------------------------------------------------------------
def test_wrap_model_returns_the_model_unchanged_without_options():
    inner = _inner()
    assert wrap_model(inner) is inner
    assert wrap_model(inner, None, "whitebox") is inner
    assert wrap_model(inner, FrictionConfig(viscous=False, coulomb=False)) is inner
    assert isinstance(wrap_model(inner, actuator="blackbox"), Actuated)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: wrap_model(_inner(), ALL_TERMS, "greybox"), "unknown actuator"),
        (lambda: wrap_model(_inner(), ALL_TERMS, width=4), "unknown actuator option"),
        (lambda: wrap_model(_inner(), {"viscous": True, "drag": 1.0}), "unknown friction option"),
        (lambda: wrap_model(_inner("ffnn"), ALL_TERMS), "physics model"),
        (lambda: wrap_model(wrap_model(_inner(), ALL_TERMS), ALL_TERMS), "already"),
    ],
    ids=["actuator", "option", "friction-option", "ffnn", "twice"],
)
def test_wrap_model_refuses_bad_options_and_models(call, match):
    with pytest.raises(ConfigError, match=match):
        call()


@pytest.mark.parametrize("actuator", ["whitebox", "blackbox"])
@pytest.mark.parametrize("name", PHYSICS)
def test_forward_inverse_identity_through_the_wrapper(name, actuator):
    inner = _inner(name)
    model = wrap_model(inner, ALL_TERMS, actuator)
    assert (model.name, model.coords, model.has_energy) == (inner.name, inner.coords, inner.has_energy)
    if actuator == "blackbox":
        _perturb_actuator(model)
    _set_coefficients(model.friction, viscous=[[0.3, 0.1], [0.2, 0.4]], coulomb=[[0.5, 0.2], [0.1, 0.3]])
    q, qd, u = _states(B=64)
    if name == "hnn-blackbox":  # an untrained H has bounded dH/dp: pick qd in its range
        qd = inner.velocity(q, 0.1 * qd).detach()
    with torch.no_grad():
        qdd, valid = model.forward_t(q, qd, u)
        assert valid.sum() >= 5, "too few samples with a defined forward map"
        u2 = model.inverse_t(q, qd, qdd)
        u3, qdd3, valid3 = model.inverse_forward_t(q, qd, qdd, u)
    err = (u2 - u)[valid].abs().max().item()
    assert err < IDENTITY_TOL * (1 + u.abs().max().item())
    torch.testing.assert_close(u3[valid], u2[valid], rtol=0, atol=IDENTITY_TOL)
    torch.testing.assert_close(qdd3[valid3], qdd[valid], rtol=0, atol=IDENTITY_TOL)


@pytest.mark.parametrize("name", ["delan-structured", "hnn-structured"])
def test_whitebox_inverse_is_rigid_body_plus_friction_in_the_numpy_view(name):
    model = wrap_model(_inner(name), ALL_TERMS)
    _set_coefficients(model.friction, viscous=[[0.3, 0.1], [0.2, 0.4]], coulomb=[[0.5, 0.2], [0.1, 0.3]])
    view = model.dynamics(1)
    assert isinstance(view, DynamicsModel)
    q, qd, qdd = (x[0].numpy() for x in _states())
    f = model.friction_t(torch.as_tensor(qd)).detach()[1].numpy()
    rigid = np.einsum("bij,bj->bi", view.mass_matrix(q), qdd) + view.coriolis(q, qd) + view.gravity(q)
    np.testing.assert_allclose(view.inverse(q, qd, qdd), rigid + f, rtol=0, atol=DECOMP_TOL)
    assert np.abs(f).max() > 0.1  # the friction term is really there
    T, V = view.energy(q, qd)
    T0, V0 = model.inner.dynamics(1).energy(q, qd)
    np.testing.assert_array_equal(T, T0)  # friction is not part of the energy
    np.testing.assert_array_equal(V, V0)


@pytest.mark.parametrize("actuator", ["whitebox", "blackbox"])
@pytest.mark.parametrize("name", ["hnn-structured", "hnn-blackbox"])
def test_hamiltonian_native_equations_see_friction_at_the_velocity(name, actuator):
    inner = _inner(name)
    model = wrap_model(inner, ALL_TERMS, actuator)
    if actuator == "blackbox":
        _perturb_actuator(model)
    q, p, u = _states(B=16)
    p = 0.1 * p
    with torch.no_grad():
        qd, pdot = model.rhs_native_t(q, p, u)
        qd_i, pdot_i = inner.rhs_native_t(q, p, model.generalized_force_t(q, inner.velocity(q, p), u))
        u2 = model.inverse_native_t(q, p, pdot)
    torch.testing.assert_close(qd, qd_i, rtol=0, atol=NATIVE_TOL)
    torch.testing.assert_close(pdot, pdot_i, rtol=0, atol=NATIVE_TOL)
    torch.testing.assert_close(u2, u, rtol=0, atol=NATIVE_TOL * (1 + u.abs().max().item()))
    # friction dissipates: at u = 0 the friction part of pdot does negative work on qd
    with torch.no_grad():
        _, pdot_free = inner.rhs_native_t(q, p, torch.zeros_like(u))
        _, pdot_fric = model.rhs_native_t(q, p, torch.zeros_like(u))
    assert (((pdot_fric - pdot_free) * qd).sum(-1) <= 0).all()


def test_lagrangian_rhs_matches_forward():
    model = wrap_model(_inner(), ALL_TERMS, "blackbox")
    _perturb_actuator(model)
    q, qd, u = _states(B=8)
    with torch.no_grad():
        v, qdd, ok = model.rhs_t(q, qd, u)
        qdd2, _ = model.forward_t(q, qd, u)
    assert torch.equal(v, qd) and ok.all()
    torch.testing.assert_close(qdd, qdd2, rtol=0, atol=0)


# ---- learning -----------------------------------------------------------------------------------
class _AnalyticPendula(StackedModel):
    """Known analytic inner model: two uncoupled pendula, ``H = diag(m)``, ``g = k sin q``."""

    name = "analytic-pendula"
    M = torch.tensor([0.7, 0.3], dtype=torch.float64)
    K = torch.tensor([2.0, 0.8], dtype=torch.float64)

    def inverse_t(self, q, qd, qdd):
        return self.M * self._t(qdd) + self.K * torch.sin(self._t(q))

    def forward_t(self, q, qd, tau):
        qdd = (self._t(tau) - self.K * torch.sin(self._t(q))) / self.M
        return qdd, torch.isfinite(qdd).all(-1)

    def energy_t(self, q, qd):
        return 0.5 * (self.M * self._t(qd) ** 2).sum(-1), -(self.K * torch.cos(self._t(q))).sum(-1)


def _fit_friction(cfg: FrictionConfig, truth: dict, steps: int, n=256, lr=0.1, seed=0):
    """Train the friction of a wrapper around the known analytic model on motor commands generated
    with coefficients ``truth`` (``[S, n]`` each: every seed has its own friction), full batch;
    returns ``(fitted coefficients, final per-seed loss)``. Speeds are log-uniform in
    [0.005, 3] rad/s so that the low-speed (stiction) regime is sampled."""
    inner = _AnalyticPendula(N_DOF, SEEDS, torch.float64)
    gen = wrap_model(inner, cfg)
    _set_coefficients(gen.friction, **truth)
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, N_DOF, generator=g, dtype=torch.float64)
    speed = torch.exp(
        torch.empty(n, N_DOF, dtype=torch.float64).uniform_(np.log(5e-3), np.log(3.0), generator=g)
    )
    qd = speed * torch.sign(torch.randn(n, N_DOF, generator=g, dtype=torch.float64))
    qdd = torch.randn(n, N_DOF, generator=g, dtype=torch.float64)
    with torch.no_grad():
        u = gen.inverse_t(q, qd, qdd)  # [S, n, 2]
    model = wrap_model(inner, cfg)
    assert {id(p) for p in model.parameters()} == {id(p) for p in model.friction.parameters()}
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        loss = ((model.inverse_t(q, qd, qdd) - u) ** 2).mean((-1, -2))
        opt.zero_grad()
        loss.sum().backward()
        opt.step()
        sched.step()
    return {k: v.detach() for k, v in model.friction.coefficients().items()}, loss.detach()


def _assert_recovered(fitted, truth, rtol):
    for k, v in truth.items():
        v = torch.as_tensor(v, dtype=torch.float64)
        rel = ((fitted[k] - v).abs() / v).max().item()
        assert rel < rtol, f"{k}: fitted {fitted[k].tolist()} vs true {v.tolist()} (rel {rel:.2e})"


def test_training_recovers_viscous_and_coulomb_coefficients():
    truth = dict(viscous=[[0.5, 0.2], [0.1, 0.4]], coulomb=[[0.3, 0.1], [0.5, 0.2]])
    fitted, loss = _fit_friction(FrictionConfig(viscous=True, coulomb=True), truth, RECOVERY_STEPS)
    _assert_recovered(fitted, truth, RECOVERY_RTOL)
    assert (loss < 1e-5).all()


def test_training_recovers_stribeck_coefficients():
    truth = dict(
        viscous=[[0.2, 0.1], [0.3, 0.15]],
        coulomb=[[0.3, 0.1], [0.2, 0.4]],
        stiction=[[0.2, 0.3], [0.15, 0.2]],
        stribeck_velocity=[[0.3, 0.5], [0.4, 0.25]],
    )
    # Adam moves every raw parameter by ~lr per step whatever its gradient: from tiny initial
    # amplitudes the Stribeck velocity runs off before the stiction amplitude has grown (a local
    # minimum with v_s beyond the sampled speeds), so start the amplitudes at a plausible scale.
    init = dict(init_viscous=0.2, init_coulomb=0.2, init_stiction=0.2)
    cfg = FrictionConfig(viscous=True, stribeck=True, stribeck_velocity=0.3, **init)
    fitted, loss = _fit_friction(cfg, truth, STRIBECK_STEPS)
    _assert_recovered(fitted, truth, STRIBECK_RTOL)
    assert (loss < 1e-6).all()


def test_trainer_updates_friction_and_actuator_parameters():
    from learners.training import Trainer, make_config

    cfg = make_config(
        "pendulum2",
        model="delan-structured",
        seeds=SEEDS,
        epochs=2,
        batch_size=16,
        width=8,
        depth=2,
        lr=1e-2,
        dtype="float64",
        continuous=[True, True],
        progress=False,
        val_every=0,
    )
    model = wrap_model(_inner(), ALL_TERMS, "blackbox")
    q, qd, qdd = (x[0].numpy() for x in _states(B=48))
    with torch.no_grad():
        tau = model.inverse_t(q, qd, qdd)[0].numpy() + 0.5 * np.sign(qd)
    before = {k: v.detach().clone() for k, v in model.state_dict().items()}
    Trainer(cfg, dict(q=q, qd=qd, qdd=qdd, tau=tau), model=model).run()
    after = model.state_dict()
    for k in ("friction.raw_viscous", "friction.raw_coulomb", "g_net.weights.2", "inner.ref.params.vnet_w0"):
        assert k in before
        assert not torch.equal(before[k], after[k]), f"{k} was not trained"


# ---- black-box actuator penalty -----------------------------------------------------------------
def test_blackbox_regularizer_is_zero_at_identity_and_positive_otherwise():
    model = wrap_model(_inner(), None, "blackbox", actuator_penalty=0.5)
    q, _, _ = _states(B=16)
    G = model.actuator_matrix_t(q)
    torch.testing.assert_close(G, torch.eye(N_DOF, dtype=torch.float64).expand_as(G), rtol=0, atol=0)
    assert torch.equal(model.regularizer(q), torch.zeros(len(SEEDS), dtype=torch.float64))
    _perturb_actuator(model)
    reg = model.regularizer(q)
    assert reg.shape == (len(SEEDS),) and (reg > 0).all()
    delta = model.actuator_matrix_t(q) - torch.eye(N_DOF, dtype=torch.float64)
    torch.testing.assert_close(reg, 0.5 * (delta**2).sum((-1, -2)).mean(-1), rtol=1e-12, atol=0)
    torch.testing.assert_close(model.regularizer(), reg, rtol=0, atol=0)  # last evaluated states
    (grad,) = torch.autograd.grad(reg.sum(), model.g_net.biases[-1])
    assert grad.abs().sum() > 0  # the penalty trains G towards I
    assert torch.equal(wrap_model(_inner(), ALL_TERMS).regularizer(q), torch.zeros(len(SEEDS)).double())


# ---- seeds and checkpoints ----------------------------------------------------------------------
@pytest.mark.parametrize("actuator", ["whitebox", "blackbox"])
def test_stacked_seeds_stay_independent(actuator):
    model = wrap_model(_inner(), ALL_TERMS, actuator)
    if actuator == "blackbox":
        _perturb_actuator(model)
    q, qd, qdd = _states(B=16)
    own = [(n, p) for n, p in model.named_parameters() if not n.startswith("inner.")]
    for s, other in ((0, 1), (1, 0)):
        tau, qdd_hat, _ = model.inverse_forward_t(q, qd, qdd, torch.ones_like(q))
        loss = (tau[s] ** 2).mean() + (qdd_hat[s] ** 2).mean() + model.regularizer(q)[s]
        grads = torch.autograd.grad(loss, [p for _, p in own], allow_unused=True)
        for (n, _), gr in zip(own, grads, strict=True):
            assert gr is not None and gr[s].abs().sum() > 0, f"{n}: seed {s} gets no gradient"
            assert torch.equal(gr[other], torch.zeros_like(gr[other])), f"{n}: seed {s} touches {other}"


def test_seed_alone_equals_seed_stacked():
    a = wrap_model(_inner(seeds=[0, 1]), ALL_TERMS, "blackbox")
    b = wrap_model(_inner(seeds=[1]), ALL_TERMS, "blackbox")
    torch.testing.assert_close(a.g_net.weights[0][1], b.g_net.weights[0][0], rtol=0, atol=0)


@pytest.mark.parametrize("actuator", ["whitebox", "blackbox"])
def test_state_dict_round_trip_through_a_checkpoint(tmp_path, actuator):
    a = wrap_model(_inner(), ALL_TERMS, actuator)
    if actuator == "blackbox":
        _perturb_actuator(a)
    _set_coefficients(a.friction, viscous=[[0.3, 0.1], [0.2, 0.4]])
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():  # b is built from the same seeds: make a differ from a fresh build
        for p in a.inner.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    save_checkpoint(
        tmp_path / "ck.pt",
        dict(
            config={},
            dataset_hash="x",
            epoch=0,
            model_state=a.state_dict(),
            optimizer_state={},
            rng_states=[],
            history={},
        ),
    )
    b = wrap_model(_inner(), ALL_TERMS, actuator)
    q, qd, qdd = _states(B=8)
    with torch.no_grad():
        assert not torch.allclose(b.inverse_t(q, qd, qdd), a.inverse_t(q, qd, qdd))
        b.load_state_dict(load_checkpoint(tmp_path / "ck.pt")["model_state"])
        torch.testing.assert_close(
            b.inverse_t(q, qd, qdd), a.inverse_t(q, qd, qdd), rtol=0, atol=ROUNDTRIP_TOL
        )
    with pytest.raises(RuntimeError):  # an unwrapped model's checkpoint does not fit the wrapper
        b.load_state_dict(_inner().state_dict())


@pytest.mark.parametrize("name", ["delan-structured", "hnn-structured"])
def test_rollouts_with_friction_dissipate_energy(name):
    """Unforced RK4 rollouts (:func:`learners.metrics.rollout`, torch backend): the inner model
    conserves energy, the wrapped one loses energy at every step (friction does negative work)."""
    from learners.metrics import rollout

    inner = _inner(name)
    model = wrap_model(inner, FrictionConfig(init_viscous=0.5, init_coulomb=0.2))
    rng = np.random.default_rng(0)
    q0, qd0 = rng.normal(size=(4, N_DOF)), 0.5 * rng.normal(size=(4, N_DOF))
    tau = np.zeros((4, ROLLOUT_STEPS, N_DOF))
    E_free = rollout(inner, q0, qd0, tau, ROLLOUT_DT, backend="torch")["energy"]
    out = rollout(model, q0, qd0, tau, ROLLOUT_DT, backend="torch")
    assert out["valid"].all()
    E = out["energy"]
    np.testing.assert_allclose(E_free, E_free[..., :1].repeat(ROLLOUT_STEPS + 1, -1), rtol=0, atol=ENERGY_TOL)
    assert (np.diff(E, axis=-1) < 0).all()
    assert (E[..., 0] - E[..., -1] > 100 * ENERGY_TOL).all()


# ---- the one friction law: smooth sign, numpy and torch ---------------------------------------------
SIGN_TOL = 1e-15  # numpy vs torch evaluation of the same law, float64
SCALE_TOL = 1e-12  # torque-scaled wrapper vs the explicit formula, relative


@pytest.mark.parametrize("shape", SMOOTH_SIGNS)
def test_smooth_sign_is_an_odd_bounded_sign_in_numpy_and_torch(shape):
    qd = np.linspace(-3.0, 3.0, 61)
    s = smooth_sign(qd, 0.02, shape)
    np.testing.assert_allclose(
        s, smooth_sign(torch.as_tensor(qd), 0.02, shape).numpy(), rtol=0, atol=SIGN_TOL
    )
    np.testing.assert_array_equal(s, -smooth_sign(-qd, 0.02, shape))
    assert (np.abs(s) <= 1).all() and np.allclose(s[np.abs(qd) > 0.5], np.sign(qd[np.abs(qd) > 0.5]))


@pytest.mark.parametrize(("shape", "slope"), [("tanh", 1.0 / 0.02), ("tanh3", 0.0)])
def test_smooth_sign_slope_at_rest_and_finite_gradients_far_from_it(shape, slope):
    """tanh has slope 1/v_eps at rest (a linearisation reads F_c / v_eps as damping), its cube none;
    both have finite gradients at any speed, float32 included."""
    qd = torch.tensor([0.0], dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(smooth_sign(qd, 0.02, shape).sum(), qd)
    assert g.item() == pytest.approx(slope)
    fast = torch.tensor([-1e6, -50.0, 50.0, 1e6], dtype=torch.float32, requires_grad=True)
    (g,) = torch.autograd.grad(smooth_sign(fast, 0.01, shape).sum(), fast)
    assert torch.isfinite(g).all()


def test_smooth_sign_refuses_unknown_shapes_and_widths():
    with pytest.raises(ConfigError, match="smooth sign"):
        smooth_sign(np.zeros(2), 0.02, "sign")
    with pytest.raises(ConfigError, match="v_eps"):
        smooth_sign(np.zeros(2), 0.0)
    with pytest.raises(ConfigError, match="friction sign"):
        FrictionConfig(sign="cube")


@pytest.mark.parametrize("shape", SMOOTH_SIGNS)
def test_friction_law_in_numpy_equals_the_torch_module(shape):
    cfg = FrictionConfig(viscous=True, coulomb=True, stiction=True, v_eps=0.05, sign=shape)
    fr = StackedFriction(cfg, N_DOF, len(SEEDS), torch.float64)
    _set_coefficients(fr, viscous=[[0.3, 0.1], [0.2, 0.4]], coulomb=[[0.5, 0.2], [0.1, 0.3]])
    qd = _states(B=20)[1]
    co = {k: v.detach().numpy()[:, None, :] for k, v in fr.coefficients().items()}
    want = fr(qd).detach().numpy()
    np.testing.assert_allclose(friction_force(qd.numpy(), co, 0.05, shape), want, rtol=0, atol=SIGN_TOL)


@pytest.mark.parametrize("shape", SMOOTH_SIGNS)
def test_friction_law_on_floats_equals_numpy(shape):
    """A controller's tick evaluates the one law joint by joint on Python floats (math, no numpy)."""
    qd = np.array([-0.3, -0.01, 0.0, 0.004, 0.5])
    co = {"viscous": 0.2, "coulomb": 0.1, "stiction": 0.05, "stribeck_velocity": 0.08}
    want = friction_force(qd, {k: np.full(5, v) for k, v in co.items()}, 0.02, shape)
    got = [friction_force(float(v), co, 0.02, shape) for v in qd]
    assert all(isinstance(f, float) for f in got)
    np.testing.assert_allclose(got, want, rtol=FLOAT_LAW_RTOL, atol=0)


@pytest.mark.parametrize("shape", SMOOTH_SIGNS)
@pytest.mark.parametrize(
    "terms", [("viscous",), ("coulomb",), ("viscous", "coulomb"), ("stiction",), ALL_KEYS, ()]
)
def test_friction_at_one_state_is_the_float_law_bit_for_bit(terms, shape):
    """friction_force_at (all joints of a tick at once) is friction_force on each joint's float, scaled."""
    qd = [-0.3, -0.01, 0.0, 0.004, 0.5]
    co = {"viscous": 0.2, "coulomb": 0.1, "stiction": 0.05, "stribeck_velocity": 0.08}
    co = {k: v for k, v in co.items() if k in terms or (k == "stribeck_velocity" and "stiction" in terms)}
    joints = [joint_friction_terms({k: v * (1 + j) for k, v in co.items()}) for j in range(len(qd))]
    want = [
        0.7 * friction_force(v, {k: x * (1 + j) for k, x in co.items()}, 0.02, shape)
        for j, v in enumerate(qd)
    ]
    assert friction_force_at(qd, joints, 0.02, shape, 0.7) == want
    with pytest.raises(ConfigError, match="v_eps"):
        friction_force_at(qd, joints, 0.0, shape, 0.7)


def test_coulomb_friction_takes_the_configured_sign():
    fr = StackedFriction(FrictionConfig(viscous=False, coulomb=True, v_eps=0.02, sign="tanh3"), N_DOF, 2)
    qd = torch.linspace(-0.1, 0.1, 9, dtype=torch.float32).reshape(1, -1, 1).expand(2, -1, N_DOF)
    torch.testing.assert_close(fr(qd), 0.01 * torch.tanh(qd / 0.02) ** 3)


# ---- torque scale -----------------------------------------------------------------------------------
def _scaled(name="delan-structured", s=0.05):
    """The control experiments' DeLaN: learned viscous + Coulomb friction (tanh^3 sign) and a torque scale."""
    cfg = FrictionConfig(viscous=True, coulomb=True, v_eps=0.02, sign="tanh3")
    model = wrap_model(_inner(name), cfg, tau_scale=s)
    _set_coefficients(model.friction, viscous=[[0.3, 0.1], [0.2, 0.4]], coulomb=[[0.5, 0.2], [0.1, 0.3]])
    return model


def test_torque_scale_multiplies_every_force_of_the_inner_model():
    """u = s (H' qdd + c' + g' + D' qd + F' tanh(qd / v_eps)^3), H = s H', (T, V) = s (T', V') and the
    forward model inverts u."""
    s, model = 0.05, _scaled()
    inner, co = model.inner, model.friction.coefficients()
    q, qd, qdd = _states(B=12)
    with torch.no_grad():
        f = co["viscous"][:, None] * qd + co["coulomb"][:, None] * torch.tanh(qd / 0.02) ** 3
        want = s * (inner.inverse_t(q, qd, qdd) + f)
        u = model.inverse_t(q, qd, qdd)
        pairs = [(u, want), (model.forward_t(q, qd, u)[0], qdd)]
        pairs += [
            (model.mass_matrix_t(q), s * inner.mass_matrix_t(q)),
            (model.gravity_t(q), s * inner.gravity_t(q)),
        ]
        pairs += list(zip(model.energy_t(q, qd), (s * e for e in inner.energy_t(q, qd)), strict=True))
    for got, ref in pairs:
        torch.testing.assert_close(got, ref, rtol=0, atol=SCALE_TOL * (1 + ref.abs().max().item()))


def test_torque_scale_in_hamiltonian_coordinates():
    """p = s p' in SI: Hamilton's equations under u and their inverse agree; qd is the inner model's."""
    model = _scaled("hnn-structured")
    q, qd, u = _states(B=12)
    with torch.no_grad():
        p = model.to_native(q, qd)
        torch.testing.assert_close(p, 0.05 * model.inner.to_native(q, qd), rtol=0, atol=SCALE_TOL)
        qd2, pdot = model.rhs_native_t(q, p, u)
        u2 = model.inverse_native_t(q, p, pdot)
    torch.testing.assert_close(qd2, qd, rtol=0, atol=1e-9)
    torch.testing.assert_close(u2, u, rtol=0, atol=1e-9 * (1 + u.abs().max().item()))


def test_automatic_torque_scale_is_fitted_from_the_data_and_kept_in_the_state_dict(tmp_path):
    model = wrap_model(_inner(), None, tau_scale=AUTO_TAU_SCALE)
    rng = np.random.default_rng(0)
    arrays = {k: rng.normal(size=(200, N_DOF)) for k in ("q", "qd", "qdd")}
    arrays["tau"] = 3e-3 * rng.normal(size=(200, N_DOF))
    model.fit_scales(arrays)
    want = np.std(arrays["tau"][:, 0]) / np.std(arrays["qdd"][:, 0])
    assert float(model.scale()) == pytest.approx(want, rel=1e-12)
    payload = dict(config={}, dataset_hash="x", epoch=0, optimizer_state={}, rng_states=[], history={})
    save_checkpoint(tmp_path / "m.ckpt", {**payload, "model_state": model.state_dict()})
    again = wrap_model(_inner(), None, tau_scale=AUTO_TAU_SCALE)
    again.load_state_dict(load_checkpoint(tmp_path / "m.ckpt")["model_state"])
    assert float(again.scale()) == float(model.scale())


def test_trainer_fits_the_torque_scale_and_floors_a_passive_joints_loss_weight():
    from learners.training import Trainer, make_config

    rng = np.random.default_rng(1)
    data = {k: rng.normal(size=(64, N_DOF)) for k in ("q", "qd", "qdd")}
    data["tau"] = np.stack([2e-3 * rng.normal(size=64), np.zeros(64)], -1)  # joint 1 is passive
    cfg = make_config(
        "pendulum2", model="delan-structured", seeds=SEEDS, epochs=1, width=8, dtype="float64",
        progress=False, val_every=0, friction=["viscous", "coulomb"], friction_sign="tanh3",
        friction_v_eps=0.02, friction_init=0.0025, tau_scale=0.0, tau_var_floor=1e-2,
    )  # fmt: skip
    trainer = Trainer(cfg, data)
    assert float(trainer.model.scale()) == pytest.approx(
        np.std(data["tau"][:, 0]) / np.std(data["qdd"][:, 0])
    )
    assert trainer.model.friction.cfg.sign == "tanh3"
    coulomb = trainer.model.friction.coefficients()["coulomb"]
    torch.testing.assert_close(coulomb, torch.full((len(SEEDS), N_DOF), 0.0025, dtype=torch.float64))
    var0 = np.var(data["tau"][:, 0])
    np.testing.assert_allclose(trainer.weights["tau"].numpy(), [1 / var0, 1 / (1e-2 * var0)], rtol=1e-12)
