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
rows ``n..m-1`` the strict lower triangle row by row. ``hyper_in = [alpha, eps]``. The per-state
head array that holds ``l`` ends with ``2 n`` cached rows (``L_ii``, then ``sigmoid(l_i + alpha)``),
written by ``unpack_blk_kernel``, so the dynamics kernels evaluate no exp / log.
Top-level workspace ``vec_ws [S, B, 7, n]`` rows: 0 u, 1 w, 2 s, 3 a, 4 La, 5 adj_u, 6 r / lambda.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from warp_kernels.fastmath import sigmoid_fast, softplus_fast, softplus_slope, tanh_fast

# CPU compile flags: Warp's defaults (host features, raised inlining thresholds) minus its
# ``-slp-recursion-max-depth=4`` cap (with LLVM's default depth, rollouts measured ~20 % faster
# end to end and the training step ~10 % slower: the 4 x 4 weight-gradient tile vectorises
# worse), plus: contract a * b + c into FMAs across Warp's operator calls (off by
# default), and let LLVM use 512-bit vectors (it prefers 256 otherwise): a 16-lane float32 block
# is then one AVX-512 register. Part of the module hash, so changing them recompiles.
CPU_FLAGS = (
    "-march=native -mllvm=-inline-threshold=9000 -mllvm=-inline-cold-callsite-threshold=3000"
    " -ffp-contract=fast -mprefer-vector-width=512"
)
wp.set_module_options({"enable_backward": False, "cpu_compiler_flags": CPU_FLAGS})

ACT_IDENTITY = 0
ACT_SOFTPLUS = 1
ACT_TANH = 2
VEC_WS_ROWS = 7
ROWS_PER_THREAD = 4  # rows per thread in dense_blk_bwd_input/weights kernels (hard-coded there)
FWD_ROWS = 8  # output rows per thread in dense_blk_fwd_kernel (hard-coded there)
WGRAD_CHUNK = 8  # lane blocks per thread in dense_blk_bwd_weights_kernel (128 states)
LANES = 16  # states per lane vector in the network kernels (AVX-512: 16 float32)


# ----------------------------------------------------------------------------- scalar helpers
@wp.func
def _softplus(x: Any):
    return softplus_fast(x)


@wp.func
def _sigmoid(x: Any):
    return sigmoid_fast(x)


# ----------------------------------------------------------------------------- lane-vector helpers
@wp.func
def _act_slope_vec(z: Any, kind: int):
    """(act(z), act'(z)) lane-wise; the branch on kind is hoisted out of the lane loop and the
    float32 maths is branch-free (``fastmath``), so the loop vectorises across the lanes."""
    h = z
    d = z
    one = z.dtype(1.0)
    if kind == 1:
        for lane in range(wp.static(LANES)):
            a, da = softplus_slope(z[lane])
            h[lane] = a
            d[lane] = da
    elif kind == 2:
        for lane in range(wp.static(LANES)):
            t = tanh_fast(z[lane])
            h[lane] = t
            d[lane] = one - t * t
    else:
        for lane in range(wp.static(LANES)):
            d[lane] = one
    return h, d


@wp.func
def _slope_curv_vec(z: Any, kind: int):
    """(act'(z), act''(z)) lane-wise (see _act_slope_vec)."""
    d = z
    c = z
    one = z.dtype(1.0)
    if kind == 1:
        for lane in range(wp.static(LANES)):
            _, r = softplus_slope(z[lane])
            d[lane] = r
            c[lane] = r * (one - r)
    elif kind == 2:
        for lane in range(wp.static(LANES)):
            t = tanh_fast(z[lane])
            dt = one - t * t
            d[lane] = dt
            c[lane] = z.dtype(-2.0) * t * dt
    else:
        for lane in range(wp.static(LANES)):
            d[lane] = one
            c[lane] = z.dtype(0.0)
    return d, c


# ----------------------------------------------------------------------------- features
@wp.func
def _features_block(
    s: int,
    blk: int,
    wb: int,
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    ones_blk_in: wp.array(dtype=Any),
    x_blk_out: wp.array3d(dtype=Any),
    jx_blk_out: wp.array4d(dtype=Any),
):
    """Features of lane block blk of seed s (see features_blk_fwd_kernel), written to block wb."""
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
            jx_blk_out[s, wb, k, f] = zero
        if sincos_in[j] != 0:
            sv = zero
            cv = zero
            for lane in range(wp.static(LANES)):
                sv[lane] = wp.sin(qv[lane])
                cv[lane] = wp.cos(qv[lane])
            for k in range(n):
                jx_blk_out[s, wb, k, f + 1] = zero
            x_blk_out[s, wb, f] = sv
            x_blk_out[s, wb, f + 1] = cv
            jx_blk_out[s, wb, j, f] = cv
            jx_blk_out[s, wb, j, f + 1] = -sv
            f = f + 2
        else:
            x_blk_out[s, wb, f] = qv
            jx_blk_out[s, wb, j, f] = one
            f = f + 1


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
    _features_block(s, blk, blk, q_in, sincos_in, ones_blk_in, x_blk_out, jx_blk_out)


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


@wp.func
def _dense_group(
    s: int,
    blk: int,
    og: int,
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
    """Output rows 8 og .. 8 og + 7 of one dense layer for lane block blk of seed s."""
    rows = w_in.shape[1]
    n_in = w_in.shape[2]
    n = jh_blk_in.shape[2]
    o0 = og * 8
    o1 = wp.min(o0 + 1, rows - 1)
    o2 = wp.min(o0 + 2, rows - 1)
    o3 = wp.min(o0 + 3, rows - 1)
    o4 = wp.min(o0 + 4, rows - 1)
    o5 = wp.min(o0 + 5, rows - 1)
    o6 = wp.min(o0 + 6, rows - 1)
    o7 = wp.min(o0 + 7, rows - 1)
    one = ones_blk_in[0]
    z0 = b_in[s, o0] * one
    z1 = b_in[s, o1] * one
    z2 = b_in[s, o2] * one
    z3 = b_in[s, o3] * one
    z4 = b_in[s, o4] * one
    z5 = b_in[s, o5] * one
    z6 = b_in[s, o6] * one
    z7 = b_in[s, o7] * one
    for i in range(n_in):
        hv = h_blk_in[s, blk, i]
        z0 = z0 + w_in[s, o0, i] * hv
        z1 = z1 + w_in[s, o1, i] * hv
        z2 = z2 + w_in[s, o2, i] * hv
        z3 = z3 + w_in[s, o3, i] * hv
        z4 = z4 + w_in[s, o4, i] * hv
        z5 = z5 + w_in[s, o5, i] * hv
        z6 = z6 + w_in[s, o6, i] * hv
        z7 = z7 + w_in[s, o7, i] * hv
    d0 = _store_value(o0, z0, act_out, s, blk, rows, z_blk_out, h_blk_out)
    d1 = _store_value(o0 + 1, z1, act_out, s, blk, rows, z_blk_out, h_blk_out)
    d2 = _store_value(o0 + 2, z2, act_out, s, blk, rows, z_blk_out, h_blk_out)
    d3 = _store_value(o0 + 3, z3, act_out, s, blk, rows, z_blk_out, h_blk_out)
    d4 = _store_value(o0 + 4, z4, act_out, s, blk, rows, z_blk_out, h_blk_out)
    d5 = _store_value(o0 + 5, z5, act_out, s, blk, rows, z_blk_out, h_blk_out)
    d6 = _store_value(o0 + 6, z6, act_out, s, blk, rows, z_blk_out, h_blk_out)
    d7 = _store_value(o0 + 7, z7, act_out, s, blk, rows, z_blk_out, h_blk_out)
    for k in range(n):
        a0 = wp.cw_mul(one, one) * w_in.dtype(0.0)
        a1 = wp.cw_mul(one, one) * w_in.dtype(0.0)
        a2 = wp.cw_mul(one, one) * w_in.dtype(0.0)
        a3 = wp.cw_mul(one, one) * w_in.dtype(0.0)
        a4 = wp.cw_mul(one, one) * w_in.dtype(0.0)
        a5 = wp.cw_mul(one, one) * w_in.dtype(0.0)
        a6 = wp.cw_mul(one, one) * w_in.dtype(0.0)
        a7 = wp.cw_mul(one, one) * w_in.dtype(0.0)
        for i in range(n_in):
            jv = jh_blk_in[s, blk, k, i]
            a0 = a0 + w_in[s, o0, i] * jv
            a1 = a1 + w_in[s, o1, i] * jv
            a2 = a2 + w_in[s, o2, i] * jv
            a3 = a3 + w_in[s, o3, i] * jv
            a4 = a4 + w_in[s, o4, i] * jv
            a5 = a5 + w_in[s, o5, i] * jv
            a6 = a6 + w_in[s, o6, i] * jv
            a7 = a7 + w_in[s, o7, i] * jv
        _store_tangent(o0, d0, a0, k, s, blk, rows, jz_blk_out, jh_blk_out)
        _store_tangent(o0 + 1, d1, a1, k, s, blk, rows, jz_blk_out, jh_blk_out)
        _store_tangent(o0 + 2, d2, a2, k, s, blk, rows, jz_blk_out, jh_blk_out)
        _store_tangent(o0 + 3, d3, a3, k, s, blk, rows, jz_blk_out, jh_blk_out)
        _store_tangent(o0 + 4, d4, a4, k, s, blk, rows, jz_blk_out, jh_blk_out)
        _store_tangent(o0 + 5, d5, a5, k, s, blk, rows, jz_blk_out, jh_blk_out)
        _store_tangent(o0 + 6, d6, a6, k, s, blk, rows, jz_blk_out, jh_blk_out)
        _store_tangent(o0 + 7, d7, a7, k, s, blk, rows, jz_blk_out, jh_blk_out)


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
    at once (lane vectors, so the C++ compiler vectorises) and FWD_ROWS = 8 output rows (each
    loaded input feeds eight FMAs; act and act' once per row); thread per (s, block, group).
    Rows past the end are clamped to the last row (computed, not stored)."""
    s, blk, og = wp.tid()
    _dense_group(
        s, blk, og, w_in, b_in, ones_blk_in, h_blk_in, jh_blk_in, act_out,
        z_blk_out, jz_blk_out, h_blk_out, jh_blk_out,
    )  # fmt: skip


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
    accumulate: int,
    adj_h_blk_out: wp.array3d(dtype=Any),
    adj_jh_blk_out: wp.array4d(dtype=Any),
):
    """adj_h (+)= W^T adj_z, adj_jh (+)= W^T adj_jz (accumulate = 0 overwrites, so the buffers
    need no zeroing), four inputs per thread (s, block, input group)."""
    s, blk, ig = wp.tid()
    n_out = w_in.shape[1]
    n_in = w_in.shape[2]
    n = adj_jz_blk_in.shape[2]
    i0 = ig * 4
    i1 = wp.min(i0 + 1, n_in - 1)
    i2 = wp.min(i0 + 2, n_in - 1)
    i3 = wp.min(i0 + 3, n_in - 1)
    zero = adj_z_blk_in[s, blk, 0] * w_in.dtype(0.0)
    u0 = zero + zero
    u1 = zero + zero
    u2 = zero + zero
    u3 = zero + zero
    if accumulate != 0:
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
        v0 = zero + zero
        v1 = zero + zero
        v2 = zero + zero
        v3 = zero + zero
        if accumulate != 0:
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


@wp.func
def _store_weight_adjoints(
    s: int,
    o: int,
    i0: int,
    one: Any,
    a0: Any,
    a1: Any,
    a2: Any,
    a3: Any,
    adj_w_out: wp.array3d(dtype=Any),
):
    """adj_W[s, o, i0 .. i0 + 3] += lane sums of a0 .. a3 (rows o >= rows and i >= n_in skipped)."""
    n_in = adj_w_out.shape[2]
    if o < adj_w_out.shape[1]:
        wp.atomic_add(adj_w_out, s, o, i0, wp.dot(a0, one))
        if i0 + 1 < n_in:
            wp.atomic_add(adj_w_out, s, o, i0 + 1, wp.dot(a1, one))
        if i0 + 2 < n_in:
            wp.atomic_add(adj_w_out, s, o, i0 + 2, wp.dot(a2, one))
        if i0 + 3 < n_in:
            wp.atomic_add(adj_w_out, s, o, i0 + 3, wp.dot(a3, one))


@wp.kernel
def dense_blk_bwd_weights_kernel(
    h_blk_in: wp.array3d(dtype=Any),
    jh_blk_in: wp.array4d(dtype=Any),
    ones_blk_in: wp.array(dtype=Any),
    adj_z_blk_in: wp.array3d(dtype=Any),
    adj_jz_blk_in: wp.array4d(dtype=Any),
    chunk_blocks: int,
    adj_w_out: wp.array3d(dtype=Any),
    adj_b_out: wp.array2d(dtype=Any),
):
    """adj_W += sum_b adj_z h^T + adj_jz jh^T, adj_b += sum_b adj_z, for a 4 x 4 tile of W (each
    loaded lane vector feeds four FMAs) over one chunk of chunk_blocks lane blocks (the chunk's
    activations stay in cache for all tiles); thread per (s, chunk, output group, input group),
    partial sums added atomically. Padding lanes carry zero adjoints, so they add nothing."""
    s, chunk, og, ig = wp.tid()
    rows = adj_w_out.shape[1]
    n_in = adj_w_out.shape[2]
    nblk = h_blk_in.shape[1]
    n = jh_blk_in.shape[2]
    o0 = og * 4
    o1 = wp.min(o0 + 1, rows - 1)
    o2 = wp.min(o0 + 2, rows - 1)
    o3 = wp.min(o0 + 3, rows - 1)
    i0 = ig * 4
    i1 = wp.min(i0 + 1, n_in - 1)
    i2 = wp.min(i0 + 2, n_in - 1)
    i3 = wp.min(i0 + 3, n_in - 1)
    one = ones_blk_in[0]
    zero = one * adj_w_out.dtype(0.0)
    c00 = wp.cw_mul(zero, one)
    c01 = wp.cw_mul(zero, one)
    c02 = wp.cw_mul(zero, one)
    c03 = wp.cw_mul(zero, one)
    c10 = wp.cw_mul(zero, one)
    c11 = wp.cw_mul(zero, one)
    c12 = wp.cw_mul(zero, one)
    c13 = wp.cw_mul(zero, one)
    c20 = wp.cw_mul(zero, one)
    c21 = wp.cw_mul(zero, one)
    c22 = wp.cw_mul(zero, one)
    c23 = wp.cw_mul(zero, one)
    c30 = wp.cw_mul(zero, one)
    c31 = wp.cw_mul(zero, one)
    c32 = wp.cw_mul(zero, one)
    c33 = wp.cw_mul(zero, one)
    b0 = wp.cw_mul(zero, one)
    b1 = wp.cw_mul(zero, one)
    b2 = wp.cw_mul(zero, one)
    b3 = wp.cw_mul(zero, one)
    blk0 = chunk * chunk_blocks
    blk1 = wp.min(blk0 + chunk_blocks, nblk)
    for blk in range(blk0, blk1):  # values: adj_z h^T
        a0 = adj_z_blk_in[s, blk, o0]
        a1 = adj_z_blk_in[s, blk, o1]
        a2 = adj_z_blk_in[s, blk, o2]
        a3 = adj_z_blk_in[s, blk, o3]
        x0 = h_blk_in[s, blk, i0]
        x1 = h_blk_in[s, blk, i1]
        x2 = h_blk_in[s, blk, i2]
        x3 = h_blk_in[s, blk, i3]
        c00 = c00 + wp.cw_mul(a0, x0)
        c01 = c01 + wp.cw_mul(a0, x1)
        c02 = c02 + wp.cw_mul(a0, x2)
        c03 = c03 + wp.cw_mul(a0, x3)
        c10 = c10 + wp.cw_mul(a1, x0)
        c11 = c11 + wp.cw_mul(a1, x1)
        c12 = c12 + wp.cw_mul(a1, x2)
        c13 = c13 + wp.cw_mul(a1, x3)
        c20 = c20 + wp.cw_mul(a2, x0)
        c21 = c21 + wp.cw_mul(a2, x1)
        c22 = c22 + wp.cw_mul(a2, x2)
        c23 = c23 + wp.cw_mul(a2, x3)
        c30 = c30 + wp.cw_mul(a3, x0)
        c31 = c31 + wp.cw_mul(a3, x1)
        c32 = c32 + wp.cw_mul(a3, x2)
        c33 = c33 + wp.cw_mul(a3, x3)
    for blk in range(blk0, blk1):  # tangents: adj_jz jh^T
        for k in range(n):
            a0 = adj_jz_blk_in[s, blk, k, o0]
            a1 = adj_jz_blk_in[s, blk, k, o1]
            a2 = adj_jz_blk_in[s, blk, k, o2]
            a3 = adj_jz_blk_in[s, blk, k, o3]
            x0 = jh_blk_in[s, blk, k, i0]
            x1 = jh_blk_in[s, blk, k, i1]
            x2 = jh_blk_in[s, blk, k, i2]
            x3 = jh_blk_in[s, blk, k, i3]
            c00 = c00 + wp.cw_mul(a0, x0)
            c01 = c01 + wp.cw_mul(a0, x1)
            c02 = c02 + wp.cw_mul(a0, x2)
            c03 = c03 + wp.cw_mul(a0, x3)
            c10 = c10 + wp.cw_mul(a1, x0)
            c11 = c11 + wp.cw_mul(a1, x1)
            c12 = c12 + wp.cw_mul(a1, x2)
            c13 = c13 + wp.cw_mul(a1, x3)
            c20 = c20 + wp.cw_mul(a2, x0)
            c21 = c21 + wp.cw_mul(a2, x1)
            c22 = c22 + wp.cw_mul(a2, x2)
            c23 = c23 + wp.cw_mul(a2, x3)
            c30 = c30 + wp.cw_mul(a3, x0)
            c31 = c31 + wp.cw_mul(a3, x1)
            c32 = c32 + wp.cw_mul(a3, x2)
            c33 = c33 + wp.cw_mul(a3, x3)
    _store_weight_adjoints(s, o0, i0, one, c00, c01, c02, c03, adj_w_out)
    _store_weight_adjoints(s, o0 + 1, i0, one, c10, c11, c12, c13, adj_w_out)
    _store_weight_adjoints(s, o0 + 2, i0, one, c20, c21, c22, c23, adj_w_out)
    _store_weight_adjoints(s, o0 + 3, i0, one, c30, c31, c32, c33, adj_w_out)
    if ig == 0:  # bias: its own loop (kept out of the FMA loop, where it spilled)
        for blk in range(blk0, blk1):
            b0 = b0 + adj_z_blk_in[s, blk, o0]
            b1 = b1 + adj_z_blk_in[s, blk, o1]
            b2 = b2 + adj_z_blk_in[s, blk, o2]
            b3 = b3 + adj_z_blk_in[s, blk, o3]
        wp.atomic_add(adj_b_out, s, o0, wp.dot(b0, one))
        if o0 + 1 < rows:
            wp.atomic_add(adj_b_out, s, o0 + 1, wp.dot(b1, one))
        if o0 + 2 < rows:
            wp.atomic_add(adj_b_out, s, o0 + 2, wp.dot(b2, one))
        if o0 + 3 < rows:
            wp.atomic_add(adj_b_out, s, o0 + 3, wp.dot(b3, one))


@wp.func
def _unpack_state(
    s: int,
    b: int,
    wb: int,
    z_blk_in: wp.array3d(dtype=Any),
    jz_blk_in: wp.array4d(dtype=Any),
    hyper_in: wp.array(dtype=Any),
    n_diag: int,
    z_out: wp.array3d(dtype=Any),
    jz_out: wp.array4d(dtype=Any),
):
    """Lane blocks [S, NB, rows] / [S, NB, n, rows] -> per-state [S, B, rows (+ 2 n_diag)] /
    [S, B, n, rows]. For a Cholesky head (n_diag = n) the value rows are followed by the cached
    diagonal L_ii = softplus(l_i + alpha) + eps and sigmoid(l_i + alpha) (see _chol_l).
    State b's lane block is read from block wb of the inputs."""
    lane = b - (b // LANES) * LANES
    n = jz_blk_in.shape[2]
    rows = jz_out.shape[3]
    for r in range(rows):
        z_out[s, b, r] = z_blk_in[s, wb, r][lane]
        for k in range(n):
            jz_out[s, b, k, r] = jz_blk_in[s, wb, k, r][lane]
    alpha = hyper_in[0]
    for i in range(n_diag):
        x = z_blk_in[s, wb, i][lane] + alpha
        z_out[s, b, rows + i] = _softplus(x) + hyper_in[1]
        z_out[s, b, rows + n_diag + i] = _sigmoid(x)


@wp.kernel
def unpack_blk_kernel(
    z_blk_in: wp.array3d(dtype=Any),
    jz_blk_in: wp.array4d(dtype=Any),
    hyper_in: wp.array(dtype=Any),
    n_diag: int,
    z_out: wp.array3d(dtype=Any),
    jz_out: wp.array4d(dtype=Any),
):
    """Per-state head rows from the lane blocks (see _unpack_state); thread per (s, b)."""
    s, b = wp.tid()
    _unpack_state(s, b, b // LANES, z_blk_in, jz_blk_in, hyper_in, n_diag, z_out, jz_out)


@wp.func
def _mlp2_block(
    s: int,
    blk: int,
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    ones_blk_in: wp.array(dtype=Any),
    hyper_in: wp.array(dtype=Any),
    n_diag: int,
    act: int,
    keep_blocks: int,
    w0_in: wp.array3d(dtype=Any),
    b0_in: wp.array2d(dtype=Any),
    w1_in: wp.array3d(dtype=Any),
    b1_in: wp.array2d(dtype=Any),
    wh_in: wp.array3d(dtype=Any),
    bh_in: wp.array2d(dtype=Any),
    x_blk_out: wp.array3d(dtype=Any),
    jx_blk_out: wp.array4d(dtype=Any),
    z0_blk_out: wp.array3d(dtype=Any),
    jz0_blk_out: wp.array4d(dtype=Any),
    h0_blk_out: wp.array3d(dtype=Any),
    jh0_blk_out: wp.array4d(dtype=Any),
    z1_blk_out: wp.array3d(dtype=Any),
    jz1_blk_out: wp.array4d(dtype=Any),
    h1_blk_out: wp.array3d(dtype=Any),
    jh1_blk_out: wp.array4d(dtype=Any),
    z2_blk_out: wp.array3d(dtype=Any),
    jz2_blk_out: wp.array4d(dtype=Any),
    h2_blk_out: wp.array3d(dtype=Any),
    jh2_blk_out: wp.array4d(dtype=Any),
    head_out: wp.array3d(dtype=Any),
    jhead_out: wp.array4d(dtype=Any),
):
    """Body of mlp2_blk_fwd_kernel for lane block blk of seed s."""
    wb = blk * keep_blocks
    _features_block(s, blk, wb, q_in, sincos_in, ones_blk_in, x_blk_out, jx_blk_out)
    for og in range((w0_in.shape[1] + FWD_ROWS - 1) // FWD_ROWS):
        _dense_group(
            s, wb, og, w0_in, b0_in, ones_blk_in, x_blk_out, jx_blk_out, act,
            z0_blk_out, jz0_blk_out, h0_blk_out, jh0_blk_out,
        )  # fmt: skip
    for og in range((w1_in.shape[1] + FWD_ROWS - 1) // FWD_ROWS):
        _dense_group(
            s, wb, og, w1_in, b1_in, ones_blk_in, h0_blk_out, jh0_blk_out, act,
            z1_blk_out, jz1_blk_out, h1_blk_out, jh1_blk_out,
        )  # fmt: skip
    for og in range((wh_in.shape[1] + FWD_ROWS - 1) // FWD_ROWS):
        _dense_group(
            s, wb, og, wh_in, bh_in, ones_blk_in, h1_blk_out, jh1_blk_out, 0,
            z2_blk_out, jz2_blk_out, h2_blk_out, jh2_blk_out,
        )  # fmt: skip
    nb = q_in.shape[1]
    for lane in range(LANES):
        b = blk * LANES + lane
        if b < nb:
            _unpack_state(s, b, wb, h2_blk_out, jh2_blk_out, hyper_in, n_diag, head_out, jhead_out)


@wp.kernel
def mlp2_blk_fwd_kernel(
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    ones_blk_in: wp.array(dtype=Any),
    hyper_in: wp.array(dtype=Any),
    n_diag: int,
    act: int,
    keep_blocks: int,
    w0_in: wp.array3d(dtype=Any),
    b0_in: wp.array2d(dtype=Any),
    w1_in: wp.array3d(dtype=Any),
    b1_in: wp.array2d(dtype=Any),
    wh_in: wp.array3d(dtype=Any),
    bh_in: wp.array2d(dtype=Any),
    x_blk_out: wp.array3d(dtype=Any),
    jx_blk_out: wp.array4d(dtype=Any),
    z0_blk_out: wp.array3d(dtype=Any),
    jz0_blk_out: wp.array4d(dtype=Any),
    h0_blk_out: wp.array3d(dtype=Any),
    jh0_blk_out: wp.array4d(dtype=Any),
    z1_blk_out: wp.array3d(dtype=Any),
    jz1_blk_out: wp.array4d(dtype=Any),
    h1_blk_out: wp.array3d(dtype=Any),
    jh1_blk_out: wp.array4d(dtype=Any),
    z2_blk_out: wp.array3d(dtype=Any),
    jz2_blk_out: wp.array4d(dtype=Any),
    h2_blk_out: wp.array3d(dtype=Any),
    jh2_blk_out: wp.array4d(dtype=Any),
    head_out: wp.array3d(dtype=Any),
    jhead_out: wp.array4d(dtype=Any),
):
    """A whole depth-2 network (features, two hidden layers, identity head, per-state head rows)
    for one lane block: the same outputs as features_blk_fwd + 3 x dense_blk_fwd + unpack_blk,
    in one launch, with the block's activations still in cache for the next layer; thread per
    (s, block). keep_blocks = 0 (CPU only, where the threads of a launch run one after another):
    every block reuses buffer block 0 (a forward-only pass: nothing kept for the adjoint, the
    working set stays in L1); 1: block blk's activations stay in buffer block blk."""
    s, blk = wp.tid()
    _mlp2_block(
        s, blk, q_in, sincos_in, ones_blk_in, hyper_in, n_diag, act, keep_blocks, w0_in, b0_in, w1_in,
        b1_in, wh_in, bh_in, x_blk_out, jx_blk_out, z0_blk_out, jz0_blk_out, h0_blk_out, jh0_blk_out,
        z1_blk_out, jz1_blk_out, h1_blk_out, jh1_blk_out, z2_blk_out, jz2_blk_out, h2_blk_out,
        jh2_blk_out, head_out, jhead_out,
    )  # fmt: skip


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
    """L_ij from the head (0 above the diagonal); the diagonal from the cache that
    unpack_blk_kernel appends to the head rows (alpha and eps are applied there)."""
    if i == j:
        return lz[s, b, lz.shape[2] - 2 * n + i]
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
        return lz[s, b, lz.shape[2] - n + i] * ljz[s, b, k, i]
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
        sg = lz[s, b, lz.shape[2] - n + i]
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
        adj_lz_out[s, b, i] = adj_lz_out[s, b, i] + adj_l * lz[s, b, lz.shape[2] - n + i]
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


@wp.func
def _lag_decomposition_state(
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
    s: int,
    b: int,
):
    """Inverse model tau = H qdd + c + g and its parts of state (s, b)."""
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
    _lag_decomposition_state(
        lz_in, ljz_in, vjz_in, v_row, hyper_in, qd_in, qdd_in, ld_ws, vec_ws, hqdd_out, c_out, g_out,
        tau_out, s, b,
    )  # fmt: skip


@wp.kernel
def mlp2_lag_decomposition_kernel(
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    ones_blk_in: wp.array(dtype=Any),
    hyper_in: wp.array(dtype=Any),
    n_diag: int,
    act: int,
    keep_blocks: int,
    w0_in: wp.array3d(dtype=Any),
    b0_in: wp.array2d(dtype=Any),
    w1_in: wp.array3d(dtype=Any),
    b1_in: wp.array2d(dtype=Any),
    wh_in: wp.array3d(dtype=Any),
    bh_in: wp.array2d(dtype=Any),
    x_blk_out: wp.array3d(dtype=Any),
    jx_blk_out: wp.array4d(dtype=Any),
    z0_blk_out: wp.array3d(dtype=Any),
    jz0_blk_out: wp.array4d(dtype=Any),
    h0_blk_out: wp.array3d(dtype=Any),
    jh0_blk_out: wp.array4d(dtype=Any),
    z1_blk_out: wp.array3d(dtype=Any),
    jz1_blk_out: wp.array4d(dtype=Any),
    h1_blk_out: wp.array3d(dtype=Any),
    jh1_blk_out: wp.array4d(dtype=Any),
    z2_blk_out: wp.array3d(dtype=Any),
    jz2_blk_out: wp.array4d(dtype=Any),
    h2_blk_out: wp.array3d(dtype=Any),
    jh2_blk_out: wp.array4d(dtype=Any),
    head_out: wp.array3d(dtype=Any),
    jhead_out: wp.array4d(dtype=Any),
    v_row: int,
    qd_in: wp.array3d(dtype=Any),
    qdd_in: wp.array3d(dtype=Any),
    ld_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    hqdd_out: wp.array3d(dtype=Any),
    c_out: wp.array3d(dtype=Any),
    g_out: wp.array3d(dtype=Any),
    tau_out: wp.array3d(dtype=Any),
):
    """Shared-trunk depth-2 DeLaN inverse model in one launch (mlp2_blk_fwd_kernel for the block,
    then lag_decomposition_kernel for each of its states); per (s, block)."""
    s, blk = wp.tid()
    _mlp2_block(
        s, blk, q_in, sincos_in, ones_blk_in, hyper_in, n_diag, act, keep_blocks, w0_in, b0_in, w1_in,
        b1_in, wh_in, bh_in, x_blk_out, jx_blk_out, z0_blk_out, jz0_blk_out, h0_blk_out, jh0_blk_out,
        z1_blk_out, jz1_blk_out, h1_blk_out, jh1_blk_out, z2_blk_out, jz2_blk_out, h2_blk_out,
        jh2_blk_out, head_out, jhead_out,
    )  # fmt: skip
    nb = q_in.shape[1]
    for lane in range(LANES):
        b = blk * LANES + lane
        if b < nb:
            _lag_decomposition_state(
                head_out, jhead_out, jhead_out, v_row, hyper_in, qd_in, qdd_in, ld_ws, vec_ws,
                hqdd_out, c_out, g_out, tau_out, s, b,
            )  # fmt: skip


@wp.func
def _lag_forward_state(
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
    s: int,
    b: int,
):
    """Forward model qdd = H^-1 (tau - c - g) of state (s, b) by Cholesky solve."""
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
    _lag_forward_state(
        lz_in, ljz_in, vjz_in, v_row, hyper_in, qd_in, tau_in, ld_ws, ch_ws, vec_ws, qdd_out, s, b
    )


@wp.kernel
def mlp2_lag_forward_kernel(
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    ones_blk_in: wp.array(dtype=Any),
    hyper_in: wp.array(dtype=Any),
    n_diag: int,
    act: int,
    keep_blocks: int,
    w0_in: wp.array3d(dtype=Any),
    b0_in: wp.array2d(dtype=Any),
    w1_in: wp.array3d(dtype=Any),
    b1_in: wp.array2d(dtype=Any),
    wh_in: wp.array3d(dtype=Any),
    bh_in: wp.array2d(dtype=Any),
    x_blk_out: wp.array3d(dtype=Any),
    jx_blk_out: wp.array4d(dtype=Any),
    z0_blk_out: wp.array3d(dtype=Any),
    jz0_blk_out: wp.array4d(dtype=Any),
    h0_blk_out: wp.array3d(dtype=Any),
    jh0_blk_out: wp.array4d(dtype=Any),
    z1_blk_out: wp.array3d(dtype=Any),
    jz1_blk_out: wp.array4d(dtype=Any),
    h1_blk_out: wp.array3d(dtype=Any),
    jh1_blk_out: wp.array4d(dtype=Any),
    z2_blk_out: wp.array3d(dtype=Any),
    jz2_blk_out: wp.array4d(dtype=Any),
    h2_blk_out: wp.array3d(dtype=Any),
    jh2_blk_out: wp.array4d(dtype=Any),
    head_out: wp.array3d(dtype=Any),
    jhead_out: wp.array4d(dtype=Any),
    v_row: int,
    qd_in: wp.array3d(dtype=Any),
    tau_in: wp.array3d(dtype=Any),
    ld_ws: wp.array4d(dtype=Any),
    ch_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    qdd_out: wp.array3d(dtype=Any),
):
    """Shared-trunk depth-2 DeLaN forward model in one launch: mlp2_blk_fwd_kernel for the block,
    then lag_forward_kernel for each of its states (head rows still in cache); per (s, block)."""
    s, blk = wp.tid()
    _mlp2_block(
        s, blk, q_in, sincos_in, ones_blk_in, hyper_in, n_diag, act, keep_blocks, w0_in, b0_in, w1_in,
        b1_in, wh_in, bh_in, x_blk_out, jx_blk_out, z0_blk_out, jz0_blk_out, h0_blk_out, jh0_blk_out,
        z1_blk_out, jz1_blk_out, h1_blk_out, jh1_blk_out, z2_blk_out, jz2_blk_out, h2_blk_out,
        jh2_blk_out, head_out, jhead_out,
    )  # fmt: skip
    nb = q_in.shape[1]
    for lane in range(LANES):
        b = blk * LANES + lane
        if b < nb:
            _lag_forward_state(
                head_out, jhead_out, jhead_out, v_row, hyper_in, qd_in, tau_in, ld_ws, ch_ws, vec_ws,
                qdd_out, s, b,
            )  # fmt: skip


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


@wp.kernel
def axpy_pair_kernel(
    x_in: wp.array3d(dtype=Any),
    kx_in: wp.array3d(dtype=Any),
    v_in: wp.array3d(dtype=Any),
    kv_in: wp.array3d(dtype=Any),
    h: Any,
    x_out: wp.array3d(dtype=Any),
    v_out: wp.array3d(dtype=Any),
):
    """x' = x + h kx and v' = v + h kv in one launch (an RK4 / Euler stage update)."""
    s, b, j = wp.tid()
    x_out[s, b, j] = x_in[s, b, j] + h * kx_in[s, b, j]
    v_out[s, b, j] = v_in[s, b, j] + h * kv_in[s, b, j]


@wp.kernel
def rk4_combine_pair_kernel(
    x_in: wp.array3d(dtype=Any),
    kx1_in: wp.array3d(dtype=Any),
    kx2_in: wp.array3d(dtype=Any),
    kx3_in: wp.array3d(dtype=Any),
    kx4_in: wp.array3d(dtype=Any),
    v_in: wp.array3d(dtype=Any),
    kv1_in: wp.array3d(dtype=Any),
    kv2_in: wp.array3d(dtype=Any),
    kv3_in: wp.array3d(dtype=Any),
    kv4_in: wp.array3d(dtype=Any),
    h: Any,
    x_out: wp.array3d(dtype=Any),
    v_out: wp.array3d(dtype=Any),
):
    """rk4_combine_kernel for x and v in one launch."""
    s, b, j = wp.tid()
    two = x_in.dtype(2.0)
    c = h / x_in.dtype(6.0)
    kx = kx1_in[s, b, j] + two * kx2_in[s, b, j] + two * kx3_in[s, b, j] + kx4_in[s, b, j]
    kv = kv1_in[s, b, j] + two * kv2_in[s, b, j] + two * kv3_in[s, b, j] + kv4_in[s, b, j]
    x_out[s, b, j] = x_in[s, b, j] + c * kx
    v_out[s, b, j] = v_in[s, b, j] + c * kv


ALL_KERNELS = (
    features_blk_fwd_kernel,
    features_blk_bwd_kernel,
    dense_blk_fwd_kernel,
    act_blk_bwd_kernel,
    dense_blk_bwd_input_kernel,
    dense_blk_bwd_weights_kernel,
    unpack_blk_kernel,
    mlp2_blk_fwd_kernel,
    pack_blk_kernel,
    lag_decomposition_kernel,
    mlp2_lag_decomposition_kernel,
    lag_forward_kernel,
    mlp2_lag_forward_kernel,
    lag_inverse_bwd_kernel,
    lag_forward_bwd_kernel,
    ham_forward_kernel,
    ham_forward_bwd_kernel,
    pd_matrix_energy_kernel,
    axpy_kernel,
    accumulate_kernel,
    rk4_combine_kernel,
    axpy_pair_kernel,
    rk4_combine_pair_kernel,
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
