"""Recordings of real simulated sessions: complete, verifiable, crash-safe, and independent of the viewer.

Each test runs ``magrehab session start --sim`` as a subprocess with a private HOME/XDG (the viewer binary keeps
its analytics config there; analytics are disabled), watches the bus from a test-side node, and reads the .rrd
back with ``magrehab.viz.recordings.read_recording``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
import uuid
from pathlib import Path

import pytest
from magrehab.contracts.bus import BusConfig, Node
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.messages import Sample
from magrehab.contracts.session_credentials import join_auth
from magrehab.viz.recordings import closed_cleanly, find_unfinished, has_footer, read_recording, verify

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
MAGREHAB = ROOT / ".venv" / "bin" / "magrehab"
KILL_LOSS_BUDGET_US = 1_000_000
"""After a SIGKILL of the viz node the file must hold data up to ≤ 1 s (device time) before the kill."""


def _env(tmp: Path) -> dict[str, str]:
    home = tmp / "home"
    env = dict(os.environ, HOME=str(home), XDG_CONFIG_HOME=str(home / ".config"),
               XDG_DATA_HOME=str(home / ".local/share"), XDG_CACHE_HOME=str(home / ".cache"))
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    return env


class Session:
    """A launcher subprocess plus an observer node on its bus."""

    def __init__(self, tmp: Path, duration_s: float, viewer: str, record: Path) -> None:
        self.name = f"test-{uuid.uuid4().hex[:8]}"
        self.run_dir = tmp / "run"
        self.record = record
        self.proc = subprocess.Popen(
            [str(MAGREHAB), "session", "start", "--sim", "--duration", f"{duration_s:g}", "--viewer", viewer,
             "--record", str(record), "--no-status", "--session", self.name, "--run-dir", str(self.run_dir),
             "--participant", "P01"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(tmp))
        first = self.proc.stdout.readline()
        assert " endpoints " in first, first + self.proc.stderr.read()
        info = json.loads(Path(first.split(" endpoints ", 1)[1].strip()).read_text())
        self.out: list[str] = [first.rstrip("\n")]
        self.err: list[str] = []
        self._readers = [threading.Thread(target=self._pump, args=(self.proc.stdout, self.out), daemon=True),
                         threading.Thread(target=self._pump, args=(self.proc.stderr, self.err), daemon=True)]
        for t in self._readers:
            t.start()
        self.keys = SessionKeys(self.name)
        self.observer = Node(BusConfig.joiner(tuple(info["endpoints"].values()),
                                              auth=join_auth(self.run_dir, self.keys)), self.keys, "observer")
        self.samples: dict[int, Sample] = {}
        self.observer.open()
        self.observer.subscribe(self.keys.sample, Sample, lambda s: self.samples.__setitem__(s.seq, s))

    @staticmethod
    def _pump(stream, into: list[str]) -> None:
        for line in stream:
            into.append(line.rstrip("\n"))

    def poll_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end and self.proc.poll() is None:
            self.observer.poll(0.05)

    def poll_until_samples(self, count: int, timeout_s: float = 60.0) -> None:
        """Until the observer has ``count`` samples (not a fixed wait: on a loaded machine the observer's
        subscription can take seconds to see the first one)."""
        end = time.monotonic() + timeout_s
        while len(self.samples) < count and time.monotonic() < end and self.proc.poll() is None:
            self.observer.poll(0.05)

    def wait_line(self, needle: str, timeout_s: float = 30.0) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for line in self.out:
                if needle in line:
                    return line
            self.observer.poll(0.05)
        raise AssertionError(f"no line with {needle!r}: {self.out[-5:]} {self.err[-5:]}")

    def finish(self, timeout_s: float = 60.0) -> int:
        end = time.monotonic() + timeout_s
        while self.proc.poll() is None and time.monotonic() < end:
            self.observer.poll(0.05)
        self.observer.poll(0.2)
        self.observer.close()
        if self.proc.poll() is None:
            self.proc.kill()
        code = self.proc.wait()
        for t in self._readers:
            t.join(timeout=2)
        return code

    def pid_of(self, module: str) -> int:
        """The pid of the node process running ``module`` for this session (from /proc)."""
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                argv = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if module.encode() in argv and self.name.encode() in argv:
                return int(d.name)
        raise AssertionError(f"no process for {module} of {self.name}")


def test_every_published_sample_is_recorded_bit_exact_with_its_estimate(tmp_path: Path) -> None:
    record = tmp_path / "R.rrd"
    s = Session(tmp_path, 20, "none", record)
    code = s.finish()
    assert code == 0, "\n".join(s.out[-5:] + s.err)
    # The launcher's viz node writes without footer (--no-file-footer: flat memory) and ends the file with
    # /meta/closed; the launcher then writes the footer (magrehab.viz.recordings.finalize): `rerun rrd verify` accepts
    # the file as the session left it, and it is not offered for repair.
    assert has_footer(record)
    assert record not in find_unfinished(tmp_path, now_s=time.time() + 3600)
    ok, line = verify(record)
    assert ok, line
    rec = read_recording(record)
    assert rec.finished
    cols = rec.samples
    index = {int(seq): i for i, seq in enumerate(cols["seq"])}
    assert len(index) == len(cols["seq"]), "a sample recorded twice"
    assert len(s.samples) > 1000
    missing = sorted(set(s.samples) - set(index))
    assert not missing, f"{len(missing)} published samples not in the recording, e.g. {missing[:5]}"
    for seq, sample in s.samples.items():
        i = index[seq]
        for name in Sample.__struct_fields__:
            assert cols[name][i].item() == getattr(sample, name), (seq, name)
    estimated = set(rec.estimates["seq"].tolist())
    assert set(s.samples) <= estimated
    assert rec.meta["participant"] == "P01" and rec.meta["sim"] is True
    assert rec.meta["session"] == s.name and "[magnet]" in rec.meta["platform"]["toml"]
    assert rec.meta["software"]["magrehab"]
    assert any(r["kind"] == "protocol_done" or r["source"] == "supervisor" for r in rec.events)


def test_sigkill_of_the_viz_node_keeps_the_recording_readable_and_recoverable(tmp_path: Path) -> None:
    record = tmp_path / "K.rrd"
    s = Session(tmp_path, 9, "none", record)
    s.wait_line("all nodes up")
    s.poll_until_samples(400)
    assert s.samples, "no samples before the kill"
    kill_device_us = max(x.device_time_us for x in s.samples.values())
    os.kill(s.pid_of("magrehab.nodes.viz"), signal.SIGKILL)
    s.poll_for(1.0)
    after_kill = max(s.samples)
    code = s.finish()
    assert code == 1  # reported: the viz node died
    assert any("--duration" in line for line in s.out), s.out[-5:]  # ... but the session ran to its end
    assert max(s.samples) > after_kill, "samples stopped flowing after the viz node died"
    assert not has_footer(record) and not closed_cleanly(record)
    assert record in find_unfinished(tmp_path, now_s=time.time() + 3600)
    ok, _ = verify(record, footer=False)
    assert not ok
    rec = read_recording(record)
    assert not rec.finished
    last_us = int(rec.samples["device_time_us"].max())
    print(f"device time lost after SIGKILL of viz: {(kill_device_us - last_us) / 1e6:.3f} s")
    assert last_us >= kill_device_us - KILL_LOSS_BUDGET_US, (kill_device_us - last_us) / 1e6
    fixed = tmp_path / "K-fixed.rrd"
    out = subprocess.run([str(MAGREHAB), "recover", str(record), "-o", str(fixed)], capture_output=True, text=True,
                         env=_env(tmp_path), check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(fixed)
    ok, line = verify(fixed)
    assert ok, line
    assert len(read_recording(fixed).samples["seq"]) == len(rec.samples["seq"])


def _dead(pid: int) -> bool:
    """Gone, or a zombie (its parent, the launcher, was killed too: whoever inherits it reaps it)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except (OSError, IndexError):
        return True


def test_sigkill_of_the_whole_session_keeps_the_recording_readable_and_recoverable(tmp_path: Path) -> None:
    """Every process of the session (launcher and nodes) SIGKILLed at once, as a power cut or ``kill -9 -1``
    would: no footer, no ``/meta/closed``, no launcher to finalize. ``report`` reads the file, its last sample is
    within 1 s of device time of the kill, the next session start names it, and ``recover`` makes a file that
    ``rerun rrd verify`` accepts."""
    from magrehab.app.viz_launch import offer_recovery

    record = tmp_path / "W.rrd"
    s = Session(tmp_path, 30, "none", record)
    s.wait_line("all nodes up")
    s.poll_until_samples(400)
    assert s.samples, "no samples before the kill"
    pids = json.loads((s.run_dir / "pids.json").read_text())
    kill_device_us = max(x.device_time_us for x in s.samples.values())
    for pid in [s.proc.pid, *pids.values()]:
        os.kill(pid, signal.SIGKILL)
    s.observer.close()
    s.proc.wait(10)
    for name, pid in pids.items():
        end = time.monotonic() + 10
        while not _dead(pid) and time.monotonic() < end:
            time.sleep(0.05)
        assert _dead(pid), f"{name} survived SIGKILL"

    assert not has_footer(record) and not closed_cleanly(record)
    r = subprocess.run([str(MAGREHAB), "report", str(record), "--json"], capture_output=True, text=True,
                       env=_env(tmp_path), check=False, timeout=120)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["finished"] is False and report["samples"] > 0, report
    rec = read_recording(record)
    last_us = int(rec.samples["device_time_us"].max())
    print(f"device time lost after SIGKILL of the whole session: {(kill_device_us - last_us) / 1e6:.3f} s")
    assert last_us >= kill_device_us - KILL_LOSS_BUDGET_US, (kill_device_us - last_us) / 1e6

    said: list[str] = []
    os.utime(record, (time.time() - 3600, time.time() - 3600))  # quiet for an hour: no session still writing it
    offer_recovery(tmp_path, False, said.append)  # what the next `session start` says (same folder)
    assert said == [f"unfinished recording {record} (no footer): repair it with `magrehab recover {record}`"], said
    fixed = tmp_path / "W-fixed.rrd"
    out = subprocess.run([str(MAGREHAB), "recover", str(record), "-o", str(fixed)], capture_output=True, text=True,
                         env=_env(tmp_path), check=False)
    assert out.returncode == 0, out.stderr
    ok, line = verify(fixed)
    assert ok, line
    assert len(read_recording(fixed).samples["seq"]) == len(rec.samples["seq"])


def _listening(port: int) -> set[str]:
    """Local addresses (hex, as in /proc/net/tcp*) listening on ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            parts = ln.split()
            addr, state = parts[1], parts[3]
            host, p = addr.rsplit(":", 1)
            if state == "0A" and int(p, 16) == port:
                found.add(host)
    return found


def test_web_viewer_binds_loopback_and_its_death_stops_nothing(tmp_path: Path) -> None:
    record = tmp_path / "W.rrd"
    s = Session(tmp_path, 10, "web", record)
    line = s.wait_line("viewer web pid")
    pid = int(line.split(" pid ", 1)[1].split()[0])
    url = line.split(" url ", 1)[1].strip()
    assert url.startswith("http://127.0.0.1:") and "rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" in url
    web_port = int(url.split(":")[2].split("/")[0])
    grpc_port = int(url.split("%3A")[-1].split("%2F")[0])
    s.wait_line("all nodes up")
    for port in (web_port, grpc_port):
        assert _listening(port) == {"0100007F"}, (port, _listening(port))  # 127.0.0.1 only, no tcp6 / 0.0.0.0
    s.poll_for(2.0)
    os.kill(pid, signal.SIGKILL)
    kill_seq = max(s.samples)
    code = s.finish()
    assert code == 0, "\n".join(s.out[-5:] + s.err)
    ok, why = verify(record)
    assert ok, why
    rec = read_recording(record)
    assert rec.samples["seq"].max() > kill_seq + 500  # recorded on for seconds after the viewer died
    assert any(e["kind"] == "viewer_lost" and e["level"] == "warning" for e in rec.events)
    assert any("viewer process" in t["text"] for t in rec.text_log)


def _footerless(path: Path, closed: bool, footer: bool = False) -> Path:
    """A small recording written like the live viz node's file (footer-less unless ``footer``)."""
    import numpy as np
    import rerun as rr
    import rerun.blueprint as rrb
    from magrehab.viz.recordings import CLOSED_ENTITY

    rec = rr.RecordingStream("magrehab", recording_id=str(uuid.uuid4()))
    rec.set_sinks(rr.FileSink(str(path), write_footer=footer),  # a blueprint, as the viz node: two stores
                  default_blueprint=rrb.Blueprint(rrb.TimeSeriesView(origin="/raw")))
    for b in range(5):
        seq = np.arange(b * 10, b * 10 + 10, dtype=np.int64)
        rr.send_columns("/raw/sample", indexes=[rr.TimeColumn("sample", sequence=seq)],
                        columns=rr.AnyValues.columns(seq=seq), recording=rec)
        rec.flush(timeout_sec=5)
    if closed:
        rec.log(CLOSED_ENTITY, rr.TextDocument("{}"), static=True)
        rec.flush(timeout_sec=5)
    rec.disconnect()
    return path


def test_a_footerless_recording_is_finished_only_when_it_ends_with_the_closed_marker(tmp_path: Path) -> None:
    closed = _footerless(tmp_path / "closed.rrd", closed=True)
    killed = _footerless(tmp_path / "killed.rrd", closed=False)
    footer = _footerless(tmp_path / "footer.rrd", closed=False, footer=True)
    truncated = tmp_path / "truncated.rrd"
    truncated.write_bytes(closed.read_bytes()[:-7])  # a kill in the middle of the last message
    assert closed_cleanly(closed) and read_recording(closed).finished
    assert not closed_cleanly(killed) and not read_recording(killed).finished
    assert not closed_cleanly(truncated)
    assert has_footer(footer) and not closed_cleanly(footer)
    assert find_unfinished(tmp_path, now_s=time.time() + 3600) == [killed, truncated]
    assert verify(closed, footer=False)[0] and not verify(closed)[0]
    assert not verify(killed, footer=False)[0]
    assert verify(footer)[0]


def test_a_killed_viz_node_takes_its_viewer_with_it(tmp_path: Path) -> None:
    """The viewer binary is the viz node's child in its own process group: when the node is SIGKILLed (the
    launcher does so to a node that does not join), the viewer must not stay behind serving."""
    code = ("import time\n"
            "from magrehab.contracts.bus import free_tcp_ports\n"
            "from magrehab.viz.viewer import ViewerProcess\n"
            "g, w = free_tcp_ports(2)\n"
            "v = ViewerProcess.web('127.0.0.1', g, w, '256MiB', None)\n"
            "print(v.pid, flush=True)\n"
            "time.sleep(120)\n")
    parent = subprocess.Popen([str(ROOT / ".venv" / "bin" / "python"), "-c", code], stdout=subprocess.PIPE,
                              text=True, cwd=tmp_path, env=dict(os.environ, HOME=str(tmp_path)))
    try:
        viewer_pid = int(parent.stdout.readline())
        assert Path(f"/proc/{viewer_pid}").exists()
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 15
        while Path(f"/proc/{viewer_pid}").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not Path(f"/proc/{viewer_pid}").exists()
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
