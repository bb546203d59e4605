"""Warp DeLaN / HNN kernels against the plain-torch reference, finite differences and physics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import warp as wp

from learners.reference import (
    MLPSpec,
    StructuredHamiltonianRef,
    StructuredLagrangianRef,
    init_params,
    param_names,
)
from learners.reference import rollout as ref_rollout
from warp_kernels.errors import KernelShapeError
from warp_kernels.rollout import rollout, rollout_closed_loop, rollout_vjp
from warp_kernels.structured import StructuredModel

TOL_F64 = 1e-10  # absolute, float64 kernels vs float64 reference
TOL_F32 = 2e-4  # relative to max(1, |reference|), float32 kernels vs float64 reference (same weights)
TOL_GRAD_F64 = 1e-9  # relative, hand-written adjoints vs torch autograd
TOL_FD = 1e-6  # relative, adjoints vs central finite differences
FD_STEP = 1e-6
ORDER_RANGE = (3.5, 4.7)  # observed energy-error order of RK4 must be ~4

wp.config.quiet = True
wp.init()


def _spec(n: int, act: str = "softplus", shared: bool = True, width: int = 12, depth: int = 2) -> MLPSpec:
    return MLPSpec(
        n_dof=n,
        width=width,
        depth=depth,
        activation=act,
        sincos=tuple(j % 2 == 0 for j in range(n)),
        alpha=1.0,
        eps=0.05,
        shared_trunk=shared,
    )


def _W(t: torch.Tensor) -> wp.array:
    return wp.from_torch(t.detach().contiguous())


def _T(a: wp.array) -> torch.Tensor:
    return wp.to_torch(a).clone()


def _pair(spec: MLPSpec, kind: str, dtype: torch.dtype = torch.float64, seeds=(3, 4)):
    """(reference in float64, Warp model in dtype) sharing weights (rounded to dtype)."""
    params = init_params(spec, list(seeds), dtype)
    cls = StructuredLagrangianRef if kind == "lagrangian" else StructuredHamiltonianRef
    ref = cls(spec, params={k: v.double() for k, v in params.items()})
    return ref, StructuredModel(spec, {k: _W(v) for k, v in params.items()}, kind)


def _states(s: int, b: int, n: int, seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.randn(s, b, n, generator=gen, dtype=torch.float64) for _ in range(3)]


def _close(got: torch.Tensor, want: torch.Tensor, dtype: torch.dtype) -> None:
    got, want = got.double(), want.detach().double()
    if dtype == torch.float64:
        assert (got - want).abs().max().item() < TOL_F64
    else:
        scale = max(1.0, want.abs().max().item())
        assert (got - want).abs().max().item() < TOL_F32 * scale


# --------------------------------------------------------------------------- model evaluation
CASES = [(n, act, dt) for n in (1, 2, 4, 7) for act in ("softplus", "tanh") for dt in ("f32", "f64")]


@pytest.mark.parametrize(("n", "act", "dt"), CASES)
def test_lagrangian_quantities_match_reference(n: int, act: str, dt: str) -> None:
    dtype = torch.float32 if dt == "f32" else torch.float64
    spec = _spec(n, act, shared=n % 2 == 0)
    ref, wm = _pair(spec, "lagrangian", dtype, seeds=(3, 4, 5))
    q, qd, tau = _states(3, 6, n)
    c = lambda t: _W(t.to(dtype))  # noqa: E731
    qdd_ref = ref.forward(q, qd, tau)
    hqdd, cor, g = ref.decomposition(q, qd, qdd_ref)
    _close(_T(wm.forward(c(q), c(qd), c(tau))), qdd_ref, dtype)
    got = wm.decomposition(c(q), c(qd), c(qdd_ref))
    for a, b in zip(got, (hqdd, cor, g, tau), strict=True):
        _close(_T(a), b, dtype)
    _close(_T(wm.inverse(c(q), c(qd), c(qdd_ref))), tau, dtype)
    _close(_T(wm.mass_matrix(c(q))), ref.mass_matrix(q), dtype)
    for a, b in zip(wm.energy(c(q), c(qd)), ref.energy(q, qd), strict=True):
        _close(_T(a), b, dtype)


@pytest.mark.parametrize(("n", "act", "dt"), CASES)
def test_hamiltonian_quantities_match_reference(n: int, act: str, dt: str) -> None:
    dtype = torch.float32 if dt == "f32" else torch.float64
    spec = _spec(n, act, shared=n % 2 == 1)
    ref, wm = _pair(spec, "hamiltonian", dtype)
    q, p, tau = _states(2, 5, n, seed=1)
    c = lambda t: _W(t.to(dtype))  # noqa: E731
    qdot_ref, pdot_ref = ref.forward(q, p, tau)
    qdot, pdot = wm.forward(c(q), c(p), c(tau))
    _close(_T(qdot), qdot_ref, dtype)
    _close(_T(pdot), pdot_ref, dtype)
    _close(_T(wm.inverse(c(q), c(p), c(pdot_ref))), tau, dtype)
    for a, b in zip(wm.energy(c(q), c(p)), ref.energy(q, p), strict=True):
        _close(_T(a), b, dtype)
    if dtype == torch.float64:
        _close(_T(wm.mass_matrix(c(q))), ref.mass_matrix(q), dtype)


@pytest.mark.parametrize(
    ("n", "act", "dt"),
    [(1, "tanh", "f64"), (2, "softplus", "f32"), (4, "tanh", "f64"), (7, "softplus", "f64")],
)
def test_hamiltonian_decomposition_matches_reference(n: int, act: str, dt: str) -> None:
    """H qdd, c, g of the structured HNN in the Lagrangian form (H = inverse of the predicted H^-1)
    equal the autograd reference; their sum is the HNN inverse model at p = H qd, pdot = d(H qd)/dt."""
    dtype = torch.float32 if dt == "f32" else torch.float64
    spec = _spec(n, act, shared=n % 2 == 0)
    ref, wm = _pair(spec, "hamiltonian", dtype)
    q, qd, qdd = _states(2, 5, n, seed=2)
    c = lambda t: _W(t.to(dtype))  # noqa: E731
    want = ref.decomposition(q, qd, qdd)
    got = wm.decomposition(c(q), c(qd), c(qdd))
    for a, b in zip(got, (*want, sum(want)), strict=True):
        _close(_T(a), b, dtype)
    with torch.enable_grad():  # tau from Hamilton's equations: pdot = dH/dt qd + H qdd
        qv = q.clone().requires_grad_(True)
        p = torch.einsum("sbij,sbj->sbi", ref.mass_matrix(qv), qd)
        u = torch.zeros_like(p, requires_grad=True)
        (gq,) = torch.autograd.grad(p, qv, grad_outputs=u, create_graph=True)
        (pdot_v,) = torch.autograd.grad(gq, u, grad_outputs=qd)
    pdot = pdot_v + torch.einsum("sbij,sbj->sbi", ref.mass_matrix(q), qdd)
    _close(_T(got[3]), ref.inverse(q, p.detach(), pdot), dtype)


@pytest.mark.parametrize(
    ("depth", "b", "shared"),
    [(3, 6, True), (1, 6, False), (2, 70, True), (2, 70, False)],
)
@pytest.mark.parametrize("dt", ["f32", "f64"])
def test_launch_paths_match_reference(depth: int, b: int, shared: bool, dt: str) -> None:
    """Per-layer launches (depth != 2), the fused depth-2 network, the inverse's network + dynamics
    fused (B <= fuse_dynamics_max_states) or not (B = 70), and the lane-vector forward dynamics over
    several blocks with padding lanes (B = 70) all give the reference forward and inverse."""
    dtype = torch.float32 if dt == "f32" else torch.float64
    ref, wm = _pair(_spec(2, "softplus", shared, depth=depth), "lagrangian", dtype)
    q, qd, tau = _states(2, b, 2, seed=2)
    c = lambda t: _W(t.to(dtype))  # noqa: E731
    qdd_ref = ref.forward(q, qd, tau)
    _close(_T(wm.forward(c(q), c(qd), c(tau))), qdd_ref, dtype)
    _close(_T(wm.inverse(c(q), c(qd), c(qdd_ref))), tau, dtype)


@pytest.mark.parametrize(
    ("n", "act", "b"), [(1, "tanh", 1), (2, "softplus", 2), (4, "softplus", 1), (7, "tanh", 2)]
)
@pytest.mark.parametrize("dt", ["f32", "f64"])
def test_single_state_path_matches_reference(n: int, act: str, b: int, dt: str) -> None:
    """The one-state-per-thread kernels (B <= row_path_max_states, width a multiple of 16) give
    the reference forward and inverse, sin/cos features included."""
    dtype = torch.float32 if dt == "f32" else torch.float64
    ref, wm = _pair(_spec(n, act, width=32), "lagrangian", dtype)
    assert wm._row_path(b)
    q, qd, tau = _states(2, b, n, seed=9)
    c = lambda t: _W(t.to(dtype))  # noqa: E731
    qdd_ref = ref.forward(q, qd, tau)
    _close(_T(wm.forward(c(q), c(qd), c(tau))), qdd_ref, dtype)
    _close(_T(wm.inverse(c(q), c(qd), c(qdd_ref))), tau, dtype)


# --------------------------------------------------------------------------- adjoints
def _autograd(loss: torch.Tensor, inputs: list[torch.Tensor]) -> list[torch.Tensor]:
    got = torch.autograd.grad(loss, inputs, allow_unused=True)
    return [torch.zeros_like(x) if g is None else g for g, x in zip(got, inputs, strict=True)]


def _assert_grads(got: list[torch.Tensor], want: list[torch.Tensor], tol: float = TOL_GRAD_F64) -> None:
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape
        assert (a - b).abs().max().item() <= tol * (1.0 + b.abs().max().item())


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
@pytest.mark.parametrize(
    ("n", "act", "shared"),
    [(1, "tanh", True), (2, "softplus", False), (4, "tanh", False), (7, "softplus", True)],
)
def test_dynamics_vjp_matches_autograd(kind: str, n: int, act: str, shared: bool) -> None:
    ref, wm = _pair(_spec(n, act, shared), kind)
    q, v, tau = (t.requires_grad_(True) for t in _states(2, 4, n, seed=2))
    adj_x, adj_v, _ = _states(2, 4, n, seed=3)
    dx, dv = ref.state_derivative(q, v, tau)
    names = param_names(ref.spec)
    want = _autograd((dx * adj_x).sum() + (dv * adj_v).sum(), [q, v, tau] + [ref.params[k] for k in names])
    out = [wp.zeros((2, 4, n), dtype=wp.float64) for _ in range(3)]
    wm.deriv_vjp(_W(q), _W(v), _W(tau), None, _W(adj_x), _W(adj_v), *out)
    _assert_grads([_T(a) for a in out] + [_T(wm.grads[k]) for k in names], want)


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
@pytest.mark.parametrize(("n", "act"), [(1, "softplus"), (3, "tanh"), (7, "tanh")])
def test_inverse_vjp_matches_autograd(kind: str, n: int, act: str) -> None:
    ref, wm = _pair(_spec(n, act, shared=n != 3), kind)
    q, v, a = (t.requires_grad_(True) for t in _states(2, 4, n, seed=4))
    adj_tau = _states(2, 4, n, seed=5)[0]
    names = param_names(ref.spec)
    want = _autograd((ref.inverse(q, v, a) * adj_tau).sum(), [q, v, a] + [ref.params[k] for k in names])
    out = [wp.zeros((2, 4, n), dtype=wp.float64) for _ in range(3)]
    wm.inverse_vjp(_W(q), _W(v), _W(a), _W(adj_tau), *out)
    _assert_grads([_T(x) for x in out] + [_T(wm.grads[k]) for k in names], want)


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
@pytest.mark.parametrize(
    ("n", "act", "shared"), [(1, "tanh", True), (2, "softplus", False), (7, "softplus", True)]
)
def test_energy_vjp_matches_autograd(kind: str, n: int, act: str, shared: bool) -> None:
    ref, wm = _pair(_spec(n, act, shared), kind)
    q, v, _ = (t.requires_grad_(True) for t in _states(2, 4, n, seed=7))
    gen = torch.Generator().manual_seed(8)
    adj_t, adj_pot = (torch.randn(2, 4, generator=gen, dtype=torch.float64) for _ in range(2))
    kin, pot = ref.energy(q, v)
    names = param_names(ref.spec)
    want = _autograd((kin * adj_t).sum() + (pot * adj_pot).sum(), [q, v] + [ref.params[k] for k in names])
    out = [wp.zeros((2, 4, n), dtype=wp.float64) for _ in range(2)]
    wm.energy_vjp(_W(q), _W(v), _W(adj_t), _W(adj_pot), *out)
    _assert_grads([_T(a) for a in out] + [_T(wm.grads[k]) for k in names], want)


# --------------------------------------------------------------------------- rollouts
def _traj_inputs(s: int, b: int, t: int, n: int, seed: int = 6):
    gen = torch.Generator().manual_seed(seed)
    x0 = 0.5 * torch.randn(s, b, n, generator=gen, dtype=torch.float64)
    v0 = 0.5 * torch.randn(s, b, n, generator=gen, dtype=torch.float64)
    tau = torch.randn(s, b, t, n, generator=gen, dtype=torch.float64)
    return x0, v0, tau


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
@pytest.mark.parametrize(
    ("method", "substeps"), [("rk4", 1), ("rk4", 3), ("euler", 2), ("symplectic_euler", 1)]
)
def test_rollout_and_its_gradient_match_torch(kind: str, method: str, substeps: int) -> None:
    ref, wm = _pair(_spec(2, "softplus", shared=kind == "lagrangian"), kind)
    x0, v0, tau = (t.requires_grad_(True) for t in _traj_inputs(2, 3, 10, 2))
    xr, vr = ref_rollout(ref, x0, v0, tau, 0.01, substeps, method)
    xs, vs = rollout(wm, _W(x0), _W(v0), _W(tau), 0.01, substeps, method)
    _close(_T(xs), xr, torch.float64)
    _close(_T(vs), vr, torch.float64)
    gen = torch.Generator().manual_seed(7)
    ax, av = (
        torch.randn(xr.shape, generator=gen, dtype=torch.float64),
        torch.randn(vr.shape, generator=gen, dtype=torch.float64),
    )
    names = param_names(ref.spec)
    want = _autograd((xr * ax).sum() + (vr * av).sum(), [x0, v0, tau] + [ref.params[k] for k in names])
    got = rollout_vjp(wm, _W(tau), 0.01, xs, vs, _W(ax), _W(av), substeps, method)
    _assert_grads([_T(a) for a in got] + [_T(wm.grads[k]) for k in names], want)
    wm.zero_grads()  # the taped rollout (network passes kept, no recomputation) gives the same
    xt, vt = rollout(wm, _W(x0), _W(v0), _W(tau), 0.01, substeps, method, tape=True)
    assert torch.equal(_T(xt), _T(xs)) and torch.equal(_T(vt), _T(vs))
    got = rollout_vjp(wm, _W(tau), 0.01, xt, vt, _W(ax), _W(av), substeps, method)
    _assert_grads([_T(a) for a in got] + [_T(wm.grads[k]) for k in names], want)


def test_repeated_rollouts_on_one_model_are_independent() -> None:
    """The cached, graph-captured integrator steps carry nothing from one call to the next, and
    returned adjoints are not overwritten by a later call."""
    _, wm = _pair(_spec(2, "softplus"), "lagrangian")
    fresh = lambda: _pair(_spec(2, "softplus"), "lagrangian")[1]  # noqa: E731
    a, b = _traj_inputs(2, 3, 6, 2, seed=1), _traj_inputs(2, 3, 6, 2, seed=2)
    for x0, v0, tau in (a, b, a):
        xs, vs = rollout(wm, _W(x0), _W(v0), _W(tau), 0.01)
        xf, vf = rollout(fresh(), _W(x0), _W(v0), _W(tau), 0.01)
        assert torch.equal(_T(xs), _T(xf)) and torch.equal(_T(vs), _T(vf))
    adj = [_W(torch.ones(2, 3, 7, 2, dtype=torch.float64)) for _ in range(2)]
    first = rollout_vjp(wm, _W(a[2]), 0.01, *rollout(wm, *(_W(t) for t in a), 0.01), *adj)
    kept = [_T(g) for g in first]
    rollout_vjp(wm, _W(b[2]), 0.01, *rollout(wm, *(_W(t) for t in b), 0.01), *adj)
    assert all(torch.equal(_T(g), k) for g, k in zip(first, kept, strict=True))


def test_rollouts_from_worker_threads_equal_the_main_thread() -> None:
    """One model per thread, steps prepared (recorded) from the main thread or recorded in the
    worker: the threads' concurrent rollouts equal the main thread's."""
    import threading

    from warp_kernels.rollout import prepare_rollout

    inputs = [_traj_inputs(2, 3, 8, 2, seed=k) for k in range(2)]
    models = [_pair(_spec(2, "softplus"), "lagrangian")[1] for _ in range(4)]
    prepare_rollout(models[0], 3, 8, 0.01)  # recorded here; the others record their steps in a worker
    want = [
        _T(rollout(_pair(_spec(2, "softplus"), "lagrangian")[1], *(_W(t) for t in x), 0.01)[0])
        for x in inputs
    ]
    got: dict[int, torch.Tensor] = {}

    def work(i: int) -> None:
        got[i] = _T(rollout(models[i], *(_W(t) for t in inputs[i % 2]), 0.01)[0])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(torch.equal(got[i], want[i % 2]) for i in range(4))


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
def test_rollout_gradient_matches_central_differences(kind: str) -> None:
    """d loss / d (every weight tensor, x0, v0) through 10 RK4 steps vs central differences (f64)."""
    spec = _spec(2, "tanh", shared=kind == "hamiltonian", width=8)
    params = init_params(spec, [11, 12], torch.float64)
    x0, v0, tau = _traj_inputs(2, 3, 10, 2, seed=8)
    gen = torch.Generator().manual_seed(9)
    wx = torch.randn(2, 3, 11, 2, generator=gen, dtype=torch.float64)

    def loss(p: dict[str, torch.Tensor], x: torch.Tensor, v: torch.Tensor, grads: bool = False):
        m = StructuredModel(spec, {k: _W(t) for k, t in p.items()}, kind)
        xs, vs = rollout(m, _W(x), _W(v), _W(tau), 0.02)
        val = float(((_T(xs) * wx).sum() + 0.5 * (_T(vs) ** 2).sum()).item())
        if not grads:
            return val, None
        a0, b0, _ = rollout_vjp(m, _W(tau), 0.02, xs, vs, _W(wx), vs, 1, "rk4")
        return val, {"x0": _T(a0), "v0": _T(b0), **{k: _T(m.grads[k]) for k in p}}

    _, g = loss(params, x0, v0, grads=True)
    targets = {**{k: params[k] for k in params}, "x0": x0, "v0": v0}
    for name, base in targets.items():
        d = torch.randn(base.shape, generator=gen, dtype=torch.float64)

        def shifted(sign: float, name=name, base=base, d=d) -> float:
            p = dict(params)
            x, v = x0, v0
            moved = base + sign * FD_STEP * d
            if name == "x0":
                x = moved
            elif name == "v0":
                v = moved
            else:
                p[name] = moved
            return loss(p, x, v)[0]

        fd = (shifted(1.0) - shifted(-1.0)) / (2.0 * FD_STEP)
        ad = float((g[name] * d).sum())
        assert abs(fd - ad) <= TOL_FD * max(1.0, abs(ad)), name


# --------------------------------------------------------------------------- physics
def test_mass_matrix_is_spd_for_any_weights() -> None:
    spec = _spec(5, "tanh", width=10)
    params = {k: 20.0 * v for k, v in init_params(spec, [1, 2, 3], torch.float64).items()}
    wm = StructuredModel(spec, {k: _W(v) for k, v in params.items()}, "lagrangian")
    q = 10.0 * _states(3, 64, 5, seed=10)[0]
    h = _T(wm.mass_matrix(_W(q))).numpy()
    assert np.allclose(h, np.swapaxes(h, -1, -2), rtol=0, atol=1e-12 * np.abs(h).max())
    assert np.linalg.eigvalsh(h).min() >= spec.eps * (1.0 - 1e-9)


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
def test_energy_is_conserved_to_fourth_order_along_rk4(kind: str) -> None:
    spec = _spec(2, "softplus", width=16)
    params = init_params(spec, [21], torch.float64)
    wm = StructuredModel(spec, {k: _W(v) for k, v in params.items()}, kind)
    x0, v0, _ = _traj_inputs(1, 8, 1, 2, seed=11)
    horizon = 1.0
    errors = []
    for steps in (25, 50, 100):
        tau = torch.zeros(1, 8, steps, 2, dtype=torch.float64)
        xs, vs = rollout(wm, _W(x0), _W(v0), _W(tau), horizon / steps)
        e0 = sum(_T(a) for a in wm.energy(_W(x0), _W(v0)))
        e1 = sum(_T(a) for a in wm.energy(_W(_T(xs)[:, :, -1]), _W(_T(vs)[:, :, -1])))
        errors.append((e1 - e0).abs().max().item())
    orders = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert errors[-1] < 1e-6
    for order in orders:
        assert ORDER_RANGE[0] <= order <= ORDER_RANGE[1], (errors, orders)


@pytest.mark.parametrize(("kind", "substeps"), [("lagrangian", 1), ("hamiltonian", 3)])
def test_closed_loop_rollout_replaying_torques_equals_open_loop(kind: str, substeps: int) -> None:
    _, wm = _pair(_spec(2, "tanh"), kind)
    x0, v0, tau = _traj_inputs(2, 5, 6, 2, seed=14)
    xs, vs = rollout(wm, _W(x0), _W(v0), _W(tau), 0.01, substeps)
    seen = []

    def replay(t, x, v, u_out):
        seen.append(_T(x))
        u_out.assign(tau[:, :, t].contiguous().numpy())

    xc, vc, uc = rollout_closed_loop(wm, _W(x0), _W(v0), replay, 6, 0.01, substeps)
    assert torch.equal(_T(xc), _T(xs)) and torch.equal(_T(vc), _T(vs)) and torch.equal(_T(uc), tau)
    assert all(torch.equal(a, _T(xs)[:, :, t]) for t, a in enumerate(seen))  # state at each step start


def test_closed_loop_damping_controller_dissipates_energy() -> None:
    """u = -k qd removes energy every step (-k |qd|^2 power); with k = 0 energy is conserved."""
    spec = _spec(2, "softplus", width=16)
    params = init_params(spec, [5], torch.float64)
    wm = StructuredModel(spec, {k: _W(v) for k, v in params.items()}, "lagrangian")
    x0, v0, _ = _traj_inputs(1, 8, 1, 2, seed=15)

    def total_energy(xs, vs):
        S, B, T1, n = xs.shape
        T, V = wm.energy(_W(_T(xs).reshape(S, B * T1, n)), _W(_T(vs).reshape(S, B * T1, n)))
        return (_T(T) + _T(V)).reshape(S, B, T1)

    for k in (0.0, 2.0):

        def damper(t, x, v, u_out, k=k):
            u_out.assign(-k * _T(v).numpy())

        xs, vs, _ = rollout_closed_loop(wm, _W(x0), _W(v0), damper, 100, 0.005)
        e = total_energy(xs, vs)
        if k == 0.0:
            assert (e - e[..., :1]).abs().max().item() < 1e-6
        else:
            assert (e[..., 1:] - e[..., :-1]).max().item() < 1e-9 and (e[..., -1] < e[..., 0] - 1e-3).all()


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
def test_forward_of_inverse_is_identity(kind: str) -> None:
    _, wm = _pair(_spec(4, "tanh"), kind)
    q, v, a = _states(2, 16, 4, seed=12)
    tau = wm.inverse(_W(q), _W(v), _W(a))
    out = wm.forward(_W(q), _W(v), tau)
    back = out if kind == "lagrangian" else out[1]
    assert (_T(back) - a).abs().max().item() < TOL_F64 * 10


def test_seeds_are_independent() -> None:
    spec = _spec(3, "softplus", shared=False)
    params = init_params(spec, [1, 2, 3], torch.float64)
    alone = init_params(spec, [2], torch.float64)
    assert all(torch.equal(params[k][1], alone[k][0]) for k in params)
    x0, v0, tau = _traj_inputs(3, 4, 5, 3, seed=13)

    def run(p: dict[str, torch.Tensor]):
        m = StructuredModel(spec, {k: _W(t) for k, t in p.items()}, "lagrangian")
        xs, vs = rollout(m, _W(x0), _W(v0), _W(tau), 0.01)
        rollout_vjp(m, _W(tau), 0.01, xs, vs, xs, vs)
        return _T(xs), {k: _T(g) for k, g in m.grads.items()}

    xs_a, g_a = run(params)
    moved = {k: v.clone() for k, v in params.items()}
    for v in moved.values():
        v[1] += 0.1
    xs_b, g_b = run(moved)
    for k in (0, 2):
        assert torch.equal(xs_a[k], xs_b[k])
        assert all(torch.equal(g_a[name][k], g_b[name][k]) for name in g_a)
    assert (xs_a[1] - xs_b[1]).abs().max() > 1e-5
    assert all((g_a[name][1] - g_b[name][1]).abs().max() > 0 for name in g_a if name != "vnet_bh")


# --------------------------------------------------------------------------- guards
def test_mismatched_state_shape_raises_named_error() -> None:
    _, wm = _pair(_spec(2), "lagrangian")
    q, qd, tau = _states(2, 4, 2)
    with pytest.raises(KernelShapeError, match="qd"):
        wm.decomposition(_W(q), _W(qd[:, :3]), _W(tau))
    with pytest.raises(KernelShapeError, match=r"\(2, 4, 2\)"):
        wm.forward(_W(q), _W(qd), _W(tau[:1]))
    with pytest.raises(KernelShapeError, match="dtype"):
        wm.forward(_W(q), _W(qd.float()), _W(tau))


def test_bad_rollout_arguments_raise() -> None:
    _, wm = _pair(_spec(2), "hamiltonian")
    x0, v0, tau = _traj_inputs(2, 3, 4, 2)
    with pytest.raises(KernelShapeError, match="method"):
        rollout(wm, _W(x0), _W(v0), _W(tau), 0.01, method="leapfrog")
    with pytest.raises(KernelShapeError, match="tau"):
        rollout(wm, _W(x0), _W(v0), _W(tau[:, :, :, :1]), 0.01)
    with pytest.raises(KernelShapeError, match="params"):
        StructuredModel(_spec(3), {k: _W(v) for k, v in init_params(_spec(2), [0]).items()})


def test_spec_refuses_relu_and_too_many_dofs() -> None:
    with pytest.raises(ValueError, match="activation"):
        MLPSpec(n_dof=2, activation="relu")
    with pytest.raises(ValueError, match="1..7"):
        MLPSpec(n_dof=8)


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
@pytest.mark.parametrize("what", ["forward", "inverse"])
def test_recorded_call_equals_direct_call(kind: str, what: str) -> None:
    _, wm = _pair(_spec(3, "softplus"), kind)
    q, v, a = _states(2, 5, 3, seed=14)
    rec = wm.recorded(what, n_states=5)
    for buf, val in zip((rec.x, rec.v, rec.a), (q, v, a), strict=True):
        wp.copy(buf, _W(val))
    got = _T(rec.run())
    if what == "inverse":
        want = _T(wm.inverse(_W(q), _W(v), _W(a)))
    else:
        out = wm.forward(_W(q), _W(v), _W(a))
        want = _T(out if kind == "lagrangian" else out[1])
    assert torch.equal(got, want)
    wp.copy(rec.x, _W(q + 0.1))  # a second run sees the new inputs
    assert not torch.equal(_T(rec.run()), want)


@pytest.mark.parametrize("n_states", [1, 5])
def test_recorded_call_sees_in_place_weight_updates(n_states: int) -> None:
    """A captured call reads the weights at each run (a torch optimiser updates them in place);
    n_states = 1 takes the single-state path."""
    spec = _spec(2, "softplus", width=32)
    params = init_params(spec, [3], torch.float32)
    wm = StructuredModel(spec, {k: _W(v) for k, v in params.items()}, "lagrangian")
    rec = wm.recorded("inverse", n_states=n_states)
    for buf, val in zip((rec.x, rec.v, rec.a), _states(1, n_states, 2, seed=4), strict=True):
        wp.copy(buf, _W(val.float()))
    before = _T(rec.run())
    wm.params["trunk_w1"].assign(wm.params["trunk_w1"].numpy() * 1.5)
    after = _T(rec.run())
    want = _T(wm.inverse(rec.x, rec.v, rec.a))
    assert not torch.equal(before, after) and torch.equal(after, want)


# --------------------------------------------------------------------------- controller call
def _control_reference(ref, q, qd, qdd, tau) -> list[torch.Tensor]:
    """The outputs of StructuredModel.control from the autograd reference, (q, qd) form of either kind."""
    hqdd, cor, g = ref.decomposition(q, qd, qdd)
    hmat = ref.mass_matrix(q)
    _, c0, g0 = ref.decomposition(q, qd, torch.zeros_like(qd))
    fwd = torch.linalg.solve(hmat, (tau - c0 - g0)[..., None])[..., 0]
    kinetic = 0.5 * torch.einsum("sbi,sbij,sbj->sb", qd, hmat, qd)
    return [fwd, hqdd, cor, g, hqdd + cor + g, hmat, kinetic, ref.potential(q)]


def _control_outputs(wm: StructuredModel, s: int, b: int) -> list[wp.array]:
    n, scalar = wm.n_dof, wm.scalar
    shapes = [(s, b, n)] * 5 + [(s, b, n, n), (s, b), (s, b)]
    return [wp.zeros(shape, dtype=scalar) for shape in shapes]


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
@pytest.mark.parametrize(
    ("n", "act", "shared", "width", "b"),
    [
        (2, "softplus", False, 32, 3),
        (4, "tanh", True, 32, 5),
        (7, "softplus", False, 16, 1),
        (3, "tanh", False, 12, 4),
    ],
    ids=["row-n2-separate", "row-n4-shared", "row-n7", "blocks-width12"],
)
@pytest.mark.parametrize("dt", ["f32", "f64"])
def test_control_matches_reference(
    kind: str, n: int, act: str, shared: bool, width: int, b: int, dt: str
) -> None:
    """Every controller quantity of one call (forward, inverse and its parts, H, T, V; the single-state
    kernels for widths that are multiples of 16, the lane-block network pass otherwise) equals the
    autograd reference, for the shared trunk and separate L / V networks of either kind."""
    dtype = torch.float32 if dt == "f32" else torch.float64
    ref, wm = _pair(_spec(n, act, shared, width=width), kind, dtype)
    assert wm._row_control(b) == (width % 16 == 0)
    q, qd, qdd = _states(2, b, n, seed=21)
    tau = _states(2, b, n, seed=22)[0]
    outs = _control_outputs(wm, 2, b)
    wm.control(*(_W(t.to(dtype)) for t in (q, qd, qdd, tau)), outs)
    for got, want in zip(outs, _control_reference(ref, q, qd, qdd, tau), strict=True):
        _close(_T(got), want, dtype)


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
def test_recorded_control_of_one_seed_equals_that_seed_of_all(kind: str) -> None:
    _, wm = _pair(_spec(2, "softplus", width=32), kind, seeds=(3, 4, 5))
    q, qd, qdd = _states(3, 4, 2, seed=23)
    everyone, one = wm.recorded_control(4), wm.recorded_control(4, seed=1)
    for call, sel in ((everyone, slice(None)), (one, slice(1, 2))):
        for buf, val in zip((call.q, call.qd, call.qdd, call.tau), (q, qd, qdd, qdd), strict=True):
            wp.copy(buf, _W(val[sel].contiguous()))
        call.run()
    for a, b in zip(one.outputs, everyone.outputs, strict=True):
        assert a.shape[0] == 1 and torch.equal(_T(a)[0], _T(b)[1])


def test_recorded_control_sees_in_place_weight_updates() -> None:
    """The one-seed call runs on views of the stack's weights: updates in place are seen."""
    ref, wm = _pair(_spec(2, "softplus", width=32), "lagrangian")
    call = wm.recorded_control(1, seed=0)
    vals = [*_states(1, 1, 2, seed=24), _states(1, 1, 2, seed=25)[0]]
    for buf, val in zip((call.q, call.qd, call.qdd, call.tau), vals, strict=True):
        wp.copy(buf, _W(val))
    call.run()
    before = _T(call.tau_out)
    wm.params["trunk_w1"].assign(wm.params["trunk_w1"].numpy() * 1.5)
    call.run()
    assert not torch.equal(before, _T(call.tau_out))
    outs = _control_outputs(wm.seed_model(0), 1, 1)
    wm.seed_model(0).control(call.q, call.qd, call.qdd, call.tau, outs)
    assert torch.equal(_T(outs[4]), _T(call.tau_out))


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
def test_constant_weights_call_equals_the_default_one(kind: str) -> None:
    """With constant_weights the single-state kernels transpose the weights once, not per call: the
    same outputs, bit for bit, and in-place updates are (as promised) not seen."""
    spec = _spec(2, "softplus", width=32)
    params = {k: _W(v) for k, v in init_params(spec, [3, 4], torch.float64).items()}
    live, frozen = (StructuredModel(spec, params, kind, constant_weights=c) for c in (False, True))
    calls = [m.recorded_control(1, seed=1) for m in (live, frozen)]
    vals = [*_states(1, 1, 2, seed=26), _states(1, 1, 2, seed=27)[0]]
    for call in calls:
        for buf, val in zip((call.q, call.qd, call.qdd, call.tau), vals, strict=True):
            wp.copy(buf, _W(val))
        call.run()
    for a, b in zip(*(c.outputs for c in calls), strict=True):
        assert torch.equal(_T(a), _T(b))
    before = _T(calls[1].tau_out).clone()
    params["trunk_w1"].assign(params["trunk_w1"].numpy() * 1.5)
    calls[1].run()
    assert torch.equal(_T(calls[1].tau_out), before)


def test_control_refuses_bad_outputs_and_seeds() -> None:
    _, wm = _pair(_spec(2, "softplus", width=32), "lagrangian")
    q = _W(torch.zeros(2, 1, 2, dtype=torch.float64))
    with pytest.raises(KernelShapeError, match="8 outputs"):
        wm.control(q, q, q, q, _control_outputs(wm, 2, 1)[:7])
    with pytest.raises(KernelShapeError, match="shape"):
        wm.control(q, q, q, q, _control_outputs(wm, 2, 2))
    with pytest.raises(KernelShapeError, match="out of range"):
        wm.seed_model(2)
