"""Many fake hands from one process, for presence tests at fleet scale: ``python -m tests.fakehands PREFIX N``.

Each hand ``<PREFIX>-<i>`` gets what a HAL shows of itself (the ``alive/hal`` token and a ``hal/info``
queryable naming this session) and, with ``--described``, what an extractor shows (latched model and
catalog, the five_finger hand's under the hand's id, and ``alive/extractor``). It joins the embedded mesh
from the environment (``ZEE_CONNECT`` ...), prints ``READY`` once everything is declared and runs until
SIGTERM or ``--seconds``.
"""

from __future__ import annotations

import argparse
import time

import msgspec
import zenoh

from schemas.messages import HalInfo
from zee import bus
from zee.hal import hal_info_key


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("prefix")
    parser.add_argument("count", type=int)
    parser.add_argument("--described", action="store_true", help="also publish model + catalog per hand")
    parser.add_argument("--seconds", type=float, default=300.0)
    args = parser.parse_args(argv)
    hands = [f"{args.prefix}-{i}" for i in range(args.count)]
    space = bus.KeySpace()
    with bus.open_session() as session:
        zid = str(session.zid())
        declared: list[object] = []

        def info_handler(hand: str):  # type: ignore[no-untyped-def]
            key = hal_info_key(space.hand(hand))
            payload = msgspec.msgpack.encode(HalInfo(hand=hand, kind="fake", rate_hz=50.0, joints=["j"], session=zid))

            def reply(query: zenoh.Query) -> None:
                query.reply(key, payload, encoding=bus.MSGPACK)

            return reply

        for hand in hands:
            keys = space.hand(hand)
            declared.append(session.declare_queryable(hal_info_key(keys), info_handler(hand), complete=True))
            declared.append(bus.declare_alive(session, keys.alive("hal")))
        if args.described:
            from zee.extraction.extract import extract
            from zee.hands import bundled
            from zee.model.hand import HandModel

            model = HandModel(*bundled()["five_finger"])
            catalog = extract(model, "x").catalog
            for hand in hands:
                keys = space.hand(hand)
                for key, message in ((keys.model, model.info(hand)), (keys.catalog,
                                                                      msgspec.structs.replace(catalog, hand=hand))):
                    publisher = bus.declare_latched_publisher(session, key)
                    publisher.put(bus.encode_payload(message)[0])
                    declared.append(publisher)
                declared.append(bus.declare_alive(session, keys.alive("extractor")))
        print("READY", flush=True)
        stop = bus.StopEvent()
        deadline = time.monotonic() + args.seconds
        with bus.stop_on_signals(stop):
            while not stop.wait(0.2) and time.monotonic() < deadline:
                pass
        for item in declared:
            item.undeclare()  # type: ignore[attr-defined]
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
