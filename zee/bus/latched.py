"""Latched messages: the last sample of a publisher reaches subscribers that come late (catalogs,
models, goal results)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TypeVar

import msgspec
import zenoh
import zenoh.ext

from zee.keys import KeySpace
from zee.provenance import source_of

from .codec import MSGPACK, decode_payload

log = logging.getLogger("zee.bus")

T = TypeVar("T")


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
