"""Direct replay of recorded launches (warp_kernels.replay) against Warp's own graph replay."""

from __future__ import annotations

import gc

import numpy as np
import pytest
import torch
import warp as wp

from learners.reference import MLPSpec, init_params
from warp_kernels.errors import KernelShapeError
from warp_kernels.kernels import elementwise_dim, kernel_for
from warp_kernels.replay import LaunchRecorder, capture_graph
from warp_kernels.structured import StructuredModel

wp.config.quiet = True
wp.init()


def _model(kind: str, width: int, constant: bool, dtype=torch.float64) -> StructuredModel:
    spec = MLPSpec(
        n_dof=2, width=width, depth=2, activation="softplus", sincos=(True, False), alpha=1.0, eps=0.05
    )
    params = {k: wp.from_torch(v.contiguous()) for k, v in init_params(spec, [3, 4], dtype).items()}
    return StructuredModel(spec, params, kind, constant_weights=constant)


def _write(call, seed: int) -> None:
    rng = np.random.default_rng(seed)
    call.inputs.assign(rng.standard_normal(call.inputs.shape))


@pytest.mark.parametrize("kind", ["lagrangian", "hamiltonian"])
@pytest.mark.parametrize(
    "width, b, constant",
    [(32, 1, True), (32, 1, False), (32, 4, False), (12, 3, False)],
    ids=["row-frozen", "row-live", "row-b4", "lane-blocks"],
)
def test_direct_replay_equals_the_graph_replay(kind: str, width: int, b: int, constant: bool) -> None:
    """recorded_control's direct replay (one launch on the frozen single-state path; the weight
    transposes and the control kernel on the live one; the lane-block network pass and its control
    kernel for a width that is no multiple of 16) gives Warp's graph replay's outputs bit for bit,
    for new inputs (and, with live weights, new weights) at every run."""
    wm = _model(kind, width, constant)
    call = wm.recorded_control(b)
    outs = [wp.zeros_like(x) for x in call.outputs]
    graph = capture_graph("cpu", lambda: wm.control(call.q, call.qd, call.qdd, call.tau, outs))
    for seed in (1, 2):
        _write(call, seed)
        if not constant:  # live weights: each run reads the updated ones
            for k, w in wm.params.items():
                w.assign(w.numpy() * (1.0 + 0.1 * seed) if "w1" in k else w.numpy())
        call.run()
        wp.capture_launch(graph)
        for got, want in zip(call.outputs, outs, strict=True):
            assert np.array_equal(got.numpy(), want.numpy())
            assert np.isfinite(got.numpy()).all()


def test_recording_runs_nothing() -> None:
    """Recording only records: the outputs stay as they were until the first run."""
    wm = _model("lagrangian", 32, True)
    call = wm.recorded_control(1)
    _write(call, 3)
    call.out_buffer.zero_()
    replay = wm._recorder.record(lambda: wm.control(call.q, call.qd, call.qdd, call.tau, call.outputs))
    assert not call.out_buffer.numpy().any()
    replay.run()
    assert call.out_buffer.numpy().any()


def test_recording_refuses_copies_and_memsets() -> None:
    """A recorded path that clears memory is an error naming the operation; the recorder is then back
    to launching plainly."""
    wm = _model("lagrangian", 32, False)
    with pytest.raises(KernelShapeError, match=r"zero_\(\) cannot be replayed directly"):
        wm._recorder.record(wm.zero_grads)
    assert not wm._recorder.recording
    wm.zero_grads()  # runs


def test_recording_nothing_is_an_error() -> None:
    with pytest.raises(KernelShapeError, match="launched no kernel"):
        LaunchRecorder().record(lambda: None)


def test_a_replay_keeps_its_arrays_alive() -> None:
    """Only the replay's ``run`` is kept: the arrays it launches on stay alive (their memory is not
    reused by new arrays), and each run adds h x to y once more."""
    kernel, rec = kernel_for("accumulate_kernel", wp.float64), LaunchRecorder()

    def make():
        x = wp.array(np.arange(1.0, 7.0).reshape(1, 3, 2), dtype=wp.float64)
        y = wp.zeros((1, 3, 2), dtype=wp.float64)
        run = rec.record(lambda: rec.launch(kernel, elementwise_dim(1, 3), [x, 2.0, y], "cpu")).run
        return run, y.ptr

    run, y_ptr = make()
    gc.collect()
    junk = [wp.full((1, 3, 2), 99.0, dtype=wp.float64) for _ in range(64)]  # would reuse freed memory
    run()
    run()
    y = wp.array(ptr=y_ptr, shape=(1, 3, 2), dtype=wp.float64, device="cpu")
    assert np.array_equal(y.numpy(), 4.0 * np.arange(1.0, 7.0).reshape(1, 3, 2))
    assert all((j.numpy() == 99.0).all() for j in junk)


def test_a_control_call_outlives_its_model() -> None:
    """A recorded control call keeps every array its launch reads (the weights' lane views hold
    the weights): with the model gone and its memory up for reuse, it computes what it did."""
    wm = _model("lagrangian", 32, True)
    call = wm.recorded_control(1)
    _write(call, 5)
    call.run()
    want = call.out_buffer.numpy().copy()
    del wm
    gc.collect()
    junk = [wp.full(size, 1e-310, dtype=wp.float64) for size in (32, 64, 1024, 2048) for _ in range(16)]
    call.run()
    assert np.array_equal(call.out_buffer.numpy(), want)
    assert all((j.numpy() == 1e-310).all() for j in junk)
