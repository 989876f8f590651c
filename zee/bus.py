"""The Zenoh runtime shared by every zee service.

* Session configs: :func:`peer_config`, :func:`client_config`, :func:`router_config`,
  :func:`session_config` (file / environment overrides) and :func:`open_session`, a context
  manager that always closes the session (an open session hangs the interpreter at exit).
* Key space (DESIGN §7): :class:`KeySpace` and :class:`HandKeys`, defined in :mod:`zee.keys`.
* Queryables: :func:`rpc_handler` / :func:`declare_rpc` decode msgpack or JSON requests, turn
  failures into :class:`~schemas.messages.ErrorReply` error replies and never raise into Zenoh;
  :func:`call` is the matching client and raises :class:`RpcError`.
* Streams: :class:`MsgPublisher` and :class:`TypedSubscriber` (garbage is counted, never raised).
* Presence: :func:`declare_alive` and :class:`PresenceWatcher`.
* Shutdown: :func:`stop_on_signals` and :func:`run_until_signal`.

Environment variables (read by :func:`session_config` and :func:`open_session`):

``ZEE_ZENOH_CONFIG``  path of a Zenoh JSON5 config file replacing the built-in default
``ZEE_MODE``          ``peer`` | ``client`` | ``router``
``ZEE_CONNECT``       comma-separated endpoints to connect to, e.g. ``tcp/10.0.0.2:7447``
``ZEE_LISTEN``        comma-separated endpoints to listen on
``ZEE_PREFIX``        deployment prefix prepended to the key space (see :meth:`KeySpace.from_env`)
``ZEE_AUTH``          ``1``: with the variables above, still authenticate as the embedded mesh does
                      (set by :class:`zee.stack.Stack` for its services; without any of them it always does)
``ZEE_USER``          the user (role, :mod:`zee.access`) an authenticating session presents; default ``zee``
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import re
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from types import FrameType
from typing import Any, Generic, Literal, TypeVar

import msgspec
import zenoh
import zenoh.ext

from schemas.messages import (
    JSON_ENCODER,
    MSGPACK_ENCODER,
    ErrorCode,
    ErrorReply,
    json_decoder,
    msgpack_decoder,
)
from zee import credentials
from zee.errors import RpcError, ZeeError
from zee.keys import (  # the key space lives in zee.keys; re-exported here, where every service has always found it
    DEFAULT_ROOT,
    ENV_PREFIX,
    RPC_NAMES,
    HandKeys,
    InvalidHandId,
    InvalidKeyChunk,
    KeySpace,
    validate_chunk,
    validate_hand_id,
)
from zee.provenance import source_of

__all__ = [
    "DEFAULT_LEASE_MS",
    "DEFAULT_PORT",
    "DEFAULT_ROOT",
    "ENV_PREFIX",
    "JSON",
    "MSGPACK",
    "RPC_NAMES",
    "BadSessionConfig",
    "ErrorCode",
    "ErrorReply",
    "HandKeys",
    "InvalidHandId",
    "InvalidKeyChunk",
    "KeyCache",
    "KeySpace",
    "LogThrottle",
    "MsgPublisher",
    "PortInUse",
    "PresenceWatcher",
    "RpcError",
    "StopEvent",
    "TypedSubscriber",
    "call",
    "client_config",
    "declare_alive",
    "declare_latched_messages",
    "declare_latched_publisher",
    "declare_latched_subscriber",
    "declare_rpc",
    "decode_payload",
    "embedded_config",
    "encode_payload",
    "error_reply",
    "free_port",
    "loopback",
    "open_session",
    "peer_config",
    "router_config",
    "rpc_handler",
    "run_until_signal",
    "session_config",
    "stop_on_signals",
    "validate_chunk",
    "validate_hand_id",
    "wire_format",
]

log = logging.getLogger("zee.bus")

T = TypeVar("T")
Req = TypeVar("Req")

DEFAULT_PORT = 7447  # Zenoh's well-known port: the embedded seed peer listens here
# Zenoh's 10 s default lease hides a hung HAL for 10 s. Measured with bench/lease.py (2 cores, busy
# processes beside it, load 14-18, 4 min each): 1 s lost a live HAL's token 3 times, 1.5 s never, and
# still notices a frozen process within 1.46 s (a killed one in < 0.7 s: its sockets close).
DEFAULT_LEASE_MS = 1500
LOCALHOST = "127.0.0.1"

ENV_CONFIG = "ZEE_ZENOH_CONFIG"
ENV_MODE = "ZEE_MODE"
ENV_CONNECT = "ZEE_CONNECT"
ENV_LISTEN = "ZEE_LISTEN"
ENV_AUTH = "ZEE_AUTH"
_SESSION_ENV = (ENV_CONFIG, ENV_MODE, ENV_CONNECT, ENV_LISTEN)

MSGPACK = zenoh.Encoding("application/msgpack")
JSON = zenoh.Encoding.APPLICATION_JSON

Mode = Literal["peer", "client", "router"]
WireFormat = Literal["msgpack", "json"]

# =========================================================================== session configs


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
        # star of peers (everyone connects to one seed) turn into a full mesh.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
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


def _uses_session_env(env: Mapping[str, str]) -> bool:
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
        if env.get(ENV_AUTH) == "1" or (default is None and not _uses_session_env(env)):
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
    if _uses_session_env(os.environ):
        return _zopen(session_config())
    try:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(embedded_config(embedded_port, seed=True))))
        log.info("embedded mesh: this process is the seed on %s", loopback(embedded_port))
        return session
    except zenoh.ZError as e:
        if "Address already in use" not in str(e):
            raise
    # Someone else is the seed: join it (the link comes up within milliseconds, or is retried).
    return _zopen(zenoh.Config.from_json5(json.dumps(embedded_config(embedded_port, seed=False))))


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


# =========================================================================== payload codec


def _encoding_str(encoding: zenoh.Encoding | str | None) -> str:
    return "" if encoding is None else str(encoding)


def wire_format(encoding: zenoh.Encoding | str | None, data: bytes) -> WireFormat:
    """Decide how a payload is encoded: by its declared encoding, else by sniffing.

    Sniffing is safe because no msgpack map (every zee message) starts with ``{`` (0x7b is a
    positive fixint in msgpack). An empty payload with no declared encoding counts as JSON.
    """
    enc = _encoding_str(encoding).split(";")[0]
    if "json" in enc:
        return "json"
    if "msgpack" in enc:
        return "msgpack"
    # An empty payload comes from a human with a CLI more often than not: answer readably.
    return "json" if not data or data.lstrip()[:1] == b"{" else "msgpack"


def decode_payload(data: bytes, type_: type[T], encoding: zenoh.Encoding | str | None = None) -> T:
    """Decode msgpack or JSON into ``type_`` with validation (raises ``msgspec.MsgspecError``)."""
    if wire_format(encoding, data) == "json":
        result: T = json_decoder(type_).decode(data)
    else:
        result = msgpack_decoder(type_).decode(data)
    return result


def encode_payload(obj: Any, fmt: WireFormat = "msgpack") -> tuple[bytes, zenoh.Encoding]:
    """Encode ``obj`` and return it with the matching Zenoh encoding."""
    if fmt == "json":
        return JSON_ENCODER.encode(obj), JSON
    return MSGPACK_ENCODER.encode(obj), MSGPACK


def _payload_bytes(payload: zenoh.ZBytes | None) -> bytes:
    return b"" if payload is None else payload.to_bytes()


class LogThrottle:
    """Log at most once per ``interval_s``, telling how many messages were suppressed meanwhile.

    Streams run at hundreds of Hz; a bad publisher must not flood the log.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 1.0) -> None:
        self._logger = logger
        self._interval_ns = int(interval_s * 1e9)
        self._last_ns: int | None = None
        self._suppressed = 0
        self._lock = threading.Lock()

    def __call__(self, level: int, msg: str, *args: object) -> None:
        now = time.monotonic_ns()
        with self._lock:
            if self._last_ns is not None and now - self._last_ns < self._interval_ns:
                self._suppressed += 1
                return
            suppressed, self._suppressed, self._last_ns = self._suppressed, 0, now
        if suppressed:
            msg += f" (+{suppressed} similar suppressed)"
        self._logger.log(level, msg, *args)


# =========================================================================== RPC (queryables)


RpcHandler = Callable[[Req, zenoh.Query], Any]


MAX_ERROR_MESSAGE = 400  # characters: room for any real reason, never a whole echoed input


def error_reply(exc: Exception) -> ErrorReply:
    """The one mapping of an error to the wire: a :class:`ZeeError` is sent as its ``reply_code`` and
    ``message``, an undecodable or invalid request as ``bad_request``, anything else as ``internal``
    (naming its type: the service's log has the traceback). Messages are cut to :data:`MAX_ERROR_MESSAGE`."""
    if isinstance(exc, ZeeError):
        code, message = exc.reply_code, exc.message
    elif isinstance(exc, msgspec.DecodeError | msgspec.ValidationError):
        code, message = ErrorCode.BAD_REQUEST, str(exc)
    else:
        code, message = ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}"
    if len(message) > MAX_ERROR_MESSAGE:
        message = message[:MAX_ERROR_MESSAGE] + " … (cut)"
    return ErrorReply(code=code, message=message)


def _reply_error(query: zenoh.Query, exc: Exception, fmt: WireFormat) -> None:
    payload, encoding = encode_payload(error_reply(exc), fmt)
    try:
        query.reply_err(payload, encoding=encoding)
    except Exception:
        # The querier may have gone away; nothing else can be done, and Zenoh must not see it.
        log.exception("could not send error reply on %s", query.key_expr)


def rpc_handler(
    request_type: type[Req], *, reply_key: str | None = None
) -> Callable[[RpcHandler[Req]], Callable[[zenoh.Query], None]]:
    """Decorator turning ``handler(request, query) -> reply`` into a safe Zenoh queryable callback.

    The request is decoded as msgpack or JSON (by the query's encoding, else by sniffing; an empty
    payload is read as ``{}``, so requests whose fields all have defaults need no payload). The
    reply goes back in the request's format. A decode or validation failure replies
    ``bad_request``; a :class:`ZeeError` raised by the handler (e.g. :class:`RpcError`) replies its
    ``reply_code`` (see :func:`error_reply`); any other exception is logged and replies ``internal``.
    Nothing ever propagates into Zenoh.

    ``reply_key`` is the key replies are sent on; give the queryable's own key when it is served
    under a wildcard query (the query's key expression may itself contain wildcards).
    """

    def decorate(handler: RpcHandler[Req]) -> Callable[[zenoh.Query], None]:
        name = getattr(handler, "__qualname__", repr(handler))

        @functools.wraps(handler)
        def callback(query: zenoh.Query) -> None:
            fmt: WireFormat = "msgpack"
            try:
                data = _payload_bytes(query.payload)
                fmt = wire_format(query.encoding, data)
                try:
                    # No payload means "all defaults"; missing required fields still fail below.
                    request = (
                        json_decoder(request_type).decode(b"{}")
                        if not data
                        else decode_payload(data, request_type, fmt)
                    )
                except (msgspec.DecodeError, msgspec.ValidationError) as e:
                    _reply_error(query, e, fmt)
                    return
                try:
                    reply = handler(request, query)
                except ZeeError as e:  # refused on purpose: the reply says why, the log need not
                    if e.reply_code == ErrorCode.INTERNAL:
                        log.warning("rpc handler %s on %s: %s", name, query.key_expr, e)
                    _reply_error(query, e, fmt)
                    return
                payload, encoding = encode_payload(reply, fmt)
                query.reply(reply_key or query.key_expr, payload, encoding=encoding)
            except Exception as e:
                log.exception("rpc handler %s failed on %s", name, query.key_expr)
                _reply_error(query, e, fmt)

        return callback

    return decorate


def declare_rpc(
    session: zenoh.Session, key: str, request_type: type[Req], handler: RpcHandler[Req]
) -> zenoh.Queryable[None]:
    """Declare a queryable on ``key`` served by ``handler`` (see :func:`rpc_handler`)."""
    return session.declare_queryable(key, rpc_handler(request_type, reply_key=key)(handler), complete=True)


def call(
    session: zenoh.Session,
    key: str,
    request: Any,
    reply_type: type[T],
    timeout: float = 2.0,
    *,
    fmt: WireFormat = "msgpack",
) -> T:
    """Query ``key`` with ``request`` and return the first reply decoded as ``reply_type``.

    ``request`` None sends no payload. Raises :class:`RpcError` with the server's code for an
    error reply, ``unavailable`` if nothing serves the key, ``timeout`` if nothing answered in
    time, and ``bad_reply`` if the reply does not decode as ``reply_type``.
    """
    payload, encoding = encode_payload(request, fmt)
    # The encoding is sent even without a payload: it tells the server which format to answer in.
    kwargs: dict[str, Any] = {"encoding": encoding}
    if request is not None:
        kwargs["payload"] = payload
    start = time.monotonic()
    for reply in session.get(key, timeout=timeout, **kwargs):
        if reply.ok is not None:
            data = reply.ok.payload.to_bytes()
            try:
                return decode_payload(data, reply_type, reply.ok.encoding)
            except (msgspec.DecodeError, msgspec.ValidationError) as e:
                raise RpcError(ErrorCode.BAD_REPLY, f"reply on {key}: {e}") from None
        err = reply.err
        assert err is not None
        data = err.payload.to_bytes()
        try:
            er = decode_payload(data, ErrorReply, err.encoding)
        except (msgspec.DecodeError, msgspec.ValidationError):
            text = data.decode("utf-8", "replace")
            if "timeout" in text.lower() or time.monotonic() - start >= 0.9 * timeout:
                # Zenoh itself ends a query that nobody finished in time with a local error (its text
                # and replier id vary: one CI run saw neither "Timeout" nor a None replier id).
                raise RpcError(ErrorCode.TIMEOUT, f"no reply on {key} within {timeout:g} s") from None
            raise RpcError(ErrorCode.INTERNAL, f"non-zee error reply on {key}: {text}") from None
        raise RpcError(er.code, er.message)
    # Zenoh ends the reply stream at once when no queryable matches; an empty stream that took
    # the whole timeout means the queryable finished without replying.
    if time.monotonic() - start >= 0.9 * timeout:
        raise RpcError(ErrorCode.TIMEOUT, f"no reply on {key} within {timeout:g} s")
    raise RpcError(ErrorCode.UNAVAILABLE, f"nothing serves {key}")


def decoded_replies(session: zenoh.Session, key: str, msg_type: type[T], timeout: float, *,
                    on_garbage: Callable[[zenoh.Sample, str], None] | None = None,
                    encoding: zenoh.Encoding | None = None) -> Iterator[tuple[T, zenoh.Sample, str | None]]:
    """Each reply to a get on ``key`` that decodes as ``msg_type``: the message, its sample and the id of the
    session that replied (None if Zenoh does not say). Error replies are skipped; so are replies that do not
    decode, told to ``on_garbage`` (sample, why). ``encoding`` asks the queryables for that format."""
    options: dict[str, Any] = {} if encoding is None else {"encoding": encoding}
    for reply in session.get(key, timeout=timeout, **options):
        sample = reply.ok
        if sample is None:
            continue
        try:
            message = decode_payload(sample.payload.to_bytes(), msg_type, sample.encoding)
        except (msgspec.DecodeError, msgspec.ValidationError) as e:
            if on_garbage is not None:
                on_garbage(sample, str(e))
            continue
        yield message, sample, None if reply.replier_id is None else str(reply.replier_id.zid)


# =========================================================================== streams


class MsgPublisher:
    """A publisher of msgspec messages (msgpack). DROP congestion control: never blocks the caller.

    ``express`` sends every message on its own, at once: right for one message per tick, as a HAL's
    state. Without it, messages to one peer are batched; a burst of them (a commander's tick for all
    the hands one HAL process serves) then ends with ``put(msg, flush=True)``, which sends the batch
    now. Zenoh 1.10 holds an unflushed batch up to 1 ms when its sender thread finds the batch busy.
    """

    def __init__(self, session: zenoh.Session, key: str, *, express: bool = False) -> None:
        self.key = key
        declare = functools.partial(session.declare_publisher, key, encoding=MSGPACK,
                                    congestion_control=zenoh.CongestionControl.DROP)
        self._pub = declare(express=express)
        # An express message takes the batch queued before it along. A declared publisher keeps its
        # route; a session.put would look the key up again on every call.
        self._flush = self._pub if express else declare(express=True)
        # Every sample names this session, so receivers can bind the stream to it (zee.provenance).
        self._source = zenoh.SourceInfo(self._pub.id, 0)

    def put(self, msg: Any, *, flush: bool = False) -> None:
        (self._flush if flush else self._pub).put(MSGPACK_ENCODER.encode(msg), source_info=self._source)

    def close(self) -> None:
        self._pub.undeclare()
        if self._flush is not self._pub:
            self._flush.undeclare()


class KeyCache:
    """Declares every concrete key a wildcard subscriber receives, the first time it arrives.

    Zenoh 1.10 matches the key of each incoming sample against every subscription and queryable
    of the session unless the key is declared on the receiving side, where its routes are then
    cached: for a stream of small samples that matching is most of the receive cost (measured:
    7.0 µs a sample undeclared, 1.6 µs declared, 64 streams at 500 Hz). At most ``limit`` keys
    are declared, so a flood of made-up keys cannot grow it without bound. Safe from any thread.
    """

    def __init__(self, session: zenoh.Session, limit: int = 10_000) -> None:
        self._session = session
        self._limit = limit
        self._declared: dict[str, zenoh.KeyExpr] = {}
        self._lock = threading.Lock()  # taken only to add a key: the lookup of a known one is lock-free

    def see(self, key: str) -> None:
        if key in self._declared:
            return
        with self._lock:
            if key in self._declared or len(self._declared) >= self._limit:
                return
            try:
                self._declared[key] = self._session.declare_keyexpr(key)
            except zenoh.ZError:  # closing session, or not a concrete key: nothing to cache
                self._declared[key] = zenoh.KeyExpr(key)

    def declared(self) -> list[str]:
        """The keys declared so far, in the order they came."""
        return list(self._declared)

    def close(self) -> None:
        with self._lock:
            for key in self._declared.values():
                with contextlib.suppress(zenoh.ZError):
                    self._session.undeclare(key)
            self._declared.clear()


class TypedSubscriber(Generic[T]):
    """Subscribe to ``key`` and hand each decoded, valid message to ``callback(msg, sample)``.

    With a callback, it runs on a Zenoh thread for every sample: keep it short. Without one, samples
    wait in a ring of ``capacity`` (the oldest are dropped, never the network thread blocked) until
    :meth:`drain` hands them over on the caller's thread: a control loop reads its inputs when it is
    ready, in one go, instead of being interrupted by every sample.

    Payloads that do not decode (msgpack or JSON) are counted in :attr:`garbage` and logged at most
    once a second (or given to ``on_garbage(sample, why)``, which then reports them); exceptions of the
    callback are counted in :attr:`errors` and logged. Neither ever reaches Zenoh.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        msg_type: type[T],
        callback: Callable[[T, zenoh.Sample], None] | None = None,
        *,
        capacity: int = 4096,
        on_garbage: Callable[[zenoh.Sample, str], None] | None = None,
    ) -> None:
        self.key = key
        self._on_garbage = on_garbage  # reports garbage (sample, why) in place of the throttled warning
        self.received = 0
        self.garbage = 0
        self.errors = 0
        self.last_error: str | None = None
        self._type = msg_type
        self._msgpack = msgpack_decoder(msg_type)
        self._lock = threading.Lock()
        self._warn = LogThrottle(log)
        self._keys = KeyCache(session) if "*" in key or "$" in key else None  # exact keys are declared already
        if callback is None:
            self._sub: zenoh.Subscriber[Any] = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        else:
            self._sub = session.declare_subscriber(key, lambda sample: self._deliver(sample, callback))

    def drain(self, handle: Callable[[T, zenoh.Sample], None]) -> int:
        """Without a callback: give every sample waiting now to ``handle``; how many there were."""
        count = 0
        while (sample := self._sub.try_recv()) is not None:
            self._deliver(sample, handle)
            count += 1
        return count

    def drain_latest(self, handle: Callable[[T, zenoh.Sample], None]) -> int:
        """Like :meth:`drain`, but of the samples waiting on one key only the latest is decoded and handed over;
        how many were waiting. A control loop that fell behind reads each stream's newest message once, instead
        of decoding messages already superseded while more keep coming."""
        latest: dict[str, zenoh.Sample] = {}
        count = 0
        while (sample := self._sub.try_recv()) is not None:
            if sample.kind == zenoh.SampleKind.PUT:
                latest[str(sample.key_expr)] = sample
            count += 1
        for sample in latest.values():
            self._deliver(sample, handle)
        return count

    def _deliver(self, sample: zenoh.Sample, callback: Callable[[T, zenoh.Sample], None]) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        if self._keys is not None:
            self._keys.see(str(sample.key_expr))
        try:
            data = sample.payload.to_bytes()
            if data and (0x80 <= data[0] <= 0x8F or data[0] in (0xDE, 0xDF)):
                msg = self._msgpack.decode(data)  # a msgpack map, never JSON text: no need to read the encoding
            else:
                msg = decode_payload(data, self._type, sample.encoding)
        except (msgspec.DecodeError, msgspec.ValidationError) as e:
            with self._lock:
                self.garbage += 1
                self.last_error = str(e)
            if self._on_garbage is not None:
                self._on_garbage(sample, str(e))
            else:
                self._warn(logging.WARNING, "garbage on %s (%s): %s", sample.key_expr, self._type.__name__, e)
            return
        except Exception as e:  # decoding must never take a Zenoh thread down
            with self._lock:
                self.garbage += 1
                self.last_error = repr(e)
            return
        with self._lock:
            self.received += 1
        try:
            callback(msg, sample)
        except Exception:
            with self._lock:
                self.errors += 1
            log.exception("subscriber callback on %s failed", sample.key_expr)

    def close(self) -> None:
        self._sub.undeclare()
        if self._keys is not None:
            self._keys.close()


def declare_latched_publisher(session: zenoh.Session, key: str) -> zenoh.ext.AdvancedPublisher:
    """A publisher whose last sample late subscribers still get (catalogs, models, goal results).

    Pair it with :func:`declare_latched_subscriber`; needs timestamping (on in every zee config).
    Its samples, cached ones included, name this session as their source (zee.provenance): miss
    detection is what makes zenoh-ext stamp them.
    """
    return zenoh.ext.declare_advanced_publisher(
        session,
        key,
        encoding=MSGPACK,
        cache=zenoh.ext.CacheConfig(max_samples=1),
        publisher_detection=True,
        sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=None),
    )


def declare_latched_subscriber(
    session: zenoh.Session, key: str, callback: Callable[[zenoh.Sample], None]
) -> zenoh.ext.AdvancedSubscriber[None]:
    """Subscriber that also receives the cached last sample of latched publishers, late or early."""
    return zenoh.ext.declare_advanced_subscriber(
        session,
        key,
        callback,
        # No max_samples: it bounds the whole history query, not each publisher (a subscriber to
        # `zee/*/catalog` would get one hand's catalog only). Each publisher caches one sample anyway.
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
        subscriber_detection=True,
    )


def declare_latched_messages(
    session: zenoh.Session, space: KeySpace, suffix: str, msg_type: type[T],
    callback: Callable[[str, T, str | None], None],
) -> zenoh.ext.AdvancedSubscriber[None]:
    """Latched subscriber on every hand's ``suffix`` key (``model``, ``catalog``): ``callback(hand, message,
    source)`` with each message that decodes as ``msg_type`` and the id of the session that published it
    (None if unknown, see zee.provenance); anything else is logged and dropped."""

    def on_sample(sample: zenoh.Sample) -> None:
        parts = space.split(str(sample.key_expr))
        if parts is None or sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            message = decode_payload(sample.payload.to_bytes(), msg_type, sample.encoding)
        except (msgspec.DecodeError, msgspec.ValidationError) as e:
            log.warning("garbage on %s: %s", sample.key_expr, e)
            return
        try:
            callback(parts[0], message, source_of(sample))
        except Exception:  # never into Zenoh
            log.exception("callback on %s failed", sample.key_expr)

    return declare_latched_subscriber(session, space.all_hands(suffix), on_sample)


# =========================================================================== presence


def declare_alive(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token (e.g. ``keys.alive("hal")``); it vanishes when the process dies."""
    return session.liveliness().declare_token(key)


class PresenceWatcher:
    """Which hands have a given service alive (default: the HAL), from liveliness tokens.

    ``space`` defaults to :meth:`KeySpace.from_env`, like every zee service.
    Liveliness history means hands that were alive before the watcher started are reported too.
    ``on_change(hand, alive)`` runs on a Zenoh thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        space: KeySpace | None = None,
        service: str = "hal",
        on_change: Callable[[str, bool], None] | None = None,
    ) -> None:
        self.space = space or KeySpace.from_env()
        self.service = validate_chunk(service, "service name")
        self._on_change = on_change
        self._alive: set[str] = set()
        self._cond = threading.Condition()
        self._sub = session.liveliness().declare_subscriber(
            self.space.all_alive(self.service), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        parts = self.space.split(str(sample.key_expr))
        if parts is None:
            return
        hand = parts[0]
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            changed = (hand in self._alive) != alive
            (self._alive.add if alive else self._alive.discard)(hand)
            self._cond.notify_all()
        if changed and self._on_change is not None:
            try:
                self._on_change(hand, alive)
            except Exception:
                log.exception("presence callback failed")

    @property
    def hands(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._alive)

    def is_alive(self, hand: str) -> bool:
        with self._cond:
            return hand in self._alive

    def wait(self, hand: str, alive: bool = True, timeout: float = 2.0) -> bool:
        """Block until ``hand`` is (or is not) alive; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: (hand in self._alive) == alive, timeout)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> PresenceWatcher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


# =========================================================================== shutdown

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopEvent(threading.Event):
    """An Event that remembers which signal set it (None if set by code)."""

    signum: int | None = None


@contextmanager
def stop_on_signals(
    stop: threading.Event | None = None, signals: Sequence[signal.Signals] = _STOP_SIGNALS
) -> Iterator[threading.Event]:
    """Set ``stop`` (a new :class:`StopEvent` if None) on SIGINT/SIGTERM while inside the block.

    A second signal restores the previous handler and re-raises, so a stuck shutdown can still be
    forced with another Ctrl-C. Outside the main thread signals cannot be caught; the event is
    then only set by the caller.
    """
    event = stop if stop is not None else StopEvent()
    if threading.current_thread() is not threading.main_thread():
        yield event
        return
    previous = {s: signal.getsignal(s) for s in signals}

    def handler(signum: int, _frame: FrameType | None) -> None:
        if event.is_set():
            for s, h in previous.items():
                signal.signal(s, h)
            signal.raise_signal(signum)
            return
        log.info("received %s, stopping", signal.Signals(signum).name)
        if isinstance(event, StopEvent):
            event.signum = signum
        event.set()

    for s in signals:
        signal.signal(s, handler)
    try:
        yield event
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def run_until_signal(
    stop: threading.Event | None = None, signals: Sequence[signal.Signals] = _STOP_SIGNALS
) -> int | None:
    """Block until SIGINT/SIGTERM (returns its number) or until ``stop`` is set (returns None).

    A signal that arrives before this call is lost unless the caller already holds
    :func:`stop_on_signals` and passes its event here.
    """
    event = stop if stop is not None else StopEvent()
    with stop_on_signals(event, signals):
        # A bounded wait keeps the main thread responsive to signals on every platform.
        while not event.wait(0.2):
            pass
    return event.signum if isinstance(event, StopEvent) else None
