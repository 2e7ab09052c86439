"""A recording's replayed messages, decoded straight from their ``/raw/<kind>`` msgpack (for a composed replay).

Why not ``recordings.read_recording``: that unpacks every message into one numpy column per field (what a report
wants), and a replay then turns the rows back into messages — about as long as the replay itself at 200 Hz. Each
``/raw`` row is the whole message, bit-exact (docs/recordings.md), so decoding it gives the very message that was
published; with the ``sample`` timeline value the recorder stamped it with (``log_sample``), that is all
``viz.replay.build_schedule`` needs. It reads through ``rerun_bindings`` (what ``rerun.chunk.RrdReader`` wraps):
``import rerun`` costs ~0.45 s, and a composed replay's own process does not need the rest of it.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from magrehab.contracts.errors import UserInputError

ROW_ID = "rerun.controls.RowId"
SAMPLE_TIMELINE = "sample"


@dataclass
class ReplayInputs:
    """Per kind, ``(log_sample, message)`` in logging order; the ``/meta`` document."""

    path: Path
    meta: dict[str, Any]
    logged: dict[str, list[tuple[int, msgspec.Struct]]] = field(default_factory=dict)

    def sample_messages(self) -> list[Any]:
        """The samples by seq (``Recording.sample_messages``)."""
        return sorted((m for _, m in self.logged.get("sample", ())), key=lambda s: s.seq)  # type: ignore[attr-defined]


def read_replay_inputs(path: str | Path, kinds: tuple[str, ...]) -> ReplayInputs:
    """The ``/meta`` and the messages of ``kinds``; UserInputError when the file is missing, not a recording, or a
    message does not decode (one line, exit 2)."""
    p = Path(path)
    if not p.is_file():
        raise UserInputError(f"{p}: recording not found")
    import pyarrow as pa
    from magrehab.viz.mapping import KIND_TYPES, RAW_COLUMN
    from rerun_bindings import RrdReaderInternal  # rerun.chunk.RrdReader's own core, without ``import rerun``

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no footer/manifest": expected for a killed writer
            wanted = ["/meta", *(f"/raw/{k}" for k in kinds)]  # not the outputs the replay recomputes
            stream = RrdReaderInternal(str(p)).stream(store=None)
            chunks = stream.filter(content=wanted, has_timeline=None, is_static=None, components=None).to_chunks()
    except Exception as e:  # the reader's own error types: the file is not a (readable) recording
        raise UserInputError(f"{p}: not a readable Rerun recording: {e}") from None
    meta_text = ""
    per_kind: dict[str, list[Any]] = {}
    for c in chunks:
        entity = c.entity_path
        if entity == "/meta" and c.is_static:
            rb = c.to_record_batch()
            for name in rb.schema.names:
                if name.endswith("TextDocument:text"):
                    meta_text = rb.column(name)[0].as_py()[0]
        elif entity.startswith("/raw/") and entity[len("/raw/"):] in kinds:
            per_kind.setdefault(entity[len("/raw/"):], []).append(c.to_record_batch())
    out = ReplayInputs(path=p, meta=json.loads(meta_text) if meta_text else {})
    for kind, batches in per_kind.items():
        row_ids: list[Any] = []
        logged: list[Any] = []
        payloads: list[bytes] = []
        for b in batches:
            names = b.schema.names
            if RAW_COLUMN not in names or ROW_ID not in names:
                continue
            raw = b.column(names.index(RAW_COLUMN))
            if pa.types.is_list(raw.type) or pa.types.is_large_list(raw.type):
                raw = _flat_values(raw)
            n = len(payloads)
            payloads += raw.to_pylist()
            logged += b.column(names.index(SAMPLE_TIMELINE)).to_pylist() if SAMPLE_TIMELINE in names else \
                [-1] * (len(payloads) - n)
            row_ids.append(b.column(names.index(ROW_ID)))
        order = _logging_order(row_ids)  # RowIds grow with time: logging order, as read_recording orders them
        decode = msgspec.msgpack.Decoder(KIND_TYPES[kind]).decode
        try:
            out.logged[kind] = [(int(at) if at is not None else -1, decode(payload))
                                for at, payload in (zip(logged, payloads, strict=True) if order is None else
                                                    ((logged[i], payloads[i]) for i in order))]
        except (ValueError, TypeError) as e:  # msgspec's DecodeError/ValidationError are ValueErrors
            raise UserInputError(f"/raw/{kind}: a recorded message does not decode: {e}") from None
    return out


_ROW_ID_KEY = np.dtype([("high", ">u8"), ("low", ">u8")])
"""A ``RowId`` (16 bytes, big-endian: time first) as two integers that sort as its bytes do."""


def _logging_order(row_ids: list[Any]) -> list[int] | None:
    """The rows' indexes by RowId across the chunks' ``RowId`` columns; None: already in that order. Read as
    numbers from the column's buffer, not as 16-byte Python objects (~10 ms per 10k rows)."""
    import pyarrow as pa

    keys = []
    for col in row_ids:
        if not pa.types.is_fixed_size_binary(col.type) or col.type.byte_width != _ROW_ID_KEY.itemsize or \
                col.null_count:
            return sorted(range(sum(len(c) for c in row_ids)),
                          key=[v for c in row_ids for v in c.to_pylist()].__getitem__)
        keys.append(np.frombuffer(col.buffers()[1], dtype=_ROW_ID_KEY, count=col.offset + len(col))[col.offset:])
    if not keys:
        return None
    key = np.concatenate(keys)
    if len(key) < 2 or ((key["high"][1:] > key["high"][:-1]) | ((key["high"][1:] == key["high"][:-1]) &
                                                              (key["low"][1:] > key["low"][:-1]))).all():
        return None
    return np.argsort(key, order=("high", "low"), kind="stable").tolist()


def _flat_values(lists: Any) -> Any:
    """``lists.flatten()`` without it importing ``pyarrow.compute`` (~0.07 s of a replay's start-up): with no
    null list, the values between the first and last offsets are exactly what ``flatten`` gives."""
    if lists.null_count:
        return lists.flatten()
    offsets = lists.offsets
    first, last = offsets[0].as_py(), offsets[len(offsets) - 1].as_py()
    return lists.values.slice(first, last - first)

