"""Float64 numpy views of the black-box energy networks (``delan-blackbox``, ``hnn-blackbox``) for the
control loop (:mod:`learners.models.views`): the energy network of one seed (or all) in numpy with its
input derivatives in forward mode (:meth:`learners.models.views.NumpyMLP.derivatives`), then the same
equations as the torch models (torch costs milliseconds per controller step there: Hessian rows and,
for the HNN, Newton's method for p). ``terms_batch`` gives a controller's affine inverse and energy
from one derivative pass (one Newton solve) instead of the protocol's n + 1 inverses.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from learners.errors import SingularHessianError
from learners.models.views import NumpyMLP, _f64, features
from sim.protocol import protocol_terms


class _EnergyNetDynamics:
    """One seed (or all) of a black-box energy network ``E(z(q), v)`` (``L(q, qd)`` or ``H(q, p)``) in
    numpy: per seed :meth:`_derivs` gives ``E, E_q, E_v, E_vv, E_vq`` as ``_EnergyNetModel._derivs``."""

    def __init__(self, model: Any, seed_index: int | None = None):
        from learners.models.blackbox import HESSIAN_RCOND

        if seed_index is not None and not -model.S <= seed_index < model.S:
            raise IndexError(f"seed index {seed_index} out of range for {model.S} seeds")
        self.hessian_rcond = HESSIAN_RCOND
        self.single = seed_index is not None
        self.n_dof = model.n_dof
        self.name = model.name
        self.continuous = model.features.continuous
        seeds = range(model.S) if seed_index is None else [seed_index % model.S]
        self.nets = [NumpyMLP(model.net, k) for k in seeds]

    def _derivs(self, net: NumpyMLP, q: np.ndarray, v: np.ndarray):
        z, dz = features(q, self.continuous, jacobian=True)
        m, n = z.shape[1], self.n_dof
        y, jac, hr = net.derivatives(np.concatenate([z, v], -1), range(m, m + n))
        jac, hr = jac[:, 0], hr[:, 0]
        e_q = np.einsum("bm,bmn->bn", jac[:, :m], dz)
        e_vv = hr[..., m:]
        return y[:, 0], e_q, jac[:, m:], 0.5 * (e_vv + np.swapaxes(e_vv, -1, -2)), hr[..., :m] @ dz

    def _map(self, fn, *xs):
        """``fn(net, *xs_s)`` for one seed, or stacked over the seeds ([B, n] inputs broadcast)."""
        xs = [_f64(x) for x in xs]
        if self.single or all(x.ndim == 2 for x in xs):
            for x in xs:
                if x.ndim != 2 or x.shape[-1] != self.n_dof:
                    raise ValueError(f"expected a [B, n] array with n = {self.n_dof}, got shape {x.shape}")
            out = [fn(net, *xs) for net in self.nets]
        else:
            xs = [np.broadcast_to(x, (len(self.nets), *x.shape[-2:])) for x in xs]
            out = [fn(net, *(x[k] for x in xs)) for k, net in enumerate(self.nets)]
        if isinstance(out[0], tuple):
            return tuple(o[0] if self.single else np.stack(o) for o in zip(*out, strict=True))
        return out[0] if self.single else np.stack(out)

    def _checked(self, *xs) -> list[np.ndarray]:
        """One seed's float64 ``[B, n]`` inputs of one batch size (a ValueError naming the shape)."""
        xs = [_f64(x) for x in xs]
        for x in xs:
            if x.ndim != 2 or x.shape != xs[0].shape or x.shape[-1] != self.n_dof:
                raise ValueError(f"expected [B, n] arrays with n = {self.n_dof}, got shape {x.shape}")
        return xs

    def _valid(self, a: np.ndarray) -> np.ndarray:
        """``[B]`` True where the symmetric ``a`` is positive definite and well conditioned."""
        eig = np.linalg.eigvalsh(np.where(np.isfinite(a), a, 0.0))
        hi = np.abs(eig).max(-1)
        return np.isfinite(a).all((-1, -2)) & (eig[..., 0] > self.hessian_rcond * hi) & (hi > 0)

    def _safe_solve(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``a x = b`` where ``a`` is regular (``|lambda|_min > rcond |lambda|_max``), NaN elsewhere."""
        eig = np.linalg.eigvalsh(np.where(np.isfinite(a), a, 0.0))
        hi = np.abs(eig).max(-1)
        ok = np.isfinite(a).all((-1, -2)) & (np.abs(eig).min(-1) > self.hessian_rcond * hi) & (hi > 0)
        a = np.where(ok[:, None, None], a, np.eye(a.shape[-1]))
        x = np.linalg.solve(a, np.where(ok[:, None], b, 0.0)[..., None])[..., 0]
        return np.where(ok[:, None], x, np.nan)

    def forward(self, q, qd, tau) -> np.ndarray:
        """``qdd``; raises SingularHessianError (``mask``: the undefined samples) where the forward map is
        undefined, as the torch view (``forward_checked`` returns ``(qdd, valid)`` instead)."""
        qdd, ok = self.forward_checked(q, qd, tau)
        if not ok.all():
            raise SingularHessianError(
                f"{self.name}: the Hessian d2L/dqd2 is singular or indefinite at {int((~ok).sum())} of "
                f"{ok.size} samples; use forward_checked() for the per-sample mask",
                mask=~ok,
            )
        return qdd

    # components by f^-1 at structured points (learners.models.base)
    def gravity(self, q) -> np.ndarray:
        z = np.zeros_like(_f64(q))
        return self.inverse(q, z, z)

    def coriolis(self, q, qd) -> np.ndarray:
        z = np.zeros_like(_f64(q))
        return self.inverse(q, qd, z) - self.inverse(q, z, z)


class BlackBoxLagrangianDynamics(_EnergyNetDynamics):
    """``delan-blackbox`` of one seed (or all) in numpy (module docstring): Euler-Lagrange with
    ``L_qdqd`` from the network's Hessian rows; ``forward`` raises SingularHessianError (with the mask)
    where ``L_qdqd`` is singular or indefinite, ``forward_checked`` returns ``(qdd, valid)``."""

    def inverse(self, q, qd, qdd) -> np.ndarray:
        def one(net, q, qd, qdd):
            _, l_q, _, l_vv, l_vq = self._derivs(net, q, qd)
            return (l_vv @ qdd[..., None] + l_vq @ qd[..., None])[..., 0] - l_q

        return self._map(one, q, qd, qdd)

    def forward_checked(self, q, qd, tau) -> tuple[np.ndarray, np.ndarray]:
        def one(net, q, qd, tau):
            _, l_q, _, l_vv, l_vq = self._derivs(net, q, qd)
            ok = self._valid(l_vv)
            rhs = tau - (l_vq @ qd[..., None])[..., 0] + l_q
            a = np.where(ok[:, None, None], l_vv, np.eye(self.n_dof))
            qdd = np.linalg.solve(a, rhs[..., None])[..., 0]
            return np.where(ok[:, None], qdd, np.nan), ok

        return self._map(one, q, qd, tau)

    def mass_matrix(self, q) -> np.ndarray:
        return self._map(lambda net, q: self._derivs(net, q, np.zeros_like(q))[3], q)

    def terms_batch(self, q, qd, qd_energy):
        """:func:`sim.protocol.batched_terms` of one seed from one derivative pass at the 3 B states
        ``(q, qd)``, ``(q, qd_energy)``, ``(q, 0)``: ``A = L_qdqd``, ``b = L_qdq qd - L_q`` (the
        inverse at qdd = 0), T and V as :meth:`energy` (all seeds: the protocol's inverses)."""
        if not self.single:
            return protocol_terms(self, q, qd, qd_energy)
        q, qd, qe = self._checked(q, qd, qd_energy)
        k = q.shape[0]
        lag, l_q, l_v, l_vv, l_vq = self._derivs(
            self.nets[0], np.concatenate([q, q, q]), np.concatenate([qd, qe, np.zeros_like(qd)])
        )
        l0 = lag[2 * k :]
        t = (qe * l_v[k : 2 * k]).sum(-1) - lag[k : 2 * k] + l0
        return l_vv[:k], (l_vq[:k] @ qd[..., None])[..., 0] - l_q[:k], t, -l0

    def energy(self, q, qd) -> tuple[np.ndarray, np.ndarray]:
        """``T = qd . L_qd - L + L(q, 0)``, ``V = -L(q, 0)`` (the torch model's split)."""

        def one(net, q, qd):
            lag, _, l_v, _, _ = self._derivs(net, q, qd)
            l0 = self._derivs(net, q, np.zeros_like(qd))[0]
            return (qd * l_v).sum(-1) - lag + l0, -l0

        return self._map(one, q, qd)


class BlackBoxHamiltonianDynamics(_EnergyNetDynamics):
    """``hnn-blackbox`` of one seed (or all) in numpy (module docstring): p from qd by Newton's method
    on ``H_p(q, p) = qd`` (NaN where it does not converge), then Hamilton's equations."""

    def __init__(self, model: Any, seed_index: int | None = None):
        super().__init__(model, seed_index)
        self.newton_iterations = model.newton_iterations

    def _native(self, net: NumpyMLP, q: np.ndarray, qd: np.ndarray):
        """``(ok [B], derivatives at p)``: p with ``H_p(q, p) = qd`` by Newton's method from p = 0, the
        network's derivatives there (the residual check's evaluation, reused); ``ok`` False where it did
        not converge (the callers return NaN there, as the torch model's NaN p does)."""
        p = np.zeros_like(qd)
        for _ in range(self.newton_iterations):
            _, _, h_p, h_pp, _ = self._derivs(net, q, p)
            p = p - self._safe_solve(h_pp, h_p - qd)
        d = self._derivs(net, q, p)
        res = d[2] - qd
        ok = np.isfinite(p).all(-1) & (np.abs(res).max(-1) <= 1e-6 * (1.0 + np.abs(qd).max(-1)))
        return ok, d

    def forward_checked(self, q, qd, tau) -> tuple[np.ndarray, np.ndarray]:
        """``(qdd, valid)``: NaN rows where p(q, qd) did not converge."""

        def one(net, q, qd, tau):
            ok, (_, h_q, _, h_pp, h_pq) = self._native(net, q, qd)
            qdd = (h_pq @ qd[..., None] + h_pp @ (tau - h_q)[..., None])[..., 0]
            qdd = np.where(ok[:, None], qdd, np.nan)
            return qdd, np.isfinite(qdd).all(-1)

        return self._map(one, q, qd, tau)

    def inverse(self, q, qd, qdd) -> np.ndarray:
        def one(net, q, qd, qdd):
            ok, (_, h_q, _, h_pp, h_pq) = self._native(net, q, qd)
            tau = self._safe_solve(h_pp, qdd - (h_pq @ qd[..., None])[..., 0]) + h_q
            return np.where(ok[:, None], tau, np.nan)

        return self._map(one, q, qd, qdd)

    def mass_matrix(self, q) -> np.ndarray:
        def one(net, q):
            return self._inverse_hessian(self._derivs(net, q, np.zeros_like(q))[3])

        return self._map(one, q)

    def _inverse_hessian(self, h_pp: np.ndarray) -> np.ndarray:
        """``H_pp^-1 [B, n, n]`` by columns (NaN where H_pp is not regular)."""
        eye = np.eye(self.n_dof)
        return np.stack([self._safe_solve(h_pp, np.broadcast_to(e, h_pp.shape[:-1])) for e in eye], -1)

    def terms_batch(self, q, qd, qd_energy):
        """:func:`sim.protocol.batched_terms` of one seed from one Newton solve for p at the 2 B states
        ``(q, qd)``, ``(q, qd_energy)`` and one derivative pass at p = 0: ``A = H_pp^-1`` (the mass
        matrix), ``b`` the inverse at qdd = 0, T and V as :meth:`energy` (all seeds: the protocol's)."""
        if not self.single:
            return protocol_terms(self, q, qd, qd_energy)
        q, qd, qe = self._checked(q, qd, qd_energy)
        k, net = q.shape[0], self.nets[0]
        ok, (ham, h_q, _, h_pp, h_pq) = self._native(net, np.concatenate([q, q]), np.concatenate([qd, qe]))
        b = self._safe_solve(h_pp[:k], -(h_pq[:k] @ qd[..., None])[..., 0]) + h_q[:k]
        a = self._inverse_hessian(h_pp[:k])
        pot = self._derivs(net, q, np.zeros_like(qd))[0]
        t = np.where(ok[k:], ham[k:] - pot, np.nan)
        return np.where(ok[:k, None, None], a, np.nan), np.where(ok[:k, None], b, np.nan), t, pot

    def energy(self, q, qd) -> tuple[np.ndarray, np.ndarray]:
        """``T = H(q, p) - H(q, 0)``, ``V = H(q, 0)`` with p from qd."""

        def one(net, q, qd):
            ok, (ham, *_) = self._native(net, q, qd)
            pot = self._derivs(net, q, np.zeros_like(qd))[0]
            return np.where(ok, ham - pot, np.nan), pot

        return self._map(one, q, qd)
