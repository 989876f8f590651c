"""zee.bus on real Zenoh sessions: loopback, peer mode, multicast off, free ports."""

from __future__ import annotations

import json
import logging
import os
import selectors
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path

import msgspec
import pytest
import zenoh
from conftest import eventually

from schemas.messages import (
    CancelRequest,
    ErrorCode,
    ErrorReply,
    GoalAccepted,
    GraspGoal,
    HandState,
    JointSetpoint,
    encode,
)
from zee import bus

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[1]




# --------------------------------------------------------------------------- configs


def _get(conf: zenoh.Config, key: str) -> object:
    return json.loads(conf.get_json(key))


def test_peer_config_is_loopback_gossip_short_lease() -> None:
    conf = bus.session_config(bus.peer_config([bus.loopback(7000)], [bus.loopback(7001)]), env={})
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7000"]
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7001"]
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "scouting/gossip/enabled") is True
    assert _get(conf, "timestamping/enabled") is True
    assert _get(conf, "transport/link/tx/lease") == bus.DEFAULT_LEASE_MS


def test_default_is_embedded_joiner_and_client_needs_a_router() -> None:
    conf = bus.session_config(env={})
    assert _get(conf, "connect/endpoints") == [bus.loopback(bus.DEFAULT_PORT)]
    assert _get(conf, "listen/endpoints") == [bus.loopback(0)]
    assert bus.client_config(["tcp/10.0.0.1:7447"])["mode"] == "client"
    with pytest.raises(ValueError):
        bus.client_config([])


def test_env_overrides_and_config_file(tmp_path: Path) -> None:
    env = {"ZEE_MODE": "client", "ZEE_CONNECT": "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447"}
    conf = bus.session_config(env=env)
    assert _get(conf, "mode") == "client"
    assert _get(conf, "connect/endpoints") == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]

    f = tmp_path / "zenoh.json5"
    f.write_text('{ mode: "peer", // JSON5 comments are fine\n listen: { endpoints: ["tcp/127.0.0.1:7999"] } }')
    conf = bus.session_config(env={"ZEE_ZENOH_CONFIG": str(f), "ZEE_LISTEN": "tcp/127.0.0.1:7998"})
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7998"]

    with pytest.raises(ValueError, match="ZEE_MODE"):
        bus.session_config(env={"ZEE_MODE": "server"})


@pytest.mark.process
def test_embedded_mesh_elects_a_seed_and_heals_when_it_exits(
    monkeypatch: pytest.MonkeyPatch, reusable_port: int, caplog: pytest.LogCaptureFixture,
) -> None:
    port = reusable_port  # closed by the seed and bound again by the next one
    for name in ("ZEE_ZENOH_CONFIG", "ZEE_MODE", "ZEE_CONNECT", "ZEE_LISTEN"):
        monkeypatch.delenv(name, raising=False)
    with ExitStack() as stack:
        first = ExitStack()
        with first:
            first.enter_context(bus.open_session(embedded_port=port))  # binds the port: the seed
            b = stack.enter_context(bus.open_session(embedded_port=port))  # joiners
            c = stack.enter_context(bus.open_session(embedded_port=port))
            # Gossip turns the star (b -> seed <- c) into a full mesh.
            # Margins for a loaded host (a whole suite under two CPU hogs once took over 3 s to re-route): the test
            # is about the mesh healing, not how fast.
            assert eventually(lambda: len(b.info.peers_zid()) == 2 and len(c.info.peers_zid()) == 2, timeout=10.0)
        # The seed is gone; b and c still talk over their direct link.
        got: list[bytes] = []
        sub = c.declare_subscriber("t/mesh", lambda smp: got.append(smp.payload.to_bytes()))
        try:
            assert eventually(lambda: (b.put("t/mesh", b"x"), bool(got))[1], timeout=10.0)
        finally:
            sub.undeclare()
        # The next process takes the free port and the joiners reconnect to it.
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="zee.bus"):
            new_seed = stack.enter_context(bus.open_session(embedded_port=port))
        assert f"this process is the seed on {bus.loopback(port)}" in caplog.text  # not a joiner of someone else
        # Joiners retry a lost endpoint with Zenoh's back-off (1 s doubling to 4 s): alone it takes ~0.7 s, but the
        # whole suite on 2 workers twice in ~20 runs (q3, and r2 of the tenth session) saw no link within 12 s; what
        # each session sees is in the message, to tell next time whether the joiners or the seed did not link.
        def links() -> dict[str, list[str]]:
            return {name: sorted(str(z)[:8] for z in s.info.peers_zid())
                    for name, s in (("new seed", new_seed), ("b", b), ("c", c))}

        assert eventually(lambda: len(new_seed.info.peers_zid()) == 2, timeout=30.0), links()


@pytest.mark.process
def test_joiners_of_one_seed_always_link_to_each_other(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two joiners that gossip introduced both connected at once, and one trio in ten (11 of 100 here) ended with
    neither link, so the joiners could not hear each other at all. 40 trios: without the one-sided connect rule
    (zee.bus.session) this fails but for a 1.5 % chance."""
    for name in ("ZEE_ZENOH_CONFIG", "ZEE_MODE", "ZEE_CONNECT", "ZEE_LISTEN"):
        monkeypatch.delenv(name, raising=False)
    stars = []
    for trio in range(40):
        port = bus.free_port()
        with (bus.open_session(embedded_port=port), bus.open_session(embedded_port=port) as b,
              bus.open_session(embedded_port=port) as c):
            if not eventually(lambda: len(b.info.peers_zid()) == 2 and len(c.info.peers_zid()) == 2, timeout=10):
                stars.append(trio)
    assert not stars, f"trios whose joiners never linked: {stars}"


@pytest.mark.process
def test_an_embedded_joiner_whose_seed_port_speaks_no_zenoh_says_it_is_alone(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
) -> None:
    for name in ("ZEE_ZENOH_CONFIG", "ZEE_MODE", "ZEE_CONNECT", "ZEE_LISTEN"):
        monkeypatch.delenv(name, raising=False)
    with socket.socket() as squatter, ExitStack() as stack, caplog.at_level(logging.INFO, logger="zee.bus"):
        squatter.bind((bus.LOCALHOST, 0))  # a program that is not zee holds the port
        squatter.listen()
        taken = squatter.getsockname()[1]
        seed_port = bus.free_port()
        stack.enter_context(bus.open_session(embedded_port=seed_port))  # a real mesh beside it
        stack.enter_context(bus.open_session(embedded_port=seed_port))
        with bus.open_session(embedded_port=taken):
            pass  # closed at once: a short command, which must not be said alone afterwards
        opened = time.monotonic()
        stack.enter_context(bus.open_session(embedded_port=taken))

        def alone() -> list[str]:
            return [r.getMessage() for r in caplog.records if "this process is alone" in r.getMessage()]

        assert eventually(lambda: bool(alone()), timeout=bus.JOIN_WAIT_S + 10), caplog.text
        time.sleep(max(opened + bus.JOIN_WAIT_S + 2 - time.monotonic(), 0))  # a word of the closed one came first
        # Only the joiner of the squatted port: the real seed's joiner was linked in time (it opened first).
        assert alone() == [f"embedded mesh: nothing on {bus.loopback(taken)} answered as a zee seed within "
                           f"{bus.JOIN_WAIT_S:g} s (a program that is not zee holds the port, or a mesh with other "
                           "credentials): this process is alone; choose another port with --port N"]


@pytest.mark.process
def test_clients_talk_through_a_python_router(port: int) -> None:
    key = "zee/h1/rpc/list"
    with (
        bus.open_session(bus.router_config([bus.loopback(port)])) as _router,
        bus.open_session(bus.client_config([bus.loopback(port)])) as server,
        bus.open_session(bus.client_config([bus.loopback(port)])) as client,
    ):
        qbl = bus.declare_rpc(server, key, CancelRequest, lambda req, _q: GoalAccepted(goal_id="via-router"))
        try:
            assert eventually(lambda: _answers(client, key))
            assert bus.call(client, key, CancelRequest(), GoalAccepted).goal_id == "via-router"
        finally:
            qbl.undeclare()


# --------------------------------------------------------------------------- keys


def test_keys_follow_the_design_key_space() -> None:
    k = bus.KeySpace().hand("robot7-left")
    assert k.model == "zee/robot7-left/model"
    assert k.catalog == "zee/robot7-left/catalog"
    assert k.state == "zee/robot7-left/state"
    assert k.setpoint == "zee/robot7-left/setpoint"
    assert k.goal_feedback("g1") == "zee/robot7-left/goal/g1/feedback"
    assert k.goal_result("g1") == "zee/robot7-left/goal/g1/result"
    assert [k.rpc(n) for n in bus.RPC_NAMES] == [
        f"zee/robot7-left/rpc/{n}" for n in ("grasp", "cancel", "define", "undefine", "list", "describe")
    ]
    assert k.alive("hal") == "zee/robot7-left/alive/hal"
    space = bus.KeySpace(prefix="/site3/cell1/")
    assert space.hand("h").state == "site3/cell1/zee/h/state"
    assert space.all_hands("alive/hal") == "site3/cell1/zee/*/alive/hal"
    assert space.split("site3/cell1/zee/h/alive/hal") == ("h", "alive/hal")
    assert space.split("zee/h/alive/hal") is None
    assert bus.KeySpace.from_env({"ZEE_PREFIX": "lab"}).hand("h").model == "lab/zee/h/model"
    with pytest.raises(ValueError):
        k.rpc("reboot")


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "h$1", "h#1", "h?x", "left hand", "x" * 129])
def test_bad_hand_ids_raise_a_typed_error(bad: str) -> None:
    with pytest.raises(bus.InvalidHandId):
        bus.validate_hand_id(bad)
    with pytest.raises(bus.InvalidHandId):
        bus.KeySpace().hand(bad)
    with pytest.raises(bus.InvalidKeyChunk):
        bus.KeySpace().hand("ok").goal_result(bad)


def test_wire_format_by_encoding_then_sniffing() -> None:
    assert bus.wire_format(bus.JSON, b"\x81") == "json"  # the declared encoding wins
    assert bus.wire_format("application/msgpack", b"{}") == "msgpack"
    assert bus.wire_format(None, b'  {"a": 1}') == "json"
    assert bus.wire_format(zenoh.Encoding.ZENOH_BYTES, encode(CancelRequest())) == "msgpack"
    goal = GraspGoal(action="pinch", elements=["f1", "f2"], closure=40.0)
    assert bus.decode_payload(msgspec.json.encode(goal), GraspGoal) == goal
    assert bus.decode_payload(encode(goal), GraspGoal) == goal


# --------------------------------------------------------------------------- rpc


def _serve_grasp(goal: GraspGoal, _query: zenoh.Query) -> GoalAccepted:
    if goal.action == "wave":
        raise bus.RpcError(ErrorCode.UNKNOWN_ACTION, "no action named 'wave'")
    if goal.action == "crash":
        raise ZeroDivisionError("handler bug")
    return GoalAccepted(goal_id=f"{goal.action}-{len(goal.elements)}")


@pytest.mark.process
def test_rpc_roundtrip_and_typed_errors(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    key = bus.KeySpace().hand("h1").rpc("grasp")
    qbl = bus.declare_rpc(a, key, GraspGoal, _serve_grasp)
    try:
        goal = GraspGoal(action="pinch", elements=["f1", "f2"], closure=50.0)
        assert eventually(lambda: _answers(b, key))
        assert bus.call(b, key, goal, GoalAccepted) == GoalAccepted(goal_id="pinch-2")
        assert bus.call(b, key, goal, GoalAccepted, fmt="json") == GoalAccepted(goal_id="pinch-2")

        with pytest.raises(bus.RpcError) as e:
            bus.call(b, key, GraspGoal(action="wave", closure=1.0), GoalAccepted)
        assert (e.value.code, e.value.message) == (ErrorCode.UNKNOWN_ACTION, "no action named 'wave'")

        with pytest.raises(bus.RpcError) as e:
            bus.call(b, key, GraspGoal(action="crash", closure=1.0), GoalAccepted)
        assert e.value.code == ErrorCode.INTERNAL and "ZeroDivisionError" in e.value.message
        # ... and the queryable still serves after the handler crashed.
        assert bus.call(b, key, goal, GoalAccepted).goal_id == "pinch-2"

        # The reply does not fit the expected type.
        with pytest.raises(bus.RpcError) as e:
            bus.call(b, key, goal, HandState)
        assert e.value.code == ErrorCode.BAD_REPLY
    finally:
        qbl.undeclare()


def _answers(session: zenoh.Session, key: str) -> bool:
    try:
        bus.call(session, key, GraspGoal(action="probe", closure=0.0), GoalAccepted, timeout=0.5)
    except bus.RpcError as e:
        return e.code != ErrorCode.UNAVAILABLE
    return True


def _raw_error(session: zenoh.Session, key: str, payload: bytes | None, encoding: zenoh.Encoding | None) -> ErrorReply:
    replies = list(session.get(key, payload=payload, encoding=encoding, timeout=2.0))
    assert len(replies) == 1 and replies[0].err is not None, replies
    err = replies[0].err
    return bus.decode_payload(err.payload.to_bytes(), ErrorReply, err.encoding)


@pytest.mark.process
@pytest.mark.parametrize(
    ("payload", "encoding", "fragment"),
    [
        (b"\xc1\xff\x00garbage", None, "malformed"),  # 0xc1 is never valid msgpack
        (b'{"action": "pinch", "closure": "fifty"}', bus.JSON, "$.closure"),  # wrong type
        (b'{"action": "pinch", "closure": 150}', bus.JSON, "<= 100"),  # out of bounds
        (b'{"action": "pinch", "closure": 5, "aperture": 0.01}', None, "exactly one"),  # sniffed as JSON
        (b'{"action": "pinch", "closure": 5, "speed": 2}', bus.JSON, "unknown field"),
        (b'{"action": "pinch", ', bus.JSON, "truncated"),
        (encode({"action": 3, "closure": 5}), bus.MSGPACK, "$.action"),
        (None, None, "action"),  # no payload: missing required field
    ],
)
def test_garbage_and_wrong_typed_requests_get_bad_request(
    pair: tuple[zenoh.Session, zenoh.Session], payload: bytes | None, encoding: zenoh.Encoding | None, fragment: str
) -> None:
    a, b = pair
    key = bus.KeySpace().hand("h1").rpc("grasp")
    qbl = bus.declare_rpc(a, key, GraspGoal, _serve_grasp)
    try:
        assert eventually(lambda: _answers(b, key))
        err = _raw_error(b, key, payload, encoding)
        assert err.code == ErrorCode.BAD_REQUEST
        assert fragment in err.message
    finally:
        qbl.undeclare()


@pytest.mark.process
def test_json_requests_get_json_replies_and_empty_payload_means_defaults(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = pair
    key = bus.KeySpace().hand("h1").rpc("cancel")
    seen: list[CancelRequest] = []

    def cancel(req: CancelRequest, _q: zenoh.Query) -> GoalAccepted:
        seen.append(req)
        return GoalAccepted(goal_id=req.goal_id or "current")

    qbl = bus.declare_rpc(a, key, CancelRequest, cancel)
    try:
        assert eventually(lambda: bool(list(b.get(key, timeout=0.5))))
        (reply,) = list(b.get(key, payload=b'{"goal_id": "g7"}', encoding=bus.JSON, timeout=2.0))
        assert reply.ok is not None and "json" in str(reply.ok.encoding)
        assert json.loads(reply.ok.payload.to_bytes()) == {"goal_id": "g7"}
        assert bus.call(b, key, None, GoalAccepted) == GoalAccepted(goal_id="current")
        assert seen[-1] == CancelRequest(goal_id=None)
    finally:
        qbl.undeclare()


@pytest.mark.process
def test_call_raises_unavailable_and_timeout(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    t0 = time.monotonic()
    with pytest.raises(bus.RpcError) as e:
        bus.call(b, "zee/nobody/rpc/list", None, GoalAccepted, timeout=2.0)
    assert e.value.code == ErrorCode.UNAVAILABLE
    assert time.monotonic() - t0 < 1.0  # no queryable: Zenoh answers at once

    release = threading.Event()

    def slow(_req: CancelRequest, _q: zenoh.Query) -> GoalAccepted:
        release.wait(1.0)
        return GoalAccepted(goal_id="late")

    key = "zee/slow/rpc/cancel"
    qbl = bus.declare_rpc(a, key, CancelRequest, slow)
    try:
        time.sleep(0.2)  # let the declaration reach b
        with pytest.raises(bus.RpcError) as e:
            bus.call(b, key, CancelRequest(), GoalAccepted, timeout=0.3)
        assert e.value.code == ErrorCode.TIMEOUT
    finally:
        release.set()
        qbl.undeclare()


# --------------------------------------------------------------------------- streams


@pytest.mark.process
def test_typed_subscriber_counts_garbage_and_keeps_going(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    key = "zee/h1/state"
    got: list[HandState] = []
    sub = bus.TypedSubscriber(b, key, HandState, lambda m, _s: got.append(m))
    pub = bus.MsgPublisher(a, key)
    try:
        state = HandState(hand="h1", seq=0, stamp_ns=1, names=["j"], position=[0.5])
        assert eventually(lambda: (pub.put(state), bool(got))[1])
        time.sleep(0.05)  # let probes still in flight land before the real test
        a.put(key, b"\xc1garbage")
        a.put(key, b'{"hand": "h1", "seq": "one"}', encoding=bus.JSON)
        a.put(key, encode({"hand": "h1", "seq": 2, "stamp_ns": 3, "names": ["j"], "position": []}))  # lengths
        a.put(key, msgspec.json.encode(HandState(hand="h1", seq=4, stamp_ns=5, names=["j"], position=[0.7])))
        assert eventually(lambda: bool(got) and got[-1].seq == 4 and sub.garbage == 3)
        assert got[-1].position == [0.7]
        assert sub.received == len(got) and all(m.seq == 0 for m in got[:-1])
    finally:
        pub.close()
        sub.close()


@pytest.mark.process
def test_drained_subscriber_hands_samples_over_on_the_callers_thread(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = pair
    sub = bus.TypedSubscriber(b, "zee/*/state", HandState, capacity=8)  # no callback: a ring to drain
    pub = bus.MsgPublisher(a, "zee/h1/state")
    got: list[tuple[int, int]] = []
    try:
        assert eventually(lambda: (pub.put(HandState("h1", 0, 1, ["j"], [0.0]), flush=True),
                                   sub.drain(lambda m, _s: got.append((m.seq, threading.get_ident()))))[1] > 0)
        got.clear()
        time.sleep(0.05)
        sub.drain(lambda m, _s: None)  # probes still in flight
        for seq in range(1, 21):  # more than the ring holds: the oldest go, the newest stay
            pub.put(HandState("h1", seq, 1, ["j"], [0.0]), flush=seq == 20)
        a.put("zee/h2/state", b"\xc1garbage")
        time.sleep(0.3)  # all of it has landed in the ring long before
        sub.drain(lambda m, _s: got.append((m.seq, threading.get_ident())))
        assert [seq for seq, _ in got] == list(range(14, 21))  # 7 states and the garbage fill the ring of 8
        assert {thread for _, thread in got} == {threading.get_ident()}
        assert sub.garbage == 1
    finally:
        pub.close()
        sub.close()


@pytest.mark.process
def test_draining_the_latest_decodes_only_the_newest_sample_of_each_key(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = pair
    sub = bus.TypedSubscriber(b, "zee/*/state", HandState, capacity=64)
    pubs = [bus.MsgPublisher(a, f"zee/h{k}/state") for k in range(3)]
    got: list[tuple[str, int]] = []
    # A second subscriber of the same session gets each sample in the same dispatch as `sub`'s queue: once it
    # has counted a sample, that sample is waiting in `sub`, however slowly a loaded host delivers it.
    arrived: list[tuple[str, int, float]] = []
    decode = bus.msgpack_decoder(HandState).decode
    counter = b.declare_subscriber(
        "zee/*/state", lambda s: arrived.append(((m := decode(s.payload.to_bytes())).hand, m.seq, m.position[0])))
    try:
        probes = 0

        def probe() -> bool:
            nonlocal probes
            probes += 1
            pubs[0].put(HandState("h0", 0, 1, ["j"], [float(probes)]), flush=True)
            return sub.drain(lambda m, _s: None) > 0

        assert eventually(probe)
        # Probes sent before `a` learnt of the subscription went nowhere; the others arrive in order, so once the
        # last has been counted (it is in `sub` too) none is left in flight to be counted with the states below.
        assert eventually(lambda: ("h0", 0, float(probes)) in arrived, timeout=20), (probes, arrived)
        sub.drain(lambda m, _s: None)
        # A loop that fell behind: five states of each hand waiting. Each is sent once the one before has
        # arrived: a DROP publisher whose transmit queue is still full (a loaded host not running Zenoh's
        # thread) drops the sample, and that is not what this test is about.
        def has_arrived(hand: str, seq: int) -> Callable[[], bool]:
            return lambda: any(a[:2] == (hand, seq) for a in arrived)

        for seq in range(1, 6):
            for k, pub in enumerate(pubs):
                pub.put(HandState(f"h{k}", seq, 1, ["j"], [float(seq)]), flush=True)
                assert eventually(has_arrived(f"h{k}", seq), timeout=20), arrived
        decoded_before = sub.received
        assert sub.drain_latest(lambda m, _s: got.append((m.hand, m.seq))) == 15
        assert sorted(got) == [("h0", 5), ("h1", 5), ("h2", 5)]
        assert sub.received - decoded_before == 3  # the superseded twelve were never decoded
    finally:
        counter.undeclare()
        for pub in pubs:
            pub.close()
        sub.close()


@pytest.mark.process
def test_key_cache_declares_each_key_once_up_to_its_limit(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    _, b = pair
    keys = bus.KeyCache(b, limit=2)
    for key in ("zee/h1/state", "zee/h2/state", "zee/h1/state", "zee/h3/state"):
        keys.see(key)
    assert keys.declared() == ["zee/h1/state", "zee/h2/state"]
    keys.close()
    assert keys.declared() == []


@pytest.mark.process
def test_flush_sends_what_was_batched_in_order(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    got: list[int] = []
    sub = bus.TypedSubscriber(b, "zee/*/setpoint", JointSetpoint, lambda m, _s: got.append(m.seq))
    pubs = [bus.MsgPublisher(a, f"zee/h{k}/setpoint") for k in range(4)]
    try:
        assert eventually(lambda: (pubs[0].put(JointSetpoint("h0", 0, 1, ["j"], [0.0]), flush=True), got)[1])
        time.sleep(0.05)
        got.clear()
        for seq in range(1, 41):  # one burst over four keys, flushed by its last message
            pubs[seq % 4].put(JointSetpoint(f"h{seq % 4}", seq, 1, ["j"], [0.0]), flush=seq == 40)
        assert eventually(lambda: len(got) == 40)
        assert got == list(range(1, 41))
    finally:
        for pub in pubs:
            pub.close()
        sub.close()


@pytest.mark.process
def test_latched_publisher_reaches_late_subscriber(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    key = "zee/h1/catalog"
    apub = bus.declare_latched_publisher(a, key)
    got: list[bytes] = []
    try:
        apub.put(b"v1")
        apub.put(b"v2")
        time.sleep(0.1)
        asub = bus.declare_latched_subscriber(b, key, lambda s: got.append(s.payload.to_bytes()))
        try:
            assert eventually(lambda: got == [b"v2"])
        finally:
            asub.undeclare()
    finally:
        apub.undeclare()


@pytest.mark.process
def test_presence_sees_tokens_declared_before_and_after(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    space = bus.KeySpace()
    early = bus.declare_alive(a, space.hand("early").alive("hal"))
    changes: list[tuple[str, bool]] = []
    with bus.PresenceWatcher(b, space, on_change=lambda h, up: changes.append((h, up))) as watch:
        assert watch.wait("early", timeout=2.0)
        late = bus.declare_alive(a, space.hand("late").alive("hal"))
        other = bus.declare_alive(a, space.hand("late").alive("commander"))  # not a HAL
        assert watch.wait("late", timeout=2.0)
        assert watch.hands == {"early", "late"}
        late.undeclare()
        assert watch.wait("late", alive=False, timeout=2.0)
        assert watch.hands == {"early"}
        other.undeclare()
    early.undeclare()
    assert ("late", True) in changes and ("late", False) in changes


# --------------------------------------------------------------------------- a second OS process

CHILD = textwrap.dedent(
    """
    import sys
    from schemas.messages import GoalAccepted, GraspGoal
    from zee import bus

    port, hand = int(sys.argv[1]), sys.argv[2]
    # Catch signals before saying READY, so that a signal sent right after it is not lost.
    with bus.stop_on_signals() as stop, bus.open_session(bus.peer_config(connect=[bus.loopback(port)])) as s:
        keys = bus.KeySpace().hand(hand)
        # Serve first, then announce presence: whoever sees the token can call at once.
        grasp = bus.declare_rpc(s, keys.rpc("grasp"), GraspGoal, lambda g, q: GoalAccepted(goal_id="from-child"))
        token = bus.declare_alive(s, keys.alive("hal"))
        print("READY", flush=True)
        signum = bus.run_until_signal(stop)
    print("STOPPED", signum, flush=True)
    """
)


def _spawn(port: int, hand: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for name in ("ZEE_ZENOH_CONFIG", "ZEE_MODE", "ZEE_CONNECT", "ZEE_LISTEN", "ZEE_PREFIX"):
        env.pop(name, None)
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, str(port), hand], stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT
    )


def _read_line(proc: subprocess.Popen[str], timeout: float) -> str:
    assert proc.stdout is not None
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout):
            raise TimeoutError("child printed nothing")
    return proc.stdout.readline().strip()


@pytest.fixture
def listener(port: int) -> Iterator[zenoh.Session]:
    with bus.open_session(bus.peer_config([bus.loopback(port)])) as s:
        yield s


@pytest.mark.process
def test_second_process_rpc_and_presence_lost_on_sigkill(listener: zenoh.Session, port: int) -> None:
    with bus.PresenceWatcher(listener, bus.KeySpace()) as watch:
        child = _spawn(port, "kid")
        try:
            assert _read_line(child, 15.0) == "READY"
            assert watch.wait("kid", timeout=5.0)
            reply = bus.call(listener, "zee/kid/rpc/grasp", GraspGoal(action="x", closure=1.0), GoalAccepted)
            assert reply.goal_id == "from-child"
            t0 = time.monotonic()
            child.send_signal(signal.SIGKILL)
            assert watch.wait("kid", alive=False, timeout=2.0)
            lost_after = time.monotonic() - t0
        finally:
            child.kill()
            child.wait(5)
    print(f"presence lost {lost_after * 1e3:.1f} ms after SIGKILL")
    assert lost_after < 1.0


@pytest.mark.process
def test_hung_process_is_noticed_within_the_shortened_lease(listener: zenoh.Session, port: int) -> None:
    with bus.PresenceWatcher(listener, bus.KeySpace()) as watch:
        child = _spawn(port, "frozen")
        try:
            assert _read_line(child, 15.0) == "READY"
            assert watch.wait("frozen", timeout=5.0)
            t0 = time.monotonic()
            child.send_signal(signal.SIGSTOP)  # alive but silent: only the lease can tell
            assert watch.wait("frozen", alive=False, timeout=3.0)
            lost_after = time.monotonic() - t0
        finally:
            child.kill()
            child.wait(5)
    print(f"presence lost {lost_after * 1e3:.0f} ms after SIGSTOP (lease {bus.DEFAULT_LEASE_MS} ms)")
    assert 0.2 < lost_after < 2.0


@pytest.mark.process
def test_sigterm_stops_cleanly_and_withdraws_presence(listener: zenoh.Session, port: int) -> None:
    with bus.PresenceWatcher(listener, bus.KeySpace()) as watch:
        child = _spawn(port, "polite")
        try:
            assert _read_line(child, 15.0) == "READY"
            assert watch.wait("polite", timeout=5.0)
            child.send_signal(signal.SIGTERM)
            # The process exits by itself (an open session would hang it) and says why it stopped.
            assert child.wait(5.0) == 0
            assert _read_line(child, 1.0) == f"STOPPED {int(signal.SIGTERM)}"
            assert watch.wait("polite", alive=False, timeout=2.0)
        finally:
            child.kill()
            child.wait(5)


@pytest.mark.process
def test_decoded_replies_give_the_messages_that_decode_with_their_replier(
    pair: tuple[zenoh.Session, zenoh.Session],
) -> None:
    a, b = pair
    state = HandState("h", 7, 1, ["j"], [0.5])

    def answer(query: zenoh.Query) -> None:
        query.reply("zee/h/garbage", b"\xc1 not msgpack", encoding=bus.MSGPACK)
        query.reply_err(b"refused")
        query.reply("zee/h/state", bus.encode_payload(state)[0], encoding=bus.MSGPACK)

    queryable = a.declare_queryable("zee/h/*", answer)  # one key per reply: Zenoh keeps one reply per key
    garbage: list[tuple[str, str]] = []
    try:
        assert eventually(lambda: list(b.get("zee/h/*", timeout=1.0)) != [])
        got = list(bus.decoded_replies(b, "zee/h/*", HandState, 2.0,
                                       on_garbage=lambda sample, why: garbage.append((str(sample.key_expr), why))))
    finally:
        queryable.undeclare()
    assert [(message, str(sample.key_expr), replier) for message, sample, replier in got] == [
        (state, "zee/h/state", str(a.info.zid()))]
    assert [key for key, _why in garbage] == ["zee/h/garbage"]
