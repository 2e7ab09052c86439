"""The composed loop's decisions without a thread, a port or a bus: ``ControlCycle`` over a stand-in port, its
messages collected, its clocks fakes."""

from __future__ import annotations

from magrehab.contracts import messages as bus
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.paths import DEFAULT_PROTOCOL
from magrehab.drivers.driver_core import DriverCore, DriverLimits
from magrehab.estimation.estimator import DualEstimator
from magrehab.nodes.control_cycle import ControlCycle, LoopClocks
from magrehab.scheduler.protocol_file import load_protocol
from magrehab.scheduler.trajectory import TrajectoryScheduler
from magrehab.supervisor.supervisor_core import SupervisorCore
from magrehab.supervisor.watchdog import SafetyLimits


class _Port:
    url = "test"
    broken: str | None = None

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, frame: bytes) -> bool:
        self.frames.append(frame)
        return True


def _cycle(params, allow_inject: bool = False) -> tuple[ControlCycle, list[tuple[str, object]], list[float]]:
    out: list[tuple[str, object]] = []
    host_s = [0.0]
    driver = DriverCore(params, "test", DriverLimits.from_params(params))
    scheduler = TrajectoryScheduler(load_protocol(DEFAULT_PROTOCOL, params), params, autostart=False)
    cycle = ControlCycle(SessionKeys("t"), params, _Port(), lambda key, msg: out.append((key, msg)),
                         LoopClocks(lambda: host_s[0], lambda: 123), driver, DualEstimator(params), scheduler,
                         SupervisorCore(params, SafetyLimits(20.0, 0.01)), "test", allow_inject=allow_inject)
    return cycle, out, host_s


def _events(out: list[tuple[str, object]]) -> list[bus.Event]:
    return [m for _, m in out if isinstance(m, bus.Event)]


def test_an_outage_is_one_link_fault_and_its_end_clears_it_with_the_attempts_counted(params) -> None:
    cycle, out, _ = _cycle(params)
    wait1, said1 = cycle.open_failed("cannot open test: gone", 0.0)
    wait2, said2 = cycle.open_failed("cannot open test: gone", 0.1)
    assert said1 == "cannot open test: gone" and said2 is None and 0 < wait1 < wait2
    assert [e.kind for e in _events(out)].count("link_fault") == 1 and "link" in cycle.supervisor.active_faults
    cycle.opened(0.5)
    restored = [e for e in _events(out) if e.kind == "link_restored"]
    assert len(restored) == 1 and restored[0].source == "driver" and restored[0].wall_ns == 123
    assert restored[0].data == {"outage_s": 0.5, "attempts": 2}
    assert "link" not in cycle.supervisor.active_faults
    wait3, _ = cycle.lost("port test lost: eof", 1.0)
    assert wait3 == wait1  # the backoff starts over after a restored link
    assert [e.kind for e in _events(out)].count("link_fault") == 2


def test_an_injection_on_real_hardware_is_refused_unless_permitted(params) -> None:
    cycle, out, _ = _cycle(params)
    cycle.handle(bus.Inject(target="driver", kind="unplug_serial", wall_ns=0))
    refused = _events(out)[-1]
    assert refused.kind == "inject_refused" and "--allow-fault-injection" in refused.text
    assert cycle.port.broken is None
    permitted, out2, _ = _cycle(params, allow_inject=True)
    permitted.handle(bus.Inject(target="driver", kind="unplug_serial", wall_ns=0))
    assert _events(out2)[-1].kind == "inject_applied" and permitted.port.broken == "injected unplug"


def test_a_missed_deadline_is_latched_at_the_end_of_the_cycle(params) -> None:
    cycle, out, _ = _cycle(params)
    cycle.end_cycle()
    assert cycle.beat == 1 and not cycle.supervisor.active_faults
    cycle.watchdog_stops = 1  # the watchdog thread stopped the motor meanwhile
    cycle.end_cycle()
    assert "loop_deadline" in cycle.supervisor.active_faults
    commands = [m for _, m in out if isinstance(m, bus.Command)]
    assert commands and not commands[-1].enable and commands[-1].velocity_mps == 0.0
