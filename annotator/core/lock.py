"""One writer per labels folder: the lock that ``serve``, ``autolabel``, ``export`` and ``train`` hold.

Two processes writing one label file erase each other's work without a sign (each rewrites
the whole file from its own memory). So a command that writes takes, for as long as it runs,
a lock file in every folder it writes labels to (``.annotator.lock``; beside a single file
such as a checkpoint, ``.NAME.lock``)::

    with writer_lock(folders, "serve", hint="or add --read-only to look without editing"):
        ...   # a second writer is refused in one line that names this holder

The lock is an ``flock`` on that file: the kernel drops it when its process ends, however it
ends, so a killed holder never blocks the next start. The file names its holder (command,
user, host, pid, start time) for the refusal message, and the holder touches it every
``HEARTBEAT_S``. A free flock whose file names a live ``annotator`` process of this host (a
writer that bypassed flock), or a host elsewhere whose heartbeat is younger than ``STALE_S``
(flock need not reach across a network file system), still counts as held; anything else is a
stale lock, taken over with a note. A lock file is only removed by the process holding it.
"""

from __future__ import annotations

import errno
import fcntl
import getpass
import json
import os
import socket
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterable, Optional

from .errors import AnnotatorError

LOCK_NAME = ".annotator.lock"
HEARTBEAT_S = 30.0  # how often a holder touches its lock files
STALE_S = 120.0  # a lock of another host untouched this long is stale


@dataclass(frozen=True)
class Holder:
    """Who holds a lock: written into the lock file as JSON."""

    command: str
    user: str
    host: str
    pid: int
    started: float

    @classmethod
    def me(cls, command: str) -> "Holder":
        try:
            user = getpass.getuser()
        except (KeyError, OSError):  # no passwd entry (a container's uid)
            user = str(os.getuid())
        return cls(command, user, socket.gethostname(), os.getpid(), time.time())

    def describe(self) -> str:
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.started))
        return f"'annotator {self.command}' (pid {self.pid}, user {self.user}, host {self.host}, since {since})"


class LockHeld(AnnotatorError):
    """Another process writes there (the message names it)."""


def folder_lock(folder: str | Path) -> Path:
    """The lock file of a folder of labels."""
    return Path(folder) / LOCK_NAME


def file_lock(path: str | Path) -> Path:
    """The lock file of one output file (a checkpoint): hidden beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.lock")


def _read_holder(fd: int) -> Optional[Holder]:
    try:
        data = os.pread(fd, 4096, 0)
        fields = json.loads(data.decode("utf-8"))
        return Holder(str(fields["command"]), str(fields["user"]), str(fields["host"]), int(fields["pid"]),
                      float(fields["started"]))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):  # empty, torn or foreign: no holder named
        return None


def _annotator_alive(pid: int) -> bool:
    """Whether ``pid`` runs on this host and is an annotator process (not a recycled pid)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True  # no /proc: alive is all we know
    return b"annotator" in cmdline


def _still_held(previous: Optional[Holder], mtime: float, me: Holder) -> bool:
    """A lock whose flock was free: held all the same (see the module docstring)?"""
    if previous is None or previous.pid == me.pid and previous.host == me.host:
        return False
    if previous.host == me.host:
        return _annotator_alive(previous.pid)
    return time.time() - mtime < STALE_S


class WriterLock:
    """The locks of several paths, taken together (sorted, all or none); a context manager.

    Args:
        paths: lock files (``folder_lock`` / ``file_lock``); their folders are made when missing
            (and removed again on release when they are still empty).
        command: the sub-command, named to a refused second writer.
        hint: what a refused user can do instead, appended to the refusal.
        log: where notes go (a stale lock taken over); default stderr.
    """

    def __init__(self, paths: Iterable[str | Path], command: str, *, hint: str = "",
                 log: Callable[[str], None] = lambda line: print(line, file=sys.stderr, flush=True)) -> None:
        self.paths = sorted({Path(p).absolute() for p in paths})
        self.me = Holder.me(command)
        self.hint = hint
        self.log = log
        self._held: list[tuple[Path, int]] = []
        self._made: list[Path] = []
        self._stop = threading.Event()
        self._beat: Optional[threading.Thread] = None

    def __enter__(self) -> "WriterLock":
        try:
            for path in self.paths:
                self._held.append((path, self._take(path)))
        except BaseException:
            self.release()
            raise
        if self._held:
            self._beat = threading.Thread(target=self._heartbeat, name="writer-lock", daemon=True)
            self._beat.start()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def _take(self, path: Path) -> int:
        self._make_folder(path.parent)
        while True:
            try:
                # read-only: a file held open for writing would stop the disk from being remounted read-only
                fd = os.open(path, os.O_RDONLY | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
            except OSError as exc:
                raise AnnotatorError(f"{path.parent}: cannot take the writer lock there "
                                     f"({exc.strerror or exc}); give a writable folder") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                holder = _read_holder(fd)
                os.close(fd)
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise AnnotatorError(f"{path}: cannot lock ({exc.strerror or exc})") from None
                self._refuse(path, holder)
            # the holder before us may have removed the file between our open and our flock: try again
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(path))
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            previous, mtime = _read_holder(fd), os.fstat(fd).st_mtime
            if _still_held(previous, mtime, self.me):
                os.close(fd)
                self._refuse(path, previous)
            if previous is not None and (previous.pid, previous.host) != (self.me.pid, self.me.host):
                self.log(f"annotator: note: {path.parent}: took over a stale writer lock of {previous.describe()}, "
                         "which no longer runs")
            try:
                self._write_holder(path)
            except OSError as exc:
                os.close(fd)
                raise AnnotatorError(f"{path.parent}: cannot take the writer lock there "
                                     f"({exc.strerror or exc}); give a writable folder") from None
            return fd

    def _write_holder(self, path: Path) -> None:
        """Name this process in the lock file (through its own descriptor: closing it keeps the flock)."""
        fd = os.open(path, os.O_WRONLY | getattr(os, "O_CLOEXEC", 0))
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(asdict(self.me)).encode("utf-8"), 0)
            os.fsync(fd)
        finally:
            os.close(fd)

    def _refuse(self, path: Path, holder: Optional[Holder]) -> None:
        who = holder.describe() if holder is not None else "another process"
        hint = f", {self.hint}" if self.hint else ""
        raise LockHeld(f"{path.parent}: being written by {who}; one writer at a time: stop it first{hint}")

    def _make_folder(self, folder: Path) -> None:
        missing = []
        for p in [folder, *folder.parents]:
            if os.path.lexists(p):
                break
            missing.append(p)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise AnnotatorError(f"{folder}: cannot make the folder ({exc.strerror or exc})") from None
        self._made += missing  # deepest first

    def _heartbeat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            for _, fd in list(self._held):
                try:
                    os.utime(fd)
                except OSError:
                    pass

    def release(self) -> None:
        """Remove the lock files and drop the locks (idempotent)."""
        self._stop.set()
        for path, fd in reversed(self._held):
            try:
                if os.path.samestat(os.fstat(fd), os.stat(path)):
                    os.unlink(path)  # while still holding it: a waiter re-checks the inode (``_take``)
            except OSError:
                pass
            os.close(fd)
        self._held = []
        for folder in self._made:
            try:
                folder.rmdir()  # only when still empty: nothing was written there
            except OSError:
                pass
        self._made = []


def writer_lock(paths: Iterable[str | Path], command: str, *, hint: str = "") -> WriterLock:
    """The writer lock of ``paths`` (see ``WriterLock``); use it as ``with writer_lock(...):``."""
    return WriterLock(paths, command, hint=hint)
