"""Data sets: format (``.npz`` + JSON sidecar), validation, and the generators.

Format: ``NAME.npz`` holds float64 arrays with a leading sample axis ``N`` (``q``, ``qd``, ``qdd``,
``tau`` ``[N, n]`` always; optionally ``m`` = H qdd, ``c``, ``g``, ``H`` ``[N, n, n]``, ``p`` = H qd,
``pdot``, ``t`` ``[N]`` (s, time within its trajectory), ``traj_id`` ``[N]`` int, ``test`` ``[N]`` bool).
``NAME.json`` beside it holds the metadata: ``system``, ``dt`` (s, null for i.i.d. samples),
``generator``, ``seed``, ``units``, ``split``, ``n_dof``, ``n_samples``, the array shapes and the
SHA-256 of the ``.npz`` (so a checkpoint can name the exact data it was trained on).
:func:`load_dataset` checks all of it and raises :class:`~sim.errors.DatasetError` naming what is wrong.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from sim.errors import DatasetError

FORMAT = "delan-dataset/1"
REQUIRED_ARRAYS = ("q", "qd", "qdd", "tau")
VECTOR_ARRAYS = ("q", "qd", "qdd", "tau", "m", "c", "g", "p", "pdot")
REQUIRED_META = ("system", "dt", "generator", "seed", "units", "split")
UNITS = {
    "q": "rad or m",
    "qd": "rad/s or m/s",
    "qdd": "rad/s^2 or m/s^2",
    "tau": "N*m or N",
    "H": "kg*m^2, kg*m or kg",
    "p": "kg*m^2/s or kg*m/s",
    "t": "s",
}
CHARACTER_TEST_LETTERS = ("e", "q", "v")  # the paper's test split


@dataclass(frozen=True)
class Dataset:
    """Arrays (``[N, ...]``, see the module docstring) and their metadata."""

    arrays: dict[str, np.ndarray]
    meta: dict = field(default_factory=dict)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    def __contains__(self, key: str) -> bool:
        return key in self.arrays

    @property
    def n_samples(self) -> int:
        return int(self.arrays["q"].shape[0])

    @property
    def n_dof(self) -> int:
        return int(self.arrays["q"].shape[1])

    def subset(self, mask: np.ndarray, split: str) -> Dataset:
        """The samples where ``mask`` holds (same metadata, ``split`` replaced)."""
        mask = np.asarray(mask)
        arrays = {k: v[mask] for k, v in self.arrays.items() if v.shape[:1] == (self.n_samples,)}
        arrays.update({k: v for k, v in self.arrays.items() if v.shape[:1] != (self.n_samples,)})
        return Dataset(arrays, {**self.meta, "split": split})

    def train_test(self) -> tuple[Dataset, Dataset]:
        """Split by the boolean ``test`` array (raises if the set has none)."""
        if "test" not in self.arrays:
            raise DatasetError(f"data set {self.meta.get('generator', '?')!r} has no train/test split")
        test = self.arrays["test"].astype(bool)
        return self.subset(~test, "train"), self.subset(test, "test")


def _sidecar(path: Path) -> Path:
    return path.with_suffix(".json")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def validate_arrays(arrays: dict[str, np.ndarray], source: str = "data set") -> None:
    """Check shapes, dtypes and finiteness; raise :class:`DatasetError` naming the array."""
    for key in REQUIRED_ARRAYS:
        if key not in arrays:
            raise DatasetError(f"{source}: missing required array {key!r} (have {sorted(arrays)})")
    q = np.asarray(arrays["q"])
    if q.ndim != 2 or q.shape[0] == 0:
        raise DatasetError(f"{source}: 'q' must be [N, n] with N > 0, got shape {list(q.shape)}")
    n_samples, n = q.shape
    for key, value in arrays.items():
        a = np.asarray(value)
        if key in VECTOR_ARRAYS and a.shape != (n_samples, n):
            raise DatasetError(f"{source}: {key!r} has shape {list(a.shape)}, expected {[n_samples, n]}")
        if key == "H" and a.shape != (n_samples, n, n):
            raise DatasetError(f"{source}: 'H' has shape {list(a.shape)}, expected {[n_samples, n, n]}")
        if key in ("t", "traj_id", "test") and a.shape != (n_samples,):
            raise DatasetError(f"{source}: {key!r} has shape {list(a.shape)}, expected {[n_samples]}")
        if a.dtype.kind == "f":
            if not np.isfinite(a).all():
                idx = [int(i) for i in np.argwhere(~np.isfinite(a))[0]]
                raise DatasetError(f"{source}: {key!r} holds a non-finite value at index {idx}")
        elif key in VECTOR_ARRAYS or key == "H":
            raise DatasetError(f"{source}: {key!r} must be floating point, got dtype {a.dtype}")


def save_dataset(path: str | Path, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    """Validate and write ``path`` (``.npz``) and its JSON sidecar, each atomically. Returns the path."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    validate_arrays(arrays, str(path))
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise DatasetError(f"{path}: metadata is missing {missing}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    os.close(fd)
    try:
        with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a name
            np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    q = np.asarray(arrays["q"])
    full = {
        "format": FORMAT,
        **meta,
        "n_samples": int(q.shape[0]),
        "n_dof": int(q.shape[1]),
        "arrays": {k: list(np.shape(v)) for k, v in arrays.items()},
        "sha256": _sha256(path),
    }
    side = _sidecar(path)
    tmp_side = side.with_suffix(".json.tmp")
    tmp_side.write_text(json.dumps(full, indent=2, default=_json_default))
    os.replace(tmp_side, side)
    return path


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def load_dataset(path: str | Path) -> Dataset:
    """Load and check a data set written by :func:`save_dataset`.

    Raises:
        DatasetError: file or sidecar missing, unreadable or inconsistent (hash, shapes, system, NaN).
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: data set file not found")
    side = _sidecar(path)
    if not side.is_file():
        raise DatasetError(f"{path}: JSON sidecar {side.name} not found")
    try:
        meta = json.loads(side.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{side}: sidecar is not valid JSON ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DatasetError(f"{side}: not a {FORMAT} sidecar (format={meta.get('format')!r})")
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise DatasetError(f"{side}: metadata is missing {missing}")
    if meta.get("sha256") != _sha256(path):
        raise DatasetError(f"{path}: contents do not match the sidecar's sha256 (file changed or truncated)")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except Exception as exc:  # zipfile/numpy raise several kinds for a damaged archive
        raise DatasetError(f"{path}: cannot read the .npz archive ({type(exc).__name__}: {exc})") from exc
    validate_arrays(arrays, str(path))
    if arrays["q"].shape[1] != meta.get("n_dof"):
        raise DatasetError(
            f"{path}: sidecar says n_dof={meta.get('n_dof')}, arrays have {arrays['q'].shape[1]}"
        )
    return Dataset(arrays, meta)


def dataset_info(ds: Dataset) -> dict:
    """A JSON-able summary: metadata, and per-array shape, min, max, mean, std."""
    stats = {}
    for key, a in ds.arrays.items():
        entry = {"shape": list(a.shape), "dtype": str(a.dtype)}
        if a.dtype.kind in "fiu" and a.size:
            axis = 0 if a.ndim > 1 else None
            entry.update(
                min=np.round(a.min(axis=axis), 6).tolist(),
                max=np.round(a.max(axis=axis), 6).tolist(),
                mean=np.round(a.mean(axis=axis), 6).tolist(),
                std=np.round(a.std(axis=axis), 6).tolist(),
            )
        stats[key] = entry
    meta = {k: v for k, v in ds.meta.items() if k != "arrays"}
    return {"meta": meta, "arrays": stats}


def shipped_path(name: str) -> Path:
    """Path of a file shipped in ``sim/data`` (works from an installed package too)."""
    return Path(str(resources.files("sim") / "data" / name))
