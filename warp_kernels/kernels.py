"""Warp kernels of the structured DeLaN / HNN models, float32 and float64 overloads of all of them
(``kernel_for``): the Lagrangian, energy and element-wise kernels here, the Hamiltonian ones in
:mod:`warp_kernels.hamiltonian_kernels`, the Cholesky-head functions in :mod:`warp_kernels.cholesky`.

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

from warp_kernels.cholesky import (
    _acc_chol_adjoint,
    _acc_l_adjoint,
    _chol_dl,
    _chol_factor_h,
    _chol_l,
    _chol_solve_row,
    _lt_times,
    _pd_matrix,
)
from warp_kernels.hamiltonian_kernels import (
    ham_decomposition_kernel,
    ham_forward_bwd_kernel,
    ham_forward_kernel,
)
from warp_kernels.network_bwd_kernels import (
    dense_act_blk_bwd_input_kernel,
    dense_act_blk_bwd_input_n2_kernel,
    dense_blk_bwd_input_kernel,
    dense_blk_bwd_weights_kernel,
    dense_blk_bwd_weights_strip_kernel,
    features_blk_bwd_kernel,
    pack_blk_kernel,
)
from warp_kernels.network_kernels import (
    CPU_FLAGS,
    LANES,
    _mlp2_block,
    _nonneg,
    activation_blk_kernel,
    dense_blk_fwd_kernel,
    features_blk_fwd_kernel,
    mlp2_blk_fwd_kernel,
    unpack_blk_kernel,
)

wp.set_module_options({"enable_backward": False, "cpu_compiler_flags": CPU_FLAGS})

VEC_WS_ROWS = 7  # rows of the dynamics workspace vec_ws [S, B, 7, n] (see the module docstring)
EW_STATES = 32  # states per thread in the element-wise kernels (elementwise_dim)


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
    for i_ in range(n):
        i = _nonneg(i_)
        for j_ in range(n):
            j = _nonneg(j_)
            v = lz.dtype(0.0)
            if j <= i:
                for k_ in range(n):
                    k = _nonneg(k_)
                    v = v + _chol_dl(lz, ljz, s, b, i, j, k, n, alpha) * qd[s, b, k]
            ld_ws[s, b, i, j] = v
    _lt_times(lz, s, b, n, alpha, eps, qd, vec_ws, 0)
    for j_ in range(n):
        j = _nonneg(j_)
        v = lz.dtype(0.0)
        for i_ in range(j, n):
            i = _nonneg(i_)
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
    for j_ in range(i + 1):
        j = _nonneg(j_)
        c = (
            c
            + ld_ws[s, b, i, j] * vec_ws[s, b, 0, j]
            + _chol_l(lz, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 1, j]
        )
    for a_ in range(n):
        a = _nonneg(a_)
        for cc_ in range(a + 1):
            cc = _nonneg(cc_)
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
    for i_ in range(n):
        i = _nonneg(i_)
        hq = eps * qdd_in[s, b, i]
        for j_ in range(i + 1):
            j = _nonneg(j_)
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
    for i_ in range(n):
        i = _nonneg(i_)
        c = _lag_coriolis(lz_in, ljz_in, s, b, i, n, alpha, eps, qd_in, ld_ws, vec_ws)
        vec_ws[s, b, 6, i] = tau_in[s, b, i] - c - vjz_in[s, b, i, v_row]
    _chol_factor_h(lz_in, s, b, n, alpha, eps, ch_ws)
    _chol_solve_row(ch_ws, s, b, n, vec_ws, 6)
    for i_ in range(n):
        i = _nonneg(i_)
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
    for j_ in range(n):  # La = L^T a (row 4)
        j = _nonneg(j_)
        v = zero
        for i_ in range(j, n):
            i = _nonneg(i_)
            v = v + _chol_l(lz, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 3, i]
        vec_ws[s, b, 4, j] = v
    for j_ in range(n):  # adj_u = Ld^T a - sum_k a_k sum_i dL_ij/dq_k qd_i (row 5)
        j = _nonneg(j_)
        v = zero
        for i_ in range(j, n):
            i = _nonneg(i_)
            v = v + vec_ws[s, b, 3, i] * ld_ws[s, b, i, j]
            for k_ in range(n):
                k = _nonneg(k_)
                v = v - vec_ws[s, b, 3, k] * _chol_dl(lz, ljz, s, b, i, j, k, n, alpha) * qd[s, b, i]
        vec_ws[s, b, 5, j] = v
    for i_ in range(n):
        i = _nonneg(i_)
        ai = vec_ws[s, b, 3, i]
        qdi = qd[s, b, i]
        aq = zero  # adj_qd_i, direct terms
        for j_ in range(i + 1):
            j = _nonneg(j_)
            uj = vec_ws[s, b, 0, j]
            laj = vec_ws[s, b, 4, j]
            adj_l = ai * vec_ws[s, b, 2, j] + qdd[s, b, i] * laj + ai * vec_ws[s, b, 1, j]
            adj_l = adj_l + qdi * vec_ws[s, b, 5, j]
            _acc_l_adjoint(lz, s, b, i, j, n, alpha, adj_l, adj_lz_out)
            adj_ld = ai * uj + qdi * laj
            for k_ in range(n):
                k = _nonneg(k_)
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
            for j_ in range(i + 1):
                j = _nonneg(j_)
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
    for i_ in range(n):
        i = _nonneg(i_)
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
    for i_ in range(n):
        i = _nonneg(i_)
        vec_ws[s, b, 6, i] = adj_qdd_in[s, b, i]
    _chol_solve_row(ch_ws, s, b, n, vec_ws, 6)
    for i_ in range(n):
        i = _nonneg(i_)
        lam = vec_ws[s, b, 6, i]
        adj_tau_out[s, b, i] = adj_tau_out[s, b, i] + lam
        vec_ws[s, b, 3, i] = -lam
    _lag_inverse_adjoint(
        lz_in, ljz_in, s, b, n, alpha, eps, v_row, qd_in, qdd_in, 0, ld_ws, vec_ws,
        adj_lz_out, adj_ljz_out, adj_vjz_out, adj_qd_out, adj_qd_out,
    )  # fmt: skip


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
    for i_ in range(n):
        i = _nonneg(i_)
        vi = v_in[s, b, i]
        t = t + eps * vi * vi
    _pd_matrix(lz_in, s, b, n, alpha, eps, m_out)
    for j_ in range(n):
        j = _nonneg(j_)
        u = lz_in.dtype(0.0)
        for i_ in range(j, n):
            i = _nonneg(i_)
            u = u + _chol_l(lz_in, s, b, i, j, n, alpha, eps) * v_in[s, b, i]
        t = t + u * u
    t_out[s, b] = lz_in.dtype(0.5) * t
    pot_out[s, b] = vz_in[s, b, v_row]


@wp.kernel
def pd_energy_bwd_kernel(
    lz_in: wp.array3d(dtype=Any),
    v_row: int,
    hyper_in: wp.array(dtype=Any),
    v_in: wp.array3d(dtype=Any),
    adj_t_in: wp.array2d(dtype=Any),
    adj_pot_in: wp.array2d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    adj_lz_out: wp.array3d(dtype=Any),
    adj_vz_out: wp.array3d(dtype=Any),
    adj_v_out: wp.array3d(dtype=Any),
):
    """Adjoint of the energy of pd_matrix_energy_kernel: T = 1/2 |u|^2 + 1/2 eps |v|^2 with u = L^T v
    (dT/dL_ij = v_i u_j, dT/dv = L u + eps v) and V = vz[v_row]; accumulates; thread per (s, b)."""
    s, b = wp.tid()
    n = v_in.shape[2]
    alpha = hyper_in[0]
    eps = hyper_in[1]
    at = adj_t_in[s, b]
    _lt_times(lz_in, s, b, n, alpha, eps, v_in, vec_ws, 0)
    for i_ in range(n):
        i = _nonneg(i_)
        vi = v_in[s, b, i]
        av = eps * vi
        for j_ in range(i + 1):
            j = _nonneg(j_)
            uj = vec_ws[s, b, 0, j]
            av = av + _chol_l(lz_in, s, b, i, j, n, alpha, eps) * uj
            _acc_l_adjoint(lz_in, s, b, i, j, n, alpha, at * vi * uj, adj_lz_out)
        adj_v_out[s, b, i] = adj_v_out[s, b, i] + at * av
    adj_vz_out[s, b, v_row] = adj_vz_out[s, b, v_row] + adj_pot_in[s, b]


# ----------------------------------------------------------------------------- element-wise
def elementwise_dim(n_seeds: int, n_states: int) -> tuple[int, int]:
    """Launch dim of the element-wise kernels below: thread per (seed, chunk of EW_STATES states);
    a thread per element measured ~35 ns of overhead each, more than the arithmetic."""
    return (n_seeds, (n_states + EW_STATES - 1) // EW_STATES)


@wp.kernel
def axpy_kernel(
    x_in: wp.array3d(dtype=Any), k_in: wp.array3d(dtype=Any), h: Any, y_out: wp.array3d(dtype=Any)
):
    """y = x + h k, element-wise over [S, B, n] (views allowed); dim ``elementwise_dim``."""
    s, c = wp.tid()
    for b_ in range(c * EW_STATES, wp.min(c * EW_STATES + EW_STATES, x_in.shape[1])):
        b = _nonneg(b_)
        for j_ in range(x_in.shape[2]):
            j = _nonneg(j_)
            y_out[s, b, j] = x_in[s, b, j] + h * k_in[s, b, j]


@wp.kernel
def copy_kernel(x_in: wp.array3d(dtype=Any), y_out: wp.array3d(dtype=Any)):
    """y = x element-wise over [S, B, n] (views allowed; a strided copy a graph capture can hold)."""
    s, c = wp.tid()
    for b_ in range(c * EW_STATES, wp.min(c * EW_STATES + EW_STATES, x_in.shape[1])):
        b = _nonneg(b_)
        for j_ in range(x_in.shape[2]):
            j = _nonneg(j_)
            y_out[s, b, j] = x_in[s, b, j]


@wp.kernel
def load_step_kernel(
    seq_in: wp.array4d(dtype=Any), t_in: wp.array(dtype=wp.int32), y_out: wp.array3d(dtype=Any)
):
    """y = seq[:, :, t] for the step t held on the device (a step graph reads its own torque)."""
    s, c = wp.tid()
    t = t_in[0]
    for b_ in range(c * EW_STATES, wp.min(c * EW_STATES + EW_STATES, y_out.shape[1])):
        b = _nonneg(b_)
        for j_ in range(y_out.shape[2]):
            j = _nonneg(j_)
            y_out[s, b, j] = seq_in[s, b, t, j]


@wp.kernel
def store_step_kernel(
    x_in: wp.array3d(dtype=Any),
    v_in: wp.array3d(dtype=Any),
    t_in: wp.array(dtype=wp.int32),
    xs_out: wp.array4d(dtype=Any),
    vs_out: wp.array4d(dtype=Any),
):
    """xs[:, :, t + 1] = x and vs[:, :, t + 1] = v for the step t held on the device."""
    s, c = wp.tid()
    t = t_in[0] + 1
    for b_ in range(c * EW_STATES, wp.min(c * EW_STATES + EW_STATES, x_in.shape[1])):
        b = _nonneg(b_)
        for j_ in range(x_in.shape[2]):
            j = _nonneg(j_)
            xs_out[s, b, t, j] = x_in[s, b, j]
            vs_out[s, b, t, j] = v_in[s, b, j]


@wp.kernel
def count_step_kernel(t_inout: wp.array(dtype=wp.int32)):
    """t += 1 (the step counter of a step graph); dim 1."""
    t_inout[0] = t_inout[0] + 1


@wp.kernel
def accumulate_kernel(x_in: wp.array3d(dtype=Any), h: Any, y_inout: wp.array3d(dtype=Any)):
    """y += h x, element-wise (the adjoint of axpy); y_inout is read and written."""
    s, c = wp.tid()
    for b_ in range(c * EW_STATES, wp.min(c * EW_STATES + EW_STATES, x_in.shape[1])):
        b = _nonneg(b_)
        for j_ in range(x_in.shape[2]):
            j = _nonneg(j_)
            y_inout[s, b, j] = y_inout[s, b, j] + h * x_in[s, b, j]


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
    s, c = wp.tid()
    for b_ in range(c * EW_STATES, wp.min(c * EW_STATES + EW_STATES, x_in.shape[1])):
        b = _nonneg(b_)
        for j_ in range(x_in.shape[2]):
            j = _nonneg(j_)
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
    """y = y0 + h/6 (k1 + 2 k2 + 2 k3 + k4) for the positions x and the velocities v."""
    s, c = wp.tid()
    two = x_in.dtype(2.0)
    w = h / x_in.dtype(6.0)
    for b_ in range(c * EW_STATES, wp.min(c * EW_STATES + EW_STATES, x_in.shape[1])):
        b = _nonneg(b_)
        for j_ in range(x_in.shape[2]):
            j = _nonneg(j_)
            kx = kx1_in[s, b, j] + two * kx2_in[s, b, j] + two * kx3_in[s, b, j] + kx4_in[s, b, j]
            kv = kv1_in[s, b, j] + two * kv2_in[s, b, j] + two * kv3_in[s, b, j] + kv4_in[s, b, j]
            x_out[s, b, j] = x_in[s, b, j] + w * kx
            v_out[s, b, j] = v_in[s, b, j] + w * kv


@wp.kernel
def rk4_stage_adjoints_kernel(
    adj_x_in: wp.array3d(dtype=Any),
    adj_v_in: wp.array3d(dtype=Any),
    h: Any,
    adj_kx1_out: wp.array3d(dtype=Any),
    adj_kx2_out: wp.array3d(dtype=Any),
    adj_kx3_out: wp.array3d(dtype=Any),
    adj_kx4_out: wp.array3d(dtype=Any),
    adj_kv1_out: wp.array3d(dtype=Any),
    adj_kv2_out: wp.array3d(dtype=Any),
    adj_kv3_out: wp.array3d(dtype=Any),
    adj_kv4_out: wp.array3d(dtype=Any),
):
    """Adjoints of the four RK4 stage derivatives from the step output's: adj_k_i = w_i h adj_y,
    w = (1, 2, 2, 1) / 6 (overwrites)."""
    s, c = wp.tid()
    a = h / adj_x_in.dtype(6.0)
    for b_ in range(c * EW_STATES, wp.min(c * EW_STATES + EW_STATES, adj_x_in.shape[1])):
        b = _nonneg(b_)
        for j_ in range(adj_x_in.shape[2]):
            j = _nonneg(j_)
            gx = a * adj_x_in[s, b, j]
            gv = a * adj_v_in[s, b, j]
            adj_kx1_out[s, b, j] = gx
            adj_kx2_out[s, b, j] = gx + gx
            adj_kx3_out[s, b, j] = gx + gx
            adj_kx4_out[s, b, j] = gx
            adj_kv1_out[s, b, j] = gv
            adj_kv2_out[s, b, j] = gv + gv
            adj_kv3_out[s, b, j] = gv + gv
            adj_kv4_out[s, b, j] = gv


@wp.kernel
def rk4_stage_back_kernel(
    adj_sx_in: wp.array3d(dtype=Any),
    adj_sv_in: wp.array3d(dtype=Any),
    c: Any,
    adj_x_inout: wp.array3d(dtype=Any),
    adj_v_inout: wp.array3d(dtype=Any),
    adj_kx_inout: wp.array3d(dtype=Any),
    adj_kv_inout: wp.array3d(dtype=Any),
):
    """Adjoint of the RK4 stage state y_i = y + c k_{i-1} for its adjoint adj_s: adj_y += adj_s,
    adj_k_{i-1} += c adj_s (positions and velocities)."""
    s, t = wp.tid()
    for b_ in range(t * EW_STATES, wp.min(t * EW_STATES + EW_STATES, adj_sx_in.shape[1])):
        b = _nonneg(b_)
        for j_ in range(adj_sx_in.shape[2]):
            j = _nonneg(j_)
            gx = adj_sx_in[s, b, j]
            gv = adj_sv_in[s, b, j]
            adj_x_inout[s, b, j] = adj_x_inout[s, b, j] + gx
            adj_v_inout[s, b, j] = adj_v_inout[s, b, j] + gv
            adj_kx_inout[s, b, j] = adj_kx_inout[s, b, j] + c * gx
            adj_kv_inout[s, b, j] = adj_kv_inout[s, b, j] + c * gv


ALL_KERNELS = (
    activation_blk_kernel,
    features_blk_fwd_kernel,
    features_blk_bwd_kernel,
    dense_blk_fwd_kernel,
    dense_act_blk_bwd_input_kernel,
    dense_act_blk_bwd_input_n2_kernel,
    dense_blk_bwd_input_kernel,
    dense_blk_bwd_weights_kernel,
    dense_blk_bwd_weights_strip_kernel,
    unpack_blk_kernel,
    mlp2_blk_fwd_kernel,
    pack_blk_kernel,
    lag_decomposition_kernel,
    mlp2_lag_decomposition_kernel,
    lag_forward_kernel,
    lag_inverse_bwd_kernel,
    lag_forward_bwd_kernel,
    ham_forward_kernel,
    ham_forward_bwd_kernel,
    ham_decomposition_kernel,
    pd_matrix_energy_kernel,
    pd_energy_bwd_kernel,
    axpy_kernel,
    accumulate_kernel,
    copy_kernel,
    load_step_kernel,
    store_step_kernel,
    count_step_kernel,
    axpy_pair_kernel,
    rk4_combine_pair_kernel,
    rk4_stage_adjoints_kernel,
    rk4_stage_back_kernel,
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


def make_overloads(kernels: tuple[wp.Kernel, ...]) -> dict[Any, dict[str, wp.Kernel]]:
    """{scalar: {kernel name: its float32 / float64 overload}} for generic kernels of this package
    (arguments labelled ``*_blk_*`` become lane-vector arrays); non-generic kernels as they are."""
    table: dict[Any, dict[str, wp.Kernel]] = {}
    for scalar in (wp.float32, wp.float64):
        table[scalar] = {}
        for kern in kernels:
            if not kern.is_generic:  # no scalar-typed arguments (count_step_kernel)
                table[scalar][kern.key] = kern
                continue
            types = {a.label: _concrete(a.label, a.type, scalar) for a in kern.adj.args}
            table[scalar][kern.key] = wp.overload(kern, types)
    return table


OVERLOADS = make_overloads(ALL_KERNELS)


def kernel_for(name: str, scalar: Any) -> wp.Kernel:
    """The float32 or float64 overload of a kernel of this module (by its function name)."""
    return OVERLOADS[scalar][name]
