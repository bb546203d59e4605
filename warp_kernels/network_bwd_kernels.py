"""Hand-written adjoints of the network kernels of :mod:`warp_kernels.network_kernels` (features,
dense layers with their forward-mode tangents, activations), in lane blocks of LANES states.

Same module options as the forward kernels (``enable_backward`` off, :data:`CPU_FLAGS`); layout
and conventions are described in :mod:`warp_kernels.kernels`. Loop-carried lane-vector
accumulators start from distinct variables (``_zeros8``): Warp writes a loop's results back to
the variables they started from, so accumulators aliasing one variable would clobber each other.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from warp_kernels.fastmath import softplus_slope, tanh_fast
from warp_kernels.network_kernels import CPU_FLAGS, LANES, _nonneg

wp.set_module_options({"enable_backward": False, "cpu_compiler_flags": CPU_FLAGS})


# ----------------------------------------------------------------------------- helpers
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


@wp.func
def _zeros8(zero: Any):
    """Eight distinct zero lane vectors (loop-carried accumulators must not alias one variable)."""
    z = zero + zero
    return z, z + zero, z + zero, z + zero, z + zero, z + zero, z + zero, z + zero


# ----------------------------------------------------------------------------- features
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
def _wt_axpy8(
    w_in: wp.array3d(dtype=Any), s: int, o: int, i0: int, a: Any,
    u0: Any, u1: Any, u2: Any, u3: Any, u4: Any, u5: Any, u6: Any, u7: Any,
):  # fmt: skip
    """u_j + W[s, o, i_j] a for the inputs i_j = min(i0 + j, n_in - 1), j < 8 (lane-wise)."""
    m = w_in.shape[2] - 1
    return (
        u0 + w_in[s, o, i0] * a, u1 + w_in[s, o, wp.min(i0 + 1, m)] * a,
        u2 + w_in[s, o, wp.min(i0 + 2, m)] * a, u3 + w_in[s, o, wp.min(i0 + 3, m)] * a,
        u4 + w_in[s, o, wp.min(i0 + 4, m)] * a, u5 + w_in[s, o, wp.min(i0 + 5, m)] * a,
        u6 + w_in[s, o, wp.min(i0 + 6, m)] * a, u7 + w_in[s, o, wp.min(i0 + 7, m)] * a,
    )  # fmt: skip


@wp.func
def _act_adj_tangent(
    s: int, blk: int, k: int, i: int, d: Any, v: Any, t: Any,
    jz_blk_in: wp.array4d(dtype=Any), adj_jz_blk_out: wp.array4d(dtype=Any),
):  # fmt: skip
    """Tangent k of input i (skipped past n_in): adj_jz = act'(z) v; returns t + v jz."""
    n_in = jz_blk_in.shape[3]
    if i < n_in:
        adj_jz_blk_out[s, blk, k, i] = wp.cw_mul(d, v)
    return t + wp.cw_mul(v, jz_blk_in[s, blk, k, wp.min(i, n_in - 1)])


@wp.func
def _act_adj_value(
    s: int, blk: int, i: int, d: Any, dd: Any, u: Any, t: Any, adj_z_blk_out: wp.array3d(dtype=Any)
):  # fmt: skip
    """adj_z = act'(z) u + act''(z) t of input i (skipped past n_in)."""
    if i < adj_z_blk_out.shape[2]:
        adj_z_blk_out[s, blk, i] = wp.cw_mul(d, u) + wp.cw_mul(dd, t)


@wp.kernel
def dense_act_blk_bwd_input_kernel(
    w_in: wp.array3d(dtype=Any),
    z_blk_in: wp.array3d(dtype=Any),
    jz_blk_in: wp.array4d(dtype=Any),
    act_in: int,
    adj_z_blk_in: wp.array3d(dtype=Any),
    adj_jz_blk_in: wp.array4d(dtype=Any),
    adj_z_blk_out: wp.array3d(dtype=Any),
    adj_jz_blk_out: wp.array4d(dtype=Any),
):
    """Adjoint of a dense layer's input through the previous layer's activation, in one pass:
    with u = W^T adj_z, v_k = W^T adj_jz_k (this layer; w_in [S, out, in]) and the previous
    layer's (h, jh_k) = (act(z), act'(z) jz_k) (z_blk_in [S, NB, in], jz_blk_in [S, NB, n, in]),
    writes adj_z = act'(z) u + act''(z) sum_k v_k jz_k [S, NB, in] and adj_jz_k = act'(z) v_k
    [S, NB, n, in] (overwrites). Eight inputs per thread (s, block, input group), clamped."""
    s, blk, ig = wp.tid()
    n_out = w_in.shape[1]
    n_in = w_in.shape[2]
    n = adj_jz_blk_in.shape[2]
    i0 = ig * 8
    zero = adj_z_blk_in[s, blk, 0] * w_in.dtype(0.0)
    u0, u1, u2, u3, u4, u5, u6, u7 = _zeros8(zero)
    for o_ in range(n_out):
        o = _nonneg(o_)
        u0, u1, u2, u3, u4, u5, u6, u7 = _wt_axpy8(
            w_in, s, o, i0, adj_z_blk_in[s, blk, o], u0, u1, u2, u3, u4, u5, u6, u7
        )
    m = n_in - 1
    d0, dd0 = _slope_curv_vec(z_blk_in[s, blk, i0], act_in)
    d1, dd1 = _slope_curv_vec(z_blk_in[s, blk, wp.min(i0 + 1, m)], act_in)
    d2, dd2 = _slope_curv_vec(z_blk_in[s, blk, wp.min(i0 + 2, m)], act_in)
    d3, dd3 = _slope_curv_vec(z_blk_in[s, blk, wp.min(i0 + 3, m)], act_in)
    d4, dd4 = _slope_curv_vec(z_blk_in[s, blk, wp.min(i0 + 4, m)], act_in)
    d5, dd5 = _slope_curv_vec(z_blk_in[s, blk, wp.min(i0 + 5, m)], act_in)
    d6, dd6 = _slope_curv_vec(z_blk_in[s, blk, wp.min(i0 + 6, m)], act_in)
    d7, dd7 = _slope_curv_vec(z_blk_in[s, blk, wp.min(i0 + 7, m)], act_in)
    t0, t1, t2, t3, t4, t5, t6, t7 = _zeros8(zero)
    for k_ in range(n):
        k = _nonneg(k_)
        v0, v1, v2, v3, v4, v5, v6, v7 = _zeros8(zero)
        for o_ in range(n_out):
            o = _nonneg(o_)
            v0, v1, v2, v3, v4, v5, v6, v7 = _wt_axpy8(
                w_in, s, o, i0, adj_jz_blk_in[s, blk, k, o], v0, v1, v2, v3, v4, v5, v6, v7
            )
        t0 = _act_adj_tangent(s, blk, k, i0, d0, v0, t0, jz_blk_in, adj_jz_blk_out)
        t1 = _act_adj_tangent(s, blk, k, i0 + 1, d1, v1, t1, jz_blk_in, adj_jz_blk_out)
        t2 = _act_adj_tangent(s, blk, k, i0 + 2, d2, v2, t2, jz_blk_in, adj_jz_blk_out)
        t3 = _act_adj_tangent(s, blk, k, i0 + 3, d3, v3, t3, jz_blk_in, adj_jz_blk_out)
        t4 = _act_adj_tangent(s, blk, k, i0 + 4, d4, v4, t4, jz_blk_in, adj_jz_blk_out)
        t5 = _act_adj_tangent(s, blk, k, i0 + 5, d5, v5, t5, jz_blk_in, adj_jz_blk_out)
        t6 = _act_adj_tangent(s, blk, k, i0 + 6, d6, v6, t6, jz_blk_in, adj_jz_blk_out)
        t7 = _act_adj_tangent(s, blk, k, i0 + 7, d7, v7, t7, jz_blk_in, adj_jz_blk_out)
    _act_adj_value(s, blk, i0, d0, dd0, u0, t0, adj_z_blk_out)
    _act_adj_value(s, blk, i0 + 1, d1, dd1, u1, t1, adj_z_blk_out)
    _act_adj_value(s, blk, i0 + 2, d2, dd2, u2, t2, adj_z_blk_out)
    _act_adj_value(s, blk, i0 + 3, d3, dd3, u3, t3, adj_z_blk_out)
    _act_adj_value(s, blk, i0 + 4, d4, dd4, u4, t4, adj_z_blk_out)
    _act_adj_value(s, blk, i0 + 5, d5, dd5, u5, t5, adj_z_blk_out)
    _act_adj_value(s, blk, i0 + 6, d6, dd6, u6, t6, adj_z_blk_out)
    _act_adj_value(s, blk, i0 + 7, d7, dd7, u7, t7, adj_z_blk_out)


@wp.func
def _act_adj_n2(
    s: int, blk: int, i: int, act: int, u: Any, v0: Any, v1: Any,
    z_blk_in: wp.array3d(dtype=Any), jz_blk_in: wp.array4d(dtype=Any),
    adj_z_blk_out: wp.array3d(dtype=Any), adj_jz_blk_out: wp.array4d(dtype=Any),
):  # fmt: skip
    """Input i (skipped past n_in) of a two-tangent layer: adj_jz_k = act'(z) v_k and
    adj_z = act'(z) u + act''(z) (v_0 jz_0 + v_1 jz_1)."""
    if i < z_blk_in.shape[2]:
        d, dd = _slope_curv_vec(z_blk_in[s, blk, i], act)
        t = wp.cw_mul(v0, jz_blk_in[s, blk, 0, i]) + wp.cw_mul(v1, jz_blk_in[s, blk, 1, i])
        adj_jz_blk_out[s, blk, 0, i] = wp.cw_mul(d, v0)
        adj_jz_blk_out[s, blk, 1, i] = wp.cw_mul(d, v1)
        adj_z_blk_out[s, blk, i] = wp.cw_mul(d, u) + wp.cw_mul(dd, t)


@wp.func
def _fma_output_n2(
    s: int,
    blk: int,
    o: int,
    i0: int,
    i1: int,
    i2: int,
    i3: int,
    w_in: wp.array3d(dtype=Any),
    adj_z_blk_in: wp.array3d(dtype=Any),
    adj_jz_blk_in: wp.array4d(dtype=Any),
    u0: Any, u1: Any, u2: Any, u3: Any, a0: Any, a1: Any, a2: Any, a3: Any,
    c0: Any, c1: Any, c2: Any, c3: Any,
):  # fmt: skip
    """Output o's multiply-adds into inputs i0..i3 of W^T adj_z (u) and of both W^T adj_jz_k (a, c):
    each loaded weight feeds three FMAs."""
    g = adj_z_blk_in[s, blk, o]
    t0 = adj_jz_blk_in[s, blk, 0, o]
    t1 = adj_jz_blk_in[s, blk, 1, o]
    w0 = w_in[s, o, i0]
    w1 = w_in[s, o, i1]
    w2 = w_in[s, o, i2]
    w3 = w_in[s, o, i3]
    return (
        u0 + w0 * g, u1 + w1 * g, u2 + w2 * g, u3 + w3 * g,
        a0 + w0 * t0, a1 + w1 * t0, a2 + w2 * t0, a3 + w3 * t0,
        c0 + w0 * t1, c1 + w1 * t1, c2 + w2 * t1, c3 + w3 * t1,
    )  # fmt: skip


@wp.kernel
def dense_act_blk_bwd_input_n2_kernel(
    w_in: wp.array3d(dtype=Any),
    z_blk_in: wp.array3d(dtype=Any),
    jz_blk_in: wp.array4d(dtype=Any),
    act_in: int,
    adj_z_blk_in: wp.array3d(dtype=Any),
    adj_jz_blk_in: wp.array4d(dtype=Any),
    adj_z_blk_out: wp.array3d(dtype=Any),
    adj_jz_blk_out: wp.array4d(dtype=Any),
):
    """dense_act_blk_bwd_input_kernel for two tangents (n = 2): u = W^T adj_z and both
    v_k = W^T adj_jz_k in one pass over the outputs, so each loaded weight feeds three FMAs (12
    accumulators); four inputs per thread (s, block, input group), clamped."""
    s, blk, ig = wp.tid()
    m = w_in.shape[2] - 1
    i0 = ig * 4
    i1 = wp.min(i0 + 1, m)
    i2 = wp.min(i0 + 2, m)
    i3 = wp.min(i0 + 3, m)
    zero = adj_z_blk_in[s, blk, 0] * w_in.dtype(0.0)
    u0 = zero * w_in.dtype(1.0)
    u1 = zero * w_in.dtype(1.0)
    u2 = zero * w_in.dtype(1.0)
    u3 = zero * w_in.dtype(1.0)
    a0 = zero * w_in.dtype(1.0)
    a1 = zero * w_in.dtype(1.0)
    a2 = zero * w_in.dtype(1.0)
    a3 = zero * w_in.dtype(1.0)
    c0 = zero * w_in.dtype(1.0)
    c1 = zero * w_in.dtype(1.0)
    c2 = zero * w_in.dtype(1.0)
    c3 = zero * w_in.dtype(1.0)
    n_out = w_in.shape[1]
    for o2 in range(n_out // 2):  # two outputs per trip: half the loop and index overhead per FMA
        o = _nonneg(2 * o2)
        u0, u1, u2, u3, a0, a1, a2, a3, c0, c1, c2, c3 = _fma_output_n2(
            s, blk, o, i0, i1, i2, i3, w_in, adj_z_blk_in, adj_jz_blk_in,
            u0, u1, u2, u3, a0, a1, a2, a3, c0, c1, c2, c3,
        )  # fmt: skip
        u0, u1, u2, u3, a0, a1, a2, a3, c0, c1, c2, c3 = _fma_output_n2(
            s, blk, o + 1, i0, i1, i2, i3, w_in, adj_z_blk_in, adj_jz_blk_in,
            u0, u1, u2, u3, a0, a1, a2, a3, c0, c1, c2, c3,
        )  # fmt: skip
    if n_out % 2 == 1:
        u0, u1, u2, u3, a0, a1, a2, a3, c0, c1, c2, c3 = _fma_output_n2(
            s, blk, n_out - 1, i0, i1, i2, i3, w_in, adj_z_blk_in, adj_jz_blk_in,
            u0, u1, u2, u3, a0, a1, a2, a3, c0, c1, c2, c3,
        )  # fmt: skip
    _act_adj_n2(s, blk, i0, act_in, u0, a0, c0, z_blk_in, jz_blk_in, adj_z_blk_out, adj_jz_blk_out)
    _act_adj_n2(s, blk, i0 + 1, act_in, u1, a1, c1, z_blk_in, jz_blk_in, adj_z_blk_out, adj_jz_blk_out)
    _act_adj_n2(s, blk, i0 + 2, act_in, u2, a2, c2, z_blk_in, jz_blk_in, adj_z_blk_out, adj_jz_blk_out)
    _act_adj_n2(s, blk, i0 + 3, act_in, u3, a3, c3, z_blk_in, jz_blk_in, adj_z_blk_out, adj_jz_blk_out)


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
    for o_ in range(n_out):
        o = _nonneg(o_)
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
    for k_ in range(n):
        k = _nonneg(k_)
        v0 = zero + zero
        v1 = zero + zero
        v2 = zero + zero
        v3 = zero + zero
        if accumulate != 0:
            v0 = adj_jh_blk_out[s, blk, k, i0]
            v1 = adj_jh_blk_out[s, blk, k, i1]
            v2 = adj_jh_blk_out[s, blk, k, i2]
            v3 = adj_jh_blk_out[s, blk, k, i3]
        for o_ in range(n_out):
            o = _nonneg(o_)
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
    partial sums added atomically; the input group past the last (ig = ceil(n_in / 4)) sums the
    bias. Padding lanes carry zero adjoints, so they add nothing."""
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
    blk0 = chunk * chunk_blocks
    blk1 = wp.min(blk0 + chunk_blocks, nblk)
    if i0 >= n_in:  # the bias group: its own threads (a bias loop after the FMA loop ran ~8x slower)
        b0 = zero
        b1 = zero
        b2 = zero
        b3 = zero
        for blk_ in range(blk0, blk1):
            blk = _nonneg(blk_)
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
        return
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
    for blk_ in range(blk0, blk1):  # values: adj_z h^T
        blk = _nonneg(blk_)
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
    for blk_ in range(blk0, blk1):  # tangents: adj_jz jh^T
        blk = _nonneg(blk_)
        for k_ in range(n):
            k = _nonneg(k_)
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


@wp.func
def _add_lane_sums8(
    s: int, o: int, i0: int, one: Any,
    c0: Any, c1: Any, c2: Any, c3: Any, c4: Any, c5: Any, c6: Any, c7: Any,
    adj_w_out: wp.array3d(dtype=Any),
):  # fmt: skip
    """adj_W[s, o, i0 .. i0 + 7] += lane sums of c0 .. c7 (row o >= rows skipped)."""
    if o < adj_w_out.shape[1]:
        wp.atomic_add(adj_w_out, s, o, i0, wp.dot(c0, one))
        wp.atomic_add(adj_w_out, s, o, i0 + 1, wp.dot(c1, one))
        wp.atomic_add(adj_w_out, s, o, i0 + 2, wp.dot(c2, one))
        wp.atomic_add(adj_w_out, s, o, i0 + 3, wp.dot(c3, one))
        wp.atomic_add(adj_w_out, s, o, i0 + 4, wp.dot(c4, one))
        wp.atomic_add(adj_w_out, s, o, i0 + 5, wp.dot(c5, one))
        wp.atomic_add(adj_w_out, s, o, i0 + 6, wp.dot(c6, one))
        wp.atomic_add(adj_w_out, s, o, i0 + 7, wp.dot(c7, one))


@wp.kernel
def dense_blk_bwd_weights_strip_kernel(
    h_blk_in: wp.array3d(dtype=Any),
    jh_blk_in: wp.array4d(dtype=Any),
    ones_blk_in: wp.array(dtype=Any),
    adj_z_blk_in: wp.array3d(dtype=Any),
    adj_jz_blk_in: wp.array4d(dtype=Any),
    chunk_blocks: int,
    adj_w_out: wp.array3d(dtype=Any),
    adj_b_out: wp.array2d(dtype=Any),
):
    """dense_blk_bwd_weights_kernel for n_in % 8 == 0 (adj_W [S, rows, n_in] += sum_b adj_z h^T
    + adj_jz jh^T, adj_b [S, rows] += sum_b adj_z): a 2 x 8 strip of W, rows clamped, inputs not
    (the clamped 4 x 4 tile vectorised with gathers; this measured ~2x faster); thread per (s,
    chunk of chunk_blocks lane blocks, row pair, input group), plus one input group
    (ig = n_in / 8) for the bias (a bias loop after the strip's loop measured ~8x slower)."""
    s, chunk, og, ig = wp.tid()
    rows = adj_w_out.shape[1]
    n = jh_blk_in.shape[2]
    one = ones_blk_in[0]
    zero = one * adj_w_out.dtype(0.0)
    blk0 = chunk * chunk_blocks
    blk1 = wp.min(blk0 + chunk_blocks, h_blk_in.shape[1])
    o0 = og * 2
    o1 = wp.min(o0 + 1, rows - 1)
    if ig * 8 >= adj_w_out.shape[2]:
        b0 = zero
        b1 = zero
        for blk_ in range(blk0, blk1):
            blk = _nonneg(blk_)
            b0 = b0 + adj_z_blk_in[s, blk, o0]
            b1 = b1 + adj_z_blk_in[s, blk, o1]
        wp.atomic_add(adj_b_out, s, o0, wp.dot(b0, one))
        if o0 + 1 < rows:
            wp.atomic_add(adj_b_out, s, o0 + 1, wp.dot(b1, one))
    else:
        i0 = ig * 8
        c0, c1, c2, c3, c4, c5, c6, c7 = _zeros8(zero)
        e0, e1, e2, e3, e4, e5, e6, e7 = _zeros8(zero)
        for blk_ in range(blk0, blk1):
            blk = _nonneg(blk_)
            a0 = adj_z_blk_in[s, blk, o0]
            a1 = adj_z_blk_in[s, blk, o1]
            x = h_blk_in[s, blk, i0]
            c0 = c0 + wp.cw_mul(a0, x)
            e0 = e0 + wp.cw_mul(a1, x)
            x = h_blk_in[s, blk, i0 + 1]
            c1 = c1 + wp.cw_mul(a0, x)
            e1 = e1 + wp.cw_mul(a1, x)
            x = h_blk_in[s, blk, i0 + 2]
            c2 = c2 + wp.cw_mul(a0, x)
            e2 = e2 + wp.cw_mul(a1, x)
            x = h_blk_in[s, blk, i0 + 3]
            c3 = c3 + wp.cw_mul(a0, x)
            e3 = e3 + wp.cw_mul(a1, x)
            x = h_blk_in[s, blk, i0 + 4]
            c4 = c4 + wp.cw_mul(a0, x)
            e4 = e4 + wp.cw_mul(a1, x)
            x = h_blk_in[s, blk, i0 + 5]
            c5 = c5 + wp.cw_mul(a0, x)
            e5 = e5 + wp.cw_mul(a1, x)
            x = h_blk_in[s, blk, i0 + 6]
            c6 = c6 + wp.cw_mul(a0, x)
            e6 = e6 + wp.cw_mul(a1, x)
            x = h_blk_in[s, blk, i0 + 7]
            c7 = c7 + wp.cw_mul(a0, x)
            e7 = e7 + wp.cw_mul(a1, x)
            for k_ in range(n):
                k = _nonneg(k_)
                a0 = adj_jz_blk_in[s, blk, k, o0]
                a1 = adj_jz_blk_in[s, blk, k, o1]
                x = jh_blk_in[s, blk, k, i0]
                c0 = c0 + wp.cw_mul(a0, x)
                e0 = e0 + wp.cw_mul(a1, x)
                x = jh_blk_in[s, blk, k, i0 + 1]
                c1 = c1 + wp.cw_mul(a0, x)
                e1 = e1 + wp.cw_mul(a1, x)
                x = jh_blk_in[s, blk, k, i0 + 2]
                c2 = c2 + wp.cw_mul(a0, x)
                e2 = e2 + wp.cw_mul(a1, x)
                x = jh_blk_in[s, blk, k, i0 + 3]
                c3 = c3 + wp.cw_mul(a0, x)
                e3 = e3 + wp.cw_mul(a1, x)
                x = jh_blk_in[s, blk, k, i0 + 4]
                c4 = c4 + wp.cw_mul(a0, x)
                e4 = e4 + wp.cw_mul(a1, x)
                x = jh_blk_in[s, blk, k, i0 + 5]
                c5 = c5 + wp.cw_mul(a0, x)
                e5 = e5 + wp.cw_mul(a1, x)
                x = jh_blk_in[s, blk, k, i0 + 6]
                c6 = c6 + wp.cw_mul(a0, x)
                e6 = e6 + wp.cw_mul(a1, x)
                x = jh_blk_in[s, blk, k, i0 + 7]
                c7 = c7 + wp.cw_mul(a0, x)
                e7 = e7 + wp.cw_mul(a1, x)
        _add_lane_sums8(s, o0, i0, one, c0, c1, c2, c3, c4, c5, c6, c7, adj_w_out)
        _add_lane_sums8(s, o0 + 1, i0, one, e0, e1, e2, e3, e4, e5, e6, e7, adj_w_out)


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
    for k_ in range(n):
        k = _nonneg(k_)
        v = zero
        for lane in range(wp.static(LANES)):
            b = blk * LANES + lane
            if b < nb:
                v[lane] = jz_in[s, b, k, r]
        jz_blk_out[s, blk, k, r] = v
