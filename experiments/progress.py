"""Progress of long work (experiments, sweeps), shown by the driver whichever engine runs it.

An experiment reports its progress as ``report(done, total, what)``: work units done of an
estimated total (relative costs, so the time left is ``elapsed * (total - done) / done``) and the
step it is on. Two sinks take those reports:

- :class:`BarSink` drives a tqdm bar in this process (the local engine);
- :class:`FileSink` writes them to a small JSON file (atomically) that the driver polls with
  :func:`read_progress` while a Ray worker runs the experiment.

:func:`progress_bar` makes the driver's bars: on a terminal they redraw in place; otherwise (CI, a
log file) they print a line at most every :data:`NON_TTY_INTERVAL_S` seconds.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

NON_TTY_INTERVAL_S = 30.0  # s between progress lines when stderr is not a terminal

Report = Callable[[float, float, str], None]


def no_report(done: float, total: float, what: str) -> None:
    """A sink that ignores progress."""


def progress_bar(desc: str, total: float, position: int = 0, unit: str = "unit", disable: bool = False):
    """A tqdm bar for the driver (stderr); in-place on a terminal, one line per interval otherwise."""
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    return tqdm(
        disable=disable,
        total=total,
        desc=desc,
        position=position,
        unit=unit,
        dynamic_ncols=True,
        mininterval=0.5 if tty else NON_TTY_INTERVAL_S,
        bar_format="{desc}: {percentage:3.0f}%|{bar:20}| {elapsed}<{remaining} {postfix}",
        leave=True,
    )


class BarSink:
    """Progress reports onto a tqdm bar (its total follows the reported total)."""

    def __init__(self, bar):
        self.bar = bar

    def __call__(self, done: float, total: float, what: str) -> None:
        if total > 0 and self.bar.total != total:
            self.bar.total = total
        self.bar.n = min(done, total) if total > 0 else done
        self.bar.set_postfix_str(what, refresh=False)
        self.bar.update(0)  # redraws at most every mininterval (a log file gets one line per interval)


@contextlib.contextmanager
def bar_report(desc: str, disable: bool = False) -> Iterator[tuple[Report, Callable[[str], None]]]:
    """``(report, log)`` for work run in this process under a driver bar named ``desc``: ``report``
    moves the bar, ``log`` prints a line above it. ``disable``: no bar, reports ignored, log prints."""
    with progress_bar(desc, total=1.0, disable=disable) as bar:
        yield (no_report if disable else BarSink(bar)), (print if disable else bar.write)


class FileSink:
    """Progress reports into ``path`` as ``{"done", "total", "what", "time"}`` (written atomically)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    def __call__(self, done: float, total: float, what: str) -> None:
        record = {"done": float(done), "total": float(total), "what": what, "time": time.time()}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".progress-", suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(record, f)
        os.replace(tmp, self.path)


def read_progress(path: str | Path) -> dict | None:
    """The last report a :class:`FileSink` wrote to ``path``, or None if there is none yet.

    A file that exists but is not a progress record raises (it is written atomically, so a partial
    file means something else wrote it)."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        return None
    record = json.loads(text)
    if not isinstance(record, dict) or not {"done", "total", "what"} <= set(record):
        raise ValueError(f"{path}: not a progress record")
    return record


class Steps:
    """Report progress over named steps of known relative cost: ``steps.finish(name)`` after each.

    >>> s = Steps(print, {"collect": 1.0, "train": 3.0})
    >>> s.start("collect")
    0.0 4.0 collect
    >>> s.finish("collect")
    1.0 4.0 collect done
    """

    def __init__(self, report: Report, costs: dict[str, float]):
        self.report = report
        self.costs = dict(costs)
        self.total = float(sum(self.costs.values()))
        self.done = 0.0

    def start(self, name: str) -> None:
        self.report(self.done, self.total, name)

    def finish(self, name: str) -> None:
        self.done += self.costs[name]
        self.report(self.done, self.total, f"{name} done")
