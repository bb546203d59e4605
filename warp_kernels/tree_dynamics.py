"""Rigid-body dynamics of a kinematic tree in float64 Warp, one thread per state, batched over a
leading axis ``B``: inverse dynamics, forward dynamics, an RK4 step, H / c / g, energy and the
regressor of the inertial parameters.

The tree arrives as plain arrays (:class:`TreeArrays`, built by ``sim.rigid_body`` from its kinematic
tree; nothing here knows Newton). ``nb`` bodies in processing order j (parents first), ``n`` DoFs:

- ``parent [nb]`` (-1: the world), ``dof [nb]`` (-1: a fixed joint), ``kind [nb]`` (0 revolute,
  1 prismatic, 2 fixed), ``body [nb]`` (the body's slot in theta);
- the child pose in the parent frame at joint coordinate x: rotation
  ``R(x) = rot_a + sin(x) rot_b + (1 - cos(x)) rot_c`` (revolute; ``rot_a`` alone otherwise) and origin
  ``r(x) = t_p + x ax_p - R(x) t_c`` (``x ax_p`` for a prismatic joint only);
- the joint's unit twist ``(s_w, s_v)`` in child coordinates; gravity ``[3]`` (m/s^2).

Parameters ``theta [M, P]`` (M = 1: shared, or M = B: one set per state), ``P = 10 nb + 2 n``: per body
``[m, m c (3), I_o (xx, xy, xz, yy, yz, zz)]`` about the body origin in body coordinates, then armature
``[n]`` and viscous damping ``[n]``. Then

    tau = H(q) qdd + c(q, qd) + g(q) + D qd,   H including the armature on its diagonal,

linear in theta: ``tau = A(q, qd, qdd) theta`` (``tree_regressor_kernel``).

Inverse dynamics is Featherstone's recursive Newton-Euler algorithm (RNEA) in body coordinates.
Forward dynamics (``tree_forward_dynamics_kernel``) evaluates the bias ``c + g`` with one RNEA pass,
H with the composite rigid body algorithm (CRBA), and solves
``H qdd = tau - c - g - D qd`` by Cholesky (optionally also returning ``H^-1``);
``tree_rk4_step_kernel`` runs one classical RK4 step of ``(q, qd)' = (qd, qdd)`` with tau held (the
stages of ``sim.integrate.rk4_step``). Energy: T from the body twists plus ``1/2 a qd^2`` of the
armature, ``V = -sum_i g . (m_i p_i + R_i h_i)``. Scratch per state lives in a :class:`TreeWork`.
:class:`TreeDynamics` is the launcher; :meth:`TreeDynamics.single_state` gives fixed B = 1 buffers
whose launches are recorded once and replayed directly (:mod:`warp_kernels.replay`, on any thread)
without Python argument packing.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Callable, Sequence

import numpy as np
import warp as wp

from warp_kernels.errors import KernelShapeError
from warp_kernels.replay import DirectReplay, LaunchRecorder

# forward only; Warp's default CPU flags (the network modules' aggressive inlining runs no faster here and
# compiles slower)
wp.set_module_options({"enable_backward": False})

PARAMS_PER_BODY = 10
REVOLUTE, PRISMATIC, FIXED = 0, 1, 2
# rows of TreeWork.vec (each [n]): the evaluation point and the RNEA's input and output, the
# right-hand side / solution, and the RK4 stage carry-overs
ROW_Q, ROW_V, ROW_A, ROW_T, ROW_RHS, ROW_KQ, ROW_KV, ROW_SQ, ROW_SV = range(9)
VEC_ROWS = 9


@wp.struct
class TreeArrays:
    """The kinematic tree (module docstring)."""

    parent: wp.array(dtype=wp.int32)
    dof: wp.array(dtype=wp.int32)
    kind: wp.array(dtype=wp.int32)
    body: wp.array(dtype=wp.int32)
    rot_a: wp.array(dtype=wp.mat33d)
    rot_b: wp.array(dtype=wp.mat33d)
    rot_c: wp.array(dtype=wp.mat33d)
    t_p: wp.array(dtype=wp.vec3d)
    t_c: wp.array(dtype=wp.vec3d)
    ax_p: wp.array(dtype=wp.vec3d)
    s_w: wp.array(dtype=wp.vec3d)
    s_v: wp.array(dtype=wp.vec3d)
    gravity: wp.vec3d


@wp.struct
class TreeWork:
    """Scratch per state: joint poses ``R, r [B, nb]``, world poses ``Rw, pw``, body twists ``w, v``,
    accelerations ``al, a``, wrenches ``fn, ff``, composite inertias ``cm, ch, cI`` (mass, first moment,
    rotational inertia about the body origin; all ``[B, nb]``), a unit parameter vector ``unit [B, 10]``,
    H / its Cholesky factor
    ``[B, n, n]``, rows ``vec [B, VEC_ROWS, n]``."""

    R: wp.array2d(dtype=wp.mat33d)
    r: wp.array2d(dtype=wp.vec3d)
    Rw: wp.array2d(dtype=wp.mat33d)
    pw: wp.array2d(dtype=wp.vec3d)
    w: wp.array2d(dtype=wp.vec3d)
    v: wp.array2d(dtype=wp.vec3d)
    al: wp.array2d(dtype=wp.vec3d)
    a: wp.array2d(dtype=wp.vec3d)
    fn: wp.array2d(dtype=wp.vec3d)
    ff: wp.array2d(dtype=wp.vec3d)
    cm: wp.array2d(dtype=wp.float64)
    ch: wp.array2d(dtype=wp.vec3d)
    cI: wp.array2d(dtype=wp.mat33d)
    unit: wp.array2d(dtype=wp.float64)
    H: wp.array3d(dtype=wp.float64)
    vec: wp.array3d(dtype=wp.float64)


@wp.func
def _param_row(theta: wp.array2d(dtype=wp.float64), b: int) -> int:
    """Parameter set of state b: shared (M = 1) or its own (M = B)."""
    if theta.shape[0] == 1:
        return 0
    return b


@wp.func
def _poses(tr: TreeArrays, ws: TreeWork, b: int):
    """Joint poses R, r of every body at q = vec[b, ROW_Q]."""
    one = wp.float64(1.0)
    for j in range(tr.parent.shape[0]):
        R = tr.rot_a[j]
        r = tr.t_p[j]
        d = tr.dof[j]
        if tr.kind[j] == REVOLUTE:
            x = ws.vec[b, ROW_Q, d]
            R = R + wp.sin(x) * tr.rot_b[j] + (one - wp.cos(x)) * tr.rot_c[j]
        elif tr.kind[j] == PRISMATIC:
            r = r + ws.vec[b, ROW_Q, d] * tr.ax_p[j]
        ws.R[b, j] = R
        ws.r[b, j] = r - R @ tr.t_c[j]


@wp.func
def _body_inertia(theta: wp.array2d(dtype=wp.float64), m: int, k: int) -> wp.mat33d:
    return wp.mat33d(
        theta[m, k + 4], theta[m, k + 5], theta[m, k + 6],
        theta[m, k + 5], theta[m, k + 7], theta[m, k + 8],
        theta[m, k + 6], theta[m, k + 8], theta[m, k + 9],
    )  # fmt: skip


@wp.func
def _motion_pass(tr: TreeArrays, ws: TreeWork, b: int, with_velocity: int, with_gravity: int):
    """Body twists w, v and spatial accelerations al, a at the poses in ws, velocity vec[b, ROW_V]
    (zero unless with_velocity) and acceleration vec[b, ROW_A]; base acceleration -gravity if
    with_gravity."""
    zero = wp.float64(0.0)
    base_a = wp.vec3d()
    if with_gravity != 0:
        base_a = -tr.gravity
    for j in range(tr.parent.shape[0]):
        p = tr.parent[j]
        d = tr.dof[j]
        R = ws.R[b, j]
        r = ws.r[b, j]
        w_p = wp.vec3d()
        v_p = wp.vec3d()
        al_p = wp.vec3d()
        a_p = base_a
        if p >= 0:
            w_p = ws.w[b, p]
            v_p = ws.v[b, p]
            al_p = ws.al[b, p]
            a_p = ws.a[b, p]
        qdj = zero
        qddj = zero
        if d >= 0:
            qddj = ws.vec[b, ROW_A, d]
            if with_velocity != 0:
                qdj = ws.vec[b, ROW_V, d]
        Rt = wp.transpose(R)
        jw = tr.s_w[j] * qdj
        jv = tr.s_v[j] * qdj
        w = Rt @ w_p + jw
        v = Rt @ (v_p + wp.cross(w_p, r)) + jv
        ws.w[b, j] = w
        ws.v[b, j] = v
        ws.al[b, j] = Rt @ al_p + tr.s_w[j] * qddj + wp.cross(w, jw)
        ws.a[b, j] = Rt @ (a_p + wp.cross(al_p, r)) + tr.s_v[j] * qddj + wp.cross(w, jv) + wp.cross(v, jw)


@wp.func
def _wrench(
    mass: wp.float64, h: wp.vec3d, inertia: wp.mat33d, w: wp.vec3d, v: wp.vec3d, al: wp.vec3d, a: wp.vec3d
):
    """The net wrench ``(n, f)`` about the body origin, ``I (al, a) + (w, v) x* I (w, v)``, of a body
    with mass, first moment h and rotational inertia about the origin."""
    n_v = inertia @ w + wp.cross(h, v)
    f_v = mass * v - wp.cross(h, w)
    n = inertia @ al + wp.cross(h, a) + wp.cross(w, n_v) + wp.cross(v, f_v)
    f = mass * a - wp.cross(h, al) + wp.cross(w, f_v)
    return n, f


@wp.func
def _rnea(
    tr: TreeArrays,
    ws: TreeWork,
    theta: wp.array2d(dtype=wp.float64),
    b: int,
    m: int,
    with_velocity: int,
    with_gravity: int,
):
    """Rigid-body torques of the bodies (no armature, no damping) at the poses in ws, velocity
    vec[b, ROW_V] (used if with_velocity) and acceleration vec[b, ROW_A], into vec[b, ROW_T]."""
    _motion_pass(tr, ws, b, with_velocity, with_gravity)
    nb = tr.parent.shape[0]
    for j in range(nb):
        k = PARAMS_PER_BODY * tr.body[j]
        h = wp.vec3d(theta[m, k + 1], theta[m, k + 2], theta[m, k + 3])
        n, f = _wrench(
            theta[m, k], h, _body_inertia(theta, m, k), ws.w[b, j], ws.v[b, j], ws.al[b, j], ws.a[b, j]
        )
        ws.fn[b, j] = n
        ws.ff[b, j] = f
    for jj in range(nb):
        j = nb - 1 - jj
        nj = ws.fn[b, j]
        fj = ws.ff[b, j]
        d = tr.dof[j]
        if d >= 0:
            ws.vec[b, ROW_T, d] = wp.dot(tr.s_w[j], nj) + wp.dot(tr.s_v[j], fj)
        p = tr.parent[j]
        if p >= 0:
            R = ws.R[b, j]
            f_par = R @ fj
            ws.ff[b, p] = ws.ff[b, p] + f_par
            ws.fn[b, p] = ws.fn[b, p] + R @ nj + wp.cross(ws.r[b, j], f_par)


@wp.func
def _crba(tr: TreeArrays, ws: TreeWork, theta: wp.array2d(dtype=wp.float64), b: int, m: int, n: int):
    """H(q) into ws.H[b] (both triangles, armature included) at the poses in ws: the composite rigid
    body algorithm. Composite inertias (m, h, I_o) are accumulated leaves first, a child's moved into
    its parent's frame by ``h' = R h + m r``, ``I' = R I R^T - [r][R h] - [R h][r] - m [r][r]`` (``[x]``
    the cross-product matrix, ``-[a][b] = (a . b) 1 - b a^T``); then ``H_ij = S_j . (X* F_i)`` with
    ``F_i = I^c_i S_i`` carried up the ancestors of i."""
    nb = tr.parent.shape[0]
    for j in range(nb):
        k = PARAMS_PER_BODY * tr.body[j]
        ws.cm[b, j] = theta[m, k]
        ws.ch[b, j] = wp.vec3d(theta[m, k + 1], theta[m, k + 2], theta[m, k + 3])
        ws.cI[b, j] = _body_inertia(theta, m, k)
    for jj in range(nb):
        j = nb - 1 - jj
        p = tr.parent[j]
        if p >= 0:
            R = ws.R[b, j]
            r = ws.r[b, j]
            mass = ws.cm[b, j]
            h = R @ ws.ch[b, j]
            eye = wp.identity(n=3, dtype=wp.float64)
            shift = (wp.float64(2.0) * wp.dot(r, h) + mass * wp.dot(r, r)) * eye
            shift = shift - wp.outer(h, r) - wp.outer(r, h) - mass * wp.outer(r, r)
            inertia = R @ ws.cI[b, j] @ wp.transpose(R) + shift
            ws.cm[b, p] = ws.cm[b, p] + mass
            ws.ch[b, p] = ws.ch[b, p] + h + mass * r
            ws.cI[b, p] = ws.cI[b, p] + inertia
    k_arm = PARAMS_PER_BODY * nb
    for i in range(n):
        for k in range(n):
            ws.H[b, i, k] = wp.float64(0.0)
    for i in range(nb):
        di = tr.dof[i]
        if di >= 0:
            sw = tr.s_w[i]
            sv = tr.s_v[i]
            h = ws.ch[b, i]
            fn = ws.cI[b, i] @ sw + wp.cross(h, sv)
            ff = ws.cm[b, i] * sv - wp.cross(h, sw)
            ws.H[b, di, di] = wp.dot(sw, fn) + wp.dot(sv, ff) + theta[m, k_arm + di]
            j = i
            while tr.parent[j] >= 0:
                R = ws.R[b, j]
                ff = R @ ff
                fn = R @ fn + wp.cross(ws.r[b, j], ff)
                j = tr.parent[j]
                dj = tr.dof[j]
                if dj >= 0:
                    hij = wp.dot(tr.s_w[j], fn) + wp.dot(tr.s_v[j], ff)
                    ws.H[b, di, dj] = hij
                    ws.H[b, dj, di] = hij


@wp.func
def _forward_at(tr: TreeArrays, ws: TreeWork, theta: wp.array2d(dtype=wp.float64), b: int, m: int, n: int):
    """qdd into vec[b, ROW_RHS] at q = vec[b, ROW_Q], qd = vec[b, ROW_V], tau = vec[b, ROW_RHS];
    leaves the Cholesky factor of H in ws.H[b] (lower triangle)."""
    nb = tr.parent.shape[0]
    k_arm = PARAMS_PER_BODY * nb
    _poses(tr, ws, b)
    _fill(ws, b, ROW_A, n, wp.float64(0.0))
    _rnea(tr, ws, theta, b, m, 1, 1)
    for i in range(n):
        damp = theta[m, k_arm + n + i]
        ws.vec[b, ROW_RHS, i] = ws.vec[b, ROW_RHS, i] - ws.vec[b, ROW_T, i] - damp * ws.vec[b, ROW_V, i]
    _crba(tr, ws, theta, b, m, n)
    _cholesky(ws.H, b, n)
    _cholesky_solve(ws.H, b, n, ws.vec, ROW_RHS)


@wp.func
def _cholesky(H: wp.array3d(dtype=wp.float64), b: int, n: int):
    """In place: the lower triangle of H[b] becomes L with L L^T = H[b] (NaN if H is not SPD)."""
    for j in range(n):
        s = H[b, j, j]
        for k in range(j):
            s = s - H[b, j, k] * H[b, j, k]
        ljj = wp.sqrt(s)
        H[b, j, j] = ljj
        for i in range(j + 1, n):
            t = H[b, i, j]
            for k in range(j):
                t = t - H[b, i, k] * H[b, j, k]
            H[b, i, j] = t / ljj


@wp.func
def _cholesky_solve(
    L: wp.array3d(dtype=wp.float64), b: int, n: int, x: wp.array3d(dtype=wp.float64), row: int
):
    """In place: x[b, row] <- (L L^T)^-1 x[b, row]."""
    for i in range(n):
        t = x[b, row, i]
        for k in range(i):
            t = t - L[b, i, k] * x[b, row, k]
        x[b, row, i] = t / L[b, i, i]
    for ii in range(n):
        i = n - 1 - ii
        t = x[b, row, i]
        for k in range(i + 1, n):
            t = t - L[b, k, i] * x[b, row, k]
        x[b, row, i] = t / L[b, i, i]


@wp.func
def _load(ws: TreeWork, b: int, row: int, x: wp.array2d(dtype=wp.float64)):
    """vec[b, row] <- x[b] (``[n]``)."""
    for i in range(x.shape[1]):
        ws.vec[b, row, i] = x[b, i]


@wp.func
def _fill(ws: TreeWork, b: int, row: int, n: int, value: wp.float64):
    """vec[b, row, :n] <- value."""
    for i in range(n):
        ws.vec[b, row, i] = value


@wp.kernel
def tree_inverse_dynamics_kernel(
    tr: TreeArrays,
    theta: wp.array2d(dtype=wp.float64),
    q_in: wp.array2d(dtype=wp.float64),
    qd_in: wp.array2d(dtype=wp.float64),
    qdd_in: wp.array2d(dtype=wp.float64),
    ws: TreeWork,
    tau_out: wp.array2d(dtype=wp.float64),
):
    """tau = H qdd + c + g + D qd ``[B, n]`` (armature on H's diagonal)."""
    b = wp.tid()
    m = _param_row(theta, b)
    n = q_in.shape[1]
    k_arm = PARAMS_PER_BODY * tr.parent.shape[0]
    _load(ws, b, ROW_Q, q_in)
    _load(ws, b, ROW_V, qd_in)
    _load(ws, b, ROW_A, qdd_in)
    _poses(tr, ws, b)
    _rnea(tr, ws, theta, b, m, 1, 1)
    for i in range(n):
        arm = theta[m, k_arm + i] * qdd_in[b, i]
        tau_out[b, i] = ws.vec[b, ROW_T, i] + arm + theta[m, k_arm + n + i] * qd_in[b, i]


@wp.kernel
def tree_forward_dynamics_kernel(
    tr: TreeArrays,
    theta: wp.array2d(dtype=wp.float64),
    q_in: wp.array2d(dtype=wp.float64),
    qd_in: wp.array2d(dtype=wp.float64),
    tau_in: wp.array2d(dtype=wp.float64),
    want_minv: int,
    ws: TreeWork,
    qdd_out: wp.array2d(dtype=wp.float64),
    minv_out: wp.array3d(dtype=wp.float64),
):
    """qdd = H^-1 (tau - c - g - D qd) ``[B, n]``; with ``want_minv``, also ``H^-1 [B, n, n]``."""
    b = wp.tid()
    m = _param_row(theta, b)
    n = q_in.shape[1]
    _load(ws, b, ROW_Q, q_in)
    _load(ws, b, ROW_V, qd_in)
    _load(ws, b, ROW_RHS, tau_in)
    _forward_at(tr, ws, theta, b, m, n)
    for i in range(n):
        qdd_out[b, i] = ws.vec[b, ROW_RHS, i]
    if want_minv != 0:
        for k in range(n):
            for i in range(n):
                ws.vec[b, ROW_RHS, i] = wp.float64(0.0)
            ws.vec[b, ROW_RHS, k] = wp.float64(1.0)
            _cholesky_solve(ws.H, b, n, ws.vec, ROW_RHS)
            for i in range(n):
                minv_out[b, i, k] = ws.vec[b, ROW_RHS, i]


@wp.kernel
def tree_rk4_step_kernel(
    tr: TreeArrays,
    theta: wp.array2d(dtype=wp.float64),
    q_in: wp.array2d(dtype=wp.float64),
    qd_in: wp.array2d(dtype=wp.float64),
    tau_in: wp.array2d(dtype=wp.float64),
    h_in: wp.array(dtype=wp.float64),
    ws: TreeWork,
    q_out: wp.array2d(dtype=wp.float64),
    qd_out: wp.array2d(dtype=wp.float64),
):
    """One classical RK4 step of length ``h_in[0]`` (s) of ``(q, qd)' = (qd, qdd(q, qd, tau))``, tau held;
    the same stages as ``sim.integrate.rk4_step``."""
    b = wp.tid()
    m = _param_row(theta, b)
    n = q_in.shape[1]
    h = h_in[0]
    half = wp.float64(0.5) * h
    for row in range(ROW_KQ, VEC_ROWS):  # the stage carry-overs and sums
        _fill(ws, b, row, n, wp.float64(0.0))
    for s in range(4):
        c = half
        wgt = wp.float64(2.0)
        if s == 0:
            c = wp.float64(0.0)
            wgt = wp.float64(1.0)
        if s == 3:
            c = h
            wgt = wp.float64(1.0)
        for i in range(n):
            ws.vec[b, ROW_Q, i] = q_in[b, i] + c * ws.vec[b, ROW_KQ, i]
            ws.vec[b, ROW_V, i] = qd_in[b, i] + c * ws.vec[b, ROW_KV, i]
            ws.vec[b, ROW_RHS, i] = tau_in[b, i]
        _forward_at(tr, ws, theta, b, m, n)
        for i in range(n):
            kq = ws.vec[b, ROW_V, i]
            kv = ws.vec[b, ROW_RHS, i]
            ws.vec[b, ROW_KQ, i] = kq
            ws.vec[b, ROW_KV, i] = kv
            ws.vec[b, ROW_SQ, i] = ws.vec[b, ROW_SQ, i] + wgt * kq
            ws.vec[b, ROW_SV, i] = ws.vec[b, ROW_SV, i] + wgt * kv
    h6 = h / wp.float64(6.0)
    for i in range(n):
        q_out[b, i] = q_in[b, i] + h6 * ws.vec[b, ROW_SQ, i]
        qd_out[b, i] = qd_in[b, i] + h6 * ws.vec[b, ROW_SV, i]


@wp.kernel
def tree_terms_kernel(
    tr: TreeArrays,
    theta: wp.array2d(dtype=wp.float64),
    q_in: wp.array2d(dtype=wp.float64),
    qd_in: wp.array2d(dtype=wp.float64),
    ws: TreeWork,
    H_out: wp.array3d(dtype=wp.float64),
    c_out: wp.array2d(dtype=wp.float64),
    g_out: wp.array2d(dtype=wp.float64),
):
    """H(q) ``[B, n, n]`` (armature included), c(q, qd) = C qd and g(q) ``[B, n]`` (no damping)."""
    b = wp.tid()
    m = _param_row(theta, b)
    n = q_in.shape[1]
    _load(ws, b, ROW_Q, q_in)
    _load(ws, b, ROW_V, qd_in)
    _fill(ws, b, ROW_A, n, wp.float64(0.0))
    _poses(tr, ws, b)
    _rnea(tr, ws, theta, b, m, 0, 1)
    for i in range(n):
        g_out[b, i] = ws.vec[b, ROW_T, i]
    _rnea(tr, ws, theta, b, m, 1, 0)
    for i in range(n):
        c_out[b, i] = ws.vec[b, ROW_T, i]
    _crba(tr, ws, theta, b, m, n)
    for i in range(n):
        for k in range(n):
            H_out[b, i, k] = ws.H[b, i, k]


@wp.kernel
def tree_energy_kernel(
    tr: TreeArrays,
    theta: wp.array2d(dtype=wp.float64),
    q_in: wp.array2d(dtype=wp.float64),
    qd_in: wp.array2d(dtype=wp.float64),
    ws: TreeWork,
    T_out: wp.array(dtype=wp.float64),
    V_out: wp.array(dtype=wp.float64),
):
    """Kinetic energy T (body twists and 1/2 a qd^2 of the armature) and potential
    ``V = -sum_i g . (m_i p_i + R_i h_i)`` (world pose ``R_i, p_i`` of body i), ``[B]`` each (J)."""
    b = wp.tid()
    m = _param_row(theta, b)
    n = q_in.shape[1]
    nb = tr.parent.shape[0]
    _load(ws, b, ROW_Q, q_in)
    _load(ws, b, ROW_V, qd_in)
    _fill(ws, b, ROW_A, n, wp.float64(0.0))
    _poses(tr, ws, b)
    _motion_pass(tr, ws, b, 1, 0)
    kin = wp.float64(0.0)
    pot = wp.float64(0.0)
    for j in range(nb):
        p = tr.parent[j]
        Rw = ws.R[b, j]
        pw = ws.r[b, j]
        if p >= 0:
            Rw = ws.Rw[b, p] @ ws.R[b, j]
            pw = ws.pw[b, p] + ws.Rw[b, p] @ ws.r[b, j]
        ws.Rw[b, j] = Rw
        ws.pw[b, j] = pw
        k = PARAMS_PER_BODY * tr.body[j]
        mass = theta[m, k]
        h = wp.vec3d(theta[m, k + 1], theta[m, k + 2], theta[m, k + 3])
        w = ws.w[b, j]
        v = ws.v[b, j]
        n_v = _body_inertia(theta, m, k) @ w + wp.cross(h, v)
        f_v = mass * v - wp.cross(h, w)
        kin = kin + wp.float64(0.5) * (wp.dot(n_v, w) + wp.dot(f_v, v))
        pot = pot - wp.dot(tr.gravity, mass * pw + Rw @ h)
    for i in range(n):
        kin = kin + wp.float64(0.5) * theta[m, PARAMS_PER_BODY * nb + i] * qd_in[b, i] * qd_in[b, i]
    T_out[b] = kin
    V_out[b] = pot


@wp.kernel
def tree_regressor_kernel(
    tr: TreeArrays,
    q_in: wp.array2d(dtype=wp.float64),
    qd_in: wp.array2d(dtype=wp.float64),
    qdd_in: wp.array2d(dtype=wp.float64),
    ws: TreeWork,
    A_out: wp.array3d(dtype=wp.float64),
):
    """The regressor ``A [B, n, P]`` with ``tau = A theta`` (inverse dynamics): column k is the inverse
    dynamics at theta = e_k. A body's unit parameters load only that body, so its 10 unit wrenches
    are propagated up its ancestors alone."""
    b = wp.tid()
    n = q_in.shape[1]
    nb = tr.parent.shape[0]
    k_arm = PARAMS_PER_BODY * nb
    for i in range(n):
        ws.vec[b, ROW_Q, i] = q_in[b, i]
        ws.vec[b, ROW_V, i] = qd_in[b, i]
        ws.vec[b, ROW_A, i] = qdd_in[b, i]
        for k in range(A_out.shape[2]):
            A_out[b, i, k] = wp.float64(0.0)
        A_out[b, i, k_arm + i] = qdd_in[b, i]
        A_out[b, i, k_arm + n + i] = qd_in[b, i]
    _poses(tr, ws, b)
    _motion_pass(tr, ws, b, 1, 1)
    zero = wp.float64(0.0)
    for j in range(nb):
        for k in range(PARAMS_PER_BODY):
            for i in range(PARAMS_PER_BODY):  # the unit parameter vector e_k of one body
                ws.unit[b, i] = zero
            ws.unit[b, k] = wp.float64(1.0)
            mass = ws.unit[b, 0]
            h = wp.vec3d(ws.unit[b, 1], ws.unit[b, 2], ws.unit[b, 3])
            inertia = _body_inertia(ws.unit, b, 0)
            nn, ff = _wrench(mass, h, inertia, ws.w[b, j], ws.v[b, j], ws.al[b, j], ws.a[b, j])
            col = PARAMS_PER_BODY * tr.body[j] + k
            a = j
            while a >= 0:
                d = tr.dof[a]
                if d >= 0:
                    A_out[b, d, col] = wp.dot(tr.s_w[a], nn) + wp.dot(tr.s_v[a], ff)
                R = ws.R[b, a]
                f_par = R @ ff
                nn = R @ nn + wp.cross(ws.r[b, a], f_par)
                ff = f_par
                a = tr.parent[a]


# ---------------------------------------------------------------------------------------------- launcher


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
