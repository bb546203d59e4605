"""Stacked L-BFGS (learners.lbfgs): the Gram-matrix two-loop recursion against the textbook one, the
seeds' unsynchronised line searches (each seed's iterates and evaluations as if it ran alone), the
iteration limit, and bit-exact state round trips in the middle of a line search."""

from __future__ import annotations

import pytest
import torch

from learners.lbfgs import StackedLBFGS

DIRECTION_TOL = 1e-12  # Gram-matrix recursion vs the explicit two-loop recursion, relative, float64
SEPARATE_TOL = 1e-12  # a seed of a stacked run vs the same seed alone, float64
S, P, HISTORY = 4, 30, 6


def _problem(seed: int = 0):
    """Per-seed convex-plus-quartic objectives of different conditioning (some seeds backtrack)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(S, P, P, generator=g, dtype=torch.float64)
    scale = torch.logspace(0, 2, S, dtype=torch.float64)[:, None, None]
    A = scale * (a @ a.transpose(1, 2)) / P + 0.01 * torch.eye(P, dtype=torch.float64)
    b = torch.randn(S, P, generator=g, dtype=torch.float64)
    return A, b


def _closure(x, A, b, calls=None):
    def closure():
        x.grad = None
        f = 0.5 * torch.einsum("sp,spq,sq->s", x, A, x) - (b * x).sum(1) + 0.05 * (x**4).sum(1)
        f.sum().backward()
        if calls is not None:
            calls.append(1)
        return f

    return closure


def _run(A, b, iters: int):
    x = torch.zeros(A.shape[0], P, dtype=torch.float64, requires_grad=True)
    opt = StackedLBFGS([x], history=HISTORY)
    closure = _closure(x, A, b)
    while not opt.idle(iters):
        opt.step(closure, iters)
    return x.detach(), opt


def _two_loop(opt: StackedLBFGS, g: torch.Tensor) -> torch.Tensor:
    """The textbook recursion (Nocedal & Wright Alg. 7.4), seed by seed, on the stored vectors."""
    out = []
    for i in range(opt.S):
        q = g[i].clone()
        order = [(int(opt.head[i]) - 1 - j) % opt.m for j in range(opt.m)]
        alphas = []
        for k in order:
            s, y, rho = opt.pairs[i, k], opt.pairs[i, k + opt.m], opt.rho[i, k]
            a = rho * s.dot(q)
            q = q - a * y
            alphas.append(a)
        r = opt.gamma[i] * q
        for k, a in zip(reversed(order), reversed(alphas), strict=True):
            s, y, rho = opt.pairs[i, k], opt.pairs[i, k + opt.m], opt.rho[i, k]
            r = r + (a - rho * y.dot(r)) * s
        out.append(-r)
    return torch.stack(out)


def test_gram_recursion_equals_the_two_loop_recursion():
    A, b = _problem()
    _, opt = _run(A, b, 2 * HISTORY + 3)  # the ring of pairs has wrapped
    assert bool((opt.rho > 0).all()), "every slot should hold a pair"
    g = torch.randn(S, P, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    want = _two_loop(opt, g)
    got = opt._direction(g)
    assert ((got - want).abs().max() / want.abs().max()).item() < DIRECTION_TOL


def test_gram_matrix_stays_the_pairs_inner_products():
    A, b = _problem()
    _, opt = _run(A, b, 2 * HISTORY + 3)
    want = torch.bmm(opt.pairs, opt.pairs.transpose(1, 2))
    assert ((opt.gram - want).abs().max() / want.abs().max()).item() < DIRECTION_TOL


@pytest.mark.parametrize("iters", [HISTORY - 1, 2 * HISTORY + 3])
def test_cached_pairs_dot_grad_is_the_current_gradients(iters: int):
    """The pass that stores a pair also leaves pairs @ grad for the next direction: where it is marked
    valid it equals a fresh pass at the gradient the optimiser now holds."""
    A, b = _problem()
    _, opt = _run(A, b, iters)
    assert bool(opt.pg_valid.any())
    want = torch.bmm(opt.grad[:, None, :], opt.pairs.transpose(1, 2))[:, 0]
    valid = opt.pg_valid
    err = (opt.pg[valid] - want[valid]).abs().max() / want[valid].abs().max()
    assert err.item() < DIRECTION_TOL


def test_each_seed_of_a_stack_runs_as_if_alone():
    """Same iterates, and the stack costs the evaluations of its slowest seed, not their sum of waits."""
    A, b = _problem()
    x, opt = _run(A, b, 25)
    evals_alone = []
    for i in range(S):
        xi, alone = _run(A[i : i + 1], b[i : i + 1], 25)
        assert (x[i] - xi[0]).abs().max().item() < SEPARATE_TOL, f"seed {i}"
        assert alone.trace[0] == pytest.approx(opt.trace[i], rel=SEPARATE_TOL)
        evals_alone.append(alone.n_evals)
    assert opt.n_evals == max(evals_alone)
    assert len(set(evals_alone)) > 1, "the seeds should differ in their line searches"


def test_limit_stops_every_seed_at_the_same_iteration():
    A, b = _problem()
    _, opt = _run(A, b, 9)
    assert opt.iterations.tolist() == [9] * S and not bool(opt.searching.any())
    assert [len(t) for t in opt.trace] == [9] * S


def test_state_round_trip_mid_search_is_bit_exact():
    A, b = _problem()
    x_full, full = _run(A, b, 20)
    x = torch.zeros(S, P, dtype=torch.float64, requires_grad=True)
    opt = StackedLBFGS([x], history=HISTORY)
    closure = _closure(x, A, b)
    while not bool(opt.searching.any() & (opt.trials > 0).any()):  # stop inside a backtracking search
        opt.step(closure, 20)
    state = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in opt.state_dict().items()}
    y = x.detach().clone().requires_grad_(True)
    again = StackedLBFGS([y], history=HISTORY)
    again.load_state_dict(state)
    closure = _closure(y, A, b)
    while not again.idle(20):
        again.step(closure, 20)
    assert torch.equal(y.detach(), x_full) and again.trace == full.trace


def test_a_seed_with_a_non_finite_loss_leaves_the_others_training():
    A, b = _problem()
    x = torch.zeros(S, P, dtype=torch.float64, requires_grad=True)
    opt = StackedLBFGS([x], history=HISTORY)
    inner = _closure(x, A, b)

    def closure():
        f = inner()
        return torch.where(torch.arange(S) == 1, torch.nan, f.detach())

    for _ in range(10):
        loss = opt.step(closure)
    assert torch.isnan(loss[1]) and bool(torch.isfinite(loss[[0, 2, 3]]).all())
    assert opt.iterations[1].item() == 0 and bool((opt.iterations[[0, 2, 3]] > 0).all())


def test_progress_counts_the_seeds_still_training():
    A, b = _problem()
    x = torch.zeros(S, P, dtype=torch.float64, requires_grad=True)
    opt = StackedLBFGS([x], history=HISTORY)
    closure = _closure(x, A, b)
    while not opt.idle(5):
        opt.step(closure, 5)
    opt.done[0] = True  # as if seed 0 had converged
    opt.iterations[0] = 2
    assert opt.progress() == 5
    opt.done[:] = True
    assert opt.progress() == opt.n_iter == 5
