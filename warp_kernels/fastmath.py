"""Branch-free activations that the C++ compiler can vectorise across the 16 state lanes.

libm's ``exp`` / ``log`` are opaque calls, so a lane loop that calls them runs one lane at a time
(in the float64 single-state controller kernel they were ~40 % of its time). The overloads here use
only arithmetic, ``floor``, ``where`` and a bit cast -- exp by Cody-Waite range reduction and a
polynomial, ``log1p`` of ``e`` in (0, 1] by the atanh series -- so an unrolled 16-lane loop becomes
AVX-512 code.

Accuracy (``tests/test_warp_fastmath.py`` checks both against numpy over the whole range):
- float32: degree-6 exp, series to s^15; relative error < 1e-6 (a few float32 ulp).
- float64: degree-13 Taylor exp (tanh by an expm1 of the same reduction), series to s^33 (both
  truncations < 2e-17); relative error < 1e-15 (a few float64 ulp), so the float64 kernels stay
  the accuracy reference (tested to 1e-10).

Only ``wp.func``s live here: they are compiled into the kernels' modules, no second Warp module is
built.
"""

from __future__ import annotations

import math

import warp as wp

_LOG2E = 1.44269504088896341
_LN2_HI = 0.693359375
_LN2_LO = -2.12194440e-4
_LN2_HI_F64 = 6.93147180369123816490e-01  # fdlibm's split of ln 2: k * hi is exact for |k| < 2^11
_LN2_LO_F64 = 1.90821492927058770002e-10
_EXP_F64 = [1.0 / math.factorial(k) for k in range(14)]  # Taylor coefficients of exp, 1/0! .. 1/13!
_ATANH_F64 = [1.0 / (2 * j + 1) for j in range(17)]  # 2 atanh(s) = 2 s (1 + s^2/3 + ... + s^32/33)


@wp.func
def exp_neg_f32(y: wp.float32):
    """exp(y) for y <= 0 (clamped at -87: underflows to ~1.6e-38, never to 0 or a denormal)."""
    y = wp.max(y, wp.float32(-87.0))
    k = wp.floor(y * wp.float32(_LOG2E) + wp.float32(0.5))
    r = y - k * wp.float32(_LN2_HI) - k * wp.float32(_LN2_LO)
    p = wp.float32(1.9875691500e-4)
    p = p * r + wp.float32(1.3981999507e-3)
    p = p * r + wp.float32(8.3334519073e-3)
    p = p * r + wp.float32(4.1665795894e-2)
    p = p * r + wp.float32(1.6666665459e-1)
    p = p * r + wp.float32(5.0000001201e-1)
    p = p * r * r + r + wp.float32(1.0)
    scale = wp.cast((wp.int32(k) + 127) * 8388608, wp.float32)
    return p * scale


@wp.func
def log1p_unit_f32(e: wp.float32):
    """log(1 + e) for e in [0, 1]: 2 atanh(s), s = e / (2 + e) <= 1/3, series to s^15."""
    s = e / (wp.float32(2.0) + e)
    s2 = s * s
    p = wp.float32(1.0 / 15.0)
    p = p * s2 + wp.float32(1.0 / 13.0)
    p = p * s2 + wp.float32(1.0 / 11.0)
    p = p * s2 + wp.float32(1.0 / 9.0)
    p = p * s2 + wp.float32(1.0 / 7.0)
    p = p * s2 + wp.float32(1.0 / 5.0)
    p = p * s2 + wp.float32(1.0 / 3.0)
    p = p * s2 + wp.float32(1.0)
    return wp.float32(2.0) * s * p


@wp.func
def _exp_reduce_f64(y: wp.float64):
    """y = k ln2 + r with |r| <= ln2 / 2 (y clamped at -708 first): (k, r, q) with
    exp(r) = 1 + r q(r), q the degree-12 Taylor polynomial (truncation < 2e-17 relative)."""
    y = wp.max(y, wp.float64(-708.0))
    k = wp.floor(y * wp.float64(_LOG2E) + wp.float64(0.5))
    r = (y - k * wp.float64(_LN2_HI_F64)) - k * wp.float64(_LN2_LO_F64)
    q = wp.float64(wp.static(_EXP_F64[13]))
    q = q * r + wp.float64(wp.static(_EXP_F64[12]))
    q = q * r + wp.float64(wp.static(_EXP_F64[11]))
    q = q * r + wp.float64(wp.static(_EXP_F64[10]))
    q = q * r + wp.float64(wp.static(_EXP_F64[9]))
    q = q * r + wp.float64(wp.static(_EXP_F64[8]))
    q = q * r + wp.float64(wp.static(_EXP_F64[7]))
    q = q * r + wp.float64(wp.static(_EXP_F64[6]))
    q = q * r + wp.float64(wp.static(_EXP_F64[5]))
    q = q * r + wp.float64(wp.static(_EXP_F64[4]))
    q = q * r + wp.float64(wp.static(_EXP_F64[3]))
    q = q * r + wp.float64(wp.static(_EXP_F64[2]))
    q = q * r + wp.float64(wp.static(_EXP_F64[1]))
    return k, r, q


@wp.func
def _pow2_f64(k: wp.float64):
    """2^k for integral k in [-1022, 1023], by building the exponent bits."""
    return wp.cast((wp.int64(k) + wp.int64(1023)) * wp.int64(4503599627370496), wp.float64)


@wp.func
def exp_neg_f64(y: wp.float64):
    """exp(y) for y <= 0 (clamped at -708: ~3e-308, never 0 or a denormal)."""
    k, r, q = _exp_reduce_f64(y)
    return (wp.float64(1.0) + r * q) * _pow2_f64(k)


@wp.func
def expm1_neg_f64(y: wp.float64):
    """exp(y) - 1 for y <= 0, accurate relative to itself near 0 (r q(r) directly where k = 0)."""
    k, r, q = _exp_reduce_f64(y)
    rq = r * q
    return wp.where(k == wp.float64(0.0), rq, (wp.float64(1.0) + rq) * _pow2_f64(k) - wp.float64(1.0))


@wp.func
def log1p_unit_f64(e: wp.float64):
    """log(1 + e) for e in [0, 1]: 2 atanh(s), s = e / (2 + e) <= 1/3, series to s^33."""
    s = e / (wp.float64(2.0) + e)
    s2 = s * s
    p = wp.float64(wp.static(_ATANH_F64[16]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[15]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[14]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[13]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[12]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[11]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[10]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[9]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[8]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[7]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[6]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[5]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[4]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[3]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[2]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[1]))
    p = p * s2 + wp.float64(wp.static(_ATANH_F64[0]))
    return wp.float64(2.0) * s * p


@wp.func
def softplus_slope(x: wp.float32):
    """(softplus(x), sigmoid(x)) with one fast exp, branch-free."""
    e = exp_neg_f32(-wp.abs(x))
    sp = wp.max(x, wp.float32(0.0)) + log1p_unit_f32(e)
    r = wp.float32(1.0) / (wp.float32(1.0) + e)
    return sp, wp.where(x < wp.float32(0.0), e * r, r)


@wp.func
def softplus_slope(x: wp.float64):  # noqa: F811 (a Warp overload, chosen by argument type)
    """(softplus(x), sigmoid(x)) with one fast exp, branch-free (float64)."""
    one = wp.float64(1.0)
    e = exp_neg_f64(-wp.abs(x))
    sp = wp.max(x, wp.float64(0.0)) + log1p_unit_f64(e)
    r = one / (one + e)
    return sp, wp.where(x < wp.float64(0.0), e * r, r)


@wp.func
def tanh_fast(x: wp.float32):
    """tanh(x) with one fast exp, branch-free (absolute error ~1e-7)."""
    e = exp_neg_f32(wp.float32(-2.0) * wp.abs(x))
    t = (wp.float32(1.0) - e) / (wp.float32(1.0) + e)
    return wp.where(x < wp.float32(0.0), -t, t)


@wp.func
def tanh_fast(x: wp.float64):  # noqa: F811 (a Warp overload, chosen by argument type)
    """tanh(x) = -m / (2 + m), m = expm1(-2 |x|), branch-free (float64; relative error a few ulp
    down to the smallest x)."""
    m = expm1_neg_f64(wp.float64(-2.0) * wp.abs(x))
    t = -m / (wp.float64(2.0) + m)
    return wp.where(x < wp.float64(0.0), -t, t)


@wp.func
def sigmoid_fast(x: wp.float32):
    """sigmoid(x) with one fast exp, branch-free."""
    e = exp_neg_f32(-wp.abs(x))
    r = wp.float32(1.0) / (wp.float32(1.0) + e)
    return wp.where(x < wp.float32(0.0), e * r, r)


@wp.func
def sigmoid_fast(x: wp.float64):  # noqa: F811 (a Warp overload, chosen by argument type)
    """sigmoid(x) with one fast exp, branch-free (float64)."""
    one = wp.float64(1.0)
    e = exp_neg_f64(-wp.abs(x))
    r = one / (one + e)
    return wp.where(x < wp.float64(0.0), e * r, r)


@wp.func
def softplus_fast(x: wp.float32):
    """softplus(x) with one fast exp, branch-free."""
    return wp.max(x, wp.float32(0.0)) + log1p_unit_f32(exp_neg_f32(-wp.abs(x)))


@wp.func
def softplus_fast(x: wp.float64):  # noqa: F811 (a Warp overload, chosen by argument type)
    """softplus(x) with one fast exp, branch-free (float64)."""
    return wp.max(x, wp.float64(0.0)) + log1p_unit_f64(exp_neg_f64(-wp.abs(x)))
