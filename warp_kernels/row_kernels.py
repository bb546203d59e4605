"""Controller kernels of the structured DeLaN / HNN: every quantity a controller needs per state
(``_control_state``: the forward model, the inverse model with its parts H qdd, c, g, the mass matrix
H, T and V, in (q, qd) coordinates for both kinds), after a lane-block network pass
(``control_kernel``) or, for control-loop latency, with the depth-2 networks evaluated one state per
thread (``row_control_kernel``, also the single-state path of the forward and inverse models).

The lane-block kernels (:mod:`warp_kernels.network_kernels`) put 16 *states* in each lane vector,
so one state costs as much as sixteen. Here one thread evaluates one state, and the lanes run along
a layer's outputs instead: ``row_weights_kernel`` transposes the two hidden layers' weights to
``[S, in, out]``, read as ``[S, in, out / 16]`` lane vectors, so row group g of ``W x`` is a sum of
broadcast multiply-adds ``x_i * W^T[i, g]`` over the inputs (no horizontal sums: ~3x faster than
dot products of the rows). The value and the n tangents ``act'(z) W jx`` are 1 + n columns of one small
matrix product: each weight load feeds CHUNK column accumulators (3 with AVX-512: one sweep over the
weights for n = 2, two for n = 4, where one sweep per column re-streamed the weights from L2 1 + n
times; 2 with AVX2, whose 16 registers three spill). The identity head (a few rows) takes lane-wise
products of its rows (a zero-copy view), one horizontal sum per column. Per-state scratch, column 0 the
value and column 1 + k its tangent along q_k: features ``x [S, B, 1 + n, n_in]``; hidden layers ``h0, h1
[S, B, 1 + n, G]`` lane vectors (``G = width / 16``). The head rows and their tangents are written in
the layout of ``unpack_blk_kernel`` (with the cached ``L_ii`` and sigmoid rows), then ``_control_state``
runs on them. Forward only. ``seed_mean_std_kernel`` reduces an all-seeds call over its seeds, in the
same replay (an ensemble's tick).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from warp_kernels.cholesky import _chol_factor_h, _chol_solve_row, _pd_matrix
from warp_kernels.hamiltonian_kernels import _ham_control_state
from warp_kernels.kernels import _lag_decomposition_state, make_overloads
from warp_kernels.network_kernels import CPU_FLAGS, LANES, _act_slope_vec, _nonneg, _sigmoid, _softplus

wp.set_module_options({"enable_backward": False, "cpu_compiler_flags": CPU_FLAGS})


# ----------------------------------------------------------------------------- controller quantities
@wp.func
def _lag_control_state(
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
    """Every controller quantity of the structured Lagrangian at state (s, b), from one network pass:
    the decomposition tau = H qdd + c + g for the given qdd, the forward model
    qdd = H^-1 (tau - c - g) for the given tau (Cholesky solve), H = L L^T + eps I,
    T = 1/2 qd^T H qd and V."""
    _lag_decomposition_state(
        lz_in, ljz_in, vjz_in, v_row, hyper_in, qd_in, qdd_in, ld_ws, vec_ws, hqdd_out, c_out, g_out,
        tau_out, s, b,
    )  # fmt: skip
    n = qd_in.shape[2]
    alpha = hyper_in[0]
    eps = hyper_in[1]
    t = lz_in.dtype(0.0)
    for i_ in range(n):  # T = 1/2 (|L^T qd|^2 + eps |qd|^2), L^T qd in row 0 (from _lag_setup)
        i = _nonneg(i_)
        u = vec_ws[s, b, 0, i]
        t = t + u * u + eps * qd_in[s, b, i] * qd_in[s, b, i]
        vec_ws[s, b, 6, i] = tau_in[s, b, i] - c_out[s, b, i] - g_out[s, b, i]
    t_out[s, b] = lz_in.dtype(0.5) * t
    pot_out[s, b] = vz_in[s, b, v_row]
    _pd_matrix(lz_in, s, b, n, alpha, eps, h_out)
    _chol_factor_h(lz_in, s, b, n, alpha, eps, ch_ws)
    _chol_solve_row(ch_ws, s, b, n, vec_ws, 6)
    for i_ in range(n):
        i = _nonneg(i_)
        qdd_out[s, b, i] = vec_ws[s, b, 6, i]


@wp.func
def _control_state(
    kind: int,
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
    """_lag_control_state (kind 0, DeLaN) or _ham_control_state (kind 1, HNN) of state (s, b)."""
    if kind == 0:
        _lag_control_state(
            lz_in, ljz_in, vz_in, vjz_in, v_row, hyper_in, qd_in, qdd_in, tau_in, ld_ws, ch_ws, vec_ws,
            qdd_out, hqdd_out, c_out, g_out, tau_out, h_out, t_out, pot_out, s, b,
        )  # fmt: skip
    else:
        _ham_control_state(
            lz_in, ljz_in, vz_in, vjz_in, v_row, hyper_in, qd_in, qdd_in, tau_in, ld_ws, ch_ws, vec_ws,
            qdd_out, hqdd_out, c_out, g_out, tau_out, h_out, t_out, pot_out, s, b,
        )  # fmt: skip


@wp.kernel
def control_kernel(
    kind: int,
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
):
    """Every controller quantity (_control_state) from the head outputs of a network pass, in (q, qd)
    coordinates for both kinds: qdd, H qdd, c, g, tau [S, B, n], H [S, B, n, n], T, V [S, B];
    thread per (s, b)."""
    s, b = wp.tid()
    _control_state(
        kind, lz_in, ljz_in, vz_in, vjz_in, v_row, hyper_in, qd_in, qdd_in, tau_in, ld_ws, ch_ws, vec_ws,
        qdd_out, hqdd_out, c_out, g_out, tau_out, h_out, t_out, pot_out, s, b,
    )  # fmt: skip


# ----------------------------------------------------------------------------- single-state network
# A layer's value and its n tangents are 1 + n columns that share every weight: the kernels below sweep
# the weights once per CHUNK columns (CHUNK accumulators per weight load) instead of once per column.
# The last chunk repeats column n where 1 + n is not a multiple of CHUNK (it writes the same values).
# CHUNK is what the vector registers hold: three 16-lane accumulators and the weights fit AVX-512's 32
# registers; with AVX2's 16 they spill, and two per sweep are faster (AMD EPYC, one single-state call,
# CHUNK 3 -> 2: WAM float64 10.6-11.0 -> 7.6-7.8 us, float32 5.2-5.4 -> 4.8-5.0; Furuta float64
# 6.0-7.9 -> 5.3-5.5). Each column sums in the same order either way: the same bits.
def _has_avx512() -> bool:
    """Whether this CPU has AVX-512 (Linux: the ``avx512f`` flag of /proc/cpuinfo; False elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            return any(line.startswith("flags") and " avx512f" in line for line in f)
    except OSError:
        return False


CHUNK = 3 if _has_avx512() else 2


@wp.func
def _row_features(
    s: int,
    b: int,
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    x_ws: wp.array4d(dtype=Any),
):
    """Features of state (s, b) (see features_blk_fwd_kernel) as columns ``x_ws[s, b, 0]`` (x(q),
    [n_in]) and ``x_ws[s, b, 1 + k]`` (dx/dq_k)."""
    n = q_in.shape[2]
    zero = q_in.dtype(0.0)
    f = int(0)  # noqa: UP018 (a typed, mutable Warp loop variable)
    for j_ in range(n):
        j = _nonneg(j_)
        qj = q_in[s, b, j]
        for k in range(n):
            x_ws[s, b, 1 + k, f] = zero
        if sincos_in[j] != 0:
            for k in range(n):
                x_ws[s, b, 1 + k, f + 1] = zero
            x_ws[s, b, 0, f] = wp.sin(qj)
            x_ws[s, b, 0, f + 1] = wp.cos(qj)
            x_ws[s, b, 1 + j, f] = wp.cos(qj)
            x_ws[s, b, 1 + j, f + 1] = -wp.sin(qj)
            f = f + 2
        else:
            x_ws[s, b, 0, f] = qj
            x_ws[s, b, 1 + j, f] = q_in.dtype(1.0)
            f = f + 1


@wp.func
def _row_chunk(c0: int, last: int, bias: Any):
    """The chunk of columns from c0: its other two column indices (repeating the last column past
    the end) and its accumulators' start, the bias for the value column (c0 = 0), zero otherwise."""
    zero = bias - bias
    z0 = zero
    if c0 == 0:
        z0 = bias
    return wp.min(c0 + 1, last), wp.min(c0 + 2, last), z0, zero, zero


@wp.func
def _row_store(
    s: int,
    b: int,
    g: int,
    c0: int,
    c1: int,
    c2: int,
    z0: Any,
    z1: Any,
    z2: Any,
    da_in: Any,
    act: int,
    h_blk_out: wp.array4d(dtype=Any),
):
    """Write one chunk's columns of row group g: column 0 (c0 = 0) is the value, h = act(z), whose
    slope da is returned; tangent columns are da * jz (da_in: the value column's slope)."""
    da = da_in
    if c0 == 0:
        h, da = _act_slope_vec(z0, act)
        h_blk_out[s, b, 0, g] = h
    else:
        h_blk_out[s, b, c0, g] = wp.cw_mul(da, z0)
    h_blk_out[s, b, c1, g] = wp.cw_mul(da, z1)
    if wp.static(CHUNK > 2):
        h_blk_out[s, b, c2, g] = wp.cw_mul(da, z2)
    return da


@wp.func
def _row_layer_narrow(
    s: int,
    b: int,
    wt_blk_in: wp.array3d(dtype=Any),
    b_blk_in: wp.array2d(dtype=Any),
    x_ws: wp.array4d(dtype=Any),
    act: int,
    h_blk_out: wp.array4d(dtype=Any),
):
    """A layer with few (scalar) inputs, the first: row group g of the value h = act(W x + b) and of
    each tangent act'(z) W dx/dq_k (columns of ``h_blk_out [S, B, 1 + n, G]``), as lane-vector
    multiply-adds over the columns of the transposed weights ``wt [S, in, G]``, CHUNK columns per
    weight load."""
    last = x_ws.shape[2] - 1
    for g_ in range(h_blk_out.shape[3]):
        g = _nonneg(g_)
        da = b_blk_in[s, g]
        for c0 in range(0, last + 1, wp.static(CHUNK)):
            c1, c2, z0, z1, z2 = _row_chunk(c0, last, b_blk_in[s, g])
            for i_ in range(wt_blk_in.shape[1]):
                i = _nonneg(i_)
                w = wt_blk_in[s, i, g]
                z0 = z0 + x_ws[s, b, c0, i] * w
                z1 = z1 + x_ws[s, b, c1, i] * w
                if wp.static(CHUNK > 2):
                    z2 = z2 + x_ws[s, b, c2, i] * w
            da = _row_store(s, b, g, c0, c1, c2, z0, z1, z2, da, act, h_blk_out)


@wp.func
def _row_layer_wide(
    s: int,
    b: int,
    wt_blk_in: wp.array3d(dtype=Any),
    b_blk_in: wp.array2d(dtype=Any),
    x_blk_in: wp.array4d(dtype=Any),
    act: int,
    h_blk_out: wp.array4d(dtype=Any),
):
    """A layer whose input width is a multiple of 16: row group g of h = act(W x + b) and of each
    tangent act'(z) W jx, from the columns ``x_blk_in [S, B, 1 + n, in / 16]`` and the transposed
    weights ``wt [S, in, G]``: per input lane a broadcast multiply-add of the column block
    ``wt[s, i, g]`` into CHUNK column accumulators (one weight load for CHUNK columns)."""
    last = x_blk_in.shape[2] - 1
    for g_ in range(h_blk_out.shape[3]):
        g = _nonneg(g_)
        da = b_blk_in[s, g]
        for c0 in range(0, last + 1, wp.static(CHUNK)):
            c1, c2, z0, z1, z2 = _row_chunk(c0, last, b_blk_in[s, g])
            for j_ in range(x_blk_in.shape[3]):
                j = _nonneg(j_)
                x0 = x_blk_in[s, b, c0, j]
                x1 = x_blk_in[s, b, c1, j]
                if wp.static(CHUNK > 2):
                    x2 = x_blk_in[s, b, c2, j]
                for lane in range(wp.static(LANES)):
                    w = wt_blk_in[s, j * wp.static(LANES) + lane, g]
                    z0 = z0 + x0[lane] * w
                    z1 = z1 + x1[lane] * w
                    if wp.static(CHUNK > 2):
                        z2 = z2 + x2[lane] * w
            da = _row_store(s, b, g, c0, c1, c2, z0, z1, z2, da, act, h_blk_out)


@wp.func
def _lane_sum(v: Any):
    acc = v[0]
    for lane in range(1, wp.static(LANES)):
        acc = acc + v[lane]
    return acc


@wp.func
def _row_head(
    s: int,
    b: int,
    w_blk_in: wp.array3d(dtype=Any),
    b_in: wp.array2d(dtype=Any),
    x_blk_in: wp.array4d(dtype=Any),
    head_out: wp.array3d(dtype=Any),
    jhead_out: wp.array4d(dtype=Any),
):
    """The identity head: per-state rows head_out[s, b, :rows] and tangents jhead_out[s, b], row o
    of W (in / 16 lane vectors) against CHUNK columns at a time, lane-wise, one horizontal sum per
    column at the end."""
    last = x_blk_in.shape[2] - 1
    for r_ in range(w_blk_in.shape[1]):
        r = _nonneg(r_)
        for c0 in range(0, last + 1, wp.static(CHUNK)):
            c1 = wp.min(c0 + 1, last)
            c2 = wp.min(c0 + 2, last)
            w = w_blk_in[s, r, 0]
            a0 = wp.cw_mul(w, x_blk_in[s, b, c0, 0])
            a1 = wp.cw_mul(w, x_blk_in[s, b, c1, 0])
            if wp.static(CHUNK > 2):
                a2 = wp.cw_mul(w, x_blk_in[s, b, c2, 0])
            for j_ in range(1, w_blk_in.shape[2]):
                j = _nonneg(j_)
                w = w_blk_in[s, r, j]
                a0 = a0 + wp.cw_mul(w, x_blk_in[s, b, c0, j])
                a1 = a1 + wp.cw_mul(w, x_blk_in[s, b, c1, j])
                if wp.static(CHUNK > 2):
                    a2 = a2 + wp.cw_mul(w, x_blk_in[s, b, c2, j])
            if c0 == 0:
                head_out[s, b, r] = b_in[s, r] + _lane_sum(a0)
            else:
                jhead_out[s, b, c0 - 1, r] = _lane_sum(a0)
            jhead_out[s, b, c1 - 1, r] = _lane_sum(a1)
            if wp.static(CHUNK > 2):
                jhead_out[s, b, c2 - 1, r] = _lane_sum(a2)


@wp.func
def _row_network(
    s: int,
    b: int,
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    hyper_in: wp.array(dtype=Any),
    n_diag: int,
    act: int,
    w0t_blk_in: wp.array3d(dtype=Any),
    b0_blk_in: wp.array2d(dtype=Any),
    w1t_blk_in: wp.array3d(dtype=Any),
    b1_blk_in: wp.array2d(dtype=Any),
    wh_blk_in: wp.array3d(dtype=Any),
    bh_in: wp.array2d(dtype=Any),
    x_ws: wp.array4d(dtype=Any),
    h0_blk_ws: wp.array4d(dtype=Any),
    h1_blk_ws: wp.array4d(dtype=Any),
    head_out: wp.array3d(dtype=Any),
    jhead_out: wp.array4d(dtype=Any),
):
    """Features, two hidden layers and the identity head of state (s, b) (each as 1 + n columns: the
    value and its n tangents); head rows as unpack_blk_kernel writes them (n_diag cached L_ii and
    sigmoid rows after the head)."""
    _row_features(s, b, q_in, sincos_in, x_ws)
    _row_layer_narrow(s, b, w0t_blk_in, b0_blk_in, x_ws, act, h0_blk_ws)
    _row_layer_wide(s, b, w1t_blk_in, b1_blk_in, h0_blk_ws, act, h1_blk_ws)
    _row_head(s, b, wh_blk_in, bh_in, h1_blk_ws, head_out, jhead_out)
    rows = jhead_out.shape[3]
    alpha = hyper_in[0]
    for i_ in range(n_diag):
        i = _nonneg(i_)
        x = head_out[s, b, i] + alpha
        head_out[s, b, rows + i] = _softplus(x) + hyper_in[1]
        head_out[s, b, rows + n_diag + i] = _sigmoid(x)


@wp.kernel
def row_control_kernel(
    kind: int,
    two_nets: int,
    sincos_in: wp.array(dtype=wp.int32),
    hyper_in: wp.array(dtype=Any),
    act: int,
    lw0t_blk_in: wp.array3d(dtype=Any),
    lb0_blk_in: wp.array2d(dtype=Any),
    lw1t_blk_in: wp.array3d(dtype=Any),
    lb1_blk_in: wp.array2d(dtype=Any),
    lwh_blk_in: wp.array3d(dtype=Any),
    lbh_in: wp.array2d(dtype=Any),
    vw0t_blk_in: wp.array3d(dtype=Any),
    vb0_blk_in: wp.array2d(dtype=Any),
    vw1t_blk_in: wp.array3d(dtype=Any),
    vb1_blk_in: wp.array2d(dtype=Any),
    vwh_blk_in: wp.array3d(dtype=Any),
    vbh_in: wp.array2d(dtype=Any),
    v_row: int,
    q_in: wp.array3d(dtype=Any),
    qd_in: wp.array3d(dtype=Any),
    qdd_in: wp.array3d(dtype=Any),
    tau_in: wp.array3d(dtype=Any),
    x_ws: wp.array4d(dtype=Any),
    h0_blk_ws: wp.array4d(dtype=Any),
    h1_blk_ws: wp.array4d(dtype=Any),
    lhead_ws: wp.array3d(dtype=Any),
    ljhead_ws: wp.array4d(dtype=Any),
    vhead_ws: wp.array3d(dtype=Any),
    vjhead_ws: wp.array4d(dtype=Any),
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
):
    """Every controller quantity of a depth-2 structured DeLaN (kind 0) or HNN (kind 1) at one state
    per thread (s, b), in (q, qd) coordinates: the network(s) once -- the shared trunk (two_nets 0:
    the l* weights, V at head row v_row) or the L and V networks (two_nets 1) -- then the forward model
    qdd [S, B, n] for tau_in, the decomposition H qdd, c, g and tau = their sum for qdd_in, H
    [S, B, n, n], T and V [S, B] (kernels._control_state)."""
    s, b = wp.tid()
    n = q_in.shape[2]
    _row_network(
        s, b, q_in, sincos_in, hyper_in, n, act, lw0t_blk_in, lb0_blk_in, lw1t_blk_in, lb1_blk_in,
        lwh_blk_in, lbh_in, x_ws, h0_blk_ws, h1_blk_ws, lhead_ws, ljhead_ws,
    )  # fmt: skip
    if two_nets != 0:
        _row_network(
            s, b, q_in, sincos_in, hyper_in, 0, act, vw0t_blk_in, vb0_blk_in, vw1t_blk_in, vb1_blk_in,
            vwh_blk_in, vbh_in, x_ws, h0_blk_ws, h1_blk_ws, vhead_ws, vjhead_ws,
        )  # fmt: skip
    _control_state(
        kind, lhead_ws, ljhead_ws, vhead_ws, vjhead_ws, v_row, hyper_in, qd_in, qdd_in, tau_in, ld_ws,
        ch_ws, vec_ws, qdd_out, hqdd_out, c_out, g_out, tau_out, h_out, t_out, pot_out, s, b,
    )  # fmt: skip


@wp.kernel
def row_weights_kernel(
    w0_in: wp.array3d(dtype=Any),
    w1_in: wp.array3d(dtype=Any),
    w0t_out: wp.array3d(dtype=Any),
    w1t_out: wp.array3d(dtype=Any),
):
    """The two hidden layers' weights ``[S, out, in]`` transposed to ``[S, in, out]`` (the
    single-state kernels read them as ``[S, in, out / 16]`` lane vectors); thread (s, i) writes input
    column i of both (w0's only while i < its input count)."""
    s, i = wp.tid()
    for o_ in range(w1_in.shape[1]):
        o = _nonneg(o_)
        w1t_out[s, i, o] = w1_in[s, o, i]
    if i < w0t_out.shape[1]:
        for o_ in range(w0_in.shape[1]):
            o = _nonneg(o_)
            w0t_out[s, i, o] = w0_in[s, o, i]


@wp.kernel
def seed_mean_std_kernel(
    x_in: wp.array(dtype=Any),
    first_in: wp.array(dtype=wp.int32),
    stride_in: wp.array(dtype=wp.int32),
    n_seeds: int,
    stats_out: wp.array(dtype=Any),
):
    """An ensemble's tick (``recorded_control(seed_stats=True)``): over the seeds of a seed-stacked
    buffer, element j's mean (stats_out[j]) and population std (stats_out[M + j], M = len(first_in));
    seed k's value is x[first[j] + k stride[j]]. Thread per j."""
    j = wp.tid()
    m = first_in.shape[0]
    acc = x_in.dtype(0.0)
    for k in range(n_seeds):
        acc += x_in[first_in[j] + k * stride_in[j]]
    mean = acc / x_in.dtype(n_seeds)
    var = x_in.dtype(0.0)
    for k in range(n_seeds):
        d = x_in[first_in[j] + k * stride_in[j]] - mean
        var += d * d
    stats_out[j] = mean
    stats_out[m + j] = wp.sqrt(var / x_in.dtype(n_seeds))


OVERLOADS = make_overloads((control_kernel, row_control_kernel, row_weights_kernel, seed_mean_std_kernel))
