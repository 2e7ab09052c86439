"""The graph (contracts/graph.py) is the one declaration: the doc's table, the ACL, the bundles, the launcher's
orders and the module table all agree with it."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from magrehab.contracts import graph
from magrehab.contracts.bundle import BUNDLERS
from magrehab.contracts.bus_security import DIAL_FIRST, SENDERS
from magrehab.contracts.keys import SessionKeys
from magrehab.contracts.node_names import NODE_MODULES

ROOT = Path(__file__).resolve().parents[2]


def test_the_architecture_doc_table_is_the_generated_one() -> None:
    doc = (ROOT / "docs" / "architecture.md").read_text()
    begin, end = doc.index("<!-- graph:begin"), doc.index("<!-- graph:end -->")
    table = doc[doc.index("\n", begin) + 1:end]
    assert table == graph.markdown_table(), "docs/architecture.md: regenerate the table from contracts/graph.py"


def test_every_module_exists_and_every_topic_is_a_session_key() -> None:
    topics = set(SessionKeys("s").topics())
    for name, (module, _lead) in NODE_MODULES.items():
        assert importlib.util.find_spec(module) is not None, (name, module)
    for n in graph.NODES:
        assert set(n.subscribes) | set(n.publishes) | set(n.bundles) <= topics, n.name
        assert set(n.bundles) <= set(n.publishes), n.name


def test_the_acl_and_the_bundles_are_derived_from_the_graph() -> None:
    assert dict(SENDERS) == graph.SENDERS and dict(BUNDLERS) == graph.BUNDLERS
    assert SENDERS["command"] == ("control", "supervisor")
    senders = {who for users in SENDERS.values() for who in users}
    assert senders <= set(DIAL_FIRST)  # the oriented mesh: every restricted sender dials its receivers


def test_start_and_stop_orders_cover_the_same_nodes() -> None:
    assert sorted(graph.START_ORDER_ISOLATED) == sorted(graph.STOP_ORDER_ISOLATED)
    assert sorted(graph.START_ORDER_COMPOSED) == sorted(graph.STOP_ORDER_COMPOSED)
    assert graph.STOP_ORDER_ISOLATED[-1] == graph.STOP_ORDER_COMPOSED[-1] == "viz"  # records the last words
    assert set(graph.COMPOSED) < set(graph.START_ORDER_ISOLATED)
