"""The session launcher: start every node as its own process on a loopback mesh, watch them, stop them safely.

Why it looks like this (docs/architecture.md, "A session"):

* every node is ``python -m <module>`` (contracts/node_names.py) with the common node flags; nothing of a
  node is imported here. Each gets one free loopback port and ``BusConfig.loopback_mesh``; the launcher joins
  as node ``cli`` with a port of its own and writes every endpoint to ``<run dir>/endpoints.json`` (its first
  stdout line names that file) so a recorder, a test or an ``inject`` command can join;
* start order: simulator (its pty path, read from its stdout), estimator and supervisor, then the driver once
  they are alive (so every sample finds its consumers), then the scheduler last — the protocol starts on the
  first sample it sees, when the command path is already up;
* the end (protocol done, ``--duration`` after the protocol started, Ctrl-C/SIGTERM, a node died): first the
  motor — ``Control(stop)`` to the supervisor and scheduler, then wait (bounded) until samples show the
  motor disabled and the bottom magnet still — then SIGTERM the nodes in reverse start order, SIGKILL after a
  timeout. Below this layer the driver stops on a vanished supervisor and the firmware on silence;
* exit code 0 only if every node ran until asked to stop and then exited cleanly; otherwise 1, naming the
  node, its exit code and the last line it wrote to stderr.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from magrehab.app.node_process import NodeProcess
from magrehab.app.session_status import SessionStatus
from magrehab.contracts.bus import BusConfig, Node, free_tcp_ports
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.graph import STOP_ORDER_COMPOSED, STOP_ORDER_ISOLATED
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.messages import (
    Control,
    DeviceEvent,
    Estimate,
    Event,
    LinkStatus,
    Sample,
    Setpoint,
    SupervisorState,
)
from magrehab.contracts.node_names import CLI_NODE, COMPOSED, NODE_MODULES
from magrehab.drivers.protocol import FLAG_MOTOR_ENABLED

SIM_DEVICE_PREFIX = "magrehab-sim: device "  # drivers/sim/simulated.py DEVICE_LINE_PREFIX (not imported: a node)
SIM_START_TIMEOUT_S = 15.0
NODES_ALIVE_TIMEOUT_S = 20.0
"""Python start-up (zenoh, numpy, scipy imports) takes ~1 s per node; a loaded CI box needs more."""
JOIN_RESTART_S = 12.0
"""A node still running but not on the bus this long after its start is hung joining it — Zenoh 1.10 can
deadlock a peer that declares while links are opening (eclipse-zenoh/zenoh#2581; docs/bus.md): its stacks go
to its log (SIGUSR1) and it is started again, once. Seen once in a CI run (about 180 node starts)."""
MOTOR_STOP_TIMEOUT_S = 3.0
"""Longest wait for the samples to show the motor stopped before the nodes are terminated anyway."""
STILL_WINDOW_S = 0.1
STILL_SPEED_MPS = 1e-3
""""Stopped": the bottom magnet moved less than 1 mm/s over the last 100 ms of device time."""
TERMINATE_TIMEOUT_S = 5.0
PANEL_PERIOD_S = 0.25
LINE_PERIOD_S = 1.0
POLL_S = 0.05
LAUNCHER_VIEW_HZ = 50.0
"""The launcher sees samples, estimates and set-points at most this often (Zenoh ingress downsampling, in Rust):
its panel, its end line and its motor-stopped check need no more, and at 1 kHz every stream in full cost it
~20 % of a core that the 2-core pipeline needs."""
DOWNSAMPLED_TOPICS = ("sample", "estimate", "setpoint")
LAUNCHER_LINE_PREFIX = "magrehab-session: "
RAN_STATES = ("running", "warning", "paused", "recovering")
SIM_DURATION_MARGIN_S = 600.0
"""With ``--duration``, the simulator runs this much longer than the protocol's seconds (it starts before the
nodes are up): the session's --duration ends it, not the scenario's ``duration_s``."""
FAULT_SHARE_FAILS = 0.5
"""A session that spent at least this share of its watched time latched in a fault did not run its protocol: it
ends with exit code 1 and says so (so does one whose supervisor was never running)."""
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""Each ends the session cleanly (motor stop, nodes stopped, recording closed). SIGHUP too: an operator's SSH
session that drops would otherwise kill the launcher and leave the nodes running the protocol unwatched."""


def default_session_name(now: datetime | None = None) -> str:
    """A fresh session name: ``s-<UTC timestamp>`` (valid as a key chunk)."""
    return "s-" + (now or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")


@dataclass(frozen=True)
class SessionOptions:
    """Everything ``magrehab session start`` was told (already validated by ``prepare``)."""

    session: str
    protocol: Path
    sim: bool = False
    port: str | None = None
    scenario: Path | None = None
    rate_hz: float | None = None
    duration_s: float | None = None
    platform: Path | None = None
    calibration: Path | None = None
    """Overrides of platform-file keys for every node but the simulator (a simulated plant ignores them)."""
    connect: tuple[str, ...] = ()
    """Endpoints of nodes running elsewhere (e.g. a driver on another host); every local node connects."""
    status_panel: bool = True
    run_dir: Path | None = None
    viewer: str = "auto"
    """Live viewer of the viz node: auto | spawn | web | none | connect=URL (viz/viewer.py)."""
    bind: str = "127.0.0.1"
    record: Path | None = None
    """Recording file (default ``recordings/<participant>-<UTC timestamp>.rrd``)."""
    participant: str = "anonymous"
    recover: bool = False
    """Repair footer-less recordings found in the recordings folder at start (else: one line suggesting it)."""
    allow_fault_injection: bool = False
    """Real hardware only: accept software-side fault injection (always possible on the simulated platform)."""
    isolate: bool = False
    """One process per component (driver, estimator, scheduler, supervisor: the multi-host shape); default: the
    four in one ``control`` process, one loop thread (nodes/control.py, docs/control-loop.md)."""
    loop_fifo: int | None = None
    """SCHED_FIFO priority of the control process's threads (composed only; docs/control-loop.md)."""
    loop_nice: int | None = None
    """Nice of the control process and, under the kernel's autogroup, of the session's group (composed only)."""
    credentials: Path | None = None
    """Bus credentials directory as ``session_credentials.generate`` writes it (multi-host: shared with the
    remote nodes); default: fresh random ones in ``<run dir>/credentials/``."""

    @property
    def mode(self) -> str:
        """``sim`` or ``hardware`` (recorded in session.json: ``magrehab inject`` refuses on hardware)."""
        return "sim" if self.sim else "hardware"

    @property
    def composed(self) -> bool:
        """The four components in one control process: needs the port here (a remote driver means isolated)."""
        return not self.isolate and (self.sim or self.port is not None)

    @property
    def local_nodes(self) -> list[str]:
        """Nodes this host launches, stopped in the reverse of this order (``_stop_order``); launched in it but
        for the scheduler, which starts with the estimator and the supervisor, before the driver."""
        order = STOP_ORDER_COMPOSED if self.composed else STOP_ORDER_ISOLATED  # contracts/graph.py
        return [n for n in reversed(order) if (n != "sim" or self.sim)
                and (n != "driver" or self.sim or self.port is not None)]

    @property
    def expected_nodes(self) -> tuple[str, ...]:
        """Nodes whose liveliness the session needs (a remote driver included)."""
        nodes = self.local_nodes
        if self.composed:  # its components' tokens, as the isolated nodes hold them: observers see no difference
            nodes[-1:] = ["estimator", "supervisor", "driver", "scheduler"]
        if "driver" not in nodes:
            nodes.insert(-1, "driver")
        return tuple(nodes)


def prepare(opts: SessionOptions) -> SessionOptions:
    """Check every file and flag before anything starts (one UserInputError line, exit 2)."""
    SessionKeys(opts.session)
    from magrehab.contracts.config import load_platform
    from magrehab.contracts.node_args import check_endpoints
    from magrehab.drivers.sim.scenario import load_scenario
    from magrehab.drivers.sim.simulated import configure
    from magrehab.scheduler.protocol_file import load_protocol

    if opts.sim and opts.port is not None:
        raise UserInputError("--sim and --port: choose one (the simulated platform, or the real one's port)")
    if opts.port is not None and "://" not in opts.port and not Path(opts.port).exists():
        raise UserInputError(f"--port {opts.port}: no such device (is the platform plugged in?)")
    if not opts.sim and opts.port is None and not opts.connect:
        raise UserInputError("expected --sim, --port PATH, or --connect EP of a driver running elsewhere")
    if not opts.sim and (opts.scenario is not None or opts.rate_hz is not None):
        raise UserInputError("--scenario/--rate: only with --sim")
    if opts.duration_s is not None and not (opts.duration_s > 0 and math.isfinite(opts.duration_s)):
        raise UserInputError(f"--duration: expected seconds > 0, got {opts.duration_s:g}")
    if opts.loop_fifo is not None and not 1 <= opts.loop_fifo <= 99:
        raise UserInputError(f"--loop-fifo: expected a priority 1-99, got {opts.loop_fifo}")
    if opts.loop_fifo is not None and not opts.composed:
        raise UserInputError("--loop-fifo: only for the composed control loop (not with --isolate or a remote driver)")
    if opts.loop_nice is not None and not -20 <= opts.loop_nice <= 19:
        raise UserInputError(f"--loop-nice: expected a nice value -20..19, got {opts.loop_nice}")
    if opts.loop_nice is not None and not opts.composed:
        raise UserInputError("--loop-nice: only for the composed control loop (not with --isolate or a remote driver)")
    params = load_platform(opts.platform)
    if opts.calibration is not None:
        from magrehab.contracts.calibration import load_believed

        params = load_believed(params, opts.calibration)
    load_protocol(opts.protocol, params)
    if opts.sim:
        configure(params, rate_hz=opts.rate_hz)
        if opts.scenario is not None:
            load_scenario(opts.scenario)
    check_endpoints(opts.connect, "--connect")
    from magrehab.app.viz_launch import check_recording_options

    check_recording_options(opts.record, opts.participant, opts.viewer, opts.bind)
    return opts


@dataclass
class _Outcome:
    reason: str = ""
    failures: list[str] = field(default_factory=list)


def set_aside(record: Path | None) -> Path | None:
    """A viz node killed before it joined the bus may have opened its recording (a recording is never
    overwritten, so its restart would refuse ``--record``): moved to ``NAME.unjoined`` (``.unjoined-2`` …, never
    replacing a file), kept, not deleted. None if there was none."""
    if record is None or not record.is_file():
        return None
    for n in range(1, 100):
        aside = record.with_name(record.name + (".unjoined" if n == 1 else f".unjoined-{n}"))
        if not aside.exists():
            record.rename(aside)
            return aside
    return None


class SessionLauncher:
    """Runs one session to its end; ``run()`` returns the exit code."""

    def __init__(self, opts: SessionOptions, out: Any = None) -> None:
        from magrehab.contracts.paths import RECORDINGS_DIR

        self.opts = opts
        self.keys = SessionKeys(opts.session)
        self.out = out or sys.stdout
        self.run_dir = opts.run_dir or RECORDINGS_DIR / opts.session
        self.status = SessionStatus(opts.session, opts.expected_nodes)
        self.procs: list[NodeProcess] = []
        self.outcome = _Outcome()
        self._signals = 0
        self._hangup = False
        self._console_lost = False
        """Our stdout went away (a closed pipe): the operator can no longer see the session, so it ends."""
        self._protocol_started_s: float | None = None
        self._recent_samples: deque[Sample] = deque(maxlen=512)
        self._stop_sent_s: float | None = None
        self._node_counters: dict[str, dict[str, int]] = {}
        """The latest ``node_status`` counters of each node (the end line's sample and estimate counts)."""
        self._last_sample_seq: int | None = None
        self._reported_dead: set[str] = set()
        self._join_restarts: set[str] = set()
        self._injected_kills: set[str] = set()
        self._device_ended = False
        """The simulator exited at its scenario's end: nothing left to stop."""
        self._bus_open = False
        self._ran = False
        """The supervisor was seen running the protocol (running, warning, paused or recovering) at least once."""
        self._fault_s = 0.0
        self._watched_s = 0.0
        self._last_fault_reason = ""
        from magrehab.app.viz_launch import default_recording_path

        self.record_path = opts.record or default_recording_path(RECORDINGS_DIR, opts.participant)

    # -- the whole session -----------------------------------------------------------------------------
    def run(self) -> int:
        opts = self.opts
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserInputError(f"--run-dir {self.run_dir}: cannot create it: {e.strerror}") from None
        names = [*opts.local_nodes, CLI_NODE]
        ports = dict(zip(names, free_tcp_ports(len(names)), strict=True))
        self.endpoints = {n: f"tcp/127.0.0.1:{p}" for n, p in ports.items()}
        self.ports = ports
        self.credentials = self._credentials(names)
        endpoints_file = self.run_dir / "endpoints.json"
        endpoints_file.write_text(json.dumps({"session": opts.session, "endpoints": self.endpoints,
                                              "remote": list(opts.connect), "auth": "usrpwd"}, indent=2) + "\n")
        self._write_run_file("session.json", {
            "session": opts.session, "mode": opts.mode, "allow_fault_injection": opts.sim or
            opts.allow_fault_injection, "launcher_pid": os.getpid(), "started_ns": time.time_ns()})
        self._say(f"{opts.session} endpoints {endpoints_file}")
        from magrehab.app.viz_launch import offer_recovery

        offer_recovery(self.record_path.parent, opts.recover, self._say)
        previous = {s: signal.signal(s, self._on_signal) for s in STOP_SIGNALS}
        self.node = Node(self._bus(CLI_NODE), self.keys, CLI_NODE)
        try:
            self.node.open()
            self._bus_open = True
            self._subscribe()
            if self._start_nodes():
                self._watch()
        finally:
            try:
                self._stop_motor()
            finally:  # whatever went wrong above, the nodes are stopped: none is left running on its own
                self._stop_nodes()
            if self._bus_open:
                self.node.poll(0.0)  # the nodes' final node_status (the end line's counts)
            self.node.close()
            self._bus_open = False
            self._finalize_recording()
            for s, h in previous.items():
                signal.signal(s, h)
        return self._report()

    # -- start -----------------------------------------------------------------------------------------
    def _credentials(self, names: list[str]) -> Path:
        """The configured credentials directory, else fresh per-session ones (0600 files, never printed)."""
        from magrehab.contracts.session_credentials import credentials_dir, generate, identity_file

        if self.opts.credentials is not None:
            missing = [n for n in names if not identity_file(self.opts.credentials, n).is_file()]
            if missing:
                raise UserInputError(f"credentials {self.opts.credentials}: no identity file for {', '.join(missing)}")
            return self.opts.credentials
        return generate(credentials_dir(self.run_dir), names)

    def _bus(self, name: str) -> BusConfig:
        """Oriented loopback mesh (the ACL needs it: bus_security.py) plus the remote endpoints; the launcher's
        own node authenticates as ``cli``."""
        mesh = BusConfig.loopback_mesh(self.ports, name, oriented=True)
        auth = None
        extra: dict[str, Any] = {}
        if name == CLI_NODE:
            from magrehab.contracts.session_credentials import identity_file, load_auth

            auth = load_auth(identity_file(self.credentials, name), self.keys)
            extra["downsampling"] = [{"messages": ["put"], "flows": ["ingress"], "rules": [
                {"key_expr": getattr(self.keys, t), "freq": LAUNCHER_VIEW_HZ} for t in DOWNSAMPLED_TOPICS]}]
        return BusConfig(listen=mesh.listen, connect=mesh.connect + self.opts.connect, auth=auth, extra=extra)

    def _node_args(self, name: str) -> list[str]:
        from magrehab.contracts.session_credentials import identity_file

        bus = self._bus(name)
        args = ["--session", self.opts.session, *(f"--listen={e}" for e in bus.listen),
                *(f"--connect={e}" for e in bus.connect),
                f"--bus-credentials={identity_file(self.credentials, name)}"]  # a path: never the password
        if self.opts.platform is not None:
            args.append(f"--platform={self.opts.platform}")
        if self.opts.calibration is not None and name != "sim":
            args.append(f"--calibration={self.opts.calibration}")
        return args

    def _launch(self, name: str, extra: list[str]) -> NodeProcess:
        module, lead = NODE_MODULES[name]
        proc = NodeProcess(name, module, [*lead, *self._node_args(name), *extra], self.run_dir / f"{name}.log")
        self.procs.append(proc)
        self._write_run_file("pids.json", {p.name: p.pid for p in self.procs})  # for `magrehab inject kill`
        return proc

    def _write_run_file(self, name: str, obj: dict) -> None:
        tmp = self.run_dir / f".{name}.tmp"
        tmp.write_text(json.dumps(obj, indent=2) + "\n")
        tmp.replace(self.run_dir / name)

    def _supervisor_args(self) -> list[str]:
        """The model's derived limits (the supervisor never imports estimation/) and the nodes it watches."""
        from magrehab.contracts.calibration import load_believed
        from magrehab.contracts.config import load_platform
        from magrehab.estimation.model import PlatformModel

        model = PlatformModel.from_params(load_believed(load_platform(self.opts.platform), self.opts.calibration))
        watched = [n for n in self.opts.expected_nodes if n != "supervisor"]
        return [f"--peak-force-n={model.peak_force_n!r}", f"--critical-offset-m={model.critical_offset_m!r}",
                f"--expect={','.join(watched)}"]

    def _control_args(self, port: str) -> list[str]:
        """The control process: port, protocol and the model's derived limits (as the isolated nodes get them)."""
        limits = [a for a in self._supervisor_args() if not a.startswith("--expect=")]
        inject = ["--allow-inject"] if self.opts.allow_fault_injection and not self.opts.sim else []
        fifo = [] if self.opts.loop_fifo is None else [f"--fifo={self.opts.loop_fifo}"]
        nice = [] if self.opts.loop_nice is None else [f"--nice={self.opts.loop_nice}"]
        return [f"--port={port}", f"--protocol={self.opts.protocol}", *limits, *inject, *fifo, *nice]

    def _start_nodes(self) -> bool:
        opts = self.opts
        port = opts.port
        if not self._start_viz():
            return False
        if opts.composed:
            return self._start_composed()
        if opts.sim:
            sim, link = self._launch_sim()
        self._launch("estimator", [])
        self._launch("supervisor", self._supervisor_args())
        # Before the driver: the scheduler answers every sample from the first (idle set-points until the
        # supervisor's start order), so no early estimate is decided without its own set-point.
        self._launch("scheduler", [f"--protocol={opts.protocol}"])
        if opts.sim:
            line = sim.wait_stdout_line(SIM_DEVICE_PREFIX, SIM_START_TIMEOUT_S)
            if line is None:
                self.outcome.reason = "the simulator did not announce its device"
                return False
            port = str(link)
            self._say(f"simulated platform on {line[len(SIM_DEVICE_PREFIX):]} (link {link})")
        if not self._wait_alive([n for n in ("sim", "estimator", "supervisor", "scheduler") if n in opts.local_nodes]):
            return False
        if port is not None:
            inject = ["--allow-inject"] if opts.allow_fault_injection and not opts.sim else []
            self._launch("driver", [f"--port={port}", *inject])
        if not self._wait_alive(["driver"]):
            return False
        self._protocol_started_s = time.monotonic()
        self.status.started_s = self._protocol_started_s
        self._say(f"all nodes up; protocol {opts.protocol.name} started")
        return True

    def _start_composed(self) -> bool:
        """Simulator (its pty), then the control process on its port; up when its components' tokens are."""
        opts = self.opts
        port = opts.port
        if opts.sim:
            sim, link = self._launch_sim()
            line = sim.wait_stdout_line(SIM_DEVICE_PREFIX, SIM_START_TIMEOUT_S)
            if line is None:
                self.outcome.reason = "the simulator did not announce its device"
                return False
            port = str(link)
            self._say(f"simulated platform on {line[len(SIM_DEVICE_PREFIX):]} (link {link})")
            if not self._wait_alive(["sim"]):
                return False
        assert port is not None
        self._launch("control", self._control_args(port))
        if not self._wait_alive(["control", *COMPOSED]):
            return False
        self._protocol_started_s = time.monotonic()
        self.status.started_s = self._protocol_started_s
        self._say(f"all nodes up (composed: one control loop); protocol {opts.protocol.name} started")
        return True

    def _launch_sim(self) -> tuple[Any, Path]:
        """The simulator on a pty linked at ``run_dir/device``: (its process, the link)."""
        opts = self.opts
        link = self.run_dir / "device"
        extra = [f"--link={link}"]
        if opts.scenario is not None:
            extra.append(f"--scenario={opts.scenario}")
        if opts.rate_hz is not None:
            extra.append(f"--rate={opts.rate_hz:g}")
        if opts.duration_s is not None:  # --duration, not the scenario's own duration_s, ends the session
            extra.append(f"--duration={opts.duration_s + SIM_DURATION_MARGIN_S:g}")
        return self._launch("sim", extra), link

    def _start_viz(self) -> bool:
        """The recorder first (viewer line echoed), so it is alive before any sample flows."""
        return self._viz_ready(self._launch_viz())

    def _launch_viz(self) -> Any:
        from magrehab.app.viz_launch import display_limits, viz_args
        from magrehab.contracts.config import load_platform

        opts = self.opts
        return self._launch("viz", viz_args(
            record=self.record_path, viewer=opts.viewer, bind=opts.bind, participant=opts.participant,
            protocol=opts.protocol, scenario=opts.scenario, sim=opts.sim,
            limits=display_limits(load_platform(opts.platform)), viewer_log=self.run_dir / "viewer.log"))

    def _viz_ready(self, viz: Any) -> bool:
        """Its viewer line echoed and its token up."""
        from magrehab.app.viz_launch import VIEWER_LINE_PREFIX

        line = viz.wait_stdout_line(VIEWER_LINE_PREFIX, SIM_START_TIMEOUT_S)
        if line is None:
            self.outcome.reason = "the viz node did not start (see viz.log)"
            self.outcome.failures.append(self.outcome.reason)
            return False
        self._say(f"recording {self.record_path}; {line[len('magrehab-viz: '):]}")
        return self._wait_alive(["viz"])

    def _wait_alive(self, names: list[str]) -> bool:
        deadline = time.monotonic() + NODES_ALIVE_TIMEOUT_S
        while not all(self.status.alive.get(n) for n in names):
            self.node.poll(POLL_S)
            if self._check_processes() or self._signals:
                self.outcome.reason = self.outcome.reason or "interrupted during start"
                return False
            hung = [p for p in self.procs if p.name in names and p.name not in self._join_restarts
                    and not self.status.alive.get(p.name) and p.returncode is None
                    and time.monotonic() - p.started_s > JOIN_RESTART_S]
            for p in hung:
                self._restart_hung(p)
                deadline = max(deadline, time.monotonic() + NODES_ALIVE_TIMEOUT_S)
            if time.monotonic() > deadline:
                missing = [n for n in names if not self.status.alive.get(n)]
                self.outcome.reason = f"node(s) never came up: {', '.join(missing)}"
                self.outcome.failures.append(self.outcome.reason)
                return False
        return True

    def _restart_hung(self, p: NodeProcess) -> None:
        """``p`` runs but never joined the bus: its stacks to its log, SIGKILL, the same node started again."""
        self._join_restarts.add(p.name)
        p.dump_stacks()
        p.stop_requested = True
        p.wait_or_kill(0.0)
        p.close()
        aside = set_aside(self.record_path) if p.name == "viz" else None
        self._say(f"warning: node {p.name} had not joined the bus {JOIN_RESTART_S:g} s after its start (stacks in "
                  f"{p.log_path.name}); started it again" + (f" (its unjoined recording kept as {aside.name})"
                                                             if aside else ""))
        self.procs[self.procs.index(p)] = p.respawn()
        self._write_run_file("pids.json", {q.name: q.pid for q in self.procs})

    # -- watch -----------------------------------------------------------------------------------------
    def _subscribe(self) -> None:
        k, st, node = self.keys, self.status, self.node
        now = time.monotonic
        node.watch_liveliness(st.on_alive)
        # deferred: handled at the next poll (every POLL_S), in arrival order, not a wake-up of this thread each
        node.subscribe(k.sample, Sample, self._on_sample, deferred=True)
        node.subscribe(k.estimate, Estimate, self._on_estimate, deferred=True)
        node.subscribe(k.setpoint, Setpoint, lambda m: st.on_setpoint(m, now()), deferred=True)
        node.subscribe(k.supervisor_state, SupervisorState, lambda m: setattr(st, "supervisor", m))
        node.subscribe(k.link_status, LinkStatus, lambda m: setattr(st, "link", m))
        node.subscribe(k.events, Event, self._on_event)
        node.subscribe(k.device_event, DeviceEvent, lambda _m: None)

    def _on_sample(self, s: Sample) -> None:
        self.status.on_sample(s, time.monotonic())
        self._recent_samples.append(s)
        self._last_sample_seq = s.seq

    def _on_event(self, ev: Event) -> None:
        self.status.on_event(ev)
        if ev.kind == "node_status":
            self._node_counters[ev.source] = {k: v for k, v in ev.data.items() if isinstance(v, int)}
        if ev.kind == "injection" and ev.data.get("kind") == "kill" and isinstance(ev.data.get("node"), str):
            # A fault-injection kill is expected: the session stays up so the fault can be seen and handled.
            self._injected_kills.add(str(ev.data["node"]))

    def _on_estimate(self, e: Estimate) -> None:
        self.status.on_estimate(e, time.monotonic())

    def _watch(self) -> None:
        opts = self.opts
        show: Callable[[float], None]
        live = None
        if opts.status_panel:
            from rich.live import Live

            live = Live(self.status.render(time.monotonic()), refresh_per_second=4, transient=False)
            live.start()

            def show(now_s: float) -> None:
                live.update(self.status.render(now_s))
            period = PANEL_PERIOD_S
        else:
            def show(now_s: float) -> None:
                self._say(self.status.line(now_s))
            period = LINE_PERIOD_S
        next_show = time.monotonic() + period
        last = time.monotonic()
        try:
            while True:
                self.node.poll(POLL_S)
                now = time.monotonic()
                self.status.tick(now)
                self._account(now - last)
                last = now
                if now >= next_show:
                    show(now)
                    next_show = now + period
                if self._signals or self._console_lost:
                    self.outcome.reason = self._interrupted_reason()
                    return
                if self._check_processes():
                    return
                if self.status.protocol_done:
                    self.outcome.reason = "protocol done"
                    return
                assert self._protocol_started_s is not None
                if opts.duration_s is not None and now - self._protocol_started_s >= opts.duration_s:
                    self.outcome.reason = f"--duration {opts.duration_s:g} s reached"
                    return
        finally:
            if live is not None:
                live.update(self.status.render(time.monotonic()))
                live.stop()

    def _account(self, dt_s: float) -> None:
        """Time watched, and time the supervisor said it was latched in a fault (the end's verdict)."""
        self._watched_s += dt_s
        sup = self.status.supervisor
        if sup is None:
            return
        if sup.state in RAN_STATES:
            self._ran = True
        elif sup.state == "fault":
            self._fault_s += dt_s
            self._last_fault_reason = sup.reason

    def _verdict(self) -> str | None:
        """Why a session that ended normally still did not do its job (exit 1), or None."""
        if self._protocol_started_s is None or self.outcome.failures:
            return None  # it never came up, or already failed for a reason of its own
        if not self._ran and not self._device_ended:
            sup = self.status.supervisor
            why = f"{sup.state}: {sup.reason}" if sup else "no supervisor state heard"
            return f"the protocol never ran (the supervisor was never running; last {why})"
        if self._watched_s > 0 and self._fault_s >= FAULT_SHARE_FAILS * self._watched_s:
            return (f"latched in a fault for {self._fault_s:.1f} of {self._watched_s:.1f} s "
                    f"({self._last_fault_reason or 'fault'})")
        return None

    def _check_processes(self) -> bool:
        """True if a node died without being asked to (recorded as a failure), or the simulated device
        stopped at the end of its scenario (``duration_s``: the session ends normally)."""
        for p in self.procs:
            if p.died_unexpectedly and p.name in self._injected_kills:
                p.stop_requested = True
                self._say(f"node {p.name} killed by fault injection (exit code {p.returncode}); session kept up")
            if p.died_unexpectedly and p.name == "sim" and p.returncode == 0:
                p.stop_requested = True  # it exits 0 only at its scenario's (or --duration's) end
                self._device_ended = True
                self.outcome.reason = self.outcome.reason or (
                    f"the scenario ended ({p.last_stderr_line or 'the simulator stopped'})")
                return True
        dead = [p for p in self.procs if p.died_unexpectedly and p.name not in self._reported_dead]
        for p in dead:
            self._reported_dead.add(p.name)
            msg = f"node {p.name} died unexpectedly (exit code {p.returncode}): {p.last_stderr_line or 'no stderr'}"
            self.outcome.failures.append(msg)
            if p.name == "viz":  # the motor does not need it: the session goes on, the recording ends here
                self._say(f"warning: {msg}; recording {self.record_path} ends here (`magrehab recover` it)")
                continue
            self.outcome.reason = self.outcome.reason or msg
        return any(p.name != "viz" for p in dead)

    # -- stop ------------------------------------------------------------------------------------------
    def _stop_motor(self) -> None:
        """Control(stop), then wait (bounded) for samples showing the motor disabled and x1 still."""
        if not self._bus_open:
            return
        self._stop_sent_s = time.monotonic()
        self.node.publish(self.keys.control, Control(action="stop", wall_ns=time.time_ns()))
        if self._device_ended:
            self._say("the simulated device has stopped: no motor left to stop")
            return
        stop_seq = self._last_sample_seq
        deadline = time.monotonic() + MOTOR_STOP_TIMEOUT_S
        while time.monotonic() < deadline and self._signals < 2:
            self.node.poll(POLL_S)
            if self._motor_stopped(stop_seq):
                self._say("motor stopped")
                return
            host = "control" if self.opts.composed else "driver"
            if not any(p.returncode is None for p in self.procs if p.name == host) and host in self.opts.local_nodes:
                break
        if self._recent_samples:
            self._say("warning: samples did not show the motor stopped in time; terminating the nodes anyway")

    def _motor_stopped(self, after_seq: int | None) -> bool:
        if not self._recent_samples:
            return False
        last = self._recent_samples[-1]
        if after_seq is not None and last.seq == after_seq:
            return False
        if last.flags & FLAG_MOTOR_ENABLED:
            return False
        window = [s for s in self._recent_samples if last.device_time_us - s.device_time_us <= STILL_WINDOW_S * 1e6]
        span_s = (last.device_time_us - window[0].device_time_us) * 1e-6
        if span_s < STILL_WINDOW_S * 0.9:
            return False
        return abs(last.x1_m - window[0].x1_m) / span_s < STILL_SPEED_MPS

    def _stop_order(self) -> list[NodeProcess]:
        """The reverse of ``local_nodes``: scheduler, driver, supervisor, estimator, sim, viz last (it records
        the others' last words). Not the launch order: the scheduler starts before the driver."""
        rank = {name: i for i, name in enumerate(self.opts.local_nodes)}
        return sorted(self.procs, key=lambda p: rank.get(p.name, len(rank)), reverse=True)

    def _stop_nodes(self) -> None:
        for p in self._stop_order():
            if p.returncode is None:
                p.terminate()
                code = p.wait_or_kill(TERMINATE_TIMEOUT_S)
                if p.killed:
                    self.outcome.failures.append(
                        f"node {p.name} ignored SIGTERM for {TERMINATE_TIMEOUT_S:g} s: killed "
                        f"(last stderr: {p.last_stderr_line or '-'})")
                elif code != 0:
                    self.outcome.failures.append(
                        f"node {p.name} exited with code {code} on SIGTERM: {p.last_stderr_line or 'no stderr'}")
            else:
                self._check_processes()
                p.stop_requested = True
            p.close()

    def _finalize_recording(self) -> None:
        """The viz node closed the file cleanly without a footer (flat memory): write it now, off the safety path."""
        viz = next((p for p in self.procs if p.name == "viz"), None)
        if viz is None or viz.returncode != 0 or self.record_path is None or not self.record_path.is_file():
            return
        from magrehab.viz.recordings import finalize

        done, line = finalize(self.record_path)
        if done:
            self._say(f"recording {self.record_path}: {line}")
        elif "left as it is" not in line:
            self._say(f"warning: recording {self.record_path}: {line}; `magrehab recover` makes a verified copy")

    def _report(self) -> int:
        verdict = self._verdict()
        if verdict is not None:
            self.outcome.failures.append(verdict)
        c = self._node_counters
        samples = c.get("estimator", {}).get("received.sample", 0)
        estimates = c.get("supervisor", {}).get("received.estimate", 0)
        codes = " ".join(f"{p.name}={p.returncode}" for p in self.procs)
        self._say(f"{self.opts.session} ended: {self.outcome.reason or 'stopped'}; {samples} samples at the "
                  f"estimator, {estimates} estimates at the supervisor (their last status); exit codes {codes}; "
                  f"logs in {self.run_dir}")
        for f in self.outcome.failures:
            sys.stderr.write(f"magrehab: error: {f}\n")
        return 1 if self.outcome.failures else 0

    # -- helpers ---------------------------------------------------------------------------------------
    def _on_signal(self, signum: int, _frame: object = None) -> None:
        self._signals += 1
        self._hangup = self._hangup or signum == signal.SIGHUP

    def _interrupted_reason(self) -> str:
        if self._console_lost:
            return "the launcher's output went away (stdout closed)"
        return "the operator's terminal hung up (SIGHUP)" if self._hangup else "interrupted by the operator"

    def _say(self, text: str) -> None:
        """One line on stdout. If nobody reads it any more (a closed pipe), the session is ended as if the
        operator had pressed Ctrl-C (``_console_lost``), and stdout goes to /dev/null: a write that fails
        must not skip the motor stop and leave the nodes running on their own (seen: a Zenoh panic on exit,
        six orphaned nodes)."""
        if self._console_lost:
            return
        try:
            self.out.write(LAUNCHER_LINE_PREFIX + text + "\n")
            self.out.flush()
        except (BrokenPipeError, ValueError):  # ValueError: the file object was closed
            self._console_lost = True
            with contextlib.suppress(OSError, ValueError, AttributeError):
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, self.out.fileno())
                os.close(devnull)
            with contextlib.suppress(OSError):
                sys.stderr.write(f"magrehab: warning: {self._interrupted_reason()}: stopping the session\n")


def run_session(opts: SessionOptions) -> int:
    """Validate, then run the session; the exit code."""
    return SessionLauncher(prepare(opts)).run()
