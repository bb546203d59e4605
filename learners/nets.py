"""Stacked-seed multilayer perceptrons with forward-mode input derivatives, and feature transforms.

Every learned network holds its weights with a leading seed axis ``S``: layer ``k`` has
``W_k [S, d_k, d_{k+1}]`` and ``b_k [S, d_{k+1}]`` and maps ``x [S, B, d_0] -> y [S, B, d_out]``
with one batched matmul, so S seeds are one tensor and one kernel per layer. Seeds never mix:
the gradient of ``sum_s loss_s`` w.r.t. the slice ``W[s]`` is the gradient of ``loss_s`` alone.

:meth:`StackedMLP.derivatives` propagates the Jacobian ``dy/dx [S, B, o, d]`` and, optionally, the
rows ``rows`` of the Hessian ``d2y/dx_i dx_j [S, B, o, len(rows), d]`` alongside the values
(forward mode, the chain rule of the paper), so the physics models need no nested autograd for
their input derivatives; autograd is only used once, for the weight gradients of the loss.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

ACTIVATIONS = ("tanh", "softplus", "sigmoid")


class _Tanh(torch.autograd.Function):
    """``tanh(a) = 2 sigmoid(2a) - 1`` with the backward ``g (1 - y^2)`` of ``aten.tanh_backward``.

    torch's CPU ``tanh`` kernel is the slowest elementwise op of these networks: on the AVX-512 CPUs
    measured (AMD EPYC Zen 5, torch 2.13, one thread) it costs 3-3.7 ns per float32 element (4.8-5.9
    ms for a ``[10, 2459, 64]`` hidden layer) against ~0.6 ns for ``sigmoid``, and was 31 % of the
    FF-NN's full-batch training closure. This form costs ~0.8 ns per element (1.2 ms; forward and
    backward 3.0 ms against 6.1 ms); its absolute error is within 2 ulp of 1 (float32: 1.8e-7 against
    tanh's 6e-8; float64: 3e-16)."""

    @staticmethod
    def forward(ctx, a: torch.Tensor) -> torch.Tensor:
        y = torch.sigmoid(a * 2.0).mul_(2.0).sub_(1.0)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


def tanh(a: torch.Tensor) -> torch.Tensor:
    """The hidden layers' ``tanh`` (:class:`_Tanh`: same values to 2 ulp of 1, ~4x faster on CPU)."""
    return _Tanh.apply(a)


def activation_derivs(name: str, a: torch.Tensor, order: int):
    """Return ``(sigma(a), sigma'(a), sigma''(a))`` (the derivatives only up to ``order``)."""
    if name == "tanh":
        y = tanh(a)
        d1 = 1.0 - y * y if order >= 1 else None
        d2 = -2.0 * y * d1 if order >= 2 else None
    elif name == "softplus":
        y = torch.nn.functional.softplus(a)
        s = torch.sigmoid(a)
        d1 = s if order >= 1 else None
        d2 = s * (1.0 - s) if order >= 2 else None
    elif name == "sigmoid":
        y = torch.sigmoid(a)
        d1 = y * (1.0 - y) if order >= 1 else None
        d2 = d1 * (1.0 - 2.0 * y) if order >= 2 else None
    else:
        raise ValueError(f"unknown activation {name!r}; known: {', '.join(ACTIVATIONS)}")
    return y, d1, d2


def seed_generators(seeds: Sequence[int]) -> list[torch.Generator]:
    """One independent CPU generator per seed (initialisation draws in a fixed order per seed)."""
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


class StackedMLP(torch.nn.Module):
    """``depth`` hidden layers of ``width`` units, a linear output layer; weights ``[S, ...]``.

    Initialisation: Xavier-normal weights drawn per seed from ``generators[s]`` (so seed ``s`` gets
    the same weights whether trained alone or stacked with others), biases ``bias_init``.
    """

    def __init__(
        self,
        d_in: int,
        d_out: int,
        width: int,
        depth: int,
        activation: str,
        generators: Sequence[torch.Generator],
        dtype: torch.dtype = torch.float32,
        out_gain: float = 1.0,
        bias_init: float = 0.0,
    ):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; known: {', '.join(ACTIVATIONS)}")
        self.activation = activation
        self.S = len(generators)
        dims = [d_in] + [width] * depth + [d_out]
        self.weights = torch.nn.ParameterList()
        self.biases = torch.nn.ParameterList()
        for k in range(len(dims) - 1):
            fan_in, fan_out = dims[k], dims[k + 1]
            gain = out_gain if k == len(dims) - 2 else 1.0
            std = gain * math.sqrt(2.0 / (fan_in + fan_out))
            w = torch.stack(
                [torch.randn(fan_in, fan_out, generator=g, dtype=torch.float64) * std for g in generators]
            )
            self.weights.append(torch.nn.Parameter(w.to(dtype)))
            self.biases.append(torch.nn.Parameter(torch.full((self.S, fan_out), bias_init, dtype=dtype)))
        # fixed (not learned) input/output scaling: y = net(x / in_scale) * out_scale
        self.register_buffer("in_scale", torch.ones(d_in, dtype=dtype))
        self.register_buffer("out_scale", torch.ones(d_out, dtype=dtype))

    def set_scales(self, in_scale=None, out_scale=None) -> None:
        """Set the fixed input divisor ``[d_in]`` / output multiplier ``[d_out]`` (e.g. data std)."""
        if in_scale is not None:
            self.in_scale.copy_(torch.as_tensor(in_scale, dtype=self.in_scale.dtype).clamp_min(1e-12))
        if out_scale is not None:
            self.out_scale.copy_(torch.as_tensor(out_scale, dtype=self.out_scale.dtype).clamp_min(1e-12))

    def _layer_weight(self, k: int) -> torch.Tensor:
        w = self.weights[k]
        if k == 0:
            w = w / self.in_scale[None, :, None]
        if k == len(self.weights) - 1:
            w = w * self.out_scale[None, None, :]
        return w

    def _layer_bias(self, k: int) -> torch.Tensor:
        b = self.biases[k]
        return b * self.out_scale if k == len(self.weights) - 1 else b

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x [S, B, d_in] -> [S, B, d_out]``."""
        h = x
        last = len(self.weights) - 1
        for k in range(len(self.weights)):
            h = torch.baddbmm(self._layer_bias(k).unsqueeze(1), h, self._layer_weight(k))
            if k < last:
                h = activation_derivs(self.activation, h, 0)[0]
        return h

    def gradient_hvp(self, x: torch.Tensor, u: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """Value, input gradient and Hessian-vector product of a scalar-output network.

        ``x, u [S, B, d] -> (y [S, B], g = dy/dx [S, B, d], H u = (d2y/dx2) u [S, B, d])``: the
        reverse pass for g with its directional derivative along u carried beside it (forward over
        reverse), every layer a batched matmul. An Euler-Lagrange residual ``L_vv qdd + L_vq qd``
        is one such product, so it costs a few network passes instead of the full Hessian's
        ``d x len(rows)`` tangents (:meth:`derivatives`). ``u=None``: the gradient alone (H u is
        None), one reverse pass instead of d forward tangents."""
        if self.weights[-1].shape[-1] != 1:
            raise ValueError("gradient_hvp needs a scalar-output network")
        last = len(self.weights) - 1
        weights = [self._layer_weight(k) for k in range(last + 1)]  # scales applied once
        h, hd, cache = x, u, []
        for k in range(last):
            w = weights[k]
            a = torch.baddbmm(self._layer_bias(k).unsqueeze(1), h, w)
            ad = None if u is None else torch.bmm(hd, w)
            h, d1, d2 = activation_derivs(self.activation, a, 1 if u is None else 2)
            cache.append((d1, d2, ad))
            hd = None if u is None else d1 * ad
        w_out = weights[last]  # [S, width, 1]
        y = torch.baddbmm(self._layer_bias(last).unsqueeze(1), h, w_out)[..., 0]
        gh = w_out.transpose(1, 2).expand(-1, x.shape[1], -1)  # dy/dh_last [S, B, width]
        ghd = None  # its directional derivative (zero through the linear output layer)
        for k in range(last - 1, -1, -1):
            d1, d2, ad = cache[k]
            wt = weights[k].transpose(1, 2)
            ga = gh * d1
            if u is not None:
                gad = gh * d2 * ad if ghd is None else ghd * d1 + gh * d2 * ad
                ghd = torch.bmm(gad, wt)
            gh = torch.bmm(ga, wt)
        return y, gh, ghd

    def derivatives(self, x: torch.Tensor, rows: Sequence[int] | None = None):
        """Values, Jacobian and (if ``rows`` is given) Hessian rows w.r.t. the input.

        Returns ``(y [S,B,o], J [S,B,o,d], Hr [S,B,o,r,d] or None)`` with ``r = len(rows)``.
        """
        S, B, d = x.shape
        order = 2 if rows is not None else 1
        h = x
        J = None  # dh/dx [S,B,h,d]; None means identity (first layer)
        Hr = None  # d2h/dx_rows dx [S,B,h,r,d]; None means zero
        last = len(self.weights) - 1
        for k in range(len(self.weights)):
            w = self._layer_weight(k)
            a = torch.baddbmm(self._layer_bias(k).unsqueeze(1), h, w)
            if J is None:
                Ja = w.transpose(1, 2).unsqueeze(1).expand(S, B, w.shape[2], d)
            else:
                Ja = torch.einsum("shk,sbhd->sbkd", w, J)
            Ha = None if Hr is None else torch.einsum("shk,sbhrd->sbkrd", w, Hr)
            if k == last:
                if order == 2 and Ha is None:
                    Ha = x.new_zeros(S, B, a.shape[-1], len(rows), d)
                return a, Ja, Ha
            y, d1, d2 = activation_derivs(self.activation, a, order)
            if order == 2:
                Jr = Ja[..., list(rows)]  # [S,B,h,r]
                Hn = d2[..., None, None] * Jr[..., :, None] * Ja[..., None, :]
                if Ha is not None:
                    Hn = Hn + d1[..., None, None] * Ha
                Hr = Hn
            J = d1[..., None] * Ja
            h = y
        raise AssertionError("unreachable")


class FeatureTransform:
    """``z = g(q)``: ``[cos q_i, sin q_i]`` for continuous joints, ``q_i`` otherwise (paper Sec. 4.3).

    ``transform(q [..., n]) -> (z [..., m], dz/dq [..., m, n])``; the Jacobian is what the chain rule
    ``dL/dq = (dz/dq)^T dL/dz`` needs. With no continuous joints it is the identity.
    """

    def __init__(self, continuous: Sequence[bool]):
        self.continuous = [bool(c) for c in continuous]
        self.n = len(self.continuous)
        self.dim = sum(2 if c else 1 for c in self.continuous)

    def transform(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cols, jac = [], []
        eye = torch.eye(self.n, dtype=q.dtype, device=q.device)
        for i, cont in enumerate(self.continuous):
            qi = q[..., i]
            e = eye[i].expand(*q.shape[:-1], self.n)
            if cont:
                c, s = torch.cos(qi), torch.sin(qi)
                cols += [c, s]
                jac += [-s[..., None] * e, c[..., None] * e]
            else:
                cols.append(qi)
                jac.append(e)
        return torch.stack(cols, -1), torch.stack(jac, -2)


def small_solve(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Batched ``A x = b`` (A ``[..., n, n]``, b ``[..., n]``); closed form for n <= 2 (torch's batched
    LAPACK call costs milliseconds per launch on tiny matrices), ``torch.linalg.solve`` otherwise."""
    n = A.shape[-1]
    if n == 1:
        return b / A[..., 0]
    if n == 2:
        a, bb, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
        det = a * d - bb * c
        return (
            torch.stack([d * b[..., 0] - bb * b[..., 1], a * b[..., 1] - c * b[..., 0]], -1) / det[..., None]
        )
    return torch.linalg.solve(A, b.unsqueeze(-1)).squeeze(-1)


def small_eigvalsh(A: torch.Tensor) -> torch.Tensor:
    """Ascending eigenvalues of symmetric ``[..., n, n]``; closed form for n <= 2."""
    n = A.shape[-1]
    if n == 1:
        return A[..., 0]
    if n == 2:
        a, b, d = A[..., 0, 0], 0.5 * (A[..., 0, 1] + A[..., 1, 0]), A[..., 1, 1]
        mid, rad = 0.5 * (a + d), torch.sqrt(0.25 * (a - d) ** 2 + b * b)
        return torch.stack([mid - rad, mid + rad], -1)
    return torch.linalg.eigvalsh(A)
