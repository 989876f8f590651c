"""argparse types for the numbers zee's commands take (a bad value is a usage error that names it), and the
Zenoh session options every command and service shares."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, ExitStack, contextmanager
from typing import TYPE_CHECKING

import zenoh

from zee import bus

if TYPE_CHECKING:
    from rich.console import Console

__all__ = [
    "add_service_arguments",
    "add_session_arguments",
    "console",
    "embedded_port",
    "endpoint_text",
    "integer_between",
    "key_space_from_args",
    "non_negative",
    "open_client_session",
    "open_session_from_args",
    "positive",
    "session_config_from_args",
]


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    return value if math.isfinite(value) else math.nan


def positive(text: str) -> float:
    """A finite number > 0 (a rate, a period, a size)."""
    value = _finite(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    value = _finite(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def integer_between(low: int, high: int, what: str) -> Callable[[str], int]:
    """An integer in [low, high]; ``what`` names it in the error (e.g. "a TCP port")."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected {what} {low}-{high}, got {text!r}")
        return value

    return parse


# ------------------------------------------------------------------------------------ Zenoh session

ENV_HELP = "default: the ZEE_* environment, else the embedded loopback mesh"


def console(stderr: bool = False) -> Console:
    """A rich console for tables and messages: the terminal's width in a terminal; in a pipe, no wrapping
    and no truncated names (rich would assume 80 columns)."""
    from rich.console import Console

    stream = sys.stderr if stderr else sys.stdout
    return Console(stderr=stderr, highlight=False, width=None if stream.isatty() else 100_000)


class _PortOrDevice(argparse.Action):
    """``--port`` of a service whose own ``--port`` names a serial device (hal_robotiq): a number is the
    seed's port, anything else the device, stored in ``self.const`` (the device option's dest)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> None:
        text = str(values)
        if text.isdigit():
            try:
                setattr(namespace, self.dest, integer_between(1, 65535, "a TCP port")(text))
            except argparse.ArgumentTypeError as e:
                raise argparse.ArgumentError(self, str(e)) from None
        else:
            setattr(namespace, self.const, text)


def add_session_arguments(p: argparse.ArgumentParser, *, prefix: bool = False, device: str | None = None) -> None:
    """The session options every command and service takes, each the same as its environment variable:
    ``--connect`` (ZEE_CONNECT), ``--listen`` (ZEE_LISTEN), ``--mode`` (ZEE_MODE), and ``--port``, the
    loopback port of the embedded mesh's seed (default 7447). With ``device`` (the dest of the service's
    own device option), ``--port`` also takes a device: a number is the seed's port, a path the device."""
    g = p.add_argument_group(f"Zenoh session ({ENV_HELP} on port {bus.DEFAULT_PORT})")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable; as ZEE_CONNECT)")
    g.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7448 (repeatable; as ZEE_LISTEN)")
    g.add_argument("--mode", choices=("peer", "client"), help="session mode (as ZEE_MODE; default peer)")
    if device is None:
        g.add_argument("--port", type=integer_between(1, 65535, "a TCP port"), metavar="N",
                       help=f"loopback port of the embedded mesh's seed (default {bus.DEFAULT_PORT})")
    else:
        g.add_argument("--port", action=_PortOrDevice, const=device, metavar="N|DEVICE",
                       help=f"a number: the loopback port of the embedded mesh's seed (default {bus.DEFAULT_PORT}); "
                       "a device path (e.g. /dev/ttyUSB0): the serial device, as --device. Give --port twice for "
                       "both, e.g. --port /dev/ttyUSB0 --port 7500")
    if prefix:
        g.add_argument("--prefix", default=None, metavar="PREFIX",
                       help="deployment key prefix (default $ZEE_PREFIX, none)")


def add_service_arguments(p: argparse.ArgumentParser, *, standby: bool = True, device: str | None = None) -> None:
    """What every service takes: the session options, and ``--standby`` (for a role a hand has once:
    wait for the one alive to stop instead of refusing to start). ``device``: see :func:`add_session_arguments`."""
    add_session_arguments(p, device=device)
    if standby:
        p.add_argument("--standby", action="store_true",
                       help="if the hand already has this service alive, wait until it stops and take over "
                       "(default: refuse to start, naming it)")


def session_config_from_args(args: argparse.Namespace) -> zenoh.Config | None:
    """A session config from ``--connect`` / ``--listen`` / ``--mode``, or None when none is given.

    Given endpoints replace the embedded mesh's (the peer then talks only to what it was told);
    ``ZEE_ZENOH_CONFIG`` still supplies the base config if set. None leaves the choice to
    :func:`zee.bus.open_session`: the ``ZEE_*`` environment, else the embedded mesh on ``--port``.
    """
    connect, listen, mode = getattr(args, "connect", None), getattr(args, "listen", None), getattr(args, "mode", None)
    if not (connect or listen or mode):
        return None
    env = dict(os.environ)
    default_listen = [] if (mode or env.get(bus.ENV_MODE)) == "client" else [bus.loopback(0)]
    seed = bus.loopback(embedded_port(args))
    default_connect = [] if connect or env.get(bus.ENV_CONNECT) or seed in (listen or []) else [seed]
    base = bus.peer_config(listen or default_listen, connect or default_connect)
    if connect:
        env[bus.ENV_CONNECT] = ",".join(connect)
    if listen:
        env[bus.ENV_LISTEN] = ",".join(listen)
    if mode:
        env[bus.ENV_MODE] = mode
    return bus.session_config(base, env=env)


def embedded_port(args: argparse.Namespace) -> int:
    port: int | None = getattr(args, "port", None)
    return bus.DEFAULT_PORT if port is None else port


def open_session_from_args(args: argparse.Namespace) -> AbstractContextManager[zenoh.Session]:
    """:func:`zee.bus.open_session` with the session options of ``args``."""
    return bus.open_session(session_config_from_args(args), embedded_port=embedded_port(args))


@contextmanager
def open_client_session(args: argparse.Namespace) -> Iterator[zenoh.Session]:
    """The session of a command that only asks (grasp, define, describe, actions, health): without session
    options or ``ZEE_*`` variables, a Zenoh *client* of the embedded mesh's seed, which routes for it, so
    that it reaches every service at once instead of waiting to be linked to each peer of the mesh."""
    from zee import access, credentials
    from zee.discovery import Unreachable

    with ExitStack() as stack:
        try:
            if session_config_from_args(args) is not None or bus.uses_session_env(os.environ):
                session = stack.enter_context(open_session_from_args(args))
            else:
                seed = bus.loopback(embedded_port(args))
                # It only asks: the operator role (send goals, query, read), unless $ZEE_USER names another.
                creds = credentials.installation(user=os.environ.get(credentials.ENV_USER) or access.OPERATOR)
                session = stack.enter_context(bus.open_session(credentials.secure(bus.client_config([seed]), creds)))
        except zenoh.ZError:  # a client session cannot open without the peer or router it connects to
            raise Unreachable(f"nothing answers on the {endpoint_text(args)} — is `zee up` running? "
                              "(--port N or --connect ENDPOINT for another)") from None
        yield session


def endpoint_text(args: argparse.Namespace | None = None) -> str:
    """Where a session opened from ``args`` looks for the others, for messages: "endpoint tcp/..."."""
    connect = getattr(args, "connect", None) or [
        e.strip() for e in os.environ.get(bus.ENV_CONNECT, "").split(",") if e.strip()]
    if connect:
        return "endpoint " + ", ".join(connect)
    if os.environ.get(bus.ENV_CONFIG):
        return f"Zenoh config {os.environ[bus.ENV_CONFIG]}"
    return "endpoint " + bus.loopback(embedded_port(args) if args is not None else bus.DEFAULT_PORT)


def key_space_from_args(args: argparse.Namespace) -> bus.KeySpace:
    prefix = getattr(args, "prefix", None)
    return bus.KeySpace(prefix=prefix) if prefix is not None else bus.KeySpace.from_env()
