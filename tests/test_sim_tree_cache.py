"""The disk cache of the registered robots' kinematic trees (sim.tree_cache): a cached tree is the tree
read from Newton bit for bit, an unreadable entry is rebuilt, the key follows what the tree is computed
from, and a process on the rigid-body model alone never imports Newton."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from sim import robots as R
from sim import tree_cache
from sim.kinematic_tree import KinematicTree, tree_from_model, tree_from_spec

ROBOTS = sorted(R.ROBOTS)
FIELDS = [f.name for f in dataclasses.fields(KinematicTree)]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(tree_cache.CACHE_ENV, str(tmp_path / "trees"))
    return tmp_path / "trees"


def _entry(cache, spec):
    return cache / f"{tree_cache.cache_key(spec)}.npz"


def _assert_same_tree(got: KinematicTree, want: KinematicTree) -> None:
    for f in FIELDS:
        a, b = getattr(got, f), getattr(want, f)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape, f
            np.testing.assert_array_equal(a, b, err_msg=f, strict=True)
        else:
            assert a == b, f


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("damping", [True, False])
def test_a_cached_tree_is_the_tree_read_from_newton(cache, name, damping):
    spec = R.ROBOTS[name]
    want = tree_from_model(spec.build().finalize(device="cpu"), name, spec.damping if damping else None)
    first = tree_from_spec(spec, damping=damping)  # built and stored
    assert _entry(cache, spec).is_file()
    second = tree_from_spec(spec, damping=damping)  # read back
    _assert_same_tree(first, want)
    _assert_same_tree(second, want)


@pytest.mark.parametrize("content", [b"", b"not an npz", None])
def test_an_unreadable_entry_is_rebuilt(cache, content):
    spec = R.ROBOTS["furuta"]
    want = tree_from_spec(spec)
    path = _entry(cache, spec)
    good = path.read_bytes()
    # empty, garbage, or truncated mid-file (a crash during a write the rename did not protect)
    path.write_bytes(good[: len(good) // 2] if content is None else content)
    _assert_same_tree(tree_from_spec(spec), want)
    _assert_same_tree(tree_cache._read(path), dataclasses.replace(want, damping=np.zeros(spec.n_dof)))


def test_an_entry_missing_a_field_is_rebuilt(cache):
    spec = R.ROBOTS["pendulum2"]
    want = tree_from_spec(spec)
    path = _entry(cache, spec)
    with np.load(path) as z:
        kept = {k: z[k] for k in z.files if k != "theta_bodies"}
    with open(path, "wb") as f:
        np.savez(f, **kept)
    assert tree_cache._read(path) is None
    _assert_same_tree(tree_from_spec(spec), want)
    assert tree_cache._read(path) is not None


def test_an_unwritable_cache_leaves_the_tree_computed(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv(tree_cache.CACHE_ENV, str(blocker / "trees"))  # mkdir under a file fails
    spec = R.ROBOTS["cartpole"]
    want = tree_from_model(spec.build().finalize(device="cpu"), "cartpole", spec.damping)
    _assert_same_tree(tree_from_spec(spec), want)
    assert sorted(os.listdir(tmp_path)) == ["a-file"]  # nothing written


def test_the_key_follows_the_robot_and_the_installed_versions(monkeypatch):
    keys = {tree_cache.cache_key(R.ROBOTS[n]) for n in ROBOTS}
    assert len(keys) == len(ROBOTS) and all(
        k.startswith(n) for k, n in zip(sorted(keys), ROBOTS, strict=True)
    )
    before = tree_cache.cache_key(R.ROBOTS["wam4"])
    real = tree_cache.importlib.metadata.version
    monkeypatch.setattr(
        tree_cache.importlib.metadata, "version", lambda d: "0.0.0" if d == "newton" else real(d)
    )
    assert tree_cache.cache_key(R.ROBOTS["wam4"]) != before


def test_a_spec_that_is_not_registered_is_not_cached(cache):
    spec = dataclasses.replace(R.ROBOTS["furuta"])  # equal fields, another object (as a robot file's)
    assert tree_cache.cache_key(spec) is None
    tree_from_spec(spec)
    assert not cache.exists()


def test_the_rigid_body_model_of_a_cached_robot_needs_no_newton(cache):
    tree_from_spec(R.ROBOTS["furuta"])  # the entry a first run leaves
    code = textwrap.dedent(
        """
        import sys
        import numpy as np
        from sim import load_system
        from sim.rigid_body import rigid_body_model
        model = rigid_body_model(load_system("furuta"))
        qdd = model.forward(np.zeros((1, 2)), np.zeros((1, 2)), np.ones((1, 2)))
        assert np.isfinite(qdd).all()
        print("newton" in sys.modules)
        """
    )
    env = {**os.environ, tree_cache.CACHE_ENV: str(cache)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "False"  # (after Warp's banner)
