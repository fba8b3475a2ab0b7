"""The files a run keeps beside its output: its lock, its temporary files and its own folders.

A run of ``usdskin track`` (or ``assemble``) on ``OUT`` writes, besides ``OUT`` itself:

- ``.OUT.lock``: the run's lock (:class:`OutputLock`), an advisory ``flock`` on the file,
  which names the process holding it; a second run on the same output is refused at once;
- ``.OUT.tmp-PID-HOST.EXT`` (:func:`temp_path`): the layer being exported, renamed onto
  ``OUT`` when complete; the same for each clip layer and manifest;
- ``.OUT.checkpoint/`` (:mod:`usdskin.runs.checkpoint`) and ``OUT.clips/`` with its staging
  folder ``.staging-PID-HOST/`` (:mod:`usdskin.usd.clips`).

A run never follows a symbolic link it did not make when it writes or deletes: a
checkpoint, clip or staging folder that is a link, not a folder, or owned by another user
is refused (:func:`check_own_folder`, an :class:`~usdskin.errors.OutputError`, exit 5), so
a link planted there cannot make a run write into or empty another folder. Temporary
files and staging folders carry the process id and host that made them; a run removes
those that a killed run of the same host left (:func:`remove_stale`) once that process is
gone. The host is in the name because a farm's clip folder is shared by tasks on many
machines, and a process id says nothing about another machine's processes.

Nothing here imports ``pxr``.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import shutil
import socket
import stat
from collections.abc import Iterator

from usdskin.errors import OutputError


def host_tag() -> str:
    """This machine's name as it goes into file names: letters, digits, ``_`` and ``-`` only."""
    return re.sub(r"[^A-Za-z0-9-]", "_", socket.gethostname() or "host")[:64] or "host"


def process_tag() -> str:
    """``PID-HOST`` of this process, as temporary names carry it."""
    return f"{os.getpid()}-{host_tag()}"


def temp_path(path: str) -> str:
    """The temporary file that is renamed onto ``path``: ``.NAME.tmp-PID-HOST.EXT`` beside it
    (the extension kept: USD picks the file format by it)."""
    folder, name = os.path.split(os.path.abspath(path))
    base, ext = os.path.splitext(name)
    return os.path.join(folder, f".{base}.tmp-{process_tag()}{ext}")


def staging_folder(folder: str) -> str:
    """The staging folder of this process inside the clip folder ``folder``."""
    return os.path.join(folder, f".staging-{process_tag()}")


_TEMP = re.compile(r"\.tmp-(\d+)-([A-Za-z0-9_-]+)(\.[A-Za-z0-9]+)?$")
_STAGING = re.compile(r"^\.staging-(\d+)-([A-Za-z0-9_-]+)$")


def process_gone(pid: int) -> bool:
    """Whether no process ``pid`` runs on this machine (this process counts as gone: what
    carries its own id before it made anything was left by an earlier process of that id)."""
    if pid == os.getpid():
        return True
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # alive, another user's
        return False
    return False


def _left_by_a_gone_process(match: re.Match | None) -> bool:
    return match is not None and match.group(2) == host_tag() and process_gone(int(match.group(1)))


def remove_stale(folder: str, stem: str | None = None) -> list[str]:
    """Remove the temporary files (``.STEM.tmp-PID-HOST…``; every stem when None) and
    staging folders in ``folder`` that a process of this host left and that is gone;
    returns their names. Links are removed as links, never followed."""
    removed: list[str] = []
    try:
        names = os.listdir(folder)
    except OSError:
        return removed
    for name in names:
        path = os.path.join(folder, name)
        temp = _TEMP.search(name) if name.startswith(".") else None
        if temp is not None and stem is not None and not name.startswith(f".{stem}.tmp-"):
            temp = None
        staged = _STAGING.match(name)
        if not (_left_by_a_gone_process(temp) or _left_by_a_gone_process(staged)):
            continue
        try:
            st = os.lstat(path)
            if stat.S_ISDIR(st.st_mode) and staged is not None:
                shutil.rmtree(path)
            else:
                os.unlink(path)
        except OSError:
            continue
        removed.append(name)
    return removed


def check_own_folder(path: str, what: str) -> bool:
    """Refuse ``path`` (``what``: 'checkpoint folder', 'clip folder', …) when it is a
    symbolic link, not a folder, or another user's; returns whether it exists."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return False
    except OSError as exc:
        raise OutputError(f"{what} {path} cannot be read: {exc.strerror or exc}") from None
    if stat.S_ISLNK(st.st_mode):
        raise OutputError(f"{what} {path} is a symbolic link (to {os.readlink(path)}); usdskin writes only "
                          "into a folder of its own: remove the link")
    if not stat.S_ISDIR(st.st_mode):
        raise OutputError(f"{what} {path} is not a folder; remove it or choose another output")
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        raise OutputError(f"{what} {path} belongs to another user (uid {st.st_uid}); usdskin writes only "
                          "into a folder of its own: remove it or choose another output")
    return True


def make_own_folder(path: str, what: str) -> bool:
    """Create ``path`` unless it is already a folder of this user's (:func:`check_own_folder`);
    returns whether it was created here."""
    if check_own_folder(path, what):
        return False
    try:
        os.mkdir(path)
    except FileExistsError:  # made between the check and here: check what it is
        check_own_folder(path, what)
        return False
    except OSError as exc:
        raise OutputError(f"cannot make {what} {path}: {exc.strerror or exc}") from None
    return True


def remove_if_empty(path: str) -> None:
    """Remove the folder ``path`` when it is empty (a folder a failed run made and left bare)."""
    with contextlib.suppress(OSError):
        os.rmdir(path)


_HELD = [0]


@contextlib.contextmanager
def uninterruptible() -> Iterator[None]:
    """The renames that put a run's files in place (the staged clips, then the output layer)
    run to their end: the command line's SIGINT/SIGTERM handler (:func:`usdskin.cli.interrupt`)
    sends an interrupt arriving meanwhile again once they are done, so an earlier output is
    never left pointing at a new run's clips."""
    _HELD[0] += 1
    try:
        yield
    finally:
        _HELD[0] -= 1


def uninterruptible_now() -> bool:
    """Whether :func:`uninterruptible` is in force."""
    return _HELD[0] > 0


#: Outputs this process has renamed into place (what an interrupt after them must not deny).
WRITTEN: list[str] = []


def lock_path(out: str) -> str:
    """``.NAME.lock`` beside the output ``out``."""
    folder, name = os.path.split(os.path.abspath(out))
    return os.path.join(folder, f".{name}.lock")


class OutputLock:
    """The lock one run holds on its output, from before it reads a checkpoint to after the
    output is in place: a second run on the same output is refused at once, with the first
    one's process named.

    An advisory ``flock`` on ``.NAME.lock`` beside the output, which holds ``PID HOST``. A
    killed run's lock is released by the kernel; its file is taken over by the next run. The
    file is removed on release while still locked, and a run that locked a file removed under
    it (between its ``open`` and its ``flock``) tries again, so two runs never both hold a lock.
    """

    def __init__(self, out: str) -> None:
        self.out = os.path.abspath(out)
        self.path = lock_path(out)
        self._fd: int | None = None

    def acquire(self) -> OutputLock:
        for _ in range(100):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
            except OSError as exc:
                if exc.errno == errno.ELOOP:
                    raise OutputError(f"lock file {self.path} is a symbolic link; remove it") from None
                raise OutputError(
                    f"cannot lock output {self.out}: {self.path}: {exc.strerror or exc}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                holder = _read_holder(fd)
                os.close(fd)
                if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise OutputError(
                        f"output {self.out} is being written by another usdskin run ({holder}); wait for "
                        "it to end or stop it, or choose another output") from None
                raise OutputError(f"cannot lock output {self.out}: {exc.strerror or exc}") from None
            try:
                same = os.fstat(fd).st_ino == os.lstat(self.path).st_ino
            except OSError:
                same = False
            if not same:  # released and removed by its holder while this run opened it: again
                os.close(fd)
                continue
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
            self._fd = fd
            return self
        raise OutputError(f"cannot lock output {self.out}: {self.path} keeps being replaced")

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        with contextlib.suppress(OSError):
            os.unlink(self.path)
        os.close(fd)

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    """'process PID on HOST' from a lock file's contents."""
    with contextlib.suppress(OSError, ValueError):
        pid, host = os.pread(fd, 300, 0).decode("utf-8", "replace").split()[:2]
        return f"process {int(pid)} on {host}"
    return "a process that has not said which yet"
