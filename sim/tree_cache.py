"""A per-user disk cache of the registered robots' kinematic trees.

A process that needs only the float64 rigid-body dynamics of a registered robot (the emulator's
plant, a fleet's worker, a controller on the rigid-body model) would otherwise import Newton and build
its model just to read the tree (:func:`sim.kinematic_tree.tree_from_spec`): ~3-5 s of every command's
start-up, against ~1 ms for reading the tree back. The cache holds one ``.npz`` per robot, keyed by
everything the tree is computed from: the source of :mod:`sim.robots` (every robot's parameters and
builder) and of :mod:`sim.kinematic_tree` (the reading), the installed Newton and Warp versions and
:data:`FORMAT`. A change to any of them gives another key, so an entry is never stale; entries of old
keys are left behind (a few KB each).

Where: ``$DELAN_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/delan-harness/trees``, else
``~/.cache/delan-harness/trees``. Writes are atomic (a temporary file renamed into place), so
concurrent processes (test workers, fleet workers) never read a partial entry. An entry that cannot be
read (truncated, not an npz, missing fields) is rebuilt and rewritten; a cache directory that cannot be
written leaves the tree computed and uncached. Robot files (URDF / MJCF) are not cached: their tree
depends on the file, which is parsed anyway.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import os
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from sim.kinematic_tree import KinematicTree

CACHE_ENV = "DELAN_CACHE_DIR"
FORMAT = 1  # bump when the stored fields change
_ARRAYS = ("axis", "R_p", "t_p", "R_c", "t_c", "gravity", "theta_bodies", "armature", "damping")
_INTS = ("parent", "dof", "body")
_UNREADABLE = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile)


def cache_dir() -> Path:
    """The directory of the entries (module docstring)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "delan-harness" / "trees"


def cache_key(spec) -> str | None:
    """The entry's name for a registered robot's spec, None for any other spec (not cached)."""
    import sim.kinematic_tree
    import sim.robots

    if sim.robots.ROBOTS.get(spec.name) is not spec:
        return None
    h = hashlib.sha256(f"format {FORMAT}\n{spec.name}\n".encode())
    for module in (sim.robots, sim.kinematic_tree):
        h.update(Path(module.__file__).read_bytes())
    for dist in ("newton", "warp-lang"):
        h.update(f"{dist} {importlib.metadata.version(dist)}\n".encode())
    return f"{spec.name}-{h.hexdigest()[:24]}"


def cached_tree(spec, build: Callable[[], KinematicTree]) -> KinematicTree:
    """The tree of ``spec`` from the cache, else ``build()`` (stored for the next process)."""
    key = cache_key(spec)
    if key is None:
        return build()
    path = cache_dir() / f"{key}.npz"
    tree = _read(path)
    if tree is None:
        tree = build()
        _write(path, tree)
    return tree


def _read(path: Path) -> KinematicTree | None:
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # (own handle: closed on errors)
            return KinematicTree(
                name=str(z["name"]),
                kinds=tuple(str(k) for k in z["kinds"]),
                **{name: tuple(int(x) for x in z[name]) for name in _INTS},
                **{name: np.array(z[name], dtype=np.float64) for name in _ARRAYS},
            )
    except _UNREADABLE:  # missing (OSError) or damaged: rebuilt and rewritten by the caller
        return None


def _write(path: Path, tree: KinematicTree) -> None:
    fields = {name: np.asarray(getattr(tree, name), dtype=np.int64) for name in _INTS}
    fields |= {name: np.asarray(getattr(tree, name), dtype=np.float64) for name in _ARRAYS}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, name=np.array(tree.name), kinds=np.array(tree.kinds), **fields)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError:
        return  # a read-only or full cache: the tree was computed anyway
