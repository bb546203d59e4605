"""The repository's own contracts: the README's commands and CI stay in step."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bash_blocks(text: str) -> list[str]:
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", text, flags=re.S)]


def test_ci_runs_the_readme_test_command_verbatim():
    readme_commands = _bash_blocks((ROOT / "README.md").read_text())
    test_command = next(c for c in readme_commands if "pytest" in c)
    ci_lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert test_command in ci_lines


def test_setup_pins_torch_before_the_package():
    for command in _bash_blocks((ROOT / "README.md").read_text())[:2]:
        assert command.index("torch==2.13.0") < command.index(" -e '.[")


def test_every_install_in_the_setup_commands_is_constrained():
    commands = _bash_blocks((ROOT / "README.md").read_text())[:2]
    commands.append((ROOT / ".ci" / "run").read_text())
    for command in commands:
        installs = re.findall(r"pip install[^&\n]*", command)
        assert installs, command
        for install in installs:
            assert "-c constraints.txt" in install, install


def test_installed_versions_are_the_constrained_ones():
    from benchmarks.environment import constraint_mismatches, read_constraints

    pins = read_constraints(ROOT / "constraints.txt")
    assert {"torch", "warp-lang", "newton", "ray", "jax", "numpy", "scipy", "mcap", "matplotlib"} <= set(pins)
    assert constraint_mismatches(pins, only_installed=True) == []


def test_the_suite_precompiles_every_kernel_module_of_the_tree():
    """tests/conftest.py fills the cold Warp cache before the workers start; a kernel module missing
    from its list would compile in both workers at once (the cold run's cost doubles)."""
    from conftest import WARP_MODULES

    kernel_modules = {
        ".".join(path.relative_to(ROOT).with_suffix("").parts)
        for package in ("warp_kernels", "sim", "learners", "hil_emulator")
        for path in (ROOT / package).rglob("*.py")
        if re.search(r"^@wp\.kernel\b", path.read_text(), flags=re.MULTILINE)
    }
    assert kernel_modules, "no kernel module found"
    assert kernel_modules <= set(WARP_MODULES)


def test_precompile_partition_balances_the_work_longest_first():
    from conftest import partition

    parts = partition({"a": 5.0, "b": 4.0, "c": 3.0, "d": 3.0, "e": 1.0}, 2)
    assert parts == [["a", "d"], ["b", "c", "e"]]  # 8 s each
    assert partition({"a": 1.0}, 2) == [["a"]]
