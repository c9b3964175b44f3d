"""A termination signal as a Python exit, so that a stopped run cleans up after itself.

``kill PID`` (SIGTERM) or a closed terminal (SIGHUP) ends a Python process at once by default:
``finally`` blocks do not run, so the env worker processes of a ``MultiSyncCollector`` are
left running (orphans that keep their memory and poll their pipes), and a grid runner's
training subprocess goes on without it. :func:`exit_on_termination` turns those signals into
``SystemExit(128 + signum)`` (143 for SIGTERM, the shell's convention) raised in the main
thread, so the collector is shut down, the logger closed and the run lock released on the
way out. What was saved stays: checkpoints are written atomically, so a run stopped this way
resumes from its last epoch with the same command.
"""
from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

logger = logging.getLogger(__name__)

#: the signals turned into an exit by default
TERMINATION_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


@contextmanager
def exit_on_termination(signals: Sequence[signal.Signals] = TERMINATION_SIGNALS) -> Iterator[None]:
    """Within the block, each of ``signals`` raises ``SystemExit(128 + signum)`` in the main thread.

    The first signal raises; the handlers are then put back to what they were, so a second
    signal while the clean-up runs acts as it would have without this block (SIGTERM ends the
    process at once). Outside the main thread (where Python cannot install handlers) the block
    does nothing. The previous handlers are restored when the block ends.

    Examples:
        >>> import os, signal
        >>> try:
        ...     with exit_on_termination():
        ...         os.kill(os.getpid(), signal.SIGTERM)
        ... except SystemExit as stop:
        ...     print(stop.code)
        143
        >>> signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
        True
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in signals}

    def restore() -> None:
        for s, handler in previous.items():
            signal.signal(s, handler)

    def handler(signum: int, frame) -> None:
        restore()
        name = signal.Signals(signum).name
        logger.warning("%s received: stopping (the last checkpoint is kept; resume with the same command)", name)
        raise SystemExit(128 + signum)

    for s in signals:
        signal.signal(s, handler)
    try:
        yield
    finally:
        restore()
