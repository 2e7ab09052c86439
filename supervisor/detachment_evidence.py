"""Detachment evidence that holds whatever the platform's parameters: the watchdog's detector (pure).

The model's peak force and critical offset are the platform file's; a real coupling may be 30 % weaker or
stronger (a weaker magnet, a thicker plate). So no rule here needs the true peak; each reads a change:

- armed: the transmitted force reached ``arm_fraction`` of the model's peak (below the weakest coupling's);
- collapse: the force fell by ``collapse_drop`` from its maximum within ``collapse_window_s``, and its
  steepest fall over ``steepest_window_s`` was fast (a tail being slid down, not a load let go);
- top mass gone: the bottom magnet's force balance (motor force − m1·a1 − b1·v1, the coupling force) fell
  below ``gone_fraction`` of that maximum within ``gone_window_s``: the bottom magnet moves alone (used
  while the laser is not healthy: with it, the laser rules confirm);
- laser run: the laser health is ``failed`` (gate-rejected readings for ≥ 0.15 s, no accepted one between)
  while armed or within ``laser_after_armed_s`` of it, the force down to ``gone_fraction``: the coupled
  model and the laser disagree for good;
- laser offset: the healthy laser's offset is past the critical offset and the force no longer holds (below
  the arming level, or down by ``collapse_drop`` from its crest);
- laser innovations: the sensor filter's last ``run_readings`` laser innovations all lie on the parting's side
  (the laser sees the top magnet farther behind than the coupled model puts it), each by a robust σ of the
  recent innovations, together by ``run_sum_sigma``, while armed and the force is falling from its crest;
- pre-alarm: the force reached ``prealarm_fraction`` of the limit, the adapted peak or 1 + ``parted_margin``
  times the crest of a parting the supervisor acted on when lower than the model's, never higher (the
  model-based warning: slower motion).

A confirmation is any of collapse, top mass gone, laser run (while armed), laser offset, laser innovations.
The thresholds are fractions of the force's own recent maximum (the laser innovations': of their own recent
spread), except the arming and pre-alarm levels, which only have to lie below the weakest coupling's peak and
above what a resting arm transmits; docs/detection.md gives the derivations and the figures on the sweep.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple


@dataclass(frozen=True)
class EvidenceTuning:
    # Arming: a fraction of the peak limit. The sweep's weakest coupling (Kd 0.7, plate 1.15) peaks at 0.7 Fp;
    # 0.5 leaves room for the force balance's lag, and is 7 N on this platform: above a resting arm's
    # 1–3 N RMS push plus friction (≤ 3 N).
    arm_fraction: float = 0.65
    # Collapse: a drop of 35 % from the maximum of the last 40 ms. Past the true peak the force follows the tail
    # F = Fp/(1+u²)², u = (|D| − Dp)/L: 35 % is u ≈ 0.45, ~2 mm past the crossing (L ≈ 4.3 mm). The window is
    # the time that takes at the slowest parting the rate rule below admits (w/L = 15/0.97 per s: 0.45/15.5 =
    # 29 ms), + 2 samples (the crest read on the mean, the read-out): 40 ms, for any L, since both are relative.
    # A held load let go that needs longer is no parting (50 ms let 45-50 ms falls of released spasms through).
    collapse_drop: float = 0.35
    collapse_window_s: float = 0.040
    # ... and the steepest fall over 20 ms at least this fraction of the crest per second. The tail is steepest
    # at u = 1/√3, at 0.97·Fp·w/L: 15/s is a relative speed w ≈ 7 cm/s there, which partings of the sweep
    # exceed (they accelerate: the load the coupling no longer holds pushes the top magnet off; 24–66/s
    # measured). A held load let go falls at its own pace: a 0.2–0.4 s half-sine spasm ending loses at most
    # π/T of its amplitude per second, a relaxing limb less; measured ≤ 13/s on held spasms.
    steepest_window_s: float = 0.020
    steepest_min_rate_per_s: float = 15.0
    # Crests and the steepest fall are read on the force averaged over this long (3 samples at 200 Hz): the
    # force balance differentiates v1, and its one-sample spikes (±1 N) made crests and falls that were not
    # there: a 9 N push read 9.2, at the arming level, and a spasm the other way swung it through zero as
    # steeply as a parting. The crest must reach the arming level on the mean. A true crest is flat, a
    # parting's fall lasts 20+ ms: the mean keeps both (the weakest coupling's sharpest crest reads 9.1 N).
    smoothing_window_s: float = 0.015
    # Top mass gone: the balance below 25 % of its maximum of the last 75 ms. The parting's tail reaches 25 %
    # at u = 1 (one tail length, ~5 mm past the peak): at the slowest parting the rate rule admits that is
    # 1/15.5 s = 65 ms, + 2 samples: 75 ms. A held spasm let go (a half-sine of 0.2-0.4 s) takes ≥ 0.42·T =
    # 84 ms from its crest to 25 %, a push at the voluntary band's top (1.5 Hz) 0.14 s (100 ms let released
    # spasms under a laser block through, at 80-95 ms).
    gone_fraction: float = 0.25
    gone_window_s: float = 0.075
    # Only without a healthy laser: with one, the laser rules confirm a parting within ~0.1 s.
    # ... and not for this long after a reset (a re-attachment, an operator reset): the resumed motion drags an
    # arm still tense from the spasm; collapse, laser run and laser offset stay on.
    gone_holdoff_s: float = 2.0
    # Both measure the fall from a *peak*: the window's maximum must also be (within 3 %) the maximum of the
    # last 150 ms, that is a crest the force rose to, not the far edge of a slope it is already sliding down
    # (a push's steepest fall loses 25 % in 60 ms, but only after its crest, which lies farther back).
    peak_window_s: float = 0.150
    peak_tolerance: float = 0.03
    # A laser run counts only once the laser has *failed* (not after the first two rejections: with 3–10 %
    # outliers a rejected pair comes every 4–40 s, and one at a push easing off from the arming level was a
    # false detachment in a nominal session), and the force has fallen to ``gone_fraction`` of its maximum of
    # the last ``gone_window_s``.
    # Laser run: rejected readings count within this long after the force was armed (a parting's top magnet
    # is 2–3 cm away ~0.1 s after the crossing, where the gate rejects it).
    laser_after_armed_s: float = 0.25
    # Pre-alarm and its clear level (hysteresis), fractions of the limit.
    prealarm_fraction: float = 0.70
    prealarm_clear_fraction: float = 0.60
    # Laser offset confirmation: the healthy sensor-based offset past this × the critical offset. Not 1.0: on
    # a coupling stronger than the model the filter's offset overstates the true one by up to 1/1.3 (a held
    # spasm reads 3.8 mm for a true 3.0); a parting is 10+ mm apart within ~0.1 s, so 25 % costs ~5 ms.
    # It also needs the force not holding (below the arming level, or down by ``collapse_drop`` from its
    # crest): a load above the model's peak that a stronger coupling holds throws the filter over its model's
    # peak (an offset of 10 mm for a true 2.6).
    laser_offset_factor: float = 1.25
    # Laser innovations (a run of readings on the parting's side). The laser reads at 33 Hz: 4 readings span
    # 90 ms. Each is scaled by the spread of the innovations of the last ``innovation_window_s`` (1.4826 ×
    # their median absolute deviation about their median, so 10 % outliers move neither; that median is the
    # bias a travel or coupling mismatch leaves, taken off): a real laser's noise (2–5 mm) and a model's
    # error are measured, not assumed. All of the run on the parting's side, their sum (each capped at 3 σ)
    # ≥ 9 σ, that is 4.5 σ of their mean: 3·10⁻⁶ of runs on Gaussian noise; multipath outliers (10 %, spread
    # over cm) need two on the parting's side beyond 3 σ, and the run a ramp: no reading more than
    # ``run_step_back_sigma`` below the one before (a parting's readings grow, an outlier's neighbours fall
    # back): the pair must end the run, ~2·10⁻⁵ of runs at 5 mm of noise. A parting at 2 cm/s adds 0.6 mm
    # per reading: against 2 mm of noise the run fills 100–150 ms past the crossing, where the force has
    # fallen from its crest by ``run_force_drop`` (u ≈ 0.3 on the tail, 1.3 mm past the peak); a held load
    # the coupling holds does not.
    run_readings: int = 4
    run_min_sigma: float = 0.0
    run_cap_sigma: float = 3.0
    run_sum_sigma: float = 9.0
    run_step_back_sigma: float = 2.0
    run_span_s: float = 0.15
    run_force_drop: float = 0.15
    innovation_window_s: float = 2.0
    innovation_min_readings: int = 15
    innovation_floor_m: float = 5e-4
    # A parting's crest (on the 15 ms mean) read 0.89-1.06 of the true peak on the sweep: the limit it sets is
    # 5 % above it.
    parted_margin: float = 0.05


class Evidence(NamedTuple):
    """One step's verdict: which evidence fired (names as in the table), and the reason line. A named tuple:
    immutable, and built once per estimate at a third of a frozen dataclass's cost."""

    confirmed: str | None  # "collapse" | "top_mass_gone" | "laser_run" | "laser_offset" | "laser_innovations" | None
    prealarm: bool  # the pre-alarm level is reached now
    armed: bool
    reason: str


class DetachmentEvidence:
    """Feed ``step`` per estimate; it keeps the force's recent history (device time only)."""

    def __init__(self, peak_force_n: float, critical_offset_m: float, tuning: EvidenceTuning | None = None) -> None:
        self.model_peak_n = peak_force_n
        self.limit_n = peak_force_n
        self.parted_at_n = math.inf  # the least crest of the partings learned (learn_parting), × (1 + parted_margin)
        self.last_crest_n = 0.0  # the mean force's crest before the last confirmation
        self.critical_offset_m = critical_offset_m
        self.tuning = tuning or EvidenceTuning()
        self._raw: deque[tuple[int, float]] = deque()  # (t_us, |F|) over smoothing_window_s
        self._raw_n: deque[float] = deque()  # the same |F|, alone: summed per estimate, in the same order
        t = self.tuning
        self._smoothing_us = int(t.smoothing_window_s * 1e6)
        self._horizon_us = int(max(t.collapse_window_s, t.gone_window_s, t.peak_window_s) * 1e6)
        self._history: deque[tuple[int, float]] = deque()  # (t_us, mean |F|) over the longest window
        self._armed_us: int | None = None  # last time the force was at or above the arming level
        self._rearm = False
        self._holdoff_pending = False
        self._gone_after_us = 0
        self._laser_seen_apart = False
        self.since_max_s = math.inf
        self._innovations: deque[tuple[int, float]] = deque()  # (t_us, laser innovation) over the window
        self._armed_sign = 0.0  # the sign of the force when last armed: the parting's direction

    def set_limit(self, adapted_peak_n: float) -> None:
        """The adapted peak: limits follow it down, never above the model's."""
        if math.isfinite(adapted_peak_n) and adapted_peak_n > 0:
            self.limit_n = min(self.model_peak_n, adapted_peak_n, self.parted_at_n)

    def learn_parting(self) -> None:
        """The last confirmation was the coupled magnets parting (the supervisor acted on it): its crest is what
        this coupling holds, so the limit follows it down for the rest of the session (never up). Not the
        confirmations while the magnets are already apart (a recovery's swings): their crests are no peak."""
        if self.last_crest_n >= self.tuning.arm_fraction * self.model_peak_n:
            self.parted_at_n = min(self.parted_at_n, (1.0 + self.tuning.parted_margin) * self.last_crest_n)
            self.limit_n = min(self.limit_n, self.parted_at_n)

    def reset(self) -> None:
        self._holdoff_pending = True
        self._history.clear()
        self._raw.clear()
        self._raw_n.clear()
        self._innovations.clear()
        self._armed_us = None
        self.since_max_s = math.inf

    @property
    def armed(self) -> bool:
        return self._armed_us is not None

    def _window_max(self, t_us: int, window_s: float) -> tuple[float, int]:
        lo = t_us - int(window_s * 1e6)
        best, best_us = 0.0, t_us
        for tu, f in self._history:
            if tu >= lo and f > best:
                best, best_us = f, tu
        return best, best_us

    def step(self, t_us: int, force_n: float, laser_health: str, laser_offset_m: float | None,
             laser_innovation_m: float = 0.0) -> Evidence:
        t = self.tuning
        f = abs(force_n)
        run = self._innovation_run(t_us, laser_innovation_m) if laser_innovation_m else 0.0
        holding = f >= t.arm_fraction * self.model_peak_n \
            and f > (1.0 - t.collapse_drop) * self._window_max(t_us, t.peak_window_s)[0]
        past = laser_offset_m is not None and not holding \
            and abs(laser_offset_m) > t.laser_offset_factor * self.critical_offset_m
        if laser_offset_m is not None and not past:
            self._laser_seen_apart = False
        if past and not self._laser_seen_apart:  # once per parting: apart until the laser sees them together
            self._laser_seen_apart = True
            return self._confirm("laser_offset", f"laser offset {laser_offset_m * 1000:.1f} mm past the critical "
                                 f"{self.critical_offset_m * 1000:.2f} mm")
        if not math.isfinite(f):
            return Evidence(None, False, self.armed, "")
        if self._holdoff_pending:
            self._holdoff_pending = False
            self._gone_after_us = t_us + int(t.gone_holdoff_s * 1e6)
        arm_n = t.arm_fraction * self.model_peak_n  # the model's: what a coupled session transmits is no less
        prealarm = f >= t.prealarm_fraction * self.limit_n
        if self._rearm:  # after a confirmation: only a new rise to the arming level arms again
            self._rearm = f >= arm_n
        elif f >= arm_n:
            self._armed_us = t_us
            self._armed_sign = 1.0 if force_n > 0 else -1.0
        raw, raw_n = self._raw, self._raw_n
        raw.append((t_us, f))
        raw_n.append(f)
        while raw[0][0] <= t_us - self._smoothing_us:
            raw.popleft()
            raw_n.popleft()
        self._history.append((t_us, sum(raw_n) / len(raw_n)))  # crests and falls: the mean
        horizon_us = t_us - self._horizon_us
        while self._history[0][0] < horizon_us:
            self._history.popleft()
        if self._armed_us is None:
            return Evidence(None, prealarm, False, "")
        below_s = (t_us - self._armed_us) * 1e-6  # how long the force has been below the arming level
        if below_s > t.laser_after_armed_s:
            self._armed_us = None  # fell slowly, and the laser saw nothing: a push, a held spasm let go
            return Evidence(None, prealarm, False, "")
        crest = (1.0 - t.peak_tolerance) * self._window_max(t_us, t.peak_window_s)[0]
        peak, peak_us = self._window_max(t_us, t.collapse_window_s)
        self.since_max_s = since = (t_us - peak_us) * 1e-6
        if peak >= max(arm_n, crest) and since > 0 and f <= (1.0 - t.collapse_drop) * peak:
            rate = self._steepest_fall_n_per_s(peak_us, t.steepest_window_s, f) / peak
            if rate >= t.steepest_min_rate_per_s:
                return self._confirm("collapse", f"coupling force collapsed {peak:.1f} → {f:.1f} N in "
                                     f"{since * 1000:.0f} ms (steepest {rate:.0f}/s)")
        peak, peak_us = self._window_max(t_us, t.gone_window_s)
        if peak >= max(arm_n, crest) and f <= t.gone_fraction * peak and t_us >= self._gone_after_us \
                and laser_health != "ok":
            return self._confirm("top_mass_gone", f"bottom magnet moving alone: coupling force {peak:.1f} → "
                                 f"{f:.1f} N in {(t_us - peak_us) * 1e-3:.0f} ms")
        if run >= t.run_sum_sigma and f <= (1.0 - t.run_force_drop) * self._window_max(t_us, t.peak_window_s)[0]:
            return self._confirm("laser_innovations", f"{t.run_readings} laser readings {run:.1f} σ behind the "
                                 f"coupled model, the coupling force down to {f:.1f} N")
        if laser_health == "failed" and f <= t.gone_fraction * peak:
            return self._confirm("laser_run", f"laser rejected within {below_s * 1000:.0f} ms of a coupling "
                                 f"force of {arm_n:.1f} N or more")
        return Evidence(None, prealarm, True, "")

    def _innovation_run(self, t_us: int, innovation_m: float) -> float:
        """A new laser innovation: the sum of the last ``run_readings``, on the armed force's parting side and in
        robust σ of the window before them (0 unless each is ≥ ``run_min_sigma``)."""
        t = self.tuning
        inn = self._innovations
        inn.append((t_us, innovation_m))
        while inn[0][0] < t_us - int(t.innovation_window_s * 1e6):
            inn.popleft()
        k = t.run_readings
        if self._armed_us is None or len(inn) < t.innovation_min_readings + k:
            return 0.0
        before = sorted(y for _, y in list(inn)[:-k])
        bias = before[len(before) // 2]
        scale = max(t.innovation_floor_m, 1.4826 * sorted(abs(y - bias) for y in before)[len(before) // 2])
        last = list(inn)[-k:]
        if last[0][0] < t_us - int(t.run_span_s * 1e6):
            return 0.0
        # The top magnet left behind: the offset x1 − x2 grows on the force's side, the laser's x2 falls short.
        away = [-self._armed_sign * (y - bias) / scale for _, y in last]
        if min(away) < t.run_min_sigma or any(b < a - t.run_step_back_sigma for a, b in itertools.pairwise(away)):
            return 0.0
        return sum(min(a, t.run_cap_sigma) for a in away)

    def _steepest_fall_n_per_s(self, since_us: int, window_s: float, now_n: float) -> float:
        """The force's largest fall over ``window_s`` after ``since_us``, per second of the window (the mean
        force, and the force now as it is: the mean lags a fall by half its window)."""
        w_us = int(window_s * 1e6)
        pts = [(tu, f) for tu, f in self._history if tu >= since_us]
        pts[-1] = (pts[-1][0], now_n)
        best = 0.0
        for i, (ti, fi) in enumerate(pts):
            for tj, fj in pts[i + 1:]:
                if tj - ti > w_us:
                    break
                best = max(best, fi - fj)
        return best / window_s

    def _confirm(self, kind: str, reason: str) -> Evidence:
        self.last_crest_n = max((f for _, f in self._history), default=0.0)
        self._armed_us = None
        self._rearm = True
        return Evidence(kind, False, False, reason)
