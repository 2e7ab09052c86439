"""A launched simulated session plus a test-side observer node: shared by the soak, chaos and fault tests.

``magrehab session start --sim`` runs as a subprocess (``--viewer none --record <run dir>/session.rrd``); the
observer joins through the run dir's endpoints.json and keeps what the tests check, with the wall time each
message arrived. Estimates are decoded into a two-field struct (seq, mode): at 1 kHz the observer must stay
cheap on a 2-core machine, and nothing else of an estimate is checked here.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import msgspec
from magrehab.contracts.bus import BusConfig, Node
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.messages import Event, LinkStatus, Sample, SupervisorState, Truth

ROOT = Path(__file__).resolve().parents[2]
MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"


def slow_strokes(repeat: int) -> str:
    """A protocol that keeps the platform moving: ``repeat`` times a 25 cm stroke out and back at 3 cm/s."""
    return f"""name = "slow strokes"
repeat = {repeat}
start_m = 0.30

[[step]]
kind = "move"
to_m = 0.55
speed_mps = 0.03

[[step]]
kind = "move"
to_m = 0.30
speed_mps = 0.03
"""


SLOW_STROKES = slow_strokes(20)
START_TIMEOUT_S = 60.0
CLI_TIMEOUT_S = 30.0


class EstimateSeq(msgspec.Struct, frozen=True, tag="estimate"):
    """The two fields of an ``Estimate`` the observer keeps (msgspec skips the rest while decoding)."""

    seq: int
    mode: str


def join_auth(run_dir: Path, keys: SessionKeys) -> object | None:
    """The run dir's ``cli`` credentials when the launcher secured the bus (None: an open bus)."""
    try:
        from magrehab.contracts.session_credentials import join_auth as _join
    except ImportError:
        return None
    return _join(run_dir, keys)


def py_spy_dump(pid: int) -> str:
    """Thread stacks of a hung process (py-spy, if installed: ``MAGREHAB_PY_SPY`` or on PATH), for the report."""
    exe = os.environ.get("MAGREHAB_PY_SPY", "py-spy")
    try:
        r = subprocess.run([exe, "dump", "--pid", str(pid)], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"(no py-spy dump: {e})"
    return r.stdout + r.stderr


STALL_FAULTS = ("estimates_stale", "setpoints_stale", "samples_stale")
"""Fault keys a stall of this shared 2-core machine can latch with every input healthy (docs/performance.md)."""

_STALL_LOOP = """
import os, sys, time
min_gap_s, cpu = float(sys.argv[1]), int(sys.argv[2])
if cpu >= 0:
    os.sched_setaffinity(0, {cpu})
last = time.monotonic()
while True:
    time.sleep(0.001)
    now = time.monotonic()
    if now - last > min_gap_s:
        print(time.time_ns(), round((now - last) * 1e6), flush=True)
    last = now
"""


class HostStallMonitor:
    """This machine's freezes as separate processes see them: one 1 ms sleep loop pinned to each CPU, each
    reporting every sleep longer than ``min_gap_s`` (the measurement of docs/performance.md "Host stalls").
    A whole-VM freeze stops every process at once, so it tells a fault the machine latched from one the session
    did. One loop per CPU, because the hypervisor also deschedules a single vCPU now and then (seen: 3-6 of
    ~20 freezes in 20 s were one vCPU's alone): a node running on it stops while the other CPU, and a loop
    that happens to run there, go on (a CI soak latched ``estimates_stale`` with no freeze seen by one loop)."""

    def __init__(self, min_gap_s: float = 0.04) -> None:
        self.stalls: list[tuple[int, float, int]] = []
        """(wall ns at the end of the stall, its length in s, the CPU whose loop saw it; -1: unpinned)."""
        try:
            cpus = sorted(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            cpus = [-1]
        self.procs = [subprocess.Popen([sys.executable, "-c", _STALL_LOOP, str(min_gap_s), str(cpu)],
                                       stdout=subprocess.PIPE, text=True) for cpu in cpus]
        self._pumps = [threading.Thread(target=self._read, args=(proc, cpu), daemon=True)
                       for proc, cpu in zip(self.procs, cpus, strict=True)]
        for pump in self._pumps:
            pump.start()

    def _read(self, proc: subprocess.Popen, cpu: int) -> None:
        for line in proc.stdout:
            end_ns, gap_us = line.split()
            self.stalls.append((int(end_ns), int(gap_us) / 1e6, cpu))

    def longest_s(self, from_ns: int, to_ns: int) -> float:
        """The longest stall, on any CPU, that ended between ``from_ns`` and ``to_ns`` (0 if none)."""
        return max((gap for end, gap, _cpu in self.stalls if from_ns <= end <= to_ns), default=0.0)

    def per_cpu(self) -> dict[int, int]:
        """How many stalls each CPU's loop saw."""
        return dict(collections.Counter(cpu for _end, _gap, cpu in self.stalls))

    def close(self) -> None:
        for proc in self.procs:
            proc.kill()
            proc.wait()
        for pump in self._pumps:
            pump.join(2)


@dataclasses.dataclass(frozen=True)
class LaunchLine:
    """How a running process was started (``/proc/<pid>``), to start it again the same way after a kill."""

    argv: list[str]
    env: dict[str, str]
    cwd: str

    @classmethod
    def of(cls, pid: int) -> LaunchLine:
        proc = Path(f"/proc/{pid}")
        argv = [a.decode() for a in proc.joinpath("cmdline").read_bytes().rstrip(b"\0").split(b"\0")]
        env = dict(kv.decode().split("=", 1) for kv in proc.joinpath("environ").read_bytes().split(b"\0")
                   if b"=" in kv)
        return cls(argv, env, os.readlink(proc / "cwd"))

    def start(self, log: Path) -> subprocess.Popen:
        """The same command again, its output appended to ``log``, in a session of its own."""
        with open(log, "a") as out:
            return subprocess.Popen(self.argv, cwd=self.cwd, env=self.env, stdin=subprocess.DEVNULL, stdout=out,
                                    stderr=out, start_new_session=True)

    def start_until_joined(self, log: Path, joined: Callable[[], bool],
                           keep: Callable[[subprocess.Popen], None]) -> tuple[subprocess.Popen, int]:
        """``start``, then wait up to ``JOIN_RESTART_S`` for ``joined()``. A start that hangs joining the bus (the
        Zenoh start-up deadlock the launcher also handles: session.JOIN_RESTART_S; seen in CI with a restarted
        supervisor) gets its stacks dumped to its log (SIGUSR1), is killed and started once more. ``keep`` gets
        every process started (so the caller kills it at the end). Returns the last one and the hung starts."""
        from magrehab.app.session import JOIN_RESTART_S

        hung = 0
        for attempt in range(2):
            p = self.start(log)
            keep(p)
            deadline = time.monotonic() + JOIN_RESTART_S
            while time.monotonic() < deadline and not joined() and p.poll() is None:
                time.sleep(0.02)
            if joined() or p.poll() is not None or attempt == 1:
                break
            print(f"  ({log.stem} restarted but not on the bus after {JOIN_RESTART_S:g} s: stacks to its log, again)")
            hung += 1
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGUSR1)
            time.sleep(0.3)
            p.kill()
            p.wait()
        return p, hung


def rss_kib(pid: int) -> int | None:
    """VmRSS of ``pid`` in KiB (None once the process is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def cpu_s(pid: int) -> float | None:
    """utime + stime of ``pid`` in seconds (None once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class LiveSession:
    def __init__(self, tmp: Path, prefix: str, protocol: str, *, rate_hz: int | None = None,
                 duration_s: float = 600.0, keep_samples: bool = True, keep_truth: bool = False,
                 extra_args: tuple[str, ...] = ()) -> None:
        self.name = f"{prefix}-{uuid.uuid4().hex[:8]}"
        self.run_dir = tmp / self.name
        self.record = self.run_dir / "session.rrd"
        proto = tmp / f"{prefix}-protocol.toml"
        proto.write_text(protocol)
        argv = [str(MAGREHAB), "session", "start", "--sim", "--no-status", "--session", self.name, "--run-dir",
                str(self.run_dir), "--protocol", str(proto), "--duration", f"{duration_s:g}", "--viewer", "none",
                "--record", str(self.record)]
        if rate_hz is not None:
            argv += ["--rate", str(rate_hz)]
        argv += list(extra_args)  # e.g. --isolate (the deployment)
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        first = self.proc.stdout.readline()
        assert " endpoints " in first, first + self.proc.stderr.read()
        self.out: list[str] = [first.rstrip("\n")]
        self.err: list[str] = []
        self._pumps = [threading.Thread(target=self._pump, args=(s, into), daemon=True)
                       for s, into in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))]
        for t in self._pumps:
            t.start()
        self.endpoints = self.run_dir / "endpoints.json"
        info = json.loads(self.endpoints.read_text())
        self.keys = SessionKeys(self.name)
        bus = BusConfig.joiner(tuple(info["endpoints"].values()))
        auth = join_auth(self.run_dir, self.keys)
        if auth is not None:  # a secured session bus: join as the run dir's ``cli`` identity, as the CLI does
            bus = dataclasses.replace(bus, auth=auth)
        self.node = Node(bus, self.keys, "observer").open()
        self.alive: dict[str, bool] = {}
        """Node name → its liveliness token is up (as this observer sees it)."""
        self.node.watch_liveliness(lambda name, up: self.alive.__setitem__(name, up))
        self.samples: list[Sample] = []
        self.sample_seqs: list[int] = []
        self.estimates: list[EstimateSeq] = []
        self.truth: list[Truth] = []
        self.states: list[tuple[int, SupervisorState]] = []
        self.events: list[Event] = []
        self.link: list[tuple[float, LinkStatus]] = []
        k, now = self.keys, time.monotonic
        if keep_samples:
            self.node.subscribe(k.sample, Sample, self._on_sample)
        else:
            self.node.subscribe(k.sample, Sample, lambda s: self.sample_seqs.append(s.seq))
        if keep_truth:
            self.node.subscribe(k.truth, Truth, self.truth.append)
        self.node.subscribe(k.estimate, EstimateSeq, self.estimates.append)
        self.node.subscribe(k.supervisor_state, SupervisorState, lambda m: self.states.append((time.time_ns(), m)))
        self.node.subscribe(k.events, Event, lambda e: self.events.append(e) if e.kind != "node_status" else None)
        self.node.subscribe(k.link_status, LinkStatus, lambda m: self.link.append((now(), m)))
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll, daemon=True)
        self._poller.start()
        self.wait_for(lambda: any("all nodes up" in line for line in self.out), START_TIMEOUT_S, "nodes up")
        self.up_s = time.monotonic()
        self.pids: dict[str, int] = json.loads((self.run_dir / "pids.json").read_text())
        self.launcher_pid = self.proc.pid
        self.extra_procs: list[subprocess.Popen] = []

    def _on_sample(self, s: Sample) -> None:
        self.samples.append(s)
        self.sample_seqs.append(s.seq)

    @staticmethod
    def _pump(stream, into: list[str]) -> None:
        for line in stream:
            into.append(line.rstrip("\n"))

    def _poll(self) -> None:
        while not self._stop.is_set():
            self.node.poll(0.01)

    # -- helpers ---------------------------------------------------------------------------------------
    def log(self, n: int = 12) -> list[str]:
        return [f"{e.source}:{e.kind}:{e.text}" for e in self.events[-n:]]

    def wait_for(self, cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            assert self.proc.poll() is None, f"session ended while waiting for {what}: {self.out[-3:]} {self.err}"
            assert time.monotonic() < deadline, f"timed out waiting for {what}; events {self.log()}"
            time.sleep(0.01)

    def state(self) -> SupervisorState | None:
        return self.states[-1][1] if self.states else None

    def cli(self, *args: str, expect: int | None = 0) -> str:
        self.cli_started_ns = time.time_ns()
        # Niced: a CLI's start-up (~1 s of imports) must not starve the session's nodes on a 2-core machine.
        p = subprocess.Popen(["nice", "-n", "10", str(MAGREHAB), *args, "--endpoints", str(self.endpoints)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            out, err = p.communicate(timeout=CLI_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            stacks = py_spy_dump(p.pid)
            p.kill()
            out, err = p.communicate()
            raise AssertionError(f"{args}: no exit within {CLI_TIMEOUT_S:g} s; stacks:\n{stacks}\n{out}{err}") from None
        assert expect is None or p.returncode == expect, (args, p.returncode, out, err)
        return out

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGTERM the launcher (a clean stop: motor, nodes, recording footer) and wait for it."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for t in self._pumps:
            t.join(2)
        return self.proc.returncode

    def close(self) -> None:
        self.stop()
        for p in self.extra_procs:  # nodes the test restarted (not the launcher's children)
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        for pid in self.pids.values():  # nothing of ours left behind
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        self._stop.set()
        self._poller.join(2)
        self.node.close()
