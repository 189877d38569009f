"""Atomic writes: nothing half-written is ever visible under a final name.

Write to a temporary sibling, fsync, then rename over the final name. A
directory (a cloud store) is written the same way: into a temporary sibling
directory that is renamed into place when complete.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from .errors import OutputError

TMP_PREFIX = ".pointsss-tmp-"


def _output_error(path: Path, err: OSError) -> OutputError:
    if err.errno == errno.ENOSPC:
        return OutputError(f"no space left on device while writing {path}: free disk space and re-run")
    if err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return OutputError(f"cannot write {path}: permission denied ({err.strerror})")
    return OutputError(f"cannot write {path}: {err.strerror or err}")


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike[str], suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it into place.

    ``suffix`` keeps the extension on the temporary name, for writers (such as
    OpenImageIO) that pick the format from it.
    """
    final = Path(path)
    parent = final.parent if str(final.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=TMP_PREFIX + final.name + ".", suffix=suffix, dir=parent)
        os.close(fd)
    except OSError as err:
        raise _output_error(final, err) from err
    tmp = Path(tmp_name)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
        _fsync_dir(parent)
    except OutputError:  # already says what and where: not wrapped twice
        tmp.unlink(missing_ok=True)
        raise
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise _output_error(final, err) from err
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    with atomic_file(path) as tmp:
        tmp.write_bytes(data)


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike[str], *, replace: bool = True) -> Iterator[Path]:
    """Yield a temporary directory beside ``path``; on success move it into place.

    An existing directory at ``path`` is replaced (when ``replace``) only after
    the new one is complete: it is first renamed aside, then removed.
    """
    final = Path(path)
    parent = final.parent if str(final.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=TMP_PREFIX + final.name + ".", dir=parent))
    except OSError as err:
        raise _output_error(final, err) from err
    try:
        yield tmp
        if final.exists():
            if not replace:
                raise OutputError(f"{final} already exists")
            old = Path(tempfile.mkdtemp(prefix=TMP_PREFIX + final.name + ".old.", dir=parent))
            os.rmdir(old)
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
        _fsync_dir(parent)
    except OutputError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _output_error(final, err) from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
