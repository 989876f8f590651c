"""The commander takes a hand up even when its extractor's latched model and catalog never reach it.

A latched sample is put once; put while the route from the extractor to the commander's session is still
being built (clients of a router at load 20: about one stack start in six), it never arrives and the hand was
never ready. The commander then asks the extractor's `model` and `catalog` queryables."""

from __future__ import annotations

import pytest
import zenoh
from conftest import eventually, extraction, load_hand

from services.commander.service import CommanderService, HandSlot, group_by_link
from zee import bus

pytestmark = pytest.mark.process

HAND = "five_finger"


def test_a_description_whose_latched_samples_never_came_is_asked_from_the_extractor() -> None:
    info = load_hand(f"bundled:{HAND}").info(HAND)
    catalog = extraction(f"bundled:{HAND}").catalog
    keys = bus.KeySpace().hand(HAND)
    payloads = {keys.model: bus.encode_payload(info), keys.catalog: bus.encode_payload(catalog)}

    def serve(query: zenoh.Query) -> None:
        payload, encoding = payloads[str(query.key_expr)]
        query.reply(query.key_expr, payload, encoding=encoding)

    port = bus.free_port()
    with (bus.open_session(bus.peer_config([bus.loopback(port)])) as session,
          bus.open_session(bus.peer_config(connect=[bus.loopback(port)])) as extractor):
        # The extractor's side minus its puts: the publishers announce themselves, nothing is ever sent.
        declared = [bus.declare_latched_publisher(extractor, key) for key in payloads]
        declared += [extractor.declare_queryable(key, serve, complete=True) for key in payloads]
        commander = CommanderService(session, bus.KeySpace())
        try:
            assert eventually(lambda: (s := commander.slots.get(HAND)) is not None and s.controller is not None,
                              timeout=20)
            slot = commander.slots[HAND]
            assert (slot.info, slot.catalog) == (info, catalog)
            assert slot.extractor == str(extractor.info.zid())  # bound to the session that answered
        finally:
            commander.close()
            for item in declared:
                item.undeclare()


class LearntWhileRead(HandSlot):
    """A slot whose HAL's session (hal/info, answered on another thread) is learnt right after its link is
    first read: what the control loop met in CI, a KeyError that killed it."""

    def __getattribute__(self, name: str) -> object:
        value = super().__getattribute__(name)
        if name == "link" and value == "":
            object.__setattr__(self, "link", "hal-session")
        return value


def test_hands_are_grouped_by_the_link_they_had_when_read_once() -> None:
    slots = [LearntWhileRead("a"), HandSlot("b", link="s1"), LearntWhileRead("c"), HandSlot("d", link="s1")]
    groups = group_by_link(slots)
    assert list(groups) == ["a", "s1", "c"]
    assert [s.hand for group in groups.values() for s in group] == ["a", "b", "d", "c"]


def test_a_control_loop_that_fails_halts_the_commander_with_the_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(_self: CommanderService) -> list[HandSlot]:
        raise KeyError("hal-session")

    monkeypatch.setattr(CommanderService, "_tick_order", broken)
    with bus.open_session(bus.peer_config([bus.loopback(bus.free_port())])) as session:
        commander = CommanderService(session, bus.KeySpace())
        try:
            assert commander.halt.wait(10), "the commander went on without its control loop"
            assert commander.failure == "control loop failed (KeyError: 'hal-session')"
        finally:
            commander.close()
