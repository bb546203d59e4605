"""Fixed-step rollouts of a ``StructuredModel`` (RK4, explicit and symplectic Euler) and their VJP.

``rollout`` integrates T steps of ``dt`` seconds with zero-order-hold torque ``tau [S, B, T, n]``,
each step split into ``substeps`` equal sub-steps, and writes the trajectory
``(x [S, B, T+1, n], v [S, B, T+1, n])`` — (q, qd) for DeLaN, (q, p) for HNN. One launch per RK4
stage (network layers, dynamics, axpy): no state is carried across an in-kernel loop.

``rollout_closed_loop`` is the same integrator with the torque chosen by a controller from the state at
the start of each step (sample-and-hold, like a digital controller), for testing controllers against
a learned model; forward only.

``rollout_vjp`` back-propagates adjoints of the whole trajectory to the initial state, the torques
and (accumulated into ``model.grads``) every weight. It recomputes each step's stages from the
stored trajectory (checkpointing at step boundaries) and runs the hand-written adjoint kernels in
reverse: reverse mode over the forward-mode Jacobians of the network, i.e. exact second derivatives.
After ``rollout(..., tape=True)`` it reuses the stage passes that rollout kept instead.

Speed on the CPU: the launches of one forward (sub)step are recorded once per model and shape
(``model.graph_cache``) and replayed directly (:class:`warp_kernels.replay.DirectReplay`: each
kernel's entry point on its argument block, packed once), which skips Warp's per-launch Python
argument packing (~0.3 us per kernel argument; ~150 us per RK4 step otherwise) and the cost of
Warp's own graph replay; any thread may record its own. The adjoint steps (which also clear
buffers) are captured into Warp graphs instead, from the main thread only, because Warp's CPU
capture is process-wide. ``prepare_rollout`` builds a model's step ahead of its first rollout.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import warp as wp

from warp_kernels import kernels as K
from warp_kernels.buffers import check_array
from warp_kernels.errors import KernelShapeError
from warp_kernels.replay import capture_graph
from warp_kernels.structured import StructuredModel

METHODS = ("rk4", "euler", "symplectic_euler")
TAPE_MAX_BYTES = 2 << 30  # largest network-pass tape rollout(tape=True) keeps (bytes)
GRAPH_CACHE_SIZE = 8  # cached integrators of one kind kept per model (distinct B, T, method, dt, ...)


@dataclass
class _Stage:
    x: wp.array
    v: wp.array
    kx: wp.array
    kv: wp.array


def _check(
    model: StructuredModel, x0: wp.array, v0: wp.array, tau: wp.array, substeps: int, method: str
) -> int:
    if method not in METHODS:
        raise KernelShapeError(f"method must be one of {METHODS}, got {method!r}")
    if substeps < 1:
        raise KernelShapeError(f"substeps must be >= 1, got {substeps}")
    b = model.check_state("x0", x0)
    model.check_state("v0", v0, b)
    if not isinstance(tau, wp.array) or tau.ndim != 4:
        raise KernelShapeError(f"tau must be a wp.array [S, B, T, n], got {getattr(tau, 'shape', tau)}")
    check_array("tau", tau, (model.n_seeds, b, tau.shape[2], model.n_dof), model.scalar)
    if tau.shape[2] < 1:
        raise KernelShapeError("tau must hold at least one step (T >= 1)")
    return b


class _Stepper:
    """Scratch states for one (sub)step of a method; forward and adjoint of a single sub-step.

    Stage i's network pass is kept in the model's workspace slot ``slot0 + i`` (a tape of several
    steps gives each its own slots)."""

    def __init__(self, model: StructuredModel, b: int, method: str, slot0: int = 0) -> None:
        self.m, self.method, self.slot0 = model, method, slot0
        s, n = model.n_seeds, model.n_dof

        def z() -> wp.array:
            return wp.zeros((s, b, n), dtype=model.scalar, device=model.device)

        self.z = z
        self.dim = K.elementwise_dim(s, b)
        self.stages = [_Stage(z(), z(), z(), z()) for _ in range(4)]
        self.adj_kx, self.adj_kv = [z() for _ in range(4)], [z() for _ in range(4)]
        self.adj_sx, self.adj_sv = z(), z()

    def _copy(self, x: wp.array, out: wp.array) -> None:
        self.m._launch("copy_kernel", self.dim, [x, out])  # a launch: recordable for direct replay

    def _axpy(self, x: wp.array, k: wp.array, h: float, out: wp.array) -> None:
        self.m._launch("axpy_kernel", self.dim, [x, k, h, out])

    def _axpy_pair(
        self, x: wp.array, kx: wp.array, v: wp.array, kv: wp.array, h: float, *out: wp.array
    ) -> None:
        self.m._launch("axpy_pair_kernel", self.dim, [x, kx, v, kv, h, *out])

    def _acc(self, x: wp.array, h: float, y: wp.array) -> None:
        self.m._launch("accumulate_kernel", self.dim, [x, h, y])

    def step(
        self,
        x: wp.array,
        v: wp.array,
        u: wp.array,
        h: float,
        x_out: wp.array,
        v_out: wp.array,
        keep: bool = True,
    ) -> None:
        """One sub-step from (x, v) with torque u; stage states are kept for ``step_vjp``.

        keep=False (a forward-only rollout) runs every stage's network in workspace slot 0, which
        keeps the working set in cache; ``step_vjp`` then needs a fresh ``step`` first."""
        m, st = self.m, self.stages
        sl = tuple(self.slot0 + i for i in range(4)) if keep else (0, 0, 0, 0)
        if self.method == "rk4":
            self._copy(x, st[0].x)
            self._copy(v, st[0].v)
            for i, c in enumerate((0.5 * h, 0.5 * h, h)):
                m.deriv(st[i].x, st[i].v, u, st[i].kx, st[i].kv, slot=sl[i], keep=keep)
                self._axpy_pair(x, st[i].kx, v, st[i].kv, c, st[i + 1].x, st[i + 1].v)
            m.deriv(st[3].x, st[3].v, u, st[3].kx, st[3].kv, slot=sl[3], keep=keep)
            args = [x, *(g.kx for g in st), v, *(g.kv for g in st), h, x_out, v_out]
            m._launch("rk4_combine_pair_kernel", self.dim, args)
        elif self.method == "euler":
            self._copy(x, st[0].x)
            self._copy(v, st[0].v)
            m.deriv(x, v, u, st[0].kx, st[0].kv, slot=sl[0], keep=keep)
            self._axpy_pair(x, st[0].kx, v, st[0].kv, h, x_out, v_out)
        else:  # symplectic Euler: v first, then x with the new v
            self._copy(x, st[0].x)
            self._copy(v, st[0].v)
            m.deriv(x, v, u, st[0].kx, st[0].kv, slot=sl[0], keep=keep)
            self._axpy(v, st[0].kv, h, st[1].v)
            self._copy(x, st[1].x)
            m.deriv(x, st[1].v, u, st[1].kx, st[1].kv, slot=sl[1], keep=keep)
            self._axpy(x, st[1].kx, h, x_out)
            self._copy(st[1].v, v_out)

    def step_vjp(self, u: wp.array, h: float, adj_x: wp.array, adj_v: wp.array, adj_u: wp.array) -> None:
        """Adjoint of the last ``step``: (adj_x, adj_v) hold the adjoint of its output on entry and
        of its input on exit (updated in place); adj_u += the torque adjoint; grads accumulate.
        Stage i's network pass is reused from workspace slot slot0 + i (left there by ``step``)."""
        m, st, o = self.m, self.stages, self.slot0
        if self.method == "rk4":
            args = [adj_x, adj_v, h, *self.adj_kx, *self.adj_kv]
            wp.launch(m._k("rk4_stage_adjoints_kernel"), dim=self.dim, inputs=args, device=m.device)
            for i in (3, 2, 1, 0):
                if i == 0:
                    sx, sv = adj_x, adj_v  # stage 0 is the input itself
                else:
                    sx, sv = self.adj_sx, self.adj_sv
                    sx.zero_()
                    sv.zero_()
                m.deriv_vjp(
                    st[i].x, st[i].v, u, st[i].kv, self.adj_kx[i], self.adj_kv[i], sx, sv, adj_u, o + i, True
                )
                if i > 0:
                    c = h if i == 3 else 0.5 * h
                    args = [sx, sv, c, adj_x, adj_v, self.adj_kx[i - 1], self.adj_kv[i - 1]]
                    wp.launch(m._k("rk4_stage_back_kernel"), dim=self.dim, inputs=args, device=m.device)
        elif self.method == "euler":
            self.adj_kx[0].zero_()
            self.adj_kv[0].zero_()
            self._acc(adj_x, h, self.adj_kx[0])
            self._acc(adj_v, h, self.adj_kv[0])
            m.deriv_vjp(
                st[0].x, st[0].v, u, st[0].kv, self.adj_kx[0], self.adj_kv[0], adj_x, adj_v, adj_u, o, True
            )
        else:
            # x' = x + h fx(x, v1), v1 = v + h fv(x, v): adjoint of v1 first.
            adj_v1 = self.adj_sv
            wp.copy(adj_v1, adj_v)
            self.adj_kx[1].zero_()
            self._acc(adj_x, h, self.adj_kx[1])
            args = [st[1].x, st[1].v, u, st[1].kv, self.adj_kx[1], None, adj_x, adj_v1, adj_u, o + 1]
            m.deriv_vjp(*args, True)
            self.adj_kv[0].zero_()
            self._acc(adj_v1, h, self.adj_kv[0])
            wp.copy(adj_v, adj_v1)
            m.deriv_vjp(st[0].x, st[0].v, u, st[0].kv, None, self.adj_kv[0], adj_x, adj_v, adj_u, o, True)


def rollout(
    model: StructuredModel,
    x0: wp.array,
    v0: wp.array,
    tau: wp.array,
    dt: float,
    substeps: int = 1,
    method: str = "rk4",
    tape: bool = False,
) -> tuple[wp.array, wp.array]:
    """Integrate T = tau.shape[2] steps; returns (x, v), each [S, B, T+1, n] (index 0 = x0, v0).

    tape=True also keeps every stage's network pass (and its stage states) in the model, so that a
    following ``rollout_vjp`` of this trajectory skips recomputing them: the usual
    memory-for-compute trade of reverse mode (about 4.8 MB per RK4 stage for B = 1024, n = 2,
    width 64). Past ``TAPE_MAX_BYTES`` it falls back to the recomputing VJP. The latest taped
    rollout of a model is the one kept."""
    b = _check(model, x0, v0, tau, substeps, method)
    t_steps = tau.shape[2]
    key = (b, t_steps, method, dt, substeps)
    if tape and _TapedRollout.fits(model, b, t_steps * substeps):
        return _cached(model, ("taped", *key), lambda: _TapedRollout(model, *key)).forward(x0, v0, tau)
    return _cached(model, ("steps", *key), lambda: _StepGraph(model, *key)).run(x0, v0, tau)


def prepare_rollout(
    model: StructuredModel, n_states: int, steps: int, dt: float, substeps: int = 1, method: str = "rk4"
) -> None:
    """Build (on the CPU: record) now the step that ``rollout`` of B = n_states states and T = steps
    uses, so that the first rollout does not pay for it (any thread may build or replay it; one model
    per thread)."""
    if method not in METHODS:
        raise KernelShapeError(f"method must be one of {METHODS}, got {method!r}")
    key = (n_states, steps, method, dt, substeps)
    _cached(model, ("steps", *key), lambda: _StepGraph(model, *key))


def _cached(model: StructuredModel, key: tuple[Any, ...], make: Callable[[], Any]) -> Any:
    """``model.graph_cache[key]``, made on a miss; at most GRAPH_CACHE_SIZE entries of key[0]'s
    kind are kept (the oldest dropped first: dicts keep insertion order)."""
    cache = model.graph_cache
    if key not in cache:
        older = [k for k in cache if k[0] == key[0]]
        for k in older[: max(0, len(older) - GRAPH_CACHE_SIZE + 1)]:
            del cache[k]
        cache[key] = make()
    return cache[key]


class _StepGraph:
    """One trajectory step on fixed buffers with the step index t held on the device: it reads its
    torque from tau[:, :, t], runs the sub-steps in place on (x, v), stores xs[:, :, t + 1] and
    increments t. On the CPU its launches are recorded once and replayed directly
    (:class:`warp_kernels.replay.DirectReplay`, from any thread), so a rollout is T replays, each
    calling every kernel natively (~10-20 launches of an RK4 step without Warp's Python argument
    packing, ~0.3 us per kernel argument, or its graph replay's). One per (model, B, T, method, dt,
    substeps) in ``model.graph_cache`` (at most GRAPH_CACHE_SIZE), so a model is not thread-safe."""

    def __init__(self, model: StructuredModel, b: int, t_steps: int, method: str, dt: float, substeps: int):
        s, n = model.n_seeds, model.n_dof

        def z(*shape: int) -> wp.array:
            return wp.zeros((s, b, *shape, n), dtype=model.scalar, device=model.device)

        self.stepper, self.h = _Stepper(model, b, method), dt / substeps
        self.substeps, self.t_steps = substeps, t_steps
        self.x, self.v, self.u, self.tau = z(), z(), z(), z(t_steps)
        self.xs, self.vs = z(t_steps + 1), z(t_steps + 1)
        self.t = wp.zeros(1, dtype=wp.int32, device=model.device)
        self.replay = _direct(model, self._step)

    def _step(self) -> None:
        st, m = self.stepper, self.stepper.m
        m._launch("load_step_kernel", st.dim, [self.tau, self.t, self.u])
        for _ in range(self.substeps):
            st.step(self.x, self.v, self.u, self.h, self.x, self.v, keep=False)
        m._launch("store_step_kernel", st.dim, [self.x, self.v, self.t, self.xs, self.vs])
        m._launch("count_step_kernel", (1,), [self.t])

    def run(self, x0: wp.array, v0: wp.array, tau: wp.array) -> tuple[wp.array, wp.array]:
        """The trajectory (new arrays) from (x0, v0) under tau [S, B, T, n]."""
        wp.copy(self.tau, tau)
        for buf, arr, traj in ((self.x, x0, self.xs), (self.v, v0, self.vs)):
            wp.copy(buf, arr)
            wp.copy(traj[:, :, 0], arr)
        self.t.zero_()
        for _ in range(self.t_steps):
            self.replay()
        return wp.clone(self.xs), wp.clone(self.vs)


def _trajectory(model: StructuredModel, x0: wp.array, v0: wp.array, steps: int) -> tuple[wp.array, wp.array]:
    """Trajectory buffers ``xs, vs [S, B, steps + 1, n]`` with step 0 = (x0, v0)."""
    shape = (model.n_seeds, x0.shape[1], steps + 1, model.n_dof)
    xs = wp.zeros(shape, dtype=model.scalar, device=model.device)
    vs = wp.zeros(shape, dtype=model.scalar, device=model.device)
    wp.copy(xs[:, :, 0], x0)
    wp.copy(vs[:, :, 0], v0)
    return xs, vs


def _direct(model: StructuredModel, fn: Callable[[], None]) -> Callable[[], Any]:
    """``fn`` (launches only) as a direct replay on the CPU (run once first: it allocates and fills
    what its launches need, e.g. constant weights' transposes), else ``fn`` itself."""
    if not model.device.is_cpu:
        return fn
    fn()
    return model._recorder.record(fn).run


def _may_capture(model: StructuredModel) -> bool:
    """Capture graphs on the CPU, from the main thread only: Warp's CPU capture is process-wide,
    so Warp work that another thread issued during a capture would be recorded, not run."""
    return model.device.is_cpu and threading.current_thread() is threading.main_thread()


class _SubStep:
    """A forward-only sub-step of h seconds in place on the state (x, v) with torque u, all fixed
    [S, B, n] buffers. On the CPU its launches are recorded once and replayed directly (see
    _StepGraph): a replay skips Warp's Python argument packing (~0.3 us per kernel argument per
    launch, ~150 us per RK4 step). One per (model, B, method, h), kept in ``model.graph_cache`` (so
    a model is not thread-safe)."""

    def __init__(self, stepper: _Stepper, h: float) -> None:
        self.stepper, self.h = stepper, h
        self.x, self.v, self.u = stepper.z(), stepper.z(), stepper.z()
        self.replay = _direct(stepper.m, self._step)

    def load(self, x: wp.array, v: wp.array) -> None:
        wp.copy(self.x, x)
        wp.copy(self.v, v)

    def _step(self) -> None:
        self.stepper.step(self.x, self.v, self.u, self.h, self.x, self.v, keep=False)

    def __call__(self) -> None:
        self.replay()


def _advance(sub: _SubStep, xs: wp.array, vs: wp.array, t: int, u: wp.array, substeps: int) -> None:
    """Trajectory step t -> t + 1 (``xs, vs [S, B, T+1, n]``, step t already in ``sub``'s state) in
    ``substeps`` sub-steps with torque ``u`` held."""
    wp.copy(sub.u, u)
    for _ in range(substeps):
        sub()
    wp.copy(xs[:, :, t + 1], sub.x)
    wp.copy(vs[:, :, t + 1], sub.v)


Controller = Callable[[int, wp.array, wp.array, wp.array], None]


def rollout_closed_loop(
    model: StructuredModel,
    x0: wp.array,
    v0: wp.array,
    controller: Controller,
    steps: int,
    dt: float,
    substeps: int = 1,
    method: str = "rk4",
) -> tuple[wp.array, wp.array, wp.array]:
    """Integrate ``steps`` steps with torque from ``controller(t, x, v, u_out)``.

    At the start of step ``t`` the controller reads the state ``x, v [S, B, n]`` (copies of the
    trajectory's step t) and writes the torque into ``u_out [S, B, n]`` (a Warp kernel or
    ``u_out.assign(numpy)``); the torque is held over the step's ``substeps``. Returns
    ``(x, v)`` each ``[S, B, T+1, n]`` and the applied torques ``u [S, B, T, n]``. With a
    controller that replays a fixed torque sequence this is exactly :func:`rollout`.
    """
    if steps < 1:
        raise KernelShapeError(f"steps must be >= 1, got {steps}")
    b = model.check_state("x0", x0)
    model.check_state("v0", v0, b)
    s, n = model.n_seeds, model.n_dof
    us = wp.zeros((s, b, steps, n), dtype=model.scalar, device=model.device)
    _check(model, x0, v0, us, substeps, method)
    xs, vs = _trajectory(model, x0, v0, steps)
    h = dt / substeps
    sub = _cached(model, ("step", b, method, h), lambda: _SubStep(_Stepper(model, b, method), h))
    sub.load(x0, v0)
    x, v, u = sub.stepper.z(), sub.stepper.z(), sub.stepper.z()  # what the controller sees and writes
    for t in range(steps):
        wp.copy(x, xs[:, :, t])
        wp.copy(v, vs[:, :, t])
        controller(t, x, v, u)
        check_array("u_out", u, (s, b, n), model.scalar)
        wp.copy(us[:, :, t], u)
        _advance(sub, xs, vs, t, u, substeps)
    return xs, vs, us


def rollout_vjp(
    model: StructuredModel,
    tau: wp.array,
    dt: float,
    xs: wp.array,
    vs: wp.array,
    adj_xs: wp.array,
    adj_vs: wp.array,
    substeps: int = 1,
    method: str = "rk4",
) -> tuple[wp.array, wp.array, wp.array]:
    """VJP of ``rollout`` for trajectory adjoints adj_xs, adj_vs [S, B, T+1, n].

    Returns (adj_x0, adj_v0 [S, B, n], adj_tau [S, B, T, n]); weight gradients accumulate into
    ``model.grads``. xs, vs are the trajectory ``rollout`` returned for the same inputs."""
    if not isinstance(xs, wp.array) or xs.ndim != 4:
        raise KernelShapeError(f"xs must be a wp.array [S, B, T+1, n], got {getattr(xs, 'shape', xs)}")
    b = _check(model, xs[:, :, 0], vs[:, :, 0], tau, substeps, method)
    s, t_steps, n = model.n_seeds, tau.shape[2], model.n_dof
    for name, arr in (("xs", xs), ("vs", vs), ("adj_xs", adj_xs), ("adj_vs", adj_vs)):
        check_array(name, arr, (s, b, t_steps + 1, n), model.scalar)
    taped = model.graph_cache.get("tape")
    if taped is not None and taped.matches(xs, vs, dt, substeps, method):
        return taped.backward(adj_xs, adj_vs)
    key = ("adjoint", b, method, dt / substeps, substeps)
    adj = _cached(model, key, lambda: _AdjointStep(_Stepper(model, b, method), dt / substeps, substeps))
    adj_tau = wp.zeros((s, b, t_steps, n), dtype=model.scalar, device=model.device)
    wp.copy(adj.adj_x, adj_xs[:, :, t_steps])
    wp.copy(adj.adj_v, adj_vs[:, :, t_steps])
    for t in range(t_steps - 1, -1, -1):
        wp.copy(adj.x, xs[:, :, t])
        wp.copy(adj.v, vs[:, :, t])
        wp.copy(adj.u, tau[:, :, t])
        adj()
        wp.copy(adj_tau[:, :, t], adj.adj_u)
        adj.stepper._acc(adj_xs[:, :, t], 1.0, adj.adj_x)
        adj.stepper._acc(adj_vs[:, :, t], 1.0, adj.adj_v)
    return wp.clone(adj.adj_x), wp.clone(adj.adj_v), adj_tau


class _AdjointStep:
    """The adjoint of one trajectory step on fixed [S, B, n] buffers: from the step's start state
    (x, v) and torque u it recomputes the sub-steps' stages (checkpointing at step boundaries) and
    back-propagates (adj_x, adj_v) from the step's end to its start, in place; adj_u = the torque
    adjoint; the weight gradients accumulate. Captured into a Warp graph on the CPU and kept in
    ``model.graph_cache`` (see _SubStep)."""

    def __init__(self, stepper: _Stepper, h: float, substeps: int) -> None:
        self.stepper, self.h, self.substeps = stepper, h, substeps
        z = stepper.z
        self.x, self.v, self.u = z(), z(), z()
        self.adj_x, self.adj_v, self.adj_u = z(), z(), z()
        self.sub_x, self.sub_v = [z() for _ in range(substeps)], [z() for _ in range(substeps)]
        self.tmp_x, self.tmp_v = z(), z()
        self.graph = None
        if _may_capture(stepper.m):
            stepper.m.reserve(self.x.shape[1], slots=4)
            self.graph = capture_graph(stepper.m.device, self._step)

    def _step(self) -> None:
        st, h, u, sx, sv = self.stepper, self.h, self.u, self.sub_x, self.sub_v
        self.adj_u.zero_()
        wp.copy(sx[0], self.x)
        wp.copy(sv[0], self.v)
        for j in range(self.substeps - 1):
            st.step(sx[j], sv[j], u, h, sx[j + 1], sv[j + 1])
        for j in range(self.substeps - 1, -1, -1):
            st.step(sx[j], sv[j], u, h, self.tmp_x, self.tmp_v)  # refresh the stage states
            st.step_vjp(u, h, self.adj_x, self.adj_v, self.adj_u)

    def __call__(self) -> None:
        if self.graph is not None:
            wp.capture_launch(self.graph)
        else:
            self._step()


class _TapedRollout:
    """A rollout that keeps every stage's network pass (sub-step k's stages in workspace slots
    4 k .. 4 k + 3, its stage states in its own _Stepper) and the adjoint over those passes, on
    fixed buffers; on the CPU each is captured as one graph. Cached per (model, B, T, method, dt,
    substeps) in ``model.graph_cache`` (at most GRAPH_CACHE_SIZE); the trajectory of a model's
    latest taped forward is its tape."""

    def __init__(self, model: StructuredModel, b: int, t_steps: int, method: str, dt: float, substeps: int):
        s, n = model.n_seeds, model.n_dof

        def z(*shape: int) -> wp.array:
            return wp.zeros((s, b, *shape, n), dtype=model.scalar, device=model.device)

        self.model, self.key = model, (t_steps, method, dt, substeps)
        self.h, self.substeps, self.t_steps = dt / substeps, substeps, t_steps
        self.steppers = [_Stepper(model, b, method, slot0=4 * k) for k in range(t_steps * substeps)]
        self.x0, self.v0, self.tau, self.x, self.v = z(), z(), z(t_steps), z(), z()
        self.xs, self.vs, self.adj_xs, self.adj_vs = (z(t_steps + 1) for _ in range(4))
        self.adj_x, self.adj_v, self.adj_u, self.adj_tau = z(), z(), z(), z(t_steps)
        self.out: tuple[wp.array, wp.array] | None = None
        self.fwd_graph = self.bwd_graph = None
        model.reserve(b, slots=4 * len(self.steppers))
        if _may_capture(model):
            self.fwd_graph = capture_graph(model.device, self._forward)
            self.bwd_graph = capture_graph(model.device, self._backward)

    @staticmethod
    def fits(model: StructuredModel, b: int, sub_steps: int) -> bool:
        ws = model.workspace(b, 0)
        arrays = [ws.x, ws.jx, ws.adj_x, ws.adj_jx, ws.ld, ws.ch, ws.vec, ws.ld_blk, ws.ch_blk, ws.dyn_blk]
        for buf in ws.nets.values():
            arrays += [*buf.z, *buf.jz, *buf.h, *buf.jh, *buf.adj_z, *buf.adj_jz, buf.head, buf.jhead]
        return 4 * sub_steps * sum(a.capacity for a in arrays) <= TAPE_MAX_BYTES

    def _copy(self, x: wp.array, y: wp.array) -> None:
        m = self.model
        wp.launch(m._k("copy_kernel"), dim=self.steppers[0].dim, inputs=[x, y], device=m.device)

    def _forward(self) -> None:
        self._copy(self.x0, self.x)
        self._copy(self.v0, self.v)
        self._copy(self.x0, self.xs[:, :, 0])
        self._copy(self.v0, self.vs[:, :, 0])
        for t in range(self.t_steps):
            u = self.tau[:, :, t]
            for j in range(self.substeps):
                self.steppers[t * self.substeps + j].step(self.x, self.v, u, self.h, self.x, self.v)
            self._copy(self.x, self.xs[:, :, t + 1])
            self._copy(self.v, self.vs[:, :, t + 1])

    def _backward(self) -> None:
        st0 = self.steppers[0]
        self._copy(self.adj_xs[:, :, self.t_steps], self.adj_x)
        self._copy(self.adj_vs[:, :, self.t_steps], self.adj_v)
        for t in range(self.t_steps - 1, -1, -1):
            u = self.tau[:, :, t]
            self.adj_u.zero_()
            for j in range(self.substeps - 1, -1, -1):
                self.steppers[t * self.substeps + j].step_vjp(u, self.h, self.adj_x, self.adj_v, self.adj_u)
            self._copy(self.adj_u, self.adj_tau[:, :, t])
            st0._acc(self.adj_xs[:, :, t], 1.0, self.adj_x)
            st0._acc(self.adj_vs[:, :, t], 1.0, self.adj_v)

    def forward(self, x0: wp.array, v0: wp.array, tau: wp.array) -> tuple[wp.array, wp.array]:
        """The trajectory (new arrays); this rollout becomes the model's tape."""
        wp.copy(self.x0, x0)
        wp.copy(self.v0, v0)
        wp.copy(self.tau, tau)
        if self.fwd_graph is not None:
            wp.capture_launch(self.fwd_graph)
        else:
            self._forward()
        self.out = (wp.clone(self.xs), wp.clone(self.vs))
        self.model.graph_cache["tape"] = self
        return self.out

    def matches(self, xs: wp.array, vs: wp.array, dt: float, substeps: int, method: str) -> bool:
        """Whether (xs, vs) is the trajectory of this tape's latest forward with these settings."""
        same = self.out is not None and self.out[0] is xs and self.out[1] is vs
        return same and self.key == (self.t_steps, method, dt, substeps)

    def backward(self, adj_xs: wp.array, adj_vs: wp.array) -> tuple[wp.array, wp.array, wp.array]:
        wp.copy(self.adj_xs, adj_xs)
        wp.copy(self.adj_vs, adj_vs)
        if self.bwd_graph is not None:
            wp.capture_launch(self.bwd_graph)
        else:
            self._backward()
        return wp.clone(self.adj_x), wp.clone(self.adj_v), wp.clone(self.adj_tau)
