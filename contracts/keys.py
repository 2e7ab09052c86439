"""Zenoh key expressions of one session: every topic lives under ``magrehab/<session>/``.

Why a session namespace: several platforms share one clinic network; each runs under its own session key
so their samples and commands can never mix. The session name is validated here because it becomes part
of a key expression (no ``/``, ``*``, ``$`` or ``?`` may sneak in from a flag).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from magrehab.contracts.errors import UserInputError

ROOT = "magrehab"
_SESSION_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_NODE_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")


def check_name(value: str, what: str) -> str:
    """Return ``value`` if it is a valid key chunk (``[A-Za-z0-9_-]{1,64}``), else raise UserInputError."""
    if not isinstance(value, str) or not _NODE_RE.fullmatch(value):
        raise UserInputError(f"{what} {value!r}: expected 1-64 characters from A-Z a-z 0-9 _ -")
    return value


@dataclass(frozen=True)
class SessionKeys:
    """All key expressions of session ``session`` (one attribute per topic)."""

    session: str
    prefix: str = field(init=False)
    sample: str = field(init=False)
    device_event: str = field(init=False)
    link_status: str = field(init=False)
    estimate: str = field(init=False)
    setpoint: str = field(init=False)
    command: str = field(init=False)
    supervisor_state: str = field(init=False)
    control: str = field(init=False)
    events: str = field(init=False)
    inject: str = field(init=False)
    truth: str = field(init=False)
    alive_prefix: str = field(init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.session, str) or not _SESSION_RE.fullmatch(self.session):
            raise UserInputError(
                f"session name {self.session!r}: expected 1-64 characters from A-Z a-z 0-9 _ -")
        p = f"{ROOT}/{self.session}"
        values = {
            "prefix": p,
            "sample": f"{p}/driver/sample",
            "device_event": f"{p}/driver/event",
            "link_status": f"{p}/driver/status",
            "estimate": f"{p}/estimator/state",
            "setpoint": f"{p}/scheduler/setpoint",
            "command": f"{p}/supervisor/command",
            "supervisor_state": f"{p}/supervisor/state",
            "control": f"{p}/control",
            "events": f"{p}/events",
            "inject": f"{p}/inject",
            "truth": f"{p}/sim/truth",
            "alive_prefix": f"{p}/alive",
        }
        for name, value in values.items():
            object.__setattr__(self, name, value)

    def alive(self, node: str) -> str:
        """Liveliness token key of ``node``: ``magrehab/<session>/alive/<node>``."""
        return f"{self.alive_prefix}/{check_name(node, 'node name')}"

    @property
    def alive_all(self) -> str:
        """Key expression matching every node's liveliness token of this session."""
        return f"{self.alive_prefix}/*"

    @property
    def everything(self) -> str:
        """Key expression matching every topic of this session (recorders, viz)."""
        return f"{self.prefix}/**"

    def topics(self) -> dict[str, str]:
        """Topic attribute name → key expression (excludes the liveliness prefix)."""
        return {name: getattr(self, name) for name in _TOPIC_NAMES}

    def bundle(self, node: str) -> str:
        """Key of ``node``'s bundles (many messages in one put: contracts/bundle.py)."""
        return f"{self.prefix}/bundle/{check_name(node, 'node name')}"

    def node_of(self, alive_key: str) -> str | None:
        """The node name of a liveliness key of this session, or None if it is not one."""
        head = self.alive_prefix + "/"
        if not alive_key.startswith(head):
            return None
        rest = alive_key[len(head):]
        return rest if _NODE_RE.fullmatch(rest) else None


_TOPIC_NAMES = (
    "sample", "device_event", "link_status", "estimate", "setpoint", "command", "supervisor_state",
    "control", "events", "inject", "truth",
)
