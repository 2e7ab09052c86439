"""Recorded ``/raw/<kind>`` rows back into bus messages: the inverse of ``viz.mapping._fields``.

Why a file of its own: a replay must publish exactly what was on the bus, so each row goes back through the
message's own schema (``msgspec.convert``): scalars are bit-exact already, lists and dicts were stored as
JSON text, ``None`` floats as NaN and ``Inject.target=None`` as ``""`` (docs/recordings.md).
"""

from __future__ import annotations

import json
import math
import typing
from typing import Any

import msgspec

from supervisor.messages import Control, DeviceEvent, Event, Inject, LinkStatus, Sample, Setpoint, Truth

MESSAGE_OF_KIND: dict[str, type[msgspec.Struct]] = {
    "sample": Sample, "setpoint": Setpoint, "truth": Truth, "device_event": DeviceEvent,
    "link_status": LinkStatus, "event": Event, "control": Control, "inject": Inject,
}
"""The kinds a replay republishes (the inputs of the estimator and the supervisor, and the world's truth)."""
_LOG_COLUMNS = ("log_sample", "log_device_time_ns")


def _optional(annotation: Any) -> bool:
    return type(None) in typing.get_args(annotation)


def _stored_none(value: Any, annotation: Any) -> bool:
    """How the recording wrote ``None``: NaN for an optional float, ``""`` for an optional string."""
    return (isinstance(value, float) and math.isnan(value)) or (value == "" and str in typing.get_args(annotation))


def message_from_row(type_: type[msgspec.Struct], row: dict[str, Any]) -> msgspec.Struct:
    """One recorded row (``Recording.messages(kind)``) as the message it was; ValueError if it does not fit."""
    hints = typing.get_type_hints(type_)
    fields: dict[str, Any] = {}
    for name in type_.__struct_fields__:
        if name not in row:
            continue  # a field added to the message after this recording: its default
        v = row[name]
        hint = hints.get(name)
        origin = typing.get_origin(hint)
        if origin in (list, dict) and isinstance(v, str):
            v = json.loads(v)
        elif _optional(hint) and _stored_none(v, hint):
            v = None
        fields[name] = v
    try:
        return msgspec.convert(fields, type_)
    except msgspec.ValidationError as e:
        raise ValueError(f"{type_.__name__} row does not fit the schema: {e}") from None


def without_log_columns(row: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in row.items() if k not in _LOG_COLUMNS}
