"""Per-episode random streams drawn in chunks: the one source of the emulator blocks' randomness.

A block that draws a random number per tick (encoder noise, sampling jitter, drops) takes it from a
:class:`ChunkedDraws`: one row per tick, drawn ``CHUNK_TICKS`` rows at a time from each episode's own
``numpy.random.Generator``. Chunks of ``(C, width)`` standard normals (or uniforms) are the same numbers,
in the same order, as C draws of ``width``, so a block reads the same stream whether it runs one
episode (``E = 1``) or a fleet of E episodes stepped together: episode e of a fleet and the single
episode built from the same seed see bit-identical noise. The chunking is what makes the fleet cheap
(E generator calls every C ticks, not E calls every tick).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

CHUNK_TICKS = 500  # rows drawn at once per episode (1 s of 2 ms ticks)
KINDS = ("normal", "uniform")


class ChunkedDraws:
    """Per tick one row ``[E, width]`` of standard normals or uniforms on [0, 1).

    ``rngs``: one generator per episode (shared with other streams of the same block is fine: they
    refill in the order they are first read each chunk); ``enabled [E]``: episodes that draw (a
    disabled episode gets zeros and takes nothing from its generator, as a block without that noise
    source would). ``next()`` returns a view valid until the next call.
    """

    def __init__(
        self,
        rngs: Sequence[np.random.Generator],
        width: int,
        kind: str = "normal",
        enabled: Sequence[bool] | np.ndarray | None = None,
        chunk: int = CHUNK_TICKS,
    ):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        self.rngs = list(rngs)
        self.width, self.kind, self.chunk = int(width), kind, int(chunk)
        e = len(self.rngs)
        self.enabled = np.ones(e, dtype=bool) if enabled is None else np.asarray(enabled, dtype=bool)
        if self.enabled.shape != (e,):
            raise ValueError(f"enabled must have one flag per episode ({e}), got {self.enabled.shape}")
        self.buf = np.zeros((e, self.chunk, self.width))
        self.i = self.chunk

    def next(self) -> np.ndarray:
        """This tick's row ``[E, width]``."""
        if self.i == self.chunk:
            self._refill()
        row = self.buf[:, self.i]
        self.i += 1
        return row

    def _refill(self) -> None:
        shape = (self.chunk, self.width)
        for e in np.flatnonzero(self.enabled):
            rng = self.rngs[e]
            self.buf[e] = rng.standard_normal(shape) if self.kind == "normal" else rng.random(shape)
        self.i = 0
