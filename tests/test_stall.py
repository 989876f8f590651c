"""hal_dummy on any hand, stall outcomes, and goals that must end: real processes, raw Zenoh as the attacker.

The hand is the tests' own (tests/handtext.py): a mesh-plus-box fingertip, zero velocity/effort limits, a
continuous joint and a mimic follower with a narrower range than its leader's, in a two-jaw gripper.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest
from handtext import write_mixed_hand

from schemas.messages import ErrorReply, GoalResult, GoalStatus, GraspGoal, HandState, JointSetpoint
from services.commander.service import HAL_STALE_S
from services.hal_dummy.service import DummyHal
from services.hal_dummy.sim import DummyHand
from zee import bus, credentials
from zee.client import HandClient
from zee.extraction.extract import extract
from zee.model.hand import HandModel
from zee.stack import Stack

pytestmark = pytest.mark.timeout(300)

HELD = "mixed-obj"  # a box between the jaws
FROZEN = "mixed-frozen"  # jaw a never moves: a motor fault, no contact
GHOST = "ghost"  # no HAL process: the tests play it with raw Zenoh
OBJECT = "box,0.01,0.01,0.01,0,0,0.03"


def test_mixed_tips_zero_limits_and_continuous_joints_simulate(tmp_path: Path,
                                                               caplog: pytest.LogCaptureFixture) -> None:
    urdf, srdf = write_mixed_hand(tmp_path)
    with caplog.at_level(logging.WARNING, logger="zee.model"):
        hand = HandModel(urdf, srdf)
    (warning,) = [r for r in caplog.records if r.name == "zee.model"]  # one warning for the whole hand
    assert "a_joint" in warning.getMessage() and "b_joint" in warning.getMessage()
    assert all(hand.joint[n].velocity > 0 and hand.joint[n].effort > 0 for n in hand.actuated)
    assert hand.joint["b_spin"].type == "continuous"
    catalog = extract(hand).catalog
    DummyHal("mixed", hand)  # the HAL's own limit checks accept what the model made of the description
    sim = DummyHand(hand)
    closed = np.array([hand.joint[n].closed for n in hand.actuated])
    pad = [j.name for j in hand.joints].index("a_pad_joint")
    for _ in range(2000):  # both jaws close until the tips (mesh + box against a box) meet
        sim.step(closed, 0.002)
        _, position, _, _ = sim.joint_state()
        assert 0.0 <= position[pad] <= 0.005  # the follower stops at its own limit
        if sim.stalled:
            break
    assert "b_joint" in sim.stalled and set(sim.blocked_by) == {"finger"}
    assert sim.q[hand.index("b_joint")] > closed[hand.index("b_joint")]  # stopped on the other tip
    assert {a.name for a in catalog.actions} >= {"trig", "pinch_tight"}


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    directory = tmp_path_factory.mktemp("mixed")
    urdf, srdf = write_mixed_hand(directory)
    files = f"{urdf},{srdf}"
    with Stack(bus.free_port(), log_dir=directory / "logs") as s:
        s.extractor(*(f"{h}={files}" for h in (HELD, FROZEN, GHOST)))
        s.commander()
        s.hal_dummy(f"{HELD}={files}", obstacle=OBJECT, name="hal_held")
        s.add("hal_frozen", "services.hal_dummy.service", [f"{FROZEN}={files}", "--freeze", "a_joint"])
        s.wait_ready(HELD, 60)
        s.wait_ready(FROZEN, 60)
        yield s


def commander_log(stack: Stack) -> str:
    assert stack.log_dir is not None
    return (stack.log_dir / "commander.log").read_text()


@pytest.mark.process
def test_blocked_by_an_object_holds_it_and_opening_succeeds(stack: Stack) -> None:
    assert stack.session is not None
    with HandClient(stack.session, HELD) as client:
        result = client.grasp(GraspGoal("trig", ["a"], closure=100.0), timeout=30)
        assert result is not None and result.status == GoalStatus.HOLDING_OBJECT, result
        assert result.reason.startswith("holding an object") and "a_joint" in result.reason
        assert abs(result.efforts["a_joint"]) > 0.1
        opened = client.grasp(GraspGoal("trig", ["a"], closure=0.0), timeout=30)
        assert opened is not None and opened.status == GoalStatus.SUCCEEDED, opened


@pytest.mark.process
def test_a_joint_frozen_without_contact_is_stalled_naming_it(stack: Stack) -> None:
    assert stack.session is not None
    with HandClient(stack.session, FROZEN) as client:
        result = client.grasp(GraspGoal("trig", ["a"], closure=100.0), timeout=30)
        assert result is not None and result.status == GoalStatus.STALLED, result
        assert "a_joint" in result.reason and "without contact" in result.reason
        assert client.grasp(GraspGoal("trig", ["b"], closure=50.0), timeout=30).status == GoalStatus.SUCCEEDED


def nan_state(hand: str, names: list[str]) -> bytes:
    """A HandState as any peer can write it: msgpack with NaN positions."""
    return msgspec.msgpack.encode({"hand": hand, "seq": 1, "stamp_ns": time.time_ns(), "names": names,
                                   "position": [math.nan] * len(names)})


@pytest.mark.process
def test_nan_states_from_a_peer_change_nothing_and_are_reported_once(stack: Stack) -> None:
    assert stack.session is not None
    names = ["a_joint", "b_joint", "b_spin"]
    stop = threading.Event()
    sent = 0
    setpoints: list[JointSetpoint] = []

    def attack() -> None:
        nonlocal sent
        # An insider (a buggy HAL, or a process holding the installation's credentials): others cannot join.
        with bus.open_session(credentials.secure(bus.peer_config(connect=[bus.loopback(stack.port)]))) as attacker:
            key = bus.KeySpace().hand(HELD).state
            while not stop.is_set():
                attacker.put(key, nan_state(HELD, names))
                sent += 1
                time.sleep(0.002)

    sub = bus.TypedSubscriber(stack.session, bus.KeySpace().hand(HELD).setpoint, JointSetpoint,
                              lambda sp, _s: setpoints.append(sp))
    thread = threading.Thread(target=attack)
    thread.start()
    try:
        time.sleep(1.0)  # the hand idles under attack: its references stay finite and put
        idle = [sp.position for sp in setpoints[len(setpoints) // 2:]]
        assert idle and all(p == idle[0] for p in idle)
        with HandClient(stack.session, HELD) as client:  # a valid goal during the attack
            for closure in (30.0, 0.0):
                result = client.grasp(GraspGoal("trig", ["b"], closure=closure), timeout=30)
                assert result is not None and result.status == GoalStatus.SUCCEEDED, result
    finally:
        stop.set()
        thread.join()
        sub.close()
    assert sent > 500
    assert all(all(math.isfinite(x) for x in sp.position) for sp in setpoints)
    with HandClient(stack.session, HELD) as client:  # and after it
        assert client.grasp(GraspGoal("trig", ["b"], closure=10.0), timeout=30).status == GoalStatus.SUCCEEDED
    reports = [line for line in commander_log(stack).splitlines() if f"{HELD}: refusing states" in line]
    assert len(reports) == 1, reports


@pytest.mark.process
def test_states_stopping_while_the_token_lives_end_the_goal_as_hal_stale(stack: Stack) -> None:
    """A spoofed (or hung) HAL: its token stays, its states stop."""
    assert stack.session is not None
    keys = bus.KeySpace().hand(GHOST)
    names = ["a_joint", "b_joint", "b_spin"]
    token = stack.session.liveliness().declare_token(keys.alive("hal"))
    publisher = bus.MsgPublisher(stack.session, keys.state)
    stop = threading.Event()

    def play() -> None:
        seq = 0
        while not stop.is_set():
            publisher.put(HandState(GHOST, seq, time.time_ns(), names, [0.0, 0.0, 0.0]))
            seq += 1
            time.sleep(0.005)

    thread = threading.Thread(target=play)
    thread.start()
    try:
        stack.wait_ready(GHOST, 30)
        with HandClient(stack.session, GHOST) as client:
            goal = client.send(GraspGoal("trig", ["b"], closure=100.0, max_velocity=0.001))
            time.sleep(0.3)
            stop.set()
            thread.join()
            silent_at = time.monotonic()
            result = client.wait(goal, HAL_STALE_S + 5.0)
            took = time.monotonic() - silent_at
        assert result is not None and result.status == GoalStatus.ABORTED, result
        assert result.reason.startswith("hal stale"), result.reason
        assert HAL_STALE_S - 0.2 < took < HAL_STALE_S + 2.0, took
    finally:
        stop.set()
        thread.join()
        publisher.close()
        token.undeclare()


@pytest.mark.process
def test_a_commander_stalled_for_3_s_does_not_lose_its_hal(stack: Stack) -> None:
    assert stack.session is not None
    process = stack.services["commander"].process
    assert process is not None
    with HandClient(stack.session, HELD) as client:
        goal = client.send(GraspGoal("fing_flex", ["b"], closure=60.0, max_velocity=0.005))  # ~5.6 s of motion
        time.sleep(0.5)
        process.send_signal(signal.SIGSTOP)
        time.sleep(3.0)
        process.send_signal(signal.SIGCONT)
        result = client.wait(goal, 30)
        assert result is not None and result.status == GoalStatus.SUCCEEDED, result
        assert client.grasp(GraspGoal("fing_flex", ["b"], closure=0.0), timeout=30).status == GoalStatus.SUCCEEDED


@pytest.mark.process
def test_a_restarted_commander_ends_the_goals_of_the_crashed_one(stack: Stack) -> None:
    assert stack.session is not None
    with HandClient(stack.session, HELD) as client:
        goal = client.send(GraspGoal("trig", ["b"], closure=100.0, max_velocity=0.001))  # would take minutes
        time.sleep(0.3)
        stack.kill("commander")
        stack.commander()
        result = client.wait(goal, 30)
        assert result is not None and result.status == GoalStatus.ABORTED, (result, commander_log(stack)[-3000:])
        assert result.reason == "commander restarted"
        stack.wait_ready(HELD, 30)
        started = time.monotonic()
        replies = []
        while not replies and time.monotonic() - started < 10:
            replies = list(stack.session.get(bus.KeySpace().hand(HELD).goal_result(goal), timeout=1))
        assert len(replies) == 1 and replies[0].ok is not None, (time.monotonic() - started, replies)
        late = bus.decode_payload(replies[0].ok.payload.to_bytes(), GoalResult, replies[0].ok.encoding)
        assert (late.goal_id, late.status, late.reason) == (goal, GoalStatus.ABORTED, "commander restarted")
        again = client.grasp(GraspGoal("trig", ["b"], closure=20.0), timeout=30)
        assert again is not None and again.status == GoalStatus.SUCCEEDED, again


@pytest.mark.process
def test_a_failing_hand_is_isolated_and_its_goal_ends_with_the_reason(tmp_path: Path,
                                                                      caplog: pytest.LogCaptureFixture) -> None:
    """Defence in depth: whatever makes one hand's control step raise, the others keep their streams."""
    from services.commander.service import CommanderService
    from services.extractor.service import ExtractorService
    from zee.catalog.source import HandSource
    from zee.hal import HalRunner

    urdf, srdf = write_mixed_hand(tmp_path)
    port = bus.free_port()
    hands = ("good", "bad")
    with bus.open_session(bus.peer_config([bus.loopback(port)])) as session:
        extractor = ExtractorService(session, [HandSource(h, urdf, srdf) for h in hands])
        runners = [HalRunner(DummyHal(h, HandModel(urdf, srdf), rate_hz=100.0),
                             config=bus.peer_config([bus.loopback(0)], [bus.loopback(port)]),
                             space=bus.KeySpace()).start() for h in hands]
        commander = CommanderService(session, bus.KeySpace())
        try:
            with HandClient(session, "good") as good, HandClient(session, "bad") as bad:
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline and not all(
                        (s := commander.slots.get(h)) is not None and s.controller is not None
                        and s.controller.measured is not None for h in hands):
                    time.sleep(0.05)
                controller = commander.slots["bad"].controller
                assert controller is not None
                healthy = controller._begin_tick  # the first part of every tick, hand by hand

                def broken(now: float, judge: bool) -> object:
                    if controller.goal is not None:
                        raise ZeroDivisionError("injected")
                    return healthy(now, judge)

                controller._begin_tick = broken  # type: ignore[method-assign,assignment]
                with caplog.at_level(logging.INFO, logger="zee.commander"):
                    doomed = bad.send(GraspGoal("fing_flex", ["b"], closure=50.0))
                    kept = good.grasp(GraspGoal("fing_flex", ["b"], closure=50.0), timeout=30)
                    result = bad.wait(doomed, 10)
                assert kept is not None and kept.status == GoalStatus.SUCCEEDED, kept
                assert result is not None and result.status == GoalStatus.ABORTED, result
                assert result.reason == "internal error: ZeroDivisionError: injected"
                tracebacks = [r for r in caplog.records if r.exc_info and "control step failed" in r.getMessage()]
                assert len(tracebacks) == 1
                controller._begin_tick = healthy  # type: ignore[method-assign]
                again = bad.grasp(GraspGoal("fing_flex", ["b"], closure=0.0), timeout=30)
                assert again is not None and again.status == GoalStatus.SUCCEEDED, again
        finally:
            commander.close()
            for runner in runners:
                runner.stop()
            extractor.close()


def test_the_journal_hands_over_what_was_running(tmp_path: Path) -> None:
    from schemas.messages import JournalEntry
    from services.commander.journal import Journal, default_path

    path = tmp_path / "state" / "commander.json"
    first = Journal(path)
    assert first.take_over() == []
    entries = [JournalEntry("h1", "g1", 1), JournalEntry("h2", "g2", 2)]
    for entry in entries:
        first.add(entry)
    first.add(JournalEntry("h1", "g3", 3))
    first.remove("g3")
    first.close()  # what a crash leaves behind, once written
    second = Journal(path)
    assert second.take_over() == entries
    assert Journal(path).take_over() == []  # taken over once
    second.close()
    path.write_text("{not json")
    assert Journal(path).take_over() == []  # an unreadable journal is reported and ignored
    env = {"ZEE_STATE_DIR": str(tmp_path), "ZEE_CONNECT": "tcp/127.0.0.1:1"}
    assert default_path("zee", env).parent == tmp_path
    assert default_path("zee", env) != default_path("zee", {**env, "ZEE_CONNECT": "tcp/127.0.0.1:2"})


@pytest.mark.process
@pytest.mark.parametrize("timeout", ["-1", "nan", "inf", "0"])
def test_a_bad_grasp_timeout_is_a_usage_error(timeout: str) -> None:
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-m", "zee.cli", "grasp", "nobody", "trig", "--closure", "10",
                          "--timeout", timeout], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "--timeout: expected a positive number" in run.stderr, run.stderr
    assert "Traceback" not in run.stderr


@pytest.mark.process
def test_a_motion_of_centuries_is_refused(stack: Stack) -> None:
    """max_velocity 5e-324 without a deadline used to give a goal that never ends."""
    assert stack.session is not None
    payload = msgspec.json.encode({"action": "trig", "elements": ["a"], "closure": 50, "max_velocity": 5e-324})
    (reply,) = list(stack.session.get(bus.KeySpace().hand(HELD).rpc("grasp"), payload=payload,
                                      encoding="application/json", timeout=5))
    assert reply.err is not None
    error = bus.decode_payload(reply.err.payload.to_bytes(), ErrorReply, reply.err.encoding)
    assert error.code == "bad_request" and "max_velocity" in error.message, error
