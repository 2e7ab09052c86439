"""Per-session bus credentials: one random password per node identity, kept in 0600 files of the run dir.

Why files (and nothing else): a password on a command line is visible to every user through ``ps``; in the
environment it is inherited by every child and readable in ``/proc/<pid>/environ``. The launcher writes
``<run dir>/credentials/`` (0700): ``dictionary`` (``user:password`` lines, what every listening node checks
connecting peers against) and ``<identity>.json`` (that identity's own user/password and the dictionary's
path); a node is given only the *path* of its file (``--bus-credentials``). Nothing here prints, logs or
returns a password in a message; a file readable by group/others or owned by someone else is refused, as
ssh does. Passwords: 32 bytes from ``secrets`` (urlsafe base64, so never a ``:`` or a newline).
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from collections.abc import Iterable
from pathlib import Path

from magrehab.contracts.bus_security import AccessPolicy, BusAuth
from magrehab.contracts.errors import UserInputError
from magrehab.contracts.keys import SessionKeys, check_name

CREDENTIALS_DIR = "credentials"
DICTIONARY_FILE = "dictionary"
PASSWORD_BYTES = 32


def credentials_dir(run_dir: Path) -> Path:
    return run_dir / CREDENTIALS_DIR


def identity_file(directory: Path, identity: str) -> Path:
    """``<directory>/<identity>.json`` (the directory as written by ``generate``)."""
    return directory / f"{check_name(identity, 'bus identity')}.json"


def generate(directory: Path, identities: Iterable[str]) -> Path:
    """Fresh random credentials for ``identities`` in ``directory`` (created 0700); returns the directory."""
    names = [check_name(n, "bus identity") for n in identities]
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    passwords = {n: secrets.token_urlsafe(PASSWORD_BYTES) for n in names}
    dictionary = directory / DICTIONARY_FILE
    _write_private(dictionary, "".join(f"{n}:{p}\n" for n, p in passwords.items()))
    for n, p in passwords.items():
        _write_private(identity_file(directory, n), json.dumps(
            {"user": n, "password": p, "dictionary_file": str(dictionary.resolve())}) + "\n")
    return directory


def load_auth(path: Path, keys: SessionKeys, *, acl: bool = True, autoconnect: bool = False) -> BusAuth:
    """The identity in ``path`` as a ``BusAuth`` (with the session's access policy unless ``acl=False``)."""
    obj = json.loads(_read_private(path))
    if not isinstance(obj, dict) or not isinstance(obj.get("user"), str) or not isinstance(obj.get("password"), str):
        raise UserInputError(f"{path}: expected a bus credentials file (user, password, dictionary_file)")
    dictionary = obj.get("dictionary_file")
    dict_path = None
    if dictionary is not None:
        dict_path = Path(str(dictionary))
        _read_private(dict_path)  # same checks as the identity file: it holds every password
    return BusAuth(user=check_name(obj["user"], f"{path}: user"), password=obj["password"],
                   dictionary_file=dict_path, policy=AccessPolicy(keys) if acl else None, autoconnect=autoconnect)


def join_auth(run_dir: Path, keys: SessionKeys, identity: str = "cli") -> BusAuth | None:
    """The credentials a process joining the session in ``run_dir`` uses, or None if its bus is open.

    Its ACL settings leave gossip alone: a joiner has none at all (``BusConfig.joiner``) and dials every node.
    """
    path = identity_file(credentials_dir(run_dir), identity)
    return load_auth(path, keys, autoconnect=True) if path.exists() else None


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to a new 0600 file, then rename it into place (never briefly world-readable)."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def _read_private(path: Path) -> str:
    try:
        st = path.stat()
        if st.st_uid != os.getuid():
            raise UserInputError(f"{path}: owned by another user (a credentials file must be the caller's)")
        if stat.S_IMODE(st.st_mode) & 0o077:
            raise UserInputError(f"{path}: readable by group or others (chmod 600 it)")
        return path.read_text(encoding="utf-8")
    except OSError as e:
        raise UserInputError(f"{path}: cannot read the bus credentials: {e.strerror}") from None
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise UserInputError(f"{path}: not a bus credentials file") from None
