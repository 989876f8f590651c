"""Per-installation credentials: the embedded mesh only lets in processes that can read them.

On first use a random password per user is generated into ``<config dir>/credentials.txt`` (mode
0600, in a 0700 directory), one ``user:password`` line each: the format of Zenoh's
``transport.auth.usrpwd`` dictionary file, so the same file is what every embedded session presents and
what the seed checks others against. The users are the roles of :mod:`zee.access` (``zee``, the
owner, and ``operator``, ``commander``, ``extractor``, ``recorder``, ``hal``); `zee up` adds
``hal-<hand>`` for its hands. A process presents ``$ZEE_USER`` (which `zee up` and the service commands
set to the service's role), else the owner; client commands present ``operator``. The config dir is ``$ZEE_CONFIG_DIR``,
else ``$XDG_CONFIG_HOME/zee``, else ``~/.config/zee``. Another local user cannot read the file, so
their processes cannot join.

:func:`secure` adds the credentials to a session config (the hook of ``zee.bus.embedded_config``);
:func:`write_client_config` writes ``zenoh-client.json5`` beside them, a Zenoh config an outside
program opens as it is (``zenoh.Config.from_file``); :func:`write_deployment` generates the router's
dictionary and one client file per user for a hardened deployment (``compose.yaml``).

zenoh 1.10's user/password check is one-way: the side that accepts a connection checks the side
that opens it, not the reverse. A zee process therefore still trusts whatever listens on the seed
port; ``zee up`` binds that port itself.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import logging
import os
import secrets
import stat
import sys
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zee import access

__all__ = [
    "CLIENT_FILE",
    "CREDENTIALS_FILE",
    "ENV_CONFIG_DIR",
    "ENV_USER",
    "Credentials",
    "acl_users",
    "build_parser",
    "config_dir",
    "ensure_users",
    "installation",
    "secure",
    "write_client_config",
    "write_deployment",
]

log = logging.getLogger("zee.credentials")

ENV_CONFIG_DIR = "ZEE_CONFIG_DIR"
ENV_USER = "ZEE_USER"  # the user (role) this process presents
CREDENTIALS_FILE = "credentials.txt"
CLIENT_FILE = "zenoh-client.json5"


def config_dir(env: Mapping[str, str] | None = None) -> Path:
    """``$ZEE_CONFIG_DIR``, else ``$XDG_CONFIG_HOME/zee``, else ``~/.config/zee``."""
    env = os.environ if env is None else env
    if env.get(ENV_CONFIG_DIR):
        return Path(env[ENV_CONFIG_DIR])
    base = env.get("XDG_CONFIG_HOME") or str(Path(env.get("HOME") or Path.home()) / ".config")
    return Path(base) / "zee"


@dataclass(frozen=True)
class Credentials:
    user: str
    password: str
    dictionary: Path  # the user:password file other peers are checked against

    def usrpwd(self) -> dict[str, str]:
        """The ``transport.auth.usrpwd`` block of a Zenoh config."""
        return {"user": self.user, "password": self.password, "dictionary_file": str(self.dictionary)}


def _private_dir(path: Path) -> None:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)


def _write_private(path: Path, text: str, *, replace: bool) -> bool:
    """Write ``text`` to ``path`` with mode 0600, atomically; False if it exists and not ``replace``."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        if replace:
            os.replace(tmp, path)
            return True
        try:
            os.link(tmp, path)  # fails if another process created it first: theirs wins
            return True
        except FileExistsError:
            return False
    finally:
        tmp.unlink(missing_ok=True)


def _passwords(path: Path) -> dict[str, str]:
    """user -> password of a ``user:password`` file (the first line of a user wins, as for Zenoh)."""
    passwords: dict[str, str] = {}
    for line in path.read_text().splitlines():
        user, sep, password = line.strip().partition(":")
        if sep and user and password:
            passwords.setdefault(user, password)
    return passwords


@contextlib.contextmanager
def _locked(directory: Path) -> Iterator[None]:
    """Serialise the read-modify-write of the credentials file between processes."""
    fd = os.open(directory / ".credentials.lock", os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def ensure_users(users: Iterable[str], env: Mapping[str, str] | None = None) -> Path:
    """Give every user of ``users`` (and every role of :mod:`zee.access`) a password in this
    installation's credentials file, generating the missing ones; passwords that exist are kept."""
    path = config_dir(env) / CREDENTIALS_FILE
    wanted = list(dict.fromkeys([*access.ROLES, *users]))
    for user in wanted:
        if not user or ":" in user or any(c.isspace() for c in user):
            raise ValueError(f"invalid user name {user!r}: no ':' or spaces")
    if path.exists() and not set(wanted) - set(_passwords(path)):
        return path  # the common case: nothing to write, no lock taken
    _private_dir(path.parent)
    with _locked(path.parent):
        old = path.read_text() if path.exists() else ""
        passwords = _passwords(path) if old else {}
        new = [u for u in wanted if u not in passwords]
        if new:
            lines = old + ("" if not old or old.endswith("\n") else "\n")
            lines += "".join(f"{u}:{secrets.token_urlsafe(24)}\n" for u in new)
            _write_private(path, lines, replace=True)
            log.info("generated the embedded mesh's credentials for %s in %s", ", ".join(new), path)
    return path


def installation(env: Mapping[str, str] | None = None, user: str | None = None) -> Credentials:
    """This installation's credentials for ``user`` (default ``$ZEE_USER``, else the owner), generated
    on first use."""
    env = os.environ if env is None else env
    user = user or env.get(ENV_USER) or access.OWNER
    path = config_dir(env) / CREDENTIALS_FILE
    passwords = _passwords(path) if path.exists() else {}
    if user not in passwords:
        ensure_users([user] if user in access.ROLES else [], env)
        passwords = _passwords(path)
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        log.warning("%s is readable by others (mode %o): chmod 600 it", path, mode)
    if user not in passwords:
        raise ValueError(f"{path} has no password for user {user!r} (${ENV_USER}); `zee up` generates the users "
                         "of its hands")
    return Credentials(user, passwords[user], path)


def secure(config: dict[str, Any], credentials: Credentials | None = None, *, dictionary: bool = True
           ) -> dict[str, Any]:
    """``config`` with user/password authentication: it presents ``credentials`` (default: this
    installation's) and, with ``dictionary``, requires them of every session connecting to it."""
    creds = credentials or installation()
    usrpwd = creds.usrpwd()
    if not dictionary:
        del usrpwd["dictionary_file"]
    config.setdefault("transport", {}).setdefault("auth", {})["usrpwd"] = usrpwd
    return config


def _client_config(port: int, creds: Credentials) -> dict[str, Any]:
    return {  # a client of the seed, as zee's own joiners are (see zee.bus.embedded_config)
        "mode": "client",
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "timestamping": {"enabled": True},
        "transport": {"auth": {"usrpwd": creds.usrpwd()}},
    }


def write_client_config(port: int, env: Mapping[str, str] | None = None) -> Path:
    """Write ``<config dir>/zenoh-client.json5`` (0600): the embedded mesh on ``port`` for any Zenoh program,
    as the ``operator`` role (send goals, query, read everything; no puts)."""
    creds = installation(env, access.OPERATOR)
    path = creds.dictionary.with_name(CLIENT_FILE)
    header = "// The zee embedded mesh (written by zee): open it with zenoh.Config.from_file(this file).\n"
    _write_private(path, header + json.dumps(_client_config(port, creds), indent=2) + "\n", replace=True)
    return path


def _deployment_client(user: str, password: str, router: str) -> dict[str, Any]:
    from zee import bus  # bus imports this module

    config = bus.client_config([router])
    # timeout_ms -1: wait for the router however long it takes (services may start before it).
    config["connect"]["timeout_ms"] = -1
    del config["listen"]
    return secure(config, Credentials(user, password, Path()), dictionary=False)


def acl_users(acl: Path) -> list[str]:
    """Every user named by the subjects of a router's ``access_control`` (e.g. deploy/router-acl.json5)."""
    import zenoh

    subjects = json.loads(zenoh.Config.from_file(str(acl)).get_json("access_control/subjects")) or []
    return list(dict.fromkeys(u for s in subjects for u in s.get("usernames", [])))


def write_deployment(out: Path, users: Sequence[str], router: str = "tcp/router:7447",
                     env: Mapping[str, str] | None = None) -> Path:
    """Generate a hardened deployment's secrets under ``out``; users that have them already keep them.

    ``out/credentials.txt`` is the router's dictionary; ``out/clients/<user>.json5`` each user's client
    session. A new user's password comes from ``ZEE_PASSWORD_<USER>`` (upper case, ``-`` as ``_``) when
    set, else it is random. Restarting a deployment keeps its passwords; adding a user to the ACL and
    running this again gives that user secrets of its own.
    """
    env = os.environ if env is None else env
    dictionary = out / CREDENTIALS_FILE
    passwords: dict[str, str] = {}
    if dictionary.exists():
        for line in dictionary.read_text().splitlines():
            user, sep, password = line.partition(":")
            if sep and user:
                passwords[user] = password
    _private_dir(out / "clients")
    for user in users:
        if user not in passwords:
            passwords[user] = env.get(f"ZEE_PASSWORD_{user.upper().replace('-', '_')}") or secrets.token_urlsafe(24)
        client = out / "clients" / f"{user}.json5"
        if not client.exists():
            text = json.dumps(_deployment_client(user, passwords[user], router), indent=2) + "\n"
            _write_private(client, text, replace=True)
    _write_private(dictionary, "".join(f"{u}:{p}\n" for u, p in passwords.items()), replace=True)
    return dictionary


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m zee.credentials",
        description="Generate the secrets of a hardened deployment (compose.yaml), unless they exist: the "
        "router's user:password dictionary and one Zenoh client file per user of the ACL's subjects. "
        "ZEE_PASSWORD_<USER> (e.g. ZEE_PASSWORD_HAL_LEFT) sets a password instead of a random one.")
    parser.add_argument("out", type=Path, help="directory for credentials.txt and clients/<user>.json5")
    parser.add_argument("--acl", type=Path, required=True, metavar="FILE",
                        help="the router config whose access_control subjects name the users")
    parser.add_argument("--router", default="tcp/router:7447", help="endpoint the clients connect to")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    path = write_deployment(args.out, acl_users(args.acl), args.router)
    print(f"secrets in {path.parent}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
