"""hal_heri over real sockets: the XBot2 emulator (or a hand-written bad server) in ZeroMQ, real Zenoh
sessions on loopback with explicit endpoints, services as separate OS processes where it matters.

The emulator's state stream is also read by a passive observer (a SUB socket that never commands), so
the tests see what the server actually applied: the ``pos_ref`` column is the reference feedback (§4.4).
Everything that waits polls for a condition with a deadline.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh
import zmq
from conftest import CORPUS, eventually, seeded_catalogs
from statewatch import StateWatch

from schemas import ActionCatalog
from schemas.catalog import InnerAction, TimedStep, Trig
from schemas.custom import ComposedDefinition, Defined, DefinitionRequest, TimedDefinition
from schemas.messages import (
    GoalAccepted,
    GoalResult,
    GoalStatus,
    GraspGoal,
    HandState,
    JointSetpoint,
    decode,
)
from services.commander.core import completion_tolerance
from services.hal_heri import xbot2 as w
from services.hal_heri.config import HeriConfig
from services.hal_heri.faults import HeriFault
from services.hal_heri.hal import HeriHal
from services.hal_heri.xbot2.client import XBot2Client
from services.hal_heri.xbot2.endpoints import Endpoints
from services.hal_heri.xbot2.heri_ii import HERI_MOTOR_STIFFNESS
from zee import bus
from zee.hal import HalRunner, Reference
from zee.model.hand import HandModel

pytestmark = [pytest.mark.process, pytest.mark.timeout(60)]

ROOT = Path(__file__).resolve().parents[1]
HERI_DIR = CORPUS / "heri_II"
URDF, SRDF = HERI_DIR / "heri_II.urdf", HERI_DIR / "heri_II.srdf"
if not URDF.exists():
    pytest.skip(f"HERI II description not found at {URDF} (set ZEE_HANDS)", allow_module_level=True)

MODEL = HandModel(URDF, SRDF)
MOTORS = list(MODEL.actuated)  # motor_finger1..3, motor_thumb
HAND = "heri"
ENV_KEYS = ("ZEE_ZENOH_CONFIG", "ZEE_MODE", "ZEE_CONNECT", "ZEE_LISTEN", "ZEE_PREFIX")




def codes(state: HandState) -> set[str]:
    return {f.code for f in state.faults}


def child_env(zenoh_port: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ENV_KEYS}
    env["ZEE_CONNECT"] = bus.loopback(zenoh_port)  # every process joins the test's session
    env["PYTHONUNBUFFERED"] = "1"
    return env


# ------------------------------------------------------------------------------------------ processes


@dataclass
class Proc:
    proc: subprocess.Popen[str]
    stderr_path: Path

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 5.0) -> int:
        if self.proc.poll() is None:
            with suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGCONT)  # a stopped process cannot handle SIGTERM
                self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def spawn(tmp_path: Path, name: str, args: Sequence[str], env: dict[str, str] | None = None) -> Proc:
    stderr_path = tmp_path / f"{name}-{time.monotonic_ns()}.stderr"
    with stderr_path.open("w") as err:  # a file, not a pipe: a chatty child never blocks on it
        proc = subprocess.Popen(
            [sys.executable, *args], stdout=subprocess.PIPE, stderr=err, text=True, cwd=ROOT, env=env
        )
    return Proc(proc, stderr_path)


@dataclass
class Emulator(Proc):
    endpoints: Endpoints = field(default_factory=Endpoints.ipc)
    ports: tuple[int, int, int] = (0, 0, 0)  # state, cmd, service


def start_emulator(tmp_path: Path, *extra: str, ports: tuple[int, int, int] = (0, 0, 0)) -> Emulator:
    args = [
        "-m",
        "services.hal_heri.emulator",
        "--urdf",
        str(URDF),
        "--protocol",
        "tcp",
        "--bind-host",
        "127.0.0.1",
        "--tcp-state-port",
        str(ports[0]),
        "--tcp-cmd-port",
        str(ports[1]),
        "--tcp-service-port",
        str(ports[2]),
        *extra,
    ]
    p = spawn(tmp_path, "emulator", args)
    assert p.proc.stdout is not None
    readable, _, _ = select.select([p.proc.stdout], [], [], 10.0)
    line = p.proc.stdout.readline() if readable else ""
    assert line, f"emulator not ready; stderr:\n{p.stderr()}"
    ready = json.loads(line)
    ep = Endpoints(ready["state"], ready["command"], ready["service"])
    bound = tuple(int(e.rsplit(":", 1)[1]) for e in (ep.state, ep.command, ep.service))
    return Emulator(p.proc, p.stderr_path, ep, bound)  # type: ignore[arg-type]


def hal_service_args(emu: Emulator, hand: str = HAND, *extra: str) -> list[str]:
    state, cmd, service = emu.ports
    return [
        "-m",
        "services.hal_heri.service",
        "--hand",
        hand,
        "--urdf",
        str(URDF),
        "--srdf",
        str(SRDF),
        "--protocol",
        "tcp",
        "--remote-ip",
        "127.0.0.1",
        "--state-port",
        str(state),
        "--cmd-port",
        str(cmd),
        "--service-port",
        str(service),
        *extra,
    ]


@contextmanager
def running(*procs: Proc) -> Iterator[None]:
    try:
        yield
    finally:
        for p in reversed(procs):
            p.stop()
    for p in procs:
        assert "Traceback" not in p.stderr(), p.stderr()


# ------------------------------------------------------------------------------------------ observers


class Observer:
    """A passive SUB on the emulator's state stream (newest message only, like any XBot2 client)."""

    def __init__(self, endpoint: str, joints: int = 19) -> None:
        self.ctx = zmq.Context()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.CONFLATE, 1)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(endpoint)
        self.joints = joints

    def state(self, timeout: float = 2.0) -> w.StateMessage:
        if not self.sub.poll(int(timeout * 1000)):
            raise AssertionError("no state from the emulator")
        return w.decode_state(self.sub.recv(), expected_joints=self.joints)

    def close(self) -> None:
        self.sub.close(linger=0)
        self.ctx.term()

    def __enter__(self) -> Observer:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def pos(state: HandState, joint: str) -> float:
    return state.position[state.names.index(joint)]


class Streamer:
    """Publishes set-points at 100 Hz like a commander; ``target`` may be changed at any time."""

    def __init__(self, session: zenoh.Session, hand: str = HAND) -> None:
        self.pub = bus.MsgPublisher(session, bus.KeySpace().hand(hand).setpoint)
        self.hand = hand
        self.target: dict[str, float] | None = None
        self.seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            target = self.target
            if target is None:
                continue
            self.seq += 1
            self.pub.put(
                JointSetpoint(
                    hand=self.hand,
                    seq=self.seq,
                    stamp_ns=time.time_ns(),
                    names=list(target),
                    position=list(target.values()),
                )
            )

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.pub.close()


@pytest.fixture
def zsession() -> Iterator[tuple[zenoh.Session, int]]:
    port = bus.free_port()
    with bus.open_session(bus.peer_config([bus.loopback(port)])) as session:
        yield session, port


@contextmanager
def hal_in_process(hal: HeriHal, port: int) -> Iterator[HalRunner]:
    runner = HalRunner(hal, config=bus.peer_config([bus.loopback(0)], [bus.loopback(port)]), space=bus.KeySpace())
    runner.start()
    try:
        yield runner
    finally:
        runner.stop()


@contextmanager
def watching(session: zenoh.Session, hand: str = HAND) -> Iterator[tuple[StateWatch, Streamer]]:
    watch, streamer = StateWatch(session, hand), Streamer(session, hand)
    try:
        yield watch, streamer
    finally:
        streamer.close()
        watch.close()


def _names_from(emu: Emulator) -> tuple[str, ...]:
    client = XBot2Client(emu.endpoints, service_timeout_s=2.0)
    try:
        return client.get_joint_names()
    finally:
        client.close()


# =========================================================================================== tests


def test_state_setpoints_limits_and_safety(tmp_path: Path, zsession: tuple[zenoh.Session, int]) -> None:
    session, port = zsession
    emu = start_emulator(tmp_path)
    names = _names_from(emu)
    ids = [names.index(m) for m in MOTORS]
    hal = HeriHal(HAND, MODEL, HeriConfig(endpoints=emu.endpoints, health_period_s=0.2))
    with (
        running(emu),
        hal_in_process(hal, port) as runner,
        watching(session) as (watch, streamer),
        Observer(emu.endpoints.state) as obs,
    ):
        st = watch.wait(lambda s: len(s.names) == 19, 5.0, "a state with 19 joints")
        assert st.names[:4] == MOTORS
        assert sorted(st.names[4:]) == sorted(set(names) - set(MOTORS))  # the 15 passive + mimic joints
        assert len(st.velocity) == len(st.effort) == 19 and not st.faults

        streamer.target = {"motor_finger1": 0.4, "motor_finger2": 9.0, "motor_finger3": -1.0, "motor_thumb": 0.3}
        st = watch.wait(
            lambda s: abs(pos(s, "motor_finger1") - 0.4) < 2e-3 and abs(pos(s, "motor_thumb") - 0.3) < 2e-3,
            3.0,
            "motors at their set-points",
        )
        # Mimic followers are the model's non-linear couplings of the measured motor positions.
        full = MODEL.full_positions(np.array([pos(st, m) for m in MOTORS]))
        for k, joint in enumerate(MODEL.joints):
            assert pos(st, joint.name) == pytest.approx(full[k], abs=1e-9), joint.name
        assert pos(st, "LFP1_1__LFP1_2") > 0.1  # finger 1's phalanx really follows its motor

        # What the server applied: never outside the limits, out-of-range set-points at the limit.
        lower, upper = MODEL.lower, MODEL.upper
        for _ in range(40):
            s = obs.state()
            ref = s.pos_ref[ids]
            assert np.all(ref >= lower) and np.all(ref <= upper), ref
        assert ref[1] == 2.5 and ref[2] == 0.0  # 9.0 and -1.0 clamped
        assert np.all(s.stiff[ids] == HERI_MOTOR_STIFFNESS)

        # Joint safety latched by XBot2 (emulator hook) → typed fault from health; cleared → moves again.
        emu.proc.send_signal(signal.SIGUSR1)
        watch.wait(lambda s: HeriFault.SAFETY_TRIGGERED in codes(s), 2.0, "safety_triggered")
        streamer.target = {"motor_finger1": 0.1}
        watch.wait(lambda s: HeriFault.NOT_APPLIED in codes(s), 2.0, "references not applied while safety is on")
        assert abs(pos(watch.wait(lambda s: True, 1.0), "motor_finger1") - 0.4) < 2e-3  # frozen by safety
        emu.proc.send_signal(signal.SIGUSR2)
        watch.wait(lambda s: abs(pos(s, "motor_finger1") - 0.1) < 2e-3 and not s.faults, 3.0, "moving after clear")
    assert runner.sense_failures == 0 and runner.move_failures == 0


def test_move_clamps_and_refuses_bad_references(tmp_path: Path) -> None:
    """``move()`` itself, without the base in front of it: the last guard before the robot."""
    emu = start_emulator(tmp_path)
    hal = HeriHal(HAND, MODEL, HeriConfig(endpoints=emu.endpoints))
    names = _names_from(emu)
    ids = [names.index(m) for m in MOTORS]

    def ref(position: Sequence[float], velocity: Sequence[float] = (0, 0, 0, 0), effort: float = np.inf) -> Reference:
        return Reference(
            tuple(MOTORS), np.array(position, float), np.array(velocity, float), np.full(4, effort), None, 1, False
        )

    def drive(r: Reference, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            hal.sense()
            hal.move(r)
            time.sleep(0.002)

    with running(emu), Observer(emu.endpoints.state) as obs:
        hal.open()
        try:
            drive(ref([9.0, -4.0, 1.0, 7.0], [50.0, -50.0, 0.0, 0.0]), 0.3)
            s = obs.state()
            assert s.pos_ref[ids].tolist() == [2.5, 0.0, 1.0, 2.0]
            assert s.vel_ref[ids].tolist() == [1.0, -1.0, 0.0, 0.0]  # velocity limits of the URDF

            sent = hal.commands_sent
            drive(ref([np.nan, 0.0, 0.0, 0.0]), 0.05)
            assert hal.commands_sent == sent  # nothing at all was sent
            assert HeriFault.REFERENCE_INVALID in {f.code for f in hal.sense().faults}

            # An effort limit becomes a bound on how far the reference may lead the measured position.
            drive(ref([2.5, 0.0, 0.0, 0.0], effort=0.1 * HERI_MOTOR_STIFFNESS), 0.2)
            for _ in range(10):
                s = obs.state()
                lead = s.pos_ref[ids[0]] - s.pos_joint[ids[0]]
                assert -1e-9 <= lead <= 0.1 + 0.02, lead  # 0.02: the hand moves between HAL read and send
        finally:
            hal.close()


def test_command_timeout_pause_and_recover(tmp_path: Path, zsession: tuple[zenoh.Session, int]) -> None:
    """The HAL process is SIGSTOPped for 1.5 s: the server's 1 s command timeout releases the hand."""
    session, port = zsession
    emu = start_emulator(tmp_path)
    names = _names_from(emu)
    f1 = names.index("motor_finger1")
    hal = spawn(tmp_path, "hal", hal_service_args(emu, HAND, "--health-period", "0.2"), child_env(port))
    with running(emu, hal), watching(session) as (watch, streamer), Observer(emu.endpoints.state) as obs:
        watch.wait(lambda s: len(s.names) == 19, 8.0, "the HAL's first state")
        streamer.target = {"motor_finger1": 2.0}
        watch.wait(lambda s: pos(s, "motor_finger1") > 0.3, 3.0, "finger 1 moving")
        os.kill(hal.proc.pid, signal.SIGSTOP)
        paused = time.monotonic()
        try:
            released_at = None
            while time.monotonic() - paused < 3.0:
                s = obs.state()
                if s.pos_ref[f1] != 2.0:  # released: the reference became the measured position
                    released_at = time.monotonic() - paused
                    break
            assert released_at is not None, "the emulator never released the hand"
            assert 0.8 <= released_at <= 1.6, released_at  # 1 s after the last command, not before
            stopped_at = s.pos_joint[f1]
            assert 0.3 < stopped_at < 1.95  # the hand stopped mid-way
            time.sleep(0.1)
            assert obs.state().pos_joint[f1] == pytest.approx(stopped_at, abs=1e-9)
            assert "released resources: command timeout" in emu.stderr()
        finally:
            os.kill(hal.proc.pid, signal.SIGCONT)
        watch.wait(lambda s: HeriFault.COMMAND_TIMEOUT in codes(s), 3.0, "xbot2_command_timeout reported")
        # Recovered: the stream re-arms the server and set-points move the hand again.
        watch.wait(lambda s: abs(pos(s, "motor_finger1") - 2.0) < 2e-3, 5.0, "finger 1 reaching 2.0")
        streamer.target = {"motor_finger1": 1.5}
        watch.wait(lambda s: abs(pos(s, "motor_finger1") - 1.5) < 2e-3 and not s.faults, 5.0, "finger 1 back to 1.5")
        assert obs.state().pos_ref[f1] == 1.5


def test_emulator_killed_and_restarted(tmp_path: Path, zsession: tuple[zenoh.Session, int]) -> None:
    session, port = zsession
    emu = start_emulator(tmp_path)
    hal = HeriHal(HAND, MODEL, HeriConfig(endpoints=emu.endpoints, health_period_s=0.2))
    with hal_in_process(hal, port) as runner, watching(session) as (watch, streamer):
        try:
            watch.wait(lambda s: len(s.names) == 19 and not s.faults, 5.0, "a clean state")
            streamer.target = {"motor_finger1": 2.0}
            st = watch.wait(lambda s: pos(s, "motor_finger1") > 0.3, 3.0, "finger 1 moving")
            emu.proc.kill()  # mid-motion, no goodbye
            emu.proc.wait()
            st = watch.wait(lambda s: HeriFault.LOST in codes(s), 2.0, "xbot2_lost")
            frozen = pos(st, "motor_finger1")
            assert 0.3 < frozen < 2.0
            seq = st.seq
            st = watch.wait(lambda s: s.seq > seq + 50, 2.0, "the HAL still publishing")
            assert HeriFault.LOST in codes(st) and pos(st, "motor_finger1") == frozen  # last known, flagged

            emu = start_emulator(tmp_path, ports=emu.ports)  # a new server instance on the same ports
            streamer.target = {"motor_finger1": 0.5, "motor_thumb": 0.4}
            st = watch.wait(
                lambda s: (
                    abs(pos(s, "motor_finger1") - 0.5) < 2e-3
                    and abs(pos(s, "motor_thumb") - 0.4) < 2e-3
                    and not s.faults
                ),
                6.0,
                "set-points working on the new server",
            )
            assert hal.reconnects >= 1
            assert watch.seen.keys() >= {HeriFault.LOST}
        finally:
            emu.stop()
    assert runner.sense_failures == 0 and runner.move_failures == 0
    assert "Traceback" not in emu.stderr()


def test_service_help_and_bad_arguments() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "services.hal_heri.service", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 0 and "--remote-ip" in out.stdout and "ZEE_CONNECT" in out.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "services.hal_heri.service", "--state-port", "0"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert bad.returncode == 2 and "--state-port" in bad.stderr


# ------------------------------------------------------------------------------ a deliberately bad server

HERI_NAMES: tuple[str, ...] = tuple(j.name for j in MODEL.joints)  # any order: the HAL must use joint_names


class BadServer:
    """A hand-written XBot2 server whose replies and state bytes the test chooses.

    state_mode: ok | short | truncated | oversized | count | nan | silent | restart
    names_mode: ok | fail | missing;  health_mode: ok | fail | silent | garbage | safety
    """

    def __init__(self) -> None:
        self.ctx = zmq.Context()
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.bind("tcp://127.0.0.1:*")
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.bind("tcp://127.0.0.1:*")
        self.rep = self.ctx.socket(zmq.REP)
        self.rep.bind("tcp://127.0.0.1:*")
        self.service_endpoint = self.rep.getsockopt_string(zmq.LAST_ENDPOINT)
        self.endpoints = Endpoints(
            self.pub.getsockopt_string(zmq.LAST_ENDPOINT),
            self.sub.getsockopt_string(zmq.LAST_ENDPOINT),
            self.service_endpoint,
        )
        self.state_mode = "ok"
        self.names_mode = "ok"
        self.health_mode = "ok"
        self.names_calls = 0
        self.commands = 0
        self.seq = 1000
        self.joints = np.zeros((19, 12))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _state(self) -> bytes | None:
        mode = self.state_mode
        if mode == "silent":
            return None
        if mode == "restart":
            self.seq, self.state_mode = 0, "ok"
        self.seq += 1
        joints = self.joints
        if mode == "count":
            joints = joints[:18]
        elif mode == "nan":
            joints = joints.copy()
            joints[3, 0] = np.nan
        raw = w.encode_state(w.StateMessage(seq=self.seq, stamp=time.monotonic(), joints=joints))
        return {"short": raw[:10], "truncated": raw[:-8], "oversized": raw + b"\0" * 8}.get(mode, raw)

    def _reply(self, raw: bytes) -> bytes | None:
        kind = w.decode_request(raw).type
        if kind == "joint_names":
            self.names_calls += 1
            if self.names_mode == "fail":
                return w.encode_reply(False, "joint list not available")
            names = [n for n in HERI_NAMES if self.names_mode != "missing" or n != "motor_thumb"]
            return w.encode_reply(True, "", names)
        if kind == "imu_names":
            return w.encode_reply(True, "", [])
        if kind == "urdf":
            return w.encode_reply(True, "", "")
        if kind == "health":
            mode = self.health_mode
            if mode == "silent":
                return None
            if mode == "fail":
                return w.encode_reply(False, "health refused")
            if mode == "garbage":
                return b"{{{ not: yaml: ["
            return w.encode_reply(
                True,
                "",
                {
                    "zmq_io_state_ok": True,
                    "zmq_io_state": "Running",
                    "safety_enabled": False,
                    "filter_enabled": False,
                    "filter_cutoff_hz": 2.0,
                    "safety_triggered": mode == "safety",
                    "state_last_publish_age_s": 0.0001,
                },
            )
        return w.encode_reply(False, w.unknown_type_message(kind))

    def _run(self) -> None:
        while not self._stop.wait(0.005):
            with suppress(zmq.Again):
                while True:
                    self.sub.recv(zmq.NOBLOCK)
                    self.commands += 1
            state = self._state()
            if state is not None:
                self.pub.send(state)
            try:
                request = self.rep.recv(zmq.NOBLOCK)
            except zmq.Again:
                continue
            reply = self._reply(request)
            if reply is None:  # never answer: a REP socket must then be replaced to serve anyone again
                self.rep.close(linger=0)
                self.rep = self.ctx.socket(zmq.REP)
                # close() is asynchronous: the port is free only once ZeroMQ's I/O thread let it go.
                for _ in range(1000):
                    try:
                        self.rep.bind(self.service_endpoint)
                        break
                    except zmq.ZMQError:
                        time.sleep(0.001)
            else:
                self.rep.send(reply)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        for sock in (self.pub, self.sub, self.rep):
            sock.close(linger=0)
        self.ctx.term()


def test_protocol_errors_become_typed_faults(zsession: tuple[zenoh.Session, int]) -> None:
    session, port = zsession
    server = BadServer()
    server.names_mode = "fail"
    cfg = HeriConfig(
        endpoints=server.endpoints,
        health_period_s=0.1,
        service_timeout_s=0.3,
        event_hold_s=0.15,
        startup_wait_s=0.3,
        lost_after_s=0.4,
        reconnect_period_s=0.05,
    )
    hal = HeriHal(HAND, MODEL, cfg)
    try:
        with hal_in_process(hal, port) as runner, watching(session) as (watch, _):
            # Never read: no joints, and the fault is the typed one (the HAL raises with a `fault`).
            def never_read_with(code: str) -> Callable[[HandState], bool]:
                return lambda s: not s.names and any(f.code == code for f in s.faults)

            watch.wait(never_read_with(HeriFault.SERVICE_FAILED), 3.0, "joint_names refused")
            server.names_mode = "missing"
            watch.wait(never_read_with(HeriFault.JOINT_MISSING), 3.0, "motor_thumb missing from joint_names")
            server.names_mode = "ok"
            watch.wait(lambda s: len(s.names) == 19 and not s.faults, 3.0, "connected")
            failures = runner.sense_failures

            for mode, code in (
                ("short", HeriFault.STATE_SHORT),
                ("truncated", HeriFault.STATE_TRUNCATED),
                ("oversized", HeriFault.STATE_OVERSIZED),
                ("count", HeriFault.JOINT_COUNT_MISMATCH),
                ("nan", HeriFault.STATE_NON_FINITE),
            ):
                server.state_mode = mode
                watch.wait(lambda s, c=code: c in codes(s) and len(s.names) == 19, 2.0, f"{code} for {mode}")
                server.state_mode = "ok"
                watch.wait(lambda s, c=code: c not in codes(s), 2.0, f"{code} cleared")

            for mode, code in (
                ("fail", HeriFault.SERVICE_FAILED),
                ("silent", HeriFault.SERVICE_TIMEOUT),
                ("garbage", HeriFault.BAD_REPLY),
                ("safety", HeriFault.SAFETY_TRIGGERED),
            ):
                server.health_mode = mode
                watch.wait(lambda s, c=code: c in codes(s), 3.0, f"{code} for health {mode}")
                server.health_mode = "ok"
                watch.wait(lambda s, c=code: c not in codes(s), 3.0, f"{code} cleared")

            calls = server.names_calls
            server.state_mode = "restart"  # seq goes back: a new server → joint names re-read
            watch.wait(lambda s: HeriFault.RESTARTED in codes(s), 2.0, "xbot2_restarted")
            assert eventually(lambda: server.names_calls > calls, 2.0)
            watch.wait(lambda s: not s.faults, 3.0, "clean after the restart")

            server.state_mode = "silent"
            watch.wait(lambda s: HeriFault.STALE in codes(s), 2.0, "xbot2_stale")
            watch.wait(lambda s: HeriFault.LOST in codes(s), 2.0, "xbot2_lost")
            server.state_mode = "ok"
            watch.wait(lambda s: not s.faults, 3.0, "recovered")
            commands = server.commands
            assert eventually(lambda: server.commands > commands + 10, 2.0)  # commanding again

            cycles = runner.cycles
            assert eventually(lambda: runner.cycles > cycles + 50, 2.0)  # the loop never died
            assert runner.sense_failures == failures and runner.move_failures == 0  # no exception once read
    finally:
        server.close()


# ==================================================================================================
# END TO END (last): extractor + commander + hal_heri + emulator, each in its own OS process.
# ==================================================================================================


def test_end_to_end_every_trig_and_a_blocked_motor(tmp_path: Path, zsession: tuple[zenoh.Session, int]) -> None:
    session, port = zsession
    env = child_env(port)
    blocked_hand = "heri-blocked"
    emu = start_emulator(tmp_path)
    emu_blocked = start_emulator(tmp_path, "--block", "motor_finger1=1.2")
    procs = [
        emu,
        emu_blocked,
        spawn(
            tmp_path,
            "extractor",
            ["-m", "services.extractor.service", f"{HAND}={URDF},{SRDF}", f"{blocked_hand}={URDF},{SRDF}",
             "--catalogs", str(seeded_catalogs(tmp_path / "catalogs", {HAND: "heri_II", blocked_hand: "heri_II"}))],
            env,
        ),
        spawn(tmp_path, "commander", ["-m", "services.commander.service"], env),
        # 200 Hz: the rate of HERI's XBot2 thread (5 ms), and half the CPU of 500 Hz for two HALs.
        spawn(tmp_path, "hal", hal_service_args(emu, HAND, "--rate", "200"), env),
        spawn(tmp_path, "hal-blocked", hal_service_args(emu_blocked, blocked_hand, "--rate", "200"), env),
    ]
    results: dict[str, GoalResult] = {}
    cond = threading.Condition()

    def on_result(sample: zenoh.Sample) -> None:
        result = decode(sample.payload.to_bytes(), GoalResult)
        with cond:
            results[result.goal_id] = result
            cond.notify_all()

    def grasp(hand: str, finger: str) -> str:
        key = bus.KeySpace().hand(hand).rpc("grasp")
        end = time.monotonic() + 10.0
        while True:  # the commander needs the model, catalog and a first HAL state before it accepts
            try:
                goal = GraspGoal(action="trig", elements=[finger], closure=100.0)
                return bus.call(session, key, goal, GoalAccepted, timeout=3.0).goal_id
            except bus.RpcError as exc:
                if time.monotonic() > end or exc.code not in ("no_hal", "unknown_hand", "unavailable"):
                    raise
                time.sleep(0.1)

    def result_of(hand: str, goal_id: str, timeout: float) -> GoalResult:
        with cond:
            if cond.wait_for(lambda: goal_id in results, timeout):
                return results[goal_id]
        # A put can be lost while a link re-forms (a loaded host can stall every process past the
        # 1 s lease); the commander also serves finished results to a late `get`.
        for reply in session.get(bus.KeySpace().hand(hand).goal_result(goal_id), timeout=3.0):
            if reply.ok is not None:
                return decode(reply.ok.payload.to_bytes(), GoalResult)
        raise AssertionError(f"no result for {goal_id}")

    subs = [
        session.declare_subscriber(bus.KeySpace().hand(h).goals.replace("**", "*/result"), on_result)
        for h in (HAND, blocked_hand)
    ]
    watch = StateWatch(session, HAND)
    try:
        with running(*procs):
            # The commander declares itself alive for a hand once it holds its model and catalog;
            # asking the extractor before that can race its extraction.
            with (
                bus.PresenceWatcher(session, bus.KeySpace(), "commander") as commander,
                bus.PresenceWatcher(session, bus.KeySpace(), "hal") as hals,
            ):
                for h in (HAND, blocked_hand):
                    assert commander.wait(h, timeout=20.0), f"commander never ready for {h}"
                    assert hals.wait(h, timeout=10.0), f"no HAL alive for {h}"
            replies = list(session.get(bus.KeySpace().hand(HAND).catalog, timeout=5.0))
            ok = next(r.ok for r in replies if r.ok)
            catalog = bus.decode_payload(ok.payload.to_bytes(), ActionCatalog, ok.encoding)
            trigs = [a for a in catalog.actions if isinstance(a, Trig)]
            assert {t.elements[0] for t in trigs} == {"finger_1", "finger_2", "finger_3", "thumb"}

            blocked_goal = grasp(blocked_hand, "finger_1")  # runs while the other hand works
            for trig in trigs:
                goal_id = grasp(HAND, trig.elements[0])
                result = result_of(HAND, goal_id, 12.0)
                assert result.status == GoalStatus.SUCCEEDED, result
                for joint, target in trig.targets.items():
                    j = MODEL.joint[joint]
                    tol = completion_tolerance(j.type, j.lower, j.upper)
                    assert abs(result.error[joint]) <= tol, result
                    st = watch.wait(lambda s: True, 1.0)
                    assert abs(pos(st, joint) - target) <= tol, (joint, pos(st, joint), target)

            result = result_of(blocked_hand, blocked_goal, 12.0)
            assert result.status == GoalStatus.HOLDING_OBJECT, result
            assert abs(result.positions["motor_finger1"] - 1.2) < 0.01, result
            assert result.efforts["motor_finger1"] > 0.1, result  # pushing against the object
            st = watch.wait(lambda s: True, 1.0)
            assert not st.faults, st.faults
            for p in procs:
                assert p.alive(), p.stderr()
            # The HALs streamed commands every cycle, also while references stood still (the blocked
            # hand has held its grip for many seconds): the 1 s command timeout never fired.
            for e in (emu, emu_blocked):
                assert "released resources" not in e.stderr(), e.stderr()

            # The drill of the custom-actions issue, defined at run time, on the emulated hand: hold the
            # handle with two long fingers and the thumb, press the trigger, release it.
            define = bus.KeySpace().hand(HAND).rpc("define")
            fingers = (["finger_2"], ["finger_3"], ["thumb"])
            hold = ComposedDefinition("hold_handle", [InnerAction("trig", f) for f in fingers])
            steps = [TimedStep("hold_handle", [], 100.0, 0.0, 0.2), TimedStep("trig", ["finger_1"], 100.0, 0.2, 0.3),
                     TimedStep("trig", ["finger_1"], 0.0)]
            held = bus.call(session, define, DefinitionRequest(hold), Defined, timeout=5.0).action.targets
            bus.call(session, define, DefinitionRequest(TimedDefinition("drill", steps)), Defined, timeout=5.0)
            time.sleep(0.5)  # the commander takes the republished catalog
            key = bus.KeySpace().hand(HAND).rpc("grasp")
            release = bus.call(session, key, GraspGoal(action="trig", elements=["finger_1"], closure=0.0), GoalAccepted)
            result_of(HAND, release.goal_id, 12.0)
            drill = bus.call(session, key, GraspGoal(action="drill", closure=100.0), GoalAccepted).goal_id
            result = result_of(HAND, drill, 40.0)
            assert result.status in (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT), result
            assert [p.action for p in result.phases] == ["hold_handle", "trig", "trig"]
            assert abs(result.positions["motor_finger1"]) < 0.02  # trigger released at the end
            # The handle stays held: each motor at its target, which the catalog's Trigs give (a Trig stops
            # where its finger would enter the palm, so not necessarily at the motor's limit).
            for motor in ("motor_finger2", "motor_finger3", "motor_thumb"):
                assert result.positions[motor] > held[motor] - 0.1, (motor, result.positions[motor], held[motor])

            # XBot2 dies mid-goal: the HAL reports it as a fatal fault and the commander aborts the goal
            # with that reason; XBot2 comes back on the same ports and the next goal succeeds.
            slow = GraspGoal(action="trig", elements=["finger_2"], closure=0.0, max_velocity=0.3)  # it is closed
            goal_id = bus.call(session, key, slow, GoalAccepted, timeout=3.0).goal_id
            time.sleep(0.8)
            emu.stop(signal.SIGKILL)
            result = result_of(HAND, goal_id, 5.0)
            assert result.status == GoalStatus.ABORTED, result  # stale first, lost a little later
            assert result.reason.startswith(("hal fault xbot2_stale", "hal fault xbot2_lost")), result
            restarted = start_emulator(tmp_path, ports=emu.ports)
            try:
                # Reconnected: read again, and XBot2 applies what the HAL sends (no fault at all left).
                watch.wait(lambda s: bool(s.names) and not s.faults, 15.0, "reconnected")
                time.sleep(0.3)  # a few cycles of applied commands, as a user would see before the next goal
                again = result_of(HAND, grasp(HAND, "finger_2"), 15.0)
                assert again.status == GoalStatus.SUCCEEDED, again
            finally:
                restarted.stop()
    finally:
        watch.close()
        for sub in subs:
            sub.undeclare()
