"""Real-time settings of the control process: affinity and nice for the process, SCHED_FIFO per thread."""

from __future__ import annotations

import os
from pathlib import Path

AUTOGROUP_ENABLED = Path("/proc/sys/kernel/sched_autogroup_enabled")
OWN_AUTOGROUP = Path("/proc/self/autogroup")


def thread_fifo(priority: int | None) -> str | None:
    """SCHED_FIFO for the calling thread only (Linux schedules threads): the loop and its watchdog, never the
    publisher, whose puts need Zenoh's own threads to run (a FIFO publisher starved them: queue full, drops) and
    the simulated device's process (a FIFO loop busy with a backlog starved it: its writes to the pty blocked).
    A note when not permitted, else None."""
    if priority is None:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as e:
        return f"--fifo {priority}: not permitted ({e}; needs CAP_SYS_NICE or rtprio in limits.conf)"
    return None


def realtime_setup(cpu: int | None, nice: int | None) -> list[str]:
    """Optional affinity / nice for the whole process; a note for each one not permitted (SCHED_FIFO:
    ``thread_fifo``, per thread)."""
    notes = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, ValueError) as e:
            notes.append(f"--cpu {cpu}: not permitted ({e})")
    if nice is not None:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except OSError as e:
            notes.append(f"--nice {nice}: not permitted ({e})")
        else:
            notes += autogroup_nice(nice)
    return notes


def autogroup_nice(nice: int) -> list[str]:
    """With the kernel's autogroup on (most distributions), nice ranks a process only within its login
    session's group, and groups share the CPUs equally: a loop at nice -10 got 0.3 of a core beside other
    terminals' work at nice 15, and its 1 kHz samples overflowed the port. So the session's group gets the nice
    too (every process of this session: the simulated device and viz as well). A note when refused."""
    try:
        if AUTOGROUP_ENABLED.read_text().strip() != "1":
            return []
    except OSError:  # not Linux, or a kernel without autogroup
        return []
    try:
        OWN_AUTOGROUP.write_text(f"{nice}\n")
    except OSError as e:
        return [f"--nice {nice}: this process only; the kernel's autogroup is on and its group's nice was refused "
                f"({e}), so other login sessions still share the CPUs equally with this one"]
    return []
