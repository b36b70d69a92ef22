"""Files written so that a kill leaves either the old file or the new one, and the folder locks.

Everything ampc writes -- data set chunks and manifests, run folders, policies, reports, exports --
goes through :func:`atomic_write_bytes` (a temporary file in the same folder, fsync, rename), with
the mode the process's umask gives.  A folder with one writer at a time (a data set, a run) holds
``.lock``, taken with :func:`acquire_lock` (an advisory ``fcntl.flock``; the kernel releases it when
the holder dies, so a stale lock of a killed process is simply taken over).
"""

from __future__ import annotations

import errno
import fcntl
import os
import tempfile
import threading
from pathlib import Path

from ampc.errors import AmpcError, DataError


_UMASK_GUARD = threading.Lock()


def file_mode() -> int:
    """The mode a new file gets under the process's umask (``0o666 & ~umask``)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_GUARD:
        mask = os.umask(0o22)
        os.umask(mask)
    return 0o666 & ~mask


def write_error(path: Path, exc: OSError) -> DataError:
    """A one-line :class:`DataError` for a failed write of ``path``, saying what to do."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        hint = "free some disk space and rerun the same command (finished work is kept)"
    elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        hint = "the folder is not writable: make it writable or choose another --out"
    elif exc.errno in (errno.ENOTDIR, errno.EEXIST):
        hint = "a part of the path is a file, not a folder: choose another --out"
    elif exc.errno == errno.EISDIR:
        hint = "it is a folder: choose a file name"
    else:
        hint = "choose another --out"
    return DataError(f"cannot write {path}: {reason}; {hint}")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename.

    The file gets the umask's mode (as any other new file), not the temporary file's 0600.  A
    failure to write (no such folder possible, not writable, disk full) raises a one-line
    :class:`DataError` and leaves no temporary file behind.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise write_error(path, exc) from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise write_error(path, exc) from None
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


_LOCKS: dict[str, list[int]] = {}  # real path -> [fd, holders, pid]
_LOCKS_GUARD = threading.Lock()
LOCK_FILE = ".lock"


def lock_holder(path: Path) -> int | None:
    """The PID recorded in ``path/.lock`` by its last holder, or ``None``."""
    try:
        return int((Path(path) / LOCK_FILE).read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def is_locked(path: Path) -> bool:
    """Whether another process holds ``path/.lock`` now (nothing is taken)."""
    lock = Path(path) / LOCK_FILE
    if not lock.is_file() or os.path.realpath(path) in _LOCKS:
        return False
    try:
        fd = os.open(lock, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def acquire_lock(path: Path, what: str = "a data set", on_stale=None) -> str:
    """Take ``path/.lock`` (exclusive, not waiting) and record this process's PID in it; several
    holders in one process share it.  The key to give :func:`release_lock`.

    :param what: what the folder holds, for the messages ("a data set", "a run").
    :param on_stale: called with the PID of a dead process whose lock record was found (the kernel
        released its lock when it died): the lock is taken over, and the caller may say so.
    :raises DataError: one line: the folder is not writable, or another live process holds the
        lock (naming its PID).
    """
    path = Path(path)
    key = os.path.realpath(path)
    with _LOCKS_GUARD:
        held = _LOCKS.get(key)
        if held is not None and held[2] == os.getpid():
            held[1] += 1
            return key
        lock = path / LOCK_FILE
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, file_mode())
        except OSError as exc:
            raise DataError(f"cannot write to {path} ({exc.strerror or exc}): writing or resuming {what} "
                            "needs a writable folder; make it writable, or choose another --out") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                holder = lock_holder(path)
                by = f"ampc process {holder}" if holder else "another ampc process"
                raise DataError(f"{path} is being written by {by} (it holds {lock}); wait for it to finish, "
                                "or choose another --out") from None
            raise DataError(f"cannot lock {lock} ({exc.strerror or exc}); choose another --out") from None
        previous = lock_holder(path)
        if previous is not None and previous != os.getpid() and on_stale is not None:
            on_stale(previous)
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError:
            pass  # the record is for messages only; the flock is the lock
        _LOCKS[key] = [fd, 1, os.getpid()]
        return key


def release_lock(key: str, *, every_holder: bool = False) -> None:
    """Give back a lock taken with :func:`acquire_lock` (the last holder in the process unlocks;
    ``every_holder``: unlock now, e.g. before the folder is removed)."""
    with _LOCKS_GUARD:
        held = _LOCKS.get(key)
        if held is None or held[2] != os.getpid():
            return
        held[1] = 0 if every_holder else held[1] - 1
        if held[1] <= 0:
            del _LOCKS[key]
            try:
                os.ftruncate(held[0], 0)
            except OSError:
                pass
            try:
                fcntl.flock(held[0], fcntl.LOCK_UN)
            finally:
                os.close(held[0])


def probe_writable(path: Path, what: str = "a data set") -> None:
    """Raise a one-line :class:`DataError` unless a file can be created in the folder ``path``."""
    probe = path / ".write-test"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise DataError(f"cannot write to {path} ({exc.strerror or exc}): writing or resuming {what} "
                        "needs a writable folder; make it writable, or choose another --out") from None


def read_toml(path: Path, what: str = "config file") -> dict:
    """The TOML table of the file ``path``, or :class:`AmpcError` in one line: it does not exist,
    it is not a file, it cannot be read, or it is not valid TOML."""
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise AmpcError(f"{what} {path} does not exist" if not path.exists()
                        else f"{what} {path} is not a file: give a TOML file")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise AmpcError(f"{path} is not valid TOML: {exc}") from None
    except OSError as exc:
        raise AmpcError(f"cannot read {path} ({exc.strerror or exc}); check its permissions") from None
