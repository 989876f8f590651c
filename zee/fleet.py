"""What is on the bus: ``zee ls`` (every hand alive, what drives it, how it streams) and ``zee health``.

Everything here is read from the key space (DESIGN §7), so it works the same on one laptop and
across a fleet of hosts joined through routers:

* presence: liveliness tokens ``zee/<hand>/alive/<service>``, read by a liveliness *subscriber* with
  history (zenoh 1.10's liveliness query hangs past its timeout once it matches more than 256 tokens);
* the HAL's kind and nominal rate: the ``zee/<hand>/hal/info`` queryable (:class:`HalInfo`);
* state rate and age: ``zee/<hand>/state`` sampled for a short window;
* catalog size: a ``get`` on ``zee/<hand>/catalog`` (the extractor's queryable).

``zee health`` is the container health check: exit 0 when a service's token is alive (or, for
services without one, when a queryable answers), 1 otherwise.
"""

from __future__ import annotations

import argparse
import functools
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import TypeVar

import msgspec
import zenoh

from zee import bus
from zee.cliargs import (
    add_session_arguments,
    console,
    endpoint_text,
    open_client_session,
    open_session_from_args,
)
from zee.discovery import Unreachable, wait_alive, wait_served
from zee.hal import query_hal_infos
from zee.keys import ALIVE, CATALOG, HAL_INFO, STATE

__all__ = [
    "HandRow",
    "add_commands",
    "alive_services",
    "build_parser",
    "check_alive",
    "check_queryable",
    "list_hands",
    "main",
]

DEFAULT_WINDOW_S = 1.0
DEFAULT_TIMEOUT_S = 2.0

T = TypeVar("T")


class HandRow(msgspec.Struct, kw_only=True):
    """One hand as ``zee ls`` shows it. ``None`` means unknown (no reply, no sample in the window)."""

    hand: str
    services: list[str]  # services whose liveliness token is alive, sorted
    hal_kind: str | None = None
    hal_rate_hz: float | None = None  # nominal loop rate the HAL reports
    joints: int | None = None  # commanded joints
    state_rate_hz: float | None = None  # measured on zee/<hand>/state over the window
    state_age_s: float | None = None  # wall clock now minus the newest state's stamp (clocks must agree)
    catalog_actions: int | None = None
    commander: bool = False


# Decoding only the fields needed keeps the 500 Hz-per-hand state callback cheap; unknown fields
# are ignored because these Structs do not forbid them (the wire types do).
class _Stamped(msgspec.Struct):
    stamp_ns: int


class _CatalogSize(msgspec.Struct):
    actions: list[msgspec.Raw]


class _StateMeter:
    """Counts states per hand and keeps the first/last receive time and the newest stamp."""

    def __init__(self, session: zenoh.Session, space: bus.KeySpace) -> None:
        self._space = space
        self._lock = threading.Lock()
        self._count: dict[str, int] = {}
        self._first: dict[str, int] = {}
        self._last: dict[str, int] = {}
        self._stamp: dict[str, int] = {}
        self._sub = session.declare_subscriber(space.all_hands(STATE), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        parts = self._space.split(str(sample.key_expr))
        if parts is None:
            return
        try:
            stamp = bus.decode_payload(sample.payload.to_bytes(), _Stamped, sample.encoding).stamp_ns
        except (msgspec.DecodeError, msgspec.ValidationError):
            return  # garbage is the recorder's business, not a state
        hand = parts[0]
        with self._lock:
            self._count[hand] = self._count.get(hand, 0) + 1
            self._first.setdefault(hand, now)
            self._last[hand] = now
            self._stamp[hand] = max(stamp, self._stamp.get(hand, 0))

    def rate_and_age(self, hand: str) -> tuple[float | None, float | None]:
        with self._lock:
            n = self._count.get(hand, 0)
            span = (self._last[hand] - self._first[hand]) / 1e9 if n > 1 else 0.0
            stamp = self._stamp.get(hand)
        rate = (n - 1) / span if span > 0 else None
        age = (time.time_ns() - stamp) / 1e9 if stamp is not None else None
        return rate, age

    def close(self) -> None:
        self._sub.undeclare()


SETTLE_S = 0.2  # no new token for this long: the history of a liveliness subscriber is complete


class _Tokens:
    """The liveliness tokens alive on ``key``, kept up to date by a subscriber with history.

    Works for any number of tokens, where a liveliness query matching more than 256 hangs past its
    timeout (zenoh 1.10). Memory: one key string per token alive.
    """

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._changed = time.monotonic()
        self._sub = session.liveliness().declare_subscriber(key, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            (self._alive.add if sample.kind == zenoh.SampleKind.PUT else self._alive.discard)(key)
            self._changed = time.monotonic()

    def settle(self, timeout: float, quiet_s: float = SETTLE_S) -> set[str]:
        """The keys alive once no token came or went for ``quiet_s`` (at most ``timeout`` from now)."""
        end = time.monotonic() + timeout
        while True:
            with self._lock:
                quiet = time.monotonic() - self._changed
                alive = set(self._alive)
            if quiet >= quiet_s or time.monotonic() >= end:
                return alive
            time.sleep(min(quiet_s - quiet, max(end - time.monotonic(), 0.0), 0.05))

    def close(self) -> None:
        self._sub.undeclare()


def _by_hand(keys: set[str], space: bus.KeySpace) -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for key in keys:
        parts = space.split(key)
        if parts is not None and parts[1].startswith(f"{ALIVE}/"):
            found.setdefault(parts[0], set()).add(parts[1].removeprefix(f"{ALIVE}/"))
    return found


def alive_services(
    session: zenoh.Session, space: bus.KeySpace | None = None, timeout: float = DEFAULT_TIMEOUT_S
) -> dict[str, set[str]]:
    """hand -> names of the services whose ``alive`` token is present now."""
    space = space or bus.KeySpace.from_env()
    tokens = _Tokens(session, space.all_alive())
    try:
        return _by_hand(tokens.settle(timeout), space)
    finally:
        tokens.close()


def _catalog_sizes(session: zenoh.Session, space: bus.KeySpace, timeout: float) -> dict[str, int]:
    sizes: dict[str, int] = {}
    for catalog, sample, _replier in bus.decoded_replies(session, space.all_hands(CATALOG), _CatalogSize, timeout,
                                                         encoding=bus.MSGPACK):
        parts = space.split(str(sample.key_expr))
        if parts is not None and parts[1] == CATALOG:
            sizes[parts[0]] = len(catalog.actions)
    return sizes


def list_hands(
    session: zenoh.Session,
    space: bus.KeySpace | None = None,
    *,
    window_s: float = DEFAULT_WINDOW_S,
    timeout: float = DEFAULT_TIMEOUT_S,
) -> list[HandRow]:
    """Every hand with at least one service alive, sorted by id.

    Blocks for about ``window_s`` (the state rate is measured over it) plus the queries. The
    queries run after the window, so a session that has just opened has discovered the bus by then.
    """
    space = space or bus.KeySpace.from_env()
    meter = _StateMeter(session, space)
    tokens = _Tokens(session, space.all_alive())
    try:
        time.sleep(window_s)
        alive = _by_hand(tokens.settle(timeout), space)
        infos = query_hal_infos(session, space.all_hands(HAL_INFO), timeout)
        catalogs = _catalog_sizes(session, space, timeout)
    finally:
        tokens.close()
        meter.close()
    rows = []
    for hand in sorted(set(alive) | set(infos)):
        services = alive.get(hand, set())
        info = infos.get(hand)
        rate, age = meter.rate_and_age(hand)
        rows.append(HandRow(
            hand=hand,
            services=sorted(services),
            hal_kind=info.kind if info else None,
            hal_rate_hz=info.rate_hz if info else None,
            joints=len(info.joints) if info else None,
            state_rate_hz=rate,
            state_age_s=age,
            catalog_actions=catalogs.get(hand),
            commander="commander" in services,
        ))
    return rows


def check_alive(
    session: zenoh.Session,
    service: str,
    hand: str | None = None,
    space: bus.KeySpace | None = None,
    timeout: float = DEFAULT_TIMEOUT_S,
) -> list[str]:
    """The hands on which ``service`` has its liveliness token alive (only ``hand``, if given)."""
    space = space or bus.KeySpace.from_env()
    bus.validate_chunk(service, "service name")
    key = space.hand(hand).alive(service) if hand else space.all_alive(service)
    tokens = _Tokens(session, key)
    try:
        return sorted(_by_hand(tokens.settle(timeout), space))
    finally:
        tokens.close()


def check_queryable(session: zenoh.Session, key: str, timeout: float = DEFAULT_TIMEOUT_S) -> bool:
    """True if some queryable on ``key`` answers (any reply, even an error: it is alive)."""
    return any(True for _ in session.get(key, timeout=timeout))


# ------------------------------------------------------------------------------------------ CLI


def _fmt(value: float | None, spec: str, unit: str = "") -> str:
    return "-" if value is None else f"{value:{spec}}{unit}"


def _joined(command: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Exit 1 with a message when no router answers: a health check must fail, not crash."""

    @functools.wraps(command)
    def run(args: argparse.Namespace) -> int:
        try:
            return command(args)
        except zenoh.ZError as e:
            print(f"zee {args.command}: cannot join the bus: {e}", file=sys.stderr)
            return 1

    return run


@_joined
def cmd_ls(args: argparse.Namespace) -> int:
    with open_session_from_args(args) as session:
        rows = list_hands(session, window_s=args.window, timeout=args.timeout)
        alone = not bus.linked(session)
    if not rows and alone:  # an empty table alone would not say whether anything was there to ask
        print(f"zee ls: no other zee process linked at {endpoint_text(args)}: is `zee up` running?", file=sys.stderr)
    if args.json:
        sys.stdout.buffer.write(msgspec.json.encode(rows) + b"\n")
        return 0
    from rich.table import Table

    table = Table(title=f"{len(rows)} hand{'s' if len(rows) != 1 else ''} alive", title_justify="left")
    for column in ("hand", "hal", "joints", "state rate", "state age", "catalog", "commander", "services"):
        table.add_column(column)
    for r in rows:
        if r.hal_kind and r.hal_rate_hz:
            hal = f"{r.hal_kind} @ {r.hal_rate_hz:g} Hz"
        else:  # a HAL without the info queryable (older zee), or no HAL at all
            hal = "alive" if "hal" in r.services else "-"
        table.add_row(r.hand, hal, _fmt(r.joints, "d"), _fmt(r.state_rate_hz, ".0f", " Hz"),
                      _fmt(None if r.state_age_s is None else r.state_age_s * 1e3, ".1f", " ms"),
                      _fmt(r.catalog_actions, "d", " actions"), "yes" if r.commander else "no",
                      " ".join(r.services))
    console().print(table)  # the terminal's width; in a pipe, names whole
    return 0


@_joined
def cmd_health(args: argparse.Namespace) -> int:
    # A fresh session learns the mesh in milliseconds: wait for the token (or the queryable) to be known,
    # up to --timeout, rather than asking once, too early, and reporting a live service as dead.
    try:
        return _health(args)
    except Unreachable as e:  # a health check fails, it does not crash
        print(f"NOT alive: {e}", file=sys.stderr)
        return 1


def _health(args: argparse.Namespace) -> int:
    with open_client_session(args) as session:
        if args.query:
            ok = wait_served(session, args.query, args.timeout) and check_queryable(session, args.query, args.timeout)
            what = f"queryable {args.query}"
        else:
            space = bus.KeySpace.from_env()
            bus.validate_chunk(args.service, "service name")
            key = space.hand(args.hand).alive(args.service) if args.hand else space.all_alive(args.service)
            ok = wait_alive(session, key, args.timeout)
            what = f"{args.service} of hand {args.hand}" if args.hand else f"{args.service} (any hand)"
    where = "" if ok else f" after {args.timeout:g} s ({endpoint_text(args)})"
    print(f"{what}: {'alive' if ok else 'NOT alive'}{where}", file=sys.stderr)
    return 0 if ok else 1


def _session_arguments(p: argparse.ArgumentParser) -> None:
    add_session_arguments(p)
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help=f"wait this long for replies (default {DEFAULT_TIMEOUT_S:g})")


def add_commands(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``ls`` and ``health`` to a ``zee`` CLI."""
    p = subparsers.add_parser(
        "ls", help="list every hand alive on the bus",
        description="List every hand with a service alive: HAL kind and rate, state rate and age, catalog "
        "size, commander presence. Works across hosts joined through routers.",
    )
    p.add_argument("--window", type=float, default=DEFAULT_WINDOW_S, metavar="S",
                   help=f"measure state rates over this long (default {DEFAULT_WINDOW_S:g})")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    _session_arguments(p)
    p.set_defaults(run=cmd_ls)

    p = subparsers.add_parser(
        "health", help="exit 0 if a service is alive (container health checks)",
        description="Check a service's liveliness token (zee/<hand>/alive/<service>), or that a queryable "
        "answers (--query, for services without a token such as the recorder). Exit 0 alive, 1 not.",
    )
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("--service", metavar="NAME", help="hal, commander or extractor")
    target.add_argument("--query", metavar="KEY", help="a key some queryable serves, e.g. zee/@recorder/status")
    p.add_argument("--hand", metavar="ID", help="with --service: this hand only (default: any hand)")
    _session_arguments(p)
    p.set_defaults(run=cmd_health)


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``python -m zee.fleet`` (``ls`` and ``health``, as in ``zee``)."""
    parser = argparse.ArgumentParser(prog="zee-fleet", description="Inspect the hands on the bus.")
    add_commands(parser.add_subparsers(dest="command", required=True, metavar="COMMAND"))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
