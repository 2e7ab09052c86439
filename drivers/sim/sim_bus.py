"""The simulated platform on the bus: ground truth out, fault injections in — off the physics pacing loop.

Why a separate thread and two queues: the simulator's loop paces the physics to the wall clock and must never
wait on the network. It hands each SAMPLE's truth to ``put_truth`` (a queue put) and collects injections with
``take_injections`` (a non-blocking drain) once per loop; the bus Node runs on its own thread, publishing
``messages.Truth`` on ``keys.truth`` (simulation only — never in the serial stream) and queueing the
``Inject`` requests it receives on ``keys.inject``. Each injection, once the physics loop has applied it, goes
back out as an ``injection_applied`` Event stamped with that device time (``applied``): the CLI's own
``injection`` event has only the wall time it was sent at, and the bus and the loop add milliseconds.
Its liveliness name is ``sim``.
"""

from __future__ import annotations

import queue
import threading
import time

from magrehab.contracts.messages import Event, Inject, Truth
from magrehab.contracts.node_args import NodeArgs, open_node
from magrehab.contracts.node_status import final_status_line, report_status_every
from magrehab.drivers.sim.firmware import Truth as FirmwareTruth

NODE_NAME = "sim"
TRUTH_FLUSH_PERIOD_S = 0.020
"""How often the bus thread publishes queued truth (each message its own put): a few samples' worth of delay, never
the physics'; one burst per wake-up of the recorder's receiving thread, as from the control loop's publisher."""
APPLIED_KIND = "injection_applied"
SIM_INJECTIONS = ("block_laser", "unblock_laser", "spasm", "unplug_serial")
"""Inject kinds the simulated platform applies (untargeted or ``target="sim"``); others are ignored."""


def truth_message(t: FirmwareTruth) -> Truth:
    return Truth(seq=t.seq, device_time_us=t.device_time_us, x1_m=t.x1_m, v1_mps=t.v1_mps, x2_m=t.x2_m,
                 v2_mps=t.v2_mps, hand_force_n=t.hand_force_n, motor_force_n=t.motor_force_n,
                 laser_blocked=t.laser_blocked)


class SimBus:
    """The sim process's bus node on its own thread; thread-safe ``put_truth`` / ``take_injections``."""

    def __init__(self, args: NodeArgs) -> None:
        # The simulator owns SIGINT/SIGTERM (main thread); the node only stops when we close it.
        self.node = open_node(args, NODE_NAME, signals=False)
        self._truth: queue.SimpleQueue[FirmwareTruth] = queue.SimpleQueue()
        self._injections: queue.SimpleQueue[Inject] = queue.SimpleQueue()
        self._applied: queue.SimpleQueue[tuple[Inject, int]] = queue.SimpleQueue()
        node = self.node
        node.subscribe(node.keys.inject, Inject, self._on_inject)
        node.every(TRUTH_FLUSH_PERIOD_S, self._publish_truth)
        report_status_every(node)
        self._thread = threading.Thread(target=node.run, name="sim-bus", daemon=True)
        self._thread.start()

    def put_truth(self, truth: FirmwareTruth | None) -> None:
        """Queue one SAMPLE's truth for publishing (physics thread; never blocks)."""
        if truth is not None:
            self._truth.put(truth)

    def take_injections(self) -> list[Inject]:
        """Every injection received since the last call (physics thread; never blocks)."""
        out: list[Inject] = []
        while True:
            try:
                out.append(self._injections.get_nowait())
            except queue.Empty:
                return out

    def applied(self, inj: Inject, device_time_us: int) -> None:
        """``inj`` took effect at ``device_time_us`` (physics thread; never blocks): announced on the bus."""
        self._applied.put((inj, device_time_us))

    def close(self) -> None:
        self.node.stop()
        self._thread.join(timeout=2.0)
        self._publish_truth()
        final_status_line(self.node)
        self.node.close()

    def _on_inject(self, inj: Inject) -> None:
        if inj.kind in SIM_INJECTIONS and inj.target in (None, NODE_NAME):  # target "driver": the driver's
            self._injections.put(inj)

    def _publish_truth(self) -> None:
        node, key = self.node, self.node.keys.truth
        while True:
            try:
                inj, t_us = self._applied.get_nowait()
            except queue.Empty:
                break
            node.publish(node.keys.events, Event(
                device_time_us=t_us, wall_ns=time.time_ns(), source=NODE_NAME, kind=APPLIED_KIND, level="info",
                text=f"{inj.kind} applied at device time {t_us / 1e6:.3f} s",
                data={"kind": inj.kind, "sent_wall_ns": inj.wall_ns}))
        while True:
            try:
                t = self._truth.get_nowait()
            except queue.Empty:
                return
            node.publish(key, truth_message(t))
