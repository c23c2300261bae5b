"""Real-time set-up in one place: thread scheduling, the GIL switch interval, BLAS threads, locked memory.

Each step reports what it achieved instead of failing, so a daemon without the privilege still runs and
says so; `docs/servo.md` says why the servo loop's timing depends on each.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from dataclasses import dataclass

from threadpoolctl import threadpool_limits

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_NAME = 15


@dataclass(frozen=True)
class RealtimeStatus:
    """The scheduling the calling thread ended up with."""

    policy: str  # "SCHED_FIFO" or "SCHED_OTHER"
    priority: int
    detail: str = ""  # why real-time scheduling was not taken, when it was not

    @property
    def realtime(self) -> bool:
        return self.policy == "SCHED_FIFO"

    def describe(self) -> str:
        if self.realtime:
            return f"SCHED_FIFO priority {self.priority}"
        return f"SCHED_OTHER ({self.detail})" if self.detail else "SCHED_OTHER"


def make_current_thread_realtime(priority: int) -> RealtimeStatus:
    """SCHED_FIFO at `priority` for the calling thread only (priority 0: the default scheduler).

    Without the privilege (root, CAP_SYS_NICE or the unit's LimitRTPRIO) it stays SCHED_OTHER and says why.
    Threads it starts inherit its policy, so it should start none.
    """
    if priority <= 0:
        return RealtimeStatus("SCHED_OTHER", 0, "servo.realtime_priority is 0")
    if not hasattr(os, "sched_setscheduler"):
        return RealtimeStatus("SCHED_OTHER", 0, "no SCHED_FIFO on this platform")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return RealtimeStatus("SCHED_OTHER", 0, "SCHED_FIFO not permitted: run as root or grant LimitRTPRIO")
    except OSError as exc:
        return RealtimeStatus("SCHED_OTHER", 0, f"SCHED_FIFO refused: {exc.strerror or exc}")
    return RealtimeStatus("SCHED_FIFO", priority)


def make_current_process_ordinary() -> None:
    """Back to SCHED_OTHER at the default nice value, for a process spawned from a real-time thread.

    A child inherits its parent's SCHED_FIFO, and a planner at real-time priority would take a core from the
    threads it serves for as long as it computes; a higher nice value would lose the cores to every process.
    """
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def name_current_thread(name: str) -> None:
    """The kernel's name of the calling thread (15 bytes at most), so `ps -L` and `top -H` show it."""
    libc_name = ctypes.util.find_library("c")
    if libc_name is not None and sys.platform == "linux":
        ctypes.CDLL(libc_name).prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)


def configure_interpreter(switch_interval_s: float) -> None:
    """Process-wide settings the servo thread relies on: a short GIL switch interval and one BLAS thread."""
    sys.setswitchinterval(switch_interval_s)
    os.environ["OPENBLAS_NUM_THREADS"] = "1"  # child processes; this process is limited just below
    threadpool_limits(limits=1)


def lock_memory() -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE) so the servo thread never waits on a page fault; "" or why not.

    Only under an unlimited LimitMEMLOCK (or as root): with MCL_FUTURE, allocations past a finite limit fail.
    """
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != resource.RLIM_INFINITY and os.geteuid() != 0:
        return f"memory not locked: LimitMEMLOCK is {soft} bytes, not infinity"
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return "memory not locked: no C library found"
    libc = ctypes.CDLL(libc_name, use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        return f"memory not locked: mlockall: {os.strerror(ctypes.get_errno())}"
    return ""


def set_process_threads(
    policy_from: int, policy_to: int, priority: int, *, only_priority: int | None = None
) -> tuple[int, str]:
    """Every thread of this process scheduled `policy_from` (at `only_priority`, if given) to `policy_to` at
    `priority`; returns how many changed and why none did ("" when they did: no priority, or no permission)."""
    if policy_to == os.SCHED_FIFO and priority <= 0:
        return 0, "servo.realtime_priority is 0"
    changed = 0
    for name in os.listdir("/proc/self/task"):
        tid = int(name)
        try:
            if os.sched_getscheduler(tid) != policy_from:
                continue
            if only_priority is not None and os.sched_getparam(tid).sched_priority != only_priority:
                continue
            os.sched_setscheduler(tid, policy_to, os.sched_param(priority))
            changed += 1
        except PermissionError:
            return 0, "SCHED_FIFO not permitted"
        except ProcessLookupError:
            continue  # the thread ended meanwhile
    return changed, ""
