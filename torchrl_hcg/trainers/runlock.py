"""One process per run folder: an exclusive lock held for the life of a run."""
from __future__ import annotations

import json
import logging
import os
import socket
import sys
import time
from pathlib import Path
from types import TracebackType

logger = logging.getLogger(__name__)

LOCK_FILE = "run.lock"

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: the filelock library's msvcrt lock
    fcntl = None


class RunLockedError(RuntimeError):
    """The run folder is locked by another process (named in the message)."""


class RunLock:
    """An exclusive, non-blocking lock on ``run_dir/run.lock`` (``fcntl.flock``).

    The holder writes its pid, host, start time and command line into the file, and a
    second process that tries the lock fails at once with a message naming them. The
    operating system releases the lock when the holder exits, killed or not, so a stale
    file never blocks a later run. On filesystems where ``flock`` works across machines
    (local disks, NFSv4) this covers processes on other hosts too.

    Args:
        run_dir: the run folder (created if missing).

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> with RunLock(d):
        ...     try:
        ...         RunLock(d).acquire()
        ...     except RunLockedError as err:
        ...         print("in use by pid" in str(err))
        True
        >>> with RunLock(d) as lock:  # released: free again
        ...     lock.locked
        True
    """

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_FILE
        self._fd: int | None = None
        self._filelock = None

    @property
    def locked(self) -> bool:
        return self._fd is not None or self._filelock is not None

    def holder(self) -> dict:
        """What the holder wrote into the lock file (empty if unreadable)."""
        try:
            return json.loads(self.path.read_text() or "{}")
        except (OSError, ValueError):
            return {}

    def _refuse(self) -> RunLockedError:
        h = self.holder()
        who = f"pid {h.get('pid', '?')} on host {h.get('host', '?')}"
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(h["started"])) if "started" in h else "?"
        return RunLockedError(
            f"Run folder {self.run_dir} is in use by {who} (since {since}, command: {h.get('argv', '?')}). "
            "Only one process may write a run folder; wait for it to finish, stop it, or choose another "
            "logger.run_dir."
        )

    def acquire(self) -> RunLock:
        """Takes the lock or raises :class:`RunLockedError` at once."""
        if self.locked:
            return self
        self.run_dir.mkdir(parents=True, exist_ok=True)
        info = json.dumps({
            "pid": os.getpid(), "host": socket.gethostname(), "started": time.time(), "argv": " ".join(sys.argv),
        })
        if fcntl is None:  # pragma: no cover
            from filelock import FileLock, Timeout

            lock = FileLock(str(self.path) + ".flock")
            try:
                lock.acquire(timeout=0)
            except Timeout:
                raise self._refuse() from None
            self._filelock = lock
            self.path.write_text(info)
            return self
        # no O_TRUNC: a process that fails to get the lock must not erase the holder's note
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise self._refuse() from None
        os.ftruncate(fd, 0)
        os.write(fd, info.encode())
        os.fsync(fd)
        self._fd = fd
        logger.debug("locked %s", self.path)
        return self

    def release(self) -> None:
        """Releases the lock (the file stays, emptied: removing it would race a new holder)."""
        if self._fd is not None:
            try:
                os.ftruncate(self._fd, 0)
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None
        if self._filelock is not None:  # pragma: no cover
            self._filelock.release()
            self._filelock = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()
