"""Request/reply over Zenoh queryables: serving a request type safely (:func:`rpc_handler`,
:func:`declare_rpc`), the one mapping of an error to an :class:`~schemas.messages.ErrorReply`
(:func:`error_reply`), and the client side (:func:`call`, :func:`decoded_replies`)."""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import msgspec
import zenoh

from schemas.messages import ErrorCode, ErrorReply, json_decoder
from zee.errors import RpcError, ZeeError

from .codec import WireFormat, decode_payload, encode_payload, payload_bytes, wire_format

log = logging.getLogger("zee.bus")

T = TypeVar("T")
Req = TypeVar("Req")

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
                data = payload_bytes(query.payload)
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
