"""Writing service outputs into a folder opened once, without following links.

``ConfinedDir(roots, folder)`` opens ``folder`` (a real path inside the
roots) component by component from its root, each step with ``O_NOFOLLOW``,
creating missing folders with ``mkdir`` relative to the folder above. A
symlink swapped in anywhere on the way after the request was checked makes
the open fail (PERMISSION_DENIED), and once open, the folder is held by its
descriptor: moving it or putting a link in its place later cannot redirect a
write.

- ``write_bytes(name, data)`` writes a temporary file in the folder with
  ``os.open(..., O_CREAT | O_EXCL | O_NOFOLLOW, dir_fd=...)``, fsyncs it and
  renames it over ``name`` within the same folder descriptor.
- ``path(name)`` is a path through the held descriptor
  (``/proc/self/fd/N/name`` on Linux) for in-process writers that take a
  path: their temporary-file-and-rename lands in the opened folder.
- ``check_in_place()`` says whether the folder still sits at its path, so
  that a call can report a folder moved away during it.
"""

from __future__ import annotations

import errno
import json
import os
import re
import secrets
import stat
from pathlib import Path

from pointsss.atomic import TMP_PREFIX
from pointsss.errors import InputError, NotFoundError, OutputError, PermissionDeniedError

from .limits import Roots

_DIR_FLAGS = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_CLOEXEC", 0)
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_PROC_FD = Path("/proc/self/fd")


def _moved(what: str, real: Path) -> PermissionDeniedError:
    return PermissionDeniedError(f"{what} {real} (or a folder above it) was replaced by a link after the call "
                                 "was checked: it is not followed, and nothing was read or written there")


class ConfinedDir:
    """An output folder inside the roots, held open by a descriptor."""

    def __init__(self, roots: Roots, folder: Path, *, create: bool = True, what: str = "output folder") -> None:
        self.real = Path(folder)
        self.what = what
        if not roots.contains(self.real):
            raise roots.denied(str(self.real), what)
        root = roots.root_of(self.real)
        self.fd = os.open(root, _DIR_FLAGS)
        try:
            for part in self.real.relative_to(root).parts:
                self.fd = self._step(part, create)
        except BaseException:
            os.close(self.fd)
            raise
        self._stat = os.fstat(self.fd)

    def _step(self, part: str, create: bool) -> int:
        if create:
            try:
                os.mkdir(part, 0o777, dir_fd=self.fd)
            except FileExistsError:
                pass
            except OSError as err:
                raise OutputError(f"cannot create {self.what} {self.real}: {err.strerror}") from None
        try:
            child = os.open(part, _DIR_FLAGS | _NOFOLLOW | os.O_NONBLOCK, dir_fd=self.fd)
        except OSError as err:
            if err.errno in (errno.ELOOP, errno.ENOTDIR, errno.EMLINK):
                try:
                    link = stat.S_ISLNK(os.stat(part, dir_fd=self.fd, follow_symlinks=False).st_mode)
                except OSError:
                    link = True
                if link:
                    raise _moved(self.what, self.real) from None
                raise InputError(f"{self.what} {self.real} is not a folder") from None
            if err.errno == errno.ENOENT:
                raise NotFoundError(f"{self.what} {self.real} does not exist") from None
            raise OutputError(f"cannot open {self.what} {self.real}: {err.strerror}") from None
        os.close(self.fd)
        return child

    # -- writers
    def path(self, name: str) -> str:
        """A path to ``name`` in the held folder for writers that take a path."""
        if _PROC_FD.is_dir():
            return str(_PROC_FD / str(self.fd) / name)
        return str(self.real / name)  # no /proc: the folder's path, checked at open

    def here(self) -> str:
        """A path to the held folder itself (see ``path``)."""
        return str(_PROC_FD / str(self.fd)) if _PROC_FD.is_dir() else str(self.real)

    def unproc(self, text: str, *, in_json: bool = False) -> str:
        """``text`` with paths through the held descriptor written as the folder's real path
        (``in_json``: as a JSON document spells it)."""
        real = json.dumps(str(self.real))[1:-1] if in_json else str(self.real)
        return re.sub(re.escape(f"{_PROC_FD}/{self.fd}") + r"(?![0-9])", lambda m: real, text)

    def unproc_error(self, err: BaseException) -> BaseException:
        """``err`` with its message's paths through the descriptor rewritten (in place)."""
        if err.args and isinstance(err.args[0], str):
            err.args = (self.unproc(err.args[0]), *err.args[1:])
        return err

    def fix_json_file(self, name: str, others: "tuple[ConfinedDir, ...]" = ()) -> None:
        """Rewrite paths through this descriptor (and ``others``) in the JSON file ``name`` of the folder."""
        text = self.read_bytes(name).decode("utf-8")
        fixed = text
        for folder in (self, *others):
            fixed = folder.unproc(fixed, in_json=True)
        if fixed != text:
            self.write_bytes(name, fixed.encode("utf-8"))

    def write_bytes(self, name: str, data: bytes) -> Path:
        """Write ``data`` to ``name`` in the folder: temporary file, fsync, rename in the folder."""
        tmp = f"{TMP_PREFIX}{name}.{secrets.token_hex(6)}"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | getattr(os, "O_CLOEXEC", 0),
                         0o666, dir_fd=self.fd)  # the umask applies, as for every writer
        except OSError as err:
            raise OutputError(f"cannot write {self.real / name}: {err.strerror}") from None
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.rename(tmp, name, src_dir_fd=self.fd, dst_dir_fd=self.fd)
            os.fsync(self.fd)
        except OSError as err:
            try:
                os.unlink(tmp, dir_fd=self.fd)
            except OSError:
                pass
            raise OutputError(f"cannot write {self.real / name}: {err.strerror}") from None
        return self.real / name

    def read_bytes(self, name: str) -> bytes:
        """A regular file ``name`` of the folder, opened without following a link."""
        fd = os.open(name, os.O_RDONLY | _NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0), dir_fd=self.fd)
        with os.fdopen(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise OutputError(f"{self.real / name} is not a regular file")
            return fh.read()

    def child(self, name: str) -> "ConfinedDir":
        """The sub-folder ``name``, opened from this one without following a link."""
        sub = object.__new__(ConfinedDir)
        sub.real = self.real / name
        sub.what = self.what
        sub.fd = os.dup(self.fd)
        try:
            sub.fd = sub._step(name, create=False)
        except BaseException:
            os.close(sub.fd)
            raise
        sub._stat = os.fstat(sub.fd)
        return sub

    def check_in_place(self) -> None:
        """Raise OutputError when the folder no longer sits at its path (moved, or a link put there)."""
        try:
            now = os.stat(self.real, follow_symlinks=False)
        except OSError:
            now = None
        if now is None or not stat.S_ISDIR(now.st_mode) or (now.st_dev, now.st_ino) != (self._stat.st_dev,
                                                                                        self._stat.st_ino):
            raise OutputError(f"output folder {self.real} was moved or replaced during the call: what was "
                              "written went into the folder as it was when the call began, not to that path")

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> "ConfinedDir":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
