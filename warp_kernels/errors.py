"""Exceptions of the kernel layer (no torch, no sim): raised by launchers before any launch."""

from __future__ import annotations


class KernelError(Exception):
    """Base class of the errors the Warp launchers raise for bad user input."""


class KernelShapeError(KernelError, ValueError):
    """An array with the wrong shape, dtype or size for a launch (message names it and the limit)."""
