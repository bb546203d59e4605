"""Training losses; each returns the per-seed loss ``[S]`` (mean over the batch).

Batches are dicts of tensors ``[S, b, n]`` (keys ``q, qd, qdd, tau`` and, for Hamiltonian losses,
``p, pdot``); ``weights`` maps a key to the per-joint inverse variance ``[n]`` of that quantity over
the training set (the paper's diagonal Mahalanobis norm ``||x||^2_W = sum_j x_j^2 / var_j``).

- ``inverse``:  ||tau - f^-1(q, qd, qdd)||^2_W_tau  (the Euler-Lagrange residual)
- ``forward``:  ||qdd - f(q, qd, tau)||^2_W_qdd  (samples with an undefined forward map - singular
  black-box Hessian - are left out of the mean and counted in ``stats["invalid"]``)
- ``combined``: inverse + forward (paper Eq. 9)
- ``hamiltonian``: ||pdot - pdot_hat||^2_W_pdot + ||qd - qd_hat||^2_W_qd with (qd_hat, pdot_hat) from
  Hamilton's equations in (q, p) (paper Eq. 12)
- ``multistep``: RK4 rollouts of k steps from windows (:func:`multistep_loss`)
"""

from __future__ import annotations

import numpy as np
import torch

from learners.models.base import StackedModel

LOSSES = ("auto", "inverse", "forward", "combined", "hamiltonian", "multistep")


def default_loss(model: StackedModel) -> str:
    return "hamiltonian" if model.coords == "p" else "combined"


def inverse_weights(arrays: dict[str, np.ndarray], keys=("tau", "qdd", "qd", "pdot", "p", "q")) -> dict:
    """Per-joint inverse variances of the training arrays (floored at 1e-12)."""
    return {k: 1.0 / np.maximum(np.var(arrays[k], axis=0), 1e-12) for k in keys if k in arrays}


def _wsq(err: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return (err * err * w).sum(-1)  # [S, b]


def inverse_loss(model, batch, weights) -> torch.Tensor:
    tau = model.inverse_t(batch["q"], batch["qd"], batch["qdd"])
    return _wsq(tau - batch["tau"], weights["tau"]).mean(-1)


def forward_loss(model, batch, weights, stats: dict | None = None) -> torch.Tensor:
    qdd, valid = model.forward_t(batch["q"], batch["qd"], batch["tau"])
    err = torch.where(valid[..., None], qdd - batch["qdd"], torch.zeros_like(qdd))
    count = valid.sum(-1).clamp_min(1)
    if stats is not None:
        stats["invalid"] = stats.get("invalid", 0) + int((~valid).sum())
    return _wsq(err, weights["qdd"]).sum(-1) / count


def hamiltonian_loss(model, batch, weights) -> torch.Tensor:
    qd_hat, pdot_hat = model.rhs_native_t(batch["q"], batch["p"], batch["tau"])
    return (_wsq(pdot_hat - batch["pdot"], weights["pdot"]) + _wsq(qd_hat - batch["qd"], weights["qd"])).mean(
        -1
    )


def compute_loss(name: str, model, batch, weights, stats: dict | None = None) -> torch.Tensor:
    """Per-seed loss ``[S]`` of kind ``name`` (``auto`` picks :func:`default_loss`)."""
    if name == "auto":
        name = default_loss(model)
    if name == "inverse":
        return inverse_loss(model, batch, weights)
    if name == "forward":
        return forward_loss(model, batch, weights, stats)
    if name == "combined":
        if hasattr(model, "inverse_forward_t"):  # one shared evaluation of the derivatives
            tau, qdd, valid = model.inverse_forward_t(batch["q"], batch["qd"], batch["qdd"], batch["tau"])
            inv = _wsq(tau - batch["tau"], weights["tau"]).mean(-1)
            err = torch.where(valid[..., None], qdd - batch["qdd"], torch.zeros_like(qdd))
            if stats is not None:
                stats["invalid"] = stats.get("invalid", 0) + int((~valid).sum())
            return inv + _wsq(err, weights["qdd"]).sum(-1) / valid.sum(-1).clamp_min(1)
        return inverse_loss(model, batch, weights) + forward_loss(model, batch, weights, stats)
    if name == "hamiltonian":
        if model.coords != "p":
            raise ValueError(f"the hamiltonian loss needs a Hamiltonian model, not {model.name}")
        return hamiltonian_loss(model, batch, weights)
    raise ValueError(f"unknown loss {name!r}; known: {', '.join(LOSSES)}")


def rk4_rollout(model: StackedModel, q0, v0, tau, dt: float, substeps: int = 1):
    """Torch RK4 in the model's native coordinates with zero-order-hold torque.

    q0, v0 [S,B,n]; tau [S,B,T,n] -> (q [S,B,T+1,n], v [S,B,T+1,n], valid [S,B,T+1] bool). ``valid``
    turns False (and stays False) from the first step whose right-hand side was undefined or
    non-finite; states after it are NaN.
    """
    h = dt / substeps
    q, v = q0, v0
    ok = torch.ones(q0.shape[:2], dtype=torch.bool)
    qs, vs, oks = [q], [v], [ok]
    for t in range(tau.shape[2]):
        u = tau[:, :, t]
        for _ in range(substeps):
            k1q, k1v, o1 = model.rhs_t(q, v, u)
            k2q, k2v, o2 = model.rhs_t(q + 0.5 * h * k1q, v + 0.5 * h * k1v, u)
            k3q, k3v, o3 = model.rhs_t(q + 0.5 * h * k2q, v + 0.5 * h * k2v, u)
            k4q, k4v, o4 = model.rhs_t(q + h * k3q, v + h * k3v, u)
            q = q + h / 6.0 * (k1q + 2.0 * k2q + 2.0 * k3q + k4q)
            v = v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
            ok = ok & o1 & o2 & o3 & o4 & torch.isfinite(q).all(-1) & torch.isfinite(v).all(-1)
        nan = torch.full_like(q, float("nan"))
        q = torch.where(ok[..., None], q, nan)
        v = torch.where(ok[..., None], v, nan)
        qs.append(q)
        vs.append(v)
        oks.append(ok)
    return torch.stack(qs, 2), torch.stack(vs, 2), torch.stack(oks, 2)


def multistep_loss(
    model, q0, v0, tau, q_target, v_target, dt: float, weights, substeps: int = 1, use_warp: bool = True
):
    """Per-seed multi-step loss: mean over the k predicted steps of ||q - q_hat||^2_Wq + ||v - v_hat||^2_Wv.

    q0, v0 [S,B,n]; tau, q_target, v_target [S,B,k,n]. ``weights`` has ``q`` and ``qd`` (or ``p`` for
    Hamiltonian models). Structured models roll out in the Warp kernels and are differentiated by
    their hand-written adjoints (``model.rollout_with_grad``; ``use_warp=False`` forces torch);
    every other model by torch autograd through :func:`rk4_rollout`. Both give the same loss and
    gradients (tested to 1e-10 in float64).
    """
    warp = getattr(model, "rollout_with_grad", None) if use_warp else None
    if warp is not None:
        q, v, ok = warp(q0, v0, tau, dt, substeps)
    else:
        q, v, ok = rk4_rollout(model, q0, v0, tau, dt, substeps)
    vkey = "p" if model.coords == "p" else "qd"
    eq = torch.where(ok[:, :, 1:, None], q[:, :, 1:] - q_target, 0.0)
    ev = torch.where(ok[:, :, 1:, None], v[:, :, 1:] - v_target, 0.0)
    per = (eq * eq * weights["q"]).sum(-1) + (ev * ev * weights[vkey]).sum(-1)
    return per.mean((-1, -2))
