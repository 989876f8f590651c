"""The online stack end to end: extractor, commander and hal_dummy, each its own OS process, over real Zenoh."""

from __future__ import annotations

import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import msgspec
import numpy as np
import pytest
import zenoh
from conftest import catalog as cached_catalog
from conftest import seeded_catalogs, wait_streamed
from statewatch import StateWatch, positions

from schemas import ActionCatalog, MultiPinchTight, PinchTight
from schemas.messages import ErrorReply, GoalResult, GoalStatus, GraspGoal
from zee import bus
from zee.client import HandClient
from zee.extraction.geometry import TipGeometry
from zee.hands import bundled
from zee.model.hand import HandModel
from zee.stack import Stack

pytestmark = [pytest.mark.process, pytest.mark.timeout(300)]

HAND = "ff"  # five_finger under another id: hand ids are the commander's, not the URDF's
GRIPPER = "grip"  # parallel_gripper with a virtual sphere between the jaws, its HAL at GRIPPER_HZ
GRIPPER_HZ = 125.0
NO_HAL = "lonely"  # served by the extractor, no HAL
# More five_finger hands, with HALs only while a test runs goals on several hands at once (each its own goals).
SPARE = ("ff2", "ff3")
FIVE = bundled()["five_finger"]
PARALLEL = bundled()["parallel_gripper"]
SPHERE = "sphere,0.02,0,0,0.1"  # between the gripper's pads, which close around z ≈ 0.1 m


def source(hand: str, files: tuple) -> str:
    return f"{hand}={files[0]},{files[1]}"


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    hands = {HAND: "bundled:five_finger", GRIPPER: "bundled:parallel_gripper", NO_HAL: "bundled:parallel_gripper",
             **{h: "bundled:five_finger" for h in SPARE}}
    catalogs = seeded_catalogs(tmp_path_factory.mktemp("catalogs"), hands)  # the extractor extracts none again
    with Stack(bus.free_port()) as s:
        s.extractor(*(source(h, FIVE if name.endswith("five_finger") else PARALLEL) for h, name in hands.items()),
                    catalogs=catalogs)
        s.commander()
        s.hal_dummy(source(HAND, FIVE), name="hal_ff")
        s.hal_dummy(source(GRIPPER, PARALLEL), obstacle=SPHERE, rate=GRIPPER_HZ, name="hal_grip")
        s.wait_ready(HAND, 60)
        s.wait_ready(GRIPPER, 60)
        yield s


@pytest.fixture(scope="module")
def five() -> HandModel:
    return HandModel(*FIVE)


@pytest.fixture(scope="module")
def catalog() -> ActionCatalog:
    return cached_catalog("bundled:five_finger", HAND)


@pytest.fixture()
def client(stack: Stack) -> Iterator[HandClient]:
    assert stack.session is not None
    with HandClient(stack.session, HAND) as c:
        yield c
        c.grasp(GraspGoal("trig", ["index"], closure=0.0), timeout=10)  # leave the hand near open


def expected(five: HandModel, action, closure: float) -> dict[str, float]:
    return {j: five.joint[j].open + closure / 100 * (v - five.joint[j].open) for j, v in action.targets.items()}


def primitive_failures(client: HandClient, five: HandModel, actions: list) -> list[str]:
    """Each action to 100 % and 40 % of its pose, then open: what did not end at closure × pose."""
    failures = []
    for action in actions:
        for closure in (100.0, 40.0):
            what = f"{client.hand} {action.name} {action.elements} {closure:.0f} %"
            result = client.grasp(GraspGoal(action.name, action.elements, closure=closure), timeout=20)
            if result is None:
                failures.append(f"{what}: no result")
            elif isinstance(action, MultiPinchTight) and closure == 100.0:
                # The first tips to meet are pressed together while the last close in: fingers on fingers.
                if result.status not in (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT):
                    failures.append(f"{what}: {result}")
            elif result.status != GoalStatus.SUCCEEDED:
                failures.append(f"{what}: {result}")
            else:
                failures += [f"{what}: {joint} at {result.positions[joint]:.4f}, not {value:.4f}"
                             for joint, value in expected(five, action, closure).items()
                             if result.positions[joint] != pytest.approx(value, abs=0.02)]
        client.grasp(GraspGoal(action.name, action.elements, closure=0.0), timeout=20)
    return failures


def test_every_primitive_reaches_closure_times_pose(stack: Stack, client: HandClient, five: HandModel,
                                                    catalog) -> None:
    """The catalog's actions dealt among three five_finger hands that run their goals at once (a goal on one
    hand leaves the others alone): every action is judged on the hand that ran it."""
    assert stack.session is not None
    for hand in SPARE:
        stack.hal_dummy(source(hand, FIVE), name=f"hal_{hand}")
    try:
        for hand in SPARE:
            stack.wait_ready(hand, 60)
            wait_streamed(stack.session, hand)
        with HandClient(stack.session, SPARE[0]) as second, HandClient(stack.session, SPARE[1]) as third:
            clients = [client, second, third]
            with ThreadPoolExecutor(len(clients)) as pool:
                dealt = [catalog.actions[k::len(clients)] for k in range(len(clients))]
                failures = [f for part in pool.map(primitive_failures, clients, [five] * len(clients), dealt)
                            for f in part]
    finally:
        for hand in SPARE:
            stack.stop(f"hal_{hand}")
    assert not failures, failures


def test_pinch_by_aperture_ends_at_the_requested_tip_distance(stack: Stack, client: HandClient, five: HandModel,
                                                              catalog) -> None:
    assert stack.session is not None
    pinch = next(a for a in catalog.actions if isinstance(a, PinchTight))
    with StateWatch(stack.session, HAND) as watch:
        for aperture in (0.03, 0.012):
            result = client.grasp(GraspGoal(pinch.name, pinch.elements, aperture=aperture), timeout=20)
            assert result is not None and result.status == GoalStatus.SUCCEEDED
            now = positions(watch.fresh(10))  # where the hand is after the result, not before it
            q = np.array([now[n] for n in five.actuated])
            tips = TipGeometry(five, exact=True)
            tips.set_configuration(q)
            assert abs(tips.distance(*pinch.elements).distance - aperture) <= 2e-3


def test_preemption_keeps_the_other_joints_where_they_are(stack: Stack, client: HandClient) -> None:
    assert stack.session is not None
    with StateWatch(stack.session, HAND) as watch:
        slow = client.send(GraspGoal("trig", ["index"], closure=100.0, max_velocity=0.5))
        watch.wait(lambda s: positions(s)["index_mcp"] > 0.3, 10, "index part-way")  # 0.6 s at 0.5 rad/s
        fast = client.send(GraspGoal("trig", ["middle"], closure=100.0))
    first = client.wait(slow, 5)
    assert first is not None and first.status == GoalStatus.PREEMPTED
    second = client.wait(fast, 10)
    assert second is not None and second.status == GoalStatus.SUCCEEDED
    held = first.positions["index_mcp"]
    assert 0.05 < held < 1.0  # stopped part-way: neither went back open nor on to closed
    with StateWatch(stack.session, HAND) as watch:
        later = positions(watch.fresh(10, states=100))  # 0.2 s of the HAL's 500 Hz
        assert later["index_mcp"] == pytest.approx(held, abs=0.03)
    client.grasp(GraspGoal("trig", ["middle"], closure=0.0), timeout=10)


def test_cancel_stops_at_the_measured_position(stack: Stack, client: HandClient) -> None:
    assert stack.session is not None
    with StateWatch(stack.session, HAND) as watch:
        goal = client.send(GraspGoal("trig", ["ring"], closure=100.0, max_velocity=0.5))
        watch.wait(lambda s: positions(s)["ring_mcp"] > 0.1, 10, "ring moving")
        cancelled = client.cancel(goal)
        assert cancelled.status == GoalStatus.CANCELLED
        assert client.wait(goal, 2).status == GoalStatus.CANCELLED  # published too
        later = positions(watch.fresh(10, states=150))  # 0.3 s of the HAL's 500 Hz
        assert later["ring_mcp"] == pytest.approx(cancelled.positions["ring_mcp"], abs=0.01)
    client.grasp(GraspGoal("trig", ["ring"], closure=0.0), timeout=10)


def test_deadline(stack: Stack, client: HandClient) -> None:
    result = client.grasp(GraspGoal("trig", ["little"], closure=100.0, max_velocity=0.2, deadline_s=0.3), timeout=5)
    assert result is not None and result.status == GoalStatus.DEADLINE_EXCEEDED
    client.grasp(GraspGoal("trig", ["little"], closure=0.0), timeout=10)


def test_setpoints_stream_at_each_hals_own_rate(stack: Stack) -> None:
    """The commander ticks every hand at the rate its HAL tells in hal/info (500 Hz and 125 Hz here).

    Never faster than a HAL's rate, and for the 500 Hz hand faster than the other hand's 125 Hz could give:
    ticked at the other hand's rate, one of the two would fail. What a loaded machine lets such a loop reach is
    measured in the same window, the HAL's own state stream (a loop of the same kind in another process): the
    commander keeps pace with it within a margin that holds under CPU hogs (three hogs: the commander's loop, a
    process with more work per tick, reached 293 Hz while the HAL's reached 437). The two rates are far apart
    so that the last check holds on such a host too: with two hogs the 500 Hz hand got 254 set-points a second,
    which told nothing against a 250 Hz one."""
    assert stack.session is not None
    keys = {h: bus.KeySpace().hand(h) for h in (HAND, GRIPPER)}
    times: dict[tuple[str, str], list[int]] = {(h, k): [] for h in keys for k in ("setpoint", "state")}
    subs = [stack.session.declare_subscriber(getattr(keys[h], k), lambda _s, t=at: t.append(time.monotonic_ns()))
            for (h, k), at in times.items()]
    try:
        time.sleep(2.0)  # the measurement window
    finally:
        for sub in subs:
            sub.undeclare()

    def rate(stamps: list[int]) -> float:
        kept = np.array(stamps[len(stamps) // 4:])  # past the subscription's start
        return (len(kept) - 1) / ((kept[-1] - kept[0]) / 1e9)

    for hand, nominal in ((HAND, 500.0), (GRIPPER, GRIPPER_HZ)):
        setpoints, states = rate(times[hand, "setpoint"]), rate(times[hand, "state"])
        assert setpoints <= nominal * 1.1, (hand, setpoints)
        assert setpoints >= min(nominal, states) * 0.5, (hand, setpoints, states)
    assert rate(times[HAND, "setpoint"]) > GRIPPER_HZ * 1.1


def test_pinch_on_a_virtual_object_holds_it(stack: Stack) -> None:
    assert stack.session is not None
    with HandClient(stack.session, GRIPPER) as gripper:
        pinch = next(a for a in gripper.actions().actions if a.kind == "pinch_tight")
        start = time.monotonic()
        result = gripper.grasp(GraspGoal(pinch.name, pinch.elements, closure=100.0), timeout=20)
        assert result is not None and result.status == GoalStatus.HOLDING_OBJECT, result
        assert time.monotonic() - start < 5
        assert max(abs(e) for e in result.efforts.values()) > 0.1
        assert gripper.grasp(GraspGoal(pinch.name, pinch.elements, closure=0.0), timeout=20).status == \
            GoalStatus.SUCCEEDED


def raw_query(session: zenoh.Session, key: str, payload: bytes, encoding: str | None = None) -> ErrorReply | None:
    kwargs = {"encoding": encoding} if encoding else {}
    for reply in session.get(key, payload=payload, timeout=5, **kwargs):
        if reply.err is not None:
            return bus.decode_payload(reply.err.payload.to_bytes(), ErrorReply, reply.err.encoding)
    return None


@pytest.mark.parametrize(
    ("hand", "payload", "code"),
    [
        ("nobody", msgspec.json.encode({"action": "trig", "elements": ["index"], "closure": 50}), "unknown_hand"),
        (HAND, msgspec.json.encode({"action": "wave", "closure": 50}), "unknown_action"),
        (HAND, msgspec.json.encode({"action": "trig", "elements": ["tentacle"], "closure": 50}), "unknown_element"),
        (HAND, msgspec.json.encode({"action": "trig", "elements": ["index"], "closure": 150}), "bad_request"),
        (HAND, b"\x93\xff\x00garbage", "bad_request"),
        (HAND, b'{"action": 3, "closure": "half"}', "bad_request"),
        (HAND, msgspec.json.encode({"action": "pinch_tight", "elements": ["index", "thumb"], "aperture": 0.5}),
         "out_of_range"),
        (NO_HAL, msgspec.json.encode({"action": "pinch_tight", "elements": ["left", "right"], "closure": 50}),
         "no_hal"),
    ],
)
def test_bad_goals_are_refused_with_typed_reasons(stack: Stack, hand: str, payload: bytes, code: str) -> None:
    assert stack.session is not None
    stack.wait_ready(NO_HAL, 30, services=("commander",))
    error = raw_query(stack.session, f"zee/{hand}/rpc/grasp", payload)
    assert error is not None and error.code == code, error


def test_service_keeps_serving_after_garbage(stack: Stack, client: HandClient) -> None:
    assert stack.session is not None
    for junk in (b"", b"\x00" * 64, b"{", b"[1,2,3]"):
        raw_query(stack.session, f"zee/{HAND}/rpc/grasp", junk)
        stack.session.put(f"zee/{HAND}/state", junk)  # garbage on a stream too
    result = client.grasp(GraspGoal("trig", ["thumb"], closure=50.0), timeout=10)
    assert result is not None and result.status == GoalStatus.SUCCEEDED


def test_hal_killed_mid_goal_aborts_then_restart_recovers(stack: Stack, client: HandClient) -> None:
    assert stack.session is not None
    with StateWatch(stack.session, HAND) as watch:
        goal = client.send(GraspGoal("trig", ["index"], closure=100.0, max_velocity=0.3))
        watch.wait(lambda s: positions(s)["index_mcp"] > 0.05, 10, "index moving")  # mid-goal
    killed_at = time.monotonic()
    stack.kill("hal_ff")
    result = client.wait(goal, 3)
    assert result is not None and result.status == GoalStatus.ABORTED and result.reason == "hal lost"
    assert time.monotonic() - killed_at < 1.0
    stack.hal_dummy(source(HAND, FIVE), name="hal_ff")
    stack.wait_ready(HAND, 30)
    again = client.grasp(GraspGoal("trig", ["index"], closure=100.0), timeout=20)
    assert again is not None and again.status == GoalStatus.SUCCEEDED


def test_restarted_commander_rereads_catalogs(stack: Stack, client: HandClient) -> None:
    stack.stop("commander")
    stack.commander()
    stack.wait_ready(HAND, 30)
    result = client.grasp(GraspGoal("trig", ["middle"], closure=70.0), timeout=20)
    assert result is not None and result.status == GoalStatus.SUCCEEDED


def test_results_are_latched_for_late_readers(stack: Stack, client: HandClient) -> None:
    goal = client.send(GraspGoal("trig", ["thumb"], closure=20.0))
    assert client.wait(goal, 10) is not None
    assert stack.session is not None
    replies = list(stack.session.get(f"zee/{HAND}/goal/{goal}/result", timeout=3))
    assert len(replies) == 1 and replies[0].ok is not None
    late = bus.decode_payload(replies[0].ok.payload.to_bytes(), GoalResult, replies[0].ok.encoding)
    assert late.goal_id == goal and late.status == GoalStatus.SUCCEEDED
