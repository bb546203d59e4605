"""Launchers of the float64 kinematic-tree kernels (:mod:`warp_kernels.tree_dynamics`) on the CPU:
:class:`TreeDynamics` (batched launches, parameters an argument of each call) and, from
:meth:`TreeDynamics.single_state`, :class:`SingleStateTree` (fixed B = 1 buffers whose launches are
recorded once and replayed directly, :mod:`warp_kernels.replay`, on any thread, without Python
argument packing)."""

from __future__ import annotations

import ctypes
import math
from collections.abc import Callable, Sequence

import numpy as np
import warp as wp

from warp_kernels.errors import KernelShapeError
from warp_kernels.replay import DirectReplay, LaunchRecorder
from warp_kernels.tree_dynamics import (
    PARAMS_PER_BODY,
    VEC_ROWS,
    TreeArrays,
    TreeWork,
    tree_energy_kernel,
    tree_forward_dynamics_kernel,
    tree_inverse_dynamics_kernel,
    tree_regressor_kernel,
    tree_rk4_step_kernel,
    tree_terms_kernel,
)


def _f64(x, shape: Sequence[int] | None = None, dtype=wp.float64) -> wp.array:
    a = np.ascontiguousarray(x, dtype=np.float64)
    if shape is not None:
        a = a.reshape(shape)
    return wp.array(a, dtype=dtype, device="cpu")


class TreeDynamics:
    """Launcher of the tree kernels on the CPU for one tree (parameters are an argument of each call).

    Args (numpy, module docstring for the meaning): ``parent, dof, kind, body [nb]`` ints;
    ``rot_a, rot_b, rot_c [nb, 3, 3]``; ``t_p, t_c, ax_p, s_w, s_v [nb, 3]``; ``gravity [3]``.
    Every method takes float64 ``wp.array`` s: ``theta [M, P]`` (M = 1 or B), states ``[B, n]``, and
    writes its outputs; ``work`` is scratch from :meth:`new_work` (default: the launcher's own,
    cached per B, so a launcher is not thread-safe unless each thread passes its own).
    """

    def __init__(self, parent, dof, kind, body, rot_a, rot_b, rot_c, t_p, t_c, ax_p, s_w, s_v, gravity):
        nb = len(parent)
        tr = TreeArrays()
        for name, x in (("parent", parent), ("dof", dof), ("kind", kind), ("body", body)):
            setattr(tr, name, wp.array(np.asarray(x, dtype=np.int32), dtype=wp.int32, device="cpu"))
        for name, x in (("rot_a", rot_a), ("rot_b", rot_b), ("rot_c", rot_c)):
            setattr(tr, name, _f64(x, (nb, 3, 3), wp.mat33d))
        for name, x in (("t_p", t_p), ("t_c", t_c), ("ax_p", ax_p), ("s_w", s_w), ("s_v", s_v)):
            setattr(tr, name, _f64(x, (nb, 3), wp.vec3d))
        tr.gravity = wp.vec3d(*(float(g) for g in gravity))
        self.tree = tr
        self.n_bodies = nb
        self.n_dof = int(sum(int(d) >= 0 for d in dof))
        self.n_params = PARAMS_PER_BODY * nb + 2 * self.n_dof
        self._work: dict[int, TreeWork] = {}
        self._no_minv = wp.zeros((1, 1, 1), dtype=wp.float64, device="cpu")
        self._recorder = LaunchRecorder()

    def params(self, theta) -> wp.array:
        """``theta`` (numpy ``[P]`` or ``[M, P]``) as the ``[M, P]`` float64 array the methods take."""
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        if theta.ndim != 2 or theta.shape[1] != self.n_params:
            raise KernelShapeError(f"theta must have shape [M, {self.n_params}], got {list(theta.shape)}")
        return _f64(theta)

    def new_work(self, b: int) -> TreeWork:
        """Fresh scratch for B = b states."""
        ws = TreeWork()
        nb, n = self.n_bodies, self.n_dof
        ws.cm = wp.zeros((b, nb), dtype=wp.float64, device="cpu")
        ws.unit = wp.zeros((b, PARAMS_PER_BODY), dtype=wp.float64, device="cpu")
        ws.ch = wp.zeros((b, nb), dtype=wp.vec3d, device="cpu")
        for name in ("R", "Rw", "cI"):
            setattr(ws, name, wp.zeros((b, nb), dtype=wp.mat33d, device="cpu"))
        for name in ("r", "pw", "w", "v", "al", "a", "fn", "ff"):
            setattr(ws, name, wp.zeros((b, nb), dtype=wp.vec3d, device="cpu"))
        ws.H = wp.zeros((b, n, n), dtype=wp.float64, device="cpu")
        ws.vec = wp.zeros((b, VEC_ROWS, n), dtype=wp.float64, device="cpu")
        return ws

    def _ws(self, b: int, work: TreeWork | None) -> TreeWork:
        if work is not None:
            return work
        if b not in self._work:
            self._work[b] = self.new_work(b)
        return self._work[b]

    def _check(self, theta: wp.array | None, *states: wp.array) -> int:
        b = states[0].shape[0]
        for a in states:
            if a.dtype != wp.float64 or a.ndim != 2 or tuple(a.shape) != (b, self.n_dof):
                raise KernelShapeError(f"state arrays must be float64 [B, {self.n_dof}], got {a.shape}")
        if theta is not None and (
            theta.ndim != 2 or theta.shape[0] not in (1, b) or theta.shape[1] != self.n_params
        ):
            raise KernelShapeError(f"theta must be [1 or B={b}, {self.n_params}], got {theta.shape}")
        return b

    def _launch(self, kernel, b: int, inputs: list, outputs: list) -> None:
        self._recorder.launch(kernel, b, inputs, "cpu", outputs)

    def record(self, fn: Callable[[], None]) -> DirectReplay:
        """The launches ``fn`` issues through this launcher, recorded (not run) for direct replay
        (:class:`warp_kernels.replay.DirectReplay`; ``fn`` must only launch)."""
        return self._recorder.record(fn)

    def inverse(self, theta, q, qd, qdd, tau_out, work=None) -> None:
        """``tau_out [B, n]`` <- inverse dynamics at ``q, qd, qdd``."""
        b = self._check(theta, q, qd, qdd, tau_out)
        ws = self._ws(b, work)
        self._launch(tree_inverse_dynamics_kernel, b, [self.tree, theta, q, qd, qdd, ws], [tau_out])

    def forward(self, theta, q, qd, tau, qdd_out, minv_out=None, work=None) -> None:
        """``qdd_out [B, n]`` <- forward dynamics at ``q, qd, tau``; ``minv_out [B, n, n]`` <- H^-1
        if given."""
        b = self._check(theta, q, qd, tau, qdd_out)
        want = minv_out is not None
        if want and tuple(minv_out.shape) != (b, self.n_dof, self.n_dof):
            raise KernelShapeError(f"minv_out must be [B, n, n], got {minv_out.shape}")
        ws = self._ws(b, work)
        outputs = [qdd_out, minv_out if want else self._no_minv]
        self._launch(tree_forward_dynamics_kernel, b, [self.tree, theta, q, qd, tau, int(want), ws], outputs)

    def rk4_step(self, theta, q, qd, tau, h, q_out, qd_out, work=None) -> None:
        """``(q_out, qd_out) [B, n]`` <- one RK4 step of ``h[0]`` seconds (``h`` a float64 ``[1]``
        array) from ``(q, qd)`` with tau held."""
        b = self._check(theta, q, qd, tau, q_out, qd_out)
        ws = self._ws(b, work)
        self._launch(tree_rk4_step_kernel, b, [self.tree, theta, q, qd, tau, h, ws], [q_out, qd_out])

    def terms(self, theta, q, qd, H_out, c_out, g_out, work=None) -> None:
        """``H_out [B, n, n]``, ``c_out, g_out [B, n]`` <- H(q), c(q, qd), g(q)."""
        b = self._check(theta, q, qd, c_out, g_out)
        ws = self._ws(b, work)
        self._launch(tree_terms_kernel, b, [self.tree, theta, q, qd, ws], [H_out, c_out, g_out])

    def energy(self, theta, q, qd, T_out, V_out, work=None) -> None:
        """``T_out, V_out [B]`` <- kinetic and potential energy at ``(q, qd)``."""
        b = self._check(theta, q, qd)
        ws = self._ws(b, work)
        self._launch(tree_energy_kernel, b, [self.tree, theta, q, qd, ws], [T_out, V_out])

    def regressor(self, q, qd, qdd, A_out, work=None) -> None:
        """``A_out [B, n, P]`` <- the regressor at ``(q, qd, qdd)``."""
        b = self._check(None, q, qd, qdd)
        ws = self._ws(b, work)
        self._launch(tree_regressor_kernel, b, [self.tree, q, qd, qdd, ws], [A_out])

    def single_state(self, theta) -> SingleStateTree:
        """Fixed B = 1 buffers with recorded launches for parameters ``theta [1, P]`` (see
        :class:`SingleStateTree`)."""
        return SingleStateTree(self, theta)


class SingleStateTree:
    """One state's inverse and forward dynamics (with H^-1), H / c / g, energy and RK4 step on fixed
    ``[1, n]`` buffers, for fixed parameters ``theta [1, P]`` (read at each call: in-place updates
    are seen).

    Each call's launch is recorded once and replayed directly (:class:`warp_kernels.replay.DirectReplay`:
    the kernel's entry point on its argument block, no Python argument packing), on any thread.
    Inputs are sequences of n floats, outputs lists. Holds its own scratch; not thread-safe (one per
    user).
    """

    def __init__(self, dyn: TreeDynamics, theta: wp.array):
        n = dyn.n_dof
        self.n_dof = n
        ws = dyn.new_work(1)

        def z(*shape: int) -> wp.array:
            return wp.zeros(shape, dtype=wp.float64, device="cpu")

        # the inputs q, qd and x (qdd or tau) are rows of one buffer, written in one ctypes copy
        self.io = z(3, n)
        self.q, self.qd, self.x = self.io[0:1], self.io[1:2], self.io[2:3]
        self.out, self.q_out, self.g = z(1, n), z(1, n), z(1, n)
        self.minv, self.h, self.T, self.V = z(1, n, n), z(1), z(1), z(1)
        self._io = (ctypes.c_double * (3 * n)).from_address(self.io.ptr)
        self._zeros = [0.0] * (2 * n)
        # numpy views of the outputs (zero-copy on the CPU)
        self._out, self._q_out, self._g = self.out.numpy()[0], self.q_out.numpy()[0], self.g.numpy()[0]
        self._minv, self._h, self._T, self._V = (
            self.minv.numpy()[0],
            self.h.numpy(),
            self.T.numpy(),
            self.V.numpy(),
        )
        self._h[0] = math.nan
        calls = {
            "inverse": lambda: dyn.inverse(theta, self.q, self.qd, self.x, self.out, ws),
            "forward": lambda: dyn.forward(theta, self.q, self.qd, self.x, self.out, self.minv, ws),
            "rk4": lambda: dyn.rk4_step(theta, self.q, self.qd, self.x, self.h, self.q_out, self.out, ws),
            "terms": lambda: dyn.terms(theta, self.q, self.qd, self.minv, self.out, self.g, ws),
            "energy": lambda: dyn.energy(theta, self.q, self.qd, self.T, self.V, ws),
        }
        for call in calls.values():
            call()  # compiles the module and allocates before the recording
        calls = {k: dyn.record(c).run for k, c in calls.items()}
        self._inverse, self._forward, self._rk4 = calls["inverse"], calls["forward"], calls["rk4"]
        self._terms, self._energy = calls["terms"], calls["energy"]

    def inverse1(self, q, qd, qdd) -> list[float]:
        """tau ``[n]``."""
        self._io[:] = [*q, *qd, *qdd]
        self._inverse()
        return self._out.tolist()

    def forward1(self, q, qd, tau) -> list[float]:
        """qdd ``[n]``."""
        self._io[:] = [*q, *qd, *tau]
        self._forward()
        return self._out.tolist()

    def minv1(self, q) -> list[list[float]]:
        """``H(q)^-1 [n][n]``."""
        self._io[:] = [*q, *self._zeros]
        self._forward()
        return self._minv.tolist()

    def terms1(self, q, qd) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of H ``[n, n]``, c ``[n]``, g ``[n]``."""
        self._io[: 2 * self.n_dof] = [*q, *qd]
        self._terms()
        return self._minv.copy(), self._out.copy(), self._g.copy()

    def energy1(self, q, qd) -> tuple[float, float]:
        """(T, V) in J."""
        self._io[: 2 * self.n_dof] = [*q, *qd]
        self._energy()
        return float(self._T[0]), float(self._V[0])

    def rk4(self, q, qd, tau, h: float) -> tuple[list[float], list[float]]:
        """One RK4 step of ``h`` seconds with tau held: the new ``(q, qd)``."""
        self._io[:] = [*q, *qd, *tau]
        if h != self._h[0]:
            self._h[0] = h
        self._rk4()
        return self._q_out.tolist(), self._out.tolist()
