"""Lower this process's CPU priority so that it really yields to other work on the machine.

``nice -n 19 CMD`` is not enough on Linux kernels with scheduler autogroups
(``/proc/sys/kernel/sched_autogroup_enabled`` = 1, the default on many distributions): the
scheduler first shares the CPU equally between *sessions* (autogroups) and applies a
process's nice value only against the processes of its own session. A run started with
``setsid nohup nice -n 19 ...`` beside a training run in another session therefore gets
half of the cores, as much as if it had not been niced. Measured on the 2-core machine of
18 Dec 2026 (docs/lab-notes.md §13): a ``preset=fast`` run at ``nice 19`` in its own session
took 81 % of a core against the paper-scale run's 106 %; after ``echo 19 >
/proc/PID/autogroup`` it took 5-7 % and the paper-scale run 165-193 %.

:func:`lower_priority` sets both: the process's nice value (inherited by its children) and,
where the kernel has autogroups, its session's autogroup nice (shared by every process of
the session, so also by the runs a grid starts and their env workers).
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

logger = logging.getLogger(__name__)

#: the kernel's per-session scheduling group of this process (absent without CONFIG_SCHED_AUTOGROUP)
AUTOGROUP = Path("/proc/self/autogroup")
#: 1 when the kernel shares the CPU between sessions first
AUTOGROUP_ENABLED = Path("/proc/sys/kernel/sched_autogroup_enabled")


def autogroup_path(pid: int = 0) -> Path:
    """``/proc/<pid>/autogroup`` (``/proc/self/autogroup`` for pid 0)."""
    return AUTOGROUP if pid == 0 else Path(f"/proc/{pid}/autogroup")


def autogroup_nice(pid: int = 0) -> int | None:
    """The nice value of the autogroup of process ``pid`` (this one for 0), or None without one.

    ``/proc/PID/autogroup`` reads like ``/autogroup-49 nice 0``.
    """
    try:
        text = autogroup_path(pid).read_text().split()
    except OSError:
        return None
    try:
        return int(text[text.index("nice") + 1])
    except (ValueError, IndexError):
        return None


def valid_nice(nice: object) -> bool:
    """Whether ``nice`` is a nice value this module sets: an int from 0 to 19 (not a bool)."""
    return isinstance(nice, int) and not isinstance(nice, bool) and 0 <= nice <= 19


def lower_priority(nice: int, *, pid: int = 0, field: str = "nice") -> dict[str, int | None]:
    """Run process ``pid`` (this one for 0) at ``nice``, also against the processes of other sessions.

    Raises the process's nice value to ``nice`` (the processes it starts afterwards inherit
    it); a lower value than the current one would need privileges, so the current one is
    kept, with a warning. Where the kernel groups processes by session, the nice value of the
    process's autogroup is raised to the same value. That group is the whole *session*: for
    this process started from a terminal it includes the terminal's shell, which is why
    ``recipes/run_grid.py --nice`` starts every run in a session of its own (Popen's
    ``start_new_session``) and lowers that run's priority with ``pid=run.pid``. Returns what is
    in force afterwards: ``{"nice": ..., "autogroup_nice": ... or None}``.

    Args:
        nice: 0 (normal) to 19 (only idle CPU).
        pid: the process; 0 is this one.
        field: the option's name in error messages (``--nice`` for the grid runner).

    Examples:
        >>> import subprocess, sys
        >>> code = ("from torchrl_hcg.utils.priority import lower_priority; import os; "
        ...         "print(lower_priority(19)['nice'], os.getpriority(os.PRIO_PROCESS, 0))")
        >>> subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
        ...                start_new_session=True).stdout.split()  # its own session: ours keeps its priority
        ['19', '19']
        >>> lower_priority(20)
        Traceback (most recent call last):
        ...
        ValueError: nice: 20 is not allowed; use an integer from 0 (normal priority) to 19 (idle CPU only)
    """
    if not valid_nice(nice):
        raise ValueError(f"{field}: {nice!r} is not allowed; use an integer from 0 (normal priority) to 19 "
                         "(idle CPU only)")
    current = os.getpriority(os.PRIO_PROCESS, pid)
    if nice > current:
        os.setpriority(os.PRIO_PROCESS, pid, nice)
    elif nice < current:
        logger.warning("%s %d: process %s already runs at nice %d; kept (raising priority needs privileges)",
                       field, nice, pid or os.getpid(), current)
    result: dict[str, int | None] = {"nice": os.getpriority(os.PRIO_PROCESS, pid), "autogroup_nice": None}
    group = autogroup_nice(pid)
    if group is not None:
        if result["nice"] > group:
            try:
                autogroup_path(pid).write_text(f"{result['nice']}\n")
            except OSError as err:  # a kernel that refuses it: the nice value still holds within the session
                logger.warning("%s: could not set the autogroup nice of process %s to %d (%s); other sessions "
                               "still get an equal share of the CPU", field, pid or os.getpid(), result["nice"], err)
        result["autogroup_nice"] = autogroup_nice(pid)
        enabled = AUTOGROUP_ENABLED.read_text().strip() if AUTOGROUP_ENABLED.exists() else "?"
        logger.info("process %s: nice %d, session autogroup nice %s (autogroups enabled: %s)", pid or os.getpid(),
                    result["nice"], result["autogroup_nice"], enabled)
    else:
        logger.info("process %s: nice %d (no scheduler autogroups here)", pid or os.getpid(), result["nice"])
    return result
