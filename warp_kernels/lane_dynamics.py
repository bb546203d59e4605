"""The structured-Lagrangian forward model on lane vectors: 16 states per operation.

``lag_forward_kernel`` (:mod:`warp_kernels.kernels`) runs the dynamics one state per thread in scalar
code, about a fifth of an RK4 step's time at width 64 once the network runs on lane vectors. Here
the same maths (``Ld = dL/dt``, ``c = Ld u + L w - sum dL/dq_i qd . u``, ``H = L L^T + eps I`` by
Cholesky solve, see ``_lag_forward_state``) runs on the network's lane-block head outputs
directly, right after the network of the block in the same launch, so every operation covers the
16 states of a block (AVX-512). Rows past B (padding lanes) see qd = tau = 0 and are not stored.

Workspaces, lane vectors per block: ``dyn_blk_ws [S, NB, 6, n]`` rows 0 L_ii, 1 sigmoid(l_i + alpha),
2 qd, 3 u = L^T qd, 4 w = Ld^T qd, 5 tau - c - g and then qdd; ``ld_blk_ws``, ``ch_blk_ws [S, NB, n, n]``
(Ld and the Cholesky factor of H). Forward only (the adjoint is ``lag_forward_bwd_kernel``).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from warp_kernels.kernels import make_overloads
from warp_kernels.network_kernels import ACT_SOFTPLUS, CPU_FLAGS, LANES, _act_slope_vec, _mlp2_block, _nonneg

wp.set_module_options({"enable_backward": False, "cpu_compiler_flags": CPU_FLAGS})

DYN_WS_ROWS = 6  # rows of dyn_blk_ws (see the module docstring)


@wp.func
def _lv_l(
    h_blk: wp.array3d(dtype=Any), dyn_blk_ws: wp.array4d(dtype=Any),
    s: int, wb: int, blk: int, i: int, j: int, n: int,
):  # fmt: skip
    """L_ij of the block's states (lower triangle; call with j <= i)."""
    if i == j:
        return dyn_blk_ws[s, blk, 0, i]
    return h_blk[s, wb, n + (i * (i - 1)) // 2 + j]


@wp.func
def _lv_dl(
    h_blk: wp.array3d(dtype=Any), jh_blk: wp.array4d(dtype=Any), dyn_blk_ws: wp.array4d(dtype=Any),
    s: int, wb: int, blk: int, i: int, j: int, k: int, n: int,
):  # fmt: skip
    """dL_ij / dq_k of the block's states (call with j <= i)."""
    if i == j:
        return wp.cw_mul(dyn_blk_ws[s, blk, 1, i], jh_blk[s, wb, k, i])
    return jh_blk[s, wb, k, n + (i * (i - 1)) // 2 + j]


@wp.func
def _lv_gather(x_in: wp.array3d(dtype=Any), s: int, blk: int, j: int, zero: Any):
    """Column j of the block's states of a per-state array [S, B, n] (0 past B)."""
    v = zero
    for lane in range(wp.static(LANES)):
        b = blk * LANES + lane
        if b < x_in.shape[1]:
            v[lane] = x_in[s, b, j]
    return v


@wp.func
def _lv_setup(
    h_blk: wp.array3d(dtype=Any), jh_blk: wp.array4d(dtype=Any), s: int, wb: int, blk: int, n: int,
    hyper_in: wp.array(dtype=Any), qd_in: wp.array3d(dtype=Any), tau_in: wp.array3d(dtype=Any), one: Any,
    ld_blk_ws: wp.array4d(dtype=Any), dyn_blk_ws: wp.array4d(dtype=Any),
):  # fmt: skip
    """Rows 0-4 of dyn_blk_ws, tau into row 5, and Ld into ld_blk_ws."""
    zero = one * hyper_in.dtype(0.0)
    for i_ in range(n):
        i = _nonneg(i_)
        sp, sg = _act_slope_vec(h_blk[s, wb, i] + one * hyper_in[0], ACT_SOFTPLUS)
        dyn_blk_ws[s, blk, 0, i] = sp + one * hyper_in[1]
        dyn_blk_ws[s, blk, 1, i] = sg
        dyn_blk_ws[s, blk, 2, i] = _lv_gather(qd_in, s, blk, i, zero)
        dyn_blk_ws[s, blk, 5, i] = _lv_gather(tau_in, s, blk, i, zero)
    for i_ in range(n):
        i = _nonneg(i_)
        for j_ in range(i + 1):
            j = _nonneg(j_)
            v = zero
            for k_ in range(n):
                k = _nonneg(k_)
                dl = _lv_dl(h_blk, jh_blk, dyn_blk_ws, s, wb, blk, i, j, k, n)
                v = v + wp.cw_mul(dl, dyn_blk_ws[s, blk, 2, k])
            ld_blk_ws[s, blk, i, j] = v
    for j_ in range(n):
        j = _nonneg(j_)
        u = zero
        w = zero
        for i_ in range(j, n):
            i = _nonneg(i_)
            qd_i = dyn_blk_ws[s, blk, 2, i]
            u = u + wp.cw_mul(_lv_l(h_blk, dyn_blk_ws, s, wb, blk, i, j, n), qd_i)
            w = w + wp.cw_mul(ld_blk_ws[s, blk, i, j], qd_i)
        dyn_blk_ws[s, blk, 3, j] = u
        dyn_blk_ws[s, blk, 4, j] = w


@wp.func
def _lv_rhs(
    h_blk: wp.array3d(dtype=Any), jh_blk: wp.array4d(dtype=Any), s: int, wb: int, blk: int, n: int,
    v_row: int, zero: Any, ld_blk_ws: wp.array4d(dtype=Any), dyn_blk_ws: wp.array4d(dtype=Any),
):  # fmt: skip
    """Row 5 of dyn_blk_ws: tau - c - g, c_i = (Ld u + L w)_i - sum_{a >= cc} dL_a,cc/dq_i qd_a u_cc."""
    for i_ in range(n):
        i = _nonneg(i_)
        c = zero
        for j_ in range(i + 1):
            j = _nonneg(j_)
            c = c + wp.cw_mul(ld_blk_ws[s, blk, i, j], dyn_blk_ws[s, blk, 3, j])
            c = c + wp.cw_mul(_lv_l(h_blk, dyn_blk_ws, s, wb, blk, i, j, n), dyn_blk_ws[s, blk, 4, j])
        for a_ in range(n):
            a = _nonneg(a_)
            t = zero
            for cc_ in range(a + 1):
                cc = _nonneg(cc_)
                dl = _lv_dl(h_blk, jh_blk, dyn_blk_ws, s, wb, blk, a, cc, i, n)
                t = t + wp.cw_mul(dl, dyn_blk_ws[s, blk, 3, cc])
            c = c - wp.cw_mul(t, dyn_blk_ws[s, blk, 2, a])
        dyn_blk_ws[s, blk, 5, i] = dyn_blk_ws[s, blk, 5, i] - c - jh_blk[s, wb, i, v_row]


@wp.func
def _lv_solve(
    h_blk: wp.array3d(dtype=Any), s: int, wb: int, blk: int, n: int, eps: Any, one: Any,
    ch_blk_ws: wp.array4d(dtype=Any), dyn_blk_ws: wp.array4d(dtype=Any),
):  # fmt: skip
    """Row 5 of dyn_blk_ws <- H^-1 row 5, H = L L^T + eps I by its Cholesky factor C (ch_blk_ws)."""
    zero = one - one
    for j_ in range(n):
        j = _nonneg(j_)
        for i_ in range(j, n):
            i = _nonneg(i_)
            hij = zero
            for k_ in range(j + 1):
                k = _nonneg(k_)
                l_ik = _lv_l(h_blk, dyn_blk_ws, s, wb, blk, i, k, n)
                hij = hij + wp.cw_mul(l_ik, _lv_l(h_blk, dyn_blk_ws, s, wb, blk, j, k, n))
            if i == j:
                hij = hij + one * eps
            for k_ in range(j):
                k = _nonneg(k_)
                hij = hij - wp.cw_mul(ch_blk_ws[s, blk, i, k], ch_blk_ws[s, blk, j, k])
            if i == j:
                for lane in range(wp.static(LANES)):
                    hij[lane] = wp.sqrt(hij[lane])
                ch_blk_ws[s, blk, j, j] = hij
            else:
                ch_blk_ws[s, blk, i, j] = wp.cw_div(hij, ch_blk_ws[s, blk, j, j])
    for i_ in range(n):
        i = _nonneg(i_)
        v = dyn_blk_ws[s, blk, 5, i]
        for k_ in range(i):
            k = _nonneg(k_)
            v = v - wp.cw_mul(ch_blk_ws[s, blk, i, k], dyn_blk_ws[s, blk, 5, k])
        dyn_blk_ws[s, blk, 5, i] = wp.cw_div(v, ch_blk_ws[s, blk, i, i])
    for ii_ in range(n):
        ii = _nonneg(ii_)
        i = n - 1 - ii
        v = dyn_blk_ws[s, blk, 5, i]
        for k_ in range(i + 1, n):
            k = _nonneg(k_)
            v = v - wp.cw_mul(ch_blk_ws[s, blk, k, i], dyn_blk_ws[s, blk, 5, k])
        dyn_blk_ws[s, blk, 5, i] = wp.cw_div(v, ch_blk_ws[s, blk, i, i])


@wp.kernel
def mlp2_lag_forward_blk_kernel(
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
    ld_blk_ws: wp.array4d(dtype=Any),
    ch_blk_ws: wp.array4d(dtype=Any),
    dyn_blk_ws: wp.array4d(dtype=Any),
    qdd_out: wp.array3d(dtype=Any),
):
    """Shared-trunk depth-2 DeLaN forward model qdd [S, B, n] in one launch: mlp2_blk_fwd_kernel
    for the block, then the dynamics of its 16 states on lane vectors; thread per (s, block)."""
    s, blk = wp.tid()
    _mlp2_block(
        s, blk, q_in, sincos_in, ones_blk_in, hyper_in, n_diag, act, keep_blocks, w0_in, b0_in, w1_in,
        b1_in, wh_in, bh_in, x_blk_out, jx_blk_out, z0_blk_out, jz0_blk_out, h0_blk_out, jh0_blk_out,
        z1_blk_out, jz1_blk_out, h1_blk_out, jh1_blk_out, z2_blk_out, jz2_blk_out, h2_blk_out,
        jh2_blk_out, head_out, jhead_out,
    )  # fmt: skip
    n = qd_in.shape[2]
    wb = blk * keep_blocks
    one = ones_blk_in[0]
    zero = one * hyper_in.dtype(0.0)
    _lv_setup(h2_blk_out, jh2_blk_out, s, wb, blk, n, hyper_in, qd_in, tau_in, one, ld_blk_ws, dyn_blk_ws)
    _lv_rhs(h2_blk_out, jh2_blk_out, s, wb, blk, n, v_row, zero, ld_blk_ws, dyn_blk_ws)
    _lv_solve(h2_blk_out, s, wb, blk, n, hyper_in[1], one, ch_blk_ws, dyn_blk_ws)
    for j_ in range(n):
        j = _nonneg(j_)
        qdd = dyn_blk_ws[s, blk, 5, j]
        for lane in range(wp.static(LANES)):
            b = blk * LANES + lane
            if b < qd_in.shape[1]:
                qdd_out[s, b, j] = qdd[lane]


OVERLOADS = make_overloads((mlp2_lag_forward_blk_kernel,))
