"""Warp kernels of the structured DeLaN / HNN models (one Warp module, float32 and float64 overloads).

Every kernel is forward-only Warp code (``enable_backward`` is off for this module): gradients come
from the hand-written adjoint kernels below (``*_bwd_*``), never from Warp's autodiff, which is
silently wrong for the dynamic loops used here. Adjoint kernels *accumulate* (``+=``) into their
``adj_*`` outputs; the launchers zero them first.

Shapes: seeds ``S``, states ``B``, dofs ``n``, features ``n_in``, width ``W``, Cholesky outputs
``m = n (n + 1) / 2``. Each layer stores its pre-activation ``z [S,B,rows]`` and
tangent ``jz = dz/dq [S,B,n,rows]`` (tangent-major, so dot products are contiguous) and its output
``h = act(z)``, ``jh = act'(z) jz`` (``act`` = 0 identity for the heads, 1 softplus, 2 tanh). The
feature tangent ``jx`` and the head tangents (``ljz``, ``vjz``) are ``[S, B, n, rows]`` too.

Cholesky head ``l``: rows ``0..n-1`` the raw diagonal (``L_ii = softplus(l_i + alpha) + eps``),
rows ``n..m-1`` the strict lower triangle row by row. ``hyper_in = [alpha, eps]``.
Top-level workspace ``vec_ws [S, B, 7, n]`` rows: 0 u, 1 w, 2 s, 3 a, 4 La, 5 adj_u, 6 r / lambda.
"""

from __future__ import annotations

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

ACT_IDENTITY = 0
ACT_SOFTPLUS = 1
ACT_TANH = 2
VEC_WS_ROWS = 7
ROWS_PER_THREAD = 4  # rows per thread in dense_blk_fwd/bwd_input kernels (hard-coded there)
LANES = 16  # states per lane vector in the network kernels (AVX-512: 16 float32)


# ----------------------------------------------------------------------------- scalar helpers
@wp.func
def _softplus(x: Any):
    zero = type(x)(0.0)
    one = type(x)(1.0)
    return wp.max(x, zero) + wp.log(one + wp.exp(-wp.abs(x)))


@wp.func
def _sigmoid(x: Any):
    one = type(x)(1.0)
    return one / (one + wp.exp(-x))


@wp.func
def _act(x: Any, kind: int):
    if kind == 1:
        return _softplus(x)
    if kind == 2:
        return wp.tanh(x)
    return x


@wp.func
def _dact(x: Any, kind: int):
    one = type(x)(1.0)
    if kind == 1:
        return _sigmoid(x)
    if kind == 2:
        t = wp.tanh(x)
        return one - t * t
    return one


@wp.func
def _ddact(x: Any, kind: int):
    one = type(x)(1.0)
    if kind == 1:
        sg = _sigmoid(x)
        return sg * (one - sg)
    if kind == 2:
        t = wp.tanh(x)
        return type(x)(-2.0) * t * (one - t * t)
    return type(x)(0.0)


@wp.func
def _act_slope(x: Any, kind: int):
    """(act(x), act'(x)) with one exp (softplus) or one tanh."""
    one = type(x)(1.0)
    if kind == 1:
        e = wp.exp(-wp.abs(x))
        sp = wp.max(x, type(x)(0.0)) + wp.log(one + e)
        r = one / (one + e)
        if x < type(x)(0.0):
            r = e * r
        return sp, r
    if kind == 2:
        t = wp.tanh(x)
        return t, one - t * t
    return x, one


@wp.func
def _slope_curv(x: Any, kind: int):
    """(act'(x), act''(x)) with one exp or one tanh."""
    one = type(x)(1.0)
    if kind == 1:
        e = wp.exp(-wp.abs(x))
        r = one / (one + e)
        if x < type(x)(0.0):
            r = e * r
        return r, r * (one - r)
    if kind == 2:
        t = wp.tanh(x)
        d = one - t * t
        return d, type(x)(-2.0) * t * d
    return one, type(x)(0.0)


# ----------------------------------------------------------------------------- lane-vector helpers
@wp.func
def _act_slope_vec(z: Any, kind: int):
    h = z
    d = z
    for lane in range(wp.static(LANES)):
        a, da = _act_slope(z[lane], kind)
        h[lane] = a
        d[lane] = da
    return h, d


@wp.func
def _slope_curv_vec(z: Any, kind: int):
    d = z
    c = z
    for lane in range(wp.static(LANES)):
        da, dda = _slope_curv(z[lane], kind)
        d[lane] = da
        c[lane] = dda
    return d, c


# ----------------------------------------------------------------------------- features
@wp.kernel
def features_blk_fwd_kernel(
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    ones_blk_in: wp.array(dtype=Any),
    x_blk_out: wp.array3d(dtype=Any),
    jx_blk_out: wp.array4d(dtype=Any),
):
    """x(q) [S, NB, n_in] and dx/dq [S, NB, n, n_in] in lane blocks; thread per (s, block)."""
    s, blk = wp.tid()
    n = q_in.shape[2]
    nb = q_in.shape[1]
    one = ones_blk_in[0]
    zero = one * q_in.dtype(0.0)
    f = int(0)  # noqa: UP018 (a typed, mutable Warp loop variable)
    for j in range(n):
        qv = zero
        for lane in range(wp.static(LANES)):
            b = blk * LANES + lane
            if b < nb:
                qv[lane] = q_in[s, b, j]
        for k in range(n):
            jx_blk_out[s, blk, k, f] = zero
        if sincos_in[j] != 0:
            sv = zero
            cv = zero
            for lane in range(wp.static(LANES)):
                sv[lane] = wp.sin(qv[lane])
                cv[lane] = wp.cos(qv[lane])
            for k in range(n):
                jx_blk_out[s, blk, k, f + 1] = zero
            x_blk_out[s, blk, f] = sv
            x_blk_out[s, blk, f + 1] = cv
            jx_blk_out[s, blk, j, f] = cv
            jx_blk_out[s, blk, j, f + 1] = -sv
            f = f + 2
        else:
            x_blk_out[s, blk, f] = qv
            jx_blk_out[s, blk, j, f] = one
            f = f + 1


@wp.kernel
def features_blk_bwd_kernel(
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    adj_x_blk_in: wp.array3d(dtype=Any),
    adj_jx_blk_in: wp.array4d(dtype=Any),
    adj_q_out: wp.array3d(dtype=Any),
):
    """Adjoint of features_blk_fwd_kernel: adj_q += adj_x . dx/dq + adj_jx . d(dx/dq)/dq."""
    s, blk = wp.tid()
    n = q_in.shape[2]
    nb = q_in.shape[1]
    for lane in range(wp.static(LANES)):
        b = blk * LANES + lane
        if b < nb:
            f = int(0)  # noqa: UP018
            for j in range(n):
                qj = q_in[s, b, j]
                if sincos_in[j] != 0:
                    sj = wp.sin(qj)
                    cj = wp.cos(qj)
                    adj = adj_x_blk_in[s, blk, f][lane] * cj - adj_x_blk_in[s, blk, f + 1][lane] * sj
                    adj = (
                        adj
                        - adj_jx_blk_in[s, blk, j, f][lane] * sj
                        - adj_jx_blk_in[s, blk, j, f + 1][lane] * cj
                    )
                    adj_q_out[s, b, j] = adj_q_out[s, b, j] + adj
                    f = f + 2
                else:
                    adj_q_out[s, b, j] = adj_q_out[s, b, j] + adj_x_blk_in[s, blk, f][lane]
                    f = f + 1


# ----------------------------------------------------------------------------- dense layers
@wp.func
def _store_value(
    o: int,
    z: Any,
    act_out: int,
    s: int,
    blk: int,
    rows: int,
    z_blk_out: wp.array3d(dtype=Any),
    h_blk_out: wp.array3d(dtype=Any),
):
    """Store z and act(z) of row o (if o < rows); returns act'(z) for the tangents."""
    h, da = _act_slope_vec(z, act_out)
    if o < rows:
        z_blk_out[s, blk, o] = z
        h_blk_out[s, blk, o] = h
    return da


@wp.func
def _store_tangent(
    o: int,
    da: Any,
    jz_k: Any,
    k: int,
    s: int,
    blk: int,
    rows: int,
    jz_blk_out: wp.array4d(dtype=Any),
    jh_blk_out: wp.array4d(dtype=Any),
):
    """Store tangent k of row o (if o < rows): jz and act'(z) jz."""
    if o < rows:
        jz_blk_out[s, blk, k, o] = jz_k
        jh_blk_out[s, blk, k, o] = wp.cw_mul(da, jz_k)


@wp.kernel
def dense_blk_fwd_kernel(
    w_in: wp.array3d(dtype=Any),
    b_in: wp.array2d(dtype=Any),
    ones_blk_in: wp.array(dtype=Any),
    h_blk_in: wp.array3d(dtype=Any),
    jh_blk_in: wp.array4d(dtype=Any),
    act_out: int,
    z_blk_out: wp.array3d(dtype=Any),
    jz_blk_out: wp.array4d(dtype=Any),
    h_blk_out: wp.array3d(dtype=Any),
    jh_blk_out: wp.array4d(dtype=Any),
):
    """z = W h + b, jz = W jh (pre-activation), h' = act(z), jh' = act'(z) jz, for LANES states
    at once (lane vectors, so the C++ compiler vectorises) and ROWS_PER_THREAD = 4 output rows
    (each loaded input feeds four FMAs; act and act' once per row); thread per (s, block, group)."""
    s, blk, og = wp.tid()
    rows = w_in.shape[1]
    n_in = w_in.shape[2]
    n = jh_blk_in.shape[2]
    o0 = og * 4
    o1 = wp.min(o0 + 1, rows - 1)
    o2 = wp.min(o0 + 2, rows - 1)
    o3 = wp.min(o0 + 3, rows - 1)
    one = ones_blk_in[0]
    z0 = b_in[s, o0] * one
    z1 = b_in[s, o1] * one
    z2 = b_in[s, o2] * one
    z3 = b_in[s, o3] * one
    for i in range(n_in):
        hv = h_blk_in[s, blk, i]
        z0 = z0 + w_in[s, o0, i] * hv
        z1 = z1 + w_in[s, o1, i] * hv
        z2 = z2 + w_in[s, o2, i] * hv
        z3 = z3 + w_in[s, o3, i] * hv
    d0 = _store_value(o0, z0, act_out, s, blk, rows, z_blk_out, h_blk_out)
    d1 = _store_value(o0 + 1, z1, act_out, s, blk, rows, z_blk_out, h_blk_out)
    d2 = _store_value(o0 + 2, z2, act_out, s, blk, rows, z_blk_out, h_blk_out)
    d3 = _store_value(o0 + 3, z3, act_out, s, blk, rows, z_blk_out, h_blk_out)
    for k in range(n):
        a0 = one * w_in.dtype(0.0)
        a1 = a0
        a2 = a0
        a3 = a0
        for i in range(n_in):
            jv = jh_blk_in[s, blk, k, i]
            a0 = a0 + w_in[s, o0, i] * jv
            a1 = a1 + w_in[s, o1, i] * jv
            a2 = a2 + w_in[s, o2, i] * jv
            a3 = a3 + w_in[s, o3, i] * jv
        _store_tangent(o0, d0, a0, k, s, blk, rows, jz_blk_out, jh_blk_out)
        _store_tangent(o0 + 1, d1, a1, k, s, blk, rows, jz_blk_out, jh_blk_out)
        _store_tangent(o0 + 2, d2, a2, k, s, blk, rows, jz_blk_out, jh_blk_out)
        _store_tangent(o0 + 3, d3, a3, k, s, blk, rows, jz_blk_out, jh_blk_out)


@wp.kernel
def act_blk_bwd_kernel(
    z_blk_in: wp.array3d(dtype=Any),
    jz_blk_in: wp.array4d(dtype=Any),
    act_in: int,
    adj_h_blk_in: wp.array3d(dtype=Any),
    adj_jh_blk_in: wp.array4d(dtype=Any),
    adj_z_blk_out: wp.array3d(dtype=Any),
    adj_jz_blk_out: wp.array4d(dtype=Any),
):
    """Adjoint of (h, jh) = (act(z), act'(z) jz) w.r.t. (z, jz) (overwrites); per (s, block, row)."""
    s, blk, o = wp.tid()
    n = jz_blk_in.shape[2]
    z = z_blk_in[s, blk, o]
    da, dda = _slope_curv_vec(z, act_in)
    t = z - z
    for k in range(n):
        a = adj_jh_blk_in[s, blk, k, o]
        t = t + wp.cw_mul(a, jz_blk_in[s, blk, k, o])
        adj_jz_blk_out[s, blk, k, o] = wp.cw_mul(da, a)
    adj_z_blk_out[s, blk, o] = wp.cw_mul(da, adj_h_blk_in[s, blk, o]) + wp.cw_mul(dda, t)


@wp.kernel
def dense_blk_bwd_input_kernel(
    w_in: wp.array3d(dtype=Any),
    adj_z_blk_in: wp.array3d(dtype=Any),
    adj_jz_blk_in: wp.array4d(dtype=Any),
    adj_h_blk_out: wp.array3d(dtype=Any),
    adj_jh_blk_out: wp.array4d(dtype=Any),
):
    """adj_h += W^T adj_z, adj_jh += W^T adj_jz, four inputs per thread (s, block, input group)."""
    s, blk, ig = wp.tid()
    n_out = w_in.shape[1]
    n_in = w_in.shape[2]
    n = adj_jz_blk_in.shape[2]
    i0 = ig * 4
    i1 = wp.min(i0 + 1, n_in - 1)
    i2 = wp.min(i0 + 2, n_in - 1)
    i3 = wp.min(i0 + 3, n_in - 1)
    u0 = adj_h_blk_out[s, blk, i0]
    u1 = adj_h_blk_out[s, blk, i1]
    u2 = adj_h_blk_out[s, blk, i2]
    u3 = adj_h_blk_out[s, blk, i3]
    for o in range(n_out):
        a = adj_z_blk_in[s, blk, o]
        u0 = u0 + w_in[s, o, i0] * a
        u1 = u1 + w_in[s, o, i1] * a
        u2 = u2 + w_in[s, o, i2] * a
        u3 = u3 + w_in[s, o, i3] * a
    adj_h_blk_out[s, blk, i0] = u0
    if i0 + 1 < n_in:
        adj_h_blk_out[s, blk, i1] = u1
    if i0 + 2 < n_in:
        adj_h_blk_out[s, blk, i2] = u2
    if i0 + 3 < n_in:
        adj_h_blk_out[s, blk, i3] = u3
    for k in range(n):
        v0 = adj_jh_blk_out[s, blk, k, i0]
        v1 = adj_jh_blk_out[s, blk, k, i1]
        v2 = adj_jh_blk_out[s, blk, k, i2]
        v3 = adj_jh_blk_out[s, blk, k, i3]
        for o in range(n_out):
            a = adj_jz_blk_in[s, blk, k, o]
            v0 = v0 + w_in[s, o, i0] * a
            v1 = v1 + w_in[s, o, i1] * a
            v2 = v2 + w_in[s, o, i2] * a
            v3 = v3 + w_in[s, o, i3] * a
        adj_jh_blk_out[s, blk, k, i0] = v0
        if i0 + 1 < n_in:
            adj_jh_blk_out[s, blk, k, i1] = v1
        if i0 + 2 < n_in:
            adj_jh_blk_out[s, blk, k, i2] = v2
        if i0 + 3 < n_in:
            adj_jh_blk_out[s, blk, k, i3] = v3


@wp.kernel
def dense_blk_bwd_weights_kernel(
    h_blk_in: wp.array3d(dtype=Any),
    jh_blk_in: wp.array4d(dtype=Any),
    ones_blk_in: wp.array(dtype=Any),
    adj_z_blk_in: wp.array3d(dtype=Any),
    adj_jz_blk_in: wp.array4d(dtype=Any),
    adj_w_out: wp.array3d(dtype=Any),
    adj_b_out: wp.array2d(dtype=Any),
):
    """adj_W += sum_b adj_z h^T + adj_jz jh^T, adj_b += sum_b adj_z; thread per (s, o, i).
    Padding lanes carry zero adjoints, so they add nothing."""
    s, o, i = wp.tid()
    nblk = h_blk_in.shape[1]
    n = jh_blk_in.shape[2]
    one = ones_blk_in[0]
    acc = one * adj_w_out.dtype(0.0)
    accb = acc
    for blk in range(nblk):
        a = adj_z_blk_in[s, blk, o]
        acc = acc + wp.cw_mul(a, h_blk_in[s, blk, i])
        for k in range(n):
            acc = acc + wp.cw_mul(adj_jz_blk_in[s, blk, k, o], jh_blk_in[s, blk, k, i])
        accb = accb + a
    adj_w_out[s, o, i] = adj_w_out[s, o, i] + wp.dot(acc, one)
    if i == 0:
        adj_b_out[s, o] = adj_b_out[s, o] + wp.dot(accb, one)


@wp.kernel
def unpack_blk_kernel(
    z_blk_in: wp.array3d(dtype=Any),
    jz_blk_in: wp.array4d(dtype=Any),
    z_out: wp.array3d(dtype=Any),
    jz_out: wp.array4d(dtype=Any),
):
    """Lane blocks [S, NB, rows] / [S, NB, n, rows] -> per-state [S, B, rows] / [S, B, n, rows]."""
    s, b = wp.tid()
    blk = b // LANES
    lane = b - blk * LANES
    n = jz_blk_in.shape[2]
    for r in range(z_out.shape[2]):
        z_out[s, b, r] = z_blk_in[s, blk, r][lane]
        for k in range(n):
            jz_out[s, b, k, r] = jz_blk_in[s, blk, k, r][lane]


@wp.kernel
def pack_blk_kernel(
    z_in: wp.array3d(dtype=Any),
    jz_in: wp.array4d(dtype=Any),
    ones_blk_in: wp.array(dtype=Any),
    z_blk_out: wp.array3d(dtype=Any),
    jz_blk_out: wp.array4d(dtype=Any),
):
    """Per-state [S, B, rows] / [S, B, n, rows] -> lane blocks (padding lanes 0); per (s, block, row)."""
    s, blk, r = wp.tid()
    nb = z_in.shape[1]
    n = jz_in.shape[2]
    zero = ones_blk_in[0] * z_in.dtype(0.0)
    v = zero
    for lane in range(wp.static(LANES)):
        b = blk * LANES + lane
        if b < nb:
            v[lane] = z_in[s, b, r]
    z_blk_out[s, blk, r] = v
    for k in range(n):
        v = zero
        for lane in range(wp.static(LANES)):
            b = blk * LANES + lane
            if b < nb:
                v[lane] = jz_in[s, b, k, r]
        jz_blk_out[s, blk, k, r] = v


# ----------------------------------------------------------------------------- Cholesky factor
@wp.func
def _chol_l(lz: wp.array3d(dtype=Any), s: int, b: int, i: int, j: int, n: int, alpha: Any, eps: Any):
    """L_ij from the raw head (0 above the diagonal)."""
    if i == j:
        return _softplus(lz[s, b, i] + alpha) + eps
    if i > j:
        return lz[s, b, n + (i * (i - 1)) // 2 + j]
    return lz.dtype(0.0)


@wp.func
def _chol_dl(
    lz: wp.array3d(dtype=Any),
    ljz: wp.array4d(dtype=Any),
    s: int,
    b: int,
    i: int,
    j: int,
    k: int,
    n: int,
    alpha: Any,
):
    """dL_ij / dq_k."""
    if i == j:
        return _sigmoid(lz[s, b, i] + alpha) * ljz[s, b, k, i]
    if i > j:
        return ljz[s, b, k, n + (i * (i - 1)) // 2 + j]
    return lz.dtype(0.0)


@wp.func
def _acc_chol_adjoint(
    lz: wp.array3d(dtype=Any),
    ljz: wp.array4d(dtype=Any),
    s: int,
    b: int,
    i: int,
    j: int,
    k: int,
    n: int,
    alpha: Any,
    adj_dl: Any,
    adj_lz_out: wp.array3d(dtype=Any),
    adj_ljz_out: wp.array4d(dtype=Any),
):
    """Accumulate the adjoint of dL_ij/dq_k into the raw head and its tangent."""
    if i == j:
        sg = _sigmoid(lz[s, b, i] + alpha)
        adj_ljz_out[s, b, k, i] = adj_ljz_out[s, b, k, i] + adj_dl * sg
        one = type(sg)(1.0)
        adj_lz_out[s, b, i] = adj_lz_out[s, b, i] + adj_dl * ljz[s, b, k, i] * sg * (one - sg)
    else:
        r = n + (i * (i - 1)) // 2 + j
        adj_ljz_out[s, b, k, r] = adj_ljz_out[s, b, k, r] + adj_dl


@wp.func
def _acc_l_adjoint(
    lz: wp.array3d(dtype=Any),
    s: int,
    b: int,
    i: int,
    j: int,
    n: int,
    alpha: Any,
    adj_l: Any,
    adj_lz_out: wp.array3d(dtype=Any),
):
    """Accumulate the adjoint of L_ij into the raw head."""
    if i == j:
        adj_lz_out[s, b, i] = adj_lz_out[s, b, i] + adj_l * _sigmoid(lz[s, b, i] + alpha)
    else:
        r = n + (i * (i - 1)) // 2 + j
        adj_lz_out[s, b, r] = adj_lz_out[s, b, r] + adj_l


@wp.func
def _chol_factor_h(
    lz: wp.array3d(dtype=Any),
    s: int,
    b: int,
    n: int,
    alpha: Any,
    eps: Any,
    ch_ws: wp.array4d(dtype=Any),
):
    """Cholesky factor C of H = L L^T + eps I into ch_ws[s, b] (lower triangle)."""
    for j in range(n):
        for i in range(j, n):
            hij = lz.dtype(0.0)
            for k in range(j + 1):
                hij = hij + _chol_l(lz, s, b, i, k, n, alpha, eps) * _chol_l(lz, s, b, j, k, n, alpha, eps)
            if i == j:
                hij = hij + eps
            for k in range(j):
                hij = hij - ch_ws[s, b, i, k] * ch_ws[s, b, j, k]
            if i == j:
                ch_ws[s, b, j, j] = wp.sqrt(hij)
            else:
                ch_ws[s, b, i, j] = hij / ch_ws[s, b, j, j]


@wp.func
def _chol_solve_row(
    ch_ws: wp.array4d(dtype=Any), s: int, b: int, n: int, vec_ws: wp.array4d(dtype=Any), row: int
):
    """vec_ws[s, b, row] <- (C C^T)^-1 vec_ws[s, b, row], in place."""
    for i in range(n):
        v = vec_ws[s, b, row, i]
        for k in range(i):
            v = v - ch_ws[s, b, i, k] * vec_ws[s, b, row, k]
        vec_ws[s, b, row, i] = v / ch_ws[s, b, i, i]
    for ii in range(n):
        i = n - 1 - ii
        v = vec_ws[s, b, row, i]
        for k in range(i + 1, n):
            v = v - ch_ws[s, b, k, i] * vec_ws[s, b, row, k]
        vec_ws[s, b, row, i] = v / ch_ws[s, b, i, i]


@wp.func
def _lt_times(
    lz: wp.array3d(dtype=Any),
    s: int,
    b: int,
    n: int,
    alpha: Any,
    eps: Any,
    x: wp.array3d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    row: int,
):
    """vec_ws[s, b, row] <- L^T x[s, b]."""
    for j in range(n):
        v = lz.dtype(0.0)
        for i in range(j, n):
            v = v + _chol_l(lz, s, b, i, j, n, alpha, eps) * x[s, b, i]
        vec_ws[s, b, row, j] = v


@wp.func
def _lag_setup(
    lz: wp.array3d(dtype=Any),
    ljz: wp.array4d(dtype=Any),
    s: int,
    b: int,
    n: int,
    alpha: Any,
    eps: Any,
    qd: wp.array3d(dtype=Any),
    ld_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
):
    """Ld = dL/dt = sum_k dL/dq_k qd_k into ld_ws; u = L^T qd (row 0); w = Ld^T qd (row 1)."""
    for i in range(n):
        for j in range(n):
            v = lz.dtype(0.0)
            if j <= i:
                for k in range(n):
                    v = v + _chol_dl(lz, ljz, s, b, i, j, k, n, alpha) * qd[s, b, k]
            ld_ws[s, b, i, j] = v
    _lt_times(lz, s, b, n, alpha, eps, qd, vec_ws, 0)
    for j in range(n):
        v = lz.dtype(0.0)
        for i in range(j, n):
            v = v + ld_ws[s, b, i, j] * qd[s, b, i]
        vec_ws[s, b, 1, j] = v


@wp.func
def _lag_coriolis(
    lz: wp.array3d(dtype=Any),
    ljz: wp.array4d(dtype=Any),
    s: int,
    b: int,
    i: int,
    n: int,
    alpha: Any,
    eps: Any,
    qd: wp.array3d(dtype=Any),
    ld_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
):
    """c_i = (Ld u + L w)_i - sum_{a>=c} dL_ac/dq_i qd_a u_c (after _lag_setup)."""
    c = lz.dtype(0.0)
    for j in range(i + 1):
        c = (
            c
            + ld_ws[s, b, i, j] * vec_ws[s, b, 0, j]
            + _chol_l(lz, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 1, j]
        )
    for a in range(n):
        for cc in range(a + 1):
            c = c - _chol_dl(lz, ljz, s, b, a, cc, i, n, alpha) * qd[s, b, a] * vec_ws[s, b, 0, cc]
    return c


@wp.kernel
def lag_decomposition_kernel(
    lz_in: wp.array3d(dtype=Any),
    ljz_in: wp.array4d(dtype=Any),
    vjz_in: wp.array4d(dtype=Any),
    v_row: int,
    hyper_in: wp.array(dtype=Any),
    qd_in: wp.array3d(dtype=Any),
    qdd_in: wp.array3d(dtype=Any),
    ld_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    hqdd_out: wp.array3d(dtype=Any),
    c_out: wp.array3d(dtype=Any),
    g_out: wp.array3d(dtype=Any),
    tau_out: wp.array3d(dtype=Any),
):
    """Inverse model tau = H qdd + c + g and its parts, each [S, B, n]; thread per (s, b)."""
    s, b = wp.tid()
    n = qd_in.shape[2]
    alpha = hyper_in[0]
    eps = hyper_in[1]
    _lag_setup(lz_in, ljz_in, s, b, n, alpha, eps, qd_in, ld_ws, vec_ws)
    _lt_times(lz_in, s, b, n, alpha, eps, qdd_in, vec_ws, 2)
    for i in range(n):
        hq = eps * qdd_in[s, b, i]
        for j in range(i + 1):
            hq = hq + _chol_l(lz_in, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 2, j]
        c = _lag_coriolis(lz_in, ljz_in, s, b, i, n, alpha, eps, qd_in, ld_ws, vec_ws)
        g = vjz_in[s, b, i, v_row]
        hqdd_out[s, b, i] = hq
        c_out[s, b, i] = c
        g_out[s, b, i] = g
        tau_out[s, b, i] = hq + c + g


@wp.kernel
def lag_forward_kernel(
    lz_in: wp.array3d(dtype=Any),
    ljz_in: wp.array4d(dtype=Any),
    vjz_in: wp.array4d(dtype=Any),
    v_row: int,
    hyper_in: wp.array(dtype=Any),
    qd_in: wp.array3d(dtype=Any),
    tau_in: wp.array3d(dtype=Any),
    ld_ws: wp.array4d(dtype=Any),
    ch_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    qdd_out: wp.array3d(dtype=Any),
):
    """Forward model qdd = H^-1 (tau - c - g) by Cholesky solve; thread per (s, b)."""
    s, b = wp.tid()
    n = qd_in.shape[2]
    alpha = hyper_in[0]
    eps = hyper_in[1]
    _lag_setup(lz_in, ljz_in, s, b, n, alpha, eps, qd_in, ld_ws, vec_ws)
    for i in range(n):
        c = _lag_coriolis(lz_in, ljz_in, s, b, i, n, alpha, eps, qd_in, ld_ws, vec_ws)
        vec_ws[s, b, 6, i] = tau_in[s, b, i] - c - vjz_in[s, b, i, v_row]
    _chol_factor_h(lz_in, s, b, n, alpha, eps, ch_ws)
    _chol_solve_row(ch_ws, s, b, n, vec_ws, 6)
    for i in range(n):
        qdd_out[s, b, i] = vec_ws[s, b, 6, i]


@wp.func
def _lag_inverse_adjoint(
    lz: wp.array3d(dtype=Any),
    ljz: wp.array4d(dtype=Any),
    s: int,
    b: int,
    n: int,
    alpha: Any,
    eps: Any,
    v_row: int,
    qd: wp.array3d(dtype=Any),
    qdd: wp.array3d(dtype=Any),
    want_qdd: int,
    ld_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    adj_lz_out: wp.array3d(dtype=Any),
    adj_ljz_out: wp.array4d(dtype=Any),
    adj_vjz_out: wp.array4d(dtype=Any),
    adj_qd_out: wp.array3d(dtype=Any),
    adj_qdd_out: wp.array3d(dtype=Any),
):
    """Adjoint of tau = H qdd + c + g for a = vec_ws row 3 (= adj_tau); accumulates into adj_*."""
    zero = lz.dtype(0.0)
    _lag_setup(lz, ljz, s, b, n, alpha, eps, qd, ld_ws, vec_ws)
    _lt_times(lz, s, b, n, alpha, eps, qdd, vec_ws, 2)
    for j in range(n):  # La = L^T a (row 4)
        v = zero
        for i in range(j, n):
            v = v + _chol_l(lz, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 3, i]
        vec_ws[s, b, 4, j] = v
    for j in range(n):  # adj_u = Ld^T a - sum_k a_k sum_i dL_ij/dq_k qd_i (row 5)
        v = zero
        for i in range(j, n):
            v = v + vec_ws[s, b, 3, i] * ld_ws[s, b, i, j]
            for k in range(n):
                v = v - vec_ws[s, b, 3, k] * _chol_dl(lz, ljz, s, b, i, j, k, n, alpha) * qd[s, b, i]
        vec_ws[s, b, 5, j] = v
    for i in range(n):
        ai = vec_ws[s, b, 3, i]
        qdi = qd[s, b, i]
        aq = zero  # adj_qd_i, direct terms
        for j in range(i + 1):
            uj = vec_ws[s, b, 0, j]
            laj = vec_ws[s, b, 4, j]
            adj_l = ai * vec_ws[s, b, 2, j] + qdd[s, b, i] * laj + ai * vec_ws[s, b, 1, j]
            adj_l = adj_l + qdi * vec_ws[s, b, 5, j]
            _acc_l_adjoint(lz, s, b, i, j, n, alpha, adj_l, adj_lz_out)
            adj_ld = ai * uj + qdi * laj
            for k in range(n):
                dl = _chol_dl(lz, ljz, s, b, i, j, k, n, alpha)
                adj_dl = adj_ld * qd[s, b, k] - vec_ws[s, b, 3, k] * qdi * uj
                _acc_chol_adjoint(lz, ljz, s, b, i, j, k, n, alpha, adj_dl, adj_lz_out, adj_ljz_out)
                adj_qd_out[s, b, k] = adj_qd_out[s, b, k] + adj_ld * dl
                aq = aq - vec_ws[s, b, 3, k] * dl * uj
            aq = aq + _chol_l(lz, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 5, j] + ld_ws[s, b, i, j] * laj
        adj_qd_out[s, b, i] = adj_qd_out[s, b, i] + aq
        adj_vjz_out[s, b, i, v_row] = adj_vjz_out[s, b, i, v_row] + ai
        if want_qdd != 0:
            hq = eps * ai
            for j in range(i + 1):
                hq = hq + _chol_l(lz, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 4, j]
            adj_qdd_out[s, b, i] = adj_qdd_out[s, b, i] + hq


@wp.kernel
def lag_inverse_bwd_kernel(
    lz_in: wp.array3d(dtype=Any),
    ljz_in: wp.array4d(dtype=Any),
    v_row: int,
    hyper_in: wp.array(dtype=Any),
    qd_in: wp.array3d(dtype=Any),
    qdd_in: wp.array3d(dtype=Any),
    adj_tau_in: wp.array3d(dtype=Any),
    ld_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    adj_lz_out: wp.array3d(dtype=Any),
    adj_ljz_out: wp.array4d(dtype=Any),
    adj_vjz_out: wp.array4d(dtype=Any),
    adj_qd_out: wp.array3d(dtype=Any),
    adj_qdd_out: wp.array3d(dtype=Any),
):
    """Adjoint of the inverse model w.r.t. the head outputs, qd and qdd; thread per (s, b)."""
    s, b = wp.tid()
    n = qd_in.shape[2]
    for i in range(n):
        vec_ws[s, b, 3, i] = adj_tau_in[s, b, i]
    _lag_inverse_adjoint(
        lz_in, ljz_in, s, b, n, hyper_in[0], hyper_in[1], v_row, qd_in, qdd_in, 1, ld_ws, vec_ws,
        adj_lz_out, adj_ljz_out, adj_vjz_out, adj_qd_out, adj_qdd_out,
    )  # fmt: skip


@wp.kernel
def lag_forward_bwd_kernel(
    lz_in: wp.array3d(dtype=Any),
    ljz_in: wp.array4d(dtype=Any),
    v_row: int,
    hyper_in: wp.array(dtype=Any),
    qd_in: wp.array3d(dtype=Any),
    qdd_in: wp.array3d(dtype=Any),
    adj_qdd_in: wp.array3d(dtype=Any),
    ld_ws: wp.array4d(dtype=Any),
    ch_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    adj_lz_out: wp.array3d(dtype=Any),
    adj_ljz_out: wp.array4d(dtype=Any),
    adj_vjz_out: wp.array4d(dtype=Any),
    adj_qd_out: wp.array3d(dtype=Any),
    adj_tau_out: wp.array3d(dtype=Any),
):
    """Adjoint of the forward model (qdd_in is its output): lambda = H^-1 adj_qdd, adj_tau += lambda,
    and the inverse-model adjoint with adj_tau = -lambda at (qd, qdd)."""
    s, b = wp.tid()
    n = qd_in.shape[2]
    alpha = hyper_in[0]
    eps = hyper_in[1]
    _chol_factor_h(lz_in, s, b, n, alpha, eps, ch_ws)
    for i in range(n):
        vec_ws[s, b, 6, i] = adj_qdd_in[s, b, i]
    _chol_solve_row(ch_ws, s, b, n, vec_ws, 6)
    for i in range(n):
        lam = vec_ws[s, b, 6, i]
        adj_tau_out[s, b, i] = adj_tau_out[s, b, i] + lam
        vec_ws[s, b, 3, i] = -lam
    _lag_inverse_adjoint(
        lz_in, ljz_in, s, b, n, alpha, eps, v_row, qd_in, qdd_in, 0, ld_ws, vec_ws,
        adj_lz_out, adj_ljz_out, adj_vjz_out, adj_qd_out, adj_qd_out,
    )  # fmt: skip


# ----------------------------------------------------------------------------- Hamiltonian
@wp.kernel
def ham_forward_kernel(
    lz_in: wp.array3d(dtype=Any),
    ljz_in: wp.array4d(dtype=Any),
    vjz_in: wp.array4d(dtype=Any),
    v_row: int,
    hyper_in: wp.array(dtype=Any),
    p_in: wp.array3d(dtype=Any),
    tau_in: wp.array3d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    qdot_out: wp.array3d(dtype=Any),
    pdot_out: wp.array3d(dtype=Any),
):
    """Hamilton's equations with H^-1 = L L^T + eps I: qdot = H^-1 p,
    pdot = tau - dV/dq - 1/2 p^T dH^-1/dq p; thread per (s, b)."""
    s, b = wp.tid()
    n = p_in.shape[2]
    alpha = hyper_in[0]
    eps = hyper_in[1]
    _lt_times(lz_in, s, b, n, alpha, eps, p_in, vec_ws, 0)
    for k in range(n):
        qv = eps * p_in[s, b, k]
        for j in range(k + 1):
            qv = qv + _chol_l(lz_in, s, b, k, j, n, alpha, eps) * vec_ws[s, b, 0, j]
        y = lz_in.dtype(0.0)
        for i in range(n):
            for j in range(i + 1):
                y = y + _chol_dl(lz_in, ljz_in, s, b, i, j, k, n, alpha) * p_in[s, b, i] * vec_ws[s, b, 0, j]
        qdot_out[s, b, k] = qv
        pdot_out[s, b, k] = tau_in[s, b, k] - vjz_in[s, b, k, v_row] - y


@wp.kernel
def ham_forward_bwd_kernel(
    lz_in: wp.array3d(dtype=Any),
    ljz_in: wp.array4d(dtype=Any),
    v_row: int,
    hyper_in: wp.array(dtype=Any),
    p_in: wp.array3d(dtype=Any),
    adj_qdot_in: wp.array3d(dtype=Any),
    adj_pdot_in: wp.array3d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    adj_lz_out: wp.array3d(dtype=Any),
    adj_ljz_out: wp.array4d(dtype=Any),
    adj_vjz_out: wp.array4d(dtype=Any),
    adj_p_out: wp.array3d(dtype=Any),
    adj_tau_out: wp.array3d(dtype=Any),
):
    """Adjoint of ham_forward_kernel; accumulates into adj_*; thread per (s, b)."""
    s, b = wp.tid()
    n = p_in.shape[2]
    alpha = hyper_in[0]
    eps = hyper_in[1]
    zero = p_in.dtype(0.0)
    _lt_times(lz_in, s, b, n, alpha, eps, p_in, vec_ws, 0)  # u = L^T p
    _lt_times(lz_in, s, b, n, alpha, eps, adj_qdot_in, vec_ws, 4)  # L^T adj_qdot
    for j in range(n):  # adj_u (row 5)
        v = vec_ws[s, b, 4, j]
        for i in range(j, n):
            for k in range(n):
                v = (
                    v
                    - adj_pdot_in[s, b, k] * _chol_dl(lz_in, ljz_in, s, b, i, j, k, n, alpha) * p_in[s, b, i]
                )
        vec_ws[s, b, 5, j] = v
    for i in range(n):
        pi = p_in[s, b, i]
        ap = eps * adj_qdot_in[s, b, i]
        for j in range(i + 1):
            uj = vec_ws[s, b, 0, j]
            adj_l = adj_qdot_in[s, b, i] * uj + pi * vec_ws[s, b, 5, j]
            _acc_l_adjoint(lz_in, s, b, i, j, n, alpha, adj_l, adj_lz_out)
            ap = ap + _chol_l(lz_in, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 5, j]
            for k in range(n):
                ak = adj_pdot_in[s, b, k]
                adj_dl = -ak * pi * uj
                _acc_chol_adjoint(lz_in, ljz_in, s, b, i, j, k, n, alpha, adj_dl, adj_lz_out, adj_ljz_out)
                ap = ap - ak * _chol_dl(lz_in, ljz_in, s, b, i, j, k, n, alpha) * uj
        adj_p_out[s, b, i] = adj_p_out[s, b, i] + ap
        ai = adj_pdot_in[s, b, i]
        adj_tau_out[s, b, i] = adj_tau_out[s, b, i] + ai
        adj_vjz_out[s, b, i, v_row] = adj_vjz_out[s, b, i, v_row] + zero - ai


# ----------------------------------------------------------------------------- matrices, energy
@wp.kernel
def pd_matrix_energy_kernel(
    lz_in: wp.array3d(dtype=Any),
    vz_in: wp.array3d(dtype=Any),
    v_row: int,
    hyper_in: wp.array(dtype=Any),
    v_in: wp.array3d(dtype=Any),
    m_out: wp.array4d(dtype=Any),
    t_out: wp.array2d(dtype=Any),
    pot_out: wp.array2d(dtype=Any),
):
    """M = L L^T + eps I [S,B,n,n] (H for DeLaN, H^-1 for HNN), T = 1/2 v^T M v, V; per (s, b)."""
    s, b = wp.tid()
    n = v_in.shape[2]
    alpha = hyper_in[0]
    eps = hyper_in[1]
    t = lz_in.dtype(0.0)
    for i in range(n):
        vi = v_in[s, b, i]
        t = t + eps * vi * vi
        for j in range(n):
            mij = lz_in.dtype(0.0)
            for k in range(wp.min(i, j) + 1):
                mij = mij + _chol_l(lz_in, s, b, i, k, n, alpha, eps) * _chol_l(
                    lz_in, s, b, j, k, n, alpha, eps
                )
            if i == j:
                mij = mij + eps
            m_out[s, b, i, j] = mij
    for j in range(n):
        u = lz_in.dtype(0.0)
        for i in range(j, n):
            u = u + _chol_l(lz_in, s, b, i, j, n, alpha, eps) * v_in[s, b, i]
        t = t + u * u
    t_out[s, b] = lz_in.dtype(0.5) * t
    pot_out[s, b] = vz_in[s, b, v_row]


# ----------------------------------------------------------------------------- element-wise
@wp.kernel
def axpy_kernel(
    x_in: wp.array3d(dtype=Any), k_in: wp.array3d(dtype=Any), h: Any, y_out: wp.array3d(dtype=Any)
):
    """y = x + h k, element-wise over [S, B, n] (views allowed)."""
    s, b, j = wp.tid()
    y_out[s, b, j] = x_in[s, b, j] + h * k_in[s, b, j]


@wp.kernel
def accumulate_kernel(x_in: wp.array3d(dtype=Any), h: Any, y_inout: wp.array3d(dtype=Any)):
    """y += h x, element-wise (the adjoint of axpy); y_inout is read and written."""
    s, b, j = wp.tid()
    y_inout[s, b, j] = y_inout[s, b, j] + h * x_in[s, b, j]


@wp.kernel
def rk4_combine_kernel(
    x_in: wp.array3d(dtype=Any),
    k1_in: wp.array3d(dtype=Any),
    k2_in: wp.array3d(dtype=Any),
    k3_in: wp.array3d(dtype=Any),
    k4_in: wp.array3d(dtype=Any),
    h: Any,
    y_out: wp.array3d(dtype=Any),
):
    """y = x + h/6 (k1 + 2 k2 + 2 k3 + k4)."""
    s, b, j = wp.tid()
    two = x_in.dtype(2.0)
    ksum = k1_in[s, b, j] + two * k2_in[s, b, j] + two * k3_in[s, b, j] + k4_in[s, b, j]
    y_out[s, b, j] = x_in[s, b, j] + h / x_in.dtype(6.0) * ksum


ALL_KERNELS = (
    features_blk_fwd_kernel,
    features_blk_bwd_kernel,
    dense_blk_fwd_kernel,
    act_blk_bwd_kernel,
    dense_blk_bwd_input_kernel,
    dense_blk_bwd_weights_kernel,
    unpack_blk_kernel,
    pack_blk_kernel,
    lag_decomposition_kernel,
    lag_forward_kernel,
    lag_inverse_bwd_kernel,
    lag_forward_bwd_kernel,
    ham_forward_kernel,
    ham_forward_bwd_kernel,
    pd_matrix_energy_kernel,
    axpy_kernel,
    accumulate_kernel,
    rk4_combine_kernel,
)


def lane_vector(scalar: Any) -> Any:
    """The lane-vector type (LANES states) of a scalar type."""
    return wp.types.vector(length=LANES, dtype=scalar)


def _concrete(label: str, arg_type: Any, scalar: Any) -> Any:
    if isinstance(arg_type, wp.array) and arg_type.dtype is Any:
        dtype = lane_vector(scalar) if "_blk_" in label else scalar
        return wp.array(dtype=dtype, ndim=arg_type.ndim)
    if arg_type is Any:
        return scalar
    return arg_type


def _make_overloads() -> dict[Any, dict[str, wp.Kernel]]:
    table: dict[Any, dict[str, wp.Kernel]] = {}
    for scalar in (wp.float32, wp.float64):
        table[scalar] = {}
        for kern in ALL_KERNELS:
            types = {a.label: _concrete(a.label, a.type, scalar) for a in kern.adj.args}
            table[scalar][kern.key] = wp.overload(kern, types)
    return table


OVERLOADS = _make_overloads()


def kernel_for(name: str, scalar: Any) -> wp.Kernel:
    """The float32 or float64 overload of a kernel of this module (by its function name)."""
    return OVERLOADS[scalar][name]
