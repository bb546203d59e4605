"""L-BFGS for stacked seeds: S independent full-batch L-BFGS runs in one batched computation.

Every parameter tensor carries the seed axis first (``[S, ...]``) and the objective returns one loss
per seed (``[S]``), each depending on its own seed's slice only. The optimiser keeps a separate
curvature history, line search and convergence flag per seed, so running S seeds stacked gives the
same iterates as S separate runs (tested to 1e-10 in float64, ``tests/test_learners_training.py``).

Algorithm (Nocedal & Wright, Alg. 7.4/7.5 with a weak-Wolfe line search), per seed:
direction ``d = -H_k g`` by the two-loop recursion over the last ``history`` pairs
``(s, y)`` with ``H_0 = (s.y / y.y) I``; first step scaled to ``min(1, 1 / |g|_1)``; trial steps
``t = 1`` then a weak-Wolfe bracketing search (Armijo ``f(x + t d) <= f(x) + c1 t g.d``
and curvature ``g(x + t d).d >= c2 g.d``: double ``t`` while only the curvature condition fails,
bisect once the Armijo condition has failed; at most MAX_BACKTRACKS trials); a pair is stored only when
``s.y > 1e-10 |s| |y|`` (keeps ``H_k`` positive definite); a seed whose line search fails drops its
history and takes a steepest-descent step next; a seed stops when ``|g|_inf <= tolerance_grad`` or
after two consecutive failed searches (the loss has reached its round-off floor).

Cost: one :meth:`StackedLBFGS.step` is one evaluation of the closure (the loss and gradient of every
seed at its own trial point). The seeds' line searches are not synchronised: a seed whose trial
failed takes its next trial in the next evaluation while the others go on with their next
iterations, so an evaluation is never spent on S - 1 seeds waiting for one seed's backtracking
(stacked, nearly every iteration of every seed accepts ``t = 1`` and costs one evaluation; ~5 % of a
seed's iterations need more). ``step(closure, limit)`` lets no seed start an iteration past ``limit``
(the caller's budget, or a point where it records the model), so every seed can end on exactly the
same iteration count. The two-loop recursion runs on the Gram matrix of the stored pairs (kept up to
date as pairs are stored), its two loops as two unit-triangular solves: per iteration, one pass over
the ``[S, 2 history, P]`` pairs for the direction and one that stores the new pair's Gram rows and
leaves ``pairs @ g`` of the new gradient for the next direction, instead of 4 history passes of small
vector operations.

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
MAX_BACKTRACKS = 12  # trials of one line search
MAX_FAILED_SEARCHES = 2  # consecutive failed line searches (round-off floor reached): the seed stops

_STATE_KEYS = (
    "pairs",
    "gram",
    "rho",
    "gamma",
    "head",
    "iterations",
    "n_evals",
    "loss",
    "grad",
    "done",
    "fresh",
    "fails",
    "searching",
    "d",
    "gd",
    "t",
    "lo",
    "hi",
    "trials",
    "f_ok",
    "g_ok",
    "t_ok",
    "pg",
    "pg_valid",
    "trace",
)


class StackedLBFGS:
    """Per-seed L-BFGS over stacked ``params`` (each ``[S, ...]``).

    ``closure()`` must zero the gradients, compute the per-seed losses ``[S]``, call
    ``loss.sum().backward()`` and return the losses (detached or not). ``iterations [S]``: each seed's
    completed iterations; ``trace[s]``: seed s's loss after each of them; ``n_evals``: closure calls.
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
        S, m, P = self.S, self.m, sum(p[0].numel() for p in self.params)
        z = dict(dtype=torch.float64, device=self.params[0].device)
        self.pairs = torch.zeros(S, 2 * m, P, **z)  # rows 0..m-1: s of each slot, m..2m-1: its y
        self.gram = torch.zeros(S, 2 * m, 2 * m, **z)  # pairs @ pairs^T
        self.rho = torch.zeros(S, m, **z)  # 0 marks an empty slot (a no-op in the recursion)
        self.gamma = torch.ones(S, **z)
        self.head = torch.zeros(S, dtype=torch.long)  # next slot to write, per seed
        self.iterations = torch.zeros(S, dtype=torch.long)
        self.n_evals = 0
        self.loss: torch.Tensor | None = None  # [S] float64 at the current point
        self.grad: torch.Tensor | None = None  # [S, P]
        self.done = torch.zeros(S, dtype=torch.bool)
        self.fresh = torch.ones(S, dtype=torch.bool)  # no curvature information yet
        self.fails = torch.zeros(S, dtype=torch.long)  # consecutive failed line searches
        # the line search in progress, per seed: direction, slope g.d, trial step, bracket, trials so
        # far, and the best Armijo point found (t_ok = 0: none yet)
        self.searching = torch.zeros(S, dtype=torch.bool)
        self.d = torch.zeros(S, P, **z)
        self.gd, self.t, self.lo, self.hi = (torch.zeros(S, **z) for _ in range(4))
        self.trials = torch.zeros(S, dtype=torch.long)
        self.f_ok, self.g_ok, self.t_ok = torch.zeros(S, **z), torch.zeros(S, P, **z), torch.zeros(S, **z)
        # pairs @ grad [S, 2m] for the current gradient, left by the pass that stored the last pairs
        # (the next direction's first pass), where pg_valid
        self.pg, self.pg_valid = torch.zeros(S, 2 * m, **z), torch.zeros(S, dtype=torch.bool)
        self.trace: list[list[float]] = [[] for _ in range(S)]

    @property
    def n_iter(self) -> int:
        """The most iterations any seed has completed."""
        return int(self.iterations.max())

    def progress(self) -> int:
        """The fewest iterations completed by a seed still training (converged or stopped seeds left
        out; :attr:`n_iter` when none is training)."""
        training = ~self.done
        if self.loss is not None:
            training &= torch.isfinite(self.loss)
        return int(self.iterations[training].min()) if bool(training.any()) else self.n_iter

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
        self.n_evals += 1
        return loss.detach().double().reshape(self.S), self._flat_grad()

    # ---- two-loop recursion on the Gram matrix ----------------------------------------------
    def _direction(self, g: torch.Tensor) -> torch.Tensor:
        """``-H_k g [S, P]``: the two-loop recursion (newest pair first), with every inner product of
        a pair vector and the running vector expressed through ``gram`` and ``pairs @ g``."""
        m, ar = self.m, torch.arange(self.S)[:, None]
        age = (self.head[:, None] - 1 - torch.arange(m)[None]) % m  # [S, m] slot of the j-th newest
        rows = torch.cat([age, age + m], dim=1)  # s rows then y rows, newest first
        w = self.gram[ar, rows][ar, :, rows]  # [S, 2m, 2m] in age order
        sy, yy, ys = w[:, :m, m:], w[:, m:, m:], w[:, m:, :m]  # s_j.y_k, y_j.y_k, y_j.s_k
        pg = self._pairs_dot_grad(g)  # [S, 2m]
        sg, yg = pg[ar, age], pg[ar, age + m]
        rho, gamma = self.rho[ar, age], self.gamma
        # a_j = rho_j s_j.(g - sum_{k<j} a_k y_k) and b_j = rho_j y_j.(r0 + sum_{k>j} (a_k - b_k) s_k):
        # two unit-triangular systems (rho = 0 on an empty slot gives a_j = b_j = 0)
        eye = torch.eye(m, dtype=g.dtype, device=g.device)
        lower = eye + rho[:, :, None] * torch.tril(sy, diagonal=-1)
        a = torch.linalg.solve_triangular(lower, (rho * sg)[:, :, None], upper=False, unitriangular=True)
        yr0 = gamma[:, None, None] * (yg[:, :, None] - torch.bmm(yy, a))  # y_j.r0, r0 = gamma q
        upper_ys = torch.triu(ys, diagonal=1)
        upper = eye + rho[:, :, None] * upper_ys
        rhs = rho[:, :, None] * (yr0 + torch.bmm(upper_ys, a))
        b = torch.linalg.solve_triangular(upper, rhs, upper=True, unitriangular=True)
        a, b = a[:, :, 0], b[:, :, 0]
        coef = torch.zeros(self.S, 2 * m, dtype=g.dtype, device=g.device)
        coef.scatter_(1, age, a - b)
        coef.scatter_(1, age + m, -gamma[:, None] * a)
        r = gamma[:, None] * g + torch.bmm(coef[:, None, :], self.pairs)[:, 0]
        return -r

    def _pairs_dot_grad(self, g: torch.Tensor) -> torch.Tensor:
        """``pairs @ g [S, 2m]``: the cached pass where ``g`` is the current gradient, else one pass."""
        if g is self.grad and bool(self.pg_valid.all()):
            return self.pg
        pg = torch.bmm(g[:, None, :], self.pairs.transpose(1, 2))[:, 0]
        if g is self.grad:
            self.pg, self.pg_valid = pg, torch.ones_like(self.pg_valid)
        return pg

    def _store(self, store: torch.Tensor, s: torch.Tensor, y: torch.Tensor, sy: torch.Tensor) -> None:
        """Write the pair ``(s, y)`` of the seeds in ``store`` to their next slot, with its Gram rows;
        the same pass over the pairs leaves ``pairs @ grad`` (the gradient already updated) for the
        next direction."""
        ar = torch.arange(self.S)[store]
        slot = self.head[store]
        self.pairs[ar, slot] = s[store]
        self.pairs[ar, slot + self.m] = y[store]
        every = torch.einsum("srp,skp->srk", torch.stack([s, y, self.grad], dim=1), self.pairs)  # [S, 3, 2m]
        self.pg, self.pg_valid = every[:, 2].contiguous(), torch.ones_like(self.pg_valid)
        rows = every[store, :2]  # [S', 2, 2m]
        for k, idx in enumerate((slot, slot + self.m)):
            self.gram[ar, :, idx] = rows[:, k]
            self.gram[ar, idx, :] = rows[:, k]
        self.rho[ar, slot] = 1.0 / sy[store]
        self.gamma[store] = sy[store] / (y[store] * y[store]).sum(1)
        self.head[store] = (slot + 1) % self.m
        self.fresh[store] = False

    # ---- one evaluation ---------------------------------------------------------------------
    def step(self, closure: Callable[[], torch.Tensor], limit: int | None = None) -> torch.Tensor:
        """One closure evaluation: every seed in a line search takes its next trial; a seed not in one
        starts its next iteration unless it has converged or completed ``limit`` iterations (``None``:
        no limit). Returns the per-seed losses at the current points ``[S]``."""
        x = self._flat()
        if self.loss is None:
            self.loss, self.grad = self._evaluate(closure, x)
            self.pg_valid = torch.zeros_like(self.pg_valid)
        f, g = self.loss, self.grad
        self.done |= ~self.searching & (g.abs().amax(1) <= self.tolerance_grad)
        start = self._startable(limit)
        if bool(start.any()):
            self._start(start, f, g)
        if not bool(self.searching.any()):
            self._assign(x)
            return f.clone()
        t = torch.where(self.searching, self.t, torch.zeros_like(self.t))
        ft, gt = self._evaluate(closure, x + t[:, None] * self.d)
        finished = self._advance(ft, gt, f)
        if bool(finished.any()):
            x = self._finish(finished, x, g)
        self._assign(x)
        return self.loss.clone()

    def idle(self, limit: int | None = None) -> bool:
        """Whether :meth:`step` with ``limit`` would evaluate nothing (every seed converged, stuck at a
        non-finite loss, or at ``limit`` iterations with no line search in progress)."""
        if self.loss is None or bool(self.searching.any()):
            return False
        return not bool(self._startable(limit).any())

    def _startable(self, limit: int | None) -> torch.Tensor:
        """``[S]``: the seeds that may begin an iteration now (no search in progress, not stopped, a
        finite loss, a gradient above tolerance, fewer than ``limit`` iterations)."""
        ok = ~self.searching & ~self.done & torch.isfinite(self.loss)
        ok &= self.grad.abs().amax(1) > self.tolerance_grad
        return ok if limit is None else ok & (self.iterations < limit)

    def _start(self, start: torch.Tensor, f: torch.Tensor, g: torch.Tensor) -> None:
        """Begin an iteration for the seeds in ``start``: direction, slope and first trial step."""
        d = self._direction(g)
        gd = (g * d).sum(1)
        # not a descent direction (numerical trouble): restart that seed from steepest descent
        bad = start & ~(gd < 0)
        if bool(bad.any()):
            self._reset(bad)
            d = torch.where(bad[:, None], -g, d)
            gd = (g * d).sum(1)
        # a seed without curvature information takes a first step of length min(1, 1 / |g|_1)
        first_step = (1.0 / g.abs().sum(1).clamp_min(1e-300)).clamp(max=1.0)
        t = torch.where(self.fresh, first_step, torch.ones_like(f))
        col = start[:, None]
        self.d = torch.where(col, d, self.d)
        self.gd = torch.where(start, gd, self.gd)
        self.t = torch.where(start, t, self.t)
        self.lo = torch.where(start, torch.zeros_like(t), self.lo)
        self.hi = torch.where(start, torch.full_like(t, float("inf")), self.hi)
        self.trials = torch.where(start, torch.zeros_like(self.trials), self.trials)
        self.f_ok = torch.where(start, f, self.f_ok)
        self.g_ok = torch.where(col, g, self.g_ok)
        self.t_ok = torch.where(start, torch.zeros_like(t), self.t_ok)
        self.searching |= start

    def _advance(self, ft: torch.Tensor, gt: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """One weak-Wolfe bracketing update (Lewis & Overton) of every search with its trial's
        ``ft, gt``: ``t`` doubles while the curvature condition fails and bisects once the Armijo
        condition has failed. Returns the seeds whose search ended (accepted, or out of trials)."""
        on, t = self.searching, self.t
        self.trials = self.trials + on.long()
        armijo = on & torch.isfinite(ft) & (ft <= f + C1 * t * self.gd)
        curv = (gt * self.d).sum(1) >= C2 * self.gd
        # an Armijo point is a fallback even where the curvature condition is not met yet
        self.f_ok = torch.where(armijo, ft, self.f_ok)
        self.g_ok = torch.where(armijo[:, None], gt, self.g_ok)
        self.t_ok = torch.where(armijo, t, self.t_ok)
        finished = on & ((armijo & curv) | (self.trials >= MAX_BACKTRACKS))
        go = on & ~finished
        self.hi = torch.where(go & ~armijo, t, self.hi)
        self.lo = torch.where(go & armijo, t, self.lo)
        bracket = torch.where(torch.isfinite(self.hi), 0.5 * (self.lo + self.hi), 2.0 * self.lo)
        self.t = torch.where(go, bracket, t)
        return finished

    def _finish(self, fin: torch.Tensor, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """End the searches of the seeds in ``fin`` at their Armijo point (none found: the search
        failed, the seed stays and drops its history); store the pairs; returns the new points."""
        failed = fin & (self.t_ok == 0)
        x_new = torch.where(fin[:, None], x + self.t_ok[:, None] * self.d, x)
        if bool(failed.any()):
            self._reset(failed)
        self.fails = torch.where(fin, torch.where(failed, self.fails + 1, 0), self.fails)
        self.done |= self.fails >= MAX_FAILED_SEARCHES
        s, y = x_new - x, self.g_ok - g
        sy = (s * y).sum(1)
        store = fin & ~failed & (sy > CURVATURE_EPS * s.norm(dim=1) * y.norm(dim=1))
        self.loss = torch.where(fin, self.f_ok, self.loss)
        self.grad = torch.where(fin[:, None], self.g_ok, self.grad)
        if bool(store.any()):
            self._store(store, s, y, sy)
        else:  # a new gradient and no pass over the pairs
            self.pg_valid = self.pg_valid & ~fin
        self.iterations = self.iterations + fin.long()
        self.searching = self.searching & ~fin
        for i in torch.nonzero(fin).flatten().tolist():
            self.trace[i].append(float(self.loss[i]))
        return x_new

    def _reset(self, mask: torch.Tensor) -> None:
        self.rho[mask] = 0.0
        self.gamma[mask] = 1.0
        self.fresh[mask] = True

    # ---- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in _STATE_KEYS}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`; also reads the state of the synchronised search this optimiser
        replaced (``s_hist`` / ``y_hist`` / ``n_iter``: no search in progress, Gram recomputed)."""
        state = dict(state)
        if "s_hist" in state:
            state["pairs"] = torch.cat([state.pop("s_hist"), state.pop("y_hist")], dim=1)
            state["gram"] = torch.bmm(state["pairs"], state["pairs"].transpose(1, 2))
            state["iterations"] = torch.full((self.S,), int(state.pop("n_iter")), dtype=torch.long)
        for k, v in state.items():
            setattr(self, k, v.clone() if isinstance(v, torch.Tensor) else v)
        self.trace = [list(t) for t in self.trace]
