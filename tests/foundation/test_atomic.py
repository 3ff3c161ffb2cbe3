import os

import pytest

from foundation import atomic
from foundation.atomic import atomic_directory, atomic_file, write_text_atomic
from foundation.errors import EnvironmentFailure


def test_file_replaced_only_on_success(tmp_path):
    target = tmp_path / "out.json"
    write_text_atomic(target, "old")
    with pytest.raises(RuntimeError):
        with atomic_file(target) as tmp:
            assert tmp.name.endswith(".json") and tmp.parent == tmp_path
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_directory_swapped_in_whole(tmp_path):
    target = tmp_path / "mesh"
    with atomic_directory(target) as tmp:
        (tmp / "a.txt").write_text("1")
    with pytest.raises(ValueError):
        with atomic_directory(target) as tmp:
            (tmp / "b.txt").write_text("2")
            raise ValueError("failed half way")
    assert sorted(p.name for p in target.iterdir()) == ["a.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mesh"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write into read-only folders")
def test_unwritable_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    with pytest.raises(EnvironmentFailure, match="not writable"):
        write_text_atomic(ro / "x.txt", "x")


def test_unwritable_folder_as_root(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(EnvironmentFailure, match="cannot create the output folder"):
        write_text_atomic(blocker / "sub" / "x.txt", "x")


def test_outputs_get_umask_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "a.txt", "x")
        with atomic_directory(tmp_path / "d") as tmp:
            (tmp / "f").write_text("y")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755


_KILLED_WRITER = """
import os, signal, sys
from pathlib import Path
from foundation.atomic import atomic_directory, atomic_file
target = Path(sys.argv[1])
with atomic_file(target.with_name("table.csv")) as f:
    f.write_text("half a ta")
    with atomic_directory(target) as tmp:
        (tmp / "mesh.vtu").write_text("half a mesh")
        os.kill(os.getpid(), signal.SIGKILL)      # killed in the middle of writing both
"""


def test_leftovers_of_a_sigkilled_writer_are_swept_by_the_next_write(tmp_path):
    import signal
    import subprocess
    import sys

    target = tmp_path / "out" / "mesh"
    done = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(target)], capture_output=True)
    assert done.returncode == -signal.SIGKILL
    left = sorted(p.name for p in target.parent.iterdir())
    assert len(left) == 2 and all(n.startswith((".mesh.", ".table.csv.")) for n in left)   # no target, two partials
    assert not target.exists() and not (target.parent / "table.csv").exists()
    live = target.parent / f".mesh.{atomic._owner_tag()}-live.partial"   # this (live) process's own
    live.mkdir()
    with atomic.atomic_directory(target) as tmp:
        (tmp / "mesh.vtu").write_text("whole")
    atomic.write_text_atomic(target.parent / "table.csv", "a,b\n")
    assert sorted(p.name for p in target.parent.iterdir()) == sorted(["mesh", "table.csv", live.name])
    assert (target / "mesh.vtu").read_text() == "whole"


def test_a_failed_write_removes_the_folders_it_created_and_only_those(tmp_path):
    (tmp_path / "kept").mkdir()
    with pytest.raises(RuntimeError):
        with atomic_file(tmp_path / "kept" / "new" / "deeper" / "out.json") as tmp:
            tmp.write_text("half")
            raise RuntimeError("failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept"] and not any((tmp_path / "kept").iterdir())
    (tmp_path / "kept" / "other.txt").write_text("a user's file")
    with pytest.raises(RuntimeError):
        with atomic_directory(tmp_path / "kept" / "mesh") as tmp:
            raise RuntimeError("failed")
    assert [p.name for p in (tmp_path / "kept").iterdir()] == ["other.txt"]
