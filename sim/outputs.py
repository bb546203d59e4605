"""Output files: checks before any write, atomic replacement, partial files and run-folder locks.

Every file the harness writes follows one of two patterns:

- :func:`atomic_write` (data sets, checkpoints, JSON, ``.npz``): the bytes go to a temporary file
  beside the target, are flushed and ``fsync``'ed, and ``os.replace`` moves it over the target. A
  failure (full disk, read-only folder, crash) leaves the target as it was and removes the temporary.
- :class:`PartialFile` (MCAP recordings): a fixed temporary name ``<target>.tmp`` beside the target,
  locked while it is written and renamed into place by :meth:`PartialFile.commit`. A killed writer
  leaves it there, so the partial recording stays salvageable under that name.

:func:`check_output_file` and :func:`check_output_dir` check a target before a command does any work
(the folder is writable, the target is not a directory or a device); :func:`require_free_space`
checks the free space against an estimate. :class:`RunLock` (``<folder>/.delan.lock``) refuses a
second writer of a run folder; the lock is ``flock``-based, so the kernel releases it when its holder
dies and a stale lock file never blocks. Every ``OSError`` becomes an
:class:`~sim.errors.OutputError` naming the path and the reason.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import secrets
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from sim.errors import OutputError, RunLockedError

LOCK_NAME = ".delan.lock"
PARTIAL_SUFFIX = ".tmp"
FREE_SPACE_MARGIN_BYTES = 1 << 20  # kept free on top of an estimate (1 MiB)


def reason(exc: OSError) -> str:
    """The human-readable reason of an ``OSError`` (its strerror, else its text)."""
    return exc.strerror or str(exc) or type(exc).__name__


def _nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists."""
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def probe_writable(folder: Path, what: str) -> None:
    """Create and remove a small file in ``folder``; raise OutputError naming ``what`` if that fails."""
    probe = folder / f".delan-probe-{secrets.token_hex(4)}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except OSError as exc:
        raise OutputError(f"{what}: cannot write in {folder}: {reason(exc)}") from None
    try:
        os.write(fd, b"\0")
    except OSError as exc:
        raise OutputError(f"{what}: cannot write in {folder}: {reason(exc)}") from None
    finally:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(probe)


def _check_parent(path: Path, what: str) -> None:
    base = _nearest_existing(path.parent)
    if not base.is_dir():
        raise OutputError(f"{what} {path}: {base} is not a folder")
    probe_writable(base, f"{what} {path}")


def check_output_file(path: str | os.PathLike, *, what: str = "--out", suffix: str | None = None) -> Path:
    """Check that ``path`` can be written as a regular file, before any work; returns it as a Path.

    Raises OutputError: ``suffix`` given and ``path`` does not end with it; ``path`` is a directory
    or a device; its folder (or the nearest existing ancestor, where the folder is to be created)
    is not a folder or is not writable.
    """
    p = Path(path)
    if not str(path):
        raise OutputError(f"{what}: empty path")
    if suffix is not None and p.suffix.lower() != suffix:
        raise OutputError(f"{what} {p}: must end in {suffix}")
    if p.exists() or p.is_symlink():
        if p.is_dir():
            raise OutputError(f"{what} {p}: is a folder, not a file")
        if not p.is_file():
            raise OutputError(f"{what} {p}: exists and is not a regular file")
    _check_parent(p, what)
    return p


def check_output_dir(path: str | os.PathLike, *, what: str = "--out") -> Path:
    """Check that ``path`` is (or can be created as) a writable folder, before any work."""
    p = Path(path)
    if not str(path):
        raise OutputError(f"{what}: empty path")
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {p}: exists and is not a folder")
    base = _nearest_existing(p)
    if not base.is_dir():
        raise OutputError(f"{what} {p}: {base} is not a folder")
    probe_writable(base, f"{what} {p}")
    return p


def require_free_space(path: str | os.PathLike, nbytes: int, what: str) -> None:
    """Raise OutputError if the file system of ``path`` has less than ``nbytes`` plus a 1 MiB margin free."""
    base = _nearest_existing(Path(path))
    try:
        free = shutil.disk_usage(base).free
    except OSError:  # no statvfs here: the write itself will tell
        return
    need = int(nbytes) + FREE_SPACE_MARGIN_BYTES
    if free < need:
        raise OutputError(
            f"{what}: needs about {need / 1e6:.1f} MB, only {free / 1e6:.1f} MB free on the file system "
            f"of {base}"
        )


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system supports it; the rename is done anyway
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _create_temp(path: Path) -> tuple[int, Path]:
    """A new file beside ``path`` (mode 0o666 less the umask, like a plain open)."""
    for _ in range(100):
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}{PARTIAL_SUFFIX}")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:
            continue
    raise OutputError(f"cannot create a temporary file beside {path}")  # pragma: no cover


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """Write ``path`` atomically: yields a binary file beside it that replaces ``path`` on success.

    The folder is created if needed. On any error the temporary file is removed and ``path`` is left
    as it was; an ``OSError`` is raised as :class:`OutputError` naming ``path``.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = _create_temp(path)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {reason(exc)}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        _unlink_quietly(tmp)
        raise OutputError(f"cannot write {path}: {reason(exc)}") from None
    except BaseException:
        _unlink_quietly(tmp)
        raise
    _fsync_dir(path.parent)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """``path`` <- ``data`` via :func:`atomic_write`."""
    with atomic_write(path) as f:
        f.write(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """``path`` <- ``text`` (UTF-8) via :func:`atomic_write`."""
    write_bytes_atomic(path, text.encode())


def save_figure_atomic(fig, path: str | os.PathLike, dpi: float) -> None:
    """Save a matplotlib figure to ``path`` (format from the suffix) via :func:`atomic_write`."""
    fmt = Path(path).suffix.lstrip(".") or "png"
    with atomic_write(path) as f:
        fig.savefig(f, format=fmt, dpi=dpi)


def _unlink_quietly(path: Path) -> None:
    with contextlib.suppress(OSError):
        os.unlink(path)


def partial_path(path: str | os.PathLike) -> Path:
    """The temporary name :class:`PartialFile` writes ``path`` under: ``<path>.tmp``."""
    p = Path(path)
    return p.with_name(p.name + PARTIAL_SUFFIX)


def _lock_fd(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return False
        raise
    return True


class PartialFile:
    """A file written under ``<path>.tmp`` (or ``tmp``), locked while open, renamed to ``path`` by
    :meth:`commit`.

    ``file`` is the open binary file (positioned at 0, truncated). A second writer of the same
    ``path`` gets :class:`RunLockedError`; a partial file left by a dead writer is replaced. Use
    :meth:`commit` (rename into place), :meth:`keep` (close, leave the partial file) or
    :meth:`discard` (close and remove it).
    """

    def __init__(self, path: str | os.PathLike, tmp: str | os.PathLike | None = None):
        self.path = Path(path)
        self.tmp = partial_path(self.path) if tmp is None else Path(tmp)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.tmp, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise OutputError(f"cannot write {self.tmp}: {reason(exc)}") from None
        try:
            locked = _lock_fd(fd)
        except OSError as exc:
            os.close(fd)
            raise OutputError(f"cannot lock {self.tmp}: {reason(exc)}") from None
        if not locked:
            os.close(fd)
            raise RunLockedError(f"{self.path} is being written by another process (it holds {self.tmp})")
        try:
            os.ftruncate(fd, 0)
        except OSError as exc:
            os.close(fd)
            raise OutputError(f"cannot write {self.tmp}: {reason(exc)}") from None
        self.file: BinaryIO = os.fdopen(fd, "wb")
        self.closed = False

    @staticmethod
    def is_locked(tmp: str | os.PathLike) -> bool:
        """Whether a live writer holds the partial file ``tmp`` (raises OSError if it cannot be opened)."""
        fd = os.open(tmp, os.O_RDONLY)
        try:
            if _lock_fd(fd):
                fcntl.flock(fd, fcntl.LOCK_UN)
                return False
            return True
        finally:
            os.close(fd)

    def commit(self, fsync: bool = True) -> None:
        """Flush (and ``fsync``), rename ``<path>.tmp`` to ``path``, release the lock."""
        try:
            self.file.flush()
            if fsync:
                os.fsync(self.file.fileno())
            os.replace(self.tmp, self.path)
        except OSError as exc:
            self.keep()
            raise OutputError(
                f"cannot write {self.path}: {reason(exc)} (partial file kept: {self.tmp})"
            ) from None
        self.file.close()
        self.closed = True
        _fsync_dir(self.path.parent)

    def keep(self) -> None:
        """Close without renaming: the partial file stays at ``<path>.tmp``."""
        if not self.closed:
            with contextlib.suppress(OSError):
                self.file.close()
            self.closed = True

    def discard(self) -> None:
        """Close and remove the partial file."""
        self.keep()
        _unlink_quietly(self.tmp)


class RunLock:
    """Exclusive lock of a run folder while a command writes it (``<folder>/.delan.lock``).

    ``acquire()`` creates the folder if needed and raises :class:`RunLockedError` naming the holder's
    pid when another process holds the lock; ``release()`` removes the lock file. A context manager.
    """

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._fd: int | None = None
        self.created_folder = False

    def acquire(self) -> RunLock:
        try:
            self.created_folder = not self.folder.exists()
            self.folder.mkdir(parents=True, exist_ok=True)
            while True:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
                if not _lock_fd(fd):
                    holder = _read_quietly(fd)
                    os.close(fd)
                    who = f" (pid {holder})" if holder else ""
                    raise RunLockedError(f"{self.folder} is in use by another delan process{who}")
                # the holder before us may have removed the file after we opened it: lock the live one
                try:
                    same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
                except FileNotFoundError:
                    same = False
                if same:
                    break
                os.close(fd)
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        except OSError as exc:
            raise OutputError(f"cannot lock run folder {self.folder}: {reason(exc)}") from None
        self._fd = fd
        return self

    def release(self) -> None:
        """Remove the lock file and release the lock; a folder that :meth:`acquire` created and that
        is still empty (the run failed before writing anything) is removed too."""
        if self._fd is None:
            return
        _unlink_quietly(self.path)
        os.close(self._fd)  # closing the descriptor releases the flock
        self._fd = None
        if self.created_folder:
            with contextlib.suppress(OSError):
                self.folder.rmdir()  # only if empty

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_quietly(fd: int) -> str:
    try:
        return os.pread(fd, 32, 0).decode(errors="replace").strip()
    except OSError:
        return ""
