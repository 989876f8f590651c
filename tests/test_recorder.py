"""The recorder and the log tools on real Zenoh sessions (loopback, explicit ports, no multicast) and real MCAP files.

Tests about processes run the recorder as its own OS process (``python -m zee.recorder record``); the others drive
:class:`zee.log.recorder.Recorder` or :class:`zee.log.writer.LogWriter` in-process.
"""

from __future__ import annotations

import argparse
import errno
import io
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zenoh
from conftest import dummy_stack, eventually
from mcap.reader import NonSeekingReader, make_reader

from schemas.hand import FingerInfo, HandInfo, JointInfo
from schemas.messages import GoalFeedback, GoalResult, GoalStatus, GraspGoal, HandState, JointSetpoint, encode
from schemas.recorder import Empty, RecorderStatus
from zee import bus
from zee.hal import Hal, HalRunner, JointLimit, Reference, Sensed
from zee.keys import message_type
from zee.log.cli import add_commands
from zee.log.dummy import GoalReplay, replay_against_dummy
from zee.log.export import export_json
from zee.log.files import LogError, log_files
from zee.log.goals import DEFAULT_TOLERANCE, RecordedGoal, compare_goals, recorded_goals, recorded_setpoints
from zee.log.info import format_info, log_info
from zee.log.layout import LIVELINESS_TOPIC
from zee.log.mcap import McapWriter
from zee.log.plot import plot_hand
from zee.log.reader import LogMessage, decode, iter_log
from zee.log.recorder import Recorder
from zee.log.replay import replay
from zee.log.schema import MESSAGE_TYPES_BY_NAME
from zee.log.writer import LogWriter, WriterOptions

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[1]
SPACE = bus.KeySpace()




def cli(argv: Sequence[str]) -> int:
    """Run our subcommands the way the zee CLI will (``add_commands`` on a fresh parser)."""
    parser = argparse.ArgumentParser(prog="zee")
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(list(argv))
    code: int = args.run(args)
    return code


def state(hand: str, seq: int, q: Sequence[float] = (0.0, 0.0), names: Sequence[str] = ("j0", "j1")) -> HandState:
    return HandState(hand=hand, seq=seq, stamp_ns=time.time_ns(), names=list(names), position=list(q))


class RecorderProcess:
    """``python -m zee.recorder record`` listening on ``port``; a session of the test talks to it."""

    def __init__(self, stack: ExitStack, output: Path, port: int, *extra: str) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("ZEE_")}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "zee.recorder", "record", "-o", str(output), "--listen", bus.loopback(port),
             *extra], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )
        stack.callback(self._cleanup)
        self.session = stack.enter_context(bus.open_session(bus.peer_config(connect=[bus.loopback(port)])))
        assert eventually(self._answers, timeout=15), "the recorder process did not come up"

    def _answers(self) -> bool:
        try:
            return self.status().recording
        except bus.RpcError:
            return False

    def status(self) -> RecorderStatus:
        return bus.call(self.session, SPACE.recorder("status"), Empty(), RecorderStatus, timeout=2.0)

    def interrupt(self) -> RecorderStatus:
        """SIGINT (a normal stop); returns the final status it prints."""
        self.proc.send_signal(signal.SIGINT)
        out, err = self.proc.communicate(timeout=20)
        assert self.proc.returncode == 0, err.decode()
        return msgspec.json.decode(out.splitlines()[-1], type=RecorderStatus)

    def _cleanup(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


class EchoHal(Hal):
    """Two joints that go where they are told at once."""

    def __init__(self, hand: str) -> None:
        super().__init__(hand, [JointLimit("j0", -1.0, 1.0), JointLimit("j1", -1.0, 1.0)], rate_hz=500.0)
        self.q = [0.1, -0.1]

    def sense(self) -> Sensed:
        return Sensed(position=list(self.q))

    def move(self, ref: Reference) -> None:
        self.q = [float(x) for x in ref.position]


def seqs_by_topic(paths: Sequence[Path], topics: set[str]) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {t: [] for t in topics}
    for m in iter_log(paths, topics=topics):
        out[m.topic].append(decode(m).seq)
    return out


# =========================================================================== pure parts


def test_message_type_follows_the_key_space() -> None:
    assert message_type("zee/h1/state") is HandState
    assert message_type("zee/h1/setpoint") is JointSetpoint
    assert message_type("zee/h1/goal/g-7/feedback") is GoalFeedback
    assert message_type("zee/h1/goal/g-7/result") is GoalResult
    assert message_type("zee/h1/goal/g-7/request") is GraspGoal
    assert message_type("zee/h1/model") is HandInfo
    assert message_type("zee/h1/catalog").__name__ == "ActionCatalog"
    for key in ("zee/h1/goal/g/other", "zee/h1/state/extra", "zee/h1", "other/h1/state", "zee/h1/alive/hal"):
        assert message_type(key) is None, key
    assert message_type("site/zee/h1/state", bus.KeySpace(prefix="site")) is HandState


def test_schemas_are_inlined_for_foxglove(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with LogWriter(path, options=WriterOptions(store="json")) as w:
        for t in MESSAGE_TYPES_BY_NAME.values():
            w._schema(t)  # register every schema the recorder can attach
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert {s.name for s in summary.schemas.values()} == set(MESSAGE_TYPES_BY_NAME)
    for s in summary.schemas.values():
        assert s.encoding == "jsonschema"
        assert b"$ref" not in s.data and b"$defs" not in s.data, s.name
        assert json.loads(s.data)["type"] == "object"


def test_log_writer_files_read_back_with_the_indexed_reader(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    with LogWriter(path, options=WriterOptions(chunk_size=4096)) as w:
        for i in range(500):
            assert w.write_sample("zee/h1/state", encode(state("h1", i)), "msgpack", 1_000 + i) == "ok"
        assert w.write_sample("zee/h1/state", b"\x93junk", "msgpack", 5_000) == "garbage"
        assert w.write_sample("zee/x/thing", b'{"any": [1, 2]}', "json", 5_001) == "untyped"
        w.write_liveliness("zee/h1/alive/hal", True, 5_002)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        counts = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
        assert counts == {"zee/h1/state": 500, "zee/h1/state/@garbage": 1, "zee/x/thing": 1, LIVELINESS_TOPIC: 1}
        assert len(summary.chunk_indexes) > 10  # small chunks really were cut
        # Time-range queries use the chunk and message indexes this writer produced.
        times = [m.log_time for _, _, m in reader.iter_messages(topics=["zee/h1/state"], starting_at=1_100,
                                                                  ending_before=1_110)]
        assert times == list(range(1_100, 1_110))
    with open(path, "rb") as f:
        assert sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages()) == 503


def test_rotation_by_size_keeps_every_part_self_contained(tmp_path: Path) -> None:
    model = hand_info("h1")
    with LogWriter(tmp_path / "r.mcap", options=WriterOptions(split_bytes=64 * 1024, chunk_size=8192)) as w:
        w.write_sample("zee/h1/model", encode(model), "msgpack", 10)
        for i in range(6000):
            w.write_sample("zee/h1/state", encode(state("h1", i, (i * 1e-3, i * 7e-4))), "msgpack", 1_000 + i)
            if i % 50 == 0:
                w.tick()
        files = w.files
    assert len(files) >= 3 and files[1].name == "r_001.mcap" and files[2].name == "r_002.mcap"
    for f in files:  # each part alone: finished, with the hand's model repeated
        info = log_info([f])
        assert not info.truncated
        assert info.channels["zee/h1/model"].count == 1
    info = log_info([tmp_path])  # the directory: parts in order
    assert info.channels["zee/h1/state"].count == 6000
    assert info.channels["zee/h1/state"].gaps == 0 and info.channels["zee/h1/state"].restarts == 0


class FullDisk(io.RawIOBase):
    """A file that takes ``room`` bytes and then fails every write with ENOSPC, as a full disk does."""

    def __init__(self, room: int) -> None:
        self.room, self.written = room, 0

    def writable(self) -> bool:
        return True

    def write(self, b: Any) -> int:
        n = len(b)
        if self.written + n > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.written += n
        return n


def test_a_failed_chunk_write_resets_the_chunk() -> None:
    """A chunk whose write failed is dropped (its messages counted), not kept growing for the next attempt."""
    disk = FullDisk(room=20_000)
    w = McapWriter(disk, chunk_size=4096)  # type: ignore[arg-type]
    cid = w.add_channel("zee/h1/state", "msgpack", 0, {})
    data = encode(state("h1", 0))
    failures = 0
    for i in range(2000):
        try:
            w.add_message(cid, i, i, i, data)
        except OSError:
            failures += 1
        assert w.tell() - disk.written < 4096 + 200, "the chunk kept growing after a failed write"
    assert failures > 10 and w.failed_messages > 1000
    assert w.message_count + w.failed_messages + w._chunk_messages == 2000


def test_the_key_limit_drops_new_keys_with_a_count(tmp_path: Path) -> None:
    with LogWriter(tmp_path / "k.mcap", options=WriterOptions(max_keys=3)) as w:
        outcomes = [w.write_sample(f"zee/h{i}/state", encode(state(f"h{i}", 0)), "msgpack", 10 + i) for i in range(5)]
        assert w.write_sample("zee/h0/state", encode(state("h0", 1)), "msgpack", 20) == "ok"  # a known key still is
    assert outcomes == ["ok", "ok", "ok", "dropped", "dropped"] and w.dropped_keys == 2


def test_rotation_prunes_the_oldest_logs_beyond_the_budget(tmp_path: Path) -> None:
    """Only the recorder's own logs count and go (oldest first); the file being written and other files stay."""
    mine = [tmp_path / f"zee-20260101-00000{k}.mcap" for k in range(3)]
    for k, p in enumerate(mine):
        p.write_bytes(b"x" * 400_000)
        os.utime(p, (1_000 + k, 1_000 + k))
    other = tmp_path / "keep-me.mcap"
    other.write_bytes(b"y" * 900_000)
    options = WriterOptions(split_bytes=64 * 1024, chunk_size=8192, budget_bytes=1 << 20)
    with LogWriter(tmp_path / "zee-20260102-000000.mcap", options=options) as w:
        assert w.pruned == mine[:1]  # 1.2 MB of old logs: the oldest goes at once
        names = [f"j{k}" for k in range(16)]
        for i in range(6000):
            q = [((i * 7919 + k * 104729) % 10007) / 10007 for k in range(16)]  # poorly compressible
            w.write_sample("zee/h1/state", encode(state("h1", i, q, names)), "msgpack", 1_000 + i)
            if i % 50 == 0:
                w.tick()
    assert len(w.files) >= 10
    assert w.pruned[:3] == [*mine, w.files[0]][:3]  # oldest first, then this recording's own first parts
    assert other.exists() and w.files[-1].exists() and all(not p.exists() for p in w.pruned)
    total = sum(p.stat().st_size for p in tmp_path.glob("zee-*.mcap"))
    assert total <= (1 << 20) + 2 * 64 * 1024  # the budget, give or take the part being written


# =========================================================================== the recorder process


class StreamingHand(threading.Thread):
    """A publisher "hand": HandState with seq at ``rate_hz`` from its own session until stopped.

    CongestionControl.BLOCK: Zenoh itself never drops, so whatever is missing from a log is the
    recorder's fault (HALs publish with DROP, which an overloaded host can make lose samples before
    any subscriber sees them; the recorder reports those as ``lost``).
    """

    def __init__(self, stack: ExitStack, port: int, hand: str, rate_hz: float = 500.0) -> None:
        super().__init__(name=f"hand-{hand}")
        self.hand, self.period = hand, 1.0 / rate_hz
        self.key = SPACE.hand(hand).state
        session = stack.enter_context(bus.open_session(bus.peer_config(connect=[bus.loopback(port)])))
        self.token = bus.declare_alive(session, SPACE.hand(hand).alive("hal"))
        self.pub = session.declare_publisher(self.key, encoding=bus.MSGPACK,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        self.published = 0
        self.halt = threading.Event()
        stack.callback(self.finish)

    def run(self) -> None:
        assert eventually(lambda: self.pub.matching_status, timeout=5), "the recorder never subscribed"
        next_t = time.monotonic()
        while not self.halt.is_set():
            self.pub.put(encode(state(self.hand, self.published, (self.published * 1e-3, 0.5))))
            self.published += 1
            next_t += self.period
            time.sleep(max(0.0, next_t - time.monotonic()))

    def finish(self) -> None:
        if self.halt.is_set():
            return
        self.halt.set()
        if self.is_alive():
            self.join()
        self.token.undeclare()


@pytest.mark.process
def test_zero_loss_under_a_normal_stop(tmp_path: Path, port: int) -> None:
    """K=4 hands at 500 Hz for 3 s through a recorder process stopped with SIGINT: every state is in the log."""
    hands = [f"hand{k}" for k in range(4)]
    with ExitStack() as stack:
        rec = RecorderProcess(stack, tmp_path / "run.mcap", port)
        streams = [StreamingHand(stack, port, h) for h in hands]
        for s in streams:
            s.start()
        time.sleep(3.0)
        for s in streams:
            s.finish()
        published = {s.key: s.published for s in streams}
        assert all(n > 1000 for n in published.values()), published  # ~1500 each at 500 Hz
        assert eventually(lambda: rec.status().messages >= sum(published.values()) + len(hands), timeout=10)
        final = rec.interrupt()
    assert not final.recording and final.dropped == 0 and final.lost == 0 and final.garbage == 0
    recorded = seqs_by_topic([tmp_path / "run.mcap"], set(published))
    for topic, n in published.items():
        assert recorded[topic] == list(range(n)), f"{topic}: {len(recorded[topic])} of {n}"
    info = log_info([tmp_path / "run.mcap"])
    assert not info.truncated
    alive = [decode(m) for m in iter_log([tmp_path / "run.mcap"], topics={LIVELINESS_TOPIC})]
    assert {(c.hand, c.service, c.alive) for c in alive} == {(h, "hal", a) for h in hands for a in (True, False)}
    for h in hands:
        c = info.channels[SPACE.hand(h).state]
        assert c.gaps == 0 and 400 < c.rate_hz < 600
        # log_time (receive) minus stamp_ns (publish): a clock or unit mix-up is off by far more than a loaded
        # host delays a sample (bench/record.py measures the latency itself)
        assert 0 < c.latency_ms["p50"] < 1000


@pytest.mark.process
def test_a_hal_is_recorded_from_its_first_state(tmp_path: Path, port: int) -> None:
    """A real HAL (the HAL base, DROP publisher) started after the recorder: recorded from seq 0, and every
    state after it either recorded or counted lost (a loaded host's DROP publisher sheds samples mid-stream)."""
    with ExitStack() as stack:
        rec = RecorderProcess(stack, tmp_path / "hal.mcap", port)
        runner = HalRunner(EchoHal("halx"), config=bus.peer_config(connect=[bus.loopback(port)]), space=SPACE)
        stack.callback(runner.stop)
        runner.start()
        time.sleep(1.0)
        runner.stop()
        n = runner.core.seq
        counts = [-1]  # every state put has arrived, or the count has settled for a second
        assert eventually(lambda: (counts.append(rec.status().messages), counts[-1] >= n or
                                   counts[-1] == counts[-2])[1], timeout=30, step=1.0), counts
        final = rec.interrupt()
    seqs = seqs_by_topic([tmp_path / "hal.mcap"], {SPACE.hand("halx").state})[SPACE.hand("halx").state]
    assert seqs[0] == 0 and all(b > a for a, b in itertools.pairwise(seqs)), seqs[:20]
    assert len(seqs) + final.lost == seqs[-1] + 1, (len(seqs), final.lost)  # every gap counted as lost
    assert len(seqs) >= 0.95 * n, (len(seqs), n)


@pytest.mark.process
def test_kill_9_leaves_a_readable_log_truncated_at_the_last_flush(tmp_path: Path, port: int,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "crash.mcap"
    sent: list[tuple[int, int]] = []  # (seq, wall time) of every state put
    stop = threading.Event()
    with ExitStack() as stack:
        rec = RecorderProcess(stack, log, port, "--flush-interval", "0.5", "--nice", "0")
        pub_session = stack.enter_context(bus.open_session(bus.peer_config(connect=[bus.loopback(port)])))
        pub = bus.MsgPublisher(pub_session, "zee/crash/state")

        def publish() -> None:
            seq = 0
            while not stop.is_set():
                pub.put(state("crash", seq))
                sent.append((seq, time.time_ns()))
                seq += 1
                time.sleep(0.002)

        thread = threading.Thread(target=publish)
        thread.start()
        stack.callback(thread.join)
        stack.callback(stop.set)
        time.sleep(2.6)
        killed_ns = time.time_ns()
        rec.proc.send_signal(signal.SIGKILL)
        rec.proc.wait(10)
        stop.set()
    info = log_info([log])
    assert info.truncated and info.files[0].error  # reported, not raised
    seqs = seqs_by_topic([log], {"zee/crash/state"})["zee/crash/state"]
    assert seqs == list(range(len(seqs))), "the readable part has no holes"
    last_ns = info.channels["zee/crash/state"].last_ns
    assert killed_ns - last_ns < 1_000_000_000, "more than the last second before the kill was lost"
    assert len(seqs) > 500
    sent_before_kill = sum(1 for _, t in sent if t < killed_ns - 1_000_000_000)
    assert len(seqs) >= sent_before_kill
    assert cli(["log", "info", str(log)]) == 0
    assert "TRUNCATED" in capsys.readouterr().out
    # export recovers it into a finished, indexed file
    fixed = tmp_path / "fixed.mcap"
    assert cli(["log", "export", str(log), "-o", str(fixed)]) == 0
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == info.messages


# =========================================================================== in-process recorder


@pytest.mark.process
def test_garbage_is_kept_raw_on_a_marked_channel_and_recording_goes_on(
    tmp_path: Path, pair: tuple[zenoh.Session, zenoh.Session]
) -> None:
    a, b = pair
    garbage = {
        "zee/g1/state": [b"\xde\xad\xbe\xef", b'{"hand": "g1", "seq": "one"}', encode(state("g1", 0))[:-3]],
        "zee/g1/setpoint": [b"\x00" * 16],
        "zee/g1/model": [b'{"not": "a model"}'],
        "zee/g1/goal/x1/result": [b"\xc1"],
        # a request must be a valid GraspGoal: exactly one of closure or aperture
        "zee/g1/goal/x1/request": [msgspec.msgpack.encode({"action": "trig", "closure": 10.0, "aperture": 0.01})],
    }
    with Recorder(a, tmp_path, space=SPACE) as rec:
        status = rec.start("garbage")
        assert status.recording and status.path == str(tmp_path / "garbage.mcap")
        time.sleep(0.3)
        b.put("zee/g1/state", encode(state("g1", 0)), encoding=bus.MSGPACK)
        for key, payloads in garbage.items():
            for p in payloads:
                b.put(key, p)
        b.put("zee/g1/state", encode(state("g1", 1)), encoding=bus.MSGPACK)
        b.put("zee/g1/state", msgspec.json.encode(state("g1", 2)), encoding=bus.JSON)
        expected = 3 + sum(len(p) for p in garbage.values())
        assert eventually(lambda: rec.status().messages >= expected, timeout=5)
        final = rec.stop()
    assert final.garbage == expected - 3 and final.errors == 0
    path = Path(final.path or "")
    by_topic: dict[str, list[LogMessage]] = {}
    for m in iter_log([path]):
        by_topic.setdefault(m.topic, []).append(m)
    for key, payloads in garbage.items():
        msgs = by_topic[key + "/@garbage"]
        assert [m.data for m in msgs] == payloads
        assert all(m.garbage and m.channel.metadata["zee.key"] == key for m in msgs)
        assert msgs[0].channel.metadata["zee.expected"] == message_type(key).__name__  # type: ignore[union-attr]
    assert [decode(m).seq for m in by_topic["zee/g1/state"]] == [0, 1, 2]
    assert log_info([path]).garbage == expected - 3


@pytest.mark.process
def test_control_queryables_and_latched_history(tmp_path: Path, pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    model_pub = bus.declare_latched_publisher(b, "zee/l1/model")
    model_pub.put(encode(hand_info("l1")))  # published before any recorder exists
    rec = Recorder(a, tmp_path / "first.mcap", space=SPACE)
    def answers() -> bool:  # the queryables are declared on `a`; `b` learns of them asynchronously
        try:
            return not bus.call(b, SPACE.recorder("status"), None, RecorderStatus).recording
        except bus.RpcError:
            return False

    try:
        assert eventually(answers, timeout=5)
        started = bus.call(b, SPACE.recorder("start"), None, RecorderStatus)
        assert started.recording and started.path == str(tmp_path / "first.mcap")
        with pytest.raises(bus.RpcError) as e:
            bus.call(b, SPACE.recorder("start"), {"name": "other"}, RecorderStatus)
        assert e.value.code.value == "exists"
        assert eventually(lambda: rec.status().messages >= 1, timeout=5)  # the model, from the publisher's cache
        model_pub.put(encode(hand_info("l1")))  # a new publication: recorded once, not twice
        time.sleep(0.5)
        stopped = bus.call(b, SPACE.recorder("stop"), None, RecorderStatus)
        assert not stopped.recording
        assert not bus.call(b, SPACE.recorder("stop"), None, RecorderStatus).recording  # idempotent
        again = bus.call(b, SPACE.recorder("start"), {"name": "second"}, RecorderStatus)
        assert again.path == str(tmp_path / "second.mcap")
        rec.stop()
    finally:
        rec.close()
        model_pub.undeclare()
    info = log_info([tmp_path / "first.mcap"])
    assert info.channels["zee/l1/model"].count == 2
    assert not info.truncated and log_info([tmp_path / "second.mcap"]).files[0].complete


# =========================================================================== replay


def paced_log(path: Path, gaps_ms: Sequence[float], hands: Sequence[str] = ("p1", "p2")) -> list[int]:
    """A log whose states (one per hand at each instant) are spaced by ``gaps_ms``; returns the log times."""
    t = 1_700_000_000_000_000_000
    times = [t]
    for g in gaps_ms:
        t += int(g * 1e6)
        times.append(t)
    with LogWriter(path) as w:
        for i, ts in enumerate(times):
            for h in hands:
                w.write_sample(f"zee/{h}/state", encode(state(h, i)), "msgpack", ts)
        w.write_sample("zee/p1/state", b"garbage", "msgpack", times[-1])
        w.write_liveliness("zee/p1/alive/hal", True, times[0])
    return times


def arrivals(session: zenoh.Session, key: str) -> tuple[list[tuple[int, int]], Callable[[], None]]:
    got: list[tuple[int, int]] = []
    sub = bus.TypedSubscriber(session, key, HandState, lambda s, _smp: got.append((s.seq, time.monotonic_ns())))
    return got, sub.close


def check_pacing(got: list[tuple[int, int]], gaps_ms: Sequence[float], speed: float) -> None:
    """Every message on its schedule (offsets / speed) give or take a few ms; a host stall may delay a few."""
    assert [s for s, _ in got] == list(range(len(gaps_ms) + 1))
    schedule = [0.0, *itertools.accumulate(g / speed for g in gaps_ms)]
    arrival = [(t - got[0][1]) / 1e6 for _, t in got]
    lateness = sorted(a - s for a, s in zip(arrival, schedule, strict=True))
    base = lateness[len(lateness) // 2]  # the typical transport delay relative to the first message
    on_time = sum(abs(x - base) < 10.0 for x in lateness)  # ms: wake-ups on a loaded 2-core host are late
    assert on_time >= 0.8 * len(lateness), (arrival, schedule)
    span, want = arrival[-1] - arrival[0], schedule[-1]
    assert abs(span - want) < 0.05 * want + 10, (span, want)  # pacing, not a burst and not a crawl


GAPS_MS = [40, 40, 80, 20, 60, 40, 100, 40, 20, 40, 60, 40, 80, 40, 40, 60, 20, 40, 60, 40]


@pytest.mark.process
def test_replay_keeps_the_original_pacing(tmp_path: Path, pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    paced_log(tmp_path / "paced.mcap", GAPS_MS)
    got, close = arrivals(b, "zee/p1/state")
    others, close2 = arrivals(b, "zee/p2/state")
    time.sleep(0.3)
    stats = replay(a, [tmp_path / "paced.mcap"], keys=["zee/p1/**"])
    time.sleep(0.2)
    close()
    close2()
    check_pacing(got, GAPS_MS, 1.0)
    assert others == [] and stats.published == len(GAPS_MS) + 1
    assert stats.skipped == (len(GAPS_MS) + 1) + 1 + 1  # the other hand, the garbage, the liveliness


@pytest.mark.process
def test_replay_cli_at_speed_2_halves_the_gaps(tmp_path: Path, port: int,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    paced_log(tmp_path / "paced.mcap", GAPS_MS)
    with bus.open_session(bus.peer_config([bus.loopback(port)])) as listener:
        got, close = arrivals(listener, "replay/zee/p1/state")  # out of the live key space by default
        code = cli(["replay", str(tmp_path / "paced.mcap"), "--speed", "2", "--key", "zee/p1/state",
                    "--connect", bus.loopback(port), "--wait", "0.7"])
        time.sleep(0.2)
        close()
    assert code == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["published"] == len(GAPS_MS) + 1
    check_pacing(got, GAPS_MS, 2.0)


# =========================================================================== plot, export, goals


def hand_info(hand: str) -> HandInfo:
    joints = [JointInfo(name=n, type="revolute", kind="actuated", lower=0.0, upper=1.5, velocity=2.0, effort=1.0,
                        open=0.0, closed=1.5) for n in ("j0", "j1")]
    joints.append(JointInfo(name="j1_mimic", type="revolute", kind="mimic", lower=0.0, upper=1.5, velocity=2.0,
                            effort=1.0, open=0.0, closed=1.5))
    finger = FingerInfo(name="f", base_link="b", tip_link="t", fingertip="t", chain=["j0", "j1"],
                        actuated=["j0", "j1"])
    return HandInfo(hand=hand, robot="test", urdf_sha256="0" * 64, srdf_sha256="0" * 64, joints=joints,
                    actuated=["j0", "j1"], fingers=[finger], joint_tips={"j0": ["t"], "j1": ["t"]})


def grasp_log(path: Path, store: str = "msgpack") -> None:
    """Two goals on hand h1 at 200 Hz: one succeeds, the next is cancelled half-way."""
    t0 = 1_700_000_000_000_000_000
    q = [0.0, 0.0]
    with LogWriter(path, options=WriterOptions(store=store)) as w:  # type: ignore[arg-type]
        w.write_sample("zee/h1/model", encode(hand_info("h1")), "msgpack", t0)
        seq = 0
        for goal, target, start, end, status in (("g1", [1.2, 0.8], 0.2, 1.2, GoalStatus.SUCCEEDED),
                                                 ("g2", [0.2, 1.4], 1.6, 2.2, GoalStatus.CANCELLED)):
            for k in range(int(start * 200), int(end * 200)):
                ts = t0 + k * 5_000_000
                frac = (k - start * 200) / ((end - start) * 200)
                ref = [a + (b - a) * frac for a, b in zip(q, target, strict=True)]
                sp = JointSetpoint(hand="h1", seq=seq, stamp_ns=ts, names=["j0", "j1"], position=ref, goal_id=goal)
                w.write_sample("zee/h1/setpoint", encode(sp), "msgpack", ts)
                phase = "close" if frac < 0.5 else "hold"
                fb = GoalFeedback(goal_id=goal, stamp_ns=ts, progress=100 * frac, phase=phase)
                w.write_sample(f"zee/h1/goal/{goal}/feedback", encode(fb), "msgpack", ts)
                seq += 1
            q = ref
            ts = t0 + int(end * 200) * 5_000_000
            res = GoalResult(goal_id=goal, stamp_ns=ts, status=status, positions={"j0": q[0], "j1": q[1]})
            w.write_sample(f"zee/h1/goal/{goal}/result", encode(res), "msgpack", ts)
        # the measured position lags the references, as a real hand does
        measured = [0.0, 0.0]
        for k in range(0, 2 * 250 * 2):
            ts = t0 + k * 2_500_000
            measured = [m + 0.02 * (1.0 - m) for m in measured]
            st = HandState(hand="h1", seq=k, stamp_ns=ts, names=["j0", "j1", "j1_mimic"],
                           position=[*measured, measured[1]])
            w.write_sample("zee/h1/state", encode(st), "msgpack", ts)


def test_plot_writes_a_png_of_the_asked_size_that_is_not_blank(tmp_path: Path) -> None:
    matplotlib_image = pytest.importorskip("matplotlib.image")
    grasp_log(tmp_path / "grasp.mcap")
    out = tmp_path / "plot.png"
    assert cli(["log", "plot", str(tmp_path / "grasp.mcap"), "--hand", "h1", "-o", str(out), "--width", "900",
                "--height", "600"]) == 0
    img = matplotlib_image.imread(out)
    assert img.shape[:2] == (600, 900)
    rgb = img[:, :, :3]
    ink = (rgb < 0.9).any(axis=2).mean()
    assert 0.02 < ink < 0.9, ink  # lines, shading, labels; not a blank or a filled canvas
    # both the measured (blue) and set-point (red) curves are drawn
    blue = ((rgb[:, :, 2] > 0.6) & (rgb[:, :, 0] < 0.3)).sum()
    red = ((rgb[:, :, 0] > 0.7) & (rgb[:, :, 1] < 0.3) & (rgb[:, :, 2] < 0.3)).sum()
    assert blue > 200 and red > 200, (blue, red)
    with pytest.raises(LogError):
        plot_hand([tmp_path / "grasp.mcap"], "nobody", tmp_path / "x.png")


def test_recorded_goals_and_export_to_json(tmp_path: Path) -> None:
    grasp_log(tmp_path / "grasp.mcap")
    goals = recorded_goals([tmp_path / "grasp.mcap"], "h1")
    assert [(g.goal_id, g.status) for g in goals] == [("g1", "succeeded"), ("g2", "cancelled")]
    assert goals[0].setpoints == 200 and goals[0].targets["j0"] == pytest.approx(1.2, abs=0.01)
    assert [p for _, p in goals[0].phases] == ["close", "hold"]
    assert len(recorded_setpoints([tmp_path / "grasp.mcap"], "h1")) == 320
    same = compare_goals(goals, goals)
    assert all(c.same and c.max_position_error == 0 for c in same)

    out = tmp_path / "grasp.json.mcap"
    stats = export_json([tmp_path / "grasp.mcap"], out)
    assert stats.converted == stats.messages > 0
    with open(out, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        for _, channel, message in reader.iter_messages(topics=["zee/h1/state"]):
            decoded = msgspec.json.decode(message.data, type=HandState)
            assert decoded.hand == "h1" and channel.metadata["zee.type"] == "HandState"
            break
    before, after = log_info([tmp_path / "grasp.mcap"]), log_info([out])
    assert {t: c.count for t, c in before.channels.items()} == {t: c.count for t, c in after.channels.items()}


def rotated_recording(directory: Path, parts: int = 6) -> dict[str, int]:
    """A recording rotated by time into ``parts`` files (the writer's clock is the test's): model and catalog
    published once, then states (one with NaN effort, one with an infinite velocity), set-points and goals on h1.
    Returns how many messages of each kind were written."""
    from schemas.catalog import ActionCatalog

    clock = [0.0]
    options = WriterOptions(split_seconds=1.0, chunk_size=4096)
    t = 1_700_000_000_000_000_000
    counts = {"model": 1, "catalog": 1, "state": 0, "nonfinite": 0, "setpoint": 0, "goal": 0}
    with LogWriter(directory / "rot.mcap", options=options, clock=lambda: clock[0]) as w:
        w.write_sample("zee/h1/model", encode(hand_info("h1")), "msgpack", t)
        catalog = ActionCatalog(hand="h1", urdf_sha256="0" * 64, srdf_sha256="0" * 64, actions=[])
        w.write_sample("zee/h1/catalog", encode(catalog), "msgpack", t + 1)
        for i in range(parts * 200):
            ts = t + 1_000_000 * (i + 2)
            st = state("h1", i, (i * 1e-3, 0.5))
            st.stamp_ns = ts
            if i in (333, 777):  # a HAL that reports what it does not know as NaN, or overflows
                st.velocity, st.effort = ([0.0, math.inf], []) if i == 777 else ([], [0.1, math.nan])
                counts["nonfinite"] += 1
            w.write_sample("zee/h1/state", msgspec.msgpack.encode(st), "msgpack", ts)
            counts["state"] += 1
            if i % 4 == 0:
                sp = JointSetpoint(hand="h1", seq=i // 4, stamp_ns=ts, names=["j0"], position=[0.1],
                                   goal_id=f"g{i // 100}")
                w.write_sample("zee/h1/setpoint", encode(sp), "msgpack", ts)
                counts["setpoint"] += 1
            if i % 100 == 99:
                res = GoalResult(goal_id=f"g{i // 100}", stamp_ns=ts, status=GoalStatus.SUCCEEDED)
                w.write_sample(f"zee/h1/goal/g{i // 100}/result", encode(res), "msgpack", ts)
                counts["goal"] += 1
            clock[0] = (i + 1) / 200 - 1e-3  # a new part every 200 states
            w.tick()
        assert len(w.files) == parts
    return counts


def test_export_of_a_rotated_recording_writes_each_latched_message_once_in_time_order(tmp_path: Path) -> None:
    """6 rotated parts (each starting with a copy of the model and catalog) export to one log: the model and the
    catalog once, messages and chunks in log-time order (the mcap package's reader), the ``zee`` metadata kept, and
    every JSON message valid for its schema: the non-finite ones (which JSON cannot hold) stay raw on @garbage."""
    counts = rotated_recording(tmp_path / "rec")
    parts = log_files([tmp_path / "rec"])
    assert len(parts) == 6
    assert all(log_info([p]).channels["zee/h1/model"].count == 1 for p in parts)  # each part readable alone
    out = tmp_path / "export.mcap"
    stats = export_json([tmp_path / "rec"], out, chunk_size=8192)
    with open(out, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        by_topic = {c.topic: summary.statistics.channel_message_counts.get(c.id, 0)
                    for c in summary.channels.values()}
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        assert len(chunks) > 6
        for a, b in itertools.pairwise(chunks):
            assert a.message_start_time <= a.message_end_time <= b.message_start_time, (a, b)
        times = [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)]
        assert times == sorted(times) and len(times) == stats.messages
        [meta] = [m for m in reader.iter_metadata() if m.name == "zee"]
        for schema_id, channel, message in ((m[0], m[1], m[2]) for m in reader.iter_messages()):
            if channel.message_encoding == "json" and channel.metadata.get("zee.type"):
                # valid for its type: what its JSON Schema says (msgspec generated both)
                msgspec.json.decode(message.data, type=MESSAGE_TYPES_BY_NAME[channel.metadata["zee.type"]])
                assert schema_id is not None and schema_id.name == channel.metadata["zee.type"]
    assert by_topic["zee/h1/model"] == 1 and by_topic["zee/h1/catalog"] == 1
    assert by_topic["zee/h1/setpoint"] == counts["setpoint"]
    # Non-finite values are refused (at decode, or by the export when JSON cannot hold them): kept raw, counted.
    assert by_topic["zee/h1/state/@garbage"] == counts["nonfinite"]
    assert by_topic["zee/h1/state"] == counts["state"] - counts["nonfinite"]
    assert stats.messages == sum(counts.values()) - counts["nonfinite"] and stats.late == 0
    assert meta.metadata["store"] == "json" and meta.metadata["format_version"] == "1"
    assert meta.metadata["exported_from"] == ",".join(p.name for p in parts) and meta.metadata["key_base"] == "zee"
    # log info over the parts counts each publication once, and the goals in one row
    info = log_info([tmp_path / "rec"])
    assert info.channels["zee/h1/model"].count == 1 and info.goals["zee/h1/goal/*"].goals == counts["goal"]
    assert info.goals["zee/h1/goal/*"].statuses == {"succeeded": counts["goal"]}
    rows = [line for line in format_info(info).splitlines() if line.startswith("zee/h1/goal")]
    assert len(rows) == 1 and rows[0].split()[:3] == ["zee/h1/goal/*", str(counts["goal"]), "goals"], rows


def test_export_puts_slightly_out_of_order_messages_back_in_order(tmp_path: Path) -> None:
    """Logs written before receive stamps were taken in queue order can hold messages a few µs out of order."""
    src = tmp_path / "jitter.mcap"
    t = 1_700_000_000_000_000_000
    times = [t + 1000 * i + (-3000 if i % 7 == 3 else 0) for i in range(3000)]
    with LogWriter(src, options=WriterOptions(chunk_size=2048)) as w:
        for i, ts in enumerate(times):
            w.write_sample("zee/h1/state", encode(state("h1", i)), "msgpack", ts)
    out = tmp_path / "sorted.mcap"
    stats = export_json([src], out)
    with open(out, "rb") as f:
        got = [m.log_time for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert got == sorted(times) and stats.late == 0


def test_log_info_says_exactly_where_an_unfinished_file_ends(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    with LogWriter(full, options=WriterOptions(chunk_size=2048)) as w:
        for i in range(400):
            w.write_sample("zee/h1/state", encode(state("h1", i)), "msgpack", 1_000 + i)
            if i % 100 == 99:
                w.flush()
    data = full.read_bytes()
    with open(full, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    last = max(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    boundary = last.chunk_start_offset + last.chunk_length + last.message_index_length  # after a chunk's indexes
    (tmp_path / "boundary.mcap").write_bytes(data[:boundary])
    (tmp_path / "inside.mcap").write_bytes(data[:last.chunk_start_offset + 50])  # inside the last chunk
    (tmp_path / "magic.mcap").write_bytes(data[:8])
    errors = {name: log_info([tmp_path / f"{name}.mcap"]).files[0] for name in ("boundary", "inside", "magic")}
    assert all(r.truncated for r in errors.values())
    assert "ends after a complete record" in (errors["boundary"].error or ""), errors["boundary"]
    assert "ends inside a record" in (errors["inside"].error or ""), errors["inside"]
    assert "holds no record" in (errors["magic"].error or ""), errors["magic"]
    assert errors["boundary"].messages == 400 and errors["inside"].messages < 400


def test_cli_help_and_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["record", "--help"], ["replay", "--help"], ["log", "--help"], ["log", "info", "--help"],
                 ["log", "plot", "--help"], ["log", "export", "--help"]):
        with pytest.raises(SystemExit) as e:
            cli(argv)
        assert e.value.code == 0
        assert "usage: zee" in capsys.readouterr().out
    with pytest.raises(LogError):
        cli(["log", "info", str(tmp_path / "missing.mcap")])
    (tmp_path / "not.mcap").write_bytes(b"hello, not an mcap file")
    with pytest.raises(LogError):
        log_info([tmp_path / "not.mcap"])
    (tmp_path / "empty.mcap").write_bytes(b"")  # killed before the first flush: truncated, not an error
    info = log_info([tmp_path / "empty.mcap"])
    assert info.truncated and info.messages == 0


# =========================================================================== against the dummy HAL


def test_the_goal_schedule_keeps_recorded_order_spacing_and_what_stopped_what() -> None:
    """Pure: the events an against-dummy replay sends, from recorded goals (no stack)."""
    from zee.log.dummy import CANCEL, SEND, _Schedule

    def goal(n: int, request_ns: int, status: GoalStatus | None, result_ns: int | None) -> RecordedGoal:
        result = None if status is None else GoalResult(goal_id=f"g{n}", stamp_ns=result_ns or 0, status=status)
        return RecordedGoal("h", f"g{n}", request_ns, result=result, result_ns=result_ns,
                            request=GraspGoal("trig", ["index"], closure=10.0), request_ns=request_ns)

    requested = [goal(0, 1_000, GoalStatus.PREEMPTED, 3_000), goal(1, 3_000, GoalStatus.SUCCEEDED, 5_000),
                 goal(2, 6_000, GoalStatus.CANCELLED, 8_000), goal(3, 9_000, None, None)]
    s = _Schedule.of(requested)
    assert s.t0 == 1_000
    assert s.events == [(0, SEND, 0), (2_000, SEND, 1), (5_000, SEND, 2), (7_000, CANCEL, 2), (8_000, SEND, 3)]
    assert s.ended_before == [(5_000, 1), (8_000, 2)]  # the preempted goal is ended by the next request itself
    assert [s.stops(SEND, i) for i in range(4)] == [None, 0, None, None] and s.stops(CANCEL, 2) == 2
    assert [s.end_offset(i) for i in range(4)] == [2_000, 4_000, 7_000, 8_000]  # no result: the last event


@pytest.mark.process
def test_replay_against_the_dummy_hal_reproduces_a_dummy_run(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """A log without goal requests (an older log): a dummy hand driven by a set-point ramp; replaying it drives a
    fresh dummy with the recorded set-points (the fallback, announced) and finds the same motion."""
    from zee.stack import Stack

    hand = "parallel_gripper"
    keys = SPACE.hand(hand)
    log = tmp_path / "dummy.mcap"
    with Stack(bus.free_port()) as stack:
        stack.hal_dummy(hand)
        stack.wait_ready(hand, timeout=30, services=("hal",))
        assert stack.session is not None
        first: list[HandState] = []
        sub = bus.TypedSubscriber(stack.session, keys.state, HandState, lambda s, _smp: first.append(s))
        assert eventually(lambda: bool(first), timeout=10)
        sub.close()
        names = first[0].names[:1]  # one actuated joint is enough to see the motion
        with Recorder(stack.session, log, space=SPACE) as rec:
            rec.start()
            time.sleep(0.3)
            pub = bus.MsgPublisher(stack.session, keys.setpoint)
            q0 = first[0].position[0]
            for k in range(60):  # 0.6 s ramp at 100 Hz towards 70 % of the way to 0.03 (rad or m)
                target = q0 + (0.02 - q0) * min(1.0, k / 40)
                pub.put(JointSetpoint(hand=hand, seq=k, stamp_ns=time.time_ns(), names=names, position=[target],
                                      goal_id="ramp"))
                time.sleep(0.01)
            time.sleep(0.3)
            stack.session.put(keys.goal_result("ramp"), encode(GoalResult(goal_id="ramp", stamp_ns=time.time_ns(),
                                                                         status=GoalStatus.SUCCEEDED)))
            time.sleep(0.2)
            pub.close()
            rec.stop()
    assert not any(g.request for g in recorded_goals([log], hand))  # a log without goal requests
    capsys.readouterr()
    code = cli(["replay", str(log), "--against-dummy", "--hand", hand, "--json"])
    out, err = capsys.readouterr()
    assert "falling back to driving a dummy HAL with the recorded set-points" in err
    result = json.loads(out.splitlines()[-1])
    assert result["mode"] == "setpoints" and code == 0
    assert result["setpoints"] == 60 and result["states"] > 100
    [goal] = result["goals"]
    assert goal["goal_id"] == "ramp" and goal["recorded_status"] == "succeeded"
    assert goal["errors"] and max(map(abs, goal["errors"].values())) < 2e-3, goal["errors"]
    assert max(result["tracking_rms"].values()) < 5e-3, result["tracking_rms"]


GOAL_HAND = "rp"  # five_finger under a hand id of its own


def rewrite_log(src: Path, dst: Path, edit: Callable[[str, object], object | None]) -> None:
    """Copy a log message by message; ``edit(key, message)`` returns a replacement for a typed message, or None."""
    with open(dst, "xb") as f:
        writer = McapWriter(f)
        channels: dict[int, int] = {}
        for m in iter_log([src]):
            cid = channels.get(m.channel.id)
            if cid is None:
                cid = channels[m.channel.id] = writer.add_channel(m.topic, m.encoding, 0, m.channel.metadata)
            data = m.data
            if m.type_name and not m.garbage and m.encoding == "msgpack":
                new = edit(m.key, decode(m))
                data = data if new is None else encode(new)
            writer.add_message(cid, m.sequence, m.log_time, m.publish_time, data)
        writer.finish()


GOAL_REQUESTS = [
    GraspGoal("trig", ["index"], closure=60.0),
    GraspGoal("fing_flex", ["middle"], closure=100.0, max_velocity=0.6),  # slow: ~5 s, preempted after 1 s
    GraspGoal("trig", ["index"], closure=30.0),
    GraspGoal("fing_flex", ["ring"], closure=100.0, max_velocity=0.6, deadline_s=0.8),
    GraspGoal("fing_flex", ["little"], closure=100.0, max_velocity=0.6),  # cancelled after 0.8 s
]
GOAL_STATUSES = ["succeeded", "preempted", "succeeded", "deadline_exceeded", "cancelled"]


@pytest.fixture(scope="module")
def goals_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real session recorded (extractor, commander, dummy HAL, recorder): a goal that succeeds, a slow one
    preempted by the next, one past its deadline, one cancelled."""
    from zee.client import HandClient

    tmp = tmp_path_factory.mktemp("goals")
    log = tmp / "goals.mcap"
    requests = GOAL_REQUESTS
    with dummy_stack({GOAL_HAND: "bundled:five_finger"}, log_dir=tmp / "services") as stack:
        stack.recorder(log)
        assert stack.session is not None
        with HandClient(stack.session, GOAL_HAND) as client:
            results = [client.grasp(requests[0], timeout=10)]
            slow = client.send(requests[1])
            time.sleep(1.0)
            third = client.grasp(requests[2], timeout=10)
            results += [client.wait(slow, 5), third, client.grasp(requests[3], timeout=10)]
            cancelled = client.send(requests[4])
            time.sleep(0.8)
            client.cancel(cancelled)
            results.append(client.wait(cancelled, 5))
            time.sleep(0.5)  # the last messages reach the recorder
    assert [r.status.value if r else None for r in results] == GOAL_STATUSES
    for stopped in results[1], results[3], results[4]:  # stopped half-way: their positions depend on the timing
        assert stopped is not None and max(map(abs, stopped.error.values())) > 0.3, stopped
    return log


@pytest.mark.process
@pytest.mark.timeout(300)  # a real session recorded, then replayed twice: a minute or more on a loaded host
def test_against_dummy_resends_the_recorded_goals_and_compares_their_results(
    goals_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Replayed against a fresh dummy stack, every goal of a recorded session ends the same way, at the same
    positions; a log with a result tampered with does not pass."""
    from zee.hands import bundled

    urdf, srdf = bundled()["five_finger"]
    source = f"{GOAL_HAND}={urdf},{srdf}"
    log, statuses = goals_log, GOAL_STATUSES
    goals = recorded_goals([log], GOAL_HAND)
    assert [g.status for g in goals] == statuses
    assert [g.request for g in goals] == GOAL_REQUESTS
    assert all(g.request_ns and g.result_ns and g.request_ns <= g.result_ns for g in goals)
    assert [g.request_ns for g in goals] == sorted(g.request_ns for g in goals)

    capsys.readouterr()
    code = cli(["replay", str(log), "--against-dummy", "--hand", GOAL_HAND, "--description", "five_finger"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "5 of 5 compared goals match" in out and "MISMATCH" not in out, out
    assert "1 cancel(s) re-issued" in out, out

    # The same session with the first result's status and the third's final position changed: both are caught.
    tampered = tmp_path / "tampered.mcap"
    first, third_id = goals[0].goal_id, goals[2].goal_id

    def edit(key: str, msg: object) -> object | None:
        if isinstance(msg, GoalResult) and msg.goal_id == first:
            return msgspec.structs.replace(msg, status=GoalStatus.ABORTED)
        if isinstance(msg, GoalResult) and msg.goal_id == third_id:
            return msgspec.structs.replace(msg, positions={j: q + 0.05 for j, q in msg.positions.items()})
        return None

    rewrite_log(log, tampered, edit)
    assert [g.status for g in recorded_goals([tampered], GOAL_HAND)][:2] == ["aborted", "preempted"]
    code = cli(["replay", str(tampered), "--against-dummy", "--hand", GOAL_HAND, "--description", source,
                "--json"])
    report = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert code == 1 and report["mode"] == "goals" and not report["ok"]
    rows = report["goals"]
    assert [r["goal_id"] for r in rows] == [g.goal_id for g in goals]
    assert [r["replayed_status"] for r in rows] == statuses
    assert not rows[0]["same"] and rows[0]["positions_match"]
    assert rows[2]["same"] and not rows[2]["positions_match"] and rows[2]["max_position_error"] > 0.04
    assert all(r["matches"] for k, r in enumerate(rows) if k not in (0, 2)), rows


# Replays of the verdict test. The acceptance count is 10 (`ZEE_REPLAY_RUNS=10 python -m pytest
# tests/test_recorder.py -k run_after_run`); the default run makes 4: each replay is a fresh private stack (three
# processes, an extraction) replaying the same 5 s of goals, and the other 6 cost 40 s of the suite for the same
# code path. (Two at a time are no faster: 10 took 73 s so against 61 s in a row, the CPU is what they wait on.)
REPLAY_RUNS = int(os.environ.get("ZEE_REPLAY_RUNS", "4"))


@pytest.mark.process
@pytest.mark.timeout(900)
def test_against_dummy_gives_the_same_verdict_run_after_run(goals_log: Path) -> None:
    """The same log, replayed REPLAY_RUNS times on a host busy with other work: every run gives each goal its
    recorded status, and the goals stopped by an event (preempted, cancelled) stop where the recorded ones did,
    run after run. A goal stopped by its deadline is stopped by the commander's clock, so where it stops still
    depends on how fast the dummy moved meanwhile: its error is printed, not judged here."""
    runs, no_stack = [], []
    for _ in range(REPLAY_RUNS):
        try:
            r = replay_against_dummy([goals_log], GOAL_HAND, "five_finger")
        except LogError as e:  # the private stack did not come up (its commander, not the replay)
            no_stack.append(str(e))
            continue
        assert isinstance(r, GoalReplay)
        if all(c.replayed_status is None for c in r.goals):  # not one goal accepted: the stack was not ready
            no_stack.append("; ".join(c.note for c in r.goals))
            continue
        runs.append([(c.recorded_status, c.replayed_status, c.max_position_error) for c in r.goals])
    print("runs (recorded, replayed, |dq|):", runs, "stacks that did not come up:", no_stack)
    assert len(runs) >= REPLAY_RUNS * 4 // 5, no_stack  # 8 of 10, 3 of 4
    for goals in runs:
        assert [replayed for _, replayed, _ in goals] == GOAL_STATUSES, goals
        for recorded, _, err in goals:
            if recorded != "deadline_exceeded":
                assert err is not None and err <= DEFAULT_TOLERANCE, goals
