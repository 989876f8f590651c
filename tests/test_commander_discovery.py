"""The commander takes a hand up, and lets its goals in, even when news of the hand comes late or not at all.

A latched sample is put once; put while the route from the extractor to the commander's session is still
being built (clients of a router at load 20: about one stack start in six), it never arrives and the hand was
never ready. The commander then asks the extractor's `model` and `catalog` queryables. Likewise a HAL's
states let its goals in before its liveliness token reaches the commander."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from types import SimpleNamespace

import pytest
import zenoh
from conftest import eventually, extraction, load_hand

from schemas.messages import GoalStatus, GraspGoal, HandState
from services.commander.service import CommanderService, HandSlot, group_by_link
from services.hal_dummy.service import DummyHal
from zee import bus
from zee.client import HandClient
from zee.errors import ErrorCode
from zee.hal import HalRunner

pytestmark = pytest.mark.process

HAND = "five_finger"


@contextmanager
def description_served(port: int) -> Iterator[zenoh.Session]:
    """A stand-in extractor of HAND on the mesh at ``port``: its latched model and catalog publishers,
    announced but never put to, and the ``model`` and ``catalog`` queryables that answer."""
    info = load_hand(f"bundled:{HAND}").info(HAND)
    catalog = extraction(f"bundled:{HAND}").catalog
    keys = bus.KeySpace().hand(HAND)
    payloads = {keys.model: bus.encode_payload(info), keys.catalog: bus.encode_payload(catalog)}

    def serve(query: zenoh.Query) -> None:
        payload, encoding = payloads[str(query.key_expr)]
        query.reply(query.key_expr, payload, encoding=encoding)

    with bus.open_session(bus.peer_config(connect=[bus.loopback(port)])) as extractor:
        publishers = [bus.declare_latched_publisher(extractor, key) for key in payloads]
        queryables = [extractor.declare_queryable(key, serve, complete=True) for key in payloads]
        try:
            yield extractor
        finally:
            for publisher in publishers:
                publisher.undeclare()
            for queryable in queryables:
                queryable.undeclare()


def test_a_description_whose_latched_samples_never_came_is_asked_from_the_extractor() -> None:
    port = bus.free_port()
    with (bus.open_session(bus.peer_config([bus.loopback(port)])) as session,
          description_served(port) as extractor):
        commander = CommanderService(session, bus.KeySpace())
        try:
            assert eventually(lambda: (s := commander.slots.get(HAND)) is not None and s.controller is not None,
                              timeout=20)
            slot = commander.slots[HAND]
            assert (slot.info, slot.catalog) == (load_hand(f"bundled:{HAND}").info(HAND),
                                                 extraction(f"bundled:{HAND}").catalog)
            assert slot.extractor == str(extractor.info.zid())  # bound to the session that answered
        finally:
            commander.close()


def test_a_goal_sent_before_the_commander_has_news_of_the_hal_waits_for_its_states(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A client may hear of a (re)started HAL before the commander does. CI once saw a goal sent on the HAL's
    token refused with no_hal, the commander's news of that token a few milliseconds behind the client's.
    Here the HAL's token never comes at all: its states alone must let the goal in."""
    declare_alive = bus.declare_alive

    def hal_token_lost_on_its_way(session: zenoh.Session, key: str) -> object:
        return SimpleNamespace(undeclare=lambda: None) if key.endswith("/alive/hal") else declare_alive(session, key)

    monkeypatch.setattr(bus, "declare_alive", hal_token_lost_on_its_way)
    port = bus.free_port()
    with (bus.open_session(bus.peer_config([bus.loopback(port)])) as session, description_served(port)):
        commander = CommanderService(session, bus.KeySpace())
        try:
            assert eventually(lambda: (s := commander.slots.get(HAND)) is not None and s.controller is not None,
                              timeout=20)
            client = HandClient(session, HAND)
            hal = HalRunner(DummyHal(HAND, load_hand(f"bundled:{HAND}")),
                            config=bus.peer_config(connect=[bus.loopback(port)]))
            with hal:
                result = client.grasp(GraspGoal("trig", ["index"], closure=30.0), timeout=20)
                assert result is not None and result.status == GoalStatus.SUCCEEDED
            slot = commander.slots[HAND]
            assert eventually(lambda: slot.stale(time.monotonic()), timeout=5)
            with pytest.raises(bus.RpcError) as refused:  # its states stopped too: refused
                client.send(GraspGoal("trig", ["index"], closure=0.0))
            assert refused.value.code == ErrorCode.NO_HAL
            client.close()
        finally:
            commander.close()


def test_a_goal_sent_while_the_hals_session_is_asked_waits_for_the_answer() -> None:
    """States from a session the commander does not know yet count once hal/info named it (or did not answer:
    1.2 s of tries). Under two CPU hogs CI sent a goal to a HAL without hal/info (test_stall's ghost) whose
    token reached the client 0.8 s before the commander, and the old 2 s wait ended before the answer. Here
    neither token nor hal/info ever comes: the goal must wait for the tries to end, not be refused at once."""
    port = bus.free_port()
    keys = bus.KeySpace().hand(HAND)
    with (bus.open_session(bus.peer_config([bus.loopback(port)])) as session, description_served(port),
          bus.open_session(bus.peer_config(connect=[bus.loopback(port)])) as ghost):
        commander = CommanderService(session, bus.KeySpace())
        stop = threading.Event()
        names = load_hand(f"bundled:{HAND}").actuated
        publisher = bus.MsgPublisher(ghost, keys.state)

        def play() -> None:
            for seq in itertools.count():
                if stop.wait(0.005):
                    return
                publisher.put(HandState(HAND, seq, time.time_ns(), names, [0.0] * len(names)))

        player = threading.Thread(target=play, daemon=True)
        try:
            assert eventually(lambda: (s := commander.slots.get(HAND)) is not None and s.controller is not None,
                              timeout=20)
            player.start()
            with HandClient(session, HAND) as client:
                client.send(GraspGoal("trig", ["index"], closure=10.0))  # raises no_hal if refused
        finally:
            stop.set()
            player.join()
            publisher.close()
            commander.close()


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
