"""The software a measurement ran on: installed versions against ``constraints.txt``, and the CPU.

Speed figures are only comparable on the versions the project pins (a new torch or JAX release
moves the peers' numbers), so the benchmarks check their peers here before they time anything,
and the test suite checks every installed package.
"""

from __future__ import annotations

import platform
import re
from importlib import metadata
from pathlib import Path

CONSTRAINTS = Path(__file__).resolve().parents[1] / "constraints.txt"
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;#]+)")


class VersionMismatchError(RuntimeError):
    """Installed package versions differ from ``constraints.txt`` (the message lists them)."""


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def read_constraints(path: str | Path = CONSTRAINTS) -> dict[str, str]:
    """``{canonical name: version}`` of every ``name==version`` line of a constraints file."""
    pins = {}
    for line in Path(path).read_text().splitlines():
        match = _PIN.match(line.strip())
        if match:
            pins[_canonical(match.group(1))] = match.group(2)
    return pins


def installed_version(name: str) -> str | None:
    """The installed version of distribution ``name`` without a local label (``2.13.0+cpu`` ->
    ``2.13.0``), or None if it is not installed."""
    try:
        return metadata.version(name).split("+", 1)[0]
    except metadata.PackageNotFoundError:
        return None


def constraint_mismatches(
    pins: dict[str, str], names: list[str] | None = None, only_installed: bool = False
) -> list[str]:
    """``"name: installed X, constrained Y"`` for each package of ``names`` (default: all pinned)
    whose installed version is not its pin; a missing package counts unless ``only_installed``."""
    out = []
    for name in names or sorted(pins):
        key = _canonical(name)
        have = installed_version(key)
        if have is None and only_installed:
            continue
        if have != pins.get(key):
            out.append(f"{key}: installed {have or 'nothing'}, constrained {pins.get(key, 'nothing')}")
    return out


def require_constrained(names: list[str]) -> dict[str, str]:
    """Versions of ``names``, checked against ``constraints.txt``.

    Raises:
        VersionMismatchError: one of them is missing or not at its pinned version.
    """
    bad = constraint_mismatches(read_constraints(), names)
    if bad:
        raise VersionMismatchError(
            "the benchmark's peers are not at the versions constraints.txt pins (install with "
            f"`pip install -c constraints.txt -e '.[dev,bench]'`): {'; '.join(bad)}"
        )
    return {name: installed_version(name) for name in names}


def cpu_model() -> str:
    """``lscpu``'s model name (from /proc/cpuinfo), else the platform's processor string."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
