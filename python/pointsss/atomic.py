"""Atomic writes: nothing half-written is ever visible under a final name.

Every writer of pointsss goes through here, under one output rule:

1. **Replace only our own.** An existing path is replaced only when it is what
   pointsss wrote there before (``Ours``: a cloud folder with a PointCloud.1
   manifest, an EXR with ``pointsss:`` header attributes, a Stats.1 record, ...,
   see ``pointsss.outputs``), or an empty folder. Anything else (and any
   symbolic link) is refused with OutputError before any work, and checked again
   just before the swap; nothing is moved or deleted.
2. **Temporary sibling, then rename.** A file is written to
   ``.pointsss-tmp-NAME.HOST-pPID-RAND[.ext]`` beside its final name, a folder
   (a cloud store) to a temporary folder of the same form. The temporary file is
   fsynced, and for a folder every file and folder inside it, then the
   temporary folder itself; only then is it renamed over the final name, and
   the parent folder fsynced.
3. **The old one is kept until the new one is complete.** A file is swapped by
   one ``os.replace``. A folder is renamed aside (``...HOST-pPID-old-RAND``)
   only once the new one is complete and synced, the new one is renamed into
   place, and only then is the old one removed; if the second rename fails the
   old one is renamed back.
4. **Modes follow the umask.** Temporaries are created with 0666 (files) and
   0777 (folders) and the kernel applies the umask (or a default ACL), as for
   any file a tool creates; a writer that recreates the temporary file gets the
   same mode put back. (``mkstemp``/``mkdtemp`` would give 0600/0700.)
5. **Dead temporaries are removed by the next write into the same folder.** A
   temporary whose name carries this host and a pid that no longer runs here is
   removed; one of another host, or of an older pointsss (no host and pid in its
   name), only when nothing in it changed for ``STALE_AGE_S`` (two days). A
   renamed-aside old folder is removed only when its final name exists again:
   if a swap died between the two renames, the old store stays for a person to
   rename back. A concurrent writer's temporary is never touched.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import secrets
import shutil
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from .errors import OutputError

TMP_PREFIX = ".pointsss-tmp-"
#: A temporary that does not carry this host's name is removed once nothing in it changed for this long.
STALE_AGE_S = 2 * 24 * 3600
# the final name is cut in temporary names so that they stay under NAME_MAX
_NAME_KEEP = 120
# a folder of more files than this is synced from _SYNC_THREADS threads
_SERIAL_SYNCS = 8
_SYNC_THREADS = 16
_TEMP_RE = re.compile(r"^\.pointsss-tmp-(?P<final>.+)\.(?P<host>[A-Za-z0-9_]+)-p(?P<pid>[0-9]+)-(?:(?P<old>old)-)?"
                      r"[0-9a-f]{8}(?:\.[A-Za-z0-9]+)?$")


@dataclass(frozen=True)
class Ours:
    """What an output path may hold for pointsss to replace it: ``kind`` "file" or
    "dir", a description for the error, and a test of an existing path."""

    description: str
    test: Callable[[Path], bool]
    kind: str = "file"


def _output_error(path: Path, err: OSError) -> OutputError:
    if err.errno == errno.ENOSPC:
        return OutputError(f"no space left on device while writing {path}: free disk space and re-run")
    if err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return OutputError(f"cannot write {path}: permission denied ({err.strerror})")
    return OutputError(f"cannot write {path}: {err.strerror or err}")


def _refuse(path: Path, why: str) -> OutputError:
    return OutputError(f"refusing to replace {path}: {why}; pointsss replaces only what it wrote there itself, "
                       "so nothing was moved or deleted: move it away or choose another output path")


def check_output(path: str | os.PathLike[str], ours: Ours | None) -> bool:
    """Raise OutputError unless ``path`` is absent, an empty folder (for a folder
    output), or what ``ours`` recognises. Returns whether something is there."""
    p = Path(path)
    try:
        st = p.lstat()
    except FileNotFoundError:
        return False
    except OSError as err:
        raise _output_error(p, err) from err
    import stat

    if stat.S_ISLNK(st.st_mode):
        raise _refuse(p, "it is a symbolic link")
    if ours is None:
        raise _refuse(p, "it already exists")
    is_dir = stat.S_ISDIR(st.st_mode)
    if ours.kind == "dir" and not is_dir:
        raise _refuse(p, f"it is a file, not {ours.description}")
    if ours.kind == "file" and not stat.S_ISREG(st.st_mode):
        raise _refuse(p, f"it is {'a directory' if is_dir else 'not a regular file'}, not {ours.description}")
    if ours.kind == "dir" and _is_empty_dir(p):
        return True
    try:
        mine = bool(ours.test(p))
    except Exception:  # noqa: BLE001 - whatever cannot be read as ours is not ours
        mine = False
    if not mine:
        raise _refuse(p, f"it is not {ours.description}")
    return True


def _is_empty_dir(path: Path) -> bool:
    try:
        with os.scandir(path) as it:
            return next(it, None) is None
    except OSError:
        return False


# --------------------------------------------------------------------------- temporary names

def _host() -> str:
    return (re.sub(r"[^A-Za-z0-9]", "_", socket.gethostname()) or "host")[:40]


def temp_name(final_name: str, suffix: str = "", *, old: bool = False) -> str:
    """A fresh temporary name for ``final_name``, carrying this host and pid."""
    tag = f"{_host()}-p{os.getpid()}-{'old-' if old else ''}{secrets.token_hex(4)}"
    return f"{TMP_PREFIX}{final_name[:_NAME_KEEP]}.{tag}{suffix}"


def _pid_running(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it runs, as another user
        return True
    return True


def _newest_mtime(path: Path) -> float:
    newest = path.lstat().st_mtime
    if path.is_dir() and not path.is_symlink():
        for dirpath, dirnames, filenames in os.walk(path):
            for name in (*dirnames, *filenames):
                with contextlib.suppress(OSError):
                    newest = max(newest, os.lstat(os.path.join(dirpath, name)).st_mtime)
    return newest


def is_dead_temp(path: str | os.PathLike[str], *, now: float | None = None) -> bool:
    """Whether ``path`` is a pointsss temporary that no writer can still be using (see the module text)."""
    p = Path(path)
    if not p.name.startswith(TMP_PREFIX):
        return False
    m = _TEMP_RE.match(p.name)
    if m and m["old"] and not os.path.lexists(p.parent / m["final"]):
        return False  # the store renamed aside by a swap that died half-way: kept for a person
    if m and m["host"] == _host():
        return not _pid_running(int(m["pid"]))
    try:
        return (time.time() if now is None else now) - _newest_mtime(p) > STALE_AGE_S
    except OSError:
        return False


def remove_stale_temps(folder: str | os.PathLike[str]) -> list[Path]:
    """Remove the dead pointsss temporaries in ``folder`` (not below it); returns what was removed."""
    removed: list[Path] = []
    try:
        entries = [Path(e.path) for e in os.scandir(folder) if e.name.startswith(TMP_PREFIX)]
    except OSError:
        return removed
    for p in entries:
        if not is_dead_temp(p):
            continue
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
        except OSError:
            pass  # another run removed it first, or it cannot be: left for later
    return removed


# --------------------------------------------------------------------------- durability

def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    """fsync a folder's entries; some filesystems cannot, and lose nothing by it."""
    with contextlib.suppress(OSError):
        _fsync_path(path)


def _fsync_tree(root: Path) -> None:
    """fsync every file and folder under ``root``, then ``root`` itself.

    The files are synced from a few threads: the filesystem commits concurrent
    syncs together (a 176-file store: 2.1 s one by one, 1.4 s from 16 threads,
    best of 3 on a shared disk)."""
    files: list[Path] = []
    folders: list[Path] = []
    for dirpath, _dirnames, filenames in os.walk(root, topdown=False):
        files += [f for f in (Path(dirpath, name) for name in filenames) if not f.is_symlink()]
        folders.append(Path(dirpath))
    if len(files) > _SERIAL_SYNCS:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(_SYNC_THREADS, len(files))) as pool:
            for _ in pool.map(_fsync_path, files):
                pass
    else:
        for f in files:
            _fsync_path(f)
    for d in folders:  # bottom-up, ``root`` last
        _fsync_dir(d)


def _make_parents(folder: Path) -> None:
    """Create ``folder`` and its missing parents (mode 0777 less the umask), each synced into its parent."""
    missing = []
    p = folder
    while not p.exists():
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    for d in reversed(missing):
        with contextlib.suppress(FileExistsError):
            os.mkdir(d, 0o777)
        _fsync_dir(d.parent)


def _parent(final: Path) -> Path:
    return final.parent if str(final.parent) else Path(".")


# --------------------------------------------------------------------------- files

def _create_temp_file(parent: Path, final_name: str, suffix: str) -> tuple[Path, int]:
    for _ in range(100):
        tmp = parent / temp_name(final_name, suffix)
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
        except FileExistsError:
            continue
        try:
            mode = os.fstat(fd).st_mode & 0o7777
        finally:
            os.close(fd)
        return tmp, mode
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(parent))


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike[str], suffix: str = "", *, ours: Ours | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it into place.

    ``ours`` says what an existing ``path`` must be for it to be replaced (None:
    nothing may be there). ``suffix`` keeps the extension on the temporary name,
    for writers (such as OpenImageIO) that pick the format from it.
    """
    final = Path(path)
    parent = _parent(final)
    check_output(final, ours)
    try:
        _make_parents(parent)
        remove_stale_temps(parent)
        tmp, mode = _create_temp_file(parent, final.name, suffix)
    except OSError as err:
        raise _output_error(final, err) from err
    try:
        yield tmp
        if os.stat(tmp).st_mode & 0o7777 != mode:  # the writer made a file of its own at tmp
            os.chmod(tmp, mode)
        _fsync_path(tmp)
        check_output(final, ours)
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


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes, *, ours: Ours | None = None) -> None:
    with atomic_file(path, ours=ours) as tmp:
        tmp.write_bytes(data)


# --------------------------------------------------------------------------- folders

def _swap_directory(tmp: Path, final: Path) -> None:
    """Move the complete folder ``tmp`` to ``final``, keeping what was there until it is in place."""
    parent = _parent(final)
    if not os.path.lexists(final):
        os.rename(tmp, final)
        _fsync_dir(parent)
        return
    old = parent / temp_name(final.name, old=True)
    os.rename(final, old)
    try:
        os.rename(tmp, final)
    except BaseException as err:
        try:
            os.rename(old, final)
        except OSError:
            raise OutputError(f"cannot put the new {final} in place ({err}), nor the old one back: it is kept "
                              f"as {old}; rename it to {final.name}") from err
        raise
    _fsync_dir(parent)
    with contextlib.suppress(OSError):  # the new one is in place; what is left is removed by a later write
        shutil.rmtree(old)


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike[str], *, ours: Ours | None = None) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; on success move it into place.

    An existing ``path`` must be an empty folder or what ``ours`` recognises;
    it is renamed aside only after the new folder is complete and synced, and
    removed only after the new one is in place.
    """
    final = Path(path)
    parent = _parent(final)
    check_output(final, ours)
    try:
        _make_parents(parent)
        remove_stale_temps(parent)
        tmp = parent / temp_name(final.name)
        os.mkdir(tmp, 0o777)
    except OSError as err:
        raise _output_error(final, err) from err
    try:
        yield tmp
        _fsync_tree(tmp)
        check_output(final, ours)
        _swap_directory(tmp, final)
    except OutputError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _output_error(final, err) from err
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
