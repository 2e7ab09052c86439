"""Generate families of simulated participants (scenario files) like the paper's study, from one seed.

The paper's 12 healthy volunteers become 12 simulated participants: hand loads of 0.5–2 kg, voluntary
pushes of 1–3 N RMS, a platform that differs from the model by up to ±15 % in each physical parameter,
some with the laser blocked for a while (as in the paper's Fig. 7c–d), and one with a spasm. Each runs the
15 RPM or the 25 RPM protocol. The same seed always writes the same files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

# Parameters the simulated platform gets wrong relative to the platform file (aliases of magrehab.drivers.sim.scenario).
MISMATCH_KEYS = ("Kd", "m1", "m2", "b1", "mu_c2", "mu_s2")
MISMATCH_MAX = 0.15
HAND_LOAD_RANGE_KG = (0.5, 2.0)
VOLUNTARY_RANGE_N = (1.0, 3.0)
PROTOCOLS = ("../../protocols/paper-15rpm.toml", "../../protocols/paper-25rpm.toml")
# Laser blocked for 5–20 s somewhere in the middle of the ~4 min trial.
BLOCK_RANGE_S = (5.0, 20.0)
BLOCK_START_RANGE_S = (30.0, 200.0)


def participant_toml(index: int, rng: np.random.Generator, *, laser_block: bool, spasm_n: float | None,
                     prefix: str) -> str:
    load = rng.uniform(*HAND_LOAD_RANGE_KG)
    push = rng.uniform(*VOLUNTARY_RANGE_N)
    lines = [
        f"# Simulated participant {index:02d} (drivers/sim/scenario_gen.py).",
        f'name = "{prefix}-{index:02d}"',
        f"seed = {int(rng.integers(1, 2**31))}",
        f'protocol = "{PROTOCOLS[index % 2]}"',
        "",
        "[participant]",
        f"hand_load_kg = {load:.3f}",
        f"voluntary_force_n = {push:.3f}",
        "",
        "[plant]  # model mismatch: the simulated platform differs from config/platform.toml",
    ]
    for key in MISMATCH_KEYS:
        lines.append(f"{key} = {1.0 + rng.uniform(-MISMATCH_MAX, MISMATCH_MAX):.4f}")
    if laser_block:
        at = rng.uniform(*BLOCK_START_RANGE_S)
        lines += ["", "[[laser_block]]", f"at_s = {at:.2f}", f"duration_s = {rng.uniform(*BLOCK_RANGE_S):.2f}"]
    if spasm_n is not None:
        at = rng.uniform(*BLOCK_START_RANGE_S)
        lines += ["", "[[perturbation]]  # a spasm", f"at_s = {at:.2f}", f"force_n = {spasm_n:.1f}",
                  "duration_s = 0.30"]
    return "\n".join(lines) + "\n"


SPASM_FORCE_RANGE_N = (15.0, 30.0)
SPASM_DURATION_RANGE_S = (0.2, 0.4)


def spasm_toml(index: int, rng: np.random.Generator, *, prefix: str, duration_s: float, spasms: int,
               blocked_spasm: bool) -> str:
    """A participant with ``spasms`` spasms of 15–30 N; with ``blocked_spasm`` one falls in a laser block."""
    lines = [
        f"# Simulated participant with spasms {index:02d} (drivers/sim/scenario_gen.py).",
        f'name = "{prefix}-{index:02d}"',
        f"seed = {int(rng.integers(1, 2**31))}",
        f"duration_s = {duration_s:.1f}",
        f'protocol = "{PROTOCOLS[index % 2]}"',
        "",
        "[participant]",
        f"hand_load_kg = {rng.uniform(*HAND_LOAD_RANGE_KG):.3f}",
        f"voluntary_force_n = {rng.uniform(*VOLUNTARY_RANGE_N):.3f}",
        "",
        "[plant]",
    ]
    for key in MISMATCH_KEYS:
        lines.append(f"{key} = {1.0 + rng.uniform(-MISMATCH_MAX, MISMATCH_MAX):.4f}")
    slot_s = (duration_s - 10.0) / spasms
    for k in range(spasms):
        at = 5.0 + k * slot_s + rng.uniform(0.0, slot_s - 5.0)
        force = rng.uniform(*SPASM_FORCE_RANGE_N) * (1 if rng.random() < 0.5 else -1)
        if blocked_spasm and k == spasms - 1:
            lines += ["", "[[laser_block]]  # the laser is blocked when this spasm comes",
                      f"at_s = {at - 1.0:.2f}", "duration_s = 4.00"]
        lines += ["", "[[perturbation]]", f"at_s = {at:.2f}", f"force_n = {force:.1f}",
                  f"duration_s = {rng.uniform(*SPASM_DURATION_RANGE_S):.2f}"]
    return "\n".join(lines) + "\n"


def write_spasm_family(out_dir: Path, count: int, seed: int, *, prefix: str, duration_s: float = 60.0,
                       spasms: int = 2, blocked_every: int = 4) -> list[Path]:
    rng = np.random.default_rng(seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(1, count + 1):
        path = out_dir / f"{prefix}-{i:02d}.toml"
        path.write_text(spasm_toml(i, rng, prefix=prefix, duration_s=duration_s, spasms=spasms,
                                   blocked_spasm=blocked_every > 0 and i % blocked_every == 0))
        paths.append(path)
    return paths


def write_family(out_dir: Path, count: int, seed: int, *, prefix: str, blocked_every: int = 3,
                 spasm_index: int | None = None, spasm_n: float = 20.0) -> list[Path]:
    """Write ``count`` participants; every ``blocked_every``-th has a laser block, one has a spasm."""
    rng = np.random.default_rng(seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(1, count + 1):
        text = participant_toml(i, rng, laser_block=blocked_every > 0 and i % blocked_every == 0,
                                spasm_n=spasm_n if i == spasm_index else None, prefix=prefix)
        path = out_dir / f"{prefix}-{i:02d}.toml"
        path.write_text(text)
        paths.append(path)
    return paths


# ---- the mismatch sweep ---------------------------------------------------------------------------------
# A real platform is not the platform file: each family below puts one group of physical parameters at
# these factors of the file's values (and "combo" several at once). The estimator and watchdog are never
# told; they run on the platform file.
MISMATCH_LEVELS = (0.7, 0.85, 1.15, 1.3)
MISMATCH_FAMILIES: dict[str, tuple[str, ...]] = {
    "kd": ("Kd",),  # magnet strength
    "plate": ("d",),  # the plate between the magnets (separation), levels PLATE_LEVELS
    "friction": ("mu_c2", "mu_s2", "Kv"),
    "mass": ("m1", "m2"),
    "hand": (),  # the participant's resting hand load: factor × MISMATCH_HAND_REF_KG
    "travel": ("travel_per_rev",),  # levels TRAVEL_LEVELS
    "laser": (),  # levels LASER_LEVELS: noise and outliers
    "combo": ("Kd", "mu_c2", "mu_s2", "m1", "m2", "travel_per_rev"),
}
TRAVEL_LEVELS = (0.98, 1.02)
# The separation changes stiffness and peak far more than Kd does: 0.9 and 1.15 put the peak force at
# 1.26 and 0.74 × the model's (and the critical offset at 0.89 and 1.18 ×), the coupling-strength range.
PLATE_LEVELS = (0.9, 1.15)
MISMATCH_HAND_REF_KG = 1.5
# (laser noise m, outlier probability): up to 5 mm with 10 % outliers.
LASER_LEVELS = ((0.0035, 0.06), (0.005, 0.10))
# Each scenario: a spasm while the laser sees, a laser block without a spasm, then (variant "blocked") a
# spasm under a laser block; so every level has runs with and without spasms, and with and without blocks.
MISMATCH_DURATION_S = 30.0
MISMATCH_PROTOCOL = "../../protocols/paper-25rpm.toml"
# Spasm forces: from below the weakest plant's peak to above the strongest one's.
MISMATCH_SPASM_RANGE_N = (15.0, 45.0)


def _levels(family: str) -> tuple:
    return {"travel": TRAVEL_LEVELS, "laser": LASER_LEVELS, "plate": PLATE_LEVELS}.get(family, MISMATCH_LEVELS)


def mismatch_toml(family: str, level, index: int, rng: np.random.Generator, *, spasms: bool, blocked: bool,
                  prefix: str) -> str:
    """One scenario of the sweep: ``family`` at ``level`` with or without spasms and laser blocks."""
    variant = ("spasm" if spasms else "quiet") + ("-blocked" if blocked else "")
    lines = [
        f"# Mismatch sweep: {family} at {level} ({variant}); drivers/sim/scenario_gen.py, do not edit.",
        f'name = "{prefix}-{family}-{index:02d}"',
        f"seed = {int(rng.integers(1, 2**31))}",
        f"duration_s = {MISMATCH_DURATION_S:.1f}",
        f'protocol = "{MISMATCH_PROTOCOL}"',
        "",
        "[participant]",
    ]
    hand = MISMATCH_HAND_REF_KG * level if family == "hand" else rng.uniform(*HAND_LOAD_RANGE_KG)
    lines += [f"hand_load_kg = {hand:.3f}", f"voluntary_force_n = {rng.uniform(*VOLUNTARY_RANGE_N):.3f}"]
    keys = MISMATCH_FAMILIES[family]
    if family == "combo":  # every key at a level of its own, drawn from the sweep's
        factors = {k: float(rng.choice(TRAVEL_LEVELS if k == "travel_per_rev" else MISMATCH_LEVELS))
                   for k in keys}
    else:
        factors = {k: level for k in keys}
    if factors:
        lines += ["", "[plant]"] + [f"{k} = {v:.4f}" for k, v in factors.items()]
    if family == "laser":
        noise, outliers = level
        lines += ["", "[sensors]", f"laser_noise_m = {noise}", f"laser_outlier_probability = {outliers}"]
    events: list[tuple[float, list[str]]] = []
    if spasms:
        events.append((rng.uniform(6.0, 8.0), []))
    if blocked:
        at = rng.uniform(12.0, 14.0)
        events.append((at, ["[[laser_block]]", f"at_s = {at:.2f}", f"duration_s = {rng.uniform(3.0, 4.0):.2f}"]))
        if spasms:
            at = rng.uniform(22.0, 24.0)
            events.append((at, ["[[laser_block]]  # the laser is blocked when this spasm comes",
                                f"at_s = {at - 1.0:.2f}", "duration_s = 4.00"]))
            events.append((at, []))
    for at, block in events:
        if block:
            lines += ["", *block]
        else:
            force = rng.uniform(*MISMATCH_SPASM_RANGE_N) * (1 if rng.random() < 0.5 else -1)
            lines += ["", "[[perturbation]]", f"at_s = {at:.2f}", f"force_n = {force:.1f}",
                      f"duration_s = {rng.uniform(*SPASM_DURATION_RANGE_S):.2f}"]
    return "\n".join(lines) + "\n"


def mismatch_family(family: str) -> str:
    """The family a sweep scenario belongs to, from its name (``<prefix>-<family>-NN``)."""
    return family.rsplit("-", 2)[-2] if family.count("-") >= 2 else family


def write_mismatch_family(out_dir: Path, seed: int, *, prefix: str = "mismatch",
                          families: tuple[str, ...] | None = None) -> list[Path]:
    """Every family at every level, the four variants (spasms × blocks) spread over the levels: each family
    has all four, each level at least one. The same seed writes the same files."""
    rng = np.random.default_rng(seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    variants = ((False, False), (True, False), (False, True), (True, True))
    paths = []
    for family in families or tuple(MISMATCH_FAMILIES):
        levels = _levels(family)
        if len(levels) >= 4:
            runs = [(lv, variants[i % 4]) for i, lv in enumerate(levels)]
        else:  # two levels: two runs each, so that the four variants are all there
            runs = [(levels[0], variants[0]), (levels[0], variants[3]), (levels[1], variants[1]),
                    (levels[1], variants[2])]
        for i, (level, (spasms, blocked)) in enumerate(runs, start=1):
            path = out_dir / f"{prefix}-{family}-{i:02d}.toml"
            path.write_text(mismatch_toml(family, level, i, rng, spasms=spasms, blocked=blocked, prefix=prefix))
            paths.append(path)
    return paths


if __name__ == "__main__":
    scenarios = Path(__file__).resolve().parent.parent / "scenarios"
    write_family(scenarios / "paper-12", 12, seed=2024, prefix="participant", spasm_index=12)
    write_spasm_family(scenarios / "spasms", 12, seed=4242, prefix="spasm")
    write_family(scenarios / "nominal-48", 48, seed=48, prefix="nominal", blocked_every=4)
    write_mismatch_family(scenarios / "mismatch", seed=1414)
