"""Branch-free float32 activations that the C++ compiler can vectorise across the 16 state lanes.

libm's ``expf`` / ``logf`` are opaque calls, so a lane loop that calls them runs one lane at a
time. The float32 overloads here use only arithmetic, ``floor``, ``where`` and a bit cast (exp by
Cody-Waite range reduction and a degree-6 polynomial, ``log1p`` of ``e`` in (0, 1] by the atanh
series), so an unrolled 16-lane loop becomes AVX-512 code. Accuracy: a few float32 ulp (relative
error < 1e-6 over the whole range). The float64 overloads keep libm (the float64 kernels are the
accuracy reference, tested to 1e-10). Only ``wp.func``s live here: they are compiled into the
kernels' module (``warp_kernels.kernels``), no second Warp module is built.
"""

from __future__ import annotations

import warp as wp

_LOG2E = 1.44269504088896341
_LN2_HI = 0.693359375
_LN2_LO = -2.12194440e-4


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
def softplus_slope(x: wp.float32):
    """(softplus(x), sigmoid(x)) with one fast exp, branch-free."""
    e = exp_neg_f32(-wp.abs(x))
    sp = wp.max(x, wp.float32(0.0)) + log1p_unit_f32(e)
    r = wp.float32(1.0) / (wp.float32(1.0) + e)
    return sp, wp.where(x < wp.float32(0.0), e * r, r)


@wp.func
def softplus_slope(x: wp.float64):  # noqa: F811 (a Warp overload, chosen by argument type)
    """(softplus(x), sigmoid(x)) with libm (float64)."""
    one = wp.float64(1.0)
    e = wp.exp(-wp.abs(x))
    sp = wp.max(x, wp.float64(0.0)) + wp.log(one + e)
    r = one / (one + e)
    if x < wp.float64(0.0):
        r = e * r
    return sp, r


@wp.func
def tanh_fast(x: wp.float32):
    """tanh(x) with one fast exp, branch-free (absolute error ~1e-7)."""
    e = exp_neg_f32(wp.float32(-2.0) * wp.abs(x))
    t = (wp.float32(1.0) - e) / (wp.float32(1.0) + e)
    return wp.where(x < wp.float32(0.0), -t, t)


@wp.func
def tanh_fast(x: wp.float64):  # noqa: F811 (a Warp overload, chosen by argument type)
    """tanh(x) with libm (float64)."""
    return wp.tanh(x)


@wp.func
def sigmoid_fast(x: wp.float32):
    """sigmoid(x) with one fast exp, branch-free."""
    e = exp_neg_f32(-wp.abs(x))
    r = wp.float32(1.0) / (wp.float32(1.0) + e)
    return wp.where(x < wp.float32(0.0), e * r, r)


@wp.func
def sigmoid_fast(x: wp.float64):  # noqa: F811 (a Warp overload, chosen by argument type)
    """sigmoid(x) with libm (float64)."""
    one = wp.float64(1.0)
    return one / (one + wp.exp(-x))


@wp.func
def softplus_fast(x: wp.float32):
    """softplus(x) with one fast exp, branch-free."""
    return wp.max(x, wp.float32(0.0)) + log1p_unit_f32(exp_neg_f32(-wp.abs(x)))


@wp.func
def softplus_fast(x: wp.float64):  # noqa: F811 (a Warp overload, chosen by argument type)
    """softplus(x) with libm (float64)."""
    return wp.max(x, wp.float64(0.0)) + wp.log(wp.float64(1.0) + wp.exp(-wp.abs(x)))
