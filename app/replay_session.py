"""``magrehab replay --isolate``: a recording through the estimator and supervisor nodes over the bus, recorded again.

The default, composed replay is app/replay_composed.py (app/replay_plan.py chooses).

Why a SessionLauncher subclass (app/session.py does the process management: ports, endpoints.json,
pids.json, logs, SIGTERM-then-SIGKILL, exit codes): a replay is a session with the replay node
(nodes/replay.py) in place of the simulator, the driver and the scheduler. What differs:

* nodes: viz (recording to OUT.rrd), estimator, supervisor and the replay node (liveliness ``driver`` and
  ``scheduler``), started together (the replay node waits for the others' tokens); no sim, no driver, no
  scheduler, no motor — open loop;
* the recorded platform, protocol and scenario files (their text is in the recording's ``/meta``) are
  written to the run dir and used, so the replay computes with the parameters the session had;
* the supervisor gets ``--input-stale=REPLAY_INPUT_STALE_S``: wall-clock staleness is meaningless when
  the inputs come from a file (a busy machine stalling 100 ms would otherwise put a fault in one replay
  and not the next); and ``--pair-wait=REPLAY_PAIR_WAIT_S``: an estimate waits for its own set-point and
  sample however late they are (the replay node's ``inputs_through`` Events end a wait for one the
  recording does not have);
* the end is the replay node's ``done`` line (every sample estimated and commanded); then the nodes stop
  supervisor → estimator → replay → viz, so no "driver vanished" fault is recorded and the viz node
  writes everything and the footer last;
* a progress bar (device time, samples/s) from the replay node's ``progress`` lines.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from magrehab.app.replay_plan import (  # noqa: F401  (prepare_replay, default_replay_path: re-exported)
    REPLAY_INPUT_STALE_S,
    REPLAY_PAIR_WAIT_S,
    REPLAY_PENDING_MAX,
    ReplayPlan,
    default_replay_path,
    prepare_replay,
)
from magrehab.app.replay_progress import ProgressBar
from magrehab.app.session import POLL_S, SessionLauncher, SessionOptions
from magrehab.contracts.messages import Event

REPLAY_LINE_PREFIX = "magrehab-replay: "
RECORDED_TIMEOUT_S = 15.0
DONE_TIMEOUT_PAD_S = 60.0
"""Beyond the recording's span / speed, how long the launcher waits for the replay node to be done."""
_KV = re.compile(r"(\w+)=(\S+)")


@dataclass(frozen=True)
class ReplayOptions(SessionOptions):
    """``magrehab replay`` flags (``protocol``/``platform``/``scenario`` come from the recording)."""

    recording: Path = Path()
    speed: float = 1.0
    from_s: float = 0.0
    to_s: float = math.inf
    loop: bool = False
    span_s: float = 0.0
    """Device time the replay covers (for the progress bar)."""

    @property
    def mode(self) -> str:
        return "replay"

    @property
    def local_nodes(self) -> list[str]:
        return ["viz", "estimator", "supervisor", "replay"]

    @property
    def expected_nodes(self) -> tuple[str, ...]:
        return ("viz", "estimator", "supervisor", "driver", "scheduler")


class ReplayLauncher(SessionLauncher):
    """A session whose samples come from a recording (see the module docstring)."""

    opts: ReplayOptions

    def __init__(self, opts: ReplayOptions, out: Any = None) -> None:
        super().__init__(opts, out)
        self.done_line: str | None = None
        self.started_s = 0.0

    def _subscribe(self) -> None:
        self.node.watch_liveliness(self.status.on_alive)  # no samples here: the launcher stays light
        self.node.subscribe(self.keys.events, Event, self._on_event)  # node_status: the viz node's counts

    def _supervisor_args(self) -> list[str]:
        return [*super()._supervisor_args(), f"--input-stale={REPLAY_INPUT_STALE_S:g}",
                f"--pair-wait={REPLAY_PAIR_WAIT_S:g}", f"--pending-max={REPLAY_PENDING_MAX}", "--no-restart-check"]

    def _start_nodes(self) -> bool:
        opts = self.opts
        # All at once (start-up is most of a short replay's time): the replay node publishes nothing before
        # the estimator's, the supervisor's and the viz node's tokens are up.
        viz = self._launch_viz()
        self._launch("estimator", [])
        self._launch("supervisor", self._supervisor_args())
        speed = "max" if math.isinf(opts.speed) else f"{opts.speed!r}"
        extra = [f"--recording={opts.recording}", f"--speed={speed}", f"--from={opts.from_s!r}"]
        if math.isfinite(opts.to_s):
            extra.append(f"--to={opts.to_s!r}")
        if opts.loop:
            extra.append("--loop")
        self._launch("replay", extra)
        if not self._viz_ready(viz) or not self._wait_alive(["estimator", "supervisor", "driver", "scheduler"]):
            return False
        self.started_s = time.monotonic()
        self._say(f"replaying {opts.recording} at {'max speed' if speed == 'max' else speed + 'x'} into "
                  f"{self.record_path}")
        return True

    def _watch(self) -> None:
        opts = self.opts
        replay = next(p for p in self.procs if p.name == "replay")
        bar = ProgressBar(opts.span_s, opts.status_panel)
        budget_s = (opts.span_s / opts.speed if math.isfinite(opts.speed) else opts.span_s) + DONE_TIMEOUT_PAD_S
        try:
            while True:
                self.node.poll(POLL_S)
                line = replay.last_stdout_line(REPLAY_LINE_PREFIX + "progress ")
                if line is not None:
                    bar.update(_fields(line))
                done = replay.last_stdout_line(REPLAY_LINE_PREFIX + "done ")
                if done is not None:
                    self.done_line = done[len(REPLAY_LINE_PREFIX):]
                    bar.update(_fields(done))
                    self._wait_recorded(int(_fields(done).get("samples", "0")))
                    self.outcome.reason = "replay done"
                    if "drained=False" in done:
                        self.outcome.failures.append(f"replay incomplete: {self.done_line}")
                    return
                if self._signals or self._console_lost:
                    self.outcome.reason = self._interrupted_reason()
                    return
                if self._check_processes():
                    return
                if not opts.loop and time.monotonic() - self.started_s > budget_s:
                    self.outcome.reason = "the replay node did not finish in time"
                    self.outcome.failures.append(self.outcome.reason)
                    return
        finally:
            bar.close()

    def _wait_recorded(self, samples: int) -> None:
        """Until the viz node has taken in an estimate per replayed sample (its ``node_status``), at most
        ``RECORDED_TIMEOUT_S``: the replay node is done when the supervisor has decided the last sample, but
        the viz node, the slowest consumer, may still have the last estimates queued, and stopping it then
        left them out of the file (seen: 31 of 1 097)."""
        deadline = time.monotonic() + RECORDED_TIMEOUT_S
        while time.monotonic() < deadline:
            if self._node_counters.get("viz", {}).get("received.estimate", -1) >= samples:
                return
            self.node.poll(POLL_S)
        self._say(f"warning: the viz node had not taken in {samples} estimates after {RECORDED_TIMEOUT_S:g} s")

    def _stop_motor(self) -> None:
        """Open loop: there is no motor."""

    def _stop_order(self) -> list[Any]:
        """Supervisor, estimator, replay, viz."""
        rank = {"supervisor": 0, "estimator": 1, "replay": 2, "viz": 3}
        return sorted(self.procs, key=lambda p: rank.get(p.name, -1))

    def _report(self) -> int:
        if self.done_line:
            self._say(self.done_line)
        return super()._report()


def _fields(line: str) -> dict[str, str]:
    return dict(_KV.findall(line))


def run_isolated_replay(plan: ReplayPlan) -> int:
    """``--isolate``: the bus path (the module docstring)."""
    fields = {f.name: getattr(plan, f.name) for f in dataclasses.fields(plan) if f.name not in ("rec", "isolate")}
    return ReplayLauncher(ReplayOptions(**fields, isolate=True)).run()
