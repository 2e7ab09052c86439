"""Zenoh config fragments for a secured session bus: user/password authentication, access control, (m)TLS.

Pure: builds the JSON5 values ``BusConfig.to_zenoh_config`` inserts; never opens a session, never logs.

Why it looks like this (measured on Zenoh 1.10, peer mode; docs/bus.md "Security"):

* ``usrpwd`` authenticates **one way**: the listening side checks the connecting side's user/password
  against its ``dictionary_file``; the connecting side learns nothing of whom it reached. So a link's
  username is known only on the side that *accepted* it; on a link a node dialled, username subjects never
  match (the link falls to the catch-all subject, or to ``default_permission``);
* across subjects any allow wins (within one subject a deny beats an allow), so "allow everyone, deny the
  wrong user" cannot work next to a catch-all subject. The policy is **allow-only**: the catch-all subject
  gets the declarations, every put *out*, and puts *in* on the unrestricted keys; a restricted key
  (``SENDERS``) is accepted *in* only from a link whose authenticated username is one of its senders;
* hence the mesh is **oriented** (``dial_targets``): a restricted key's senders dial its receivers, so the
  receiver is the accepting side and knows who sent it. A restricted put arriving on a link the receiver
  dialled is dropped;
* session nodes dial only their configured endpoints — gossip *autoconnect* off — or a node could dial a
  peer it learned by gossip before that peer dials it, and the pair's orientation would flip. (A stranger
  a node did dial gets the catch-all only: never a restricted key.) Ad-hoc joiners dial every node, no gossip;
* with mTLS both sides verify a certificate, so the common name is known on both sides of a link and the
  ACL by ``cert_common_names`` holds whichever side dialled (measured): no orientation needed there;
* keys outside ``magrehab/<session>/**`` and deletes are denied (``default_permission: deny``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from magrehab.contracts.graph import SENDERS as GRAPH_SENDERS
from magrehab.contracts.keys import SessionKeys

SENDERS: Mapping[str, tuple[str, ...]] = GRAPH_SENDERS
"""Topic (``SessionKeys`` attribute) → the only identities whose puts on it a receiving node accepts: the nodes
that declare it among their outputs in contracts/graph.py. Commands come from the supervisor (or the control
process hosting it); operator Controls from the CLI, the supervisor's orders to the scheduler, a replay's
recorded ones (the identity ``replay`` exists only in a replay session: credentials are per session)."""

OPEN_BUNDLES = ("estimator",)
"""Nodes whose bundles (contracts/bundle.py) anyone may put; a restricted sender's own bundle key (it may carry
its restricted topics) is accepted only from that sender, like its topics."""

REPLAY_OPEN_TOPICS = ("command",)
"""Restricted topics the replay node itself accepts from anyone: it dials the supervisor (to be a known sender
of Controls), so the supervisor's commands reach it on a link it dialled — and it only counts them (open loop)."""

DECLARATIONS = ("declare_subscriber", "declare_queryable", "query", "reply", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query")
"""With ``default_permission: deny`` these must be allowed too, or nothing arrives at all (STACK.md)."""

FLOWS = ["ingress", "egress"]


@dataclass(frozen=True)
class AccessPolicy:
    """Who may put where in one session: ``senders`` for the restricted keys, anyone for the rest."""

    keys: SessionKeys
    senders: Mapping[str, tuple[str, ...]] = field(default_factory=lambda: dict(SENDERS))
    by_cert: bool = False
    """Match senders by ``cert_common_names`` (mTLS without user/password) instead of ``usernames``."""
    open_bundles: tuple[str, ...] = OPEN_BUNDLES

    def to_json(self) -> dict[str, Any]:
        """The ``access_control`` block."""
        keys = self.keys
        open_keys = [k for t, k in sorted(keys.topics().items()) if t not in self.senders]
        open_keys += [keys.bundle(n) for n in sorted(self.open_bundles)]
        rules: list[dict[str, Any]] = [
            {"id": "declarations", "permission": "allow", "flows": FLOWS, "messages": list(DECLARATIONS),
             "key_exprs": [keys.everything]},
            {"id": "puts-out", "permission": "allow", "flows": ["egress"], "messages": ["put"],
             "key_exprs": [keys.everything]},
            {"id": "puts-in", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
             "key_exprs": open_keys},
        ]
        subjects: list[dict[str, Any]] = [{"id": "any"}]
        policies: list[dict[str, Any]] = [
            {"id": "any", "rules": ["declarations", "puts-out", "puts-in"], "subjects": ["any"]}]
        field_name = "cert_common_names" if self.by_cert else "usernames"
        for who in sorted({u for users in self.senders.values() for u in users}):
            topics = sorted(t for t, users in self.senders.items() if who in users)
            own_bundle = [] if who in self.open_bundles else [keys.bundle(who)]
            rules.append({"id": f"puts-in-{who}", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                          "key_exprs": [getattr(keys, t) for t in topics] + own_bundle})
            subjects.append({"id": f"id-{who}", field_name: [who]})
            policies.append({"id": f"id-{who}", "rules": [f"puts-in-{who}"], "subjects": [f"id-{who}"]})
        return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
                "policies": policies}


DIAL_FIRST = ("cli", "replay", "control", "supervisor")
"""Senders of restricted keys, in dialling order: ``cli`` and ``replay`` send Controls to the supervisor (or the
``control`` process hosting it), so they come first."""


def dial_targets(node: str, nodes: Iterable[str]) -> list[str]:
    """The nodes ``node`` connects to in an oriented mesh (each pair dialled once, senders toward receivers)."""
    order = sorted(set(nodes) | {node}, key=lambda n: (DIAL_FIRST.index(n) if n in DIAL_FIRST else
                                                       len(DIAL_FIRST), n))
    return order[order.index(node) + 1:]


@dataclass(frozen=True)
class BusAuth:
    """One node's identity on a secured bus: its own credentials (dialling) and the dictionary (accepting)."""

    user: str
    password: str = field(repr=False)
    dictionary_file: Path | None = None
    """``user:password`` lines of everyone allowed to connect to this node (needed by every listening node)."""
    policy: AccessPolicy | None = None
    autoconnect: bool = False
    """Dial peers learned by gossip. Off for session nodes (their oriented mesh must stay as dialled); on for
    ad-hoc joiners (CLI, observers), which dial the nodes anyway and must also reach each other."""

    def settings(self) -> dict[str, Any]:
        """``{"config/path": value}`` inserts for ``zenoh.Config``."""
        usrpwd: dict[str, Any] = {"user": self.user, "password": self.password}
        if self.dictionary_file is not None:
            usrpwd["dictionary_file"] = str(self.dictionary_file)
        out: dict[str, Any] = {"transport/auth/usrpwd": usrpwd}
        if not self.autoconnect:
            out["scouting/gossip/autoconnect"] = {"router": [], "peer": []}
        if self.policy is not None:
            out["access_control"] = self.policy.to_json()
        return out


@dataclass(frozen=True)
class BusTls:
    """TLS on ``tls/`` endpoints; with ``mtls`` both sides present a certificate signed by ``ca``."""

    ca: Path
    certificate: Path
    private_key: Path
    mtls: bool = True
    policy: AccessPolicy | None = None
    """ACL by certificate common name (``AccessPolicy(by_cert=True)``) when there is no user/password."""

    def settings(self) -> dict[str, Any]:
        tls = {"root_ca_certificate": str(self.ca), "enable_mtls": self.mtls,
               "listen_certificate": str(self.certificate), "listen_private_key": str(self.private_key),
               "connect_certificate": str(self.certificate), "connect_private_key": str(self.private_key)}
        out: dict[str, Any] = {"transport/link/tls": tls}
        if self.policy is not None:
            out["access_control"] = self.policy.to_json()
        return out

