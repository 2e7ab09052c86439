"""Pairing estimate N with set-point N and sample N's device flags, by seq (pure: no bus, no clock).

Why (docs/replay.md, "Determinism"): the supervisor decides once per estimate, from the estimate, the
scheduler's set-point of the same sample and that sample's device flags. The three come from three
senders (estimator, scheduler, driver), so which arrives first depends on timing; decided by seq, the same
samples give the same decisions live and in replay.

An estimate waits until what it lacks is **settled**: the thing itself has arrived, or it never will —

* a later set-point / sample has arrived (each sender publishes in seq order, and one sender's messages
  reach the supervisor in that order: ``bus.direct``);
* an ``inputs_through`` watermark covers it (a replay says "every sample and set-point up to N is out"
  before a barrier, at its end and when it has waited);
* or it has waited ``pair_wait_s`` (10 ms live: a late set-point must not hold a stop; a replay waits
  however long it takes, so the clock never decides), or ``pending_max`` estimates are queued (64 live; a
  replay sets more than its window can hold, so how many wait never decides either: a supervisor lagging
  under load got estimates up to 80 samples ahead of their set-points, each from another sender's link).

An estimate whose set-point does not come gets the latest **earlier** set-point still kept (never a later
one: which later ones have arrived depends on timing), or None when set-points are stale.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

KEPT = 256
"""Flags and set-points of the last 256 samples, looked up by seq."""
EARLIER_SETPOINT_SPAN = 128
"""How far back an unpaired estimate looks for an earlier set-point (half the ring: slots a replay window
ahead may overwrite are never searched)."""
PENDING_MAX = 64
"""Estimates held waiting (live); beyond this the oldest is decided without waiting."""

E = TypeVar("E")
S = TypeVar("S")


@dataclass(frozen=True)
class Paired(Generic[E, S]):
    """One estimate ready to decide, with what it was paired with."""

    estimate: E
    setpoint: S | None
    """Its own set-point, else the latest earlier one (``paired`` False), else None."""
    flags: int
    """Its sample's device flags, else the latest sample's."""
    paired: bool


class InputPairing(Generic[E, S]):
    """Holds estimates until their set-points and flags are settled; ``ready`` hands them out in seq order.

    Estimates and set-points are anything with an int ``seq``; ``now_s`` is any monotonic clock.
    """

    def __init__(self, pair_wait_s: float, pending_max: int = PENDING_MAX) -> None:
        self.pair_wait_s = pair_wait_s
        self.pending_max = pending_max
        self._flags: list[tuple[int, int]] = [(-1, 0)] * KEPT
        self._last_flags = 0
        self._last_sample_seq = -1
        self._setpoints: list[S | None] = [None] * KEPT
        self._newest_setpoint_seq = -1
        self._through = -1
        self._pending: list[tuple[E, float]] = []
        self.unpaired = 0
        """Estimates decided without their own set-point."""

    # -- inputs ------------------------------------------------------------------------------------------
    def sample(self, seq: int, flags: int) -> None:
        self._flags[seq % KEPT] = (seq, flags)
        self._last_flags = flags
        self._last_sample_seq = max(self._last_sample_seq, seq)

    def setpoint(self, sp: S) -> None:
        seq = sp.seq  # type: ignore[attr-defined]
        self._setpoints[seq % KEPT] = sp
        self._newest_setpoint_seq = max(self._newest_setpoint_seq, seq)

    def estimate(self, e: E, now_s: float) -> None:
        self._pending.append((e, now_s))

    def inputs_through(self, seq: int) -> None:
        """Every sample and set-point up to ``seq`` has been sent: nothing missing up to there will come."""
        self._through = max(self._through, seq)

    # -- output ------------------------------------------------------------------------------------------
    def ready(self, now_s: float, setpoints_fresh: bool) -> list[Paired[E, S]]:
        """The waiting estimates that can be decided now, oldest first (stops at the first that must wait)."""
        out: list[Paired[E, S]] = []
        while self._pending:
            e, arrived = self._pending[0]
            seq = e.seq  # type: ignore[attr-defined]
            sp = self.own_setpoint(seq)
            flags_here = self._flags[seq % KEPT][0] == seq
            if (sp is None or not flags_here) and not self._settled(seq, sp is not None, flags_here) \
                    and now_s - arrived < self.pair_wait_s and len(self._pending) <= self.pending_max:
                break
            self._pending.pop(0)
            paired = sp is not None
            if not paired:
                self.unpaired += 1
                sp = self.earlier_setpoint(seq) if setpoints_fresh else None
            out.append(Paired(e, sp, self._flags[seq % KEPT][1] if flags_here else self._last_flags, paired))
        return out

    @property
    def waiting(self) -> int:
        return len(self._pending)

    def own_setpoint(self, seq: int) -> S | None:
        sp = self._setpoints[seq % KEPT]
        return sp if sp is not None and sp.seq == seq else None  # type: ignore[attr-defined]

    def earlier_setpoint(self, seq: int) -> S | None:
        """The latest set-point of an earlier sample still kept, or None."""
        for s in range(seq - 1, max(seq - EARLIER_SETPOINT_SPAN, -1), -1):
            sp = self._setpoints[s % KEPT]
            if sp is not None and sp.seq == s:  # type: ignore[attr-defined]
                return sp
        return None

    def _settled(self, seq: int, have_setpoint: bool, have_flags: bool) -> bool:
        if self._through >= seq:
            return True
        return ((have_setpoint or self._newest_setpoint_seq > seq)
                and (have_flags or self._last_sample_seq > seq))
