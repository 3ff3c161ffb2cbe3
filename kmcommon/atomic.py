"""Write outputs under a temporary name and rename them into place, so that a killed or
failed command never leaves a partial file or folder behind."""
from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from kmcommon.errors import EnvironmentFailure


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
    prefix = f".{target.name}."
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
    tmp = _temporary_sibling(target, directory=False)
    try:
        yield tmp
        os.replace(tmp, target)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise _environment_failure(err, target) from err
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_directory(target: str | Path) -> Iterator[Path]:
    """Yield a fresh temporary folder beside `target`; on success replace `target` with it
    (an existing `target` is removed only then), on failure remove the temporary folder."""
    target = Path(target)
    tmp = _temporary_sibling(target, directory=True)
    try:
        yield tmp
        if target.exists():
            old = target.with_name(f".{target.name}.old-{os.getpid()}")
            os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _environment_failure(err, target) from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_text_atomic(target: str | Path, text: str) -> None:
    """Write `text` to `target` atomically (UTF-8)."""
    with atomic_file(target) as tmp:
        tmp.write_text(text, encoding="utf-8")
