"""Fixed kernel launches, replayed at the lowest cost: a captured Warp graph (``capture_graph``), or, on
the CPU, the launches themselves called directly (``LaunchRecorder`` / ``DirectReplay``).

A controller evaluates its model once per 2 ms tick on the same buffers, so every microsecond around
the arithmetic counts. Warp's CPU graph replay (``wp.capture_launch``) walks a recorded byte stream and
re-packs each kernel's arguments at every replay: measured on this project's 2-core Xeon, ~9 us for the
Furuta controller kernel's 40 arguments, more than half of the call. ``wp.launch(..., record_cmd=True)``
gives the launch's packed ctypes arguments; ``DirectReplay`` copies them once into one argument block
per kernel, the layout Warp's own ``invoke`` builds at every plain launch, and calls the kernel's
native CPU entry point on it: one ctypes call per kernel, ~1 us. The arrays are read through the
pointers packed at recording, so writes into them between replays are seen, as with a graph.

Only launches can be replayed this way: an owner whose recorded path also copies or clears memory
calls :meth:`LaunchRecorder.forbid` there, which raises :class:`KernelShapeError` while recording.
"""

from __future__ import annotations

import ctypes
import functools
import threading
from collections.abc import Callable, Sequence
from typing import Any

import warp as wp

from warp_kernels.errors import KernelShapeError

_CAPTURE_LOCK = threading.Lock()  # Warp's CPU graph capture is process-wide: one at a time


def capture_graph(device: Any, fn: Callable[[], None]) -> Any:
    """The Warp graph of the launches and copies ``fn`` issues on ``device`` (recorded, not run;
    replay with ``wp.capture_launch``). Thread-safe: concurrent captures wait for each other."""
    with _CAPTURE_LOCK, wp.ScopedCapture(device=device) as capture:
        fn()
    return capture.graph


def _direct_call(launch: Any) -> Callable[[], Any]:
    """A no-argument call running one recorded launch: its CPU entry point on an argument block packed
    once (a plain CPU launch), else the launch's own ``launch`` (a GPU or a block-parallel launch).
    The call holds the launch: a caller may keep only the call."""
    if not launch.device.is_cpu or launch.block_dim != 1 or launch.adjoint:
        return launch.launch
    bounds, *params = launch.params
    fields = [(f"arg{i}", type(p)) for i, p in enumerate(params)]  # Warp's own argument-block layout
    block = type("ArgumentBlock", (ctypes.Structure,), {"_fields_": fields})(*params)
    call = functools.partial(launch.hooks.forward, ctypes.byref(bounds), ctypes.byref(block))
    call.launch = launch  # keeps the launch, its arguments and with them their arrays alive
    return call


class DirectReplay:
    """Recorded launches (``wp.launch(..., record_cmd=True)``), run in order by ``run()`` (see the
    module docstring; one launch: ``run`` is that launch's call itself). Each call holds its launch,
    and with it its arrays. Thread-safe as far as the kernels' buffers are: no process-wide capture
    state is involved."""

    def __init__(self, launches: Sequence[Any]):
        if not launches:
            raise KernelShapeError("nothing to replay: the recorded function launched no kernel")
        self._calls = [_direct_call(x) for x in launches]
        self.run: Callable[[], Any] = self._calls[0] if len(self._calls) == 1 else self._run_all

    def _run_all(self) -> None:
        for call in self._calls:
            call()


class LaunchRecorder:
    """An owner's launch hook: ``launch`` runs a kernel, or, inside ``record(fn)`` on the same thread,
    records it (nothing runs) into the :class:`DirectReplay` that ``record`` returns. Recording is per
    thread: another thread's launches through the same owner run plainly meanwhile."""

    def __init__(self) -> None:
        self._local = threading.local()

    def _recorded(self) -> list[Any] | None:
        return getattr(self._local, "launches", None)

    @property
    def recording(self) -> bool:
        return self._recorded() is not None

    def launch(self, kernel: Any, dim: Sequence[int] | int, inputs: list, device: Any, outputs=()) -> None:
        recorded = self._recorded()
        if recorded is None:
            wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device)
        else:
            recorded.append(
                wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device, record_cmd=True)
            )

    def forbid(self, what: str) -> None:
        """Raise KernelShapeError while recording: ``what`` (a copy, a memset) is not a launch."""
        if self.recording:
            raise KernelShapeError(f"{what} cannot be replayed directly: only kernel launches are recorded")

    def record(self, fn: Callable[[], None]) -> DirectReplay:
        """The launches ``fn`` issues through this recorder, not run, as a :class:`DirectReplay`."""
        if self.recording:
            raise KernelShapeError("already recording")
        self._local.launches = []
        try:
            fn()
            return DirectReplay(self._local.launches)
        finally:
            self._local.launches = None
