"""The commander's pure core, driven directly: limits, aperture inversion, goal outcomes."""

from __future__ import annotations

import contextlib
from functools import cache
from itertools import pairwise
from pathlib import Path

import msgspec
import numpy as np
import pytest
from conftest import catalog
from handtext import write_hand
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from schemas import ActionCatalog, HandInfo, PinchTight
from schemas.catalog import Timed
from schemas.messages import GoalStatus, GraspGoal, HandState, JointSetpoint, OnStall
from services.commander.core import (
    DEADLINE_FACTOR,
    DEADLINE_SLACK_S,
    HandController,
    Stepper,
    Tick,
    closure_for_aperture,
)
from zee.bus import RpcError
from zee.extraction.extract import extract
from zee.hands import bundled
from zee.model.hand import HandModel


@cache
def five() -> tuple[HandModel, HandInfo, ActionCatalog]:
    hand = HandModel(*bundled()["five_finger"])
    return hand, hand.info("ff"), catalog("bundled:five_finger", "ff")


def state(controller: HandController, positions: np.ndarray, stalled: list[str] = ()) -> HandState:  # type: ignore[assignment]
    return HandState("ff", 0, 0, list(controller.names), [float(p) for p in positions], stalled=list(stalled))


goal_strategy = st.builds(
    dict,
    action=st.integers(0, 24),
    closure=st.one_of(st.none(), st.floats(0, 100)),
    aperture=st.floats(0, 0.2),
    max_velocity=st.one_of(st.none(), st.floats(1e-3, 50)),
    at=st.floats(0, 3),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(goals=st.lists(goal_strategy, min_size=1, max_size=6),
       noise=st.lists(st.floats(-3, 3), min_size=13, max_size=13))
def test_setpoints_never_leave_the_joint_limits(goals: list[dict], noise: list[float]) -> None:
    _, info, catalog = five()
    controller = HandController(info, catalog)
    lower, upper = controller.lower, controller.upper
    measured = np.array(noise)  # a wild measured state, even outside the limits
    controller.on_state(state(controller, measured), 0.0)
    now = 0.0
    for g in sorted(goals, key=lambda g: g["at"]):
        action = catalog.actions[g["action"] % len(catalog.actions)]
        use_aperture = g["closure"] is None and isinstance(action, PinchTight)
        request = GraspGoal(action.name, action.elements, closure=None if use_aperture else (g["closure"] or 0.0),
                            aperture=g["aperture"] if use_aperture else None, max_velocity=g["max_velocity"])
        now = g["at"]
        try:
            _, tick = controller.start(request, now)
        except RpcError:
            continue
        for t in np.linspace(now, now + 1.0, 7):
            tick = controller.on_state(state(controller, measured), float(t))
            assert tick.setpoint is not None
            position = np.array(tick.setpoint.position)
            assert np.all(position >= lower) and np.all(position <= upper)


def test_aperture_inverse_is_monotone_and_checked() -> None:
    _, _, catalog = five()
    pinch = next(a for a in catalog.actions if isinstance(a, PinchTight))
    closures = [closure_for_aperture(pinch, a) for a in np.linspace(pinch.aperture.aperture[0], 0.0, 30)]
    assert closures[0] == 0.0 and closures[-1] == pytest.approx(100.0)
    assert all(a <= b for a, b in pairwise(closures))
    with pytest.raises(RpcError) as info:
        closure_for_aperture(pinch, pinch.aperture.aperture[0] + 0.05)
    assert info.value.code == "out_of_range"


def test_stall_policies() -> None:
    _, info, catalog = five()
    for policy, status in ((OnStall.SUCCEED, GoalStatus.HOLDING_OBJECT), (OnStall.ABORT, GoalStatus.STALLED)):
        controller = HandController(info, catalog)
        controller.on_state(state(controller, controller.open), 0.0)
        controller.start(GraspGoal("trig", ["index"], closure=100.0, on_stall=policy), 0.0)
        blocked = controller.open.copy()  # the finger never moves: something is in the way
        results = []
        for t in np.arange(0.01, 1.0, 0.01):
            results += controller.on_state(state(controller, blocked, ["index_mcp"]), float(t)).results
        assert [r.status for r in results] == [status]
    controller = HandController(info, catalog)  # hold: keeps pushing, no result until cancelled
    controller.on_state(state(controller, controller.open), 0.0)
    goal, _ = controller.start(GraspGoal("trig", ["index"], closure=100.0, on_stall=OnStall.HOLD), 0.0)
    for t in np.arange(0.01, 2.0, 0.01):
        assert not controller.on_state(state(controller, controller.open, ["index_mcp"]), float(t)).results
    assert controller.cancel(goal.goal_id, 2.0).status == GoalStatus.CANCELLED


def test_unknown_action_and_element_are_typed() -> None:
    _, info, catalog = five()
    controller = HandController(info, catalog)
    controller.on_state(state(controller, controller.open), 0.0)
    for request, code in (
        (GraspGoal("wave", [], closure=10.0), "unknown_action"),
        (GraspGoal("trig", ["tentacle"], closure=10.0), "unknown_element"),
        (GraspGoal("trig", ["index"], aperture=0.01), "bad_request"),
    ):
        with pytest.raises(RpcError) as error:
            controller.start(request, 0.0)
        assert error.value.code == code
    assert controller.goal is None  # nothing started


def test_no_state_yet_is_no_hal() -> None:
    _, info, catalog = five()
    with pytest.raises(RpcError) as error:
        HandController(info, catalog).start(GraspGoal("trig", ["index"], closure=10.0), 0.0)
    assert error.value.code == "no_hal"


def test_a_fatal_hal_fault_aborts_the_goal_with_its_reason() -> None:
    from schemas.messages import Fault

    _, info, catalog = five()
    controller = HandController(info, catalog)
    controller.on_state(state(controller, controller.open), 0.0)
    controller.start(GraspGoal("trig", ["index"], closure=100.0), 0.0)
    informative = state(controller, controller.open)
    informative.faults = [Fault("watchdog", message="no set-point for 300 ms")]  # not fatal: goal goes on
    assert not controller.on_state(informative, 0.01).results
    lost = state(controller, controller.open)
    lost.faults = [Fault("xbot2_lost", message="no state for 0.5 s", fatal=True)]
    (result,) = controller.on_state(lost, 0.02).results
    assert result.status == GoalStatus.ABORTED and result.reason == "hal fault xbot2_lost: no state for 0.5 s"
    assert controller.goal is None


def test_ticks_without_a_fresh_state_stream_but_never_judge_a_stall() -> None:
    """A tick faster than the HAL, or a frozen stream, is not "no progress"."""
    _, info, catalog = five()
    controller = HandController(info, catalog)
    controller.on_state(state(controller, controller.open), 0.0)
    controller.start(GraspGoal("trig", ["index"], closure=100.0, on_stall=OnStall.ABORT), 0.0)
    for t in np.arange(0.002, 1.0, 0.002):  # 1 s of ticks, no state after the first: set-points, no verdict
        tick = controller.step(float(t))
        assert tick.setpoint is not None and not tick.results
    results = []
    for t in np.arange(1.0, 2.0, 0.002):  # the same frozen hand, now measured at every tick
        controller.observe(state(controller, controller.open), float(t))
        results += controller.step(float(t)).results
    assert [r.status for r in results] == [GoalStatus.STALLED]


def test_states_in_the_hals_own_joint_order_are_read_by_name() -> None:
    _, info, catalog = five()
    controller = HandController(info, catalog)
    names = [*reversed(controller.names), "some_mimic_joint"]
    positions = [float(i) / 10 for i in range(len(names))]
    assert controller.observe(HandState("ff", 0, 0, names, positions), 0.0)
    assert controller.measured is not None
    assert controller.measured.tolist() == [positions[names.index(n)] for n in controller.names]
    assert not controller.observe(HandState("ff", 1, 0, names[1:], positions[1:]), 0.1)  # a joint missing
    assert controller.measured.tolist() == [positions[names.index(n)] for n in controller.names]  # unchanged


def test_the_first_setpoint_leaves_before_the_preempted_result_is_built() -> None:
    _, info, catalog = five()
    controller = HandController(info, catalog)
    controller.on_state(state(controller, controller.open), 0.0)
    first, _ = controller.start(GraspGoal("trig", ["index"], closure=100.0), 0.0)
    sent: list[JointSetpoint] = []
    second, tick = controller.start(GraspGoal("trig", ["middle"], closure=50.0), 0.1, send=sent.append)
    assert [s.goal_id for s in sent] == [second.goal_id] and tick.setpoint is None
    assert [(r.goal_id, r.status) for r in tick.results] == [(first.goal_id, GoalStatus.PREEMPTED)]
    assert controller.goal is second


def run(controller: HandController, start: float, seconds: float, follow: bool = True,
        stalled: list[str] = (), blocked_by: list[str] = (), dt: float = 0.01) -> list:  # type: ignore[assignment]
    """Tick for ``seconds``; the hand follows its references (``follow``) or stays where it is."""
    results: list = []
    assert controller.measured is not None
    position = controller.measured.copy()
    for t in np.arange(start, start + seconds, dt):
        s = state(controller, position, stalled)
        s.blocked_by = list(blocked_by)
        tick = controller.on_state(s, float(t))
        results += tick.results
        if follow and tick.setpoint is not None:
            position = np.array(tick.setpoint.position)
        if results:
            break
    return results


def half_closed(controller: HandController, joint: str) -> np.ndarray:
    pose = controller.open.copy()
    i = controller.index[joint]
    closed = controller.upper[i] if controller.closing[i] > 0 else controller.lower[i]
    pose[i] += 0.5 * (closed - pose[i])
    return pose


def test_holding_names_what_is_held_and_opening_from_it_succeeds() -> None:
    _, info, catalog = five()
    for by, held in (("object", "holding an object"), ("finger", "holding another finger"),
                     (None, "blocked by contact")):  # a HAL that does not say what blocks
        controller = HandController(info, catalog)
        controller.on_state(state(controller, half_closed(controller, "index_mcp")), 0.0)
        controller.start(GraspGoal("trig", ["index"], closure=100.0), 0.0)
        (result,) = run(controller, 0.01, 1.0, follow=False, stalled=["index_mcp"], blocked_by=[by] if by else [])
        assert result.status == GoalStatus.HOLDING_OBJECT and result.reason.startswith(held), result.reason
        assert "index_mcp" in result.reason
        # The stall flag may linger in the next states: opening is never holding, and it reaches the open pose.
        controller.start(GraspGoal("trig", ["index"], closure=0.0), 1.0)
        (opened,) = run(controller, 1.01, 5.0, stalled=["index_mcp"], blocked_by=[by] if by else [])
        assert opened.status == GoalStatus.SUCCEEDED, opened


def test_a_joint_blocked_while_opening_is_stalled_not_holding() -> None:
    _, info, catalog = five()
    controller = HandController(info, catalog)
    controller.on_state(state(controller, half_closed(controller, "index_mcp")), 0.0)
    controller.start(GraspGoal("trig", ["index"], closure=0.0), 0.0)  # towards open, but something is in the way
    (result,) = run(controller, 0.01, 2.0, follow=False, stalled=["index_mcp"], blocked_by=["finger"])
    assert result.status == GoalStatus.STALLED and result.reason.startswith("blocked while opening: index_mcp")


def test_no_progress_without_contact_is_stalled_naming_the_joint() -> None:
    _, info, catalog = five()
    for policy in OnStall:
        controller = HandController(info, catalog)
        controller.on_state(state(controller, controller.open), 0.0)
        controller.start(GraspGoal("trig", ["index"], closure=100.0, on_stall=policy), 0.0)
        (result,) = run(controller, 0.01, 2.0, follow=False)  # the hand never moves and says nothing
        assert result.status == GoalStatus.STALLED, (policy, result)
        assert "without contact" in result.reason and "index_mcp" in result.reason, result.reason


def test_a_goal_without_deadline_gets_one_from_its_motion() -> None:
    _, info, catalog = five()
    controller = HandController(info, catalog)
    controller.on_state(state(controller, controller.open), 0.0)
    goal, _ = controller.start(GraspGoal("trig", ["index"], closure=100.0), 0.0)
    assert goal.default_deadline and goal.deadline == pytest.approx(DEADLINE_FACTOR * goal.duration + DEADLINE_SLACK_S)
    (done,) = run(controller, 0.01, goal.duration + 2.0)  # a hand that follows is done long before it
    assert done.status == GoalStatus.SUCCEEDED
    # A hand that creeps (progress at every state, never a stall) ends at the default deadline.
    goal, _ = controller.start(GraspGoal("trig", ["index"], closure=0.0), 10.0)
    assert controller.measured is not None
    position = controller.measured.copy()
    results = []
    t = 10.0
    while not results and t < 10.0 + goal.deadline + 1.0:
        t += 0.01
        position[controller.index["index_mcp"]] -= 0.0005 * np.sign(position[controller.index["index_mcp"]])
        results = controller.on_state(state(controller, position), t).results
    (late,) = results
    assert late.status == GoalStatus.DEADLINE_EXCEEDED and "default" in late.reason
    assert t - 10.0 == pytest.approx(goal.deadline, abs=0.05)


def test_abort_ends_the_goal_and_rereads_the_hand() -> None:
    _, info, catalog = five()
    controller = HandController(info, catalog)
    controller.on_state(state(controller, controller.open), 0.0)
    goal, _ = controller.start(GraspGoal("trig", ["index"], closure=100.0), 0.0)
    result = controller.abort("hal stale: no state for 2.0 s", 0.5)
    assert result is not None and (result.goal_id, result.status) == (goal.goal_id, GoalStatus.ABORTED)
    assert controller.goal is None and controller.reference is None
    assert controller.on_state(state(controller, controller.open), 0.6).setpoint is not None  # serves again


@cache
def gripper() -> tuple[HandInfo, ActionCatalog]:
    hand = HandModel(*bundled()["parallel_gripper"])
    return hand.info("pg"), extract(hand, "pg").catalog


def comparable(tick: Tick | Exception) -> object:
    """A tick as plain data, without the wall-clock stamps two runs cannot share."""
    assert not isinstance(tick, Exception), tick
    stamps = {"stamp_ns", "started_ns", "finished_ns"}

    def plain(value: object) -> object:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items() if k not in stamps}
        if isinstance(value, list):
            return [plain(v) for v in value]
        return value

    return plain(msgspec.to_builtins([tick.setpoint, tick.feedback, tick.results]))


def test_hands_stepped_together_do_exactly_what_each_does_alone() -> None:
    # Hands of two models, with every kind of goal, hands that follow, lag, stall, or send no state some ticks:
    # a Stepper's tick of all of them is, bit for bit, each one's own step (HandController.step).
    rng = np.random.default_rng(7)
    models = [five()[1:], gripper()]
    pairs = [tuple(HandController(*models[k % 2]) for _ in range(2)) for k in range(12)]
    positions = [c.open.copy() for c, _ in pairs]
    stepper, now, ticks_seen = Stepper(), 0.0, 0
    for tick in range(600):
        now = tick * 0.002 + float(rng.uniform(0, 1e-4))
        for k, (together, alone) in enumerate(pairs):
            catalog = models[k % 2][1]
            if tick % 150 == k or (together.goal is None and rng.random() < 0.05):
                action = catalog.actions[int(rng.integers(len(catalog.actions)))]
                limits = {"max_velocity": float(rng.uniform(0.05, 3))} if rng.random() < 0.3 else {}
                if rng.random() < 0.2:
                    limits["max_effort"] = float(rng.uniform(0.1, 2))
                closure = None if isinstance(action, Timed) else float(rng.uniform(0, 100))
                request = GraspGoal(action.name, action.elements, closure=closure,
                                    on_stall=list(OnStall)[int(rng.integers(3))], **limits)
                for c in (together, alone):
                    with contextlib.suppress(RpcError):
                        c.start(request, now, goal_id=f"g{tick}-{k}")
            if rng.random() < 0.9:  # a state most ticks: following, lagging, or blocked with the joints stalled
                stalled = [] if rng.random() < 0.8 else [together.names[int(rng.integers(len(together.names)))]]
                for c in (together, alone):
                    c.observe(state(c, positions[k], stalled), now)
        stepped = stepper.step([together for together, _ in pairs], now)
        for k, (_, alone) in enumerate(pairs):
            mine = alone.step(now)
            assert comparable(stepped[k]) == comparable(mine), (tick, k)
            ticks_seen += mine.setpoint is not None
            if mine.setpoint is not None and rng.random() < 0.7:
                positions[k] = positions[k] + rng.uniform(0.3, 1.0) * (np.array(mine.setpoint.position) - positions[k])
    assert ticks_seen > 0.8 * 600 * len(pairs)


def test_a_hand_whose_step_fails_leaves_the_others_stepped() -> None:
    _, info, catalog = five()
    hands = [HandController(info, catalog) for _ in range(3)]
    for c in hands:
        c.on_state(state(c, c.open), 0.0)
        c.start(GraspGoal("trig", ["index"], closure=100.0), 0.0)

    def broken(position: list[float]) -> JointSetpoint:
        raise ZeroDivisionError("injected")

    hands[1]._setpoint_message = broken  # type: ignore[method-assign]
    ticks = Stepper().step(hands, 0.01)
    assert isinstance(ticks[1], ZeroDivisionError)
    for k in (0, 2):
        tick = ticks[k]
        assert isinstance(tick, Tick) and tick.setpoint is not None and tick.setpoint.goal_id == hands[k].goal.goal_id


@pytest.mark.parametrize(("short", "status"), [(1e-3, GoalStatus.STALLED), (3e-4, GoalStatus.SUCCEEDED)])
def test_a_jaw_a_millimetre_short_of_its_target_has_not_arrived(tmp_path: Path, short: float,
                                                                  status: GoalStatus) -> None:
    """A prismatic jaw's completion tolerance is half a millimetre (2 mm let a 20 mm aperture goal succeed at
    18 mm): a jaw that follows its set-points but stops 1 mm short stalls, one 0.3 mm short arrives."""
    hand = HandModel(*write_hand(tmp_path))
    controller = HandController(hand.info("tiny"), extract(hand, "tiny").catalog)
    (i,) = [controller.index["left_joint"]]

    def measured(position: np.ndarray) -> HandState:
        return HandState("tiny", 0, 0, list(controller.names), [float(p) for p in position])

    position = controller.open.copy()
    controller.on_state(measured(position), 0.0)
    goal, _ = controller.start(GraspGoal("single_joint_multiple_tips_2", ["left_joint"], closure=100.0), 0.0)
    target = goal.motion.target[i]
    results: list = []
    for t in np.arange(0.01, 5.0, 0.01):
        tick = controller.on_state(measured(position), float(t))
        results += tick.results
        if results:
            break
        if tick.setpoint is not None:
            position = np.array(tick.setpoint.position)
            position[i] = min(position[i], target - short)  # follows, but never nearer than `short`
    (result,) = results
    assert result.status == status, result
