"""The extractor service: serves each hand's model and catalog on Zenoh, latched, so late joiners get them.

For every hand it loads the URDF + SRDF, reads `<hand>.catalog.yaml` from the catalog directory when it was
extracted from the same files (same SHA-256), else extracts and writes it, then publishes HandInfo on
`zee/<hand>/model` and the ActionCatalog on `zee/<hand>/catalog` through cached publishers, and answers
`get` on the same keys (msgpack, or JSON when asked in JSON). `publish_catalog` republishes a changed one,
from the kept msgpack of its actions (a define costs the same with 3 or 3000 actions already defined).
"""

from __future__ import annotations

import argparse
import logging
import threading
from collections.abc import Callable
from pathlib import Path

import zenoh

from schemas import ActionCatalog, HandInfo
from schemas.catalog import DEFAULT_CONTACT_TOLERANCE
from schemas.custom import (
    Defined,
    Definition,
    DefinitionRequest,
    Described,
    DescribeRequest,
    Undefined,
    UndefineRequest,
)
from zee import bus
from zee.catalog.files import CatalogFileError, catalog_paths, read_catalog, write_catalog
from zee.catalog.source import HandSource
from zee.cliargs import add_service_arguments, endpoint_text, open_session_from_args
from zee.errors import ZeeError
from zee.extraction.custom import HandActions, definitions_path
from zee.extraction.extract import extract, require_actions
from zee.lifecycle import claim
from zee.model.hand import HandModel
from zee.model.handinput import HandOptions

log = logging.getLogger("zee.extractor")


def load_catalog(hand_id: str, hand: HandModel, catalog_dir: Path | None) -> ActionCatalog:
    """The hand's catalog from its file when it matches these URDF/SRDF files, else a fresh extraction."""
    if catalog_dir is not None:
        path = catalog_paths(catalog_dir, hand_id)[0]
        if path.is_file():
            try:
                catalog = read_catalog(path)
                current = (hand.urdf_sha256, hand.srdf_sha256, "kinematic", DEFAULT_CONTACT_TOLERANCE)
                if (catalog.urdf_sha256, catalog.srdf_sha256, catalog.rules, catalog.contact_tolerance) == current:
                    log.info("%s: catalog read from %s", hand_id, path)
                    return catalog
                log.info("%s: %s was extracted from other files or rules; extracting again", hand_id, path)
            except CatalogFileError as exc:
                log.warning("%s: ignoring unreadable catalog: %s", hand_id, exc)
    catalog = require_actions(hand, extract(hand, hand_id).catalog)
    if catalog_dir is not None:
        write_catalog(catalog, catalog_dir)
    return catalog


class ExtractorService:
    def __init__(
        self, session: zenoh.Session, sources: list[HandSource], catalog_dir: Path | None = None,
        space: bus.KeySpace | None = None, options: HandOptions | None = None,
    ) -> None:
        self.session = session
        self.space = space or bus.KeySpace()
        self.catalog_dir = catalog_dir
        self._lock = threading.Lock()
        self.models: dict[str, HandInfo] = {}
        self.catalogs: dict[str, ActionCatalog] = {}
        self._catalog_msgpack: dict[str, bytes] = {}  # what was last published: `get`s in msgpack get it too
        self.actions: dict[str, HandActions] = {}
        self.hands: dict[str, HandModel] = {}
        self._publishers: dict[str, zenoh.ext.AdvancedPublisher] = {}
        self._declared: list[zenoh.Queryable[None] | zenoh.LivelinessToken] = []
        for source in sources:
            hand_id, hand = source.load(options)
            self.hands[hand_id] = hand
            self.models[hand_id] = hand.info(hand_id)
            primitives = load_catalog(hand_id, hand, catalog_dir)
            path = definitions_path(catalog_dir, hand_id) if catalog_dir is not None else None
            self.actions[hand_id] = HandActions(self.models[hand_id], primitives, path)
            self._catalog_changed(hand_id)  # before anything can ask for it
            self._serve(hand_id)
            self.publish_catalog(hand_id)
            log.info("%s: serving %d actions (%s)", hand_id, len(self.catalogs[hand_id].actions), hand.choice.reason)

    def _serve(self, hand: str) -> None:
        keys = self.space.hand(hand)

        def model(fmt: bus.WireFormat) -> tuple[bytes, zenoh.Encoding]:
            return bus.encode_payload(self.models[hand], fmt)

        def catalog(fmt: bus.WireFormat) -> tuple[bytes, zenoh.Encoding]:  # no lock: a define never delays it
            if fmt == "msgpack":
                return self._catalog_msgpack[hand], bus.MSGPACK
            return bus.encode_payload(self.catalogs[hand], fmt)

        for key, get in ((keys.model, model), (keys.catalog, catalog)):
            self._publishers[key] = bus.declare_latched_publisher(self.session, key)
            self._declared.append(self.session.declare_queryable(key, self._getter(key, get), complete=True))
        self._declared.append(bus.declare_rpc(self.session, keys.rpc("define"), DefinitionRequest,
                                              lambda request, _query: self.define(hand, request.definition,
                                                                                  request.replace)))
        self._declared.append(bus.declare_rpc(self.session, keys.rpc("undefine"), UndefineRequest,
                                              lambda request, _query: self.undefine(hand, request.name)))
        self._declared.append(bus.declare_rpc(self.session, keys.rpc("describe"), DescribeRequest,
                                              lambda request, _query: self.describe(hand, request)))
        self._declared.append(bus.declare_alive(self.session, keys.alive("extractor")))
        self._publishers[keys.model].put(bus.encode_payload(self.models[hand])[0])

    @staticmethod
    def _getter(key: str, get: Callable[[bus.WireFormat], tuple[bytes, zenoh.Encoding]]
                ) -> Callable[[zenoh.Query], None]:
        def handler(query: zenoh.Query) -> None:
            try:
                fmt = bus.wire_format(query.encoding, b"" if query.payload is None else query.payload.to_bytes())
                payload, encoding = get(fmt)
                query.reply(key, payload, encoding=encoding)
            except Exception:  # never into Zenoh
                log.exception("serving %s failed", key)

        return handler

    def define(self, hand: str, definition: Definition, replace: bool = False) -> Defined:
        """rpc/define: validate, persist and publish one custom action."""
        with self._lock:
            action = self.actions[hand].define(definition, replace)
            self._catalog_changed(hand)
        self.publish_catalog(hand)
        log.info("%s: defined %s '%s'", hand, type(action).__struct_config__.tag, action.name)
        return Defined(hand, action, self.actions[hand].path is not None)

    def undefine(self, hand: str, name: str) -> Undefined:
        """rpc/undefine: remove one custom action, persist and publish the catalog without it."""
        with self._lock:
            self.actions[hand].undefine(name)
            self._catalog_changed(hand)
        self.publish_catalog(hand)
        log.info("%s: undefined '%s'", hand, name)
        return Undefined(hand, name, self.actions[hand].path is not None)

    def describe(self, hand: str, request: DescribeRequest) -> Described:
        return Described(hand, self.actions[hand].describe(request.name, request.elements))

    def _catalog_changed(self, hand: str) -> None:
        """Take the hand's catalog as its actions now stand (``_lock`` held, or nothing serving yet)."""
        self.catalogs[hand] = self.actions[hand].catalog()
        self._catalog_msgpack[hand] = self.actions[hand].catalog_msgpack()

    def publish_catalog(self, hand: str) -> None:
        """Publish the hand's current catalog to every subscriber."""
        with self._lock:
            self._publishers[self.space.hand(hand).catalog].put(self._catalog_msgpack[hand])

    def close(self) -> None:
        for item in self._declared:
            item.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()
        with self._lock:
            for actions in self.actions.values():
                actions.compact()  # a clean stop leaves each definition file whole, with no journal


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="zee-extractor", description="Serve the model and action catalog of hands on Zenoh (latched)."
    )
    parser.add_argument("hands", nargs="+", metavar="HAND",
                        help="a bundled hand name, or HAND=URDF[,SRDF] (without HAND= the id is the robot name)")
    parser.add_argument("--catalogs", type=Path, metavar="DIR",
                        help="read/write <hand>.catalog.yaml here, and the custom actions in <hand>.actions.yaml")
    HandOptions.add_arguments(parser)
    add_service_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s extractor %(levelname)s %(message)s")
    try:
        sources = [HandSource.parse(text) for text in args.hands]
        options = HandOptions.from_args(args)
        with open_session_from_args(args) as session:
            space = bus.KeySpace.from_env()
            with bus.stop_on_signals() as stop:  # a signal while waiting stops at once
                for source in sources:
                    claim(session, space, source.hand, "extractor", standby=args.standby,
                          where=endpoint_text(args), stop=stop)
                if stop.is_set():
                    return 0
            service = ExtractorService(session, sources, args.catalogs, space, options)
            try:
                bus.run_until_signal()
            finally:
                service.close()
    except ZeeError as exc:
        log.error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
