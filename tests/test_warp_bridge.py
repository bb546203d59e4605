"""learners.warp_bridge: Warp-computed values and .grad equal torch autograd on the reference."""

from __future__ import annotations

import pytest
import torch

from learners.reference import MLPSpec, StructuredHamiltonianRef, StructuredLagrangianRef
from learners.reference import rollout as ref_rollout
from learners.warp_bridge import multi_step_loss, warp_forward, warp_inverse, warp_rollout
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
