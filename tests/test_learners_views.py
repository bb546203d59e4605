"""The controllers' float64 numpy views of learned models (``model.dynamics``, learners.models.views)
against the torch models themselves (``learners.models.base.SeedDynamics``: the same weights
through the torch reference / autograd), parametrised over the registry's learned models and the
friction / actuator / torque-scale wrapper."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learners.errors import EnergyNotAvailableError, SingularHessianError
from learners.models.actuation import FrictionConfig, wrap_model
from learners.models.base import SeedDynamics, StackedDynamics
from learners.models.views import MAX_CAPTURED_STATES, FeedForwardDynamics, NumpyMLP, WarpDynamics, features
from learners.nets import FeatureTransform
from learners.registry import build_model
from sim.protocol import DynamicsModel, batched_terms, inverse_at, protocol_terms, terms_at

VIEW_RTOL = 1e-12  # float64 view vs float64 torch model, relative to max(1, |reference|)
STATS_RTOL = 1e-12  # the captured call's seed mean / std vs numpy's over the seeds' own calls (float64)
SEEDS = [3, 5, 7]
N_DOF = 2
WIDTH = 32  # a multiple of 16: the structured models take the single-state kernels
FRICTION = FrictionConfig(
    viscous=True, coulomb=True, v_eps=0.02, sign="tanh3", init_viscous=0.3, init_coulomb=0.2
)
METHODS = ["inverse", "forward", "mass_matrix", "coriolis", "gravity", "energy"]


def _model(name: str, width: int = WIDTH):
    """Registry models (float64) and wrapped ones: ``delan-actuated`` (learned friction, torque scale,
    black-box actuator G(q) != I), ``hnn-actuated`` (friction, torque scale), ``delan-shared`` (one trunk)."""
    kw = dict(width=width, depth=2, activation="softplus", continuous=[False, True], dtype=torch.float64)
    if name == "delan-shared":
        return build_model("delan-structured", N_DOF, SEEDS, shared_trunk=True, **kw)
    if name == "delan-actuated":
        model = wrap_model(
            build_model("delan-structured", N_DOF, SEEDS, **kw), FRICTION, "blackbox", tau_scale=0.05
        )
        g = torch.Generator().manual_seed(1)
        with torch.no_grad():
            for p in (model.g_net.weights[-1], model.g_net.biases[-1]):
                p.copy_(0.2 * torch.randn(p.shape, generator=g, dtype=p.dtype))
        return model
    if name == "hnn-actuated":
        return wrap_model(build_model("hnn-structured", N_DOF, SEEDS, **kw), FRICTION, tau_scale=0.05)
    return build_model(name, N_DOF, SEEDS, **kw)


FAST = ["delan-structured", "delan-shared", "hnn-structured", "ffnn", "delan-actuated", "hnn-actuated"]
FAST += ["delan-blackbox", "hnn-blackbox"]


def _states(b: int = 3, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.normal(size=(b, N_DOF)) for _ in range(3)]


def _args(what: str, q, qd, x):
    return {"mass_matrix": (q,), "gravity": (q,), "coriolis": (q, qd), "energy": (q, qd)}.get(
        what, (q, qd, x)
    )


def _close(got, want) -> None:
    for a, b in zip(got, want, strict=True) if isinstance(want, tuple) else [(got, want)]:
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape and (a.dtype == np.float64 or a.dtype == b.dtype == bool)
        scale = max(1.0, np.nanmax(np.abs(b), initial=0.0))
        np.testing.assert_allclose(a, b, rtol=0, atol=VIEW_RTOL * scale)  # NaN where both are NaN


@pytest.mark.parametrize("what", METHODS)
@pytest.mark.parametrize("name", FAST)
def test_seed_view_equals_the_torch_model(name, what):
    model = _model(name)
    view, ref = model.dynamics(1), SeedDynamics(model, 1)
    assert isinstance(view, DynamicsModel) and not isinstance(view, SeedDynamics)
    q, qd, x = _states()
    if name == "hnn-blackbox":  # an untrained H has bounded dH/dp: qd in its range, qd = H_p(q, p)
        qs, ps = (torch.as_tensor(x)[None].expand(len(SEEDS), -1, -1) for x in (q, 0.1 * qd))
        qd = model.velocity(qs, ps)[1].detach().numpy()
    if what == "energy" and name == "ffnn":
        with pytest.raises(EnergyNotAvailableError):
            view.energy(q, qd)
        return
    if what == "forward" and "blackbox" in name:  # NaN where the untrained model's map is undefined
        what = "forward_checked"
    _close(getattr(view, what)(*_args(what, q, qd, x)), getattr(ref, what)(*_args(what, q, qd, x)))


@pytest.mark.parametrize("name", FAST)
def test_all_seeds_view_equals_the_torch_model(name):
    model = _model(name)
    q, qd, x = _states(b=2, seed=1)
    _close(model.dynamics().inverse(q, qd, x), StackedDynamics(model).inverse(q, qd, x))
    fwd = "forward_checked" if "blackbox" in name else "forward"  # NaN where the map is undefined
    _close(getattr(model.dynamics(), fwd)(q, qd, x), getattr(StackedDynamics(model), fwd)(q, qd, x))


@pytest.mark.parametrize("name", ["delan-structured", "hnn-structured", "delan-actuated"])
def test_batched_inverse_at_one_state_and_several_accelerations(name):
    """sim.protocol.batched_terms_at's calls: one (q, qd) repeated with the unit accelerations (one
    evaluation, the inverse being affine in qdd), then the energy at the same q and another qd (no
    evaluation)."""
    model = _model(name)
    view, ref = model.dynamics(0), SeedDynamics(model, 0)
    q, qd, _ = _states(b=1, seed=2)
    qq, vv, basis = np.repeat(q, 3, 0), np.repeat(qd, 3, 0), np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    _close(view.inverse(qq, vv, basis), ref.inverse(qq, vv, basis))
    other = np.array([[0.0, qd[0, 1]]])
    _close(view.energy(q, other), ref.energy(q, other))
    _close(view.mass_matrix(q), ref.mass_matrix(q))


@pytest.mark.parametrize("name", FAST)
def test_single_state_calls_equal_the_torch_model(name):
    """The controllers' one-state calls (sim.protocol.inverse_at / terms_at: the view's own captured
    call where it has one, the batched protocol otherwise) equal the torch model: tau, the affine
    inverse's A and b, and T, V at another velocity."""
    model = _model(name)
    view, ref = model.dynamics(0), SeedDynamics(model, 0)
    q, qd, x = _states(b=1, seed=6)
    if name == "hnn-blackbox":  # qd in the untrained H's range (as above)
        qs, ps = (torch.as_tensor(y)[None].expand(len(SEEDS), -1, -1) for y in (q, 0.1 * qd))
        qd = model.velocity(qs, ps)[0].detach().numpy()  # the view's seed (index 0)
    ql, vl, xl = (y[0].tolist() for y in (q, qd, x))
    _close(inverse_at(view, ql, vl, xl), ref.inverse(q, qd, x)[0])
    other = [0.5 * vl[0], -vl[1]]
    if name == "ffnn":
        with pytest.raises(EnergyNotAvailableError):
            terms_at(view, ql, vl, other)
        return
    a, b, t, v = terms_at(view, ql, vl, other)
    b_ref = ref.inverse(q, qd, np.zeros((1, N_DOF)))[0]
    cols = [ref.inverse(q, qd, np.eye(N_DOF)[j : j + 1])[0] - b_ref for j in range(N_DOF)]
    assert np.isfinite(b_ref).all() and np.isfinite(cols).all()  # NaN against NaN would prove nothing
    _close(b, b_ref)
    _close(a, np.stack(cols, axis=1))
    _close((np.array([t]), np.array([v])), ref.energy(q, np.array([other])))


@pytest.mark.parametrize("name", ["delan-blackbox", "hnn-blackbox"])
def test_blackbox_terms_batch_equals_the_protocols_inverses(name):
    """One derivative pass (the HNN: one Newton solve for p at both velocities) gives the protocol's
    n + 1 inverses and its energy: A = the mass matrix, b = the inverse at qdd = 0, T, V."""
    model = _model(name)
    view = model.dynamics(0)
    q, qd, _ = _states(b=5, seed=6)
    qe = 0.5 * qd
    if name == "hnn-blackbox":  # velocities of momenta the untrained H maps back (Newton converges)
        qs = torch.as_tensor(q)[None].expand(len(SEEDS), -1, -1)
        qd, qe = (
            model.velocity(qs, torch.as_tensor(c * q)[None].expand_as(qs))[0].detach().numpy()
            for c in (0.1, 0.05)
        )
    ref = protocol_terms(view, q, qd, qe)
    assert all(np.isfinite(r).all() for r in ref)  # a comparison of NaNs would prove nothing
    _close(batched_terms(view, q, qd, qe), ref)


def test_single_state_call_invalidates_the_last_evaluation():
    """A batched call's q-only results are reused at the same q; a single-state call in between
    overwrites the buffers, so the next call at that q evaluates again."""
    model = _model("delan-structured")
    view, ref = model.dynamics(0), SeedDynamics(model, 0)
    q, qd, x = _states(b=1, seed=7)
    view.inverse(q, qd, x)
    inverse_at(view, (q[0] + 0.3).tolist(), qd[0].tolist(), x[0].tolist())
    _close(view.mass_matrix(q), ref.mass_matrix(q))


def test_energy_at_another_position_is_evaluated():
    """The q-only quantities of the last evaluation answer only at that q."""
    model = _model("delan-structured")
    view, ref = model.dynamics(0), SeedDynamics(model, 0)
    q, qd, x = _states(b=1, seed=3)
    view.inverse(q, qd, x)
    _close(view.energy(q + 0.1, qd), ref.energy(q + 0.1, qd))
    _close(view.gravity(q + 0.2), ref.gravity(q + 0.2))


@pytest.mark.parametrize("name", ["delan-structured", "hnn-structured"])
def test_large_batches_run_the_batched_kernels(name):
    model = _model(name)
    q, qd, x = _states(b=MAX_CAPTURED_STATES + 5, seed=4)
    _close(model.dynamics(2).inverse(q, qd, x), SeedDynamics(model, 2).inverse(q, qd, x))
    _close(model.dynamics(2).forward(q, qd, x), SeedDynamics(model, 2).forward(q, qd, x))


def test_structured_view_of_a_width_the_single_state_kernels_do_not_take():
    model = _model("delan-structured", width=12)
    q, qd, x = _states(seed=5)
    _close(model.dynamics(0).forward(q, qd, x), SeedDynamics(model, 0).forward(q, qd, x))


def test_decomposition_and_terms_of_the_warp_view():
    model = _model("delan-structured")
    view = model.dynamics(1)
    assert isinstance(view, WarpDynamics)
    q, qd, x = _states(seed=6)
    hqdd, c, g = model.decomposition_t(*(torch.as_tensor(a) for a in (q, qd, x)))
    _close(view.decomposition(q, qd, x), tuple(t[1].detach().numpy() for t in (hqdd, c, g)))
    terms = view.terms(q, qd, qdd=x, tau=x)
    _close(terms["tau"], SeedDynamics(model, 1).inverse(q, qd, x))
    _close(terms["qdd"], SeedDynamics(model, 1).forward(q, qd, x))


@pytest.mark.parametrize("name", ["delan-structured", "hnn-structured"])
def test_all_seeds_single_state_stats_are_the_seeds_mean_and_std(name):
    """``seed_stats_at`` (the ensemble's tick: one captured all-seeds call reducing over the seeds in
    the same replay) gives the mean and population std over the seeds of each seed's own single-state
    outputs, with and without an acceleration; a seed view refuses it."""
    model = _model(name)
    view = model.dynamics()
    q, qd, x = (a[0].tolist() for a in _states(b=1, seed=8))
    for qdd in (x, None):
        stats = np.asarray(view.seed_stats_at(q, qd, qdd))
        seeds = np.array([model.dynamics(k)._one(q, qd, qdd) for k in range(len(SEEDS))])
        m = seeds.shape[1]
        np.testing.assert_allclose(stats[:m], seeds.mean(0), rtol=STATS_RTOL, atol=STATS_RTOL)
        np.testing.assert_allclose(stats[m:], seeds.std(0), rtol=STATS_RTOL, atol=STATS_RTOL)
        assert stats[m:].max() > 0.0  # the seeds differ
    view.terms(np.array([q]), np.array([qd]), tau=np.array([x]))  # the same B = 1 buffers, with a tau
    free = view.seed_stats_at(q, qd, None)[:N_DOF]  # the forward output is at tau = 0 again
    at_rest = view.forward(np.array([q]), np.array([qd]), np.zeros((1, N_DOF)))[:, 0]
    np.testing.assert_allclose(free, at_rest.mean(0), rtol=STATS_RTOL, atol=STATS_RTOL)
    with pytest.raises(ValueError, match="every seed"):
        model.dynamics(0).seed_stats_at(q, qd, None)


def test_view_is_a_snapshot_of_the_weights():
    model = _model("delan-structured")
    q, qd, x = _states(seed=7)
    view = model.dynamics(0)
    before = view.inverse(q, qd, x)
    with torch.no_grad():
        model.ref.params["lnet_w1"].mul_(1.5)
    np.testing.assert_array_equal(view.inverse(q, qd, x), before)
    _close(model.dynamics(0).inverse(q, qd, x), SeedDynamics(model, 0).inverse(q, qd, x))
    assert not np.allclose(model.dynamics(0).inverse(q, qd, x), before)


@pytest.mark.parametrize("name", FAST)
def test_views_refuse_bad_shapes_and_seed_indices(name):
    model = _model(name)
    with pytest.raises(IndexError):
        model.dynamics(len(SEEDS))
    with pytest.raises(ValueError, match="shape"):
        model.dynamics(0).inverse(np.zeros(N_DOF), np.zeros(N_DOF), np.zeros(N_DOF))


def test_blackbox_forward_raises_where_the_torch_view_does():
    model = _model("delan-blackbox")
    q, qd, x = _states(b=6, seed=8)
    _, ok = SeedDynamics(model, 0).forward_checked(q, qd, x)
    assert not ok.all()  # an untrained L has an indefinite L_qdqd somewhere
    with pytest.raises(SingularHessianError) as err:
        model.dynamics(0).forward(q, qd, x)
    np.testing.assert_array_equal(err.value.mask, ~ok)


def test_ffnn_view_is_plain_numpy():
    assert isinstance(_model("ffnn").dynamics(0), FeedForwardDynamics)


def test_numpy_mlp_and_features_equal_the_torch_ones():
    model = _model("ffnn")
    model.fit_scales({k: np.random.default_rng(0).normal(size=(50, N_DOF)) * 3 for k in ("qd", "qdd", "tau")})
    x = np.random.default_rng(1).normal(size=(4, model.inverse_net.weights[0].shape[1]))
    want = model.inverse_net(torch.as_tensor(x)[None].expand(len(SEEDS), -1, -1))[2].detach().numpy()
    _close(NumpyMLP(model.inverse_net, 2)(x), want)
    q = np.random.default_rng(2).normal(size=(4, N_DOF))
    _close(
        features(q, [False, True]), FeatureTransform([False, True]).transform(torch.as_tensor(q))[0].numpy()
    )
