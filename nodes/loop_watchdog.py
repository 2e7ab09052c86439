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

WATCHDOG_PERIOD_S = 0.005
WATCHDOG_MAX_GAP_S = 0.020
"""The watchdog's own awake clock: a sleep of its own longer than this is a host stall, not the loop's fault."""


class LoopWatchdog:
    """A thread of its own: when the loop completes no cycle for ``deadline_s`` of awake time, STOP to the port.

    It writes the frame itself (the loop may be stuck anywhere), once per missed deadline, counts it in
    ``loop.watchdog_stops`` and publishes ``loop_deadline_missed`` (with where the loop is); the loop latches the
    fault when it runs again. Awake time here also leaves out steps in which the loop thread, or a thread that may
    hold the GIL it needs (publisher, main), waited for a CPU (``ThreadSched``): on a loaded host a runnable thread
    the scheduler does not run is the host's stall, as a frozen VM is; a loop stuck in code or blocked in a call
    is caught. The statistics are read only while the beat stands still (six system calls a step, each a GIL
    hand-over the loop would wait for). It needs the GIL like any Python thread: a loop stuck in C code holding it
    stalls this too, and the firmware's command timeout is the stop below (docs/control-loop.md)."""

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
        ran_before = dict.fromkeys(threads, 0)
        last_beat, last_s = loop.beat, self.clock.now(time.monotonic())
        stuck_s = queued_s = 0.0
        fired = known = False
        frame = proto.encode(proto.Command(0, 0.0, False))
        while not self._stop.wait(WATCHDOG_PERIOD_S):
            now = self.clock.now(time.monotonic())
            step_s, last_s = now - last_s, now
            beat = loop.beat
            if beat != last_beat:  # the common case: no system call, the GIL held for a few µs
                last_beat, stuck_s, queued_s, fired, known = beat, 0.0, 0.0, False, False
                continue
            waiting = False  # a thread the loop may need is runnable but got no CPU this step: the host's stall
            for name, tid in threads.items():
                state, ran = sched[name].read(tid())
                waiting = waiting or (known and state == "R" and ran == ran_before[name])
                ran_before[name] = ran
            known = True  # run times are read from the first step without a beat on (that step counts as stuck)
            if waiting:
                queued_s += step_s
            else:
                stuck_s += step_s
            if not fired and stuck_s > self.deadline_s and not loop.stop_requested:
                if loop.port.is_open:
                    loop.port.write(frame)
                fired = True
                loop.watchdog_stops += 1
                self._report(stuck_s, queued_s)
        for q in sched.values():
            q.close()

    def _report(self, stuck_s: float, queued_s: float) -> None:
        """Onto the bus now, from this thread (a deque append is atomic): recorded even if the loop never returns;
        with where the loop is (its innermost frames) and how long it waited for a CPU meanwhile."""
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
                  "queued_ms": round(queued_s * 1000, 1), "where": where}))
        outbox.wake()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)


class ThreadSched:
    """Whether a thread is runnable and how long it has run (Linux ``/proc/self/task/TID/{stat,schedstat}``, kept
    open: two ``pread``s). The kernel adds a wait for a CPU to the statistics only once the thread runs, so a
    thread waiting now shows as state ``R`` with a run time that does not advance."""

    def __init__(self) -> None:
        self._fds: tuple[int, int] | None = None
        self._tid: int | None = None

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
            return stat[stat.rindex(b")") + 2:][:1].decode(), int(ran)
        except (OSError, ValueError, IndexError):
            return "?", 0

    def close(self) -> None:
        fds, self._fds = self._fds, None
        for fd in fds or ():
            os.close(fd)
