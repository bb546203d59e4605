"""sim.outputs: checks before a write, atomic replacement, partial files and run-folder locks."""

from __future__ import annotations

import os
import resource
from pathlib import Path

import pytest

from sim.errors import OutputError, RunLockedError
from sim.outputs import (
    LOCK_NAME,
    PartialFile,
    RunLock,
    atomic_write,
    check_output_dir,
    check_output_file,
    partial_path,
    require_free_space,
    write_text_atomic,
)

OLD = b"the earlier, complete contents"
FILE_LIMIT_BYTES = 4096  # RLIMIT_FSIZE for the failed-write test: larger writes fail with EFBIG
UNWRITABLE = "/proc/delan-test/out.bin"  # a folder no process can create files in
TOO_MUCH = 1 << 62  # bytes: more free space than any file system has


def _files(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()}


def test_atomic_write_replaces_the_target_when_complete(tmp_path):
    target = tmp_path / "a.bin"
    target.write_bytes(OLD)
    with atomic_write(target) as f:
        f.write(b"new")
        assert target.read_bytes() == OLD  # not yet replaced
    assert target.read_bytes() == b"new" and _files(tmp_path) == {"a.bin"}


def test_atomic_write_keeps_the_target_when_the_writer_fails(tmp_path):
    target = tmp_path / "a.bin"
    target.write_bytes(OLD)
    with pytest.raises(ZeroDivisionError), atomic_write(target) as f:
        f.write(b"half")
        raise ZeroDivisionError
    assert target.read_bytes() == OLD and _files(tmp_path) == {"a.bin"}


def test_a_failed_write_is_an_output_error_and_keeps_the_target(tmp_path):
    target = tmp_path / "a.bin"
    target.write_bytes(OLD)
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (FILE_LIMIT_BYTES, hard))  # Python ignores SIGXFSZ
    try:
        with pytest.raises(OutputError, match="a.bin"):
            write_text_atomic(target, "x" * (4 * FILE_LIMIT_BYTES))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    assert target.read_bytes() == OLD and _files(tmp_path) == {"a.bin"}


@pytest.mark.parametrize("make", ["folder", "device"])
def test_output_file_must_be_a_regular_file(tmp_path, make):
    target = tmp_path / "d" if make == "folder" else Path("/dev/null")
    if make == "folder":
        target.mkdir()
    with pytest.raises(OutputError, match="--out"):
        check_output_file(target)


def test_output_file_suffix_is_enforced(tmp_path):
    with pytest.raises(OutputError, match=r"must end in \.npz"):
        check_output_file(tmp_path / "data", suffix=".npz")


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_unwritable_folder_is_refused_before_any_work():
    with pytest.raises(OutputError, match="cannot write in /proc"):
        check_output_file(UNWRITABLE)


def test_output_dir_may_be_created_later(tmp_path):
    assert check_output_dir(tmp_path / "a" / "b") == tmp_path / "a" / "b"
    assert _files(tmp_path) == set()  # a check writes nothing


def test_free_space_check_names_the_need(tmp_path):
    with pytest.raises(OutputError, match="MB free"):
        require_free_space(tmp_path, TOO_MUCH, "--out")


def test_partial_file_is_renamed_on_commit(tmp_path):
    target = tmp_path / "r.mcap"
    target.write_bytes(OLD)
    pf = PartialFile(target)
    pf.file.write(b"new")
    assert partial_path(target).is_file() and target.read_bytes() == OLD
    pf.commit()
    assert target.read_bytes() == b"new" and _files(tmp_path) == {"r.mcap"}


def test_partial_file_refuses_a_second_writer(tmp_path):
    pf = PartialFile(tmp_path / "r.mcap")
    with pytest.raises(RunLockedError, match="another process"):
        PartialFile(tmp_path / "r.mcap")
    assert PartialFile.is_locked(pf.tmp)
    pf.keep()
    assert not PartialFile.is_locked(pf.tmp)


def test_run_lock_refuses_a_second_writer_and_names_the_holder(tmp_path):
    with RunLock(tmp_path / "run"), pytest.raises(RunLockedError, match=f"pid {os.getpid()}"):
        RunLock(tmp_path / "run").acquire()


def test_run_lock_is_released_and_removed(tmp_path):
    (tmp_path / "run").mkdir()
    with RunLock(tmp_path / "run"):
        assert (tmp_path / "run" / LOCK_NAME).is_file()
    assert _files(tmp_path / "run") == set()
    RunLock(tmp_path / "run").acquire().release()  # free again


def test_run_lock_removes_the_folder_it_created_when_nothing_was_written(tmp_path):
    with RunLock(tmp_path / "new"):
        pass
    assert not (tmp_path / "new").exists()
