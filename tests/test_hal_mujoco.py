"""hal_mujoco: model building, scene files, and the HAL in free air with the real stack (each service its own
process, real Zenoh, MuJoCo in the loop)."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from pathlib import Path

import handtext
import numpy as np
import pytest
from conftest import corpus_files, seeded_catalogs, wait_streamed

from schemas.messages import GoalStatus, GraspGoal, HandState
from schemas.sim import Scene
from services.commander.core import completion_tolerance
from zee import bus
from zee.client import HandClient
from zee.hands import bundled
from zee.model.hand import HandModel
from zee.physics.build import COUPLING_ERROR_BOUND, physical
from zee.physics.scene import SceneError, load_scene, scene_path, shipped_scenes
from zee.physics.sim import SimHand
from zee.stack import Stack

pytestmark = pytest.mark.timeout(600)

FREE_AIR = {"ff": "five_finger", "tf": "three_finger", "pg": "parallel_gripper"}
# A second MuJoCo HAL of the same hand for the hands with many actions: the free-air test deals the actions
# between the two, which run their goals at once (each goal judged on the hand that ran it).
TWINS = {"ff": "ff2", "tf": "tf2"}
HANDS = {**FREE_AIR, **{twin: FREE_AIR[hand] for hand, twin in TWINS.items()}}
DUMMY = "ffd"  # five_finger on hal_dummy, for the same sequence on both simulators


def source(hand: str, name: str) -> str:
    urdf, srdf = bundled()[name]
    return f"{hand}={urdf},{srdf}"


# ------------------------------------------------------------------------------------------ model, pure


def test_heri_couplings_are_fitted_within_the_stated_bound() -> None:
    hand = HandModel(*corpus_files("heri_II"))
    sim = SimHand(hand, Scene())
    errors = sim.coupling_error()
    assert errors, "HERI II has non-linear couplings"
    assert max(errors.values()) <= COUPLING_ERROR_BOUND
    # Checked here independently of the fit's own report: the polynomial against zee's coupling, densely.
    for fit in sim.fits:
        coupling = hand.joint[fit.follower].coupling
        assert coupling is not None
        leader = hand.joint[fit.leader]
        x = np.linspace(leader.lower, leader.upper, 1000)
        fitted = np.polynomial.polynomial.polyval(x, fit.coefficients)
        exact = np.array([coupling.value(float(v)) for v in x])
        assert np.max(np.abs(fitted - exact)) <= COUPLING_ERROR_BOUND


def test_linear_couplings_hold_in_the_simulation() -> None:
    hand = HandModel(*bundled()["parallel_gripper"])
    sim = SimHand(hand, Scene())
    sim.set_reference(np.array([2.0]))
    sim.step(1.0)
    q = sim.joint_state()[0]
    jaws = sim.other_joints()
    assert abs(q[0] - 2.0) < 0.01
    assert abs(jaws["left_jaw_joint"][0] - 0.0125 * q[0]) < 1e-4


def test_an_inertia_that_is_not_physical_is_balanced_and_named(tmp_path: Path,
                                                               caplog: pytest.LogCaptureFixture) -> None:
    """Exported URDFs often carry inertias no body has (ros-industrial's Robotiq 3F: 0.0008 + 0.001 < 0.01
    kg·m²); MuJoCo refuses to compile them. They are balanced, as MuJoCo's balanceinertia does, and named."""
    flat = '<inertial><mass value="0.05"/><inertia ixx="1e-4" iyy="1e-4" izz="1e-2" ixy="0" ixz="0" iyz="0"/>' \
           "</inertial>"
    urdf = handtext.URDF.replace('<link name="left">', f'<link name="left">{flat}', 1)
    hand = HandModel(*handtext.write_hand(tmp_path, urdf))
    assert not physical(np.asarray(hand.model.inertias[hand.model.getJointId("left_joint")].inertia))
    with caplog.at_level("WARNING", logger="zee.hal_mujoco"):
        sim = SimHand(hand, Scene())
    assert "the inertia below joint left_joint is not physical (principal moments A + B < C): balanced" in caplog.text
    left = sim.model.body("j_left_joint")
    assert np.allclose(left.inertia, np.mean(left.inertia))  # its three moments at their mean
    assert physical(np.diag(sim.model.body("j_right_joint").inertia))


def test_a_joint_the_urdf_locks_is_simulated_where_it_is_locked(tmp_path: Path) -> None:
    """MuJoCo refuses a joint range of no width ("range[0] should be smaller than range[1]": Unitree's G1 locks
    the joints of the hand it does not use). The joint gets a microradian and stays at its locked value."""
    sim = SimHand(HandModel(*handtext.write_hand(tmp_path, handtext.LOCKED_URDF)), Scene())
    sim.step(0.5)
    assert sim.other_joints()["left_pad_joint"][0] == pytest.approx(0.2, abs=1e-5)


def test_shipped_scenes_load() -> None:
    assert {"five_finger_cylinder", "parallel_gripper_box"} <= set(shipped_scenes())
    for name in shipped_scenes():
        scene = load_scene(scene_path(name))
        assert scene.hand in bundled()
        SimHand(HandModel(*bundled()[scene.hand]), scene, scene_path(name))


BAD_SCENES = {
    "unknown_shape": ("objects:\n- {name: a, shape: torus, size: [0.1], pose: {position: [1, 0, 0]}}\n",
                      "objects[0].shape"),
    "negative_mass": ("objects:\n- {name: a, shape: sphere, size: [0.02], mass: -1, pose: {position: [1, 0, 0]}}\n",
                      "objects[0].mass"),
    "missing_mesh": ("objects:\n- {name: a, shape: mesh, mesh: nowhere.stl, pose: {position: [1, 0, 0]}}\n",
                     "objects[0].mesh"),
    # five_finger's palm is at z 0..0.09 of the hand frame, and the base is at the origin here
    "inside_hand": ("base: {position: [0, 0, 0]}\nobjects:\n"
                    "- {name: ok, shape: sphere, size: [0.02], pose: {position: [1, 0, 0]}}\n"
                    "- {name: a, shape: sphere, size: [0.02], pose: {position: [0, 0, 0.05]}}\n",
                    "objects[1].pose"),
}


@pytest.mark.parametrize("case", sorted(BAD_SCENES))
def test_bad_scene_is_refused_naming_file_and_field(case: str, tmp_path: Path) -> None:
    text, field = BAD_SCENES[case]
    path = tmp_path / f"{case}.yaml"
    path.write_text(text)
    with pytest.raises(SceneError) as info:
        SimHand(HandModel(*bundled()["five_finger"]), load_scene(path), path)
    assert info.value.file == str(path)
    assert info.value.element is not None and info.value.element.startswith(field), info.value
    assert info.value.code == "bad_scene"


@pytest.mark.process
def test_bad_scene_starts_nothing(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(BAD_SCENES["negative_mass"][0])
    port = bus.free_port()
    run = subprocess.run([sys.executable, "-m", "zee.cli", "up", "--sim", "mujoco", "--scene", str(path),
                          "--port", str(port), "--no-record"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    assert "objects[0].mass" in run.stderr and str(path) in run.stderr
    assert "starting" not in run.stderr  # refused before any service was started
    hal = subprocess.run([sys.executable, "-m", "services.hal_mujoco.service", "five_finger", "--scene",
                          str(path)], capture_output=True, text=True, timeout=120)
    assert hal.returncode == 2 and "objects[0].mass" in hal.stderr


# ------------------------------------------------------------------------------------- the stack, free air


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Extractor and commander for every hand; each test starts the HALs it needs (a loaded 2-core machine
    starves idle 500 Hz HALs past their Zenoh lease). The extractor reads this run's catalogs: extracting
    the six hands one after the other kept the first tests waiting for it."""
    hands = {**HANDS, DUMMY: "five_finger"}
    catalogs = seeded_catalogs(tmp_path_factory.mktemp("catalogs"), {h: f"bundled:{n}" for h, n in hands.items()})
    with Stack(bus.free_port()) as s:
        s.extractor(*[source(h, n) for h, n in hands.items()], catalogs=catalogs)
        s.commander()
        yield s


@contextmanager
def hals(stack: Stack, *hands: str) -> Iterator[None]:
    for hand in hands:
        if hand == DUMMY:
            stack.hal_dummy(source(hand, "five_finger"), name=f"hal_{hand}")
        else:
            stack.hal_mujoco(source(hand, HANDS[hand]), name=f"hal_{hand}")
    try:
        assert stack.session is not None
        for hand in hands:
            stack.wait_ready(hand, 90)
            wait_streamed(stack.session, hand)
        yield
    finally:
        for hand in hands:
            stack.stop(f"hal_{hand}")


def within_tolerance(model: HandModel, error: dict[str, float]) -> bool:
    for joint, e in error.items():
        j = model.joint[joint]
        if abs(e) > completion_tolerance(j.type, j.lower, j.upper):
            return False
    return True


CONTACT_KINDS = ("pinch_tight", "multi_pinch_tight", "single_joint_multiple_tips")


def free_air_failures(client: HandClient, model: HandModel, actions: list) -> list[str]:
    """Each action to 100 % and back to 0 % on ``client``'s hand: what did not end as it should."""
    tips: dict[str, float] = {}

    def on_state(state: HandState, _sample: object) -> None:
        tips.clear()
        tips.update(state.contact_force)

    sub = bus.TypedSubscriber(client.session, client.keys.state, HandState, on_state)
    failures = []
    try:
        for action in actions:
            for closure in (100.0, 0.0):
                result = client.grasp(GraspGoal(action.name, action.elements, closure=closure), timeout=30)
                what = f"{client.hand}: {action.name} {action.elements} {closure:.0f} %"
                touching = sorted(f for f, force in tips.items() if force > 0.01)
                if result is None:
                    failures.append(f"{what}: no result")
                elif result.status == GoalStatus.SUCCEEDED:
                    if not within_tolerance(model, result.error):
                        failures.append(f"{what}: error {result.error}")
                elif not (result.status == GoalStatus.HOLDING_OBJECT and closure == 100.0
                          and action.kind in CONTACT_KINDS and len(touching) >= 2):
                    failures.append(f"{what}: {result.status} {result.reason} (tips touching: {touching})")
    finally:
        sub.close()
    return failures


@pytest.mark.process
@pytest.mark.parametrize("hand", sorted(FREE_AIR))
def test_every_primitive_reaches_its_pose_in_free_air(stack: Stack, hand: str) -> None:
    """Each primitive to 100 % and back to 0 %: succeeded with every joint within the commander's tolerance
    of closure × pose. A pose that presses tips into each other (a multi-pinch, a gripper closed past the
    pads' first touch) is stopped by the contact: holding_object then, with those tips measured touching.
    The actions are dealt between the hand and its twin (TWINS), which run at once."""
    assert stack.session is not None
    model = HandModel(*bundled()[FREE_AIR[hand]])
    hands = [hand, *([TWINS[hand]] if hand in TWINS else [])]
    with hals(stack, *hands), ExitStack() as exit_stack:
        clients = [exit_stack.enter_context(HandClient(stack.session, h)) for h in hands]
        actions = clients[0].actions().actions
        assert actions
        with ThreadPoolExecutor(len(clients)) as pool:
            dealt = [actions[k::len(clients)] for k in range(len(clients))]
            failures = [f for part in pool.map(free_air_failures, clients, [model] * len(clients), dealt)
                        for f in part]
    assert not failures, failures


# Every finger's trig, the spread, a pinch by aperture and a loose pinch, each undone. Not the flexes of fingers
# lying side by side at the open pose, nor multi-pinches pressing three tips together: there hal_dummy (0.5 mm of
# overlap allowed) and MuJoCo's soft contacts may disagree on "stopped" by a hair.
SEQUENCE = [
    *(GraspGoal("trig", [f], closure=c) for f in ("thumb", "index", "middle", "ring", "little") for c in (100, 0)),
    GraspGoal("single_joint_multiple_tips_3", ["finger_spread"], closure=100),
    GraspGoal("single_joint_multiple_tips_3", ["finger_spread"], closure=0),
    GraspGoal("pinch_tight", ["index", "thumb"], aperture=0.02),
    GraspGoal("pinch_tight", ["index", "thumb"], closure=0),
    GraspGoal("pinch_loose", ["index", "little"], closure=100),
    GraspGoal("pinch_loose", ["index", "little"], closure=0),
]


@pytest.mark.process
def test_same_sequence_gives_same_results_on_dummy_and_mujoco(stack: Stack) -> None:
    assert stack.session is not None
    session = stack.session

    def run(hand: str) -> list[str]:
        with HandClient(session, hand) as client:
            return [r.status.value if r else "none" for r in (client.grasp(goal, timeout=30) for goal in SEQUENCE)]

    with hals(stack, "ff", DUMMY), ThreadPoolExecutor(2) as pool:  # the two hands at once, each its own goals
        statuses = dict(zip(("ff", DUMMY), pool.map(run, ("ff", DUMMY)), strict=True))
    assert statuses["ff"] == statuses[DUMMY]
    assert len(statuses["ff"]) == len(SEQUENCE) and "none" not in statuses["ff"]


@pytest.mark.process
def test_snapshot_and_status(stack: Stack) -> None:
    from schemas.sim import SimStatus, Snapshot, SnapshotRequest, StatusRequest
    from services.hal_mujoco.service import sim_key

    assert stack.session is not None
    from test_mujoco_grasps import sim_call

    keys = bus.KeySpace().hand("ff")
    with hals(stack, "ff"):
        status = sim_call(stack, "ff", "status", StatusRequest(), SimStatus)
        assert status.timestep_s <= 1e-3 and status.sim_time_s > 0
        assert set(status.tip_force) == {"thumb", "index", "middle", "ring", "little"}
        if not gl_available():
            pytest.skip("no offscreen OpenGL (EGL): libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 (see README)")
        snap = bus.call(stack.session, sim_key(keys, "snapshot"), SnapshotRequest(320, 240), Snapshot, timeout=30)
    assert snap.png.startswith(b"\x89PNG") and (snap.width, snap.height) == (320, 240)


@pytest.mark.process
def test_hal_killed_mid_goal_aborts(stack: Stack) -> None:
    assert stack.session is not None
    stack.hal_mujoco(source("pg", "parallel_gripper"), name="hal_pg")
    stack.wait_ready("pg", 90)
    with HandClient(stack.session, "pg") as client:
        goal = client.send(GraspGoal("pinch_tight", ["left_jaw", "right_jaw"], closure=100.0, max_velocity=0.5))
        time.sleep(0.5)
        stack.kill("hal_pg")
        result = client.wait(goal, 5)
    assert result is not None and result.status == GoalStatus.ABORTED and result.reason == "hal lost"


def gl_available() -> bool:
    """Whether MuJoCo can open an offscreen EGL context here (in a child: a failed GL load is not undone)."""
    code = ("import os; os.environ.setdefault('MUJOCO_GL', 'egl'); import mujoco; "
            "m = mujoco.MjModel.from_xml_string('<mujoco/>'); mujoco.Renderer(m, 16, 16).close()")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60).returncode == 0


@pytest.mark.process
def test_render_writes_a_png_of_the_scene(tmp_path: Path) -> None:
    if not gl_available():
        pytest.skip("no offscreen OpenGL (EGL): libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 (see README)")
    out = tmp_path / "scene.png"
    run = subprocess.run([sys.executable, "-m", "services.hal_mujoco.service", "parallel_gripper", "--scene",
                          "parallel_gripper_box", "--render", str(out), "--size", "200", "150"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    from PIL import Image

    with Image.open(out) as image:
        assert image.size == (200, 150)
        pixels = np.asarray(image.convert("L"), dtype=float)
    assert pixels.std() > 5  # a scene, not a blank frame
    via_cli = tmp_path / "cli.png"
    run = subprocess.run([sys.executable, "-m", "zee.cli", "render", "--sim", "parallel_gripper_box", "-o",
                          str(via_cli)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert via_cli.read_bytes().startswith(b"\x89PNG")


def test_scripted_lift_moves_the_base_on_the_simulated_clock() -> None:
    from schemas.sim import Lift
    from services.hal_mujoco.service import MujocoHal
    from zee.hal import Reference

    model = HandModel(*bundled()["parallel_gripper"])
    scene = Scene(lifts=[Lift(at_s=0.1, offset=[0.0, 0.0, 0.05], duration_s=0.2)])
    hal = MujocoHal("pg", model, scene, speed=2.0)  # two simulated seconds per HAL second
    start = hal.sim.base_position()
    ref = Reference(tuple(model.actuated), model.open_q, np.zeros(1), np.array([3.0]))
    for _ in range(125):  # 0.25 s of HAL cycles at 500 Hz: 0.5 s simulated
        hal.move(ref)
    assert hal.sim.time == pytest.approx(0.5, abs=0.005)
    assert hal.sim.base_position() - start == pytest.approx([0.0, 0.0, 0.05], abs=1e-6)
    assert hal.status().base_moved == pytest.approx(0.05)
