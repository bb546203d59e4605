"""Buffers of :class:`warp_kernels.structured.StructuredModel`: per-layer workspaces of the
lane-block path, the single-state path's views and scratch, and the captured calls (plain dataclasses
of ``wp.array``s; no kernels here)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import warp as wp

from warp_kernels.errors import KernelShapeError


def check_array(name: str, arr: Any, shape: tuple[int, ...], scalar: Any) -> None:
    """Raise KernelShapeError unless ``arr`` is a wp.array of this shape and scalar type."""
    if not isinstance(arr, wp.array):
        raise KernelShapeError(f"{name} must be a wp.array, got {type(arr).__name__}")
    if tuple(arr.shape) != tuple(shape):
        raise KernelShapeError(f"{name} must have shape {tuple(shape)}, got {tuple(arr.shape)}")
    if arr.dtype != scalar:
        raise KernelShapeError(f"{name} must have dtype {scalar.__name__}, got {arr.dtype.__name__}")


@dataclass
class NetBuffers:
    """One network's buffers. Per layer, in lane blocks (values [S, NB, rows], tangents
    [S, NB, n, rows] of LANES-vectors): pre-activation z, jz; output h, jh; adjoints adj_z, adj_jz.
    The head output and its adjoint also per state: head [S, B, rows (+ 2 n cached diagonal rows
    for a Cholesky head)], jhead [S, B, n, rows]."""

    z: list[wp.array]
    jz: list[wp.array]
    h: list[wp.array]
    jh: list[wp.array]
    adj_z: list[wp.array]
    adj_jz: list[wp.array]
    head: wp.array
    jhead: wp.array
    adj_head: wp.array
    adj_jhead: wp.array


@dataclass
class Workspace:
    """Scratch arrays for S x B states (network activations, tangents, adjoints, top-level)."""

    n_blocks: int
    x: wp.array
    jx: wp.array
    adj_x: wp.array
    adj_jx: wp.array
    nets: dict[str, NetBuffers]
    ld: wp.array
    ch: wp.array
    vec: wp.array
    zeros: wp.array
    adj_q: wp.array
    adj_v: wp.array
    adj_tau: wp.array
    ld_blk: wp.array
    ch_blk: wp.array
    dyn_blk: wp.array
    tmp: list[wp.array] = field(default_factory=list)


@dataclass
class RowWorkspace:
    """Lane-vector weight views and per-state scratch of the single-state path (``row_kernels``):
    per network (w0^T, b0, w1^T, b1, wh): the transposed hidden weights ``[S, in, out / 16]`` (filled
    at each call), the biases' and the head's lane views; the head rows / tangents; the layer scratch; the
    dynamics workspace; and outputs / a zero input for calls that need only part of the results."""

    views: dict[str, tuple[wp.array, ...]]
    scratch: list[wp.array]
    heads: dict[str, tuple[wp.array, wp.array]]
    ld: wp.array
    ch: wp.array
    vec: wp.array
    zeros: wp.array
    outs: list[wp.array]
    transposed: bool = False  # the transposed weights have been filled (once, for constant weights)


@dataclass
class ControlCall:
    """Every quantity a controller needs at fixed states, captured (``StructuredModel.recorded_control``).

    Inputs ``q, qd, qdd, tau [S, B, n]`` (S = 1 for one chosen seed), views of one contiguous
    ``inputs [4, S, B, n]`` (so one write can fill several). Outputs (views, in this order, of one
    contiguous ``out_buffer``, so one read can get all), in (q, qd)
    coordinates for both kinds: ``qdd_out`` the forward model at ``tau``; ``hqdd, c, g`` and their sum
    ``tau_out`` the inverse model at ``qdd``; ``h [S, B, n, n]`` the mass matrix H; ``t, v [S, B]`` the
    kinetic energy at ``qd`` and the potential (J). Write the inputs, ``run()``, read the outputs."""

    q: wp.array
    qd: wp.array
    qdd: wp.array
    tau: wp.array
    qdd_out: wp.array
    hqdd: wp.array
    c: wp.array
    g: wp.array
    tau_out: wp.array
    h: wp.array
    t: wp.array
    v: wp.array
    replay: Callable[[], Any]  # the captured launches (replay.DirectReplay on the CPU, else a graph's)
    inputs: wp.array  # [4, S, B, n]: q, qd, qdd, tau
    out_buffer: wp.array  # [5 SBn + SBn^2 + 2 SB]: qdd_out, hqdd, c, g, tau_out, h, t, v (flattened)
    # recorded_control(seed_stats=True): [2 M], M = out_buffer.size / S: over the seeds, the mean of
    # every output in one seed's layout of out_buffer, then the (population) std in the same layout
    seed_stats: wp.array | None = None

    @property
    def outputs(self) -> list[wp.array]:
        """The outputs in the order of ``StructuredModel.control``."""
        return [self.qdd_out, self.hqdd, self.c, self.g, self.tau_out, self.h, self.t, self.v]

    def run(self) -> None:
        self.replay()


@dataclass
class RecordedCall:
    """A captured evaluation over fixed buffers (see ``StructuredModel.recorded``).

    For the Hamiltonian "forward", ``out`` is pdot and ``other`` qdot."""

    x: wp.array
    v: wp.array
    a: wp.array
    out: wp.array
    other: wp.array
    graph: Any

    def run(self) -> wp.array:
        wp.capture_launch(self.graph)
        return self.out


def one_buffer(shapes: Sequence[tuple[int, ...]], dtype: Any, device: Any) -> tuple[wp.array, list[wp.array]]:
    """A zeroed 1-D buffer and contiguous arrays of these shapes laid one after the other in it
    (views: no copy; each view holds the buffer)."""
    buffer = wp.zeros(sum(math.prod(x) for x in shapes), dtype=dtype, device=device)
    views, offset = [], 0
    for shape in shapes:
        ptr = buffer.ptr + offset * buffer.strides[0]
        view = wp.array(ptr=ptr, shape=shape, dtype=dtype, device=device)
        view.keep_alive = buffer
        views.append(view)
        offset += math.prod(shape)
    return buffer, views


def seed_stats_args(shapes: Sequence[tuple[int, ...]], buffer: wp.array) -> list[Any]:
    """``seed_mean_std_kernel``'s arguments over ``buffer``, in which seed-stacked arrays of ``shapes``
    (``[S, ...]`` each) lie one after the other (``one_buffer``): for every element of one seed's
    layout, where its seed 0 lies and the distance between seeds; the output ``[2 M]`` last."""
    first, stride, offset = [], [], 0
    for shape in shapes:
        m = math.prod(shape[1:])
        first += range(offset, offset + m)
        stride += [m] * m
        offset += math.prod(shape)
    dev = buffer.device
    idx = [wp.array(np.asarray(x, dtype=np.int32), dtype=wp.int32, device=dev) for x in (first, stride)]
    stats = wp.zeros(2 * len(first), dtype=buffer.dtype, device=dev)
    return [buffer, *idx, shapes[0][0], stats]
