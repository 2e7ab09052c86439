"""A composed replay reads ``/raw`` rows in logging order: by RowId across chunks, read as numbers from the column's
buffer (viz/replay_inputs.py ``_logging_order``); the order must be the one the RowIds' bytes sort in."""

from __future__ import annotations

import random

import pyarrow as pa
from magrehab.viz.replay_inputs import _logging_order


def _ids(n: int, rng: random.Random) -> list[bytes]:
    # time-like high halves with ties, so that the low half decides some comparisons
    return [rng.randrange(1 << 6).to_bytes(8, "big") + rng.randbytes(8) for _ in range(n)]


def test_rows_of_several_chunks_come_in_the_order_of_their_row_ids() -> None:
    rng = random.Random(7)
    ids = _ids(300, rng)
    whole = pa.array(ids, type=pa.binary(16))
    chunks = [whole.slice(0, 120), whole.slice(120, 100), whole.slice(220)]  # offsets into one buffer too
    assert _logging_order(chunks) == sorted(range(len(ids)), key=ids.__getitem__)


def test_rows_already_in_order_need_no_reordering() -> None:
    ids = sorted(_ids(50, random.Random(3)))
    assert _logging_order([pa.array(ids[:20], type=pa.binary(16)), pa.array(ids[20:], type=pa.binary(16))]) is None


def test_row_ids_of_another_type_are_sorted_as_bytes() -> None:
    ids = _ids(40, random.Random(5))
    assert _logging_order([pa.array(ids, type=pa.binary())]) == sorted(range(len(ids)), key=ids.__getitem__)
