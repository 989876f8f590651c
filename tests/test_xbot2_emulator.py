"""End-to-end tests: the XBot2 zmq_io emulator runs as a separate OS process and the client talks
to it over real ZeroMQ sockets (tcp on 127.0.0.1 with ephemeral ports, and ipc in a temp dir).

Timing assertions use the server's own ``stamp`` and generous tolerances; everything that waits
polls for a condition with a deadline rather than sleeping a fixed time.
"""

from __future__ import annotations

import itertools
import json
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import zmq
from metronome import Metronome

from services.hal_heri import xbot2 as w
from services.hal_heri.xbot2.client import XBot2Client
from services.hal_heri.xbot2.endpoints import Endpoints
from services.hal_heri.xbot2.urdf_joints import xbot2_joint_order

pytestmark = pytest.mark.timeout(60)

HERI_DIR = Path(os.environ.get("ZEE_HANDS") or Path(__file__).resolve().parents[2] / "shared" / "hands") / "heri_II"
HERI_URDF = HERI_DIR / "heri_II.urdf"
# Spec §12.3: the XBot2 order derived from the URDF.
SPEC_ORDER = (
    "BASE__LFB1", "LFB1__LFP1_1", "LFP1_1__LFP1_2", "LFP1_2__LFP1_3",
    "BASE__LFB2", "LFB2__LFP2_1", "LFP2_1__LFP2_2", "LFP2_2__LFP2_3",
    "BASE__LFB3", "LFB3__LFP3_1", "LFP3_1__LFP3_2", "LFP3_2__LFP3_3",
    "BASE__SFB1", "SFB1__SFP1_1", "SFP1_1__SFP1_2",
    "motor_finger1", "motor_finger2", "motor_finger3", "motor_thumb",
)  # fmt: skip
V3B_HEALTH_KEYS = {
    "zmq_io_state_ok", "zmq_io_state", "safety_enabled", "filter_enabled", "filter_cutoff_hz",
    "safety_triggered", "state_last_publish_age_s",
}  # fmt: skip
VMAX = 1.0  # URDF velocity limit of every HERI II joint
K_DEFAULT = 1.9815  # emulator default stiffness (HERI II hand_info)

if not HERI_URDF.exists():  # the shared corpus lives beside the project, never inside it
    pytest.skip(f"HERI II description not found at {HERI_URDF}", allow_module_level=True)


class Emulator:
    """A running emulator process plus the endpoints from its ready line."""

    def __init__(self, proc: subprocess.Popen[str], ready: dict[str, object], stderr_path: Path) -> None:
        self.proc = proc
        self.ready = ready
        self.stderr_path = stderr_path
        self.endpoints = Endpoints(str(ready["state"]), str(ready["command"]), str(ready["service"]))

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None


def _cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.hal_heri.emulator", "--urdf", str(HERI_URDF), *args]


def _tcp_args() -> list[str]:
    return ["--protocol", "tcp", "--bind-host", "127.0.0.1", "--tcp-state-port", "0", "--tcp-cmd-port", "0",
            "--tcp-service-port", "0"]  # fmt: skip


def _ipc_args(directory: Path) -> list[str]:
    return ["--protocol", "ipc", "--ipc-state-path", str(directory / "state.ipc"),
            "--ipc-cmd-path", str(directory / "cmd.ipc"), "--ipc-service-path", str(directory / "rep.ipc")]  # fmt: skip


@contextmanager
def emulator(tmp_path: Path, *args: str, stop_signal: int = signal.SIGTERM) -> Iterator[Emulator]:
    stderr_path = tmp_path / f"emulator-{time.monotonic_ns()}.stderr"
    with stderr_path.open("w") as err:  # a file, not a pipe: a chatty child can never block on it
        proc = subprocess.Popen(_cmd(*args), stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        assert proc.stdout is not None
        readable, _, _ = select.select([proc.stdout], [], [], 10.0)
        line = proc.stdout.readline() if readable else ""
        assert line, f"emulator did not report ready; stderr:\n{stderr_path.read_text()}"
        ready = json.loads(line)
        assert ready["event"] == "ready"
        emu = Emulator(proc, ready, stderr_path)
        yield emu
        assert emu.alive(), f"emulator died; stderr:\n{emu.stderr()}"
    finally:
        if proc.poll() is None:
            proc.send_signal(stop_signal)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, f"exit code {proc.returncode}; stderr:\n{stderr_path.read_text()}"
    assert "Traceback" not in stderr_path.read_text()


@contextmanager
def connected(emu: Emulator, **kwargs: float) -> Iterator[XBot2Client]:
    client = XBot2Client(emu.endpoints, **kwargs)
    client.start()
    try:
        client.wait_for_state_stream(timeout_s=5.0)
        yield client
    finally:
        client.close()


def poll_until(
    client: XBot2Client,
    predicate: Callable[[w.StateMessage], bool],
    timeout_s: float,
    *,
    send: Callable[[], object] | None = None,
    every_s: float = 0.01,
) -> w.StateMessage:
    """Read states (optionally re-sending a command) until ``predicate`` holds."""
    deadline = time.monotonic() + timeout_s
    state = client.wait_state(1.0)
    while not predicate(state):
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout_s} s; last state seq {state.seq}")
        if send is not None:
            send()
        time.sleep(every_s)
        state = client.wait_state(1.0)
    return state


def command_applied(client: XBot2Client, positions: Mapping[str, float], **kwargs: float) -> w.StateMessage:
    """Stream a position command until the reference feedback (column 7) shows it; this also
    gets past ZeroMQ's slow-joiner loss of the first messages."""
    ids = [client.joint_index(n) for n in positions]
    wanted = np.array(list(positions.values()))
    return poll_until(
        client,
        lambda s: bool(np.allclose(s.pos_ref[ids], wanted)),
        3.0,
        send=lambda: client.send_positions(positions, **kwargs),  # type: ignore[arg-type]
    )


def raw_service(endpoint: str, payload: bytes, timeout_ms: int = 2000) -> bytes | None:
    """One raw REQ round trip, for requests the client would never build."""
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
    sock.connect(endpoint)
    try:
        sock.send(payload)
        return sock.recv()
    except zmq.Again:
        return None
    finally:
        sock.close(linger=0)


# ------------------------------------------------------------------------------------ pure


def test_xbot2_joint_order_of_heri_urdf() -> None:
    joints = xbot2_joint_order(HERI_URDF.read_text())
    assert tuple(j.name for j in joints) == SPEC_ORDER
    motor = joints[SPEC_ORDER.index("motor_thumb")]
    assert (motor.lower, motor.upper, motor.velocity) == (0.0, 2.0, 1.0)
    assert joints[SPEC_ORDER.index("LFB1__LFP1_1")].mimic_joint == "motor_finger1"


def _joint(name: str, parent: str, child: str, jtype: str = "revolute") -> str:
    limit = '<limit lower="-1" upper="1" effort="1" velocity="2"/>' if jtype == "revolute" else ""
    return f'<joint name="{name}" type="{jtype}"><parent link="{parent}"/><child link="{child}"/>{limit}</joint>'


def test_xbot2_joint_order_rules() -> None:
    # Pre-order depth first from the root; siblings in byte order (uppercase before lowercase);
    # fixed and floating joints skipped but their subtrees still walked.
    links = "".join(f'<link name="{n}"/>' for n in ("root", "b", "A", "a2", "Z", "A_c", "f", "f_c", "fl"))
    joints = "".join(
        [
            _joint("j_b", "root", "b"),
            _joint("j_A", "root", "A"),
            _joint("j_a2", "root", "a2"),
            _joint("j_Z", "root", "Z"),
            _joint("j_A_c", "A", "A_c"),
            _joint("j_fixed", "Z", "f", "fixed"),
            _joint("j_f_c", "f", "f_c"),
            _joint("j_float", "b", "fl", "floating"),
        ]
    )
    order = [j.name for j in xbot2_joint_order(f'<robot name="t">{links}{joints}</robot>')]
    assert order == ["j_A", "j_A_c", "j_Z", "j_f_c", "j_a2", "j_b"]


# ------------------------------------------------------------------------------------ process


@pytest.mark.process
def test_cli_help_and_bad_arguments(tmp_path: Path) -> None:
    out = subprocess.run(_cmd("--help"), capture_output=True, text=True, timeout=20)
    assert out.returncode == 0
    for flag in ("--protocol", "--tcp-state-port", "--ipc-cmd-path", "--period-ms", "--block", "--urdf"):
        assert flag in out.stdout
    for bad in (["--block", "no_such_joint=1.0"], ["--block", "motor_finger1"], ["--period-ms", "0"],
                ["--urdf", str(tmp_path / "missing.urdf")], ["--protocol", "udp"]):  # fmt: skip
        res = subprocess.run(_cmd(*bad), capture_output=True, text=True, timeout=20)
        assert res.returncode == 2, (bad, res.stderr)
        assert "Traceback" not in res.stderr and "error" in res.stderr, (bad, res.stderr)


@pytest.mark.process
def test_tcp_services_v3b(tmp_path: Path) -> None:
    with emulator(tmp_path, *_tcp_args()) as emu, connected(emu) as client:
        assert emu.endpoints.state.startswith("tcp://127.0.0.1:")
        assert client.joint_names == SPEC_ORDER
        assert client.imu_names == ()
        assert client.urdf == HERI_URDF.read_text()
        assert client.get_srdf() == HERI_URDF.with_suffix(".srdf").read_text()

        raw_health = client.call("health")
        assert set(raw_health) == V3B_HEALTH_KEYS  # V3b: exactly the trimmed field set
        health = client.get_health()
        assert health.zmq_io_state_ok and health.zmq_io_state == "Running"
        assert not health.safety_triggered and not health.safety_enabled
        assert 0.0 <= health.state_last_publish_age_s < 0.05  # served right after a publish
        assert health.is_healthy()

        with pytest.raises(w.ServiceFailedError, match="plugin_command is not permitted from the ZMQ client"):
            client.plugin_command("zmq_io", "stop")
        with pytest.raises(w.ServiceFailedError, match=r"missing or invalid 'command' field"):
            client.call("plugin_command", plugin="zmq_io")  # fields are validated before refusing
        with pytest.raises(w.ServiceFailedError, match="safety_restore is not permitted from the ZMQ client"):
            client.safety_restore()
        for removed in ("plugin_status", "safety_status", "state_stats", "cmd_stats", "status"):
            with pytest.raises(w.UnknownServiceError, match=f"unknown request type: {removed}"):
                client.call(removed)

        client.set_filter_frequency_hz(5.0, enabled=True)
        health = client.get_health()
        assert health.filter_enabled and health.filter_cutoff_hz == 5.0
        with pytest.raises(w.ServiceFailedError):
            client.set_filter_frequency_hz(-1.0)
        with pytest.raises(w.ServiceFailedError, match="missing or invalid 'cutoff_hz' field"):
            client.call("set_filter_frequency_hz", enabled=False)
        client.set_filter_frequency_hz(5.0, enabled=False)
        assert not client.get_health().filter_enabled

        reply = w.decode_reply(raw_service(emu.endpoints.service, b"{}") or b"")
        assert (reply.success, reply.message) == (False, "missing 'type' field in request")
        # Documented deviation: unparseable YAML gets a refusal rather than silence.
        reply = w.decode_reply(raw_service(emu.endpoints.service, b"{[ not yaml") or b"")
        assert not reply.success and "invalid request" in reply.message
        for hostile in (b"[" * 50_000, b"type: " + b"x" * 200_000, b"\xff\xfe\x00", b"- [a]\n"):
            # What is asserted is the refusal, not its speed: rejecting 50 000 nested "[" costs PyYAML ~1 s, and
            # well over the 2 s default on a loaded 2-core machine.
            reply = w.decode_reply(raw_service(emu.endpoints.service, hostile, timeout_ms=20_000) or b"")
            assert not reply.success
        assert client.get_health().is_healthy()  # the REP socket is still usable


@pytest.mark.process
def test_tcp_state_stream(tmp_path: Path) -> None:
    with emulator(tmp_path, *_tcp_args()) as emu, connected(emu) as client:
        states = []
        # A bare loop on the emulator's schedule (5 ms, resynchronised when over a period late) over the same
        # window: the pace a loop gets on this machine right now, however loaded.
        with Metronome(200, 0.6) as metronome:
            t_end = time.monotonic() + 0.6
            while time.monotonic() < t_end:
                states.append(client.wait_state(1.0))
            baseline = 1 / metronome.pace().rate_hz  # waits for its window to end (leaving the block kills it)
        seqs = np.array([s.seq for s in states])
        stamps = np.array([s.stamp for s in states])
        assert len(states) > 50
        assert np.all(np.diff(seqs) >= 1)  # CONFLATE may skip messages, never repeat or reorder
        period = (stamps[-1] - stamps[0]) / (seqs[-1] - seqs[0])
        # One message per 5 ms cycle: never faster; slower only as much as the bare loop was.
        assert 0.004 < period < max(0.0065, 1.3 * baseline), (period, baseline)
        last = states[-1]
        assert last.joints.shape == (19, 12) and last.imus.shape == (0, 10)
        np.testing.assert_array_equal(last.joints[:, 5:7], 0.0)  # never-written temperatures
        np.testing.assert_array_equal(last.pos_joint, 0.0)  # at rest, 0 is inside every limit
        np.testing.assert_allclose(last.stiff, K_DEFAULT)
        age = client.state_age_s()
        assert age is not None and 0.0 <= age < 0.1

        # latest_state() never blocks and never returns the same message twice.
        seen: list[int] = []
        none_count = 0
        for _ in range(200):
            state = client.latest_state()
            if state is None:
                none_count += 1
            else:
                seen.append(state.seq)
                assert client.last_state is state
        assert none_count > 0 and all(b > a for a, b in itertools.pairwise(seen))
        assert client.rejected_states == 0


@pytest.mark.process
def test_commands_move_joints_within_velocity_limits(tmp_path: Path) -> None:
    with emulator(tmp_path, *_tcp_args()) as emu, connected(emu) as client:
        i1, i2, i3 = (client.joint_index(n) for n in ("motor_finger1", "motor_finger2", "motor_finger3"))
        follower = client.joint_index("LFB1__LFP1_1")  # mimics motor_finger1, upper limit 0.56
        target = {"motor_finger1": 2.0, "motor_finger2": 0.5}
        samples = [command_applied(client, target)]
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            client.send_positions(target)  # a HAL re-sends well within the 1 s timeout
            samples.append(client.wait_state(1.0))
        pos = np.array([s.pos_joint for s in samples])
        stamps = np.array([s.stamp for s in samples])
        speed = np.abs(np.diff(pos, axis=0)) / np.diff(stamps)[:, None]
        assert speed.max() <= VMAX * 1.1, speed.max()  # URDF velocity limit respected
        last = samples[-1]
        assert last.pos_ref[i1] == 2.0 and last.pos_ref[i2] == 0.5
        assert 0.8 < last.pos_joint[i1] < 2.0  # about 1 s at 1 rad/s
        assert abs(last.vel_joint[i1] - VMAX) < 0.05 and abs(last.vel_motor[i1] - VMAX) < 0.05
        assert last.pos_joint[i2] == pytest.approx(0.5)  # reached, no overshoot
        assert last.pos_joint[i3] == 0.0 and last.pos_ref[i3] == 0.0  # untouched joint holds
        assert last.pos_joint[follower] == pytest.approx(min(last.pos_joint[i1], 0.56))
        assert abs(last.eff[i1]) < 0.05  # moving freely: no load

        # Past a joint limit the link stops at the limit and the servo effort builds up.
        limited = client.joint_index("BASE__LFB1")  # limits ±0.1
        state = poll_until(client, lambda s: s.pos_joint[limited] >= 0.1, 2.0,
                           send=lambda: client.send_positions({"BASE__LFB1": 0.5}))  # fmt: skip
        state = poll_until(client, lambda s: s.eff[limited] > K_DEFAULT * 0.4 - 1e-9, 2.0,
                           send=lambda: client.send_positions({"BASE__LFB1": 0.5}))  # fmt: skip
        assert state.pos_joint[limited] == pytest.approx(0.1)
        assert state.eff[limited] == pytest.approx(K_DEFAULT * 0.4, rel=0.05)


@pytest.mark.process
def test_blocked_motor_effort_rises(tmp_path: Path) -> None:
    with emulator(tmp_path, *_tcp_args(), "--block", "motor_finger1=0.4") as emu, connected(emu) as client:
        i1, i2 = client.joint_index("motor_finger1"), client.joint_index("motor_finger2")
        command_applied(client, {"motor_finger1": 0.6, "motor_finger2": 0.3})
        s1 = poll_until(client, lambda s: s.eff[i1] > K_DEFAULT * 0.19, 2.0,
                        send=lambda: client.send_positions({"motor_finger1": 0.6, "motor_finger2": 0.3}))  # fmt: skip
        assert s1.pos_joint[i1] == pytest.approx(0.4)  # stopped by the object
        assert s1.eff[i1] == pytest.approx(K_DEFAULT * 0.2, rel=0.05)  # stiffness × position error
        s1 = poll_until(client, lambda s: s.pos_joint[i2] >= 0.3 - 1e-9, 2.0)
        assert abs(s1.eff[i2]) < 1e-6  # the free motor at rest carries no load

        command_applied(client, {"motor_finger1": 1.2})
        s2 = poll_until(client, lambda s: s.eff[i1] > K_DEFAULT * 0.79, 2.0,
                        send=lambda: client.send_positions({"motor_finger1": 1.2}))  # fmt: skip
        assert s2.eff[i1] > s1.eff[i1]  # pushing further into the object: effort rises
        assert s2.pos_joint[i1] == pytest.approx(0.4)
        assert s2.vel_joint[i1] == pytest.approx(0.0)

        # With the STIFFNESS bit set, the commanded gain is the one that produces effort.
        mode = int(w.ControlMode.POS_IMPEDANCE)
        command_applied(client, {"motor_finger1": 1.2}, ctrl_mode=mode, stiffness=3.0)
        s3 = poll_until(client, lambda s: s.eff[i1] > 3.0 * 0.79, 2.0,
                        send=lambda: client.send_positions({"motor_finger1": 1.2}, mode, stiffness=3.0))  # fmt: skip
        assert s3.stiff[i1] == 3.0 and s3.eff[i1] == pytest.approx(3.0 * 0.8, rel=0.05)
        assert s3.pos_joint[i1] == pytest.approx(0.4)


@pytest.mark.process
def test_malformed_commands_are_ignored(tmp_path: Path) -> None:
    with emulator(tmp_path, *_tcp_args()) as emu, connected(emu) as client:
        i1, i2 = client.joint_index("motor_finger1"), client.joint_index("motor_finger2")
        command_applied(client, {"motor_finger1": 0.5})
        pub = zmq.Context.instance().socket(zmq.PUB)
        pub.connect(emu.endpoints.command)
        time.sleep(0.3)  # slow joiner: let this extra publisher's connection settle

        def command(ids: list[int], rows: list[list[float]], **kw: bool) -> bytes:
            msg = w.build_command(1, time.monotonic_ns(), 77, ids, rows, 1)
            return w.encode_command(msg, **kw)

        good = command([i2], [[1.0, 0, 0, 0, 0]])
        nan_row = command([i2], [[float("nan"), 0, 0, 0, 0]], allow_nonfinite=True)
        v2_header = b"\x00" * 16 + good[24:]  # the obsolete 16-byte header
        malformed = {
            "empty": b"",
            "short": good[:10],
            "header-only-but-says-1": good[:24],
            "one-byte-long": good + b"\x00",
            "v2": v2_header,
            "id=19": command([19], [[1.0, 0, 0, 0, 0]]),
            "id=-1": command([-1], [[1.0, 0, 0, 0, 0]]),
            "good-row-then-bad-id": command([i2, 99], [[1.0, 0, 0, 0, 0], [1.0, 0, 0, 0, 0]]),
            "nan": nan_row,
            "garbage": os.urandom(1000),
        }
        try:
            for name, payload in malformed.items():
                pub.send(payload)
                time.sleep(0.03)  # several cycles, so CONFLATE cannot hide the message
                state = client.wait_state(1.0)
                assert state.pos_ref[i2] == 0.0, name  # nothing applied, not even partly
                assert state.pos_ref[i1] == 0.5, name  # previous references stay
                assert emu.alive(), name
            assert client.get_health().is_healthy()
            pub.send(good)  # the same publisher still works once it sends something valid
            poll_until(client, lambda s: s.pos_ref[i2] == 1.0, 2.0, send=lambda: pub.send(good))
        finally:
            pub.close(linger=0)
        assert "command dropped" in emu.stderr()


@pytest.mark.process
def test_invalid_stream_prevents_timeout_quirk(tmp_path: Path) -> None:
    # §7.1 QUIRK: a cycle that receives an invalid command skips the timeout check. A 20 ms cycle
    # makes "a message in every cycle" robust against scheduling jitter of this test process.
    with emulator(tmp_path, *_tcp_args(), "--period-ms", "20") as emu, connected(emu) as client:
        i1 = client.joint_index("motor_finger1")
        command_applied(client, {"motor_finger1": 2.0})
        t_last_valid = time.monotonic()
        pub = zmq.Context.instance().socket(zmq.PUB)
        pub.connect(emu.endpoints.command)
        try:
            while time.monotonic() - t_last_valid < 1.6:
                pub.send(b"\x01\x02\x03")  # too short: dropped with an early return
                time.sleep(0.002)
            state = client.wait_state(1.0)
            assert state.pos_ref[i1] == 2.0  # still applied, 0.6 s past the 1 s timeout
        finally:
            pub.close(linger=0)
        # Once the invalid stream stops, the next cycles do check, and the timeout fires.
        state = poll_until(client, lambda s: s.pos_ref[i1] != 2.0, 1.0)
        assert state.pos_ref[i1] == pytest.approx(state.pos_joint[i1])


@pytest.mark.process
def test_safety_flag_hook(tmp_path: Path) -> None:
    with emulator(tmp_path, *_tcp_args()) as emu, connected(emu) as client:
        i1, i2 = client.joint_index("motor_finger1"), client.joint_index("motor_finger2")
        command_applied(client, {"motor_finger1": 2.0})
        poll_until(client, lambda s: s.pos_joint[i1] > 0.1, 2.0,
                   send=lambda: client.send_positions({"motor_finger1": 2.0}))  # fmt: skip
        emu.proc.send_signal(signal.SIGUSR1)  # test hook: latch XBot2's joint-safety flag
        deadline = time.monotonic() + 2.0
        while not client.get_health().safety_triggered:
            assert time.monotonic() < deadline
        health = client.get_health()
        assert not health.is_healthy()
        for _ in range(10):  # commands are ignored while the flag is set ...
            client.send_positions({"motor_finger1": 2.0, "motor_finger2": 1.0})
            time.sleep(0.01)
        a = client.wait_state(1.0)
        time.sleep(0.1)
        b = client.wait_state(1.0)
        assert b.pos_ref[i2] == 0.0
        assert b.pos_joint[i1] == a.pos_joint[i1] < 2.0  # ... the hand is frozen ...
        assert b.pos_ref[i1] == pytest.approx(b.pos_joint[i1])  # ... and control was released
        with pytest.raises(w.ServiceFailedError):
            client.safety_restore()  # V3b refuses; the flag stays
        assert client.get_health().safety_triggered
        emu.proc.send_signal(signal.SIGUSR2)  # local restore
        deadline = time.monotonic() + 2.0
        while client.get_health().safety_triggered:
            assert time.monotonic() < deadline
        command_applied(client, {"motor_finger2": 1.0})


@pytest.mark.process
def test_safety_enabled_latches_on_out_of_limit_reference(tmp_path: Path) -> None:
    with (
        emulator(tmp_path, *_tcp_args(), "--safety-enabled", stop_signal=signal.SIGINT) as emu,
        connected(emu) as client,
    ):
        assert client.get_health().safety_enabled
        deadline = time.monotonic() + 2.0
        while not client.get_health().safety_triggered:
            client.send_positions({"motor_thumb": 2.5})  # upper limit 2.0
            time.sleep(0.02)
            assert time.monotonic() < deadline
        state = client.wait_state(1.0)
        assert state.pos_ref[client.joint_index("motor_thumb")] == pytest.approx(0.0)  # released


@pytest.mark.process
def test_ipc_v3a_timeout_release_1ms(tmp_path: Path) -> None:
    ipc_dir = tmp_path / "ipc"
    ipc_dir.mkdir()
    args = (*_ipc_args(ipc_dir), "--period-ms", "1", "--flavour", "v3a", "--status-alias", "--strict-yaml",
            "--imu", "imu_b", "--imu", "imu_a")  # fmt: skip
    with emulator(tmp_path, *args) as emu:
        assert emu.endpoints.service == f"ipc://{ipc_dir / 'rep.ipc'}"
        assert (ipc_dir / "state.ipc").exists()
        with connected(emu) as client:
            assert client.joint_names == SPEC_ORDER
            assert client.imu_names == ("imu_a", "imu_b")
            state = client.wait_state(1.0)
            assert state.imus.shape == (2, 10)
            np.testing.assert_array_equal(state.quat_xyzw, [[0, 0, 0, 1]] * 2)
            assert state.lin_acc[0, 2] == pytest.approx(9.80665)
            first = client.wait_state(1.0)
            time.sleep(0.3)
            last = client.wait_state(1.0)
            period = (last.stamp - first.stamp) / (last.seq - first.seq)
            # ~1 kHz, well clear of the 5 ms default. A cycle's work (a state encoded and sent) is a good part of
            # a millisecond here, so a loaded host stretches this loop more than a bare one: 2.0 ms seen at load 5.
            assert 0.0008 < period < 0.0035, period

            # V3a extras, and the client-only 'status' alias.
            assert client.call("plugin_status", plugin="zmq_io") == {"state": "Running"}
            assert client.call("safety_status")["safety_triggered"] is False
            stats = client.call("state_stats")
            assert stats["publish_count"] == stats["last_seq"] + 1  # seq from 0, one per publish
            assert stats["last_seq"] >= last.seq and 0.0 <= stats["last_publish_age_s"] < 0.05
            assert w.parse_health(client.call("status")).zmq_io_state == "Running"
            # Strict mode reproduces the real server: malformed YAML is never answered ...
            assert raw_service(emu.endpoints.service, b"{[ broken", timeout_ms=300) is None
            # ... and the channel keeps serving afterwards.
            assert client.get_health().cmd_timeout_active is False

            i1 = client.joint_index("motor_finger1")
            # Beyond the 2.5 upper limit on purpose: pos_ref stays 5.0 until the release, while
            # the link is clamped, so "pos_ref changed" can only mean "released".
            command_applied(client, {"motor_finger1": 5.0})
            assert client.get_health().cmd_timeout_active is True
            t_keep = time.monotonic()
            while time.monotonic() - t_keep < 1.3:  # K = 0 keep-alives refresh the timeout
                client.send_keepalive()
                time.sleep(0.05)
            stats = client.call("cmd_stats")
            assert stats["timeout_active"] is True and stats["last_session_id"] == client.session_id
            moving = client.wait_state(1.0)
            assert moving.pos_ref[i1] == 5.0

            t_stop = time.monotonic()  # no more commands from here on
            state = poll_until(client, lambda s: s.pos_ref[i1] != 5.0, 2.0, every_s=0.002)
            released_after = time.monotonic() - t_stop
            assert 0.85 < released_after < 1.3, released_after  # the 1 s command timeout
            assert state.pos_ref[i1] == pytest.approx(state.pos_joint[i1])  # holds where it was
            assert state.pos_joint[i1] > moving.pos_joint[i1]  # it kept moving until the release
            health = client.get_health()
            assert health.cmd_timeout_active is False
            assert health.cmd_last_session_id == client.session_id
            assert health.cmd_last_recv_age_s is not None and health.cmd_last_recv_age_s > 0.85
            assert w.parse_health(client.call("status")).cmd_timeout_active is False
            time.sleep(0.1)
            assert client.wait_state(1.0).pos_joint[i1] == pytest.approx(state.pos_joint[i1])  # stopped
    assert not (ipc_dir / "state.ipc").exists()  # ipc files cleaned up on SIGTERM
    assert "released resources: command timeout" in emu.stderr()


def test_service_timeout_without_server(tmp_path: Path) -> None:
    client = XBot2Client(Endpoints.ipc(tmp_path / "a", tmp_path / "b", tmp_path / "c"), service_timeout_s=0.2)
    try:
        t0 = time.monotonic()
        with pytest.raises(w.ServiceTimeoutError):
            client.start()
        assert time.monotonic() - t0 < 1.0
        with pytest.raises(w.XBot2ProtocolError):
            client.latest_state()  # not started
    finally:
        client.close()
