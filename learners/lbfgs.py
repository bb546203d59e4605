"""L-BFGS for stacked seeds: S independent full-batch L-BFGS runs in one batched computation.

Every parameter tensor carries the seed axis first (``[S, ...]``) and the objective returns one loss
per seed (``[S]``), each depending on its own seed's slice only. The optimiser keeps a separate
curvature history, step length and convergence flag per seed, so running S seeds stacked gives the
same iterates as S separate runs (tested to 1e-10 in float64, ``tests/test_learners_training.py``).

Algorithm (Nocedal & Wright, Alg. 7.4/7.5 with a backtracking Armijo line search), per seed:
direction ``d = -H_k g`` by the two-loop recursion over the last ``history`` pairs
``(s, y)`` with ``H_0 = (s.y / y.y) I``; first step scaled to ``min(1, 1 / |g|_1)``; trial steps
``t = 1`` then, per seed, a weak-Wolfe bracketing search (Armijo ``f(x + t d) <= f(x) + c1 t g.d``
and curvature ``g(x + t d).d >= c2 g.d``: double ``t`` while only the curvature condition fails,
bisect once the Armijo condition has failed); a pair is stored only when
``s.y > 1e-10 |s| |y|`` (keeps ``H_k`` positive definite); a seed whose line search fails drops its
history and takes a steepest-descent step next; a seed stops when ``|g|_inf <= tolerance_grad`` or
after two consecutive failed searches (the loss has reached its round-off floor).
In practice nearly every iteration accepts ``t = 1`` and costs one forward + backward pass.

Used by :class:`learners.training.Trainer` as the optional full-batch refinement after the paper's
Adam phase (``TrainConfig.refine_iters``): on the small character set it takes a DeLaN from a
τ nMSE of ~1e-3 to below 1e-6 in a few hundred iterations.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

C1 = 1e-4  # Armijo sufficient-decrease constant
C2 = 0.9  # weak-Wolfe curvature constant
CURVATURE_EPS = 1e-10  # store (s, y) only when s.y > eps |s| |y|
MAX_BACKTRACKS = 12
MAX_FAILED_SEARCHES = 2  # consecutive failed line searches (round-off floor reached): the seed stops


class StackedLBFGS:
    """Per-seed L-BFGS over stacked ``params`` (each ``[S, ...]``).

    ``closure()`` must zero the gradients, compute the per-seed losses ``[S]``, call
    ``loss.sum().backward()`` and return the losses (detached or not).
    """

    def __init__(self, params, history: int = 50, tolerance_grad: float = 1e-12):
        self.params = [p for p in params if p.requires_grad]
        if not self.params:
            raise ValueError("StackedLBFGS needs at least one trainable parameter")
        self.S = self.params[0].shape[0]
        if any(p.shape[0] != self.S for p in self.params):
            raise ValueError("every parameter must have the seed axis first with the same size")
        self.m = int(history)
        self.tolerance_grad = float(tolerance_grad)
        ref = self.params[0]
        P = sum(p[0].numel() for p in self.params)
        z = dict(dtype=torch.float64, device=ref.device)
        self.s_hist = torch.zeros(self.S, self.m, P, **z)
        self.y_hist = torch.zeros(self.S, self.m, P, **z)
        self.rho = torch.zeros(self.S, self.m, **z)  # 0 marks an empty slot (a no-op in the recursion)
        self.gamma = torch.ones(self.S, **z)
        self.head = torch.zeros(self.S, dtype=torch.long)  # next slot to write, per seed
        self.n_iter = 0
        self.loss: torch.Tensor | None = None  # [S] float64 at the current point
        self.grad: torch.Tensor | None = None  # [S, P]
        self.done = torch.zeros(self.S, dtype=torch.bool)
        self.fresh = torch.ones(self.S, dtype=torch.bool)  # no curvature information yet
        self.fails = torch.zeros(self.S, dtype=torch.long)  # consecutive failed line searches

    # ---- flat views -----------------------------------------------------------------------
    def _flat(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(self.S, -1).double() for p in self.params], dim=1)

    def _flat_grad(self) -> torch.Tensor:
        gs = [
            torch.zeros_like(p).reshape(self.S, -1) if p.grad is None else p.grad.reshape(self.S, -1)
            for p in self.params
        ]
        return torch.cat(gs, dim=1).double()

    def _assign(self, x: torch.Tensor) -> None:
        i = 0
        with torch.no_grad():
            for p in self.params:
                k = p[0].numel()
                p.copy_(x[:, i : i + k].reshape(p.shape).to(p.dtype))
                i += k

    def _evaluate(self, closure: Callable[[], torch.Tensor], x: torch.Tensor):
        self._assign(x)
        loss = closure()
        return loss.detach().double().reshape(self.S), self._flat_grad()

    # ---- two-loop recursion ---------------------------------------------------------------
    def _direction(self, g: torch.Tensor) -> torch.Tensor:
        q = g.clone()
        order = [(self.head - 1 - j) % self.m for j in range(self.m)]  # newest first, per seed
        ar = torch.arange(self.S)
        alphas = []
        for idx in order:
            s, y, rho = self.s_hist[ar, idx], self.y_hist[ar, idx], self.rho[ar, idx]
            a = rho * (s * q).sum(1)
            q = q - a[:, None] * y
            alphas.append(a)
        r = self.gamma[:, None] * q
        for idx, a in zip(reversed(order), reversed(alphas), strict=True):
            s, y, rho = self.s_hist[ar, idx], self.y_hist[ar, idx], self.rho[ar, idx]
            b = rho * (y * r).sum(1)
            r = r + (a - b)[:, None] * s
        return -r

    # ---- one iteration --------------------------------------------------------------------
    def step(self, closure: Callable[[], torch.Tensor]) -> torch.Tensor:
        """One L-BFGS iteration for every unfinished seed; returns the per-seed losses ``[S]``."""
        x = self._flat()
        if self.loss is None:
            self.loss, self.grad = self._evaluate(closure, x)
        f, g = self.loss, self.grad
        self.done |= g.abs().amax(1) <= self.tolerance_grad
        active = ~self.done & torch.isfinite(f)
        if not bool(active.any()):
            return f.clone()
        d = self._direction(g)
        gd = (g * d).sum(1)
        # not a descent direction (numerical trouble): restart that seed from steepest descent
        bad = active & ~(gd < 0)
        if bool(bad.any()):
            self._reset(bad)
            d = torch.where(bad[:, None], -g, d)
            gd = (g * d).sum(1)
        # a seed without curvature information takes a first step of length min(1, 1 / |g|_1)
        first_step = (1.0 / g.abs().sum(1).clamp_min(1e-300)).clamp(max=1.0)
        t = torch.where(self.fresh, first_step, torch.ones_like(f))
        f_new, g_new, t = self._wolfe_search(closure, x, d, f, g, gd, t, active)
        failed = active & (t == 0)
        x_new = x + t[:, None] * d
        self._assign(x_new)
        if bool(failed.any()):
            self._reset(failed)
        self.fails = torch.where(failed, self.fails + 1, torch.zeros_like(self.fails))
        self.done |= self.fails >= MAX_FAILED_SEARCHES
        s, y = x_new - x, g_new - g
        sy = (s * y).sum(1)
        store = active & ~failed & (sy > CURVATURE_EPS * s.norm(dim=1) * y.norm(dim=1))
        ar = torch.arange(self.S)[store]
        slot = self.head[store]
        self.s_hist[ar, slot] = s[store]
        self.y_hist[ar, slot] = y[store]
        self.rho[ar, slot] = 1.0 / sy[store]
        self.gamma[store] = sy[store] / (y[store] * y[store]).sum(1)
        self.head[store] = (slot + 1) % self.m
        self.fresh[store] = False
        self.loss, self.grad = f_new, g_new
        self.n_iter += 1
        return f_new.clone()

    def _wolfe_search(self, closure, x, d, f, g, gd, t, active):
        """Per-seed weak-Wolfe bracketing search (Lewis & Overton): ``t`` doubles while the curvature
        condition fails and bisects once the Armijo condition has failed; ``t = 0`` where none found."""
        inf = torch.full_like(t, float("inf"))
        lo, hi = torch.zeros_like(t), inf.clone()
        pending = active.clone()
        t = torch.where(active, t, torch.zeros_like(t))
        f_new, g_new = f.clone(), g.clone()
        t_ok = torch.zeros_like(t)
        for _ in range(MAX_BACKTRACKS):
            ft, gt = self._evaluate(closure, x + t[:, None] * d)
            armijo = pending & torch.isfinite(ft) & (ft <= f + C1 * t * gd)
            curv = (gt * d).sum(1) >= C2 * gd
            # an Armijo point is a fallback even where the curvature condition is not met yet
            f_new = torch.where(armijo, ft, f_new)
            g_new = torch.where(armijo[:, None], gt, g_new)
            t_ok = torch.where(armijo, t, t_ok)
            pending &= ~(armijo & curv)
            if not bool(pending.any()):
                break
            hi = torch.where(pending & ~armijo, t, hi)
            lo = torch.where(pending & armijo, t, lo)
            t = torch.where(pending, torch.where(torch.isfinite(hi), 0.5 * (lo + hi), 2.0 * lo), t)
        return f_new, g_new, t_ok

    def _reset(self, mask: torch.Tensor) -> None:
        self.rho[mask] = 0.0
        self.gamma[mask] = 1.0
        self.fresh[mask] = True

    # ---- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict:
        keys = (
            "s_hist",
            "y_hist",
            "rho",
            "gamma",
            "head",
            "n_iter",
            "loss",
            "grad",
            "done",
            "fresh",
            "fails",
        )
        return {k: getattr(self, k) for k in keys}

    def load_state_dict(self, state: dict) -> None:
        for k, v in state.items():
            setattr(self, k, v.clone() if isinstance(v, torch.Tensor) else v)
