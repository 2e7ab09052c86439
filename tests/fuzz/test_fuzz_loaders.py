"""Fuzzing the file loaders: platform, protocol and scenario files, mutated from the shipped ones.

Contract (contracts/errors.py): a file either loads, or raises ``UserInputError`` whose message is one
line naming the file (and key, and what was expected) — never another exception, never a Python repr of
an internal error. Through the CLI the same error is one stderr line and exit code 2.

Each mutant is the shipped file after 1–3 seeded mutations (lines deleted, duplicated or swapped; values
changed to other types, out-of-range, huge, negative, NaN/inf or odd strings; keys and tables renamed;
bytes corrupted into non-UTF-8; truncation; TOML syntax errors; absurd nesting), plus empty files and a
directory where a file is expected. Volume: DEFAULT_MUTANTS per loader (a few seconds each),
``FUZZ_EXAMPLES=N`` for N per loader, ``FUZZ_SEED=S`` for another (reproducible) sequence — a failure
names the seed and index that rebuild its mutant (docs/performance.md).
"""

from __future__ import annotations

import os
import random
import re
import subprocess
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

import pytest
from magrehab.contracts.config import default_platform_path, load_platform, read_toml
from magrehab.contracts.errors import UserInputError
from magrehab.drivers.sim.scenario import load_scenario
from magrehab.scheduler.protocol_file import load_protocol

ROOT = Path(__file__).resolve().parents[2]
FUZZ_EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "0"))
pytestmark = pytest.mark.timeout(300 + FUZZ_EXAMPLES // 5)  # per test
FUZZ_SEED = int(os.environ.get("FUZZ_SEED", "0"))
DEFAULT_MUTANTS = 1200
MAGREHAB = Path(sys.executable).with_name("magrehab")
PARAMS = load_platform()

SHIPPED: dict[str, list[Path]] = {
    "platform": [default_platform_path()],
    "protocol": sorted((ROOT / "protocols").glob("*.toml")),
    "scenario": sorted((ROOT / "scenarios").glob("*.toml")) + sorted((ROOT / "scenarios" / "paper-12").glob("*.toml")),
}
LOADERS: dict[str, Callable[[Path], object]] = {
    "platform": load_platform,
    "protocol": lambda f: load_protocol(f, PARAMS),
    "scenario": load_scenario,
}
TEXTS = {kind: [(f, f.read_bytes()) for f in files] for kind, files in SHIPPED.items()}

# Replacement values: other types, out of range, huge, negative, non-finite, odd strings, broken TOML.
VALUES = [
    '"text"', '""', '"  "', "true", "false", "[]", "[1, 2]", '[1, "a"]', "{}", "{ value = 1 }", "nan", "+inf",
    "-inf", "-nan", "0", "-0.0", "-1", "-1e-300", "1e308", "1e400", "-1e400", "9" * 400, "-" + "9" * 400,
    "0x7fffffffffffffff", "9223372036854775808", "1e-400", "0.0001", "1000000", "1979-05-27T07:32:00Z",
    "07:32:00", '"NaN"', '"1.0"', '"\\u0000"', '"a\\nb"', '"\\u2028"', "'''x\ny'''", '"é"', "[[[[[]]]]]",
    "{ a = { b = { c = 1 } } }", "[" * 3000 + "]" * 3000, "=", "", '"unterminated', "1 2",
]
KEYS = ["x", "", '"a\\nb"', '"a.b"', "value", "unit", "source", "name", "seed", "kind", "step", "plant",
        "Kd", "magnet.separation_m", '"\\u0000"', "a." * 40 + "a", "é"]
SYNTAX = ["[[", "]", "=", "[section", "key =", "}", '"', "'''", "a = 1\na = 2", "[magnet]", "[[step]]",
          "[participant]", "x = {", "\\", "\t\x0b", "\r", "# comment"]
ASSIGN = re.compile(rb'(=[ \t]*)("(?:[^"\\\n]|\\.)*"|\[[^\]\n]*\]|[^,}\n#]+)')
KEY = re.compile(rb"^([ \t]*)([A-Za-z0-9_\-.\"]+)([ \t]*=)|([{,][ \t]*)([A-Za-z0-9_\-]+)([ \t]*=)", re.M)
HEADER = re.compile(rb"^\[\[?[^\]\n]*\]\]?", re.M)
NUMBER = re.compile(rb"(?<![\w.\"])-?\d+(?:\.\d+)?(?:e-?\d+)?(?![\w.\"])")


def _mutate_once(rng: random.Random, data: bytes) -> tuple[str, bytes]:
    op = rng.choice(["delete_line", "duplicate_line", "swap_lines", "value", "value", "value", "number",
                     "rename_key", "header", "corrupt_bytes", "truncate", "syntax", "nest"])
    lines = data.split(b"\n")
    i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
    if op == "delete_line":
        del lines[i]
    elif op == "duplicate_line":
        lines.insert(i, lines[i])
    elif op == "swap_lines":
        lines[i], lines[j] = lines[j], lines[i]
    elif op in ("value", "number", "rename_key", "header"):
        pattern = {"value": ASSIGN, "number": NUMBER, "rename_key": KEY, "header": HEADER}[op]
        hits = list(pattern.finditer(data))
        if not hits:
            return op + "(none)", data
        hit = rng.choice(hits)
        if op == "value":
            start, end, new = hit.start(2), hit.end(2), rng.choice(VALUES).encode()
        elif op == "number":
            x = float(hit.group())
            start, end = hit.span()
            new = rng.choice([repr(-x), repr(x * 1000), repr(x / 1000), "0", repr(x + 1), str(int(x) * 10**30),
                              repr(x * 1e300)]).encode()
        elif op == "rename_key":
            g = 2 if hit.group(2) else 5
            start, end = hit.span(g)
            new = rng.choice([*KEYS, hit.group(g).decode() + "x", hit.group(g).decode().upper()]).encode()
        else:
            start, end = hit.span()
            new = rng.choice([b"[x]", b"[[x]]", b"[[" + hit.group().strip(b"[]") + b"]]",
                              b"[" + hit.group().strip(b"[]") + b"]", b"[" + hit.group().strip(b"[]") + b"s]"])
        return op, data[:start] + new + data[end:]
    elif op == "corrupt_bytes":
        buf = bytearray(data)
        for _ in range(rng.randint(1, 4)):
            if buf:
                buf[rng.randrange(len(buf))] = rng.choice([0x00, 0xFF, 0xC3, 0x80, 0xFE, rng.randrange(256)])
        return op, bytes(buf)
    elif op == "truncate":
        return op, data[:rng.randrange(len(data) + 1)]
    elif op == "syntax":
        lines.insert(i, rng.choice(SYNTAX).encode())
    else:  # absurd nesting under a new or existing key
        depth = rng.choice([20, 200, 3000])
        lines.insert(i, rng.choice([b"zz." * depth + b"a = 1", b"zz = " + b"[" * depth + b"]" * depth,
                                    b"zz = " + b"{a=" * depth + b"1" + b"}" * depth]))
    return op, b"\n".join(lines)


def mutant(kind: str, index: int, seed: int = FUZZ_SEED) -> tuple[Path, str, bytes]:
    """The ``index``-th mutant of ``kind``: (shipped file it came from, what was done, bytes)."""
    rng = random.Random(f"{seed}:{kind}:{index}")
    src, data = rng.choice(TEXTS[kind])
    r = rng.random()
    if r < 0.02:
        return src, "empty", rng.choice([b"", b" \n\n", b"# only a comment\n", b"\xef\xbb\xbf"])
    ops = []
    for _ in range(rng.randint(1, 3)):
        op, data = _mutate_once(rng, data)
        ops.append(op)
    return src, "+".join(ops), data


def check_outcome(load: Callable[[Path], object], f: Path) -> tuple[str, str]:
    """("ok"|"error", message) for a clean outcome; raises AssertionError describing any contract breach."""
    try:
        load(f)
    except UserInputError as e:
        msg = str(e)
        assert len(msg.splitlines()) == 1 and "\n" not in msg and "\r" not in msg, f"not one line: {msg!r}"
        assert str(f) in msg, f"does not name the file: {msg!r}"
        for bad in ("Traceback", "object has no attribute", "NoneType", "Error:", "<class ", " object at 0x"):
            assert bad not in msg, f"internal error leaked ({bad!r}): {msg!r}"
        return "error", msg
    except Exception:
        raise AssertionError("not a UserInputError:\n" + traceback.format_exc(limit=4)) from None
    return "ok", ""


@pytest.mark.parametrize("kind", sorted(SHIPPED))
def test_shipped_files_load(kind):
    assert SHIPPED[kind], kind
    for f in SHIPPED[kind]:
        LOADERS[kind](f)


@pytest.mark.parametrize("kind", sorted(SHIPPED))
def test_mutated_files_load_or_fail_with_one_clear_line(kind, tmp_path):
    n = FUZZ_EXAMPLES or DEFAULT_MUTANTS
    f = tmp_path / f"mutant-{kind}.toml"
    failures, outcomes = [], {"ok": 0, "error": 0}
    for i in range(n):
        src, ops, data = mutant(kind, i)
        f.write_bytes(data)
        try:
            outcome, _ = check_outcome(LOADERS[kind], f)
            outcomes[outcome] += 1
        except AssertionError as e:
            failures.append(f"FUZZ_SEED={FUZZ_SEED} {kind} #{i} from {src.name} ({ops}): {e}")
            if len(failures) >= 5:
                break
    assert not failures, "\n".join(failures)
    # The mutations are not all harmless, nor all fatal: both paths were exercised.
    assert outcomes["error"] > n // 2 and outcomes["ok"] > 0, outcomes


@pytest.mark.parametrize("kind", sorted(SHIPPED))
def test_directory_missing_and_unreadable_paths(kind, tmp_path):
    d = tmp_path / "a-directory.toml"
    d.mkdir()
    for p in (d, tmp_path / "missing.toml", tmp_path / "not-a-dir.toml" / "x.toml"):
        if p.name == "x.toml":
            p.parent.write_text("name = 1\n")
        assert check_outcome(LOADERS[kind], p)[0] == "error"
    link = tmp_path / "loop.toml"
    link.symlink_to(link)
    assert check_outcome(LOADERS[kind], link)[0] == "error"


def _with(kind: str, edit: Callable[[str], str]) -> bytes:
    """The edit applied to the first shipped file of this kind that it changes."""
    for _, raw in TEXTS[kind]:
        text = raw.decode()
        out = edit(text)
        if out != text:
            return out.encode()
    raise AssertionError(f"the edit applies to no shipped {kind} file")


# Bugs this fuzzing found (each raised something other than UserInputError, or printed several lines).
REGRESSIONS = {
    "platform-huge-int": ("platform", lambda: _with("platform", lambda s: s.replace(
        "value = 0.007", "value = 1" + "0" * 400, 1))),  # OverflowError in math.isfinite
    "platform-huge-int-in-list": ("platform", lambda: _with("platform", lambda s: s.replace(
        "[0.02, 0.185", "[1" + "0" * 400 + ", 0.185", 1))),
    "platform-newline-in-key": ("platform", lambda: _with("platform", lambda s: s.replace(
        "[magnet]\n", '[magnet]\n"a\\nb" = 1\n', 1))),  # message of two lines
    "platform-deep-array": ("platform", lambda: b"x = " + b"[" * 3000 + b"]" * 3000),  # RecursionError (tomllib)
    "protocol-huge-speed": ("protocol", lambda: _with("protocol", lambda s: re.sub(
        r"speed_rpm = \d+", "speed_rpm = 1" + "0" * 400, s, count=1))),
    "protocol-huge-dwell": ("protocol", lambda: _with("protocol", lambda s: re.sub(
        r"duration_s = [\d.]+", "duration_s = 1" + "0" * 400, s, count=1))),
    "protocol-deep-inline-table": ("protocol", lambda: b'name = "x"\nstep = ' + b"{a=" * 3000 + b"1" + b"}" * 3000),
    "scenario-huge-event-time": ("scenario", lambda: b'name = "x"\nseed = 1\n[[perturbation]]\nat_s = '
                                            + b"9" * 400 + b"\nforce_n = 1\nduration_s = 0.1\n"),
    "scenario-huge-factor": ("scenario", lambda: b'name = "x"\nseed = 1\n[plant]\nKd = ' + b"9" * 400 + b"\n"),
    "scenario-deep-dotted-key": ("scenario", lambda: b'name = "x"\nseed = 1\n[plant]\n' + b"a." * 3000 + b"a = 1\n"),
    "scenario-deep-value-repr": ("scenario", lambda: b'name = "x"\nseed.' + b"a." * 3000 + b"a = 1\n"),
    "scenario-newline-in-key": ("scenario", lambda: b'name = "x"\nseed = 1\n[sensors]\n"x\\u2028y" = 1\n'),
}


@pytest.mark.parametrize("case", sorted(REGRESSIONS))
def test_regressions_found_by_fuzzing(case, tmp_path):
    kind, make = REGRESSIONS[case]
    f = tmp_path / f"{case}.toml"
    f.write_bytes(make())
    assert check_outcome(LOADERS[kind], f)[0] == "error"


def test_unreadable_path_names_are_user_errors(tmp_path):
    """A scenario's ``protocol = "\\u0000"`` reaches read_toml as a path with a NUL byte (ValueError before)."""
    with pytest.raises(UserInputError, match="cannot read protocol file"):
        read_toml(tmp_path / "a\x00b.toml", "protocol")
    with pytest.raises(UserInputError):
        load_protocol(Path("\x00"), PARAMS)


# ---------------------------------------------------------------------------------------------------------
# The same through the real CLI: exit code 2, exactly the in-process message on one stderr line.

TINY_SCENARIO = 'name = "tiny"\nseed = 1\nduration_s = 0.01\n'
CLI_SAMPLE = 4  # failing mutants per kind sent through the CLI


def _failing_mutants(kind: str, tmp_path: Path, count: int) -> list[tuple[Path, str]]:
    out = []
    for i in range(10_000):
        _, _, data = mutant(kind, i, seed=FUZZ_SEED + 1)
        f = tmp_path / f"cli-{kind}-{i}.toml"
        f.write_bytes(data)
        outcome, msg = check_outcome(LOADERS[kind], f)
        if outcome == "error":
            out.append((f, msg))
            if len(out) == count:
                break
    return out


def _run_cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(MAGREHAB), *args], capture_output=True, text=True, timeout=60, cwd=cwd,
                          env={**os.environ, "PYTHONWARNINGS": "ignore"})


def _assert_one_line_exit_2(r: subprocess.CompletedProcess, msg: str, args: list[str]) -> None:
    assert r.returncode == 2, (args, r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr
    assert r.stderr == f"magrehab: error: {msg}\n", (args, r.stderr)


@pytest.mark.skipif(not MAGREHAB.exists(), reason="magrehab console script not installed in this venv")
def test_cli_reports_bad_files_as_one_line_and_exit_2(tmp_path):
    tiny = tmp_path / "tiny.toml"
    tiny.write_text(TINY_SCENARIO)
    cases: list[tuple[list[str], str]] = []
    for f, msg in _failing_mutants("platform", tmp_path, CLI_SAMPLE):
        cases.append((["characterize", "static", "--platform", str(f)], msg))
    for f, msg in _failing_mutants("protocol", tmp_path, CLI_SAMPLE):
        cases.append((["evaluate", str(tiny), "--protocol", str(f)], msg))
    for f, msg in _failing_mutants("scenario", tmp_path, CLI_SAMPLE):
        cases.append((["evaluate", str(f), "--protocol", str(SHIPPED["protocol"][0])], msg))
    # A scenario naming an unreadable protocol: only `evaluate` loads it (NUL byte, directory).
    for name, proto in (("nul", "\\u0000"), ("dir", ".")):
        sc = tmp_path / f"proto-{name}.toml"
        sc.write_text(TINY_SCENARIO + f'protocol = "{proto}"\n')
        try:
            load_protocol(sc.parent / proto.replace("\\u0000", "\x00"), PARAMS)
        except UserInputError as e:
            cases.append((["evaluate", str(sc)], str(e)))
    assert len(cases) == 3 * CLI_SAMPLE + 2
    for args, msg in cases:
        _assert_one_line_exit_2(_run_cli(args, tmp_path), msg, args)
    # Control: the same invocations with good files succeed, so exit 2 above came from the files.
    ok = _run_cli(["evaluate", str(tiny), "--protocol", str(SHIPPED["protocol"][0]), "--json"], tmp_path)
    assert ok.returncode == 0 and ok.stderr == "", ok.stderr[-2000:]
