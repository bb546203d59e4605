"""Warp kernels of the structured Hamiltonian (H^-1 = L L^T + eps I predicted; conventions in
:mod:`warp_kernels.kernels`, which lists them with its own for the float32/float64 overloads).

Forward-only Warp code; the adjoint is hand-written (``ham_forward_bwd_kernel``) and accumulates.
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
)
from warp_kernels.network_kernels import CPU_FLAGS, _nonneg

wp.set_module_options({"enable_backward": False, "cpu_compiler_flags": CPU_FLAGS})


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
    for k_ in range(n):
        k = _nonneg(k_)
        qv = eps * p_in[s, b, k]
        for j_ in range(k + 1):
            j = _nonneg(j_)
            qv = qv + _chol_l(lz_in, s, b, k, j, n, alpha, eps) * vec_ws[s, b, 0, j]
        y = lz_in.dtype(0.0)
        for i_ in range(n):
            i = _nonneg(i_)
            for j_ in range(i + 1):
                j = _nonneg(j_)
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
    for j_ in range(n):  # adj_u (row 5)
        j = _nonneg(j_)
        v = vec_ws[s, b, 4, j]
        for i_ in range(j, n):
            i = _nonneg(i_)
            for k_ in range(n):
                k = _nonneg(k_)
                v = (
                    v
                    - adj_pdot_in[s, b, k] * _chol_dl(lz_in, ljz_in, s, b, i, j, k, n, alpha) * p_in[s, b, i]
                )
        vec_ws[s, b, 5, j] = v
    for i_ in range(n):
        i = _nonneg(i_)
        pi = p_in[s, b, i]
        ap = eps * adj_qdot_in[s, b, i]
        for j_ in range(i + 1):
            j = _nonneg(j_)
            uj = vec_ws[s, b, 0, j]
            adj_l = adj_qdot_in[s, b, i] * uj + pi * vec_ws[s, b, 5, j]
            _acc_l_adjoint(lz_in, s, b, i, j, n, alpha, adj_l, adj_lz_out)
            ap = ap + _chol_l(lz_in, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 5, j]
            for k_ in range(n):
                k = _nonneg(k_)
                ak = adj_pdot_in[s, b, k]
                adj_dl = -ak * pi * uj
                _acc_chol_adjoint(lz_in, ljz_in, s, b, i, j, k, n, alpha, adj_dl, adj_lz_out, adj_ljz_out)
                ap = ap - ak * _chol_dl(lz_in, ljz_in, s, b, i, j, k, n, alpha) * uj
        adj_p_out[s, b, i] = adj_p_out[s, b, i] + ap
        ai = adj_pdot_in[s, b, i]
        adj_tau_out[s, b, i] = adj_tau_out[s, b, i] + ai
        adj_vjz_out[s, b, i, v_row] = adj_vjz_out[s, b, i, v_row] + zero - ai


@wp.func
def _ham_decomposition_state(
    lz_in: wp.array3d(dtype=Any),
    ljz_in: wp.array4d(dtype=Any),
    vjz_in: wp.array4d(dtype=Any),
    v_row: int,
    hyper_in: wp.array(dtype=Any),
    qd_in: wp.array3d(dtype=Any),
    qdd_in: wp.array3d(dtype=Any),
    ld_ws: wp.array4d(dtype=Any),
    ch_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    hqdd_out: wp.array3d(dtype=Any),
    c_out: wp.array3d(dtype=Any),
    g_out: wp.array3d(dtype=Any),
    tau_out: wp.array3d(dtype=Any),
    s: int,
    b: int,
):
    """Lagrangian decomposition tau = H qdd + c + g of the structured Hamiltonian at state (s, b),
    H = (L L^T + eps I)^-1.

    With p = H qd and Ld = sum_k dL/dq_k qd_k: c = -H (Ld L^T p + L Ld^T p) + y, where
    y_k = p^T dL/dq_k L^T p = 1/2 p^T dH^-1/dq_k p (H-dot qd = -H (d/dt H^-1) p; -1/2 qd^T dH/dq_k qd = y_k).
    vec_ws rows: 0 p, 1 H qdd, 2 u = L^T p, 3 w = Ld^T p, 4 -H (Ld u + L w); ch_ws the Cholesky
    factor of H^-1 (both left for the caller)."""
    n = qd_in.shape[2]
    alpha = hyper_in[0]
    eps = hyper_in[1]
    _chol_factor_h(lz_in, s, b, n, alpha, eps, ch_ws)
    for i_ in range(n):
        i = _nonneg(i_)
        vec_ws[s, b, 0, i] = qd_in[s, b, i]
        vec_ws[s, b, 1, i] = qdd_in[s, b, i]
    _chol_solve_row(ch_ws, s, b, n, vec_ws, 0)
    _chol_solve_row(ch_ws, s, b, n, vec_ws, 1)
    for i_ in range(n):
        i = _nonneg(i_)
        for j_ in range(n):
            j = _nonneg(j_)
            v = lz_in.dtype(0.0)
            if j <= i:
                for k_ in range(n):
                    k = _nonneg(k_)
                    v = v + _chol_dl(lz_in, ljz_in, s, b, i, j, k, n, alpha) * qd_in[s, b, k]
            ld_ws[s, b, i, j] = v
    for j_ in range(n):
        j = _nonneg(j_)
        u = lz_in.dtype(0.0)
        w = lz_in.dtype(0.0)
        for i_ in range(j, n):
            i = _nonneg(i_)
            u = u + _chol_l(lz_in, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 0, i]
            w = w + ld_ws[s, b, i, j] * vec_ws[s, b, 0, i]
        vec_ws[s, b, 2, j] = u
        vec_ws[s, b, 3, j] = w
    for i_ in range(n):
        i = _nonneg(i_)
        r = lz_in.dtype(0.0)
        for j_ in range(i + 1):
            j = _nonneg(j_)
            r = (
                r
                + ld_ws[s, b, i, j] * vec_ws[s, b, 2, j]
                + _chol_l(lz_in, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 3, j]
            )
        vec_ws[s, b, 4, i] = r
    _chol_solve_row(ch_ws, s, b, n, vec_ws, 4)
    for k_ in range(n):
        k = _nonneg(k_)
        y = lz_in.dtype(0.0)
        for i_ in range(n):
            i = _nonneg(i_)
            for j_ in range(i + 1):
                j = _nonneg(j_)
                y = (
                    y
                    + _chol_dl(lz_in, ljz_in, s, b, i, j, k, n, alpha)
                    * vec_ws[s, b, 0, i]
                    * vec_ws[s, b, 2, j]
                )
        hq = vec_ws[s, b, 1, k]
        c = y - vec_ws[s, b, 4, k]
        g = vjz_in[s, b, k, v_row]
        hqdd_out[s, b, k] = hq
        c_out[s, b, k] = c
        g_out[s, b, k] = g
        tau_out[s, b, k] = hq + c + g


@wp.kernel
def ham_decomposition_kernel(
    lz_in: wp.array3d(dtype=Any),
    ljz_in: wp.array4d(dtype=Any),
    vjz_in: wp.array4d(dtype=Any),
    v_row: int,
    hyper_in: wp.array(dtype=Any),
    qd_in: wp.array3d(dtype=Any),
    qdd_in: wp.array3d(dtype=Any),
    ld_ws: wp.array4d(dtype=Any),
    ch_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    hqdd_out: wp.array3d(dtype=Any),
    c_out: wp.array3d(dtype=Any),
    g_out: wp.array3d(dtype=Any),
    tau_out: wp.array3d(dtype=Any),
):
    """Lagrangian decomposition tau = H qdd + c + g of the structured Hamiltonian, H = (L L^T + eps I)^-1,
    each [S, B, n] (see _ham_decomposition_state); thread per (s, b)."""
    s, b = wp.tid()
    _ham_decomposition_state(
        lz_in, ljz_in, vjz_in, v_row, hyper_in, qd_in, qdd_in, ld_ws, ch_ws, vec_ws, hqdd_out, c_out,
        g_out, tau_out, s, b,
    )  # fmt: skip


@wp.func
def _ham_control_state(
    lz_in: wp.array3d(dtype=Any),
    ljz_in: wp.array4d(dtype=Any),
    vz_in: wp.array3d(dtype=Any),
    vjz_in: wp.array4d(dtype=Any),
    v_row: int,
    hyper_in: wp.array(dtype=Any),
    qd_in: wp.array3d(dtype=Any),
    qdd_in: wp.array3d(dtype=Any),
    tau_in: wp.array3d(dtype=Any),
    ld_ws: wp.array4d(dtype=Any),
    ch_ws: wp.array4d(dtype=Any),
    vec_ws: wp.array4d(dtype=Any),
    qdd_out: wp.array3d(dtype=Any),
    hqdd_out: wp.array3d(dtype=Any),
    c_out: wp.array3d(dtype=Any),
    g_out: wp.array3d(dtype=Any),
    tau_out: wp.array3d(dtype=Any),
    h_out: wp.array4d(dtype=Any),
    t_out: wp.array2d(dtype=Any),
    pot_out: wp.array2d(dtype=Any),
    s: int,
    b: int,
):
    """Every controller quantity of the structured Hamiltonian in (q, qd) coordinates at state
    (s, b): the decomposition tau = H qdd + c + g for the given qdd, the forward model
    qdd = H^-1 (tau - c - g) = (L L^T + eps I)(tau - c - g) for the given tau, H = (L L^T + eps I)^-1,
    T = 1/2 qd^T p (p = H qd) and V."""
    _ham_decomposition_state(
        lz_in, ljz_in, vjz_in, v_row, hyper_in, qd_in, qdd_in, ld_ws, ch_ws, vec_ws, hqdd_out, c_out,
        g_out, tau_out, s, b,
    )  # fmt: skip
    n = qd_in.shape[2]
    alpha = hyper_in[0]
    eps = hyper_in[1]
    t = lz_in.dtype(0.0)
    for i_ in range(n):
        i = _nonneg(i_)
        t = t + qd_in[s, b, i] * vec_ws[s, b, 0, i]
    t_out[s, b] = lz_in.dtype(0.5) * t
    pot_out[s, b] = vz_in[s, b, v_row]
    for j_ in range(n):  # H e_j by Cholesky solves of H^-1 (row 5)
        j = _nonneg(j_)
        for i_ in range(n):
            i = _nonneg(i_)
            vec_ws[s, b, 5, i] = lz_in.dtype(0.0)
        vec_ws[s, b, 5, j] = lz_in.dtype(1.0)
        _chol_solve_row(ch_ws, s, b, n, vec_ws, 5)
        for i_ in range(n):
            i = _nonneg(i_)
            h_out[s, b, i, j] = vec_ws[s, b, 5, i]
    for i_ in range(n):  # r = tau - c - g (row 6), then L^T r (row 2)
        i = _nonneg(i_)
        vec_ws[s, b, 6, i] = tau_in[s, b, i] - c_out[s, b, i] - g_out[s, b, i]
    for j_ in range(n):
        j = _nonneg(j_)
        u = lz_in.dtype(0.0)
        for i_ in range(j, n):
            i = _nonneg(i_)
            u = u + _chol_l(lz_in, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 6, i]
        vec_ws[s, b, 2, j] = u
    for i_ in range(n):
        i = _nonneg(i_)
        a = eps * vec_ws[s, b, 6, i]
        for j_ in range(i + 1):
            j = _nonneg(j_)
            a = a + _chol_l(lz_in, s, b, i, j, n, alpha, eps) * vec_ws[s, b, 2, j]
        qdd_out[s, b, i] = a
