"""Zenoh session configs and opening a session (DESIGN §7: one loopback mesh by default).

:func:`peer_config`, :func:`client_config`, :func:`router_config`, :func:`embedded_config` build configs;
:func:`session_config` applies a config file and the environment; :func:`open_session` is a context
manager that always closes the session (an open session hangs the interpreter at exit).

Environment variables (read by :func:`session_config` and :func:`open_session`):

``ZEE_ZENOH_CONFIG``  path of a Zenoh JSON5 config file replacing the built-in default
``ZEE_MODE``          ``peer`` | ``client`` | ``router``
``ZEE_CONNECT``       comma-separated endpoints to connect to, e.g. ``tcp/10.0.0.2:7447``
``ZEE_LISTEN``        comma-separated endpoints to listen on
``ZEE_AUTH``          ``1``: with the variables above, still authenticate as the embedded mesh does
                      (set by :class:`zee.stack.Stack` for its services; without any of them it always does)
``ZEE_USER``          the user (role, :mod:`zee.access`) an authenticating session presents; default ``zee``
"""

from __future__ import annotations

import functools
import json
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any, Literal

import zenoh

from zee import credentials
from zee.errors import ZeeError

log = logging.getLogger("zee.bus")

DEFAULT_PORT = 7447  # Zenoh's well-known port: the embedded seed peer listens here
# Zenoh's 10 s default lease hides a hung HAL for 10 s; 1 s loses live ones on a busy host (bench/lease.py,
# figures in deploy/README.md, "Choosing the lease").
DEFAULT_LEASE_MS = 1500
LOCALHOST = "127.0.0.1"
JOIN_WAIT_S = 5.0  # an embedded joiner linked to nobody after this says so

ENV_CONFIG = "ZEE_ZENOH_CONFIG"
ENV_MODE = "ZEE_MODE"
ENV_CONNECT = "ZEE_CONNECT"
ENV_LISTEN = "ZEE_LISTEN"
ENV_AUTH = "ZEE_AUTH"
_SESSION_ENV = (ENV_CONFIG, ENV_MODE, ENV_CONNECT, ENV_LISTEN)

Mode = Literal["peer", "client", "router"]


def loopback(port: int) -> str:
    """The TCP endpoint ``tcp/127.0.0.1:<port>``."""
    return f"tcp/{LOCALHOST}:{port}"


def free_port() -> int:
    """A TCP port that was free on loopback a moment ago (for tests; racy by nature)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOCALHOST, 0))
        port: int = s.getsockname()[1]
        return port


def _config(mode: Mode, listen: Sequence[str], connect: Sequence[str], lease_ms: int) -> dict[str, Any]:
    return {
        "mode": mode,
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        # Multicast scouting would join unrelated Zenoh systems on the LAN; gossip is what lets a
        # star of peers (everyone connects to one seed) turn into a full mesh. Of two peers gossip introduces,
        # only the one with the greater id connects: when both did at once, both links could be dropped as
        # duplicates, and one trio in ten stayed a star whose joiners never heard each other (a seed peer does
        # not route between them).
        "scouting": {"multicast": {"enabled": False},
                     "gossip": {"enabled": True,
                                "autoconnect_strategy": {"peer": {"to_peer": "greater-zid", "to_router": "always"}}}},
        # Needed by AdvancedPublisher (latched catalogs/results) and gives samples a timestamp.
        "timestamping": {"enabled": True},
        # keep_alive messages per lease: the default ratio, stated so the pair reads together.
        "transport": {"link": {"tx": {"lease": lease_ms, "keep_alive": 4}}},
    }


def peer_config(
    listen: Sequence[str] = (loopback(0),),
    connect: Sequence[str] = (),
    *,
    lease_ms: int = DEFAULT_LEASE_MS,
) -> dict[str, Any]:
    """Peer-mode config: explicit endpoints, multicast off, gossip on, short lease, timestamps.

    Port 0 in a listen endpoint picks a free port; connect to at least one other peer (or a
    router) that listens on a known port.
    """
    return _config("peer", listen, connect, lease_ms)


class BadSessionConfig(ZeeError, ValueError):
    """A session option or ``ZEE_*`` variable that cannot make a Zenoh config (a ValueError too, as it always was)."""

    code = "bad_session_config"


def client_config(connect: Sequence[str], *, lease_ms: int = DEFAULT_LEASE_MS) -> dict[str, Any]:
    """Client-mode config talking to the router(s) at ``connect``."""
    if not connect:
        raise BadSessionConfig("a client needs at least one router endpoint to connect to")
    return _config("client", (), connect, lease_ms)


def router_config(
    listen: Sequence[str], connect: Sequence[str] = (), *, lease_ms: int = DEFAULT_LEASE_MS
) -> dict[str, Any]:
    """Router-mode config: a Python process opened with it stands in for ``zenohd``."""
    return _config("router", listen, connect, lease_ms)


def embedded_config(
    port: int = DEFAULT_PORT, *, seed: bool, auth: bool = True, listen: Sequence[str] = (), connect: Sequence[str] = ()
) -> dict[str, Any]:
    """The loopback peer mesh of the embedded deployment.

    The seed listens on ``port``; every other peer listens on a free port and connects to the
    seed, and gossip introduces the peers to each other, so the mesh outlives its seed.
    :func:`open_session` without a config elects the seed itself: the first process to bind the port
    becomes it. (`zee up` starts its services as Zenoh clients of its own seed instead: see
    :meth:`zee.stack.Stack.child_env`.)

    With ``auth``, every peer presents this installation's credentials and requires them of whoever
    connects (:mod:`zee.credentials`), and the seed writes the client config outside programs open.
    ``listen`` and ``connect`` add endpoints (``--listen``/``--connect``) to the mesh's own.
    """
    if seed:
        config = peer_config([loopback(port), *listen], connect)
    else:
        config = peer_config([loopback(0), *listen], [loopback(port), *connect])
    if not auth:
        return config
    if seed:
        credentials.write_client_config(port)
    return credentials.secure(config)


def _split_endpoints(value: str) -> list[str]:
    return [e.strip() for e in value.split(",") if e.strip()]


def uses_session_env(env: Mapping[str, str]) -> bool:
    return any(env.get(name) for name in _SESSION_ENV)


def session_config(default: Mapping[str, Any] | None = None, *, env: Mapping[str, str] | None = None) -> zenoh.Config:
    """Build the session config: a file or ``default`` (embedded joiner if None), then env overrides.

    ``ZEE_ZENOH_CONFIG`` names a JSON5 file that replaces ``default`` entirely; ``ZEE_MODE``,
    ``ZEE_CONNECT`` and ``ZEE_LISTEN`` then override single keys of whichever base was chosen. The
    session authenticates as the embedded mesh does with ``ZEE_AUTH=1``, or when it is the embedded
    joiner and no session variable is set; otherwise the endpoints named may be a router or a peer
    without authentication, where an opener's credentials fail.
    """
    env = os.environ if env is None else env
    path = env.get(ENV_CONFIG)
    if path:
        conf = zenoh.Config.from_file(path)
    else:
        base = json.loads(json.dumps(dict(default or embedded_config(seed=False, auth=False))))  # a copy
        if env.get(ENV_AUTH) == "1" or (default is None and not uses_session_env(env)):
            base = credentials.secure(base)
        conf = zenoh.Config.from_json5(json.dumps(base))
    mode = env.get(ENV_MODE)
    if mode:
        if mode not in ("peer", "client", "router"):
            raise BadSessionConfig(f"{ENV_MODE} must be peer, client or router, not {mode!r}")
        conf.insert_json5("mode", json.dumps(mode))
    if env.get(ENV_CONNECT):
        conf.insert_json5("connect/endpoints", json.dumps(_split_endpoints(env[ENV_CONNECT])))
    if env.get(ENV_LISTEN):
        conf.insert_json5("listen/endpoints", json.dumps(_split_endpoints(env[ENV_LISTEN])))
    return conf


@functools.cache
def _init_zenoh_logging() -> None:
    # Rust-side logs only when RUST_LOG asks for them; done once per process.
    zenoh.try_init_log_from_env()


class PortInUse(ZeeError):
    """A listen endpoint is taken: one line naming it and the option that changes it."""

    code = "port_in_use"


_BUSY_ENDPOINT = re.compile(r"(?:tcp|udp|tls|quic|ws)/[^\s:]+:\d+")


def _zopen(config: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        if "Address already in use" not in str(e):
            raise
        found = _BUSY_ENDPOINT.search(str(e))
        endpoint = found.group(0) if found else "a listen endpoint"
        raise PortInUse(f"{endpoint} is already in use (another `zee up`, zee service or Zenoh router?): "
                        "choose another with --port N, or --listen ENDPOINT") from None


def _open(config: Mapping[str, Any] | zenoh.Config | None, embedded_port: int) -> zenoh.Session:
    _init_zenoh_logging()
    if isinstance(config, zenoh.Config):
        return _zopen(config)
    if config is not None:
        return _zopen(zenoh.Config.from_json5(json.dumps(dict(config))))
    if uses_session_env(os.environ):
        return _zopen(session_config())
    try:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(embedded_config(embedded_port, seed=True))))
        log.info("embedded mesh: this process is the seed on %s", loopback(embedded_port))
        return session
    except zenoh.ZError as e:
        if "Address already in use" not in str(e):
            raise
    # Someone else is the seed: join it (the link comes up within milliseconds, or is retried).
    session = _zopen(zenoh.Config.from_json5(json.dumps(embedded_config(embedded_port, seed=False))))
    _warn_if_alone(session, loopback(embedded_port))
    return session


def linked(session: zenoh.Session) -> bool:
    """Whether the session has a link to any other Zenoh peer or router."""
    return bool(session.info.peers_zid() or session.info.routers_zid())


def _warn_if_alone(session: zenoh.Session, seed: str) -> None:
    """Say so if the seed's port took this joiner nowhere: held by a program that speaks no Zenoh, or by a
    mesh that refuses this installation's credentials. The session would otherwise wait alone in silence."""

    def check() -> None:
        end = time.monotonic() + JOIN_WAIT_S
        while not session.is_closed():  # a closed session (a short command that is done) lists no peers
            if linked(session):
                return
            if time.monotonic() >= end:
                log.warning("embedded mesh: nothing on %s answered as a zee seed within %g s (a program that is not "
                            "zee holds the port, or a mesh with other credentials): this process is alone; choose "
                            "another port with --port N", seed, JOIN_WAIT_S)
                return
            time.sleep(0.1)

    threading.Thread(target=check, name="zee-join-check", daemon=True).start()


@contextmanager
def open_session(
    config: Mapping[str, Any] | zenoh.Config | None = None, *, embedded_port: int = DEFAULT_PORT
) -> Iterator[zenoh.Session]:
    """Open a Zenoh session and close it on exit, whatever happens.

    ``config`` may be a dict (see :func:`peer_config`), a ``zenoh.Config``, or None: then the
    environment decides (:func:`session_config`), or, with no ``ZEE_*`` session variable set, the
    embedded loopback mesh on ``embedded_port`` (:func:`embedded_config`; this process becomes the
    seed if the port is free, else it joins the seed).
    """
    session = _open(config, embedded_port)
    try:
        yield session
    finally:
        session.close()
