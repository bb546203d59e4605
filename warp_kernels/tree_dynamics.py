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
The launchers live in :mod:`warp_kernels.tree_launcher`.
"""

from __future__ import annotations

import warp as wp

from warp_kernels.network_kernels import _nonneg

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
    for j_ in range(tr.parent.shape[0]):
        j = _nonneg(j_)
        R = tr.rot_a[j]
        r = tr.t_p[j]
        d = _nonneg(tr.dof[j])  # a moving joint's DoF (kind checked next)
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
    for j_ in range(tr.parent.shape[0]):
        j = _nonneg(j_)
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
    for j_ in range(nb):
        j = _nonneg(j_)
        k = PARAMS_PER_BODY * tr.body[j]
        h = wp.vec3d(theta[m, k + 1], theta[m, k + 2], theta[m, k + 3])
        n, f = _wrench(
            theta[m, k], h, _body_inertia(theta, m, k), ws.w[b, j], ws.v[b, j], ws.al[b, j], ws.a[b, j]
        )
        ws.fn[b, j] = n
        ws.ff[b, j] = f
    for jj in range(nb):
        j = _nonneg(nb - 1 - jj)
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
    for j_ in range(nb):
        j = _nonneg(j_)
        k = PARAMS_PER_BODY * tr.body[j]
        ws.cm[b, j] = theta[m, k]
        ws.ch[b, j] = wp.vec3d(theta[m, k + 1], theta[m, k + 2], theta[m, k + 3])
        ws.cI[b, j] = _body_inertia(theta, m, k)
    for jj in range(nb):
        j = _nonneg(nb - 1 - jj)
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
    for i_ in range(n):
        i = _nonneg(i_)
        for k_ in range(n):
            k = _nonneg(k_)
            ws.H[b, i, k] = wp.float64(0.0)
    for i_ in range(nb):
        i = _nonneg(i_)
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
    for i_ in range(n):
        i = _nonneg(i_)
        damp = theta[m, k_arm + n + i]
        ws.vec[b, ROW_RHS, i] = ws.vec[b, ROW_RHS, i] - ws.vec[b, ROW_T, i] - damp * ws.vec[b, ROW_V, i]
    _crba(tr, ws, theta, b, m, n)
    _cholesky(ws.H, b, n)
    _cholesky_solve(ws.H, b, n, ws.vec, ROW_RHS)


@wp.func
def _cholesky(H: wp.array3d(dtype=wp.float64), b: int, n: int):
    """In place: the lower triangle of H[b] becomes L with L L^T = H[b] (NaN if H is not SPD)."""
    for j_ in range(n):
        j = _nonneg(j_)
        s = H[b, j, j]
        for k_ in range(j):
            k = _nonneg(k_)
            s = s - H[b, j, k] * H[b, j, k]
        ljj = wp.sqrt(s)
        H[b, j, j] = ljj
        for i_ in range(j + 1, n):
            i = _nonneg(i_)
            t = H[b, i, j]
            for k_ in range(j):
                k = _nonneg(k_)
                t = t - H[b, i, k] * H[b, j, k]
            H[b, i, j] = t / ljj


@wp.func
def _cholesky_solve(
    L: wp.array3d(dtype=wp.float64), b: int, n: int, x: wp.array3d(dtype=wp.float64), row: int
):
    """In place: x[b, row] <- (L L^T)^-1 x[b, row]."""
    for i_ in range(n):
        i = _nonneg(i_)
        t = x[b, row, i]
        for k_ in range(i):
            k = _nonneg(k_)
            t = t - L[b, i, k] * x[b, row, k]
        x[b, row, i] = t / L[b, i, i]
    for ii in range(n):
        i = _nonneg(n - 1 - ii)
        t = x[b, row, i]
        for k_ in range(i + 1, n):
            k = _nonneg(k_)
            t = t - L[b, k, i] * x[b, row, k]
        x[b, row, i] = t / L[b, i, i]


@wp.func
def _load(ws: TreeWork, b: int, row: int, x: wp.array2d(dtype=wp.float64)):
    """vec[b, row] <- x[b] (``[n]``)."""
    for i_ in range(x.shape[1]):
        i = _nonneg(i_)
        ws.vec[b, row, i] = x[b, i]


@wp.func
def _fill(ws: TreeWork, b: int, row: int, n: int, value: wp.float64):
    """vec[b, row, :n] <- value."""
    for i_ in range(n):
        i = _nonneg(i_)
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
    b = _nonneg(wp.tid())
    m = _param_row(theta, b)
    n = q_in.shape[1]
    k_arm = PARAMS_PER_BODY * tr.parent.shape[0]
    _load(ws, b, ROW_Q, q_in)
    _load(ws, b, ROW_V, qd_in)
    _load(ws, b, ROW_A, qdd_in)
    _poses(tr, ws, b)
    _rnea(tr, ws, theta, b, m, 1, 1)
    for i_ in range(n):
        i = _nonneg(i_)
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
    b = _nonneg(wp.tid())
    m = _param_row(theta, b)
    n = q_in.shape[1]
    _load(ws, b, ROW_Q, q_in)
    _load(ws, b, ROW_V, qd_in)
    _load(ws, b, ROW_RHS, tau_in)
    _forward_at(tr, ws, theta, b, m, n)
    for i_ in range(n):
        i = _nonneg(i_)
        qdd_out[b, i] = ws.vec[b, ROW_RHS, i]
    if want_minv != 0:
        for k_ in range(n):
            k = _nonneg(k_)
            for i_ in range(n):
                i = _nonneg(i_)
                ws.vec[b, ROW_RHS, i] = wp.float64(0.0)
            ws.vec[b, ROW_RHS, k] = wp.float64(1.0)
            _cholesky_solve(ws.H, b, n, ws.vec, ROW_RHS)
            for i_ in range(n):
                i = _nonneg(i_)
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
    b = _nonneg(wp.tid())
    m = _param_row(theta, b)
    n = q_in.shape[1]
    h = h_in[0]
    half = wp.float64(0.5) * h
    for row_ in range(ROW_KQ, VEC_ROWS):  # the stage carry-overs and sums
        row = _nonneg(row_)
        _fill(ws, b, row, n, wp.float64(0.0))
    for s_ in range(4):
        s = _nonneg(s_)
        c = half
        wgt = wp.float64(2.0)
        if s == 0:
            c = wp.float64(0.0)
            wgt = wp.float64(1.0)
        if s == 3:
            c = h
            wgt = wp.float64(1.0)
        for i_ in range(n):
            i = _nonneg(i_)
            ws.vec[b, ROW_Q, i] = q_in[b, i] + c * ws.vec[b, ROW_KQ, i]
            ws.vec[b, ROW_V, i] = qd_in[b, i] + c * ws.vec[b, ROW_KV, i]
            ws.vec[b, ROW_RHS, i] = tau_in[b, i]
        _forward_at(tr, ws, theta, b, m, n)
        for i_ in range(n):
            i = _nonneg(i_)
            kq = ws.vec[b, ROW_V, i]
            kv = ws.vec[b, ROW_RHS, i]
            ws.vec[b, ROW_KQ, i] = kq
            ws.vec[b, ROW_KV, i] = kv
            ws.vec[b, ROW_SQ, i] = ws.vec[b, ROW_SQ, i] + wgt * kq
            ws.vec[b, ROW_SV, i] = ws.vec[b, ROW_SV, i] + wgt * kv
    h6 = h / wp.float64(6.0)
    for i_ in range(n):
        i = _nonneg(i_)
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
    b = _nonneg(wp.tid())
    m = _param_row(theta, b)
    n = q_in.shape[1]
    _load(ws, b, ROW_Q, q_in)
    _load(ws, b, ROW_V, qd_in)
    _fill(ws, b, ROW_A, n, wp.float64(0.0))
    _poses(tr, ws, b)
    _rnea(tr, ws, theta, b, m, 0, 1)
    for i_ in range(n):
        i = _nonneg(i_)
        g_out[b, i] = ws.vec[b, ROW_T, i]
    _rnea(tr, ws, theta, b, m, 1, 0)
    for i_ in range(n):
        i = _nonneg(i_)
        c_out[b, i] = ws.vec[b, ROW_T, i]
    _crba(tr, ws, theta, b, m, n)
    for i_ in range(n):
        i = _nonneg(i_)
        for k_ in range(n):
            k = _nonneg(k_)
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
    b = _nonneg(wp.tid())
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
    for j_ in range(nb):
        j = _nonneg(j_)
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
    for i_ in range(n):
        i = _nonneg(i_)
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
    b = _nonneg(wp.tid())
    n = q_in.shape[1]
    nb = tr.parent.shape[0]
    k_arm = PARAMS_PER_BODY * nb
    for i_ in range(n):
        i = _nonneg(i_)
        ws.vec[b, ROW_Q, i] = q_in[b, i]
        ws.vec[b, ROW_V, i] = qd_in[b, i]
        ws.vec[b, ROW_A, i] = qdd_in[b, i]
        for k_ in range(A_out.shape[2]):
            k = _nonneg(k_)
            A_out[b, i, k] = wp.float64(0.0)
        A_out[b, i, k_arm + i] = qdd_in[b, i]
        A_out[b, i, k_arm + n + i] = qd_in[b, i]
    _poses(tr, ws, b)
    _motion_pass(tr, ws, b, 1, 1)
    zero = wp.float64(0.0)
    for j_ in range(nb):
        j = _nonneg(j_)
        for k_ in range(PARAMS_PER_BODY):
            k = _nonneg(k_)
            for i_ in range(PARAMS_PER_BODY):  # the unit parameter vector e_k of one body
                i = _nonneg(i_)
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
