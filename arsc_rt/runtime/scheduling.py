"""Real-time scheduling settings, all optional: SCHED_FIFO per thread, mlockall, GIL switch interval, gc freeze.

Nothing here is required. Where a setting is not permitted (no CAP_SYS_NICE, no cgroup
RT budget, not Linux) the caller gets ``False`` and the reason, and the runtime logs one
``realtime_unavailable`` warning and carries on under the normal scheduler.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys

MCL_CURRENT = 1
MCL_FUTURE = 2


def set_fifo(priority: int) -> tuple[bool, str]:
    """Give the CALLING thread SCHED_FIFO at ``priority`` (Linux: pid 0 is the calling thread)."""
    if sys.platform != "linux":
        return False, "os.sched_setscheduler is not available on this platform"
    try:
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        prio = min(max(int(priority), lo), hi)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except PermissionError as err:
        return False, (
            f"SCHED_FIFO not permitted ({err.strerror}); needs RLIMIT_RTPRIO (LimitRTPRIO=) or "
            f"CAP_SYS_NICE, and an RT budget"
        )
    except OSError as err:
        return False, f"SCHED_FIFO failed ({err.strerror})"
    return True, f"SCHED_FIFO priority {prio}"


def set_normal() -> None:
    """Return the calling thread to SCHED_OTHER (used after tests and benchmarks)."""
    if sys.platform == "linux":
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


def mlockall() -> tuple[bool, str]:
    """Lock current and future pages in RAM."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False, "libc not found"
    libc = ctypes.CDLL(name, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return False, f"mlockall failed ({os.strerror(err)}); needs CAP_IPC_LOCK or LimitMEMLOCK"
    return True, "mlockall(MCL_CURRENT|MCL_FUTURE)"


def pin_cpu(cpu: int) -> tuple[bool, str]:
    if cpu < 0 or sys.platform != "linux":
        return False, "no pinning"
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as err:
        return False, f"sched_setaffinity failed ({err.strerror})"
    return True, f"pinned to CPU {cpu}"


def set_switch_interval(seconds: float) -> float:
    """Shorten the GIL hand-over period so a waking sampler thread gets the GIL quickly."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(seconds)
    return old


def freeze_heap() -> tuple[bool, str]:
    """Collect once, then move every object alive now to the collector's permanent generation.

    A full collection holds the GIL for as long as it walks the heap (10-15 ms for the daemon's
    set-up heap of about 50 000 objects on a small machine: four sample periods). After the
    freeze it walks only what was allocated since. :func:`thaw_heap` undoes it.
    """
    gc.collect()
    gc.freeze()
    return True, f"gc: {gc.get_freeze_count()} set-up objects frozen"


def thaw_heap() -> None:
    """Return the frozen objects to the oldest generation (at the end of a run)."""
    gc.unfreeze()
