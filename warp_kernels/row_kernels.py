"""Single-state kernels of the shared-trunk depth-2 DeLaN: control-loop latency.

The lane-block kernels (:mod:`warp_kernels.network_kernels`) put 16 *states* in each lane vector,
so one state costs as much as sixteen. Here one thread evaluates one state, and the lanes run along
a layer instead: the weights of a layer whose input width is a multiple of 16 are read as
``[S, out, in / 16]`` lane vectors (a zero-copy view of the ``[S, out, in]`` parameter), each output
row is a lane-vector dot product with the input, and 16 rows form the lane vector that the
activation and the tangents ``act'(z) W jx`` are computed on. The first layer (n_in inputs) runs
scalar. Per-state scratch: features ``x [S, B, n_in]``, ``jx [S, B, n, n_in]``; hidden layers
``h [S, B, G]``, ``jh [S, B, n, G]`` lane vectors (``G = width / 16``). The head rows and their
tangents are written in the layout of ``unpack_blk_kernel`` (with the cached ``L_ii`` and sigmoid
rows), then the per-state dynamics functions of :mod:`warp_kernels.kernels` run on them. Forward only.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from warp_kernels.kernels import _lag_decomposition_state, _lag_forward_state, make_overloads
from warp_kernels.network_kernels import CPU_FLAGS, LANES, _act_slope_vec, _sigmoid, _softplus

wp.set_module_options({"enable_backward": False, "cpu_compiler_flags": CPU_FLAGS})


@wp.func
def _row_features(
    s: int,
    b: int,
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    x_ws: wp.array3d(dtype=Any),
    jx_ws: wp.array4d(dtype=Any),
):
    """Features x(q) [n_in] and dx/dq [n, n_in] of state (s, b) (see features_blk_fwd_kernel)."""
    n = q_in.shape[2]
    zero = q_in.dtype(0.0)
    f = int(0)  # noqa: UP018 (a typed, mutable Warp loop variable)
    for j in range(n):
        qj = q_in[s, b, j]
        for k in range(n):
            jx_ws[s, b, k, f] = zero
        if sincos_in[j] != 0:
            for k in range(n):
                jx_ws[s, b, k, f + 1] = zero
            x_ws[s, b, f] = wp.sin(qj)
            x_ws[s, b, f + 1] = wp.cos(qj)
            jx_ws[s, b, j, f] = wp.cos(qj)
            jx_ws[s, b, j, f + 1] = -wp.sin(qj)
            f = f + 2
        else:
            x_ws[s, b, f] = qj
            jx_ws[s, b, j, f] = q_in.dtype(1.0)
            f = f + 1


@wp.func
def _row_layer_narrow(
    s: int,
    b: int,
    w_in: wp.array3d(dtype=Any),
    b_in: wp.array2d(dtype=Any),
    x_ws: wp.array3d(dtype=Any),
    jx_ws: wp.array4d(dtype=Any),
    act: int,
    h_blk_out: wp.array3d(dtype=Any),
    jh_blk_out: wp.array4d(dtype=Any),
):
    """A layer with few inputs (the first): row group g of h = act(W x + b) [S, B, G] and of
    jh = act'(z) W jx [S, B, n, G] from scalar inputs; rows past the end repeat the last row."""
    rows = w_in.shape[1]
    n = jx_ws.shape[2]
    for g in range(h_blk_out.shape[2]):
        z = h_blk_out[s, b, g]
        for lane in range(wp.static(LANES)):
            o = wp.min(g * LANES + lane, rows - 1)
            acc = b_in[s, o]
            for i in range(w_in.shape[2]):
                acc = acc + w_in[s, o, i] * x_ws[s, b, i]
            z[lane] = acc
        h, da = _act_slope_vec(z, act)
        h_blk_out[s, b, g] = h
        for k in range(n):
            jz = z
            for lane in range(wp.static(LANES)):
                o = wp.min(g * LANES + lane, rows - 1)
                acc = w_in.dtype(0.0)
                for i in range(w_in.shape[2]):
                    acc = acc + w_in[s, o, i] * jx_ws[s, b, k, i]
                jz[lane] = acc
            jh_blk_out[s, b, k, g] = wp.cw_mul(da, jz)


@wp.func
def _row_dot(
    s: int,
    o: int,
    w_blk_in: wp.array3d(dtype=Any),
    x_blk_in: wp.array(dtype=Any),
    one: Any,
    zero: Any,
):
    """Row o of W (as in / 16 lane vectors) times the lane-vector input x: a scalar."""
    acc = zero
    for j in range(w_blk_in.shape[2]):
        acc = acc + wp.cw_mul(w_blk_in[s, o, j], x_blk_in[j])
    return wp.dot(acc, one)


@wp.func
def _row_layer_wide(
    s: int,
    b: int,
    w_blk_in: wp.array3d(dtype=Any),
    b_in: wp.array2d(dtype=Any),
    x_blk_in: wp.array3d(dtype=Any),
    jx_blk_in: wp.array4d(dtype=Any),
    ones_blk_in: wp.array(dtype=Any),
    act: int,
    h_blk_out: wp.array3d(dtype=Any),
    jh_blk_out: wp.array4d(dtype=Any),
):
    """A layer whose input width is a multiple of 16: row group g of h = act(W x + b) and
    jh = act'(z) W jx, each row a dot product of lane vectors (W read as [S, out, in / 16])."""
    rows = w_blk_in.shape[1]
    n = jx_blk_in.shape[2]
    one = ones_blk_in[0]
    zero = one * b_in.dtype(0.0)
    for g in range(h_blk_out.shape[2]):
        z = one
        for lane in range(wp.static(LANES)):
            o = wp.min(g * LANES + lane, rows - 1)
            z[lane] = b_in[s, o] + _row_dot(s, o, w_blk_in, x_blk_in[s, b], one, zero)
        h, da = _act_slope_vec(z, act)
        h_blk_out[s, b, g] = h
        for k in range(n):
            jz = one
            for lane in range(wp.static(LANES)):
                o = wp.min(g * LANES + lane, rows - 1)
                jz[lane] = _row_dot(s, o, w_blk_in, jx_blk_in[s, b, k], one, zero)
            jh_blk_out[s, b, k, g] = wp.cw_mul(da, jz)


@wp.func
def _row_head(
    s: int,
    b: int,
    w_blk_in: wp.array3d(dtype=Any),
    b_in: wp.array2d(dtype=Any),
    x_blk_in: wp.array3d(dtype=Any),
    jx_blk_in: wp.array4d(dtype=Any),
    ones_blk_in: wp.array(dtype=Any),
    head_out: wp.array3d(dtype=Any),
    jhead_out: wp.array4d(dtype=Any),
):
    """The identity head: per-state rows head_out[s, b, :rows] and tangents jhead_out[s, b]."""
    one = ones_blk_in[0]
    zero = one * b_in.dtype(0.0)
    for r in range(w_blk_in.shape[1]):
        head_out[s, b, r] = b_in[s, r] + _row_dot(s, r, w_blk_in, x_blk_in[s, b], one, zero)
        for k in range(jx_blk_in.shape[2]):
            jhead_out[s, b, k, r] = _row_dot(s, r, w_blk_in, jx_blk_in[s, b, k], one, zero)


@wp.func
def _row_network(
    s: int,
    b: int,
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    ones_blk_in: wp.array(dtype=Any),
    hyper_in: wp.array(dtype=Any),
    n_diag: int,
    act: int,
    w0_in: wp.array3d(dtype=Any),
    b0_in: wp.array2d(dtype=Any),
    w1_blk_in: wp.array3d(dtype=Any),
    b1_in: wp.array2d(dtype=Any),
    wh_blk_in: wp.array3d(dtype=Any),
    bh_in: wp.array2d(dtype=Any),
    x_ws: wp.array3d(dtype=Any),
    jx_ws: wp.array4d(dtype=Any),
    h0_blk_ws: wp.array3d(dtype=Any),
    jh0_blk_ws: wp.array4d(dtype=Any),
    h1_blk_ws: wp.array3d(dtype=Any),
    jh1_blk_ws: wp.array4d(dtype=Any),
    head_out: wp.array3d(dtype=Any),
    jhead_out: wp.array4d(dtype=Any),
):
    """Features, two hidden layers and the identity head of state (s, b); head rows as
    unpack_blk_kernel writes them (n_diag cached L_ii and sigmoid rows after the head)."""
    _row_features(s, b, q_in, sincos_in, x_ws, jx_ws)
    _row_layer_narrow(s, b, w0_in, b0_in, x_ws, jx_ws, act, h0_blk_ws, jh0_blk_ws)
    _row_layer_wide(
        s, b, w1_blk_in, b1_in, h0_blk_ws, jh0_blk_ws, ones_blk_in, act, h1_blk_ws, jh1_blk_ws
    )  # fmt: skip
    _row_head(s, b, wh_blk_in, bh_in, h1_blk_ws, jh1_blk_ws, ones_blk_in, head_out, jhead_out)
    rows = jhead_out.shape[3]
    alpha = hyper_in[0]
    for i in range(n_diag):
        x = head_out[s, b, i] + alpha
        head_out[s, b, rows + i] = _softplus(x) + hyper_in[1]
        head_out[s, b, rows + n_diag + i] = _sigmoid(x)


@wp.kernel
def row_lag_forward_kernel(
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    ones_blk_in: wp.array(dtype=Any),
    hyper_in: wp.array(dtype=Any),
    n_diag: int,
    act: int,
    w0_in: wp.array3d(dtype=Any),
    b0_in: wp.array2d(dtype=Any),
    w1_blk_in: wp.array3d(dtype=Any),
    b1_in: wp.array2d(dtype=Any),
    wh_blk_in: wp.array3d(dtype=Any),
    bh_in: wp.array2d(dtype=Any),
    x_ws: wp.array3d(dtype=Any),
    jx_ws: wp.array4d(dtype=Any),
    h0_blk_ws: wp.array3d(dtype=Any),
    jh0_blk_ws: wp.array4d(dtype=Any),
    h1_blk_ws: wp.array3d(dtype=Any),
    jh1_blk_ws: wp.array4d(dtype=Any),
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
    """Shared-trunk depth-2 DeLaN forward model qdd [S, B, n] of one state per thread (s, b)."""
    s, b = wp.tid()
    _row_network(
        s, b, q_in, sincos_in, ones_blk_in, hyper_in, n_diag, act, w0_in, b0_in, w1_blk_in, b1_in,
        wh_blk_in, bh_in, x_ws, jx_ws, h0_blk_ws, jh0_blk_ws, h1_blk_ws, jh1_blk_ws, head_out,
        jhead_out,
    )  # fmt: skip
    _lag_forward_state(
        head_out, jhead_out, jhead_out, v_row, hyper_in, qd_in, tau_in, ld_ws, ch_ws, vec_ws, qdd_out,
        s, b,
    )  # fmt: skip


@wp.kernel
def row_lag_decomposition_kernel(
    q_in: wp.array3d(dtype=Any),
    sincos_in: wp.array(dtype=wp.int32),
    ones_blk_in: wp.array(dtype=Any),
    hyper_in: wp.array(dtype=Any),
    n_diag: int,
    act: int,
    w0_in: wp.array3d(dtype=Any),
    b0_in: wp.array2d(dtype=Any),
    w1_blk_in: wp.array3d(dtype=Any),
    b1_in: wp.array2d(dtype=Any),
    wh_blk_in: wp.array3d(dtype=Any),
    bh_in: wp.array2d(dtype=Any),
    x_ws: wp.array3d(dtype=Any),
    jx_ws: wp.array4d(dtype=Any),
    h0_blk_ws: wp.array3d(dtype=Any),
    jh0_blk_ws: wp.array4d(dtype=Any),
    h1_blk_ws: wp.array3d(dtype=Any),
    jh1_blk_ws: wp.array4d(dtype=Any),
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
    """Shared-trunk depth-2 DeLaN inverse model tau = H qdd + c + g (and its parts) of one state
    per thread (s, b)."""
    s, b = wp.tid()
    _row_network(
        s, b, q_in, sincos_in, ones_blk_in, hyper_in, n_diag, act, w0_in, b0_in, w1_blk_in, b1_in,
        wh_blk_in, bh_in, x_ws, jx_ws, h0_blk_ws, jh0_blk_ws, h1_blk_ws, jh1_blk_ws, head_out,
        jhead_out,
    )  # fmt: skip
    _lag_decomposition_state(
        head_out, jhead_out, jhead_out, v_row, hyper_in, qd_in, qdd_in, ld_ws, vec_ws, hqdd_out, c_out,
        g_out, tau_out, s, b,
    )  # fmt: skip


OVERLOADS = make_overloads((row_lag_forward_kernel, row_lag_decomposition_kernel))
