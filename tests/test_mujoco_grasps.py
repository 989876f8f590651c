"""Grasping real objects in MuJoCo and lifting the base: the shipped scenes with the real stack (each service its
own process, real Zenoh, MuJoCo in the loop)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import TypeVar

import coal
import numpy as np
import pinocchio as pin
import pytest
import yaml
from conftest import corpus_files, seeded_catalogs, wait_streamed

from schemas.messages import ErrorCode, GoalStatus, GraspGoal, HandState
from schemas.sim import BaseMove, SimStatus, StatusRequest
from services.hal_mujoco.service import sim_key
from zee import bus
from zee.client import HandClient
from zee.hands import bundled
from zee.model.hand import HandModel
from zee.physics.build import COUPLING_ERROR_BOUND
from zee.stack import Stack

pytestmark = [pytest.mark.process, pytest.mark.timeout(600)]

FIVE, GRIPPER = bundled()["five_finger"], bundled()["parallel_gripper"]
POWER = {"kind": "composed", "name": "power",
         "inner": [{"action": "trig", "elements": [f], "weight": 1.0}
                   for f in ("thumb", "index", "middle", "ring", "little")]}
LIFT = [0.0, 0.0, 0.1]
T = TypeVar("T")


def source(hand: str, files: tuple[Path, Path]) -> str:
    return f"{hand}={files[0]},{files[1]}"


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    catalogs = seeded_catalogs(tmp_path_factory.mktemp("catalogs"),
                               {"ffa": "bundled:five_finger", "ffb": "bundled:five_finger", "heri": "heri_II",
                                "heri2": "heri_II"})
    for hand in ("ffa", "ffb"):
        (catalogs / f"{hand}.actions.yaml").write_text(yaml.safe_dump({"actions": [POWER]}))
    hands = [source("ffa", FIVE), source("ffb", FIVE), source("grip", GRIPPER)]
    heri = corpus_files("heri_II")
    with Stack(bus.free_port()) as s:
        s.extractor(*hands, source("heri", heri), source("heri2", heri), catalogs=catalogs)
        s.commander()
        yield s


@contextmanager
def hal(stack: Stack, hand: str, files: tuple[Path, Path], scene: str | None = None) -> Iterator[HandClient]:
    """One MuJoCo HAL for the test (a loaded 2-core machine starves idle 500 Hz HALs)."""
    with hals(stack, {hand: files}, scene) as (client,):
        yield client


@contextmanager
def hals(stack: Stack, hands: dict[str, tuple[Path, Path]], scene: str | None = None) -> Iterator[list[HandClient]]:
    """A MuJoCo HAL for each hand, all started at once; a client of each once every one is streamed."""
    assert stack.session is not None
    for hand, files in hands.items():
        stack.hal_mujoco(source(hand, files), scene=scene, name=f"hal_{hand}")
    try:
        with ExitStack() as clients:
            for hand in hands:
                stack.wait_ready(hand, 90)
                wait_streamed(stack.session, hand)
            yield [clients.enter_context(HandClient(stack.session, hand)) for hand in hands]
    finally:
        for hand in hands:
            stack.stop(f"hal_{hand}")


def sim_call(stack: Stack, hand: str, name: str, request: object, reply: type[T]) -> T:
    """`bus.call` on ``<hand>/sim/<name>``, retried for a moment while this session does not know the key yet."""
    assert stack.session is not None
    deadline = time.monotonic() + 5
    while True:
        try:
            return bus.call(stack.session, sim_key(bus.KeySpace().hand(hand), name), request, reply, 5)
        except bus.RpcError as exc:
            if exc.code != ErrorCode.UNAVAILABLE or time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def status(stack: Stack, hand: str) -> SimStatus:
    return sim_call(stack, hand, "status", StatusRequest(), SimStatus)


def lift(stack: Stack, hand: str) -> SimStatus:
    """Move the base up 10 cm over 1 s of simulated time, let things settle, return the status."""
    sim_call(stack, hand, "base", BaseMove(LIFT, 1.0), SimStatus)
    deadline = time.monotonic() + 20
    while status(stack, hand).base_moving:
        assert time.monotonic() < deadline, "the base move did not end"
        time.sleep(0.1)
    time.sleep(0.5)
    return status(stack, hand)


def test_power_grasp_holds_the_cylinder_through_a_lift(stack: Stack) -> None:
    with hal(stack, "ffa", FIVE, "five_finger_cylinder") as client:
        result = client.grasp(GraspGoal("power", closure=100.0), timeout=30)
        assert result is not None and result.status == GoalStatus.HOLDING_OBJECT, result
        assert max(result.efforts.values()) > 0
        after = lift(stack, "ffa")
    (cylinder,) = after.objects
    assert after.base_moved == pytest.approx(0.1)
    assert cylinder.relative_displacement < 0.01, cylinder
    assert cylinder.world_displacement > 0.08, cylinder
    assert cylinder.moved_with_hand


def test_opened_grasp_leaves_the_cylinder_behind(stack: Stack) -> None:
    with hal(stack, "ffb", FIVE, "five_finger_cylinder") as client:
        held = client.grasp(GraspGoal("power", closure=100.0), timeout=30)
        assert held is not None and held.status == GoalStatus.HOLDING_OBJECT, held
        opened = client.grasp(GraspGoal("power", closure=0.0), timeout=30)
        assert opened is not None and opened.status == GoalStatus.SUCCEEDED, opened
        (before,) = status(stack, "ffb").objects
        after = lift(stack, "ffb")
    (cylinder,) = after.objects
    assert cylinder.position[2] <= before.position[2] + 0.01, cylinder  # it did not rise (it may tip over)
    assert cylinder.relative_displacement > 0.08, cylinder
    assert not cylinder.moved_with_hand


def jaw_gap(model: HandModel, state: HandState) -> float:
    """Distance between the two pads at the measured joint positions (Pinocchio + coal, not the simulator)."""
    measured = dict(zip(state.names, state.position, strict=True))
    full = np.array([measured[j.name] for j in model.joints])
    q = model.pin_configuration(full)
    data, gdata = model.model.createData(), pin.GeometryData(model.geom)
    pin.forwardKinematics(model.model, data, q)
    pin.updateGeometryPlacements(model.model, data, model.geom, gdata)
    (a,), (b,) = (model.finger[f].geometries for f in ("left_jaw", "right_jaw"))
    result = coal.distance(model.geom.geometryObjects[a].geometry, gdata.oMg[a],
                           model.geom.geometryObjects[b].geometry, gdata.oMg[b],
                           coal.DistanceRequest(), coal.DistanceResult())
    return float(result)


def test_gripper_pinch_by_aperture_stops_at_the_box_and_holds_it(stack: Stack) -> None:
    assert stack.session is not None
    model = HandModel(*GRIPPER)
    states: list[HandState] = []
    sub = bus.TypedSubscriber(stack.session, bus.KeySpace().hand("grip").state, HandState,
                              lambda s, _: states.append(s))
    try:
        with hal(stack, "grip", GRIPPER, "parallel_gripper_box") as client:
            result = client.grasp(GraspGoal("pinch_tight", ["left_jaw", "right_jaw"], aperture=0.02), timeout=30)
            assert result is not None and result.status == GoalStatus.HOLDING_OBJECT, result
            gap = jaw_gap(model, states[-1])
            assert gap == pytest.approx(0.030, abs=0.002)
            assert min(states[-1].contact_force.values()) > 0
            after = lift(stack, "grip")
    finally:
        sub.close()
    (box,) = after.objects
    assert box.relative_displacement < 0.01 and box.moved_with_hand, box


def test_heri_every_trig_succeeds_with_fitted_couplings(stack: Stack) -> None:
    """The Trigs dealt between two HERI II hands (``heri``, ``heri2``), which run their goals at once: each is
    judged on the hand that ran it."""
    heri = corpus_files("heri_II")

    def trig_failures(client: HandClient, trigs: list) -> list[str]:
        failures = []
        for action in trigs:
            for closure in (100.0, 0.0):
                result = client.grasp(GraspGoal("trig", action.elements, closure=closure), timeout=30)
                if result is None or result.status != GoalStatus.SUCCEEDED:
                    failures.append(f"{client.hand} {action.elements} {closure:.0f} %: {result}")
        return failures

    with hals(stack, {"heri": heri, "heri2": heri}) as (first, second):
        for hand in ("heri", "heri2"):
            errors = status(stack, hand).coupling_error_max
            assert errors and max(errors.values()) <= COUPLING_ERROR_BOUND
        trigs = [a for a in first.actions().actions if a.kind == "trig"]
        assert len(trigs) == 4
        with ThreadPoolExecutor(2) as pool:
            failures = [f for part in pool.map(trig_failures, (first, second), (trigs[0::2], trigs[1::2]))
                        for f in part]
    assert not failures, failures
