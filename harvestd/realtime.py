"""Real-time set-up in one place: scheduler policy of the servo thread, the GIL switch interval, BLAS threads.

The servo loop's timing depends on three process-wide facts (NOTES, "Timing a 125 Hz loop in Python"):
another thread may hold the GIL for the whole switch interval (5 ms by default, 0.5 ms here); a
SCHED_FIFO thread wakes on time while ordinary threads compete for the cores; numpy's BLAS threads
would otherwise take both cores. Each step reports what it achieved instead of failing, so a daemon
without the privilege still runs, and says so.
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
    """SCHED_FIFO at `priority` for the calling thread only (Linux applies `pid 0` to the calling thread).

    Priority 0 leaves the default scheduler. Without the privilege (root, CAP_SYS_NICE or RLIMIT_RTPRIO,
    which the systemd unit grants with LimitRTPRIO) the thread stays SCHED_OTHER and the reason is returned.
    Threads this thread starts inherit its policy, so it should start none.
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

    A child inherits its parent thread's SCHED_FIFO: a planner or a scene builder at real-time priority
    would take a core from the threads it was meant to serve for as long as it computes (a greenhouse
    builder at the simulator's priority stalled the controller's replies past the servo loop's bound).
    A higher nice value would only make it lose the cores to every other process on the machine.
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
    """mlockall(MCL_CURRENT | MCL_FUTURE) so the servo thread never waits on a page fault.

    Only when the memory-lock limit is unlimited (the systemd unit sets LimitMEMLOCK=infinity) or the
    process may exceed it, since with MCL_FUTURE every allocation beyond a finite limit would fail.
    Returns "" on success, else why memory stays unlocked.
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
    `priority`; threads started later inherit the policy of the thread that starts them. Returns how many
    changed, and why none did ("" when they did): no real-time priority configured, or no permission (root,
    CAP_SYS_NICE or systemd's LimitRTPRIO is needed)."""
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
