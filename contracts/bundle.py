"""Bundles: many per-sample messages in one Zenoh put, for a replay at ``--speed max``.

Why: on this 2-core machine every put and every delivery costs 30-170 µs of wakeups and GIL hand-offs, far
more than the work a message asks for (docs/performance.md, "Where the CPU goes"): a replay spent half its estimator's
time inside ``put``. A bundle carries the messages of up to ``BUNDLE_MAX_SAMPLES`` samples, each still
encoded with its own topic's schema, in publishing order, so a receiver handles them exactly as if they had
come one by one.

The rules (the runtime is ``magrehab.contracts.bus.Node``):

* only the per-sample streams travel in bundles (``BUNDLED_TOPICS``); Events, states, Controls and
  injections are always single puts, so every subscriber — the launcher, the CLI — still sees them;
* a node bundles its outputs only while it handles a bundle: live sessions, where the driver publishes
  single samples, never see one, and the driver never subscribes to bundles (its commands stay single
  puts, checked as always);
* a bundle's sender is the last chunk of its key, ``magrehab/<session>/bundle/<node>``, and a receiver
  takes from it only the topics that sender bundles (``BUNDLERS``); the ACL lets only the supervisor put
  on its own bundle key (it carries commands) and only the replay node on its own;
* at most ``BUNDLE_MAX_BYTES`` per put: Zenoh's lowlatency transport cannot fragment (> 64 KB).
"""

from __future__ import annotations

from collections.abc import Mapping

import msgspec
from magrehab.contracts.graph import BUNDLERS as GRAPH_BUNDLERS

BUNDLERS: Mapping[str, tuple[str, ...]] = GRAPH_BUNDLERS
"""``SessionKeys`` topic → the nodes (by bus identity) whose bundles may carry it (contracts/graph.py). A
receiver subscribes to exactly those bundle keys (no wildcard: a node gets no bundle it has no use for, nor its own)."""
BUNDLED_TOPICS = frozenset(BUNDLERS)
BUNDLE_MAX_SAMPLES = 16
"""Samples per replay bundle: puts and deliveries cut 16-fold (replay 8-13x -> ~20x real time); the replay's
window (128 samples) keeps several bundles in flight."""
BUNDLE_MAX_BYTES = 32 * 1024
"""Encoded bytes per bundle put, well under the lowlatency transport's 64 KB message limit."""


class Bundle(msgspec.Struct, frozen=True, gc=False, tag="bundle", array_like=True):
    """``items``: (topic, that topic's own msgpack encoding), in publishing order."""

    items: list[tuple[str, bytes]]


_ENCODER = msgspec.msgpack.Encoder()
_DECODER = msgspec.msgpack.Decoder(Bundle)


def encode_bundle(items: list[tuple[str, bytes]]) -> bytes:
    return _ENCODER.encode(Bundle(items))


def decode_bundle(payload: bytes) -> list[tuple[str, bytes]] | None:
    """The items, or None for a payload that is not a bundle."""
    try:
        return _DECODER.decode(payload).items
    except (msgspec.DecodeError, msgspec.ValidationError, TypeError, ValueError, RecursionError):
        return None


def sender_of(bundle_key: str) -> str:
    """The node a bundle key belongs to (its last chunk)."""
    return bundle_key.rsplit("/", 1)[-1]


def admitted(topic: str, sender: str) -> bool:
    """May ``sender``'s bundle carry a message of ``topic``?"""
    return sender in BUNDLERS.get(topic, ())


class BundleWriter:
    """Collects encoded messages and cuts them into bundles (pure: the caller puts the payloads)."""

    def __init__(self, max_bytes: int = BUNDLE_MAX_BYTES) -> None:
        self.max_bytes = max_bytes
        self._items: list[tuple[str, bytes]] = []
        self._bytes = 0
        self._ready: list[bytes] = []

    def add(self, topic: str, payload: bytes) -> None:
        if self._items and self._bytes + len(payload) > self.max_bytes:
            self._cut()
        self._items.append((topic, payload))
        self._bytes += len(payload) + len(topic) + 8

    @property
    def empty(self) -> bool:
        return not self._items and not self._ready

    def take(self) -> list[bytes]:
        """Every bundle collected so far, encoded; the writer is empty afterwards."""
        self._cut()
        out, self._ready = self._ready, []
        return out

    def _cut(self) -> None:
        if self._items:
            self._ready.append(encode_bundle(self._items))
            self._items, self._bytes = [], 0
