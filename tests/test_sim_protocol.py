"""sim.protocol's one-evaluation paths of the float64 reference models (closed forms, rigid-body trees,
tree system identification): ``terms_batch`` against the protocol's n + 1 inverses, one state against
a batch, and ``inverse_at`` against ``inverse``."""

from __future__ import annotations

import numpy as np
import pytest

import sim
from sim.analytic import analytic_model
from sim.protocol import batched_terms, inverse_at, protocol_terms, terms_at
from sim.rigid_body import RigidBodyModel, rigid_body_model

# the protocol's A is a difference of two inverses, (H e_j + b) - b: rounding of |b| on top of H's
DIFFERENCE_REL_TOL = 1e-12
ROUNDING_REL_TOL = 1e-13  # one quantity summed in two orders
SAME_PATH_ATOL = 0.0  # one state and a batch run the same kernels / closed forms on the same inputs
BATCH = RigidBodyModel.SMALL_BATCH + 4  # past the small-batch path: the batched launches


def _sysid(name: str):
    """The registry's tree system identification at nominal parameters, with a Coulomb term."""
    from learners.registry import build_model

    view = build_model("sysid", sim.load_system(name).n_dof, [0], system=name).dynamics(0)
    view.coulomb = np.linspace(0.05, 0.2, view.n_dof)
    return view


MODELS = {
    "closed-form-pendulum2": lambda: analytic_model("pendulum2"),
    "closed-form-cartpole": lambda: analytic_model("cartpole"),
    "closed-form-furuta": lambda: analytic_model("furuta"),
    "rigid-body-furuta": lambda: rigid_body_model(sim.load_system("furuta")),
    "rigid-body-wam4": lambda: rigid_body_model(sim.load_system("wam4")),
    "sysid-furuta": lambda: _sysid("furuta"),
    "sysid-wam4": lambda: _sysid("wam4"),
}
WITH_INVERSE_AT = [k for k in MODELS if not k.startswith("closed-form")]


def _states(n: int, b: int = BATCH, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-1.5, 1.5, (b, n)), rng.uniform(-2.0, 2.0, (b, n)), rng.uniform(-3.0, 3.0, (b, n))


@pytest.mark.parametrize("name", MODELS)
def test_terms_batch_equals_the_protocols_inverses(name):
    """(A, b, T, V) from one evaluation equal the protocol's: A = H to the differences' rounding, b the
    inverse at qdd = 0, T and V the model's energy."""
    model = MODELS[name]()
    q, qd, qe = _states(model.n_dof)
    a, b, t, v = batched_terms(model, q, qd, qe)
    a_ref, b_ref, t_ref, v_ref = protocol_terms(model, q, qd, qe)
    scale = np.abs(a_ref).max() + np.abs(b_ref).max()
    assert np.abs(a - a_ref).max() <= DIFFERENCE_REL_TOL * scale
    assert np.abs(b - b_ref).max() <= DIFFERENCE_REL_TOL * scale
    np.testing.assert_allclose(t, t_ref, rtol=ROUNDING_REL_TOL)  # the closed forms' T: another order
    np.testing.assert_array_equal(v, v_ref)
    np.testing.assert_allclose(a, model.mass_matrix(q), rtol=0, atol=DIFFERENCE_REL_TOL * scale)


@pytest.mark.parametrize("name", MODELS)
def test_one_state_equals_its_row_of_a_batch(name):
    """sim.protocol.terms_at (a controller's tick) gives the numbers of the same state in a fleet's
    batch (sim.protocol.batched_terms)."""
    model = MODELS[name]()
    q, qd, qe = _states(model.n_dof, seed=1)
    batch = batched_terms(model, q, qd, qe)
    for k in (0, BATCH - 1):
        one = terms_at(model, q[k].tolist(), qd[k].tolist(), qe[k].tolist())
        for got, ref in zip(one, batch, strict=True):
            np.testing.assert_allclose(np.asarray(got), ref[k], rtol=0, atol=SAME_PATH_ATOL)


@pytest.mark.parametrize("name", WITH_INVERSE_AT)
def test_inverse_at_equals_the_batched_inverse(name):
    model = MODELS[name]()
    q, qd, qdd = _states(model.n_dof, seed=2)
    ref = model.inverse(q, qd, qdd)
    assert hasattr(model, "inverse_at")  # the single-state path, not the protocol's fallback
    for k in (0, BATCH - 1):
        got = inverse_at(model, q[k].tolist(), qd[k].tolist(), qdd[k].tolist())
        np.testing.assert_allclose(got, ref[k], rtol=0, atol=SAME_PATH_ATOL)


@pytest.mark.parametrize("name", ["pendulum2", "cartpole", "furuta"])
def test_closed_form_coriolis_is_the_christoffel_sum_of_dH(name):
    """c_i = sum_jk (dH_ij/dq_k - 1/2 dH_jk/dq_i) qd_j qd_k, the general form the closed forms'
    q_2-only expression simplifies."""
    model = analytic_model(name)
    q, qd, _ = _states(2, seed=3)
    d = model.dH(q)
    christoffel = d - 0.5 * np.transpose(d, (0, 3, 1, 2))
    ref = np.einsum("bijk,bj,bk->bi", christoffel, qd, qd)
    np.testing.assert_allclose(
        model.coriolis(q, qd), ref, rtol=ROUNDING_REL_TOL, atol=1e-15 * np.abs(ref).max()
    )
