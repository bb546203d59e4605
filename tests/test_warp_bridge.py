"""learners.warp_bridge: Warp-computed values and .grad equal torch autograd on the reference."""

from __future__ import annotations

import pytest
import torch

from learners.reference import MLPSpec, StructuredHamiltonianRef, StructuredLagrangianRef
from learners.reference import rollout as ref_rollout
from learners.warp_bridge import (
    multi_step_loss,
    warp_forward,
    warp_inverse,
    warp_inverse_forward,
    warp_rollout,
)
from sim.errors import ShapeError

TOL = {torch.float64: 1e-9, torch.float32: 2e-4}  # relative to 1 + max |reference|


def _model(kind: str, dtype: torch.dtype, n: int = 2) -> torch.nn.Module:
    spec = MLPSpec(
        n_dof=n, width=10, depth=2, activation="tanh", sincos=(True,) + (False,) * (n - 1), eps=0.05
    )
    cls = StructuredLagrangianRef if kind == "lagrangian" else StructuredHamiltonianRef
    return cls(spec, seeds=[5, 6], dtype=dtype)


def _inputs(dtype: torch.dtype, *shape: int, count: int = 3, seed: int = 0) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [(0.7 * torch.randn(*shape, generator=gen, dtype=torch.float64)).to(dtype) for _ in range(count)]


def _grads(model: torch.nn.Module, loss: torch.Tensor, extra: list[torch.Tensor]) -> list[torch.Tensor]:
    model.zero_grad()
    for t in extra:
        t.grad = None
    loss.backward()
    out = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in model.params.values()]
    return out + [t.grad.clone() for t in extra]


def _assert_close(got: list[torch.Tensor], want: list[torch.Tensor], dtype: torch.dtype) -> None:
    for a, b in zip(got, want, strict=True):
        assert (a - b).abs().max().item() <= TOL[dtype] * (1.0 + b.abs().max().item())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
def test_forward_values_and_grads_equal_reference(kind: str, dtype: torch.dtype) -> None:
    model = _model(kind, dtype)
    q, v, tau = (t.requires_grad_(True) for t in _inputs(dtype, 2, 5, 2))
    outs_w = warp_forward(model, q, v, tau)
    outs_r = model.forward(q, v, tau)
    if kind == "lagrangian":
        outs_w, outs_r = (outs_w,), (outs_r,)
    _assert_close(list(outs_w), [o.detach() for o in outs_r], dtype)
    weights = [torch.randn_like(o) for o in outs_r]
    g_w = _grads(model, sum((o * w).sum() for o, w in zip(outs_w, weights, strict=True)), [q, v, tau])
    g_r = _grads(model, sum((o * w).sum() for o, w in zip(outs_r, weights, strict=True)), [q, v, tau])
    _assert_close(g_w, g_r, dtype)


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
def test_inverse_values_and_grads_equal_reference(kind: str) -> None:
    dtype = torch.float64
    model = _model(kind, dtype, n=3)
    q, v, a = (t.requires_grad_(True) for t in _inputs(dtype, 2, 4, 3, seed=1))
    tau_w, tau_r = warp_inverse(model, q, v, a), model.inverse(q, v, a)
    _assert_close([tau_w], [tau_r.detach()], dtype)
    g_w = _grads(model, (tau_w**2).sum(), [q, v, a])
    g_r = _grads(model, (tau_r**2).sum(), [q, v, a])
    _assert_close(g_w, g_r, dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("n", [2, 3])
def test_inverse_forward_values_and_grads_equal_reference(n: int, dtype: torch.dtype) -> None:
    """The combined loss's pair from one network pass equals the reference's inverse and forward."""
    model = _model("lagrangian", dtype, n=n)
    q, qd, qdd, tau = (t.requires_grad_(True) for t in _inputs(dtype, 2, 21, n, count=4, seed=6))
    tau_w, qdd_w = warp_inverse_forward(model, q, qd, qdd, tau)
    tau_r, qdd_r = model.inverse(q, qd, qdd), model.forward(q, qd, tau)
    _assert_close([tau_w, qdd_w], [tau_r.detach(), qdd_r.detach()], dtype)
    w1, w2 = torch.randn_like(tau_r), torch.randn_like(qdd_r)
    g_w = _grads(model, (tau_w * w1).sum() + (qdd_w * w2).sum(), [q, qd, qdd, tau])
    g_r = _grads(model, (tau_r * w1).sum() + (qdd_r * w2).sum(), [q, qd, qdd, tau])
    _assert_close(g_w, g_r, dtype)


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
def test_interleaved_calls_keep_each_backward_right(kind: str) -> None:
    """Two differentiated calls of the same batch size before either backward: the second's network
    pass overwrites the first's in the cached model, so the first backward must recompute it."""
    dtype = torch.float64
    model = _model(kind, dtype)
    x1, v1, u1, a1 = _inputs(dtype, 2, 5, 2, count=4, seed=7)
    x2, v2, u2, a2 = _inputs(dtype, 2, 5, 2, count=4, seed=8)

    def pair(call):
        first, second = call(x1, v1, u1, a1), call(x2, v2, u2, a2)
        model.zero_grad()
        (second[-1] ** 2).sum().backward()
        g2 = [p.grad.clone() for p in model.params.values()]
        model.zero_grad()
        (first[-1] ** 2).sum().backward()
        return [p.grad.clone() for p in model.params.values()], g2

    def ref(x, v, u, a):
        return (
            model.inverse(x, v, a),
            model.forward(x, v, u)[-1] if kind == "hamiltonian" else model.forward(x, v, u),
        )

    def fast(x, v, u, a):
        if kind == "lagrangian":
            return warp_inverse_forward(model, x, v, a, u)
        return (warp_forward(model, x, v, u)[-1],)

    want, got = pair(ref if kind == "lagrangian" else lambda *a: (ref(*a)[-1],)), pair(fast)
    for g, w in zip(got, want, strict=True):
        _assert_close(g, w, dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
def test_multi_step_loss_grads_equal_reference(kind: str, dtype: torch.dtype) -> None:
    model = _model(kind, dtype)
    x0, v0 = (t.requires_grad_(True) for t in _inputs(dtype, 2, 3, 2, count=2, seed=2))
    tau, xt, vt = _inputs(dtype, 2, 3, 10, 2, seed=3)
    tau.requires_grad_(True)
    loss_w = multi_step_loss(model, x0, v0, tau, xt, vt, dt=0.01, substeps=2)
    xs, vs = ref_rollout(model, x0, v0, tau, 0.01, 2, "rk4")
    loss_r = ((xs[:, :, 1:] - xt) ** 2 + (vs[:, :, 1:] - vt) ** 2).mean(dim=(1, 2, 3))
    _assert_close([loss_w], [loss_r.detach()], dtype)
    _assert_close(
        _grads(model, loss_w.sum(), [x0, v0, tau]), _grads(model, loss_r.sum(), [x0, v0, tau]), dtype
    )


def test_rollout_methods_agree_with_reference() -> None:
    model = _model("lagrangian", torch.float64)
    x0, v0 = _inputs(torch.float64, 2, 3, 2, count=2, seed=4)
    tau = _inputs(torch.float64, 2, 3, 6, 2, count=1, seed=5)[0]
    for method in ("euler", "symplectic_euler"):
        got = warp_rollout(model, x0, v0, tau, 0.01, method=method)
        want = ref_rollout(model, x0, v0, tau, 0.01, method=method)
        _assert_close(list(got), [w.detach() for w in want], torch.float64)


def test_shape_mismatch_raises_shape_error() -> None:
    model = _model("lagrangian", torch.float64)
    q, v, tau = _inputs(torch.float64, 2, 5, 2)
    with pytest.raises(ShapeError, match="tau"):
        warp_forward(model, q, v, tau[:, :4])
    with pytest.raises(ShapeError, match="dtype"):
        warp_inverse(model, q.float(), v, tau)


def test_a_dropped_model_frees_its_cached_warp_model() -> None:
    """The bridge's per-model cache lives as long as the torch model (no workspaces kept for dead
    models across a sweep's many trainings)."""
    import gc
    import weakref

    from learners import warp_bridge

    model = _model("lagrangian", torch.float64)
    q, v, tau = (t.requires_grad_(True) for t in _inputs(torch.float64, 2, 5, 2))
    warp_forward(model, q, v, tau).sum().backward()
    assert model in warp_bridge._LOCAL.caches
    gc.collect()  # earlier tests' dead models leave the cache now, not in the count below
    ref, before = weakref.ref(model), len(warp_bridge._LOCAL.caches)
    del model
    gc.collect()
    assert ref() is None and len(warp_bridge._LOCAL.caches) == before - 1
