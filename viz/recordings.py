"""Reading recordings back, finding unfinished ones, and repairing them (``magrehab recover``).

Why read chunks and not the dataframe API: ``ChunkStore.reader(index=...)`` returns one row per index
value (latest wins), so two events stamped with the same sample, or several commands of one sample, would
collapse into one. Reading every chunk of an entity and ordering the rows by their RowId (the order they
were logged in) gives back every row, bit-exact. It works on a footer-less file (a killed writer) too:
``RrdReader.stream()`` scans the whole file when there is no footer.

The layout read here is docs/recordings.md; ``Recording.raw[kind]`` maps field name → numpy array.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from magrehab.contracts.errors import UserInputError

FOOTER_MAGIC = b"RRF2FOOT"
"""The last bytes of a finished .rrd start with this (observed with rerun 0.41); a killed writer leaves none."""
FOOTER_TAIL_BYTES = 64
CLOSED_ENTITY = "/meta/closed"
"""Static entity a viz node writing without footer (``--no-file-footer``) logs last, at a clean stop."""
_STREAM_HEADER_BYTES = 12
"""``RRF2`` + version + options (rerun 0.41), then messages: a 16-byte header (kind u64, length u64) + payload."""
_MSG_HEADER = struct.Struct("<QQ")
_MSG_SET_STORE_INFO = 1
UNFINISHED_QUIET_S = 10.0
"""A footer-less file written to in the last 10 s may belong to a session still running: not 'unfinished'."""
INDEX_COLUMNS = ("sample", "device_time")
_ROW_ID = "rerun.controls.RowId"


@dataclass
class Recording:
    """A session recording as arrays. ``raw[kind]``: every field of every bus message of that kind."""

    path: Path
    meta: dict[str, Any]
    raw: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    text_log: list[dict[str, Any]] = field(default_factory=list)
    finished: bool = True
    """False when the writer was killed: no footer and no ``CLOSED_ENTITY``."""

    def _kind(self, kind: str) -> dict[str, np.ndarray]:
        return self.raw.get(kind, {})

    @property
    def samples(self) -> dict[str, np.ndarray]:
        """Every ``messages.Sample`` field as a column, one row per sample, sorted by seq."""
        return _sorted_by(self._kind("sample"), "seq")

    @property
    def estimates(self) -> dict[str, np.ndarray]:
        """Every ``Estimate`` field (filters flattened: ``fused.x2_m``, ``sensor.sigma.2``…), sorted by seq."""
        return _sorted_by(self._kind("estimate"), "seq")

    @property
    def events(self) -> list[dict[str, Any]]:
        """Bus ``Event``s in arrival order (``data`` parsed back from JSON)."""
        rows = _rows(self._kind("event"))
        for r in rows:
            r["data"] = json.loads(r.get("data") or "{}")
        return rows

    def messages(self, kind: str) -> list[dict[str, Any]]:
        """Rows of any raw kind (``setpoint``, ``command``, ``supervisor_state``, ``truth``…) in arrival order."""
        return _rows(self._kind(kind))

    def sample_messages(self) -> list[Any]:
        """The samples as ``messages.Sample`` again, by seq (what a replay node publishes)."""
        from magrehab.contracts.messages import Sample

        cols = self.samples
        names = Sample.__struct_fields__
        n = len(cols.get("seq", ()))
        return [Sample(**{k: cols[k][i].item() for k in names}) for i in range(n)]


def has_footer(path: Path) -> bool:
    """The file ends with an RRD footer (written by a clean close)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - FOOTER_TAIL_BYTES))
            tail = f.read()
            # the file ends with the magic and a 4-byte version: a file cut by even a few bytes has none
            return len(tail) >= len(FOOTER_MAGIC) + 4 and tail[-len(FOOTER_MAGIC) - 4:-4] == FOOTER_MAGIC
    except OSError:
        return False


def _last_messages(path: Path) -> bytes | None:
    """A one-message recording: the stream header, every SetStoreInfo message (recording and blueprint stores)
    and the last message of a file whose messages end exactly at its end; None for a truncated, empty or
    foreign file. Reads 16 bytes per message, skipping the payloads."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(_STREAM_HEADER_BYTES)
            if len(head) < _STREAM_HEADER_BYTES or not head.startswith(b"RRF2"):
                return None
            off, infos, last = _STREAM_HEADER_BYTES, [], None
            while off + _MSG_HEADER.size <= size:
                f.seek(off)
                kind, length = _MSG_HEADER.unpack(f.read(_MSG_HEADER.size))
                end = off + _MSG_HEADER.size + length
                if end > size:
                    return None
                if kind == _MSG_SET_STORE_INFO:
                    infos.append((off, end))
                else:
                    last = (off, end)
                off = end
            if off != size or not infos or last is None or last[0] < infos[-1][0]:
                return None
            parts = [head]
            for start, end in [*infos, last]:
                f.seek(start)
                parts.append(f.read(end - start))
            return b"".join(parts)
    except OSError:
        return None


def closed_cleanly(path: Path) -> bool:
    """The file ends with ``CLOSED_ENTITY`` (a footer-less recording whose viz node stopped cleanly).

    Cheap on a long file: only the message headers are read, and only the last message is decoded (as a
    one-chunk recording of its own, through the Rerun reader).
    """
    one = _last_messages(Path(path))
    if one is None:
        return False
    import rerun as rr

    fd, tmp = tempfile.mkstemp(suffix=".rrd")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(one)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            chunks = list(rr.chunk.RrdReader(tmp).stream().to_chunks())
        return any(c.entity_path == CLOSED_ENTITY for c in chunks)
    except Exception:  # not decodable: not our marker
        return False
    finally:
        os.unlink(tmp)


def is_finished(path: Path) -> bool:
    """Written to the end by a viz node that stopped cleanly: a footer, or ``CLOSED_ENTITY`` last."""
    return has_footer(path) or closed_cleanly(path)


def read_recording(path: str | Path, kinds: tuple[str, ...] | None = None,
                   fields: tuple[str, ...] | None = None) -> Recording:
    """Read a .rrd (finished or footer-less) into arrays; UserInputError if it is missing or not a recording.

    ``kinds``: convert only these ``/raw/<kind>`` entities (the others stay out of ``raw``; ``/meta`` and the
    text log always come). ``fields``: of each message only these top-level fields (``unpack_raw``)."""
    import rerun as rr

    p = Path(path)
    if not p.is_file():
        raise UserInputError(f"{p}: recording not found")
    per_entity: dict[str, list[Any]] = {}
    meta_text = ""
    texts: list[Any] = []
    closed = False
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no footer/manifest": expected for a killed writer
            chunks = list(rr.chunk.RrdReader(str(p)).stream().to_chunks())
    except Exception as e:  # the reader's own error types: the file is not a (readable) recording
        raise UserInputError(f"{p}: not a readable Rerun recording: {e}") from None
    for c in chunks:
        entity = c.entity_path
        closed = closed or entity == CLOSED_ENTITY
        if entity == "/meta" and c.is_static:
            rb = c.to_record_batch()
            for name in rb.schema.names:
                if name.endswith("TextDocument:text"):
                    meta_text = rb.column(name)[0].as_py()[0]
        elif entity.startswith("/raw/"):
            kind = entity[len("/raw/"):]
            if kinds is None or kind in kinds:
                per_entity.setdefault(kind, []).append(c.to_record_batch())
        elif entity.startswith("/events"):
            texts.append((entity, c.to_record_batch()))
    # finished: a footer, or (no footer) the clean-close marker as the very last message; a marker somewhere
    # in a file cut short (a compacted file missing its footer's last bytes) is not enough
    finished = has_footer(p) or (closed and closed_cleanly(p))
    rec = Recording(path=p, meta=json.loads(meta_text) if meta_text else {}, finished=finished)
    for kind, batches in per_entity.items():
        rec.raw[kind] = _columns(batches, kind, fields)
    rec.text_log = _text_rows(texts)
    return rec


def _columns(batches: list[Any], kind: str = "", fields: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """Concatenate an entity's chunks, in logging order (RowId), each one-value list cell → its value; a
    ``RAW_COLUMN`` of whole messages (msgpack) is unpacked into one column per field."""
    import pyarrow as pa
    from magrehab.viz.mapping import KIND_TYPES, RAW_COLUMN, unpack_raw

    table = pa.concat_tables([pa.Table.from_batches([b]) for b in batches], promote_options="default")
    order = np.argsort(np.asarray(table.column(_ROW_ID).to_pylist(), dtype=object), kind="stable")
    table = table.take(pa.array(order))
    out: dict[str, np.ndarray] = {}
    for name in table.column_names:
        if name == _ROW_ID:
            continue
        col = table.column(name).combine_chunks()
        if name == RAW_COLUMN and kind in KIND_TYPES:
            if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
                col = col.flatten()
            try:
                out.update(unpack_raw(kind, col.to_pylist(), fields))
            except (ValueError, TypeError) as e:  # msgspec's DecodeError/ValidationError are ValueErrors
                raise UserInputError(f"/raw/{kind}: a recorded message does not decode: {e}") from None
            continue
        if name == "device_time":
            out["log_device_time_ns"] = col.cast(pa.int64()).to_numpy()
            continue
        if name == "sample":
            out["log_sample"] = col.to_numpy()
            continue
        if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
            col = col.flatten()
        out[name] = col.to_numpy(zero_copy_only=False)
    return out


def _text_rows(texts: list[tuple[str, Any]]) -> list[dict[str, Any]]:
    import pyarrow as pa

    rows: list[tuple[bytes, dict[str, Any]]] = []
    for entity, rb in texts:
        t = pa.Table.from_batches([rb])
        names = t.column_names
        text_col = next((n for n in names if n.endswith(":text")), None)
        level_col = next((n for n in names if n.endswith(":level")), None)
        if text_col is None:
            continue
        ids = t.column(_ROW_ID).to_pylist()
        seq = t.column("sample").to_pylist() if "sample" in names else [None] * len(ids)
        tns = t.column("device_time").cast(pa.int64()).to_pylist() if "device_time" in names else [None] * len(ids)
        text = t.column(text_col).to_pylist()
        level = t.column(level_col).to_pylist() if level_col else [None] * len(ids)
        for i in range(len(ids)):
            rows.append((ids[i], {"entity": entity, "sample": seq[i], "device_time_ns": tns[i],
                                  "text": (text[i] or [""])[0], "level": (level[i] or [None])[0]}))
    rows.sort(key=lambda r: r[0])
    return [r for _, r in rows]


def _sorted_by(cols: dict[str, np.ndarray], key: str) -> dict[str, np.ndarray]:
    if key not in cols:
        return cols
    order = np.argsort(cols[key], kind="stable")
    return {k: v[order] for k, v in cols.items()}


def _rows(cols: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    if not cols:
        return []
    names = list(cols)
    n = len(cols[names[0]])
    return [{k: cols[k][i].item() if hasattr(cols[k][i], "item") else cols[k][i] for k in names} for i in range(n)]


# -- unfinished recordings -----------------------------------------------------------------------------
def find_unfinished(folder: Path, now_s: float | None = None) -> list[Path]:
    """Unfinished .rrd files in ``folder`` (no footer, no ``CLOSED_ENTITY``: the writer was killed) not written
    to in the last ``UNFINISHED_QUIET_S`` seconds."""
    now = time.time() if now_s is None else now_s
    out = []
    for p in sorted(folder.glob("*.rrd")) if folder.is_dir() else []:
        try:
            quiet = now - p.stat().st_mtime > UNFINISHED_QUIET_S
        except OSError:
            continue
        if quiet and not is_finished(p):
            out.append(p)
    return out


def rerun_cli() -> Path:
    from magrehab.viz.viewer import viewer_binary

    return viewer_binary()


MISSING_FOOTER_ERROR = "Missing RRD footer"
"""How ``rerun rrd verify`` (0.41) names the one error of a footer-less file."""


def verify(path: Path, *, footer: bool = True) -> tuple[bool, str]:
    """``rerun rrd verify`` of the bundled binary: (ok, its last output line).

    ``footer=False``: a footer-less recording (``--no-file-footer``) passes if the missing footer is the only
    error reported and the file was closed cleanly (``CLOSED_ENTITY``).
    """
    r = _run_cli(["rrd", "verify", str(path)])
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    last = lines[-1] if lines else ""
    if r.returncode != 0 and not footer and last.endswith("failed with 1 errors") \
            and any(MISSING_FOOTER_ERROR in ln for ln in lines) and closed_cleanly(path):
        return True, f"verified except for the footer (closed cleanly): {last}"
    return r.returncode == 0, last


FINALIZE_MAX_BYTES = 1 << 30
"""Largest live file given its footer at the end of the session: ``rerun rrd merge`` holds ~6.5x the file in
memory (measured: 215 MB → 1.4 GB peak, 6 s). A larger one keeps its ``/meta/closed`` marker; ``recover``
makes the verified copy when wanted."""


def finalize(path: Path) -> tuple[bool, str]:
    """Give a cleanly closed, footer-less live recording its footer, in place (``rerun rrd merge``).

    Why: the live file is written without a footer (its manifest would grow the viz node's memory for the
    whole session, docs/recordings.md), yet a normally ended session's file must pass ``rerun rrd verify`` as
    it is. ``rerun rrd optimize`` also compacts the chunks (the sample: 1 537 → 76, 6.2 → 4.4 MiB), so a viewer
    has ~20x fewer messages to take in (docs/viewer.md); the raw messages, one ``msgpack`` cell each, read back
    identical. The new file replaces the original only once it verifies; on any failure the original stays
    (``recover`` still works on it). Returns (done, line).
    """
    if has_footer(path) or not closed_cleanly(path):
        return False, "left as it is (has a footer already, or did not close cleanly)"
    size = path.stat().st_size
    if size > FINALIZE_MAX_BYTES:
        return False, (f"{size / 2**20:.0f} MiB: too large to add the footer now (it needs ~6.5x that in memory); "
                       "it is complete and marked closed")
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            r = _run_cli(["rrd", "optimize", str(path)], stdout=f)
        if r.returncode != 0:
            return False, f"rerun rrd optimize failed: {_last_line(r.stderr)}"
        ok, line = verify(Path(tmp))
        if not ok:
            return False, f"the compacted file does not verify: {line}"
        os.replace(tmp, path)
        return True, "compacted with its footer (rerun rrd optimize); rerun rrd verify accepts it"
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def check_rrd_header(path: Path) -> None:
    """UserInputError (one line) unless ``path`` starts like a Rerun recording and holds at least one message
    after its stream header (an empty file, a text file, a header alone: nothing to recover or read)."""
    try:
        with open(path, "rb") as f:
            head = f.read(_STREAM_HEADER_BYTES + _MSG_HEADER.size)
    except OSError as e:
        raise UserInputError(f"{path}: cannot read it: {e.strerror}") from None
    if not head:
        raise UserInputError(f"{path}: empty file, not a Rerun recording")
    if not head.startswith(b"RRF2"):
        raise UserInputError(f"{path}: not a Rerun recording (it does not start with the RRD header)")
    if len(head) < _STREAM_HEADER_BYTES + _MSG_HEADER.size:
        raise UserInputError(f"{path}: a Rerun header and no data: nothing to recover")


def recover(path: str | Path, out: str | Path | None = None) -> Path:
    """Repair a footer-less recording: ``rerun rrd merge FILE > OUT`` (bundled binary), then verify OUT.

    Default OUT: ``<name>.recovered.rrd`` beside it. The original is left untouched.
    """
    src = Path(path)
    if not src.is_file():
        raise UserInputError(f"{src}: recording not found")
    check_rrd_header(src)
    dst = Path(out) if out is not None else src.with_name(src.stem + ".recovered.rrd")
    if dst.resolve() == src.resolve():
        raise UserInputError(f"-o {dst}: must differ from the input (the original is never modified)")
    if dst.exists():
        raise UserInputError(f"-o {dst}: exists already")
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=dst.name + ".", suffix=".part", dir=dst.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            r = _run_cli(["rrd", "merge", str(src)], stdout=f)
        if r.returncode != 0:
            raise UserInputError(f"{src}: rerun rrd merge failed: {_last_line(r.stderr)}")
        ok, line = verify(Path(tmp))
        if not ok:
            raise UserInputError(f"{src}: the repaired file does not verify: {line}")
        os.replace(tmp, dst)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return dst


def _run_cli(args: list[str], stdout: Any = subprocess.PIPE) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop("RERUN", None)
    return subprocess.run([str(rerun_cli()), *args], stdout=stdout, stderr=subprocess.PIPE,
                          stdin=subprocess.DEVNULL, text=stdout is subprocess.PIPE, env=env, check=False)


def _last_line(text: Any) -> str:
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    lines = [ln for ln in (text or "").splitlines() if ln.strip()]
    return lines[-1] if lines else "no output"
