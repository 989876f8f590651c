"""Message streams: :class:`MsgPublisher` (never blocks) and :class:`TypedSubscriber` (garbage is
counted, never raised), with the :class:`KeyCache` that keeps wildcard subscriptions cheap."""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import msgspec
import zenoh

from schemas.messages import MSGPACK_ENCODER, msgpack_decoder

from .codec import MSGPACK, decode_payload
from .throttle import LogThrottle

log = logging.getLogger("zee.bus")

T = TypeVar("T")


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
    cached: for a stream of small samples that matching is most of the receive cost (figures:
    ``docs/bus.md``). At most ``limit`` keys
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
