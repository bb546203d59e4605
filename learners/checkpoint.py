"""Atomic, verified checkpoints.

File layout: ``MAGIC`` line, the SHA-256 (hex) of the payload, a newline, then the payload (a
``torch.save`` of a dict of tensors/lists/numbers/strings). Written with
:func:`sim.outputs.atomic_write` (a temporary file in the same folder, flushed and fsync'ed, then
moved over the target with ``os.replace``) - a crash or a full disk leaves either the old or the new
checkpoint, never a partial one, and a failed write raises :class:`sim.errors.OutputError`.
Loading refuses (with
:class:`learners.errors.CheckpointError`) a missing file, a wrong magic/version, a digest mismatch
(truncated or corrupted file) or a payload without the required keys; it loads with
``weights_only=True`` (no arbitrary pickles).
"""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path

import numpy as np
import torch

from learners.errors import CheckpointError, DatasetMismatchError
from sim.outputs import atomic_write

MAGIC = b"DELAN-CHECKPOINT v1\n"
REQUIRED_KEYS = ("config", "dataset_hash", "epoch", "model_state", "optimizer_state", "rng_states", "history")


def dataset_hash(*array_dicts: dict[str, np.ndarray] | None) -> str:
    """SHA-256 over the keys, dtypes, shapes and bytes of the given array dicts (order matters)."""
    h = hashlib.sha256()
    for d in array_dicts:
        if d is None:
            h.update(b"<none>")
            continue
        for k in sorted(d):
            a = np.ascontiguousarray(d[k])
            h.update(f"{k}:{a.dtype.str}:{a.shape};".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def checkpoint_bytes(payload: dict) -> bytes:
    """The file contents of a checkpoint of ``payload`` (magic, digest, ``torch.save`` bytes)."""
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    return MAGIC + hashlib.sha256(data).hexdigest().encode() + b"\n" + data


def save_checkpoint(path: str | os.PathLike, payload: dict) -> None:
    """Write ``payload`` to ``path`` atomically (raises OutputError if it cannot be written)."""
    data = checkpoint_bytes(payload)
    with atomic_write(path) as f:
        f.write(data)


def load_checkpoint(path: str | os.PathLike, expected_dataset_hash: str | None = None) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} cannot be read: {exc.strerror or exc}") from None
    if not raw.startswith(MAGIC):
        raise CheckpointError(f"{path} is not a delan checkpoint (bad header; corrupt or another format)")
    rest = raw[len(MAGIC) :]
    digest, sep, data = rest[:64], rest[64:65], rest[65:]
    if sep != b"\n" or hashlib.sha256(data).hexdigest().encode() != digest:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt (SHA-256 mismatch)")
    try:
        payload = torch.load(io.BytesIO(data), weights_only=True)
    except Exception as exc:  # pragma: no cover - digest matched, so only a foreign payload
        raise CheckpointError(f"checkpoint {path} cannot be read: {exc}") from exc
    if not isinstance(payload, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(payload).__name__}, not a delan payload")
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {', '.join(missing)}")
    if expected_dataset_hash is not None and payload["dataset_hash"] != expected_dataset_hash:
        raise DatasetMismatchError(
            f"checkpoint {path} was trained on data set {payload['dataset_hash'][:12]}..., "
            f"not on the given one ({expected_dataset_hash[:12]}...)"
        )
    return payload
