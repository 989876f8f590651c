"""``zee router``: a Zenoh router in a Python process, for fleets where no ``zenohd`` binary is at hand.

A zenoh-python session opened in ``"mode": "router"`` routes between clients and peers and enforces
``access_control`` and ``transport.auth.usrpwd`` exactly like ``zenohd`` (it is the same Rust core;
plugins such as storages and REST are what it lacks). Services then run as clients of it::

    zee router --listen tcp/0.0.0.0:7447                      # on the router host
    ZEE_MODE=client ZEE_CONNECT=tcp/<router>:7447 zee hal-dummy left=...   # on every other host

Every session that connects or leaves is logged with its kind, zid and address, so the log says
what was on the bus (plus the link's auth identifier when Zenoh reports one, e.g. a TLS name;
user/password sessions are named in the ``--log-acl`` lines instead). ``--log-acl`` adds Zenoh's
own access-control decisions: with zenoh 1.10 they are trace-level lines, one per key expression,
message kind and session (cached after that), plus one per message on undeclared keys, e.g.
``... Username(operator) ... is unauthorized to Put (ingress) on zee/left/setpoint``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import zenoh

from zee import bus, lifecycle

__all__ = [
    "ACL_LOG_FILTER",
    "DEFAULT_LISTEN",
    "RouterProcess",
    "SessionLog",
    "add_commands",
    "build_parser",
    "client_env",
    "main",
    "router_session_config",
    "run_router",
]

log = logging.getLogger("zee.router")

# Loopback unless told otherwise: a router on every interface without authentication lets anyone who
# reaches the port onto the bus. Other hosts need `--listen tcp/0.0.0.0:7447` (and a config with auth).
DEFAULT_LISTEN = (f"tcp/{bus.LOCALHOST}:{bus.DEFAULT_PORT}",)
# zenoh 1.10 logs its ACL decisions (allowed and denied) at trace level under this target;
# "warn" keeps the rest of the Rust side quiet.
ACL_LOG_FILTER = "warn,zenoh::net::routing::interceptor::access_control=trace"
QUIET_LOG_FILTER = "warn"


def _parse_override(text: str) -> tuple[str, str]:
    """``KEY:VALUE`` (zenohd's ``--cfg`` syntax): KEY a config path, VALUE a JSON5 value."""
    key, sep, value = text.partition(":")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY:JSON5_VALUE, got {text!r}")
    return key.strip("/"), value


def _loopback_only(endpoint: str) -> bool:
    """Whether ``endpoint`` (``tcp/HOST:PORT``) listens on a loopback address only."""
    host = endpoint.partition("/")[2].rpartition(":")[0].strip("[]")
    return host in ("localhost", "::1") or host.startswith("127.")


def router_session_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    overrides: Sequence[tuple[str, str]] = (),
) -> zenoh.Config:
    """The router's session config.

    With ``config_file`` (JSON5, e.g. ``deploy/router-acl.json5``) that file is the base, as for
    ``zenohd -c``; without it, :func:`zee.bus.router_config` (short lease, timestamps, no multicast
    scouting) listening on ``listen`` or :data:`DEFAULT_LISTEN`. Non-empty ``listen`` / ``connect``
    replace the file's endpoints, then each ``(path, json5)`` override is inserted. The mode is
    always ``router``: that is what this process is for.
    """
    if config_file is not None:
        conf = zenoh.Config.from_file(str(config_file))
        mode = json.loads(conf.get_json("mode"))
        if mode not in (None, "router"):
            log.warning("%s sets mode %r; running as a router anyway", config_file, mode)
        conf.insert_json5("mode", json.dumps("router"))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    else:
        conf = zenoh.Config.from_json5(json.dumps(bus.router_config(list(listen or DEFAULT_LISTEN))))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    for key, value in overrides:
        conf.insert_json5(key, value)
    return conf


@dataclass(frozen=True)
class _Remote:
    kind: str
    address: str
    user: str | None

    def describe(self, zid: str) -> str:
        user = f", user {self.user}" if self.user else ""
        return f"{self.kind} {zid} ({self.address}{user})"


class SessionLog:
    """Logs every transport (client, peer or router session) that opens or closes on ``session``."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session
        self._lock = threading.Lock()
        self._remotes: dict[str, _Remote] = {}
        # history=True: sessions that connected before the listener existed are reported too.
        self._listener = session.info.declare_transport_events_listener(self._on_event, history=True)

    def _remote(self, transport: zenoh.Transport) -> _Remote:
        zid = str(transport.zid)
        # The transport's links are established before the transport is reported, so they are
        # listed here; dst is the remote side's address. zenoh 1.10 leaves auth_identifier empty
        # for user/password links; it is shown when present.
        links = [link for link in self._session.info.links() if str(link.zid) == zid]
        address = ", ".join(link.dst for link in links) or "?"
        user = next((link.auth_identifier for link in links if link.auth_identifier), None)
        return _Remote(str(transport.whatami).lower(), address, user)

    def _on_event(self, event: zenoh.TransportEvent) -> None:
        try:
            zid = str(event.transport.zid)
            with self._lock:
                if event.kind == zenoh.SampleKind.PUT:
                    remote = self._remote(event.transport)
                    self._remotes[zid] = remote
                    verb = "connected"
                else:
                    known = self._remotes.pop(zid, None)
                    remote = known or _Remote(str(event.transport.whatami).lower(), "?", None)
                    verb = "left"
                count = len(self._remotes)
            log.info("%s %s; %d session%s connected", remote.describe(zid), verb, count, "" if count == 1 else "s")
        except Exception:  # never into Zenoh's thread
            log.exception("transport event")

    @property
    def connected(self) -> dict[str, str]:
        """zid -> kind of every session connected now."""
        with self._lock:
            return {zid: r.kind for zid, r in self._remotes.items()}

    def close(self) -> None:
        self._listener.undeclare()


def run_router(
    listen: Sequence[str],
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    *,
    overrides: Sequence[tuple[str, str]] = (),
    log_acl: bool = False,
    stop: threading.Event | None = None,
) -> int:
    """Run a router until SIGINT/SIGTERM (or until ``stop`` is set); returns the exit code.

    See :func:`router_session_config` for how ``listen``, ``connect``, ``config_file`` and
    ``overrides`` combine. ``RUST_LOG``, when set, decides Zenoh's own logging; otherwise warnings
    only, plus the access-control decisions with ``log_acl``.
    """
    try:
        conf = router_session_config(listen, connect, config_file, overrides)
    except (zenoh.ZError, OSError, ValueError) as e:
        log.error("bad router config: %s", e)
        return 2
    zenoh.init_log_from_env_or(ACL_LOG_FILTER if log_acl else QUIET_LOG_FILTER)
    endpoints = json.loads(conf.get_json("listen/endpoints"))
    acl = json.loads(conf.get_json("access_control/enabled"))
    auth = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) is not None
    exposed = [e for e in (endpoints if isinstance(endpoints, list) else []) if not _loopback_only(e)]
    if exposed and not auth:
        log.warning("serving %s without authentication: anyone who reaches it can join the bus "
                    "(see deploy/router-acl.json5)", ", ".join(exposed))
    event = stop if stop is not None else bus.StopEvent()
    with bus.stop_on_signals(event):
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as e:
            log.error("cannot start the router: %s", e)
            return 1
        try:
            sessions = SessionLog(session)
            try:
                log.info(
                    "router %s listening on %s (access control %s, user/password auth %s)",
                    session.info.zid(),
                    ", ".join(endpoints) if isinstance(endpoints, list) else "the Zenoh default",
                    "on" if acl else "off",
                    "on" if auth else "off",
                )
                bus.run_until_signal(event)
                log.info("router stopping; %d sessions were connected", len(sessions.connected))
            finally:
                sessions.close()
        finally:
            session.close()
    return 0


# ------------------------------------------------------------------------------- child processes


def client_env(connect: Sequence[str], base: Mapping[str, str] | None = None, **extra: str) -> dict[str, str]:
    """The environment that makes any zee service (or ``zee`` command) a client of these routers.

    ``base`` defaults to this process's environment; ``ZEE_LISTEN`` is dropped (clients do not
    listen), ``extra`` is added last (e.g. ``ZEE_ZENOH_CONFIG`` with credentials).
    """
    env = {k: v for k, v in (os.environ if base is None else base).items() if k != bus.ENV_LISTEN}
    env.update({bus.ENV_MODE: "client", bus.ENV_CONNECT: ",".join(connect), "PYTHONUNBUFFERED": "1"}, **extra)
    return env


def wait_for_tcp(host: str, port: int, timeout: float = 10.0) -> bool:
    """True once something accepts TCP connections on ``host:port``; False after ``timeout``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.05)
    return False


@dataclass
class RouterProcess:
    """``python -m zee.router`` as a child process: ``with RouterProcess(port) as r: ...``.

    For tests, benchmarks and scripts that need a real router to kill and restart. ``prefix`` is
    prepended to the command (e.g. ``["ip", "netns", "exec", "hostA"]``); ``host`` is where this
    process can reach the router's port to tell it is up. Output goes to ``log_path`` (appended, so a
    restarted router keeps one log) or is inherited.
    """

    port: int
    host: str = bus.LOCALHOST
    listen_host: str | None = None  # address to bind (default: host)
    config: Path | None = None
    cfg: Sequence[tuple[str, str]] = ()
    log_acl: bool = False
    log_path: Path | None = None
    prefix: Sequence[str] = ()
    env: Mapping[str, str] | None = None
    process: subprocess.Popen[bytes] | None = None
    _log: IO[bytes] | None = field(default=None, repr=False)

    @property
    def endpoint(self) -> str:
        return f"tcp/{self.host}:{self.port}"

    def command(self) -> list[str]:
        cmd = [*self.prefix, sys.executable, "-m", "zee.router",
               "--listen", f"tcp/{self.listen_host or self.host}:{self.port}"]
        if self.config is not None:
            cmd += ["--config", str(self.config)]
        for key, value in self.cfg:
            cmd += ["--cfg", f"{key}:{value}"]
        if self.log_acl:
            cmd.append("--log-acl")
        return cmd

    def start(self, timeout: float = 15.0) -> RouterProcess:
        """Start the router and return once its port accepts connections (RuntimeError if not)."""
        if self.log_path is not None and self._log is None:
            self._log = open(self.log_path, "ab")  # noqa: SIM115 - kept open across restarts
        env = dict(os.environ if self.env is None else self.env, PYTHONUNBUFFERED="1")
        self.process = subprocess.Popen(self.command(), stdout=self._log, stderr=self._log, env=env)
        if not wait_for_tcp(self.host, self.port, timeout):
            code = self.process.poll()
            self.stop()
            raise RuntimeError(f"router on {self.endpoint} not up after {timeout:g} s (exit code {code})")
        return self

    def kill(self) -> None:
        """SIGKILL: the router vanishes without closing anything, like a crashed host."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(10)

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM and wait (SIGKILL after ``timeout``); returns the exit code."""
        return None if self.process is None else lifecycle.stop(self.process, grace=timeout)

    def __enter__(self) -> RouterProcess:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()
        if self._log is not None:
            self._log.close()
            self._log = None


# ------------------------------------------------------------------------------------------ CLI


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default: the config file's, else {DEFAULT_LISTEN[0]})")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="another router to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    p.add_argument("--config", metavar="FILE", help="Zenoh JSON5 config file, e.g. deploy/router-acl.json5 "
                   "(access control, user/password auth)")
    p.add_argument("--cfg", action="append", type=_parse_override, default=[], metavar="KEY:VALUE",
                   help="set one config key to a JSON5 value, e.g. "
                   "'transport/auth/usrpwd/dictionary_file:\"creds.txt\"' (repeatable, applied last)")
    p.add_argument("--log-acl", action="store_true",
                   help="log Zenoh's access-control decisions, denials included (unless RUST_LOG is set)")


def cmd_router(args: argparse.Namespace) -> int:
    return run_router(args.listen or (), args.connect or (), args.config, overrides=args.cfg,
                      log_acl=args.log_acl)


def add_commands(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``router`` to a ``zee`` CLI."""
    p = subparsers.add_parser(
        "router", help="run a Zenoh router (access control, auth) for a fleet of hosts",
        description="Run a Zenoh router in this process: services on other hosts connect to it in client "
        "mode (ZEE_MODE=client ZEE_CONNECT=tcp/<this host>:7447). Logs every session that joins or leaves.",
    )
    _add_arguments(p)
    p.set_defaults(run=cmd_router)


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``python -m zee.router`` (the same options as ``zee router``)."""
    p = argparse.ArgumentParser(prog="zee-router", description="Run a Zenoh router in this process.")
    _add_arguments(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s")
    return cmd_router(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
