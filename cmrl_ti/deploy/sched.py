"""Optional scheduling priority for the deployment nodes (a companion computer is never idle).

``nice``: a Unix nice value; raising it (positive) is always allowed, lowering it below 0 needs privilege.
``realtime``: a ``SCHED_FIFO`` priority (1-99) for the whole node process, Linux only, which needs root or
``CAP_SYS_NICE`` (or an ``rtprio`` limit in ``/etc/security/limits.conf``). Both refuse with one clear
``ValueError`` where the system does not permit them, instead of running silently at normal priority.
"""

from __future__ import annotations

import os


def apply_priority(nice: int | None = None, realtime: int | None = None) -> str:
    """Apply the requested priority to this process; returns what was applied, for the node's log."""
    applied = []
    if nice is not None:
        if not -20 <= nice <= 19:
            raise ValueError(f"--nice must be in [-20, 19], got {nice}")
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except PermissionError:
            raise ValueError(f"--nice {nice}: not permitted (a negative nice value needs root or CAP_SYS_NICE); "
                             "run without it or with a value >= 0") from None
        applied.append(f"nice {nice}")
    if realtime is not None:
        if not hasattr(os, "sched_setscheduler"):
            raise ValueError("--realtime: this system has no real-time scheduling (Linux only)")
        if not 1 <= realtime <= 99:
            raise ValueError(f"--realtime must be a SCHED_FIFO priority in [1, 99], got {realtime}")
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime))
        except PermissionError:
            raise ValueError(f"--realtime {realtime}: not permitted (needs root, CAP_SYS_NICE or an rtprio limit "
                             "in /etc/security/limits.conf); run without it") from None
        applied.append(f"SCHED_FIFO {realtime}")
    return ", ".join(applied) or "normal priority"
