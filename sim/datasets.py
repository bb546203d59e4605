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
import io
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from sim.errors import DatasetError
from sim.outputs import atomic_write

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
    """Validate and write ``path`` (must end in ``.npz``) and its JSON sidecar. Returns the path.

    Both files are written in full under temporary names beside their targets before either is
    renamed into place (:func:`sim.outputs.atomic_write`): a failed write leaves the old pair as it
    was (a crash between the two renames leaves a pair whose sha256 disagrees, which
    :func:`load_dataset` reports). Raises DatasetError (bad arrays or metadata) or OutputError.
    """
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise DatasetError(f"{path}: a data set file must end in .npz")
    validate_arrays(arrays, str(path))
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise DatasetError(f"{path}: metadata is missing {missing}")
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    payload = buf.getvalue()
    q = np.asarray(arrays["q"])
    full = {
        "format": FORMAT,
        **meta,
        "n_samples": int(q.shape[0]),
        "n_dof": int(q.shape[1]),
        "arrays": {k: list(np.shape(v)) for k, v in arrays.items()},
        "sha256": hashlib.sha256(payload).hexdigest(),
    }
    text = json.dumps(full, indent=2, default=_json_default)
    with atomic_write(_sidecar(path)) as side, atomic_write(path) as f:
        side.write(text.encode())
        f.write(payload)  # the .npz is renamed into place first, then its sidecar
    return path


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


# sidecar field -> accepted JSON types (None: null allowed)
_SIDECAR_TYPES: dict[str, tuple] = {
    "format": (str,),
    "system": (str,),
    "dt": (int, float, type(None)),
    "generator": (str,),
    "seed": (int, type(None)),
    "split": (str,),
    "units": (dict,),
    "n_dof": (int,),
    "n_samples": (int,),
    "sha256": (str,),
}


def check_sidecar(meta, source: str) -> None:
    """Check the decoded JSON of a sidecar: an object of format :data:`FORMAT` with the required
    fields, each of its JSON type; raise :class:`DatasetError` naming the first problem."""
    if not isinstance(meta, dict):
        raise DatasetError(f"{source}: the sidecar must hold a JSON object, not {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{source}: not a {FORMAT} sidecar (format={meta.get('format')!r})")
    missing = [k for k in (*REQUIRED_META, "n_dof", "n_samples", "sha256") if k not in meta]
    if missing:
        raise DatasetError(f"{source}: metadata is missing {missing}")
    for key, types in _SIDECAR_TYPES.items():
        value = meta[key]
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            raise DatasetError(f"{source}: metadata field {key!r} has the wrong type ({value!r})")


def load_dataset(path: str | Path) -> Dataset:
    """Load and check a data set written by :func:`save_dataset`.

    Raises:
        DatasetError: file or sidecar missing, unreadable or inconsistent (hash, shapes, system, NaN).
    """
    path = Path(path)
    if path.suffix.lower() == ".json":
        raise DatasetError(f"{path}: that is a sidecar; pass its data set {path.with_suffix('.npz').name}")
    if not path.is_file():
        raise DatasetError(f"{path}: data set file not found")
    side = _sidecar(path)
    if not side.is_file():
        raise DatasetError(f"{path}: JSON sidecar {side.name} not found")
    try:
        meta = json.loads(side.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{side}: sidecar is not valid JSON ({exc})") from exc
    except OSError as exc:
        raise DatasetError(f"{side}: cannot read the sidecar ({exc.strerror or exc})") from None
    check_sidecar(meta, str(side))
    if meta["sha256"] != _sha256(path):
        raise DatasetError(f"{path}: contents do not match the sidecar's sha256 (file changed or truncated)")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except Exception as exc:  # zipfile/numpy raise several kinds for a damaged archive
        raise DatasetError(f"{path}: cannot read the .npz archive ({type(exc).__name__}: {exc})") from exc
    validate_arrays(arrays, str(path))
    if arrays["q"].shape[1] != meta["n_dof"] or arrays["q"].shape[0] != meta["n_samples"]:
        raise DatasetError(
            f"{path}: sidecar says {meta['n_samples']} samples of {meta['n_dof']} DoF, "
            f"the arrays have {list(arrays['q'].shape)}"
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
