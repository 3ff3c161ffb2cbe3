"""Write outputs under a temporary name and rename them into place, so that a killed or
failed command never leaves a partial file or folder behind."""
from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

from foundation.errors import EnvironmentFailure


def _owner_tag() -> str:
    """host-pid of this process, in every temporary name: a later writer of the same target can
    tell the leftovers of a killed process (same host, pid no longer running) from a live one."""
    host = re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname().split(".")[0]) or "host"
    return f"{host}-{os.getpid()}"


def _pid_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:     # someone else's live process
        return True
    return True


def sweep_stale_partials(target: Path) -> list[Path]:
    """Remove the temporary siblings of `target` left by a killed writer on this host (SIGKILL
    leaves no chance to clean up); returns what was removed. A sibling of a live process, or
    of another host (a shared cluster file system), is left alone."""
    host = _owner_tag().rsplit("-", 1)[0]
    pattern = re.compile(re.escape(f".{target.name}.") + r"(?:old-)?" + re.escape(host) + r"-(\d+)[-.]")
    removed = []
    try:
        siblings = list(target.parent.iterdir())
    except OSError:
        return removed
    for path in siblings:
        match = pattern.match(path.name)
        if not match or _pid_running(int(match.group(1))):
            continue
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                path.unlink()
        removed.append(path)
    return removed


def _missing_folders(folder: Path) -> list[Path]:
    """The folders of `folder`'s path that do not exist yet, deepest first."""
    missing = []
    for p in [folder, *folder.parents]:
        if p.exists():
            break
        missing.append(p)
    return missing


def _remove_if_empty(folders: list[Path]) -> None:
    """Remove folders this write created (deepest first) when nothing else was put in them."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            break


def _temporary_sibling(target: Path, directory: bool) -> Path:
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        blocker = next((p for p in [parent, *parent.parents] if p.exists() and not p.is_dir()), None)
        if blocker is not None:
            raise EnvironmentFailure(f"cannot create the output folder: {blocker} is a file", parent) from err
        raise EnvironmentFailure(f"cannot create the output folder: {err.strerror}", parent) from err
    if not os.access(parent, os.W_OK):
        raise EnvironmentFailure("the output folder is not writable", parent)
    # The suffix keeps the extension so that writers which choose the format by suffix still work.
    sweep_stale_partials(target)
    prefix = f".{target.name}.{_owner_tag()}-"
    if directory:
        folder = Path(tempfile.mkdtemp(prefix=prefix, suffix=".partial", dir=parent))
        umask = os.umask(0)
        os.umask(umask)
        folder.chmod(0o777 & ~umask)
        return folder
    fd, name = tempfile.mkstemp(prefix=prefix, suffix=".partial" + "".join(target.suffixes), dir=parent)
    os.close(fd)
    # mkstemp creates 0600; an output should get the usual permissions the umask allows.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)
    return Path(name)


def _environment_failure(err: OSError, target: Path) -> EnvironmentFailure:
    if err.errno == errno.ENOSPC:
        return EnvironmentFailure("no space left on the device while writing", target)
    return EnvironmentFailure(f"cannot write: {err.strerror or err}", target)


@contextlib.contextmanager
def atomic_file(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `target` with the same suffixes; on success rename it to
    `target`, on any exception delete it and re-raise (OS errors become EnvironmentFailure)."""
    target = Path(target)
    created = _missing_folders(target.parent)
    tmp = _temporary_sibling(target, directory=False)
    try:
        yield tmp
        os.replace(tmp, target)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        _remove_if_empty(created)
        raise _environment_failure(err, target) from err
    except BaseException:
        tmp.unlink(missing_ok=True)
        _remove_if_empty(created)
        raise


@contextlib.contextmanager
def atomic_directory(target: str | Path) -> Iterator[Path]:
    """Yield a fresh temporary folder beside `target`; on success replace `target` with it
    (an existing `target` is removed only then), on failure remove the temporary folder."""
    target = Path(target)
    created = _missing_folders(target.parent)
    tmp = _temporary_sibling(target, directory=True)
    try:
        yield tmp
        if target.exists():
            old = target.with_name(f".{target.name}.old-{_owner_tag()}.")
            os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_if_empty(created)
        raise _environment_failure(err, target) from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_if_empty(created)
        raise


def write_text_atomic(target: str | Path, text: str) -> None:
    """Write `text` to `target` atomically (UTF-8)."""
    with atomic_file(target) as tmp:
        tmp.write_text(text, encoding="utf-8")
