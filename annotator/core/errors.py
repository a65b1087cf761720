"""The one error type for user mistakes (the CLI prints it as one line, no traceback), and the
checks that turn a path which is not a readable regular file into such an error."""

from __future__ import annotations

import errno as _errno
import fcntl
import os
import stat
from pathlib import Path
from typing import BinaryIO


class AnnotatorError(Exception):
    """A problem with the user's input (a file, a flag, a model), worded for the user.

    The CLI prints ``annotator: error: <message>`` and exits with code 2.
    """


class FileAccessError(AnnotatorError, OSError):
    """A file that cannot be read or written: an ``AnnotatorError`` that is also an ``OSError``.

    ``errno`` is kept, so code that handles ``OSError`` (a full disk, a read-only folder) still can.
    """

    def __init__(self, path: str | Path, problem: str, errno: int | None = None) -> None:
        OSError.__init__(self, errno, problem)
        self.path = Path(path)
        self.problem = problem

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"

    def __reduce__(self):  # picklable across process pools
        return (type(self), (self.path, self.problem, self.errno))


def file_error(path: str | Path, problem: str) -> AnnotatorError:
    """An error that names the file first: ``<path>: <problem>``."""
    return AnnotatorError(f"{path}: {problem}")


class SaveError(AnnotatorError):
    """Labels could not be written (disk full, read-only folder, ...); the edit is kept in memory."""


_KINDS = ((stat.S_ISDIR, "is a folder"), (stat.S_ISFIFO, "is a named pipe (FIFO)"),
          (stat.S_ISCHR, "is a character device"), (stat.S_ISBLK, "is a block device"),
          (stat.S_ISSOCK, "is a socket"))


def os_problem(exc: OSError, what: str) -> str:
    """A short phrase for an ``OSError`` met while reading or writing a ``what`` (no errno noise)."""
    if exc.errno == _errno.ELOOP:
        return "is a symlink loop"
    if exc.errno in (_errno.EACCES, _errno.EPERM):
        return f"permission denied: cannot open the {what}"
    if exc.errno == _errno.EISDIR:
        return f"is a folder, not {_a(what)}"
    if exc.errno == _errno.ENOTDIR:
        return "a part of the path is a file, not a folder"
    if exc.errno == _errno.ENXIO:
        return f"is a socket or a device, not a regular file (expected {_a(what)})"
    return f"cannot access the {what}: {exc.strerror or exc}"


def _a(what: str) -> str:
    return f"{'an' if what[:1].lower() in 'aeiou' else 'a'} {what}"


def open_regular_file(path: str | Path, what: str = "file", *, hint: str = "") -> BinaryIO:
    """Open ``path`` for binary reading, refusing folders, FIFOs, devices, sockets and broken or looping symlinks.

    The path is checked with ``stat`` before it is opened (a device or FIFO is never opened), then
    opened non-blocking (a FIFO swapped in meanwhile cannot hang it) and checked again with
    ``fstat`` on the open descriptor. Every refusal is a one-line ``FileAccessError`` naming the
    file; ``hint`` is appended to the folder message.
    """
    path = Path(path)
    try:
        _refuse_non_regular(path, os.stat(path).st_mode, what, hint)  # before open: opening a device can act
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError as exc:
        if os.path.lexists(path):
            raise FileAccessError(path, f"is a broken symlink (its target {os.path.realpath(path)} does not exist)",
                                  exc.errno) from None
        raise FileAccessError(path, f"no such file (the {what} is missing)", exc.errno) from None
    except OSError as exc:
        if isinstance(exc, FileAccessError):
            raise
        raise FileAccessError(path, os_problem(exc, what), exc.errno) from None
    try:
        _refuse_non_regular(path, os.fstat(fd).st_mode, what, hint)  # the file opened is the file checked
        flags = fcntl.fcntl(fd, fcntl.F_GETFL)
        fcntl.fcntl(fd, fcntl.F_SETFL, flags & ~os.O_NONBLOCK)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def _refuse_non_regular(path: Path, mode: int, what: str, hint: str) -> None:
    if not stat.S_ISREG(mode):
        kind = next((text for test, text in _KINDS if test(mode)), "is not a regular file")
        extra = f": {hint}" if hint and stat.S_ISDIR(mode) else ""
        raise FileAccessError(path, f"{kind}, not a regular file (expected {_a(what)}){extra}")


def check_regular_file(path: str | Path, what: str = "file", *, hint: str = "") -> Path:
    """Raise a one-line ``FileAccessError`` unless ``path`` is a regular file this process can read."""
    with open_regular_file(path, what, hint=hint):
        pass
    return Path(path)


def read_regular_bytes(path: str | Path, what: str = "file", *, max_bytes: int | None = None) -> bytes:
    """The bytes of a regular file (see ``open_regular_file``), refusing files over ``max_bytes``."""
    with open_regular_file(path, what) as f:
        size = os.fstat(f.fileno()).st_size
        if max_bytes is not None and size > max_bytes:
            raise FileAccessError(path, f"is {size:,} B, more than the {max_bytes:,} B {_a(what)} may have")
        try:
            return f.read()
        except OSError as exc:
            raise FileAccessError(path, os_problem(exc, what), exc.errno) from None


# Profiles, ontologies, poses and calib files are small text files; a larger one is a mistake.
TEXT_FILE_LIMIT = 64 * 1024 * 1024


def read_regular_text(path: str | Path, what: str = "file", *, max_bytes: int | None = TEXT_FILE_LIMIT) -> str:
    """The UTF-8 text of a regular file (see ``open_regular_file``); undecodable bytes are an error."""
    data = read_regular_bytes(path, what, max_bytes=max_bytes)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileAccessError(path, f"is not UTF-8 text (byte {exc.start} cannot be decoded): not {_a(what)}") from None
