"""The composed loop's own watchdog thread, and the reading of whether a thread waits for a CPU (``ThreadSched``).

A stop independent of the loop thread: when the loop completes no cycle for its deadline of awake time, the
watchdog writes a STOP frame to the port itself and publishes ``loop_deadline_missed``; the loop latches the
``loop_deadline`` fault when it runs again (nodes/control_cycle.py).
"""

from __future__ import annotations

import os
import sys
import threading
import time
import traceback
from typing import Any

from magrehab.contracts import messages as bus
from magrehab.contracts.awake_clock import AwakeClock
from magrehab.drivers import protocol as proto
from magrehab.nodes.realtime import thread_fifo

WATCHDOG_PERIOD_S = 0.010
"""Its step: a deadline of 50 ms fires within 50-60 ms of the loop's last cycle; each step is a wake-up of an idle
thread (at 5 ms it was a third of the control process's context switches at 200 Hz)."""
WATCHDOG_MAX_GAP_S = 0.020
"""The watchdog's own awake clock: a sleep of its own longer than this is a host stall, not the loop's fault."""
ALL_THREADS_AFTER_S = 2 * WATCHDOG_PERIOD_S
"""From this long a stall on, every thread of the process is read too: a Zenoh thread running a Python callback
holds the GIL like any other, and when the busy host preempts it the loop waits for it (seen: a 54 ms false
``loop_deadline`` beside a busy process at the same priority, the loop parked in ``select``'s GIL re-take)."""


def process_thread_ids(own_tid: int, known: dict[int, ThreadSched]) -> list[int]:
    """The process's other threads now (``/proc/self/task``); gone ones' readers in ``known`` are closed."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except (OSError, ValueError):
        return []
    alive = set(tids)
    for gone in [t for t in known if t not in alive]:
        known.pop(gone).close()
    return [t for t in tids if t != own_tid]


def waiting_for_a_cpu(ran_before: dict[object, int], reads: dict[object, tuple[str, int]]) -> bool:
    """Whether a thread read before is runnable (R) yet got no CPU since (run time unchanged): the host's stall.
    A thread read for the first time says nothing yet (the kernel counts a wait only once the thread runs)."""
    return any(state == "R" and key in ran_before and ran == ran_before[key] for key, (state, ran) in reads.items())


class LoopWatchdog:
    """A thread of its own: when the loop completes no cycle for ``deadline_s`` of awake time, STOP to the port.

    It writes the frame itself (the loop may be stuck anywhere), once per missed deadline, counts it in
    ``loop.watchdog_stops`` and publishes ``loop_deadline_missed`` (with where the loop is); the loop latches the
    fault when it runs again. Awake time here also leaves out steps in which the loop thread, or a thread that may
    hold the GIL it needs (publisher, main; once a stall passes ``ALL_THREADS_AFTER_S``, any thread of the
    process), waited for a CPU (``ThreadSched``): on a loaded host a runnable thread the scheduler does not run is
    the host's stall, as a frozen VM is, and so is the hypervisor's steal from the loop thread's CPU meanwhile (a
    thread asleep on a stolen virtual CPU cannot wake; seen beside a busy VM: 60 ms, no thread of the process
    ran); a loop stuck in code or blocked in a call is caught. The statistics are read only while the beat stands
    still (a few system calls a step, each a GIL hand-over the loop would wait for). It needs the GIL like any
    Python thread: a loop stuck in C code holding it stalls this too, and the firmware's command timeout is the
    stop below (docs/control-loop.md)."""

    def __init__(self, loop: Any, deadline_s: float, fifo_priority: int | None = None) -> None:
        self.loop, self.deadline_s, self.fifo_priority = loop, deadline_s, fifo_priority
        self.clock = AwakeClock(WATCHDOG_MAX_GAP_S)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="loop-watchdog", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        thread_fifo(self.fifo_priority)  # the loop's note says whether it was permitted
        loop = self.loop
        outbox = getattr(loop, "outbox", None)
        threads = {"loop": lambda: getattr(loop, "native_id", None),  # the loop, and who may hold its GIL
                   "publisher": lambda: getattr(outbox, "native_id", None),
                   "main": lambda: threading.main_thread().native_id}
        sched = {name: ThreadSched() for name in threads}
        others: dict[int, ThreadSched] = {}  # every other thread of the process (Zenoh's, calling back into Python)
        ran_before: dict[object, int] = {}
        own_tid = threading.get_native_id()
        first_ran: dict[object, int] = {}  # each thread's run time when this stall was first seen (the report's)
        steal_at_start: list[int] = []
        steal_before: list[int] = []
        stolen_s = 0.0  # the hypervisor's steal from the loop thread's CPU during this stall
        last_beat, last_s = loop.beat, self.clock.now(time.monotonic())
        stuck_s = queued_s = 0.0
        fired = False
        frame = proto.encode(proto.Command(0, 0.0, False))
        while not self._stop.wait(WATCHDOG_PERIOD_S):
            now = self.clock.now(time.monotonic())
            step_s, last_s = now - last_s, now
            beat = loop.beat
            if beat != last_beat:  # the common case: no system call, the GIL held for a few µs
                last_beat, stuck_s, queued_s, fired = beat, 0.0, 0.0, False
                ran_before.clear()
                first_ran.clear()
                stolen_s, steal_before = 0.0, []
                continue
            steal = cpu_steal_ticks()
            if not ran_before:
                steal_at_start = steal_before = steal
            reads = {name: sched[name].read(tid()) for name, tid in threads.items()}
            stolen_s += stolen_from(sched["loop"].cpu, steal_before, steal)
            steal_before = steal
            if stuck_s + queued_s >= ALL_THREADS_AFTER_S:  # a stall, not jitter: any thread may hold the GIL
                for tid in process_thread_ids(own_tid, others):
                    reads[tid] = others.setdefault(tid, ThreadSched()).read(tid)
            waiting = waiting_for_a_cpu(ran_before, reads)  # the host's stall, not the loop's
            ran_before.update((key, ran) for key, (_, ran) in reads.items())
            for key, (_, ran) in reads.items():
                first_ran.setdefault(key, ran)
            if waiting:
                queued_s += step_s
            else:
                stuck_s += step_s
            if not fired and stuck_s - min(stolen_s, stuck_s) > self.deadline_s and not loop.stop_requested:
                if loop.port.is_open:
                    loop.port.write(frame)
                fired = True
                loop.watchdog_stops += 1
                self._report(stuck_s, queued_s, stall_threads(first_ran, ran_before, reads, threads),
                             (sum(steal) - sum(steal_at_start)) * 1000 // CLOCK_TICKS_PER_S, stolen_s)
        for q in (*sched.values(), *others.values()):
            q.close()

    def _report(self, stuck_s: float, queued_s: float, threads: dict[str, str], steal_ms: int,
                loop_cpu_stolen_s: float) -> None:
        """Onto the bus now, from this thread (a deque append is atomic): recorded even if the loop never returns;
        with where the loop is (its innermost frames), how long it waited for a CPU meanwhile, what each thread did
        during the stall and the hypervisor's steal from this machine's CPUs (what an engineer needs to tell a
        GIL held elsewhere from a stolen virtual CPU)."""
        outbox = getattr(self.loop, "outbox", None)
        if outbox is None:
            return
        where = ""
        frame = sys._current_frames().get(getattr(self.loop, "thread_ident", None) or -1)
        if frame is not None:
            where = " < ".join(f"{f.name}:{f.lineno}" for f in reversed(traceback.extract_stack(frame)[-4:]))
        outbox.put(self.loop.keys.events, bus.Event(
            device_time_us=bus.NO_DEVICE_TIME_US, wall_ns=time.time_ns(), source="control",
            kind="loop_deadline_missed", level="error", text=f"the control loop completed no cycle for "
            f"{stuck_s * 1000:.0f} ms of awake time: the watchdog stopped the motor",
            data={"watchdog_stops": self.loop.watchdog_stops, "stuck_ms": round(stuck_s * 1000, 1),
                  "queued_ms": round(queued_s * 1000, 1), "where": where,
                  "threads": "; ".join(f"{name}: {what}" for name, what in threads.items()),
                  "host_steal_ms": steal_ms, "loop_cpu_steal_ms": round(loop_cpu_stolen_s * 1000)}))
        outbox.wake(now=True)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)


CLOCK_TICKS_PER_S = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def cpu_steal_ticks() -> list[int]:
    """The hypervisor's steal from each of this machine's CPUs so far (``/proc/stat``, clock ticks); [] unknown."""
    try:
        with open("/proc/stat", "rb") as f:
            lines = f.read().split(b"\n")
        return [int(line.split()[8]) for line in lines[1:] if line[:3] == b"cpu"]
    except (OSError, ValueError, IndexError):
        return []


def stolen_from(cpu: int | None, before: list[int], now: list[int]) -> float:
    """Seconds the hypervisor stole from ``cpu`` between two ``cpu_steal_ticks`` readings (0 where unknown)."""
    if cpu is None or cpu >= len(before) or cpu >= len(now):
        return 0.0
    return max(0, now[cpu] - before[cpu]) / CLOCK_TICKS_PER_S


def thread_name(key: object) -> str:
    """A watched thread's role, or another thread's kernel name (``comm``) and id."""
    if isinstance(key, str):
        return key
    try:
        with open(f"/proc/self/task/{key}/comm") as f:
            return f"{f.read().strip()}/{key}"
    except OSError:
        return str(key)


def stall_threads(first_ran: dict[object, int], last_ran: dict[object, int], reads: dict[object, tuple[str, int]],
                  names: dict[str, Any]) -> dict[str, str]:
    """Each thread read during the stall that ran in it: its state now and its CPU ms since the stall began, and
    for a Python thread its innermost frame (the GIL holder shows here)."""
    frames = sys._current_frames()
    py_ident = {t.native_id: t.ident for t in threading.enumerate()}
    out: dict[str, str] = {}
    for key, ran in last_ran.items():
        ran_ms = (ran - first_ran.get(key, ran)) / 1e6
        if ran_ms < 1.0:
            continue
        state = reads.get(key, ("?", 0))[0]
        tid = names[key]() if isinstance(key, str) and key in names else key
        frame = frames.get(py_ident.get(tid, -1) or -1)
        top = ""
        if frame is not None:
            top = " at " + " < ".join(f"{f.name}:{f.lineno}" for f in reversed(traceback.extract_stack(frame)[-2:]))
        out[thread_name(key)] = f"{state} ran {ran_ms:.1f} ms{top}"
    return out


class ThreadSched:
    """Whether a thread is runnable and how long it has run (Linux ``/proc/self/task/TID/{stat,schedstat}``, kept
    open: two ``pread``s). The kernel adds a wait for a CPU to the statistics only once the thread runs, so a
    thread waiting now shows as state ``R`` with a run time that does not advance."""

    def __init__(self) -> None:
        self._fds: tuple[int, int] | None = None
        self._tid: int | None = None
        self.cpu: int | None = None
        """The CPU the thread last ran on (at the last ``read``): a stolen virtual CPU stalls a thread asleep on it."""

    def read(self, tid: int | None) -> tuple[str, int]:
        """(state letter, nanoseconds on a CPU) of thread ``tid``; ("?", 0) where the kernel does not say."""
        if tid is None:
            return "?", 0
        if tid != self._tid:
            self.close()
            self._tid = tid
            try:
                self._fds = (os.open(f"/proc/self/task/{tid}/stat", os.O_RDONLY),
                             os.open(f"/proc/self/task/{tid}/schedstat", os.O_RDONLY))
            except OSError:
                self._fds = None
        if self._fds is None:
            return "?", 0
        try:
            stat = os.pread(self._fds[0], 512, 0)
            ran = os.pread(self._fds[1], 64, 0).split()[0]
            fields = stat[stat.rindex(b")") + 2:].split()
            self.cpu = int(fields[36]) if len(fields) > 36 else None
            return fields[0].decode(), int(ran)
        except (OSError, ValueError, IndexError):
            return "?", 0

    def close(self) -> None:
        fds, self._fds = self._fds, None
        for fd in fds or ():
            os.close(fd)
