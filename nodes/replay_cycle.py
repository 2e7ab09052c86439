"""The composed replay's decisions, pure: a replay schedule through the estimator and supervisor cores in one thread.

Why (docs/replay.md): the bus path (``nodes/replay.py`` + the estimator and supervisor nodes) needs flow control,
barriers and ``inputs_through`` watermarks only because three processes run at their own pace. Here every item
of ``viz.replay.ReplaySchedule`` is handled to the end before the next: set-point N and sample N go to
``SupervisorDuties``, the ``DualEstimator``'s estimate N follows, and an ``inputs_through`` watermark at N decides it
at once — with its own set-point, or (none recorded) the latest earlier one, as the bus replay decides it. An
operator control or link event after sample N therefore lands after decision N, exactly where a barrier puts it.
The supervisor is the isolated node's ``SupervisorDuties`` (its pairing, policy and messages), so both
deployments decide alike. Host time stands still (``Clocks(0, 0)``): no wall-clock fault, no pairing timeout.

No port, bus or clock of its own: every message, the replayed inputs included, goes to ``put(topic, message)``
(``SessionKeys`` attribute names, as the bus replay publishes them), in the order a recorder would see them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from magrehab.contracts.awake_clock import Clocks
from magrehab.contracts.config import PlatformParams
from magrehab.contracts.messages import Sample
from magrehab.estimation.estimator import DualEstimator
from magrehab.nodes.estimator_messages import estimate_message, estimator_input
from magrehab.supervisor.supervisor_duties import STATE_PERIOD_S, SupervisorDuties
from magrehab.viz.replay import ReplayItem

STANDS_STILL = Clocks(0.0, 0)
"""The host clocks the supervisor sees: a replay's decisions come from device time only."""
STATE_PERIOD_US = round(STATE_PERIOD_S * 1e6)
"""A ``SupervisorState`` this often in device time (live: on the supervisor's wall-clock timer)."""
REPLAYED_PEERS = ("driver", "estimator", "scheduler")
"""The nodes the supervisor watches: here from the start (the replay stands in for driver and scheduler)."""


class ReplayCycle:
    """Feeds one schedule item at a time; ``samples`` / ``decided`` say whether every sample got its command."""

    def __init__(self, params: PlatformParams, estimator: DualEstimator, duties: SupervisorDuties,
                 put: Callable[[str, Any], None], wall_ns: Callable[[], int]) -> None:
        self.params, self.estimator, self.duties, self.put = params, estimator, duties, put
        self._wall_ns = wall_ns
        self.samples = 0
        self.decided = 0
        """Samples whose estimate the supervisor decided (one command with that source seq)."""
        self.last_seq = -1
        self._decided_seq = -1
        self._next_state_us: int | None = None
        self._t = STANDS_STILL

    def start(self) -> None:
        """The peers are up, then the supervisor's first state (what the bus replay's supervisor sees first)."""
        d = self.duties
        for name in REPLAYED_PEERS:
            self._out(d.liveliness(name, True, STANDS_STILL))
        self._out(d.state(STANDS_STILL))

    def feed(self, item: ReplayItem) -> None:
        topic, msg, d = item.topic, item.message, self.duties
        put = self.put
        put(topic, msg)
        if topic == "sample":
            self._sample(msg)  # type: ignore[arg-type]
        elif topic == "setpoint":
            self._out(d.setpoint(msg, self._t))  # type: ignore[arg-type]
        elif topic == "control":
            self._out(d.control(msg, self._clocks()))  # type: ignore[arg-type]
        elif topic == "events":
            self._out(d.event(msg, self._clocks()))  # type: ignore[arg-type]

    def _sample(self, s: Sample) -> None:
        d = self.duties
        self.samples += 1
        self.last_seq = s.seq
        t = self._t = self._clocks()  # one reading per sample: the wall clock only stamps messages
        self._out(d.sample(s, t))
        est = estimate_message(self.estimator.step(estimator_input(self.params, s)))
        self.put("estimate", est)
        d.pairing.inputs_through(s.seq)  # set-point N came before sample N, or never will: decide now
        self._out(d.estimate(est, t))
        t_us = s.device_time_us
        if self._next_state_us is None or t_us >= self._next_state_us:
            self._next_state_us = t_us + STATE_PERIOD_US
            self._out(d.state(STANDS_STILL))

    def stop(self) -> None:
        """The end, as the bus replay's supervisor leaves: its last command says stop, then its state."""
        self._out(self.duties.stop(self._clocks()))
        self._out(self.duties.state(STANDS_STILL))

    def _clocks(self) -> Clocks:
        """Still host time; the wall clock only stamps the messages (``wall_ns`` fields differ in every replay)."""
        return Clocks(0.0, self._wall_ns())

    def _out(self, out: list[tuple[str, Any]]) -> None:
        put = self.put
        for topic, msg in out:
            if topic == "command" and msg.source_seq > self._decided_seq:
                self._decided_seq = msg.source_seq
                self.decided += 1
            put(topic, msg)

    def complete(self) -> bool:
        """Every sample fed was decided (a command per sample, the last one's among them)."""
        return self.decided >= self.samples and self._decided_seq >= self.last_seq
