"""Warp functions on the Cholesky head of the structured models (shared by the Lagrangian and
Hamiltonian kernels; conventions in :mod:`warp_kernels.kernels`).

Head ``lz [S, B, rows]``: rows ``0..n-1`` the raw diagonal (``L_ii = softplus(l_i + alpha) + eps``, cached
at the end of the row by ``unpack_blk_kernel``), rows ``n..m-1`` the strict lower triangle row by row;
tangents ``ljz [S, B, n, rows]``.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from warp_kernels.network_kernels import CPU_FLAGS, _nonneg

wp.set_module_options({"enable_backward": False, "cpu_compiler_flags": CPU_FLAGS})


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
    for j_ in range(n):
        j = _nonneg(j_)
        for i_ in range(j, n):
            i = _nonneg(i_)
            hij = lz.dtype(0.0)
            for k_ in range(j + 1):
                k = _nonneg(k_)
                hij = hij + _chol_l(lz, s, b, i, k, n, alpha, eps) * _chol_l(lz, s, b, j, k, n, alpha, eps)
            if i == j:
                hij = hij + eps
            for k_ in range(j):
                k = _nonneg(k_)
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
    for i_ in range(n):
        i = _nonneg(i_)
        v = vec_ws[s, b, row, i]
        for k_ in range(i):
            k = _nonneg(k_)
            v = v - ch_ws[s, b, i, k] * vec_ws[s, b, row, k]
        vec_ws[s, b, row, i] = v / ch_ws[s, b, i, i]
    for ii_ in range(n):
        ii = _nonneg(ii_)
        i = n - 1 - ii
        v = vec_ws[s, b, row, i]
        for k_ in range(i + 1, n):
            k = _nonneg(k_)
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
    for j_ in range(n):
        j = _nonneg(j_)
        v = lz.dtype(0.0)
        for i_ in range(j, n):
            i = _nonneg(i_)
            v = v + _chol_l(lz, s, b, i, j, n, alpha, eps) * x[s, b, i]
        vec_ws[s, b, row, j] = v


@wp.func
def _pd_matrix(
    lz: wp.array3d(dtype=Any),
    s: int,
    b: int,
    n: int,
    alpha: Any,
    eps: Any,
    m_out: wp.array4d(dtype=Any),
):
    """m_out[s, b] <- L L^T + eps I (H for DeLaN, H^-1 for HNN), the full symmetric matrix."""
    for i_ in range(n):
        i = _nonneg(i_)
        for j_ in range(n):
            j = _nonneg(j_)
            mij = lz.dtype(0.0)
            for k_ in range(wp.min(i, j) + 1):
                k = _nonneg(k_)
                mij = mij + _chol_l(lz, s, b, i, k, n, alpha, eps) * _chol_l(lz, s, b, j, k, n, alpha, eps)
            if i == j:
                mij = mij + eps
            m_out[s, b, i, j] = mij
