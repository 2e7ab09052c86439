"""Input freshness: which of a node's input streams went silent, and which came back.

Why not liveliness alone: a hung process (SIGSTOP, a deadlock) keeps its Zenoh token until the lease expires
(~1 s here), but its messages stop at once — only the arrival times tell (STACK.md). Pure bookkeeping: the
caller passes its monotonic clock in, so the rule ("silent for more than ``stale_after_s`` after having spoken
at least once") is testable without waiting.
"""

from __future__ import annotations


class InputFreshness:
    """Arrival times of named inputs → ``went_stale`` / ``arrived`` tell the transitions, once each."""

    def __init__(self, stale_after_s: float) -> None:
        self.stale_after_s = stale_after_s
        self._last_s: dict[str, float] = {}
        self.stale: set[str] = set()

    def arrived(self, name: str, now_s: float) -> bool:
        """Record an arrival; True if ``name`` was stale until now (it came back)."""
        self._last_s[name] = now_s
        if name in self.stale:
            self.stale.discard(name)
            return True
        return False

    def seen(self, name: str) -> bool:
        return name in self._last_s

    def age_s(self, name: str, now_s: float) -> float | None:
        """Seconds since the last arrival, or None if it never arrived."""
        last = self._last_s.get(name)
        return None if last is None else now_s - last

    def is_fresh(self, name: str, now_s: float) -> bool:
        age = self.age_s(name, now_s)
        return age is not None and age <= self.stale_after_s

    def went_stale(self, name: str, now_s: float) -> bool:
        """True exactly once when ``name`` (heard before) has been silent longer than ``stale_after_s``."""
        age = self.age_s(name, now_s)
        if age is None or name in self.stale or age <= self.stale_after_s:
            return False
        self.stale.add(name)
        return True
