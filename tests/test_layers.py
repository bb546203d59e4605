"""The layers of DESIGN.md hold in the code, and each package's front door loads only what it needs.

Layers, bottom to top: ``warp_kernels < sim < learners < hil_emulator < experiments``; a package
imports itself and the layers below it, ``tests/`` and ``benchmarks/`` anything. Every import
statement counts, at module level or inside a function, and so does ``importlib.import_module``
of a constant name.
"""

from __future__ import annotations

import ast
import importlib
import json
import os
import pkgutil
import re
import subprocess
import sys
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("warp_kernels", "sim", "learners", "hil_emulator", "experiments")  # bottom to top
UNLAYERED = ("tests", "benchmarks")  # may import every layer
SKIPPED_FOLDERS = {"__pycache__", "build", "dist", "runs"}  # besides hidden ones and *.egg-info
FRONT_DOORS = ("warp_kernels", "sim", "learners", "hil_emulator")  # packages with an ``__all__``
SUBPROCESS_TIMEOUT_S = 120  # s: one import probe
README_TIMEOUT_S = 600  # s: one README example, Warp kernels compiled cold

# Top-level modules a bare ``import P`` must not load. The front doors of sim, learners and
# hil_emulator are lazy (each name's module loads on first access); warp_kernels imports its exports
# eagerly, and with them Warp, its one dependency.
NOT_ON_IMPORT = {
    "warp_kernels": {"torch", "newton", "ray"},
    "sim": {"torch", "newton", "warp", "ray", "scipy"},
    "learners": {"torch", "newton", "warp", "ray"},
    "hil_emulator": {"torch", "newton", "warp", "ray", "scipy", "mcap"},
}
# Top-level modules a package never needs, even with every front-door name resolved: warp_kernels is
# plain Warp arrays; sim loads Newton (and so Warp) but no learning; learners is torch + the Warp
# kernels, Newton only inside the sysid functions that read a robot's model; the emulator's blocks
# and controllers take any DynamicsModel (numpy, scipy, mcap).
NOT_NEEDED = {
    "warp_kernels": {"torch", "newton", "ray"},
    "sim": {"torch", "ray"},
    "learners": {"newton", "ray"},
    "hil_emulator": {"torch", "newton", "warp", "ray"},
}
# Resolving these runs in the slow step: sim's and learners' import Newton / torch (5-7 s on 2 cores);
# warp_kernels' exports are eager, so the bare-import test already loads the same modules.
SLOW_TO_RESOLVE = {"sim", "learners", "warp_kernels"}


def _python_files() -> list[Path]:
    """Every ``.py`` file of the tree, less hidden folders (``.venv``, ``.git``) and build output."""
    files = []
    for folder, subfolders, names in os.walk(ROOT):
        subfolders[:] = [d for d in subfolders if not d.startswith(".") and d not in SKIPPED_FOLDERS]
        subfolders[:] = [d for d in subfolders if not d.endswith(".egg-info")]
        files += [Path(folder) / n for n in names if n.endswith(".py")]
    return sorted(files)


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """``(line, absolute module name)`` of every import in ``source`` of module ``module``: import
    statements anywhere (relative ones resolved) and ``import_module("constant")`` calls."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module
            found.append((node.lineno, name))
        elif isinstance(node, ast.Call):
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
            arg = node.args[0] if node.args else None
            if called == "import_module" and isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                found.append((node.lineno, arg.value))
    return found


def upward_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    """The imports of ``source`` (module ``module`` of a layer) that point to a higher layer."""
    own = LAYERS.index(module.split(".")[0])
    return [
        f"{module}:{line} imports {name}"
        for line, name in imported_modules(source, module, is_package)
        if name.split(".")[0] in LAYERS and LAYERS.index(name.split(".")[0]) > own
    ]


def _loaded_after(statement: str) -> set[str]:
    """Top-level modules in ``sys.modules`` of a fresh interpreter after ``statement``."""
    report = "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))"
    probe = f"import json, sys\n{statement}\n{report}"
    proc = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return set(json.loads(proc.stdout.strip().splitlines()[-1]))


def _readme_python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


# ---------------------------------------------------------------------------------------------- layers


def test_every_python_file_belongs_to_a_layer_or_to_tests_or_benchmarks():
    tops = {p.relative_to(ROOT).parts[0] for p in _python_files()}
    assert tops <= {*LAYERS, *UNLAYERED}, sorted(tops - {*LAYERS, *UNLAYERED})
    assert set(LAYERS) <= tops


def test_the_layer_check_sees_upward_imports_in_every_form():
    source = (
        "import numpy\nfrom sim import load_system\nfrom . import robots\n"
        "def f():\n    from experiments.cli import main\n"
        "from ..learners import training\n"
        "import importlib\nimportlib.import_module('hil_emulator.emulator')\n"
    )
    assert upward_imports(source, "sim.sub.mod") == [
        "sim.sub.mod:5 imports experiments.cli",  # line 6, `from ..learners`, is sim.learners: no layer
        "sim.sub.mod:8 imports hil_emulator.emulator",
    ]
    assert upward_imports("from .errors import X\n", "learners", is_package=True) == []
    assert upward_imports("from .errors import X\n", "sim.errors") == []


def test_every_import_points_down_the_layers():
    violations = []
    for path in _python_files():
        module = _module_name(path)
        if module.split(".")[0] in LAYERS:
            violations += upward_imports(path.read_text(), module, path.name == "__init__.py")
    assert violations == []


def test_readme_layout_lists_the_layers_top_down():
    text = (ROOT / "README.md").read_text()
    block = re.search(r"## Layout\n\n```\n(.*?)```", text, flags=re.S).group(1)
    listed = [line.split("/")[0] for line in block.splitlines() if line.split("/")[0] in LAYERS]
    assert listed == list(reversed(LAYERS))


# ---------------------------------------------------------------------------------------------- front doors


@pytest.mark.parametrize("package", FRONT_DOORS)
def test_importing_a_package_loads_no_heavy_dependency_it_does_not_need(package):
    assert _loaded_after(f"import {package}") & NOT_ON_IMPORT[package] == set()


@pytest.mark.parametrize(
    "package", [pytest.param(p, marks=pytest.mark.slow) if p in SLOW_TO_RESOLVE else p for p in FRONT_DOORS]
)
def test_every_front_door_name_resolves_without_what_the_package_does_not_need(package):
    assert _loaded_after(f"from {package} import *") & NOT_NEEDED[package] == set()


@pytest.mark.parametrize("package", FRONT_DOORS)
def test_front_door_names_are_listed_and_not_shadowed_by_submodules(package):
    pkg = importlib.import_module(package)
    assert len(set(pkg.__all__)) == len(pkg.__all__) and set(pkg.__all__) <= set(dir(pkg))
    submodules = {m.name for m in pkgutil.iter_modules(pkg.__path__)}
    for name in sorted(set(pkg.__all__) & submodules):
        importlib.import_module(f"{package}.{name}")  # importing a submodule binds its name on the package
        assert not isinstance(getattr(pkg, name), types.ModuleType), f"{package}.{name} is the submodule"


def test_readme_python_examples_use_only_front_door_names():
    bad = []
    for block in _readme_python_blocks():
        tree = ast.parse(block)
        packages = {}  # local name -> package
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] in LAYERS:
                        packages[a.asname or a.name] = a.name
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in LAYERS:
                exported = set(getattr(importlib.import_module(node.module), "__all__", ()))
                bad += [f"from {node.module} import {a.name}" for a in node.names if a.name not in exported]
        bad += [f"import {name}" for name in packages.values() if name not in FRONT_DOORS]
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and getattr(node.value, "id", None) in packages:
                package = packages[node.value.id]
                if package in FRONT_DOORS and node.attr not in importlib.import_module(package).__all__:
                    bad.append(f"{package}.{node.attr}")
    assert bad == []


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(_readme_python_blocks())))
def test_readme_python_example_runs(index, tmp_path):
    block = _readme_python_blocks()[index]
    proc = subprocess.run(
        [sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True, timeout=README_TIMEOUT_S
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
