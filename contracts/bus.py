"""The Zenoh bus: session configuration, per-key QoS and the runtime every node process uses.

Why it looks like this (evidence in docs/bus.md):

* peer mode, no router, multicast scouting off, explicit endpoints; loopback unless told otherwise (a peer
  with no ``listen`` endpoint would listen on all interfaces);
* every node listens on its own endpoint and connects to the others' (the session launcher hands out the
  ports); gossip scouting fills in the rest of the mesh, ``connect/retry`` at a constant 100 ms makes
  start order irrelevant and brings a restarted node back within ~0.1-0.2 s;
* lease 1 s: a frozen peer's liveliness token goes within about a second (default 10 s);
* ``lowlatency`` transport with QoS off: 64 B round trip p50 ~130 vs ~170 µs here (1.2-1.3x; the 4x of
  STACK.md only shows with busy-polling receivers); it ignores priorities and cannot fragment (> 64 KB
  messages; ours are < 1 KB); congestion control BLOCK still holds (10 k messages, none lost). A peer
  with ``lowlatency=False`` still interoperates (the transport falls back);
* received samples go from Zenoh's thread into one queue and are decoded and handled on ONE thread, so
  node handlers never run concurrently and never stall Zenoh's network threads.
"""

from __future__ import annotations

import collections
import contextlib
import faulthandler
import json
import logging
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import msgspec
import zenoh
from magrehab.contracts.bundle import BUNDLED_TOPICS, BUNDLERS, BundleWriter, admitted, decode_bundle, sender_of
from magrehab.contracts.bus_security import BusAuth, BusTls, dial_targets
from magrehab.contracts.keys import SessionKeys, check_name
from magrehab.contracts.messages import Codec

log = logging.getLogger(__name__)

DEFAULT_LEASE_MS = 1000
"""Link lease: a frozen (not dead) peer is declared gone after about this long."""
DEFAULT_RETRY_MS = 100
"""Constant connect retry period: how soon a started / restarted peer is (re)joined."""


@dataclass(frozen=True)
class BusConfig:
    """How one node joins the session's Zenoh network (peer to peer, explicit endpoints)."""

    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    connect: tuple[str, ...] = ()
    mode: Literal["peer", "client"] = "peer"
    multicast_scouting: bool = False
    gossip_scouting: bool = True
    lowlatency: bool = True
    lease_ms: int = DEFAULT_LEASE_MS
    retry_ms: int = DEFAULT_RETRY_MS
    extra: dict[str, Any] = field(default_factory=dict)
    """Further raw Zenoh settings, ``{"path/in/config": value}``."""
    auth: BusAuth | None = None
    """User/password identity, dictionary and ACL (contracts/bus_security.py); None = an open bus."""
    tls: BusTls | None = None
    """Certificates for ``tls/`` endpoints (mTLS by default)."""

    @classmethod
    def loopback_mesh(cls, ports: dict[str, int], node: str, oriented: bool = False, **kw: Any) -> BusConfig:
        """A node of a local session: listen on ``ports[node]``, connect to every other node's port.

        ``oriented``: connect only to the nodes after this one in the dialling order, so each pair is
        dialled once, by the sender of restricted keys (required by the ACL: bus_security.dial_targets).
        """
        own = ports[node]
        peers = dial_targets(node, ports) if oriented else [n for n in sorted(ports) if n != node]
        return cls(listen=(f"tcp/127.0.0.1:{own}",), connect=tuple(f"tcp/127.0.0.1:{ports[n]}" for n in peers),
                   **kw)

    @classmethod
    def joiner(cls, connect: tuple[str, ...], connect_timeout_ms: int = 5000, **kw: Any) -> BusConfig:
        """An ad-hoc process that joins a running session (the CLI, an observer): it dials every node itself,
        with no listener and no gossip, and ``open()`` waits (up to ``connect_timeout_ms``) for those links,
        so no link opens while it declares. Links opening during a declaration can deadlock Zenoh 1.10's
        routing (eclipse-zenoh/zenoh#2581): about 1 CLI command in 20 hung in ``declare_token`` with a
        listener and gossip, none in 140 without (docs/bus.md "Joining a running session")."""
        extra = {"connect/timeout_ms": int(connect_timeout_ms), **kw.pop("extra", {})}
        return cls(listen=(), connect=connect, gossip_scouting=False, extra=extra, **kw)

    def to_zenoh_config(self) -> zenoh.Config:
        """The ``zenoh.Config`` for this node (JSON5 inserts, see STACK.md)."""
        c = zenoh.Config()
        settings: dict[str, Any] = {
            "mode": self.mode,
            "listen/endpoints": list(self.listen),
            "connect/endpoints": list(self.connect),
            "scouting/multicast/enabled": self.multicast_scouting,
            "scouting/gossip/enabled": self.gossip_scouting,
            "transport/link/tx/lease": int(self.lease_ms),
        }
        if self.connect:
            # Retry forever in the background (-1) instead of failing open() when a peer is not up yet.
            settings["connect/timeout_ms"] = -1
            settings["connect/exit_on_failure"] = False
            settings["connect/retry"] = {"period_init_ms": int(self.retry_ms),
                                         "period_max_ms": int(self.retry_ms), "period_increase_factor": 1}
        if self.lowlatency:
            settings["transport/unicast/lowlatency"] = True
            settings["transport/unicast/qos/enabled"] = False
        for secured in (self.tls, self.auth):  # auth last: its ACL (usernames) wins over a certificate one
            if secured is not None:
                settings.update(secured.settings())
        settings.update(self.extra)
        for key, value in settings.items():
            try:
                c.insert_json5(key, json.dumps(value))
            except zenoh.ZError:
                if key.startswith("transport/auth"):  # Zenoh's message may quote the value: never a password
                    raise ValueError(f"Zenoh refused the setting {key!r}") from None
                raise
        return c


@dataclass(frozen=True)
class KeyQos:
    """Publisher QoS of one topic."""

    congestion: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool
    reliable: bool = True


_BLOCK, _DROP = zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP
QOS_BY_TOPIC: dict[str, KeyQos] = {
    # Lost samples/estimates/commands would break "same input, same output" and the safety chain: BLOCK.
    "sample": KeyQos(_BLOCK, zenoh.Priority.DATA_HIGH, express=True),
    "estimate": KeyQos(_BLOCK, zenoh.Priority.DATA_HIGH, express=True),
    "setpoint": KeyQos(_BLOCK, zenoh.Priority.DATA_HIGH, express=True),
    "command": KeyQos(_BLOCK, zenoh.Priority.REAL_TIME, express=True),
    "supervisor_state": KeyQos(_BLOCK, zenoh.Priority.INTERACTIVE_HIGH, express=True),
    "device_event": KeyQos(_BLOCK, zenoh.Priority.INTERACTIVE_HIGH, express=True),
    "control": KeyQos(_BLOCK, zenoh.Priority.INTERACTIVE_HIGH, express=True),
    "inject": KeyQos(_BLOCK, zenoh.Priority.INTERACTIVE_HIGH, express=True),
    "events": KeyQos(_BLOCK, zenoh.Priority.DATA, express=False),
    "truth": KeyQos(_BLOCK, zenoh.Priority.DATA, express=False),
    # Periodic, superseded by the next one a second later: never worth blocking the driver for.
    "link_status": KeyQos(_DROP, zenoh.Priority.DATA_LOW, express=False),
}
DEFAULT_QOS = KeyQos(_BLOCK, zenoh.Priority.DATA, express=False)

Handler = Callable[[Any], None]
LivelinessHandler = Callable[[str, bool], None]
_STOP = object()


class Node:
    """One node's bus runtime: session, liveliness token, publishers, subscribers, one handler thread.

    Handlers (``subscribe``, ``watch_liveliness``, ``every``) all run on the thread that calls ``run()``
    (or ``poll()``), in arrival order. Malformed payloads are counted in ``dropped_malformed`` and dropped.
    """

    def __init__(self, config: BusConfig, keys: SessionKeys, name: str, ordered: bool = True) -> None:
        """``ordered``: callbacks on Zenoh's receiving thread (``direct``: one sender's messages in the order
        sent, what the session's nodes need); False for short-lived joiners (the CLI), which use zenoh-python's
        default relay threads."""
        self.config = config
        self._wrap = direct if ordered else (lambda fn: fn)
        self.keys = keys
        self.name = check_name(name, "node name")
        self.dropped_malformed: dict[str, int] = {}
        self.handler_errors: dict[str, int] = {}
        self.received: dict[str, int] = {}
        self.counters: dict[str, int] = {}
        """A node's own counters for its status report (e.g. the supervisor's ``unpaired_estimates``)."""
        self._topic_of = {v: k for k, v in keys.topics().items()}
        self._inbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._deferred: collections.deque[Any] = collections.deque()
        """Items of ``deferred`` subscriptions: appended by Zenoh's thread without waking the handler thread."""
        self._stop = threading.Event()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._codecs: dict[str, Codec] = {}
        self._subscribers: list[Any] = []
        self._handlers: dict[str, tuple[Codec, Handler]] = {}
        self._timers: list[list[Any]] = []
        self._session: zenoh.Session | None = None
        self._token: Any = None
        self._bundled: dict[str, str] = {}
        """Topic → key of the subscriptions that also take that topic's messages out of bundles."""
        self._bundle_key = keys.bundle(self.name)
        self._bundle_keys: set[str] = set()
        self._bundle_out: BundleWriter | None = None
        """Set while a bundle is handled: outputs on ``BUNDLED_TOPICS`` are collected into bundles too."""

    # -- lifecycle -----------------------------------------------------------------------------------
    def open(self) -> Node:
        """Open the Zenoh session and declare this node's liveliness token.

        SIGUSR1 then prints every thread's Python stack to stderr: the launcher asks for them from a node that
        has not joined in time (``session.JOIN_RESTART_S``) before it starts the node again."""
        if self._session is None:
            with contextlib.suppress(ValueError, AttributeError, OSError):  # not on this platform / interpreter
                faulthandler.register(signal.SIGUSR1, all_threads=True)
            self._session = zenoh.open(self.config.to_zenoh_config())
            self._token = self._session.liveliness().declare_token(self.keys.alive(self.name))
        return self

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("Node.open() first")
        return self._session

    def __enter__(self) -> Node:
        return self.open()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM end ``run()`` cleanly (call from the main thread)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stop())

    def stop(self) -> None:
        """Ask ``run()`` to return; safe from signal handlers and other threads."""
        self._stop.set()
        self._inbox.put(_STOP)

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def close(self) -> None:
        """Undeclare subscribers, publishers and the token, then close the session (idempotent)."""
        if self._session is None:
            return
        for sub in self._subscribers:
            _quietly(sub.undeclare)
        for pub in self._publishers.values():
            _quietly(pub.undeclare)
        if self._token is not None:
            _quietly(self._token.undeclare)
        _quietly(self._session.close)
        self._subscribers.clear()
        self._publishers.clear()
        self._token = None
        self._session = None

    # -- publishing ----------------------------------------------------------------------------------
    def publisher(self, key: str, type_: type[msgspec.Struct]) -> zenoh.Publisher:
        """Declare (once) the publisher of ``key`` with its topic's QoS."""
        pub = self._publishers.get(key)
        if pub is None:
            qos = QOS_BY_TOPIC.get(self._topic_of.get(key, ""), DEFAULT_QOS)
            pub = self.session.declare_publisher(
                key, congestion_control=qos.congestion, priority=qos.priority, express=qos.express,
                reliability=zenoh.Reliability.RELIABLE if qos.reliable else zenoh.Reliability.BEST_EFFORT)
            self._publishers[key] = pub
            self._codecs[key] = Codec(type_)
        return pub

    def publish(self, key: str, msg: msgspec.Struct) -> None:
        """Encode and put ``msg`` on ``key`` (declaring its publisher on first use); while bundling, a
        message of a bundled topic is collected instead (``flush_bundle`` puts it)."""
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.publisher(key, type(msg))
        payload = self._codecs[key].encode(msg)
        out = self._bundle_out
        if out is not None:
            topic = self._topic_of.get(key)
            if topic in BUNDLED_TOPICS:
                out.add(topic, payload)
                return
            self.flush_bundle()  # what was collected goes first: receivers see our messages in order
        pub.put(payload)

    def bundle_as(self, sender: str) -> None:
        """Put bundles under ``sender`` instead of the node's name (the replay node is ``driver`` by liveliness
        but ``replay`` by identity); before the first bundle."""
        self._bundle_key = self.keys.bundle(sender)

    def start_bundle(self) -> None:
        """From now on collect bundled-topic outputs into bundles (contracts/bundle.py)."""
        if self._bundle_out is None:
            self._bundle_publisher()
            self._bundle_out = BundleWriter()

    def flush_bundle(self, keep_bundling: bool = True) -> int:
        """Put what has been collected as bundles on this node's bundle key; returns the puts made."""
        out = self._bundle_out
        if out is None:
            return 0
        if not keep_bundling:
            self._bundle_out = None
        if out.empty:
            return 0
        pub = self._bundle_publisher()
        payloads = out.take()
        for payload in payloads:
            pub.put(payload)
        return len(payloads)

    def publish_raw(self, key: str, payload: bytes) -> None:
        """Put raw bytes (tests and fault injection: deliberately malformed payloads)."""
        self.session.put(key, payload, congestion_control=_BLOCK)

    # -- receiving -----------------------------------------------------------------------------------
    def subscribe(self, key: str, type_: type[msgspec.Struct], handler: Handler, bundled: bool = False,
                  deferred: bool = False, with_payload: bool = False) -> None:
        """Call ``handler(msg)`` on the handler thread for each well-formed ``type_`` message on ``key``;
        ``bundled``: also for those that come in other nodes' bundles (contracts/bundle.py).

        ``deferred``: the message does not wake the handler thread; it is handled at the thread's next wake-up
        (a timer, or any other message, before which it is handled: arrival order is kept). For a recorder of
        thousands of messages a second: each wake-up costs more than the message (docs/performance.md).
        ``with_payload``: ``handler(msg, payload)``, the message's bytes as received (to store, not re-encode)."""
        self._handlers[key] = (Codec(type_), handler, with_payload)
        self.dropped_malformed.setdefault(key, 0)
        self.received.setdefault(key, 0)
        put = self._deferred.append if deferred else self._inbox.put

        def on_sample(sample: zenoh.Sample, _key: str = key) -> None:  # Zenoh's thread: copy and queue only
            put((_key, sample.payload.to_bytes()))

        self._subscribers.append(self.session.declare_subscriber(key, self._wrap(on_sample)))
        topic = self._topic_of.get(key)
        if bundled and topic in BUNDLED_TOPICS:
            self._bundled[topic] = key
            for sender in BUNDLERS[topic]:
                self._subscribe_bundles(self.keys.bundle(sender), deferred)

    def _bundle_publisher(self) -> zenoh.Publisher:
        """This node's bundle publisher, declared once (early: a fresh publisher's first put can lag)."""
        pub = self._publishers.get(self._bundle_key)
        if pub is None:
            pub = self.session.declare_publisher(self._bundle_key, congestion_control=_BLOCK,
                                                 priority=zenoh.Priority.DATA_HIGH, express=True)
            self._publishers[self._bundle_key] = pub
        return pub

    def _subscribe_bundles(self, key: str, deferred: bool = False) -> None:
        """Take the bundles put on ``key`` (once per key; never our own; ``deferred`` as for ``subscribe``)."""
        if key == self._bundle_key or key in self._bundle_keys:
            return
        self._bundle_keys.add(key)
        self._bundle_publisher()  # a node that takes bundles answers with bundles
        self.dropped_malformed.setdefault("bundle", 0)
        self.received.setdefault("bundle", 0)
        put = self._deferred.append if deferred else self._inbox.put

        def on_bundle(sample: zenoh.Sample, _key: str = key) -> None:
            put(("\0bundle", _key, sample.payload.to_bytes()))

        self._subscribers.append(self.session.declare_subscriber(key, self._wrap(on_bundle)))

    def watch_liveliness(self, on_change: LivelinessHandler, prefix: str | None = None) -> None:
        """Call ``on_change(node, alive)`` for tokens under ``prefix`` (default: every node of the session).

        Tokens present at declaration are reported first (history), so a late starter sees who is up.
        """
        key = prefix if prefix is not None else self.keys.alive_all
        put = self._inbox.put
        put_kind = zenoh.SampleKind.PUT

        def on_token(sample: zenoh.Sample) -> None:
            put(("\0alive", str(sample.key_expr), sample.kind == put_kind, on_change))

        self._subscribers.append(self.session.liveliness().declare_subscriber(key, self._wrap(on_token),
                                                                              history=True))

    def every(self, period_s: float, fn: Callable[[], None]) -> None:
        """Call ``fn()`` about every ``period_s`` on the handler thread (heartbeats, status, staleness)."""
        self._timers.append([time.monotonic() + period_s, period_s, fn])

    def poll(self, timeout_s: float = 0.0) -> int:
        """Handle what has arrived (waiting up to ``timeout_s`` for the first item); returns items handled."""
        n = 0
        deadline = time.monotonic() + timeout_s
        while True:
            n += self._drain_deferred()
            wait = self._run_timers(deadline)
            try:
                item = self._inbox.get(timeout=wait) if wait > 0 else self._inbox.get_nowait()
            except queue.Empty:
                if time.monotonic() >= deadline:
                    return n + self._drain_deferred()
                continue
            n += self._drain_deferred()  # what arrived before the item goes first
            if item is _STOP:
                return n
            self._dispatch(item)
            n += 1
            deadline = 0.0  # after the first item, only drain what is already queued

    def run(self) -> None:
        """Handle messages and timers until ``stop()`` (or SIGINT/SIGTERM after install_signal_handlers)."""
        while not self._stop.is_set():
            self.poll(0.1)

    def _run_timers(self, deadline: float) -> float:
        now = time.monotonic()
        nxt = deadline
        for t in self._timers:
            if now >= t[0]:
                t[0] = max(t[0] + t[1], now)
                self._call("timer", t[2])
            nxt = min(nxt, t[0])
        return max(0.0, nxt - time.monotonic())

    def _drain_deferred(self) -> int:
        """Handle the deferred items that have arrived, in arrival order."""
        box = self._deferred
        n = 0
        while box:
            self._dispatch(box.popleft())
            n += 1
        return n

    def _dispatch(self, item: tuple) -> None:
        if item[0] == "\0alive":
            _, key, alive, on_change = item
            node = self.keys.node_of(key) or key
            self._call("liveliness", on_change, node, alive)
            return
        if item[0] == "\0bundle":
            self._dispatch_bundle(item[1], item[2])
            return
        key, payload = item
        self._deliver(key, payload)

    def _deliver(self, key: str, payload: bytes) -> None:
        """Decode one message of ``key`` and hand it to its handler (malformed: counted and dropped)."""
        codec, handler, with_payload = self._handlers[key]
        msg = codec.decode(payload)
        if msg is None:
            self.dropped_malformed[key] += 1
            return
        self.received[key] += 1
        if with_payload:
            self._call(key, handler, msg, payload)
        else:
            self._call(key, handler, msg)

    def _dispatch_bundle(self, key: str, payload: bytes) -> None:
        """Each item as if it had come alone, in order; our outputs meanwhile go out bundled too."""
        items = decode_bundle(payload)
        if items is None:
            self.dropped_malformed["bundle"] += 1
            return
        self.received["bundle"] += 1
        sender = sender_of(key)
        bundling = self._bundle_out is not None
        self.start_bundle()
        try:
            for topic, raw in items:
                sub_key = self._bundled.get(topic)
                if sub_key is None:
                    continue  # a topic this node does not take (or not from bundles)
                if not admitted(topic, sender):
                    self.dropped_malformed["bundle"] += 1
                    continue
                self._deliver(sub_key, raw)
        finally:
            if not bundling:  # else the node bundles its own outputs and flushes them when it chooses
                self._call("bundle", self.flush_bundle, False)

    def _call(self, what: str, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:
            self.handler_errors[what] = self.handler_errors.get(what, 0) + 1
            log.exception("%s: handler for %s raised", self.name, what)


def direct(fn: Callable[[Any], None]) -> zenoh.handlers.Callback:
    """A subscriber callback run on Zenoh's own receiving thread (``indirect=False``).

    Why: a plain Python callable gets one relay thread *per subscriber* (zenoh-python's default
    ``indirect=True``), so messages of different keys from one sender reach the inbox in whatever order
    those threads win the GIL — a replay's set-points were seen 40 samples behind its samples' estimates,
    and an ``inputs_through`` Event ahead of the set-points it vouched for. On the receiving thread, what
    one peer sent arrives in the order it was sent, with one thread hop less. The callbacks only copy the
    payload into the inbox, so Zenoh's thread is never held up.
    """
    return zenoh.handlers.Callback(fn, indirect=False)


def _quietly(fn: Callable[[], Any]) -> None:
    try:
        fn()
    except Exception as e:  # already undeclared / session gone: nothing left to release
        log.debug("ignored during close: %s", e)


def free_tcp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """``n`` currently free TCP ports on ``host`` (for sessions and tests; never a fixed port)."""
    import socket

    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind((host, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def endpoints(values: Iterable[str]) -> tuple[str, ...]:
    """Normalize CLI endpoint lists (``--connect a,b --connect c``) to a tuple."""
    return tuple(e.strip() for v in values for e in v.split(",") if e.strip())
