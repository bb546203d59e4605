"""Warp kernels of the networks of the structured DeLaN / HNN models: features, dense layers with
their forward-mode tangents and the fused depth-2 network; their hand-written adjoints live in
:mod:`warp_kernels.network_bwd_kernels`.

The dynamics kernels that consume these outputs live in :mod:`warp_kernels.kernels`; all three files
use the same module options (``enable_backward`` off, :data:`CPU_FLAGS`). Layout and conventions
are described in :mod:`warp_kernels.kernels`.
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
FWD_ROWS = 8  # output rows per thread in dense_blk_fwd_kernel (hard-coded there)
# Adjoint kernels (network_bwd_kernels; the counts are hard-coded there):
ROWS_PER_THREAD = 4  # inputs / rows per thread in dense_blk_bwd_input/weights kernels
WGRAD_CHUNK = 8  # lane blocks per thread in dense_blk_bwd_weights_kernel (128 states)
STRIP_ROWS = 2  # rows per thread in dense_blk_bwd_weights_strip_kernel
STRIP_INPUTS = 8  # inputs per thread there (n_in % 8 == 0) and in dense_act_blk_bwd_input_kernel
# Lane blocks per thread there: as many as keep the chunk's inputs h, jh within ~this many bytes
# (L2; measured best: ~32 blocks at n = 2, width 64; ~8 at n = 4, width 128), 4 to 64.
STRIP_CACHE_BYTES = 384 * 1024
LANES = 16  # states per lane vector in the network kernels (AVX-512: 16 float32)


# ----------------------------------------------------------------------------- scalar helpers
@wp.func
def _nonneg(i: int):
    """``i``, known to the C++ compiler to be >= 0. Warp's array indexing wraps negative indices
    (Python's ``a[-1]``): a sign test and an add per index that the compiler drops only where it can
    prove the index non-negative, which it cannot for a ``range`` loop's variable. Indexing with
    ``_nonneg(i)`` in an inner loop measured ~9 % off a whole RK4 step (n = 2, width 64)."""
    return wp.max(i, 0)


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


@wp.kernel
def activation_blk_kernel(
    z_blk_in: wp.array(dtype=Any), kind: int, h_blk_out: wp.array(dtype=Any), d_blk_out: wp.array(dtype=Any)
):
    """act(z) and act'(z) of lane vectors (_act_slope_vec: the network kernels' own code path, for
    the accuracy tests of :mod:`warp_kernels.fastmath`); thread per lane vector."""
    i = wp.tid()
    h, d = _act_slope_vec(z_blk_in[i], kind)
    h_blk_out[i] = h
    d_blk_out[i] = d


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
def _fma_input_n2(
    s: int,
    blk: int,
    i: int,
    o0: int,
    o1: int,
    o2: int,
    o3: int,
    w_in: wp.array3d(dtype=Any),
    h_blk_in: wp.array3d(dtype=Any),
    jh_blk_in: wp.array4d(dtype=Any),
    z0: Any, z1: Any, z2: Any, z3: Any, a0: Any, a1: Any, a2: Any, a3: Any,
    c0: Any, c1: Any, c2: Any, c3: Any,
):  # fmt: skip
    """Input i's multiply-adds into rows o0..o3 of a two-tangent layer: the value (z) and both
    tangent (a, c) accumulators; each loaded weight feeds three FMAs."""
    hv = h_blk_in[s, blk, i]
    j0 = jh_blk_in[s, blk, 0, i]
    j1 = jh_blk_in[s, blk, 1, i]
    w0 = w_in[s, o0, i]
    w1 = w_in[s, o1, i]
    w2 = w_in[s, o2, i]
    w3 = w_in[s, o3, i]
    return (
        z0 + w0 * hv, z1 + w1 * hv, z2 + w2 * hv, z3 + w3 * hv,
        a0 + w0 * j0, a1 + w1 * j0, a2 + w2 * j0, a3 + w3 * j0,
        c0 + w0 * j1, c1 + w1 * j1, c2 + w2 * j1, c3 + w3 * j1,
    )  # fmt: skip


@wp.func
def _dense_rows4_n2(
    s: int,
    blk: int,
    o0: int,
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
    """Output rows o0 .. o0 + 3 of a layer with two tangents (n = 2): the value and both tangent
    sums in one pass over the inputs, so each loaded weight feeds three FMAs (12 accumulators;
    measured 1.35x the separate passes on a 64 x 64 layer). Rows past the end are clamped."""
    rows = w_in.shape[1]
    o1 = wp.min(o0 + 1, rows - 1)
    o2 = wp.min(o0 + 2, rows - 1)
    o3 = wp.min(o0 + 3, rows - 1)
    one = ones_blk_in[0]
    z0 = b_in[s, o0] * one
    z1 = b_in[s, o1] * one
    z2 = b_in[s, o2] * one
    z3 = b_in[s, o3] * one
    a0 = one * w_in.dtype(0.0)
    a1 = one * w_in.dtype(0.0)
    a2 = one * w_in.dtype(0.0)
    a3 = one * w_in.dtype(0.0)
    c0 = one * w_in.dtype(0.0)
    c1 = one * w_in.dtype(0.0)
    c2 = one * w_in.dtype(0.0)
    c3 = one * w_in.dtype(0.0)
    n_in = w_in.shape[2]
    for i2 in range(n_in // 2):  # two inputs per trip: half the loop and index overhead per FMA
        i = _nonneg(2 * i2)
        z0, z1, z2, z3, a0, a1, a2, a3, c0, c1, c2, c3 = _fma_input_n2(
            s, blk, i, o0, o1, o2, o3, w_in, h_blk_in, jh_blk_in,
            z0, z1, z2, z3, a0, a1, a2, a3, c0, c1, c2, c3,
        )  # fmt: skip
        z0, z1, z2, z3, a0, a1, a2, a3, c0, c1, c2, c3 = _fma_input_n2(
            s, blk, i + 1, o0, o1, o2, o3, w_in, h_blk_in, jh_blk_in,
            z0, z1, z2, z3, a0, a1, a2, a3, c0, c1, c2, c3,
        )  # fmt: skip
    if n_in % 2 == 1:
        z0, z1, z2, z3, a0, a1, a2, a3, c0, c1, c2, c3 = _fma_input_n2(
            s, blk, n_in - 1, o0, o1, o2, o3, w_in, h_blk_in, jh_blk_in,
            z0, z1, z2, z3, a0, a1, a2, a3, c0, c1, c2, c3,
        )  # fmt: skip
    _store_row_n2(o0, z0, a0, c0, act_out, s, blk, rows, z_blk_out, jz_blk_out, h_blk_out, jh_blk_out)
    _store_row_n2(o0 + 1, z1, a1, c1, act_out, s, blk, rows, z_blk_out, jz_blk_out, h_blk_out, jh_blk_out)
    _store_row_n2(o0 + 2, z2, a2, c2, act_out, s, blk, rows, z_blk_out, jz_blk_out, h_blk_out, jh_blk_out)
    _store_row_n2(o0 + 3, z3, a3, c3, act_out, s, blk, rows, z_blk_out, jz_blk_out, h_blk_out, jh_blk_out)


@wp.func
def _store_row_n2(
    o: int,
    z: Any,
    jz0: Any,
    jz1: Any,
    act_out: int,
    s: int,
    blk: int,
    rows: int,
    z_blk_out: wp.array3d(dtype=Any),
    jz_blk_out: wp.array4d(dtype=Any),
    h_blk_out: wp.array3d(dtype=Any),
    jh_blk_out: wp.array4d(dtype=Any),
):
    """Store row o (if o < rows) of a two-tangent layer: z, act(z), jz and act'(z) jz."""
    da = _store_value(o, z, act_out, s, blk, rows, z_blk_out, h_blk_out)
    _store_tangent(o, da, jz0, 0, s, blk, rows, jz_blk_out, jh_blk_out)
    _store_tangent(o, da, jz1, 1, s, blk, rows, jz_blk_out, jh_blk_out)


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
    if jh_blk_in.shape[2] == 2:
        for half in range(2):
            if og * 8 + half * 4 < w_in.shape[1]:
                _dense_rows4_n2(
                    s, blk, og * 8 + half * 4, w_in, b_in, ones_blk_in, h_blk_in, jh_blk_in, act_out,
                    z_blk_out, jz_blk_out, h_blk_out, jh_blk_out,
                )  # fmt: skip
    else:
        _dense_group_any(
            s, blk, og, w_in, b_in, ones_blk_in, h_blk_in, jh_blk_in, act_out, z_blk_out, jz_blk_out,
            h_blk_out, jh_blk_out,
        )  # fmt: skip


@wp.func
def _fma_input8(
    s: int, i: int, o0: int, o1: int, o2: int, o3: int, o4: int, o5: int, o6: int, o7: int,
    w_in: wp.array3d(dtype=Any), x: Any,
    z0: Any, z1: Any, z2: Any, z3: Any, z4: Any, z5: Any, z6: Any, z7: Any,
):  # fmt: skip
    """Input i's multiply-adds into eight rows' accumulators: z_r + W[o_r, i] x (x: input i's value or
    one of its tangents, a lane vector)."""
    return (
        z0 + w_in[s, o0, i] * x, z1 + w_in[s, o1, i] * x, z2 + w_in[s, o2, i] * x, z3 + w_in[s, o3, i] * x,
        z4 + w_in[s, o4, i] * x, z5 + w_in[s, o5, i] * x, z6 + w_in[s, o6, i] * x, z7 + w_in[s, o7, i] * x,
    )  # fmt: skip


@wp.func
def _dense_group_any(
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
    """_dense_group for any number of tangents: the value pass, then one pass per tangent."""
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
    for i2 in range(n_in // 2):  # two inputs per trip (as _dense_rows4_n2)
        i = _nonneg(2 * i2)
        z0, z1, z2, z3, z4, z5, z6, z7 = _fma_input8(
            s, i, o0, o1, o2, o3, o4, o5, o6, o7, w_in, h_blk_in[s, blk, i],
            z0, z1, z2, z3, z4, z5, z6, z7,
        )  # fmt: skip
        z0, z1, z2, z3, z4, z5, z6, z7 = _fma_input8(
            s, i + 1, o0, o1, o2, o3, o4, o5, o6, o7, w_in, h_blk_in[s, blk, i + 1],
            z0, z1, z2, z3, z4, z5, z6, z7,
        )  # fmt: skip
    if n_in % 2 == 1:
        z0, z1, z2, z3, z4, z5, z6, z7 = _fma_input8(
            s, n_in - 1, o0, o1, o2, o3, o4, o5, o6, o7, w_in, h_blk_in[s, blk, n_in - 1],
            z0, z1, z2, z3, z4, z5, z6, z7,
        )  # fmt: skip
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
        for i2 in range(n_in // 2):
            i = _nonneg(2 * i2)
            a0, a1, a2, a3, a4, a5, a6, a7 = _fma_input8(
                s, i, o0, o1, o2, o3, o4, o5, o6, o7, w_in, jh_blk_in[s, blk, k, i],
                a0, a1, a2, a3, a4, a5, a6, a7,
            )  # fmt: skip
            a0, a1, a2, a3, a4, a5, a6, a7 = _fma_input8(
                s, i + 1, o0, o1, o2, o3, o4, o5, o6, o7, w_in, jh_blk_in[s, blk, k, i + 1],
                a0, a1, a2, a3, a4, a5, a6, a7,
            )  # fmt: skip
        if n_in % 2 == 1:
            a0, a1, a2, a3, a4, a5, a6, a7 = _fma_input8(
                s, n_in - 1, o0, o1, o2, o3, o4, o5, o6, o7, w_in, jh_blk_in[s, blk, k, n_in - 1],
                a0, a1, a2, a3, a4, a5, a6, a7,
            )  # fmt: skip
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
