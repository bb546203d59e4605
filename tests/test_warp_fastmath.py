"""The branch-free activations of ``warp_kernels.fastmath`` against numpy, through the network
kernels' own lane-vector code path (``activation_blk_kernel``), over their whole range."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from scipy.special import expit

from warp_kernels import kernels as K
from warp_kernels import network_kernels as NK

EPS = {wp.float64: np.finfo(np.float64).eps, wp.float32: np.finfo(np.float32).eps}
ULPS = 8  # relative error bound, in units of the type's epsilon (the module docstring says "a few")
TANH_SLOPE_ABS = 8  # 1 - tanh^2 loses relative accuracy where tanh ~ 1: absolute bound, in eps

wp.config.quiet = True
wp.init()


def _points(scalar) -> np.ndarray:
    """Dense near 0, logarithmic out to where exp(-|z|) leaves the normal range of the type."""
    top = 700.0 if scalar == wp.float64 else 85.0
    tiny = 1e-300 if scalar == wp.float64 else 1e-37
    mag = np.geomspace(tiny, top, 4000)
    z = np.concatenate([np.linspace(-6.0, 6.0, 4001), mag, -mag, [0.0]])
    pad = (-len(z)) % NK.LANES
    return np.concatenate([z, np.zeros(pad)])


def _evaluate(kind: int, z: np.ndarray, scalar) -> tuple[np.ndarray, np.ndarray]:
    np_type = np.float64 if scalar == wp.float64 else np.float32
    vec = K.lane_vector(scalar)
    z_in = wp.array(z.astype(np_type).reshape(-1, NK.LANES), dtype=vec)
    h, d = wp.zeros_like(z_in), wp.zeros_like(z_in)
    wp.launch(K.kernel_for("activation_blk_kernel", scalar), dim=z_in.shape[0], inputs=[z_in, kind, h, d])
    return h.numpy().reshape(-1).astype(np.float64), d.numpy().reshape(-1).astype(np.float64)


def _relative(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    return np.abs(got - want) / np.maximum(np.abs(want), np.finfo(np.float64).tiny)


@pytest.mark.parametrize("scalar", [wp.float64, wp.float32], ids=["f64", "f32"])
def test_softplus_and_its_slope_are_accurate_to_a_few_ulp(scalar):
    z = _points(scalar).astype(np.float64 if scalar == wp.float64 else np.float32).astype(np.float64)
    h, d = _evaluate(NK.ACT_SOFTPLUS, z, scalar)
    assert _relative(h, np.logaddexp(0.0, z)).max() < ULPS * EPS[scalar]
    assert _relative(d, expit(z)).max() < ULPS * EPS[scalar]


def test_float64_tanh_is_accurate_to_a_few_ulp_down_to_tiny_inputs():
    z = _points(wp.float64)
    h, d = _evaluate(NK.ACT_TANH, z, wp.float64)
    assert _relative(h, np.tanh(z)).max() < ULPS * EPS[wp.float64]
    assert np.abs(d - (1.0 - np.tanh(z) ** 2)).max() < TANH_SLOPE_ABS * EPS[wp.float64]


def test_float32_tanh_is_accurate_to_a_few_ulp_absolute():
    """float32 takes (1 - e) / (1 + e), the fastmath docstring's absolute error ~1e-7."""
    z = _points(wp.float32).astype(np.float32).astype(np.float64)
    h, d = _evaluate(NK.ACT_TANH, z, wp.float32)
    assert np.abs(h - np.tanh(z)).max() < ULPS * EPS[wp.float32]
    assert np.abs(d - (1.0 - np.tanh(z) ** 2)).max() < TANH_SLOPE_ABS * EPS[wp.float32]


def test_softplus_far_below_zero_stays_positive_and_finite():
    """exp is clamped before it would underflow: softplus(-800) is ~3e-308, not 0 or a denormal."""
    z = np.full(NK.LANES, -800.0)
    h, d = _evaluate(NK.ACT_SOFTPLUS, z, wp.float64)
    assert np.all(h > 0.0) and np.all(h < 1e-300) and np.all(np.isfinite(d))
