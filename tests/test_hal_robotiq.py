"""hal_robotiq end to end: extractor and commander as processes, the HAL on real Zenoh, the emulator's real
Modbus frames over a pseudo terminal (at 115200 baud) and over TCP on loopback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from conftest import CORPUS, ROOT
from statewatch import StateWatch

from schemas.messages import ErrorCode, GoalStatus, GraspGoal, HandState, JointSetpoint
from services.hal_robotiq.emulator import CORRUPTIONS, RobotiqEmulator
from services.hal_robotiq.hal import RobotiqConfig, RobotiqHal
from services.hal_robotiq.link import LinkFault, Target
from services.hal_robotiq.registers import Command, Status
from services.hal_robotiq.service import RATE_HZ
from zee import bus
from zee.client import HandClient
from zee.hal import HalRunner
from zee.model.hand import HandModel
from zee.stack import Stack

pytestmark = pytest.mark.process

HAND = "rq"  # for the tests without an extractor; the others use the description's robot name
WILD = Path(os.environ.get("ZEE_HANDS_WILD", ROOT.parent / "shared" / "hands-wild"))
XACRO_2F85 = WILD / "robotiq_2f85/robotiq_description/urdf/robotiq_2f_85_gripper.urdf.xacro"


def source(model: str) -> tuple[str, HandModel]:
    """(HAND=URDF[,SRDF], model) of the 2F-140 (curated corpus) or the 2F-85 (wild: xacro, no SRDF)."""
    if model == "2f140":
        d = CORPUS / "robotiq_2f_140"
        if not d.is_dir():
            pytest.skip(f"hand corpus not found at {CORPUS}")
        urdf, srdf = d / "robotiq_2f_140.urdf", d / "robotiq_2f_140.srdf"
        return f"{urdf},{srdf}", HandModel(urdf, srdf)
    if not XACRO_2F85.is_file():
        pytest.skip(f"wild corpus not found at {WILD}")
    try:
        return str(XACRO_2F85), HandModel(XACRO_2F85)  # type: ignore[call-arg]
    except Exception as exc:  # the loader without xacro/$(find) and SRDF-less support
        pytest.skip(f"this tree cannot load the 2F-85 description yet: {exc}")


def source_2f140() -> tuple[str, HandModel]:
    return source("2f140")


class GripperWatch(StateWatch):
    """... and the efforts published while the knuckle was reported stalled."""

    def __init__(self, session: zenoh.Session, hand: str) -> None:
        self.stalled_effort: list[float] = []
        super().__init__(session, hand)

    def observe(self, state: HandState) -> None:
        if state.stalled and state.effort:
            self.stalled_effort.append(state.effort[0])


def fatal(state: HandState) -> bool:
    return any(f.fatal for f in state.faults)


class EmulatorProcess:
    """``zee robotiq-emulator --control`` in its own process (no GIL shared with the HAL under test)."""

    def __init__(self, tmp_path: Path, gripper: str, rtu: Path | None, tcp_port: int | None,
                 object_width: float | None, activation_s: float) -> None:
        args = [sys.executable, "-m", "services.hal_robotiq.emulator", "--control", "--model", gripper,
                "--activation-s", str(activation_s), *(["--rtu", str(rtu)] if rtu else []),
                *(["--tcp", f"127.0.0.1:{tcp_port}"] if tcp_port else []),
                *(["--object-width", str(object_width)] if object_width else [])]
        with open(tmp_path / "emulator.log", "ab") as log:  # the child keeps its own copy
            self.process = subprocess.Popen(args, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                            stderr=log, text=True)
        assert self.process.stdout is not None
        banner = self.process.stdout.readline()  # printed once both servers listen
        assert banner.startswith("robotiq-emulator"), banner
        self.lock = threading.Lock()

    def _send(self, line: str) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(line + "\n")
        self.process.stdin.flush()

    def corrupt(self, mode: str, count: int = 1) -> None:
        self._send(f"corrupt {mode} {count}")

    def stall(self, on: bool = True) -> None:
        self._send(f"stall {'on' if on else 'off'}")

    def query(self) -> dict:  # type: ignore[type-arg]
        with self.lock:
            self._send("status")
            assert self.process.stdout is not None
            return json.loads(self.process.stdout.readline())

    def status(self) -> Status:
        return Status.from_registers(self.query()["registers"])

    def opening_mm(self) -> float:
        return float(self.query()["opening_mm"])

    def commands(self) -> list[tuple[float, list[int]]]:
        return [(t, list(regs)) for t, regs in self.query()["commands"]]

    def stop(self) -> None:
        """Kill it: the pseudo terminals close, the TCP server dies with the process."""
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(10)


@dataclass
class Rig:
    stack: Stack
    client: HandClient
    watch: GripperWatch
    hal: RobotiqHal
    model: HandModel
    emulator: EmulatorProcess
    start_emulator: Callable[[], EmulatorProcess]
    retries: int = 0

    @property
    def knuckle(self) -> str:
        return self.hal.joint_name

    def grasp(self, goal: GraspGoal, timeout: float = 20.0):  # type: ignore[no-untyped-def]
        """The goal's result; a goal that ends stalled without contact is sent again (twice at most).

        On this project's shared 2-core machine the test process can be descheduled for a quarter second
        while the commander goes on, which it rightly judges as no progress; a second try continues from
        where the jaws are. A real fault (an abort, a refusal) is never retried."""
        for _ in range(3):
            try:
                result = self.client.wait(send_when_accepted(self, goal), timeout)
            except bus.RpcError as exc:
                raise AssertionError(f"{goal} refused: {exc}; HAL reconnects {self.hal.reconnects}, activations "
                                     f"{self.hal.activations}, errors {self.hal.errors}") from exc
            assert result is not None, f"no result for {goal}"
            if not (result.status == GoalStatus.STALLED and "without contact" in result.reason):
                break
            self.retries += 1
        return result


@contextmanager
def rig(tmp_path: Path, link: str, *, gripper: str = "2f140", object_width: float | None = None,
        activation_s: float = 0.3, **config: float) -> Iterator[Rig]:
    """Extractor and commander processes, the emulator and the HAL in this process.

    Link timeouts are relaxed from the defaults (45 ms a request, lost after 90 ms): on a loaded host this
    process's threads (emulator, pty cable, HAL, Zenoh) can miss 45 ms between them. The default budget is
    tested on its own (test_a_silent_gripper_is_link_lost_within_100_ms)."""
    config = {"timeout_s": 0.5, "lost_after_s": 1.5, **config}
    description, model = source(gripper)
    tty = tmp_path / "tty"
    tcp_port = bus.free_port()

    def start_emulator() -> EmulatorProcess:
        return EmulatorProcess(tmp_path, gripper, tty if link == "rtu" else None, tcp_port if link == "tcp" else None,
                               object_width, activation_s)

    target = Target(port=str(tty)) if link == "rtu" else Target(host="127.0.0.1", tcp_port=tcp_port)
    with Stack(bus.free_port(), log_dir=tmp_path / "logs") as stack:
        stack.extractor(description, catalogs=tmp_path / "catalogs")  # not the shared default directory
        stack.commander()
        hand = model.name  # the extractor's hand id for a source without HAND=
        stack.wait_ready(hand, timeout=90, services=("commander",))
        emulator = start_emulator()
        hal = RobotiqHal(hand, model, RobotiqConfig(target=target, model=gripper, **config), rate_hz=RATE_HZ)
        runner = HalRunner(hal, config=bus.embedded_config(stack.port, seed=False),
                           space=bus.KeySpace())
        assert stack.session is not None
        watch = GripperWatch(stack.session, hand)
        runner.start()
        r = Rig(stack, HandClient(stack.session, hand), watch, hal, model, emulator, start_emulator)
        try:
            yield r
        finally:
            r.client.close()
            runner.stop()
            watch.close()
            r.emulator.stop()


def wait_ready(r: Rig, timeout: float = 15.0) -> None:
    r.watch.wait(lambda s: bool(s.names) and not fatal(s), timeout, "an activated gripper")
    count = r.watch.count  # and a few more clean states, so the commander has seen one too
    r.watch.wait(lambda s: r.watch.count > count + 20 and not fatal(s), timeout, "activated, still")
    r.watch.forget_faults()  # from here on, the faults seen are what happened after activation


def send_when_accepted(r: Rig, goal: GraspGoal, timeout: float = 10.0) -> str:
    """Send ``goal``, again while the commander has no news of the HAL yet (no_hal: the mesh still forming)."""
    end = time.monotonic() + timeout
    while True:
        try:
            return r.client.send(goal)
        except bus.RpcError as exc:
            if time.monotonic() > end or exc.code != ErrorCode.NO_HAL:  # the mesh still forming; faults are real
                raise
            time.sleep(0.05)


@pytest.mark.parametrize("gripper", ["2f85", "2f140"])
def test_activation_then_every_primitive_by_closure_and_a_pinch_by_aperture(tmp_path: Path, gripper: str) -> None:
    with rig(tmp_path, "rtu", gripper=gripper, activation_s=6.0) as r:
        knuckle = r.knuckle
        # During the activation: states carry the fatal fault, and a goal is refused, never sent.
        r.watch.wait(lambda s: any(f.code == "robotiq_not_activated" for f in s.faults), 10, "not activated")
        goal = GraspGoal("single_joint_multiple_tips_2", [knuckle], closure=100.0)
        for _ in range(200):  # until the commander has news of the HAL (no_hal before); activation takes 6 s
            with pytest.raises(bus.RpcError) as refused:
                r.client.send(goal)
            if refused.value.code != ErrorCode.NO_HAL:
                break
            time.sleep(0.02)
        assert refused.value.code == ErrorCode.HAL_FAULT and "robotiq_not_activated" in refused.value.message
        wait_ready(r)
        log = r.emulator.commands()
        assert [regs for _, regs in log[:2]] == [Command().registers(), Command(activate=True).registers()]
        activation_started = log[1][0]
        motion = log[2:]
        assert all(Command.from_registers(regs).go for _, regs in motion), (log[:6], r.hal.errors)
        assert all(t >= activation_started + 6.0 for t, _ in motion), "a motion request before gSTA = 3"

        actions = r.client.actions().actions
        names = {a.name for a in actions}
        assert "single_joint_multiple_tips_2" in names and names & {"pinch_tight", "pinch_loose"}, names
        for action in actions:
            for closure in (100.0, 50.0, 0.0):
                result = r.grasp(GraspGoal(action.name, action.elements, closure=closure))
                assert result.status == GoalStatus.SUCCEEDED, (action.name, closure, result.reason, result.positions,
                                                               r.hal.status, r.hal.written[-1], r.hal.errors)
                target = action.targets[knuckle] * closure / 100.0
                assert abs(result.positions[knuckle] - target) < 0.02
        pinch = next(a for a in actions if a.name.startswith("pinch_"))  # tight or loose: the 2F-85's pads stop short
        result = r.grasp(GraspGoal(pinch.name, pinch.elements, aperture=0.040))  # the jaws to 40 mm
        assert result.status == GoalStatus.SUCCEEDED, result
        time.sleep(0.2)
        assert r.emulator.opening_mm() == pytest.approx(40.0, abs=1.0)


@pytest.mark.parametrize("gripper", ["2f85", "2f140"])
def test_an_object_is_held_with_effort_from_the_current(tmp_path: Path, gripper: str) -> None:
    with rig(tmp_path, "tcp", gripper=gripper, object_width=30.0) as r:
        wait_ready(r)
        knuckle = r.knuckle
        pinch = next(a for a in r.client.actions().actions if a.name.startswith("pinch_"))
        result = r.grasp(GraspGoal(pinch.name, pinch.elements, closure=100.0))
        assert result.status == GoalStatus.HOLDING_OBJECT, result
        assert r.emulator.opening_mm() == pytest.approx(30.0, abs=1.0)
        # The current rises for a few tens of ms after contact, to a level set by rFR; the state's effort is
        # gCU read at some moment between these two readings of the emulator's current.
        before = r.emulator.status()
        count = r.watch.count
        state = r.watch.wait(lambda s: r.watch.count > count + 2 and s.stalled == [knuckle], 2, "a held object")
        after = r.emulator.status()
        assert before.object == after.object == 2  # gOBJ: stopped by contact while closing
        assert before.current * 0.010 - 0.011 <= state.effort[0] <= after.current * 0.010 + 0.011  # A, from gCU
        assert state.effort[0] > 0.3
        assert result.efforts[knuckle] > 0.05
        result = r.grasp(GraspGoal(pinch.name, pinch.elements, closure=0.0))
        assert result.status == GoalStatus.SUCCEEDED and r.emulator.opening_mm() > 80


@pytest.mark.parametrize("link", ["rtu", "tcp"])
def test_link_cut_mid_goal_aborts_and_reconnects(tmp_path: Path, link: str) -> None:
    # A cut is seen at once (EIO on the pty, a reset TCP connection), whatever the timeouts.
    with rig(tmp_path, link) as r:
        wait_ready(r)
        results: list[tuple[float, object]] = []
        goal_id = r.client.send(GraspGoal("single_joint_multiple_tips_2", [r.knuckle], closure=100.0,
                                          max_velocity=0.2))
        waiter = threading.Thread(target=lambda: results.append((0.0, r.client.wait(goal_id, 10))))
        waiter.start()
        time.sleep(0.5)
        cut = time.monotonic()
        r.emulator.stop()  # killed: pty closed / TCP server gone
        waiter.join(10)
        arrived = time.monotonic()
        result = results[0][1]
        assert result is not None and result.status == GoalStatus.ABORTED, result  # type: ignore[attr-defined]
        assert LinkFault.LOST in result.reason  # type: ignore[attr-defined]
        lost_after = r.watch.first_seen[LinkFault.LOST] - cut
        assert lost_after < 0.2, f"link loss published {lost_after * 1e3:.0f} ms after the cut"
        assert arrived - cut < 0.5  # the result itself (includes this thread's wake-up on a loaded host)
        r.emulator = r.start_emulator()  # link back: a new gripper, not activated
        wait_ready(r)
        assert r.hal.reconnects >= 2
        goal = GraspGoal("single_joint_multiple_tips_2", [r.knuckle], closure=30.0)
        result = r.client.wait(send_when_accepted(r, goal), 20)
        assert result is not None and result.status == GoalStatus.SUCCEEDED, (result.reason if result else None)


def test_bad_frames_and_a_stalled_server_are_typed_and_limits_hold(tmp_path: Path) -> None:
    with rig(tmp_path, "rtu") as r:
        wait_ready(r)
        assert r.stack.session is not None
        # The HAL follows one commander's set-points; this test streams its own once the commander is gone.
        r.stack.stop("commander")
        time.sleep(0.5)
        pub = bus.MsgPublisher(r.stack.session, bus.KeySpace().hand(r.hal.hand).setpoint)
        seq = 0

        def setpoint(q: float) -> None:
            # A stream, as a commander sends one: the link thread writes whichever reference is current.
            nonlocal seq
            for _ in range(50):
                seq += 1
                pub.put(JointSetpoint(r.hal.hand, seq, time.time_ns(), [r.knuckle], [q]))
                time.sleep(0.002)

        expected = {"crc": LinkFault.CRC, "slave": LinkFault.TIMEOUT, "short": LinkFault.SHORT,
                    "garbage": LinkFault.GARBAGE, "exception": LinkFault.EXCEPTION}
        assert set(expected) == set(CORRUPTIONS)
        for i, mode in enumerate(CORRUPTIONS):
            setpoint(5.0 if i % 2 else -3.0)  # far outside the joint limits
            r.emulator.corrupt(mode, 1)
            r.watch.wait(lambda s, m=mode: expected[m] in {f.code for f in s.faults} or
                         (m == "slave" and LinkFault.WRONG_SLAVE in {f.code for f in s.faults}), 3, mode)
            time.sleep(0.15)  # good answers in between: two bad ones in a row would rightly be a lost link
        before = r.watch.count
        r.emulator.stall(True)
        r.watch.wait(lambda s: LinkFault.TIMEOUT in {f.code for f in s.faults}, 2, "a stalled server timing out")
        r.watch.wait(lambda s: LinkFault.LOST in {f.code for f in s.faults}, 2, "a stalled server as link lost")
        r.emulator.stall(False)
        wait_ready(r, 5)
        assert r.watch.count > before + 50  # the HAL loop kept publishing through all of it
        low, high = r.hal.count_band
        positions = {regs[1] & 0xFF for _, regs in r.emulator.commands()[2:]}
        assert positions and all(low <= p <= high for p in positions), (positions, r.hal.count_band)
        assert {low, high} <= positions  # both out-of-limit set-points reached the gripper, clamped
        pub.close()


def test_service_arguments() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for args in (["hal-robotiq"], ["hal-robotiq", "--port", "/nonexistent", "--model", "3f"], ["robotiq-emulator"],
                 ["hal-robotiq", "--tcp", "localhost:notaport"]):
        run = subprocess.run([sys.executable, "-m", "zee.cli", *args], env=env, capture_output=True, timeout=60)
        assert run.returncode == 2, (args, run.stderr[-400:])


def test_port_is_the_serial_device_or_the_seed_port() -> None:
    # `--port DEVICE` (the gripper's link) and `--port N` (every service's seed port) both work, together too.
    from services.hal_robotiq.service import parse_args

    args = parse_args(["--port", "/dev/ttyUSB0"])
    assert (args.device, args.port) == ("/dev/ttyUSB0", None)
    args = parse_args(["--port", "/dev/ttyUSB0", "--port", "7500"])
    assert (args.device, args.port) == ("/dev/ttyUSB0", 7500)
    args = parse_args(["--port", "7501", "--device", "ttyS1"])
    assert (args.device, args.port) == ("ttyS1", 7501)
    args = parse_args(["--tcp", "localhost:502", "--port", "7502"])
    assert (args.device, args.port, args.tcp) == (None, 7502, ("localhost", 502))
    for bad in (["--port", "7500"], ["--port", "/dev/x", "--tcp", "localhost:502"],
                ["--port", "70000", "--device", "x"]):
        with pytest.raises(SystemExit) as exit_:
            parse_args(bad)
        assert exit_.value.code == 2, bad


def test_a_standalone_hal_joins_the_seed_named_by_port_on_the_device_named_by_port(tmp_path: Path) -> None:
    description, model = source("2f140")
    tty = tmp_path / "tty"
    emulator = EmulatorProcess(tmp_path, "2f140", tty, None, None, 0.3)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ZEE_CONNECT", "ZEE_MODE", "ZEE_LISTEN"))}
    try:
        with Stack(bus.free_port(), log_dir=tmp_path / "logs") as stack, \
                open(tmp_path / "hal.log", "ab") as log:
            hal = subprocess.Popen([sys.executable, "-m", "services.hal_robotiq.service", description,
                                    "--port", str(tty), "--port", str(stack.port),
                                    "--timeout", "0.2", "--lost-after", "0.5"],
                                   cwd=ROOT, env=env, stdout=log, stderr=log)
            try:
                stack.wait_ready(model.name, timeout=60, services=("hal",))
                stack.wait_controllable(model.name, timeout=60)  # states from the emulated gripper
            finally:
                hal.terminate()
                hal.wait(10)
    finally:
        emulator.stop()


@pytest.mark.parametrize("link", ["rtu", "tcp"])
def test_a_silent_gripper_is_link_lost_within_100_ms(tmp_path: Path, link: str) -> None:
    """Default timeouts, no Zenoh: from the moment the emulator stops answering to the fatal fault in sense()."""
    _, model = source_2f140()
    tty, port = tmp_path / "tty", bus.free_port()
    with RobotiqEmulator("2f140", rtu=tty if link == "rtu" else None,
                         tcp=("127.0.0.1", port) if link == "tcp" else None, activation_s=0.2) as emulator:
        target = Target(port=str(tty)) if link == "rtu" else Target(host="127.0.0.1", tcp_port=port)
        hal = RobotiqHal(HAND, model, RobotiqConfig(target=target, model="2f140"))
        hal.open()
        try:
            end = time.monotonic() + 10
            while not hal.ready and time.monotonic() < end:
                time.sleep(0.01)
            assert hal.ready
            delays = []
            for _ in range(3):
                clean = time.monotonic() + 5
                while any(f.fatal for f in hal.sense().faults) and time.monotonic() < clean:
                    time.sleep(0.01)  # a loaded host may have made a slow answer look like a loss: let it clear
                assert not any(f.fatal for f in hal.sense().faults)
                emulator.stall(True)
                stalled = time.monotonic()
                while LinkFault.LOST not in {f.code for f in hal.sense().faults}:
                    time.sleep(0.001)
                delays.append(time.monotonic() - stalled)
                emulator.stall(False)
                while LinkFault.LOST in {f.code for f in hal.sense().faults}:
                    time.sleep(0.005)
            # The budget is 100 ms; the best of three keeps one descheduling of this loaded host out of it.
            assert min(delays) < 0.1, f"link loss seen after {[round(d * 1e3) for d in delays]} ms"
        finally:
            hal.close()


def test_zee_demo_on_an_emulated_gripper(tmp_path: Path) -> None:
    """`zee demo URDF SRDF --hal robotiq-emulator`: every process its own, the gripper on a pty."""
    d = CORPUS / "robotiq_2f_140"
    if not d.is_dir():
        pytest.skip(f"hand corpus not found at {CORPUS}")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-m", "zee.cli", "demo", str(d / "robotiq_2f_140.urdf"),
                          str(d / "robotiq_2f_140.srdf"), "--hal", "robotiq-emulator", "--robotiq-model", "2f140",
                          "--no-record", "--port", str(bus.free_port())],
                         env=env, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    # Exit 0: every goal succeeded or held (a loaded host can freeze a process long enough to look like a stall).
    assert "rejected" not in run.stdout and "aborted" not in run.stdout
