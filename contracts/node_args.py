"""The command line every node process shares: ``--session``, ``--listen``, ``--connect``, ``--platform``,
and the bus security flags ``--bus-credentials FILE`` and ``--tls-ca/--tls-cert/--tls-key FILE``.

Why one helper: the session launcher starts each node as ``python -m <module> <these flags>``, and an operator
runs the same flags by hand on another host (``magrehab node NAME ...``); both must mean the same thing for
every node. A bad flag, session name, endpoint or platform file is one line on stderr and exit code 2, never
argparse's usage block or a traceback (DESIGN §3.7).
"""

from __future__ import annotations

import argparse
import gc
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from magrehab.contracts.bus import BusConfig, Node, endpoints
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.keys import SessionKeys

if TYPE_CHECKING:
    from magrehab.contracts.config import PlatformParams

DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)
"""Loopback on a free port unless told otherwise: nothing is reachable from the network by accident."""

_ENDPOINT_RE = re.compile(r"(tcp|udp|tls|quic|ws|unixsock-stream)/\S+")


class _OneLineParser(argparse.ArgumentParser):
    """argparse that raises UserInputError (one line) instead of printing usage and exiting."""

    def error(self, message: str) -> NoReturn:
        raise UserInputError(f"{message} (see '{self.prog} --help')")


def node_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """A parser with the common node flags; the node adds its own before calling ``parse_node_args``."""
    p = _OneLineParser(prog=prog, description=description, allow_abbrev=False)
    p.add_argument("--session", required=True, help="Session name (the key namespace), [A-Za-z0-9_-]{1,64}.")
    p.add_argument("--listen", action="append", default=[], metavar="EP",
                   help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:0).")
    p.add_argument("--connect", action="append", default=[], metavar="EP",
                   help="Zenoh endpoint of another node to connect to (repeatable, or comma-separated).")
    p.add_argument("--platform", type=Path, default=None, metavar="FILE",
                   help="Platform parameter file (default: the shipped one).")
    p.add_argument("--calibration", type=Path, default=None, metavar="FILE",
                   help="Overrides of platform-file keys (`magrehab calibrate --out`): what this node believes.")
    add_security_flags(p)
    return p


def add_security_flags(p: argparse.ArgumentParser) -> None:
    """``--bus-credentials`` (a path: the password itself never goes on a command line) and the TLS files."""
    p.add_argument("--bus-credentials", type=Path, default=None, metavar="FILE",
                   help="0600 JSON file with this node's bus user/password and the dictionary path "
                   "(contracts/session_credentials.py); default: an open bus.")
    p.add_argument("--tls-ca", type=Path, default=None, metavar="FILE", help="CA certificate (tls/ endpoints).")
    p.add_argument("--tls-cert", type=Path, default=None, metavar="FILE", help="This node's certificate.")
    p.add_argument("--tls-key", type=Path, default=None, metavar="FILE", help="This node's private key.")


def security_options(ns: argparse.Namespace, keys: SessionKeys) -> dict[str, Any]:
    """``BusConfig`` keyword arguments (``auth``, ``tls``) from the security flags."""
    from magrehab.contracts.bus_security import AccessPolicy, BusTls
    from magrehab.contracts.session_credentials import load_auth

    out: dict[str, Any] = {}
    if ns.bus_credentials is not None:
        out["auth"] = load_auth(ns.bus_credentials, keys)
    tls_files = (ns.tls_ca, ns.tls_cert, ns.tls_key)
    if any(f is not None for f in tls_files):
        if not all(f is not None and f.is_file() for f in tls_files):
            raise UserInputError("--tls-ca, --tls-cert, --tls-key: give all three existing files")
        # Without user/password the ACL matches senders by certificate common name (CN = node name).
        policy = None if "auth" in out else AccessPolicy(keys, by_cert=True)
        out["tls"] = BusTls(ca=ns.tls_ca, certificate=ns.tls_cert, private_key=ns.tls_key, policy=policy)
    return out


@dataclass(frozen=True)
class NodeArgs:
    """The parsed common flags, ready to use, plus the node's own flags in ``extra``."""

    keys: SessionKeys
    bus: BusConfig
    platform: Path | None
    extra: argparse.Namespace
    calibration: Path | None = None

    def params(self) -> PlatformParams:
        """The platform file with the calibration's overrides applied (what magrehab believes)."""
        from magrehab.contracts.calibration import load_believed
        from magrehab.contracts.config import load_platform

        return load_believed(load_platform(self.platform), self.calibration)


def number_flag(parse: Callable[[str], Any], what: str, ok: Callable[[Any], bool], expected: str
                ) -> Callable[[str], Any]:
    """An argparse ``type``: ``parse(text)`` if ``ok`` accepts it, else "expected {what}" / "expected {expected}"."""
    def flag(text: str) -> Any:
        try:
            v = parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return v
    return flag


def check_endpoints(values: Sequence[str], flag: str) -> tuple[str, ...]:
    """Normalise and validate endpoint flags (``proto/address``), UserInputError naming the bad one."""
    eps = endpoints(values)
    for ep in eps:
        if not _ENDPOINT_RE.fullmatch(ep):
            raise UserInputError(f"{flag} {ep!r}: expected a Zenoh endpoint such as tcp/127.0.0.1:7447")
    return eps


def parse_node_args(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> NodeArgs:
    """Parse ``argv`` (default ``sys.argv[1:]``) into session keys, bus config and the node's own flags."""
    ns = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    keys = SessionKeys(ns.session)
    listen = check_endpoints(ns.listen, "--listen") or DEFAULT_LISTEN
    bus = BusConfig(listen=listen, connect=check_endpoints(ns.connect, "--connect"), **security_options(ns, keys))
    if ns.platform is not None and not ns.platform.is_file():
        raise UserInputError(f"--platform {ns.platform}: file not found")
    if ns.calibration is not None and not ns.calibration.is_file():
        raise UserInputError(f"--calibration {ns.calibration}: file not found")
    return NodeArgs(keys=keys, bus=bus, platform=ns.platform, extra=ns, calibration=ns.calibration)


def open_node(args: NodeArgs, name: str, *, signals: bool = True) -> Node:
    """Open the node's bus session (and, from the main thread, make SIGINT/SIGTERM end ``run()``)."""
    node = Node(args.bus, args.keys, name)
    if signals:
        node.install_signal_handlers()
    try:
        node.open()
    except Exception as e:  # zenoh.ZError: a bad or busy endpoint is the user's flag, not a crash
        raise UserInputError(f"{name}: cannot open the bus on {', '.join(args.bus.listen)}: {e}") from None
    return node


GC_GEN0_THRESHOLD = 20_000
"""Allocations between young-generation collections (CPython's default: 700)."""


def quiet_gc() -> None:
    """Fewer, cheaper cyclic-GC passes in a node's message loop.

    Why: with the default threshold the collector ran every ~700 allocations — 16 % of the estimator's CPU
    during a replay (py-spy), and a pause in the middle of a 1 ms sample period. The messages cannot form
    cycles (``gc=False`` structs), so collections find almost nothing; freezing what the imports built keeps
    the rare ones short.
    """
    gc.freeze()
    gc.set_threshold(GC_GEN0_THRESHOLD, 20, 20)


def node_main(main: Callable[[list[str]], int], prog: str) -> NoReturn:
    """Run a node's ``main(argv)``; a UserInputError becomes one line on stderr and exit code 2."""
    quiet_gc()
    try:
        code = main(sys.argv[1:])
    except UserInputError as e:
        sys.stderr.write(f"{prog}: error: {e}\n")
        raise SystemExit(e.exit_code) from None
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    raise SystemExit(code)
