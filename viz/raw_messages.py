"""Recorded ``/raw/<kind>`` rows back into bus messages: the inverse of ``magrehab.viz.mapping._fields``.

Why a file of its own: a replay must publish exactly what was on the bus, so each row goes back through the
message's own schema (``msgspec.convert``): scalars are bit-exact already, lists and dicts were stored as
JSON text, ``None`` floats as NaN and ``Inject.target=None`` as ``""`` (docs/recordings.md).
"""

from __future__ import annotations

import functools
import json
import math
import typing
from typing import Any

import msgspec
from magrehab.contracts.messages import Control, DeviceEvent, Event, Inject, LinkStatus, Sample, Setpoint, Truth

MESSAGE_OF_KIND: dict[str, type[msgspec.Struct]] = {
    "sample": Sample, "setpoint": Setpoint, "truth": Truth, "device_event": DeviceEvent,
    "link_status": LinkStatus, "event": Event, "control": Control, "inject": Inject,
}
"""The kinds a replay republishes (the inputs of the estimator and the supervisor, and the world's truth)."""
_LOG_COLUMNS = ("log_sample", "log_device_time_ns")


_PLAIN, _JSON, _OPTIONAL_FLOAT, _OPTIONAL_STR = range(4)


@functools.cache
def _plan(type_: type[msgspec.Struct]) -> tuple[tuple[str, int], ...]:
    """How each field of ``type_`` was stored (once per type: ``get_type_hints`` is slow, a replay has
    ~10⁴ rows)."""
    hints = typing.get_type_hints(type_)
    plan = []
    for name in type_.__struct_fields__:
        hint = hints.get(name)
        args = typing.get_args(hint)
        if typing.get_origin(hint) in (list, dict):
            how = _JSON
        elif type(None) in args:
            how = _OPTIONAL_STR if str in args else _OPTIONAL_FLOAT
        else:
            how = _PLAIN
        plan.append((name, how))
    return tuple(plan)


def message_from_row(type_: type[msgspec.Struct], row: dict[str, Any]) -> msgspec.Struct:
    """One recorded row (``Recording.messages(kind)``) as the message it was; ValueError if it does not fit.

    Lists and dicts were stored as JSON text; ``None`` as NaN (an optional float) or ``""`` (an optional
    string)."""
    fields: dict[str, Any] = {}
    for name, how in _plan(type_):
        if name not in row:
            continue  # a field added to the message after this recording: its default
        v = row[name]
        if how == _JSON:
            if isinstance(v, str):
                v = json.loads(v)
        elif how != _PLAIN and ((isinstance(v, float) and math.isnan(v)) or (v == "" and how == _OPTIONAL_STR)):
            v = None
        fields[name] = v
    try:
        return msgspec.convert(fields, type_)
    except msgspec.ValidationError as e:
        raise ValueError(f"{type_.__name__} row does not fit the schema: {e}") from None


def without_log_columns(row: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in row.items() if k not in _LOG_COLUMNS}
