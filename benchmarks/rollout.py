"""Rollout and training-step throughput of the Warp DeLaN kernels against numpy, torch and JAX.

    python -m benchmarks.rollout --json PATH [--quick] [--no-compile] [--cores 1,2] [--impls ...]

Workload (issue 3): structured DeLaN, shared trunk, depth 2, softplus, float32, no sin/cos
features, n in {2, 4}, width in {64, 128}, S*B in {1, 64, 1024, 4096, 16384} (S = 1 seed x B
states), T = 100 RK4 steps (fewer above S*B = 1024) of dt = 2 ms with zero-order-hold torque. Every
implementation evaluates the same maths (forward-mode Jacobian of the MLP, Cholesky-factor mass
matrix, c, g, solve) on the same weights; a short rollout is checked against Warp before timing.
Figure of merit: state-steps per second = S*B*T / wall time. The training step is one multi-step
loss (T = 10, S*B = 1024) plus its gradient w.r.t. all weights (numpy has none). Each core count c
runs in its own process pinned to cores 0..c-1 (``os.sched_setaffinity``) with c framework threads
(Warp: the batch split over c Python threads). ``--quick``: n = 2, width 64, batch 1024, 4096 and
16384, one core. The JSON has "rows" and "train" (the issue's contract), "latency" (Warp
single-state forward/inverse, us) and "bound": this machine's float32 GEMM rate on the run's cores
(torch, 1024 x 1024, GFLOP/s) and, per Warp row, the fraction of that FLOP bound it reaches
(:func:`dense_flops_per_state_step`: the network layers' multiply-adds, the part a GEMM rate bounds,
at 2 FLOP each). Steps per rollout: :func:`_steps` (the same state-steps per sample at every
S*B >= 1024).
JAX comes with ``pip install -c constraints.txt -e '.[dev,bench]'``. Before timing, every peer's
package must be at its ``constraints.txt`` version (``benchmarks.environment``; ``--any-versions``
times whatever is installed); the JSON records the versions and the CPU model.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from benchmarks.environment import cpu_model, installed_version, require_constrained

DT = 0.002
DEPTH = 2
ALPHA, EPS = 1.0, 0.01
AGREE_RTOL = 2e-3  # float32 implementations must agree with Warp to this (relative to max |x|)


def dense_flops_per_state_step(n: int, width: int, depth: int = DEPTH) -> int:
    """FLOPs of the network layers in one RK4 state-step: 4 stages, each the trunk's dense layers
    (features n -> width, depth - 1 hidden width -> width, head width -> n + n (n - 1) / 2 + 1 rows
    of L and V) evaluated for the value and its n forward-mode tangents, 2 FLOP per multiply-add.
    The activations and the dynamics are left out (n = 2, width 64: 107,520 of ~108k)."""
    heads = n + n * (n - 1) // 2 + 1
    macs = n * width + (depth - 1) * width * width + width * heads
    return 4 * 2 * macs * (1 + n)


def gemm_gflops(cores: int = 1, size: int = 1024, min_s: float = 1.0) -> float:
    """Best float32 GEMM rate of torch on ``cores`` threads (GFLOP/s, all threads together): the
    machine's attainable FLOP rate for dense layers, the bound the Warp figure is set against."""
    import torch

    torch.set_num_threads(cores)
    a, b = torch.randn(size, size), torch.randn(size, size)
    torch.mm(a, b)
    best, t_end = float("inf"), time.perf_counter() + min_s
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2.0 * size**3 / best / 1e9


def _pin(cores: int) -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(range(min(cores, os.cpu_count() or 1))))


def _spec(n: int, width: int) -> Any:
    from warp_kernels.spec import MLPSpec

    return MLPSpec(n_dof=n, width=width, depth=DEPTH, activation="softplus", alpha=ALPHA, eps=EPS)


def _weights(n: int, width: int, seed: int = 0) -> dict[str, np.ndarray]:
    """float32 weights in the stacked layout, S = 1 (numpy, no torch needed)."""
    from warp_kernels.spec import param_shapes

    rng = np.random.default_rng(seed)
    out = {}
    for name, shape in param_shapes(_spec(n, width)).items():
        fan_in = shape[-1] if "_w" in name else out[name.replace("_b", "_w")].shape[-1]
        out[name] = (rng.uniform(-1, 1, (1, *shape)) / np.sqrt(fan_in)).astype(np.float32)
    return out


def _states(n: int, batch: int, steps: int, seed: int = 1) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    q0 = (0.5 * rng.standard_normal((1, batch, n))).astype(np.float32)
    qd0 = (0.5 * rng.standard_normal((1, batch, n))).astype(np.float32)
    tau = (0.2 * rng.standard_normal((1, batch, steps, n))).astype(np.float32)
    return q0, qd0, tau


# ----------------------------------------------------------------------------- array-API model
def _make_deriv(
    xp: Any, einsum: Callable, sp: Callable, sig: Callable, solve: Callable, n: int, asarray: Callable
):
    """qdd(params, q, qd, tau) for one framework (xp: numpy, torch or jax.numpy)."""
    m = n * (n + 1) // 2
    idx = np.zeros((n, n), dtype=np.int64)
    mask = np.zeros((n, n), dtype=np.float32)
    for i in range(n):
        idx[i, i], mask[i, i] = i, 1.0
        for j in range(i):
            idx[i, j], mask[i, j] = n + i * (i - 1) // 2 + j, 1.0
    idx_t, mask_t, eye = asarray(idx), asarray(mask), asarray(np.eye(n, dtype=np.float32))

    def deriv(p: dict[str, Any], q: Any, qd: Any, tau: Any) -> Any:
        h = q
        jac = eye + 0.0 * q[..., None]  # dh/dq [S,B,n(k),in] with in = n
        for k in range(DEPTH):
            w, b = p[f"trunk_w{k}"], p[f"trunk_b{k}"]
            z = einsum("soi,sbi->sbo", w, h) + b[:, None, :]
            jz = einsum("soi,sbki->sbko", w, jac)
            h, jac = sp(z), sig(z)[..., None, :] * jz
        w, b = p["trunk_wh"], p["trunk_bh"]
        out = einsum("soi,sbi->sbo", w, h) + b[:, None, :]
        jout = einsum("soi,sbki->sbko", w, jac)
        lraw, jl, g = out[..., :m], jout[..., :m], jout[..., m]
        d = lraw[..., :n] + ALPHA
        lvals = xp.concatenate([sp(d) + EPS, lraw[..., n:]], -1)
        dvals = xp.concatenate([sig(d)[..., None, :] * jl[..., :n], jl[..., n:]], -1)
        lmat = lvals[..., idx_t] * mask_t  # [S,B,n,n]
        dl = dvals[..., idx_t] * mask_t  # [S,B,k,n,n]
        ld = einsum("sbkij,sbk->sbij", dl, qd)
        u = einsum("sbij,sbi->sbj", lmat, qd)
        wv = einsum("sbij,sbi->sbj", ld, qd)
        c = einsum("sbij,sbj->sbi", ld, u) + einsum("sbij,sbj->sbi", lmat, wv)
        c = c - einsum("sbkij,sbi,sbj->sbk", dl, qd, u)
        hmat = einsum("sbik,sbjk->sbij", lmat, lmat) + EPS * eye
        return solve(hmat, tau - c - g)

    return deriv


def _rk4_rollout(deriv: Callable, p: dict, q: Any, qd: Any, tau: Any, stack: Callable) -> Any:
    qs = [q]
    for t in range(tau.shape[2]):
        q, qd = _rk4_step(deriv, p, q, qd, tau[:, :, t])
        qs.append(q)
    return stack(qs, 2)


def _rk4_step(deriv: Callable, p: dict, q: Any, qd: Any, u: Any) -> tuple[Any, Any]:
    h = DT
    a1 = deriv(p, q, qd, u)
    a2 = deriv(p, q + 0.5 * h * qd, qd + 0.5 * h * a1, u)
    v2 = qd + 0.5 * h * a1
    v3 = qd + 0.5 * h * a2
    a3 = deriv(p, q + 0.5 * h * v2, v3, u)
    v4 = qd + h * a3
    a4 = deriv(p, q + h * v3, v4, u)
    q_new = q + h / 6.0 * (qd + 2.0 * v2 + 2.0 * v3 + v4)
    qd_new = qd + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return q_new, qd_new


# ----------------------------------------------------------------------------- implementations
class Impl:
    """rollout(q0, qd0, tau) -> q trajectory [1, B, T+1, n] (numpy); train(...) -> seconds."""

    name = "?"

    def setup(self, n: int, width: int) -> None:
        raise NotImplementedError

    def rollout(self, q0: np.ndarray, qd0: np.ndarray, tau: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def train_step(self, q0: np.ndarray, qd0: np.ndarray, tau: np.ndarray, target: np.ndarray) -> None:
        raise NotImplementedError


class WarpImpl(Impl):
    """Warp; with cores > 1 the batch is split across that many Python threads (Warp's CPU launches
    run outside the GIL), each with its own model object and workspaces."""

    name = "warp"

    def __init__(self, cores: int = 1) -> None:
        import warp as wp

        wp.config.quiet = True
        wp.init()
        self.wp, self.cores = wp, cores

    def setup(self, n: int, width: int) -> None:
        from warp_kernels.structured import StructuredModel

        wp = self.wp
        self.params = {k: wp.array(v) for k, v in _weights(n, width).items()}
        self.model = StructuredModel(_spec(n, width), self.params, "lagrangian")
        self.models = [StructuredModel(_spec(n, width), self.params, "lagrangian") for _ in range(self.cores)]

    def rollout(self, q0, qd0, tau):
        import threading

        from warp_kernels.rollout import prepare_rollout, rollout

        wp = self.wp
        parts = np.array_split(np.arange(q0.shape[1]), min(self.cores, q0.shape[1]))
        out: list[Any] = [None] * len(parts)
        for model, idx in zip(self.models, parts, strict=False):
            prepare_rollout(model, len(idx), tau.shape[2], DT)  # recorded before the timed threads

        def work(i: int) -> None:
            idx = parts[i]
            xs, _ = rollout(
                self.models[i], wp.array(q0[:, idx]), wp.array(qd0[:, idx]), wp.array(tau[:, idx]), DT
            )
            out[i] = xs.numpy()

        if len(parts) == 1:
            work(0)
        else:
            threads = [threading.Thread(target=work, args=(i,)) for i in range(len(parts))]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        return np.concatenate(out, axis=1)

    def train_step(self, q0, qd0, tau, target):
        from warp_kernels.rollout import rollout, rollout_vjp

        wp = self.wp
        self.model.zero_grads()
        xs, vs = rollout(self.model, wp.array(q0), wp.array(qd0), wp.array(tau), DT, tape=True)
        adj = 2.0 * (xs.numpy() - target) / target.size
        rollout_vjp(
            self.model, wp.array(tau), DT, xs, vs, wp.array(adj.astype(np.float32)), wp.zeros_like(vs)
        )

    def latency(self) -> dict[str, float]:
        """Microseconds per single-state (B = 1) forward and inverse evaluation: the plain
        methods and the pre-recorded launches (``StructuredModel.recorded``), reading the weights at
        each call and, as a controller's frozen copy does, with ``constant_weights``."""
        from warp_kernels.structured import StructuredModel

        wp = self.wp
        n = self.model.n_dof
        q0, qd0, _ = _states(n, 1, 1)
        q, qd, tau = wp.array(q0), wp.array(qd0), wp.zeros((1, 1, n), dtype=wp.float32)
        rec_f, rec_i = self.model.recorded("forward", 1), self.model.recorded("inverse", 1)
        frozen = StructuredModel(self.model.spec, self.params, "lagrangian", constant_weights=True)
        const_f, const_i = frozen.recorded("forward", 1), frozen.recorded("inverse", 1)
        out = {}
        for label, fn in (
            ("forward_us", lambda: self.model.forward(q, qd, tau)),
            ("inverse_us", lambda: self.model.inverse(q, qd, tau)),
            ("forward_recorded_us", rec_f.run),
            ("inverse_recorded_us", rec_i.run),
            ("forward_recorded_constant_us", const_f.run),
            ("inverse_recorded_constant_us", const_i.run),
        ):
            fn()
            reps = 500
            t0 = time.perf_counter()
            for _ in range(reps):
                fn()
            out[label] = (time.perf_counter() - t0) / reps * 1e6
        return out


class NumpyImpl(Impl):
    name = "numpy"

    def setup(self, n, width):
        def sp(x):
            return np.logaddexp(x, 0.0).astype(np.float32)

        def sig(x):
            return (1.0 / (1.0 + np.exp(-x))).astype(np.float32)

        def solve(a, b):
            return np.linalg.solve(a, b[..., None])[..., 0]

        self.deriv = _make_deriv(
            np, lambda s, *a: np.einsum(s, *a, optimize=True), sp, sig, solve, n, np.asarray
        )
        self.p = _weights(n, width)

    def rollout(self, q0, qd0, tau):
        return _rk4_rollout(self.deriv, self.p, q0, qd0, tau, np.stack)


class TorchImpl(Impl):
    def __init__(self, compiled: bool, cores: int = 1) -> None:
        import torch

        torch.set_num_threads(cores)
        self.torch, self.compiled = torch, compiled
        self.name = "torch-compile" if compiled else "torch-eager"

    def setup(self, n, width):
        torch = self.torch

        def solve(a, b):
            return torch.linalg.solve(a, b)

        self.deriv = _make_deriv(
            torch,
            torch.einsum,
            torch.nn.functional.softplus,
            torch.sigmoid,
            solve,
            n,
            lambda a: torch.as_tensor(a),
        )
        self.p = {k: torch.as_tensor(v) for k, v in _weights(n, width).items()}
        step = self._step
        self.step = torch.compile(step, dynamic=False) if self.compiled else step

    def _step(self, p, q, qd, u):
        return _rk4_step(self.deriv, p, q, qd, u)

    def _roll(self, p, q, qd, tau):
        qs = [q]
        for t in range(tau.shape[2]):
            q, qd = self.step(p, q, qd, tau[:, :, t])
            qs.append(q)
        return self.torch.stack(qs, 2)

    def rollout(self, q0, qd0, tau):
        torch = self.torch
        with torch.no_grad():
            return self._roll(self.p, torch.as_tensor(q0), torch.as_tensor(qd0), torch.as_tensor(tau)).numpy()

    def train_step(self, q0, qd0, tau, target):
        torch = self.torch
        p = {k: v.clone().requires_grad_(True) for k, v in self.p.items()}
        xs = self._roll(p, torch.as_tensor(q0), torch.as_tensor(qd0), torch.as_tensor(tau))
        loss = ((xs - torch.as_tensor(target)) ** 2).mean()
        loss.backward()


class JaxImpl(Impl):
    name = "jax"

    def __init__(self, cores: int = 1) -> None:
        if cores == 1:
            os.environ.setdefault(
                "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
            )
        import jax
        import jax.numpy as jnp

        self.jax, self.jnp = jax, jnp

    def setup(self, n, width):
        jax, jnp = self.jax, self.jnp

        def solve(a, b):
            return jnp.linalg.solve(a, b[..., None])[..., 0]

        deriv = _make_deriv(jnp, jnp.einsum, jax.nn.softplus, jax.nn.sigmoid, solve, n, jnp.asarray)

        def roll(p, q, qd, tau):
            def body(carry, u):
                q, qd = _rk4_step(deriv, p, carry[0], carry[1], u)
                return (q, qd), q

            _, qs = jax.lax.scan(body, (q, qd), jnp.moveaxis(tau, 2, 0))
            return jnp.concatenate([q[:, :, None], jnp.moveaxis(qs, 0, 2)], 2)

        def loss(p, q, qd, tau, target):
            return jnp.mean((roll(p, q, qd, tau) - target) ** 2)

        self.roll = jax.jit(roll)
        self.grad = jax.jit(jax.grad(loss))
        self.p = {k: jnp.asarray(v) for k, v in _weights(n, width).items()}

    def rollout(self, q0, qd0, tau):
        return np.asarray(self.roll(self.p, q0, qd0, tau).block_until_ready())

    def train_step(self, q0, qd0, tau, target):
        self.jax.block_until_ready(self.grad(self.p, q0, qd0, tau, target))


# ----------------------------------------------------------------------------- driver
def _make_impls(names: list[str], notes: list[str], cores: int = 1) -> list[Impl]:
    impls: list[Impl] = []
    for name in names:  # a peer that does not import is an error (drop it with --impls), not a skip
        if name == "warp":
            impls.append(WarpImpl(cores))
        elif name == "numpy":
            impls.append(NumpyImpl())
        elif name in ("torch-eager", "torch-compile"):
            impls.append(TorchImpl(compiled=name == "torch-compile", cores=cores))
        elif name == "jax":
            impls.append(JaxImpl(cores))
        else:
            raise ValueError(f"unknown implementation {name!r}; known: {', '.join(_PACKAGES)}")
    return impls


def _steps(batch: int) -> int:
    """Steps per timed rollout: T = 100 up to S*B = 1024, then S*B*T = 102,400 state-steps (T = 25 at
    4096, 6 at 16384). The same work per sample at every large batch: on a VM whose load comes in
    bursts, the best of a few short samples is faster than the best of as many long ones (measured:
    the best of 20 rollouts of 0.7 s at S*B = 1024 beat the best of 5 of 3.9 s at 4096 by 34 %, while
    their medians agreed to 5 %), which made the larger batches look slower than they are."""
    return 100 if batch <= 1024 else max(1, 102_400 // batch)


def _time(fns: list[Callable[[], Any]], min_s: float = 0.5, max_rounds: int = 5) -> list[float]:
    """Best wall time of each fn over up to max_rounds rounds (at least one, more while a round
    took under min_s), after a warm-up call of each (compiles). Each round calls every fn once, so
    a slow phase of this shared VM (measured: the same launch 1.5-2x slower for minutes) hits
    every implementation alike; the best round of each is its least disturbed one."""
    for fn in fns:
        fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(max_rounds):
        for fn, ts in zip(fns, times, strict=True):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        if min(sum(ts) for ts in times) >= min_s:
            break
    return [min(ts) for ts in times]


def run(quick: bool, names: list[str], cores: int) -> dict[str, Any]:
    _pin(cores)
    notes: list[str] = []
    impls = _make_impls(names, notes, cores)
    shapes = [(2, 64)] if quick else [(2, 64), (2, 128), (4, 64), (4, 128)]
    batches = [1024, 4096, 16384] if quick else [1, 64, 1024, 4096, 16384]
    rows, train, latency = [], [], {}
    gemm = 0.0  # the best GEMM rate of the run, measured again before each batch's timing (VM load)
    for n, width in shapes:
        for impl in impls:
            impl.setup(n, width)
        ref_impl = impls[0]
        q0, qd0, tau = _states(n, 8, 50)
        want = ref_impl.rollout(q0, qd0, tau)
        for impl in impls[1:]:
            got = impl.rollout(q0, qd0, tau)
            err = float(np.abs(got - want).max() / max(1.0, np.abs(want).max()))
            if err > AGREE_RTOL:
                raise SystemExit(
                    f"{impl.name} disagrees with {ref_impl.name}: {err:.2e} (n={n}, width={width})"
                )
        for batch in batches:
            steps = _steps(batch)
            q0, qd0, tau = _states(n, batch, steps)
            gemm = max(gemm, gemm_gflops(cores))
            fns = [lambda impl=impl, a=(q0, qd0, tau): impl.rollout(*a) for impl in impls]
            for impl, sec in zip(impls, _time(fns, max_rounds=3), strict=True):
                row = {
                    "impl": impl.name,
                    "n": n,
                    "width": width,
                    "batch": batch,
                    "steps": steps,
                    "cores": cores,
                }
                row["state_steps_per_s"] = batch * steps / sec
                rows.append(row)
                print(json.dumps(row), flush=True)
        if (n, width) == (2, 64):
            q0, qd0, tau = _states(n, 1024, 10, seed=3)
            target = q0[:, :, None, :] + 0.0 * np.zeros((1, 1, 11, 1), np.float32)
            trainable = [impl for impl in impls if not isinstance(impl, NumpyImpl)]
            fns = [lambda impl=impl, a=(q0, qd0, tau, target): impl.train_step(*a) for impl in trainable]
            for impl, sec in zip(trainable, _time(fns, max_rounds=3), strict=True):
                train.append(
                    {"impl": impl.name, "batch": 1024, "steps": 10, "cores": cores, "seconds_per_step": sec}
                )
                print(json.dumps(train[-1]), flush=True)
            for impl in impls:
                if isinstance(impl, WarpImpl):
                    latency = impl.latency()
    for row in rows:
        if row["impl"] == "warp":
            flops = dense_flops_per_state_step(row["n"], row["width"]) * row["state_steps_per_s"]
            row["bound_fraction"] = flops / 1e9 / gemm
    bound = {"gemm_gflops": gemm, "cores": cores, "gemm": "torch.mm float32 1024 x 1024, best of the run"}
    return {"rows": rows, "train": train, "latency": latency, "notes": notes, "bound": [bound]}


def _table(result: dict[str, Any]) -> str:
    lines = [
        f"{'impl':14s} {'n':>2s} {'width':>5s} {'batch':>6s} {'cores':>5s} "
        f"{'state-steps/s':>14s} {'warp/best':>9s} {'of bound':>8s}"
    ]
    for b in result.get("bound", []):
        lines.insert(0, f"float32 GEMM ({b['gemm']}), {b['cores']} core(s): {b['gemm_gflops']:.1f} GFLOP/s")
    groups: dict[tuple, list[dict]] = {}
    for r in result["rows"]:
        groups.setdefault((r["n"], r["width"], r["batch"], r["cores"]), []).append(r)
    for key, group in groups.items():
        warp = [r["state_steps_per_s"] for r in group if r["impl"] == "warp"]
        peers = [r["state_steps_per_s"] for r in group if r["impl"] != "warp"]
        ratio = f"{warp[0] / max(peers):9.2f}" if warp and peers else " " * 9
        for r in group:
            lines.append(
                f"{r['impl']:14s} {key[0]:2d} {key[1]:5d} {key[2]:6d} {key[3]:5d} "
                f"{r['state_steps_per_s']:14.0f} "
                + (ratio if r["impl"] == "warp" else "")
                + (f" {r['bound_fraction']:7.1%}" if "bound_fraction" in r else "")
            )
    for t in result["train"]:
        lines.append(
            f"train {t['impl']:14s} batch {t['batch']} T={t['steps']}: "
            f"{t['seconds_per_step'] * 1e3:.1f} ms/step"
        )
    for k, v in result.get("latency", {}).items():
        lines.append(f"warp single-state {k}: {v:.1f}")
    lines += result.get("notes", [])
    return "\n".join(lines)


# the distributions each implementation's timings depend on (checked against constraints.txt)
_PACKAGES = {
    "warp": ("warp-lang", "numpy"),
    "numpy": ("numpy",),
    "torch-eager": ("torch",),
    "torch-compile": ("torch",),
    "jax": ("jax", "jaxlib"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="output JSON path")
    parser.add_argument("--quick", action="store_true", help="n=2, width 64, S*B 1024-16384, one core")
    parser.add_argument(
        "--no-compile", action="store_true", help="skip torch.compile (its cold compile is slow)"
    )
    parser.add_argument("--impls", default="warp,numpy,torch-eager,torch-compile,jax")
    parser.add_argument(
        "--cores", default=None, help="comma list of core counts (default 1, or 1,2 without --quick)"
    )
    parser.add_argument(
        "--any-versions", action="store_true", help="time peers that are not at their constraints.txt pins"
    )
    args = parser.parse_args(argv)
    names = [s for s in args.impls.split(",") if s and not (args.no_compile and s == "torch-compile")]
    if names[0] != "warp":
        names = ["warp"] + [s for s in names if s != "warp"]
    packages = sorted({p for impl in names for p in _PACKAGES.get(impl, ())})
    if args.any_versions:
        versions = {p: installed_version(p) for p in packages}
    else:
        versions = require_constrained(packages)
    cores = [int(c) for c in (args.cores or ("1" if args.quick else "1,2")).split(",")]
    if len(cores) == 1:
        result = run(args.quick, names, cores=cores[0])
    else:  # one fresh process per core count: affinity and framework thread pools are per process
        result = {"rows": [], "train": [], "latency": {}, "notes": [], "bound": []}
        for c in cores:
            part_path = f"{args.json}.cores{c}"
            cmd = [sys.executable, "-m", "benchmarks.rollout", "--json", part_path, "--cores", str(c)]
            cmd += ["--impls", ",".join(names)] + (["--quick"] if args.quick else [])
            subprocess.run(cmd, check=True)
            with open(part_path) as fh:
                part = json.load(fh)
            os.remove(part_path)
            for key in ("rows", "train", "notes", "bound"):
                result[key] += part[key]
            result["latency"] = result["latency"] or part["latency"]
    result["environment"] = {"cpu": cpu_model(), "versions": versions}
    with open(args.json, "w") as fh:
        json.dump(result, fh, indent=1)
    print(f"CPU: {cpu_model()}; " + ", ".join(f"{k} {v}" for k, v in versions.items()))
    print(_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
