"""The HAL base: the pure core directly, then a tiny HAL on real Zenoh (loopback, free ports)."""

from __future__ import annotations

import dataclasses
import gc
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh
from conftest import eventually
from metronome import Metronome

from schemas.messages import Fault, FaultCode, HalInfo, HandState, JointSetpoint, encode
from zee import bus
from zee.hal import DEFAULT_RATE_HZ, Hal, HalCore, HalRunner, JointLimit, LoopStats, Reference, Sensed, hal_info_key

pytestmark = pytest.mark.timeout(60)

HAND = "test-hand"
JOINTS = (
    JointLimit("j1", 0.0, 1.5, velocity=2.0, effort=1.0),
    JointLimit("j2", -0.5, 0.5, velocity=1.0, effort=0.5),
)
MS = 1_000_000


def sp(
    position: Sequence[float],
    names: Sequence[str] = ("j1", "j2"),
    seq: int = 0,
    goal_id: str | None = None,
    hand: str = HAND,
    **kw: list[float],
) -> JointSetpoint:
    return JointSetpoint(
        hand=hand, seq=seq, stamp_ns=time.time_ns(), goal_id=goal_id, names=list(names), position=list(position), **kw
    )




# =========================================================================== pure core


def test_joint_limits_are_validated() -> None:
    with pytest.raises(ValueError):
        JointLimit("j", 1.0, 0.0)
    with pytest.raises(ValueError):
        JointLimit("j", 0.0, math.inf)
    with pytest.raises(ValueError):
        JointLimit("j", 0.0, 1.0, velocity=0.0)
    with pytest.raises(ValueError):
        HalCore(HAND, [JOINTS[0], JOINTS[0]])
    with pytest.raises(bus.InvalidHandId):
        HalCore("a/b", JOINTS)


def test_core_clamps_every_reference_and_keeps_unnamed_joints() -> None:
    core = HalCore(HAND, JOINTS)
    assert core.reference(0) is None  # nothing to send before the hand was read
    core.hold_at([-3.0, 0.2])  # a measured pose outside the limits is clamped too
    ref = core.reference(0)
    assert ref is not None and ref.holding and ref.position.tolist() == [0.0, 0.2]

    assert core.accept(sp([3.0, -2.0], velocity=[10.0, -10.0], max_effort=[5.0, 0.1]), 1 * MS)
    ref = core.reference(1 * MS)
    assert ref is not None and not ref.holding
    assert ref.position.tolist() == [1.5, -0.5]
    assert ref.velocity.tolist() == [2.0, -1.0]
    assert ref.max_effort.tolist() == [1.0, 0.1]
    assert core.clamped == 2  # the initial pose and this set-point

    assert core.accept(sp([0.3], names=["j2"], seq=1), 2 * MS)  # partial: j1 keeps its reference
    ref = core.reference(2 * MS)
    assert ref is not None
    assert ref.position.tolist() == [1.5, 0.3] and ref.velocity.tolist() == [2.0, 0.0]
    with pytest.raises(ValueError):
        ref.position[0] = 9.0  # references are read-only


def test_core_rejects_foreign_and_unknown_and_drops_stale() -> None:
    core = HalCore(HAND, JOINTS)
    assert not core.accept(sp([0.1], names=["j1"]), 0)  # partial before any reading
    assert not core.accept(sp([0.1, 0.1], hand="other"), 0)
    assert not core.accept(sp([0.1, 0.1], names=["j1", "j9"]), 0)
    assert core.rejected == 3
    faults = core.state(None, 0).faults
    assert {f.code for f in faults} == {FaultCode.SETPOINT_REJECTED} and len(faults) == 3
    assert core.state(None, 0).faults == []  # events are reported once

    assert core.accept(sp([0.5, 0.0], seq=5, goal_id="g1"), 0)
    assert not core.accept(sp([0.9, 0.0], seq=4, goal_id="g1"), 0)  # reordered: older than seq 5
    assert core.stale == 1
    assert core.accept(sp([0.7, 0.0], seq=0, goal_id="g2"), 0)  # a new goal restarts its own sequence
    ref = core.reference(0)
    assert ref is not None and ref.position.tolist() == [0.7, 0.0] and ref.goal_id == "g2"


def test_core_watchdog_holds_last_reference_and_faults_once() -> None:
    core = HalCore(HAND, JOINTS, watchdog_s=0.1)
    core.hold_at([0.0, 0.0])
    assert core.accept(sp([1.0, 0.2], velocity=[0.5, 0.1]), 0)
    assert core.state(None, 0).faults == []
    ref = core.reference(100 * MS)  # exactly at the timeout: still driven
    assert ref is not None and not ref.holding
    ref = core.reference(101 * MS)
    assert ref is not None and ref.holding
    assert ref.position.tolist() == [1.0, 0.2] and ref.velocity.tolist() == [0.0, 0.0]
    assert [f.code for f in core.state(None, 0).faults] == [FaultCode.WATCHDOG]
    core.reference(500 * MS)
    assert core.state(None, 0).faults == []  # once per episode
    assert core.accept(sp([0.5, 0.0]), 600 * MS)  # set-points resume
    ref = core.reference(600 * MS)
    assert ref is not None and not ref.holding
    core.reference(800 * MS)
    assert [f.code for f in core.state(None, 0).faults] == [FaultCode.WATCHDOG]  # a new episode


def test_core_states_are_sequenced_and_valid_on_the_wire() -> None:
    core = HalCore(HAND, JOINTS)
    first = core.state(None, 10)
    assert (first.seq, first.names, first.position) == (0, [], [])
    sensed = Sensed(
        position=np.array([0.1, 0.2]),
        effort=[0.3, 0.4],
        faults=[Fault(code="overtemp", joint="j1", message="71 C")],
        stalled=["j2", "j2", "nope"],
    )
    core.check_sensed(sensed)
    st = core.state(sensed, 11, [Fault(code=FaultCode.MOVE_FAILED)])
    assert st.seq == 1 and st.position == [0.1, 0.2] and st.velocity == [] and st.effort == [0.3, 0.4]
    assert st.stalled == ["j2"]
    assert [f.code for f in st.faults] == ["move_failed", "overtemp"]
    assert msgspec.msgpack.decode(encode(st), type=HandState) == st  # passes wire validation
    with pytest.raises(ValueError):
        core.check_sensed(Sensed(position=[0.1]))
    with pytest.raises(ValueError):
        core.check_sensed(Sensed(position=[0.1, math.nan]))
    for bad in (Sensed([0.1, 0.2], velocity=[0.0, math.inf]), Sensed([0.1, 0.2], effort=[math.nan, 0.0])):
        with pytest.raises(ValueError, match="non-finite"):  # a sense fault, never a state readers refuse
            core.check_sensed(bad)


# =========================================================================== on Zenoh


class FollowerHal(Hal):
    """Joints reach the reference by the next cycle; sense() and move() can be made to fail."""

    def __init__(self, **kw: float) -> None:
        super().__init__(HAND, JOINTS, **kw)
        self.q = [0.2, 0.0]
        self.refs: deque[Reference] = deque(maxlen=2000)
        self.fail_sense = threading.Event()
        self.fail_move = threading.Event()
        self.opened = self.closed = False

    def open(self) -> None:
        self.opened = True

    def close(self) -> None:
        self.closed = True

    def sense(self) -> Sensed:
        if self.fail_sense.is_set():
            raise OSError("encoder bus timeout")
        return Sensed(position=list(self.q), velocity=[0.0, 0.0], effort=[0.0, 0.0])

    def move(self, ref: Reference) -> None:
        if self.fail_move.is_set():
            raise RuntimeError("motor driver offline")
        self.refs.append(ref)
        self.q = ref.position.tolist()


class Client:
    """The test's side of the bus: collects states, publishes set-points."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.keys = bus.KeySpace().hand(HAND)
        self.states: deque[HandState] = deque(maxlen=3000)
        self.sub = bus.TypedSubscriber(session, self.keys.state, HandState, lambda m, _s: self.states.append(m))
        self.pub = bus.MsgPublisher(session, self.keys.setpoint)

    def last(self) -> HandState:
        return self.states[-1]

    def since(self, seq: int) -> list[HandState]:
        return [s for s in list(self.states) if s.seq > seq]

    def close(self) -> None:
        self.sub.close()
        self.pub.close()


@pytest.fixture
def client(port: int) -> Iterator[Client]:
    with bus.open_session(bus.peer_config([bus.loopback(port)])) as s:
        c = Client(s)
        try:
            yield c
        finally:
            c.close()


def run_hal(hal: FollowerHal, port: int) -> HalRunner:
    return HalRunner(hal, config=bus.peer_config(connect=[bus.loopback(port)]), space=bus.KeySpace()).start()


@pytest.fixture
def hal() -> FollowerHal:
    return FollowerHal()


@pytest.fixture
def runner(hal: FollowerHal, port: int, client: Client) -> Iterator[HalRunner]:
    # The HAL loop runs in this test process, whose heap holds hundreds of tests' models and catalogs by the
    # end of a suite: one full garbage collection of it paused the loop for 225 ms (a clean-clone run, quiet
    # machine). A HAL process of its own has no such heap; frozen, the old objects are not scanned again.
    gc.collect()
    gc.freeze()
    r = run_hal(hal, port)
    try:
        assert eventually(lambda: len(client.states) > 10), "no state arrived"
        yield r
    finally:
        r.stop()
        gc.unfreeze()


@pytest.mark.process
def test_state_stream_is_sequenced_and_at_rate(port: int, client: Client) -> None:
    # The HAL loop in a process of its own, as every HAL service runs: in this test process it shares the GIL
    # with the client's decoding, and under CPU hogs a preempted GIL holder cost it 1.5 ms of p50 jitter while
    # a bare loop in its own process kept 4 us.
    with HalProcess(port, HAND) as proc:
        assert eventually(lambda: len(client.states) > 10, timeout=30.0), "no state arrived"  # a process's start
        start_seq = client.last().seq
        with Metronome(DEFAULT_RATE_HZ, 2.0, zenoh_port=port) as bare:  # putting a sample each cycle, as the HAL
            time.sleep(2.0)  # the window
            pace = bare.pace()
        states = client.since(start_seq)
        st = proc.stop()
    assert proc.lines[:2] == ["START", "OPENED"] and proc.lines[-3] == "CLOSED", proc.lines
    seqs = [s.seq for s in states]
    # In order, never twice. A gap is a state the publisher dropped rather than block its loop (DROP congestion
    # control: a busy receiver costs samples, never the HAL's timing); the rate assertions below bound them.
    assert all(b > a for a, b in itertools.pairwise(seqs)), "reordered or repeated states in the stream"
    span_s = (states[-1].stamp_ns - states[0].stamp_ns) / 1e9
    rate = (len(states) - 1) / span_s
    assert all(s.hand == HAND and s.names == ["j1", "j2"] and not s.faults for s in states)
    print(
        f"state rate received {rate:.1f} Hz; loop {st.rate_hz:.1f} Hz, period jitter p50 {st.jitter_p50_us:.0f} us "
        f"p99 {st.jitter_p99_us:.0f} us max {st.jitter_max_us:.0f} us, work p99 {st.work_p99_us:.0f} us, "
        f"overruns {st.overruns}; a bare loop meanwhile: {pace}"
    )
    assert rate < 525 and st.rate_hz < 505  # never faster than asked
    # Absolute deadlines keep the mean rate exact; only overruns (a cycle over a period late, which a busy host
    # causes: the loop then skips the ticks it missed) drop cycles. So: the exact rate where the loop had none,
    # and in any case no more than 5 % below a bare loop of the same schedule in the same window.
    if st.overruns == 0:
        assert st.rate_hz > 490 and rate > 475, rate
    assert rate > 0.95 * pace.rate_hz and st.rate_hz > 0.95 * pace.rate_hz, (rate, st.rate_hz, pace)
    # Sleep-based, on two shared cores: no worse than a loop of the same schedule putting a sample on Zenoh each
    # cycle, in the same window (a bare loop's wake-ups are prompter on a busy host than those of a process whose
    # session threads wake each cycle: under a suite and CPU hogs, p50 850 us for the HAL against 1.7 us bare).
    assert st.jitter_p50_us < max(250, 3 * pace.jitter_p50_us)
    assert st.jitter_p99_us < max(5000, 3 * pace.jitter_p99_us)


@pytest.mark.process
def test_setpoints_are_clamped_to_joint_limits(hal: FollowerHal, runner: HalRunner, client: Client) -> None:
    client.pub.put(sp([3.0, -2.0], velocity=[10.0, -10.0], max_effort=[5.0, 5.0]))
    assert eventually(lambda: client.last().position == [1.5, -0.5])
    ref = hal.refs[-1]
    assert ref.velocity.tolist() == [2.0, -1.0] and ref.max_effort.tolist() == [1.0, 0.5]
    assert not any((r.position > [1.5, 0.5]).any() or (r.position < [0.0, -0.5]).any() for r in list(hal.refs))
    client.pub.put(sp([0.25], names=["j2"], seq=1))  # in range, partial
    assert eventually(lambda: client.last().position == [1.5, 0.25])
    assert runner.stats().clamped >= 1


@pytest.mark.process
def test_watchdog_holds_when_setpoints_stop(port: int, client: Client) -> None:
    hal = FollowerHal(watchdog_s=0.2)
    runner = run_hal(hal, port)
    try:
        assert eventually(lambda: len(client.states) > 10)
        for i in range(30):  # 0.3 s of set-points at 100 Hz, moving j1
            client.pub.put(sp([0.1 + 0.01 * i, 0.0], velocity=[1.0, 0.0], seq=i, goal_id="g"))
            time.sleep(0.01)
        last_put = time.time_ns()
        seq_at_stop = client.last().seq
        time.sleep(0.8)
        after = client.since(seq_at_stop)
        dog = [s for s in after if any(f.code == FaultCode.WATCHDOG for f in s.faults)]
        assert len(dog) == 1, "the watchdog fault is reported exactly once"
        delay_s = (dog[0].stamp_ns - last_put) / 1e9
        assert 0.15 < delay_s < 0.45, delay_s
        held = [s.position for s in after if s.stamp_ns > dog[0].stamp_ns]
        assert held and all(p == held[0] for p in held) and held[0][0] == pytest.approx(0.39)
        assert hal.refs[-1].holding and hal.refs[-1].velocity.tolist() == [0.0, 0.0]
        client.pub.put(sp([0.5, 0.0], seq=100, goal_id="g"))  # set-points resume
        assert eventually(lambda: client.last().position == [0.5, 0.0])
        assert not hal.refs[-1].holding
    finally:
        runner.stop()


@pytest.mark.process
def test_garbage_setpoints_are_counted_and_the_hal_keeps_running(
    hal: FollowerHal, runner: HalRunner, client: Client
) -> None:
    key = client.keys.setpoint
    s = client.session
    s.put(key, b"\xc1\x00 not msgpack")
    s.put(key, b'{"hand": "test-hand", "seq": "x"}', encoding=bus.JSON)  # wrong type
    s.put(key, encode(client.last()))  # a HandState is not a set-point (unknown fields)
    s.put(
        key,
        encode({"hand": HAND, "seq": 1, "stamp_ns": 1, "names": ["j1", "j2"], "position": [math.nan, 0.0]}),
    )  # NaN never reaches an actuator
    assert eventually(lambda: runner.stats().setpoint_garbage == 4)
    seq = client.last().seq
    assert eventually(lambda: client.last().seq > seq + 50)  # still publishing
    client.pub.put(sp([0.1, 0.1], hand="other-hand"))  # valid, but for someone else
    assert eventually(lambda: any(f.code == FaultCode.SETPOINT_REJECTED for st in client.since(seq) for f in st.faults))
    client.pub.put(sp([0.7, 0.1]))
    assert eventually(lambda: client.last().position == [0.7, 0.1])
    st = runner.stats()
    assert (st.setpoint_garbage, st.setpoints_rejected, st.setpoints_applied) == (4, 1, 1)


@pytest.mark.process
def test_exceptions_in_move_and_sense_become_faults(hal: FollowerHal, runner: HalRunner, client: Client) -> None:
    hal.fail_move.set()
    seq = client.last().seq
    assert eventually(lambda: len(client.since(seq)) > 20)
    failing = client.since(seq)[5:]
    assert all(
        [(f.code, f.message) for f in st.faults] == [("move_failed", "RuntimeError: motor driver offline")]
        for st in failing
    )
    hal.fail_move.clear()
    hal.fail_sense.set()
    seq = client.last().seq
    assert eventually(lambda: len(client.since(seq)) > 20)
    failing = client.since(seq)[5:]
    assert all([f.code for f in st.faults] == ["sense_failed"] for st in failing)
    assert all(st.position == [0.2, 0.0] for st in failing)  # last good reading, flagged by the fault
    hal.fail_sense.clear()
    seq = client.last().seq
    assert eventually(lambda: len(client.since(seq)) > 20)
    assert not any(st.faults for st in client.since(seq)[5:])
    st = runner.stats()
    assert st.move_failures > 0 and st.sense_failures > 0


@pytest.mark.process
def test_hal_is_present_while_it_runs(port: int, client: Client) -> None:
    with bus.PresenceWatcher(client.session, bus.KeySpace()) as watch:
        runner = run_hal(FollowerHal(), port)
        try:
            assert watch.wait(HAND, timeout=3.0)
        finally:
            runner.stop()
        assert watch.wait(HAND, alive=False, timeout=2.0)


@pytest.mark.process
def test_hal_info_tells_kind_rate_joints_and_its_session(hal: FollowerHal, runner: HalRunner, client: Client) -> None:
    def ask() -> list[zenoh.Reply]:
        return [r for r in client.session.get(hal_info_key(client.keys), timeout=1.0) if r.ok is not None]

    assert eventually(lambda: bool(ask()))
    reply = ask()[0].ok
    info = bus.decode_payload(reply.payload.to_bytes(), HalInfo, reply.encoding)
    assert (info.hand, info.rate_hz, info.joints) == (HAND, hal.rate_hz, [j.name for j in hal.joints])
    assert info.session in {str(zid) for zid in client.session.info.peers_zid()}  # the HAL's own session


HAL_PROCESS = textwrap.dedent(
    """
    import dataclasses, json, sys
    from zee import bus
    from zee.hal import Hal, HalRunner, JointLimit, Sensed

    class Follower(Hal):  # joints reach the reference by the next cycle
        def open(self):
            self.q = [0.0 for _ in self.joints]
            print("OPENED", flush=True)

        def close(self):
            print("CLOSED", flush=True)

        def sense(self):
            return Sensed(position=list(self.q))

        def move(self, ref):
            self.q = ref.position.tolist()

    port, hand, joints = int(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
    runner = HalRunner(Follower(hand, [JointLimit(**j) for j in joints]),
                       config=bus.peer_config(connect=[bus.loopback(port)]))
    print("START", flush=True)
    code = runner.serve()
    print(json.dumps(dataclasses.asdict(runner.stats())), flush=True)
    print("EXITED", flush=True)
    sys.exit(code)
    """
)


class HalProcess:
    """A follower HAL of ``JOINTS`` served by a process of its own until :meth:`stop` (SIGTERM)."""

    def __init__(self, port: int, hand: str) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("ZEE_")}
        env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
        joints = json.dumps([dataclasses.asdict(j) for j in JOINTS])
        self.proc = subprocess.Popen([sys.executable, "-c", HAL_PROCESS, str(port), hand, joints],
                                     stdout=subprocess.PIPE, text=True, env=env)
        self.lines: list[str] = []

    def __enter__(self) -> HalProcess:
        return self

    def stop(self) -> LoopStats:
        """SIGTERM, then the process's loop statistics; it must exit 0 promptly (no hang: its session closed)."""
        self.proc.send_signal(signal.SIGTERM)
        out, _ = self.proc.communicate(timeout=10.0)
        assert self.proc.returncode == 0, out
        self.lines = out.splitlines()
        return LoopStats(**json.loads(self.lines[-2]))

    def __exit__(self, *_exc: object) -> None:
        self.proc.kill()
        self.proc.wait(5)


@pytest.mark.process
def test_hal_process_serves_until_sigterm_and_exits_cleanly(port: int, client: Client) -> None:
    with HalProcess(port, "proc-hand") as proc, bus.PresenceWatcher(client.session, bus.KeySpace()) as watch:
        assert watch.wait("proc-hand", timeout=10.0)
        proc.stop()
        assert watch.wait("proc-hand", alive=False, timeout=2.0)
    assert proc.lines[0] == "START" and proc.lines[-1] == "EXITED"
