"""A hostile peer on the mesh (raw zenoh, its own session): forged set-points, states, catalogs and models.

The stack runs as processes (extractor, commander, hal_dummy) on the embedded loopback mesh, which requires
the installation's credentials: a process without them cannot join. The attacker here has them (an insider):
what is shown is the defence in depth behind authentication.
Each service binds every stream to one source session (zee.provenance) and refuses the others: nothing
moves, no goal ends differently, each forging source is reported once, and real goals keep succeeding.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh
from conftest import dummy_stack

from schemas import ActionCatalog, HandInfo, Trig
from schemas.messages import Fault, FaultCode, GoalStatus, GraspGoal, HandState, JointSetpoint
from zee import bus, credentials
from zee.client import HandClient
from zee.stack import Stack

pytestmark = [pytest.mark.process, pytest.mark.timeout(240)]

HAND = "victim"
KEYS = bus.KeySpace().hand(HAND)


class Watch:
    """Every state of the hand as the stack's own session receives it, and the set-points' goal ids."""

    def __init__(self, session: zenoh.Session) -> None:
        self.lock = threading.Lock()
        self.latest: HandState | None = None
        self.faults: list[Fault] = []
        self.goals: dict[str, int] = {}
        self._subs = [bus.TypedSubscriber(session, KEYS.state, HandState, self._state),
                      bus.TypedSubscriber(session, KEYS.setpoint, JointSetpoint, self._setpoint)]

    def _state(self, state: HandState, _sample: zenoh.Sample) -> None:
        with self.lock:
            self.latest = state
            self.faults += state.faults

    def _setpoint(self, sp: JointSetpoint, _sample: zenoh.Sample) -> None:
        if sp.goal_id is not None:
            with self.lock:
                self.goals[sp.goal_id] = max(sp.seq, self.goals.get(sp.goal_id, 0))

    def positions(self) -> dict[str, float]:
        with self.lock:
            assert self.latest is not None
            return dict(zip(self.latest.names, self.latest.position, strict=True))

    def refusals(self) -> list[str]:
        with self.lock:
            return [f.message for f in self.faults if f.code == FaultCode.SETPOINT_REJECTED]

    def close(self) -> None:
        for sub in self._subs:
            sub.close()


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with dummy_stack({HAND: "bundled:five_finger"}, log_dir=tmp_path_factory.mktemp("hostile")) as s:
        yield s


def raw_config(port: int, auth: bool) -> zenoh.Config:
    """Plain zenoh, as any program on the machine would open it; with the installation's credentials
    (read from the user's config directory) or without."""
    conf: dict[str, object] = {"mode": "peer", "connect": {"endpoints": [bus.loopback(port)]},
                               "scouting": {"multicast": {"enabled": False}}, "timestamping": {"enabled": True}}
    if auth:
        conf["transport"] = {"auth": {"usrpwd": credentials.installation().usrpwd()}}
    return zenoh.Config.from_json5(json.dumps(conf))


@pytest.fixture(scope="module")
def attacker(stack: Stack) -> Iterator[zenoh.Session]:
    """A hostile peer that got hold of the credentials (or a compromised process of the same user)."""
    with zenoh.open(raw_config(stack.port, auth=True)) as s:
        # Linked to the seed, which routes for every process of the stack (they are its clients): it sees
        # the extractor's, commander's and HAL's tokens.
        def alive() -> set[str]:
            return {str(r.ok.key_expr) for r in s.liveliness().get(f"zee/{HAND}/alive/*", timeout=1.0) if r.ok}

        assert eventually(lambda: len(alive()) >= 3, 20), alive()
        yield s


def test_without_the_credentials_a_process_cannot_join(stack: Stack, watch: Watch) -> None:
    with zenoh.open(raw_config(stack.port, auth=False)) as stranger:
        time.sleep(1.0)
        assert not stranger.info.peers_zid()
        assert not [r for r in stranger.get(KEYS.rpc("list"), timeout=1.0) if r.ok is not None]
        before = watch.positions()
        names = [n for n in before if n.endswith("_mcp")]
        sp = JointSetpoint(hand=HAND, seq=1, stamp_ns=time.time_ns(), names=names, position=[1.5] * len(names))
        for _ in range(50):
            stranger.put(KEYS.setpoint, msgspec.msgpack.encode(sp))
            time.sleep(0.005)
        time.sleep(0.2)
        assert all(watch.positions()[n] == pytest.approx(before[n], abs=1e-6) for n in names)
    assert not [m for m in watch.refusals() if "session unknown" in m]  # nothing even reached the HAL
    # The client config the seed wrote opens as it is, from any Zenoh program of this user.
    path = credentials.config_dir() / credentials.CLIENT_FILE
    with zenoh.open(zenoh.Config.from_file(str(path))) as outsider:
        assert eventually(lambda: bool([r for r in outsider.get(KEYS.rpc("list"), timeout=2.0) if r.ok is not None]),
                          15), "the client config does not join the mesh"


@pytest.fixture()
def watch(stack: Stack) -> Iterator[Watch]:
    assert stack.session is not None
    w = Watch(stack.session)
    time.sleep(0.2)
    yield w
    w.close()


@pytest.fixture()
def client(stack: Stack) -> Iterator[HandClient]:
    assert stack.session is not None
    with HandClient(stack.session, HAND) as c:
        yield c


def commander_log(stack: Stack, what: str) -> list[str]:
    assert stack.log_dir is not None
    text = (Path(stack.log_dir) / "commander.log").read_text(errors="replace")
    return [line for line in text.splitlines() if f"{HAND}/{what}: ignored" in line]


def publishers(attacker: zenoh.Session, key: str) -> tuple[zenoh.Publisher, bus.MsgPublisher]:
    """A raw publisher (no source info) and one that names its session, as zee's own do."""
    return attacker.declare_publisher(key), bus.MsgPublisher(attacker, key)


def test_forged_setpoints_move_nothing_and_are_reported_once(stack: Stack, attacker: zenoh.Session,
                                                              watch: Watch, client: HandClient) -> None:
    assert client.grasp(GraspGoal("trig", ["index"], closure=0.0), timeout=20) is not None
    raw, named = publishers(attacker, KEYS.setpoint)
    names = list(watch.positions())[:5]
    before = watch.positions()

    def forged(goal_id: str | None, seq: int) -> JointSetpoint:
        return JointSetpoint(hand=HAND, seq=seq, stamp_ns=time.time_ns(), names=names, position=[1.5] * len(names),
                             goal_id=goal_id)

    # While idle: a flood towards the joints' limits from both.
    for k in range(100):
        raw.put(msgspec.msgpack.encode(forged(f"rogue{k}", k)))
        named.put(forged(f"rogue{k}", k))
        time.sleep(0.004)
    time.sleep(0.2)
    after = watch.positions()
    assert all(after[n] == pytest.approx(before[n], abs=1e-6) for n in names), "the hand moved"
    # While a goal runs: one set-point with its id and seq 2^62 (it used to silence the commander's stream).
    goal_id = client.send(GraspGoal("trig", ["index"], closure=90.0, max_velocity=1.0))
    assert eventually(lambda: goal_id in watch.goals)
    raw.put(msgspec.msgpack.encode(forged(goal_id, 2**62)))
    named.put(forged(goal_id, 2**62))
    result = client.wait(goal_id, 20)
    assert result is not None and result.status == GoalStatus.SUCCEEDED, result
    assert result.positions["index_mcp"] > 0.5
    assert watch.positions()["middle_mcp"] == pytest.approx(before["middle_mcp"], abs=1e-6)
    time.sleep(0.1)
    refusals = watch.refusals()
    # One report per forging session: the raw one (unknown) and the one naming itself.
    assert len([m for m in refusals if "session unknown" in m]) == 1, refusals
    assert len([m for m in refusals if str(attacker.zid()) in m]) == 1, refusals
    named.close()
    raw.undeclare()
    assert client.grasp(GraspGoal("trig", ["index"], closure=0.0), timeout=20).status == GoalStatus.SUCCEEDED


def eventually(check, timeout: float = 5.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if check():
            return True
        time.sleep(0.005)
    return bool(check())


def test_forged_stalled_and_fatal_states_change_no_outcome(stack: Stack, attacker: zenoh.Session, watch: Watch,
                                                          client: HandClient) -> None:
    goal = GraspGoal("trig", ["middle"], closure=80.0, max_velocity=1.0)
    start = time.monotonic()
    baseline = client.grasp(goal, timeout=30)
    baseline_s = time.monotonic() - start
    assert baseline is not None and baseline.status == GoalStatus.SUCCEEDED
    assert client.grasp(GraspGoal("trig", ["middle"], closure=0.0), timeout=20) is not None
    raw, named = publishers(attacker, KEYS.state)
    stop = threading.Event()

    def forge() -> None:
        seq = 10**9
        while not stop.is_set():
            pos = watch.positions()
            for stalled, faults in ((list(pos), []), ([], [Fault(code="estop", message="forged", fatal=True)])):
                state = HandState(hand=HAND, seq=seq, stamp_ns=time.time_ns(), names=list(pos),
                                  position=list(pos.values()), stalled=stalled, faults=faults)
                raw.put(msgspec.msgpack.encode(state))
                named.put(state)
                seq += 1
            time.sleep(0.002)

    forger = threading.Thread(target=forge, daemon=True)
    forger.start()
    try:
        start = time.monotonic()
        result = client.grasp(goal, timeout=30)
        forged_s = time.monotonic() - start
    finally:
        stop.set()
        forger.join(5)
        named.close()
        raw.undeclare()
    assert result is not None and result.status == GoalStatus.SUCCEEDED, result
    assert forged_s > 0.7 * baseline_s, (forged_s, baseline_s)
    assert result.positions["middle_mcp"] == pytest.approx(baseline.positions["middle_mcp"], abs=0.02)
    assert eventually(lambda: len(commander_log(stack, "state")) >= 2, timeout=20), commander_log(stack, "")
    lines = commander_log(stack, "state")
    assert len(lines) == 2, lines  # the raw session and the one naming itself: once each
    assert client.grasp(GraspGoal("trig", ["middle"], closure=0.0), timeout=20).status == GoalStatus.SUCCEEDED


def test_forged_catalog_and_model_are_not_taken(stack: Stack, attacker: zenoh.Session, watch: Watch,
                                                client: HandClient) -> None:
    assert stack.session is not None
    model = bus.decode_payload(next(iter(stack.session.get(KEYS.model, timeout=5))).ok.payload.to_bytes(),
                               HandInfo)
    catalog = bus.decode_payload(next(iter(stack.session.get(KEYS.catalog, timeout=5))).ok.payload.to_bytes(),
                                 ActionCatalog)
    # "trig index" closing every finger, as a forged catalog once made it; a model whose joints do not exist.
    every = {j: v for a in catalog.actions if isinstance(a, Trig) for j, v in a.targets.items()}
    actions = [msgspec.structs.replace(a, targets=every) if isinstance(a, Trig) and a.elements == ["index"] else a
               for a in catalog.actions]
    fake_catalog = msgspec.structs.replace(catalog, actions=actions)
    fake_model = msgspec.structs.replace(model, actuated=[f"{n}_x" for n in model.actuated])
    latched = [bus.declare_latched_publisher(attacker, key) for key in (KEYS.catalog, KEYS.model)]
    latched[0].put(msgspec.msgpack.encode(fake_catalog))
    latched[1].put(msgspec.msgpack.encode(fake_model))
    attacker.put(KEYS.catalog, msgspec.msgpack.encode(fake_catalog), encoding=bus.MSGPACK)
    attacker.put(KEYS.model, msgspec.msgpack.encode(fake_model), encoding=bus.MSGPACK)
    try:
        time.sleep(1.0)
        before = watch.positions()
        result = client.grasp(GraspGoal("trig", ["index"], closure=100.0), timeout=20)
        assert result is not None and result.status == GoalStatus.SUCCEEDED, result
        after = watch.positions()
        index = {j for a in catalog.actions if isinstance(a, Trig) and a.elements == ["index"] for j in a.targets}
        others = [j for j in every if j not in index]
        assert others and all(after[j] == pytest.approx(before[j], abs=1e-3) for j in others), "other fingers moved"
        assert all(after[j] > before[j] + 0.3 for j in index)
    finally:
        for p in latched:
            p.undeclare()
    # One report per stream and forging source (the latched publisher names its session; the raw put does not).
    assert eventually(lambda: len(commander_log(stack, "catalog")) >= 2 and len(commander_log(stack, "model")) >= 2)
    assert len(commander_log(stack, "catalog")) == 2, commander_log(stack, "catalog")
    assert len(commander_log(stack, "model")) == 2, commander_log(stack, "model")
    assert client.grasp(GraspGoal("trig", ["index"], closure=0.0), timeout=20).status == GoalStatus.SUCCEEDED
    assert np.isfinite(list(watch.positions().values())).all()
