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


if __name__ == "__main__":
    scenarios = Path(__file__).resolve().parent.parent / "scenarios"
    write_family(scenarios / "paper-12", 12, seed=2024, prefix="participant", spasm_index=12)
    write_spasm_family(scenarios / "spasms", 12, seed=4242, prefix="spasm")
    write_family(scenarios / "nominal-48", 48, seed=48, prefix="nominal", blocked_every=4)
