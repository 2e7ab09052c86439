"""The simulated participant: the force the hand and forearm put on the top magnet (armrest).

Three parts, all deterministic from the scenario's seed:
- a voluntary push: band-limited noise made of a few sinusoids at 0.1–1.5 Hz (the frequencies of a
  person's slow, deliberate movements) with seeded random frequencies, phases and amplitudes, scaled so
  its RMS is the scenario's ``voluntary_force_n``;
- the arm's passive impedance: a damping force opposing the armrest's velocity (the arm is dragged along);
- spasms: smooth half-sine force pulses (scenario-driven or injected at run time). A spasm is a reflex
  contraction about the arm's current posture, so from its onset until the arm has settled the limb's
  passive stiffness pulls the armrest back towards where the spasm began: the armrest travels a bounded
  distance (~10 cm for 20–30 N, DESIGN.md §6) instead of flying to the end of the rail; then it relaxes
  over ``SPASM_RELAX_S``.
The hand's *weight* is not a force here: it adds mass and normal load, which SimulatedPlant already takes as
``hand_load_kg``.
"""

from __future__ import annotations

import math

import numpy as np
from magrehab.drivers.sim.scenario import Participant, Perturbation

VOLUNTARY_BAND_HZ = (0.1, 1.5)
"""Slow voluntary movement of the upper limb lies well below 2 Hz; tremor (4–12 Hz) is not modelled."""

VOLUNTARY_COMPONENTS = 6
"""Enough sinusoids for the sum to look irregular, few enough to cost ~1 µs per tick."""

ARM_DAMPING_NS_PER_M = 5.0
"""Assumed: passive damping of a relaxed human arm moved slowly in the horizontal plane is a few N·s/m
(reported values 2–20 N·s/m); 5 N·s/m drags ~0.1 N at the paper's 2.2 cm/s."""

SPASM_ARM_STIFFNESS_N_PER_M = 250.0
"""Assumed: stiffness of a tensed upper limb about its posture, 100–500 N/m in reported measurements;
with 250 N/m a 25 N spasm deflects the armrest by ~10 cm."""

SPASM_ARM_DAMPING_NS_PER_M = 20.0
"""Assumed: damping of a tensed limb (well above the relaxed 5 N·s/m), about critical for the armrest."""

SPASM_SETTLE_S = 1.5
"""How long after a spasm's pulse the limb keeps pulling back to its posture before relaxing again."""

SPASM_RELAX_S = 0.3
"""Assumed: the tensed limb's pull-back then fades (raised cosine) over this long, not in one tick: skeletal
muscle takes ~0.1 s to halve its force after a sustained contraction (half-relaxation times 50–150 ms) and a
few tenths of a second to let go fully. A 10 N step release in 1 ms is not something a limb does."""

# A separate stream of the scenario's seed, so adding a sensor does not change the patient's forces.
PATIENT_SEED_STREAM = 1


class PatientModel:
    """``hand_force_n(t_s, x2_m, v2_mps)``: the participant's force on the top magnet at device time t_s."""

    def __init__(self, participant: Participant, seed: int, spasms: tuple[Perturbation, ...] = ()) -> None:
        rng = np.random.default_rng([seed, PATIENT_SEED_STREAM])
        lo, hi = VOLUNTARY_BAND_HZ
        freqs = rng.uniform(lo, hi, VOLUNTARY_COMPONENTS)
        phases = rng.uniform(0.0, 2.0 * math.pi, VOLUNTARY_COMPONENTS)
        weights = rng.rayleigh(1.0, VOLUNTARY_COMPONENTS)
        # RMS of a sum of sinusoids with distinct frequencies is sqrt(Σ a²/2).
        rms_unit = math.sqrt(float(np.sum(weights**2)) / 2.0)
        amps = weights * (participant.voluntary_force_n / rms_unit)
        self._components = tuple(zip((2.0 * math.pi * freqs).tolist(), phases.tolist(), amps.tolist(), strict=True))
        self.arm_damping_ns_per_m = (ARM_DAMPING_NS_PER_M if participant.arm_damping_ns_per_m is None
                                     else participant.arm_damping_ns_per_m)
        self._spasms: list[Perturbation] = sorted(spasms, key=lambda s: s.at_s)
        self._posture_m: float | None = None  # where the armrest was when the current spasm began
        self._tense_until_s = -math.inf

    def spasm(self, at_s: float, force_n: float, duration_s: float) -> None:
        """Add a spasm starting at device time ``at_s`` (fault injection)."""
        self._spasms.append(Perturbation(at_s=at_s, force_n=force_n, duration_s=duration_s))
        self._spasms.sort(key=lambda s: s.at_s)

    def voluntary_force_n(self, t_s: float) -> float:
        total = 0  # summed in component order, as sum() did
        sin = math.sin
        for w, ph, a in self._components:
            total += a * sin(w * t_s + ph)
        return total

    def spasm_force_n(self, t_s: float) -> float:
        total = 0.0
        for s in self._spasms:
            if s.at_s > t_s:
                break
            if t_s < s.at_s + s.duration_s:
                total += s.force_n * math.sin(math.pi * (t_s - s.at_s) / s.duration_s)
        return total

    def hand_force_n(self, t_s: float, x2_m: float, v2_mps: float) -> float:
        """Voluntary push + spasms − arm damping (+ the tensed limb's pull back after a spasm), in N, +x."""
        force = self.voluntary_force_n(t_s) - self.arm_damping_ns_per_m * v2_mps
        for s in self._spasms:
            if s.at_s > t_s:
                break
            if t_s < s.at_s + s.duration_s:
                if self._posture_m is None or t_s >= self._tense_until_s:
                    self._posture_m = x2_m
                self._tense_until_s = max(self._tense_until_s, s.at_s + s.duration_s + SPASM_SETTLE_S)
                force += s.force_n * math.sin(math.pi * (t_s - s.at_s) / s.duration_s)
        if self._posture_m is not None:
            relaxed_s = t_s - self._tense_until_s
            if relaxed_s < SPASM_RELAX_S:
                tension = 1.0 if relaxed_s <= 0 else 0.5 * (1.0 + math.cos(math.pi * relaxed_s / SPASM_RELAX_S))
                force -= tension * (SPASM_ARM_STIFFNESS_N_PER_M * (x2_m - self._posture_m)
                                    + SPASM_ARM_DAMPING_NS_PER_M * v2_mps)
            else:
                self._posture_m = None
        return force

    def prune(self, t_s: float) -> None:
        """Forget spasms that ended before t_s (keeps the per-tick loop short in long runs)."""
        self._spasms = [s for s in self._spasms if s.at_s + s.duration_s > t_s]
