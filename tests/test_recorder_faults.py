"""The recorder under faults (#18): a full disk, a flood, signals in every state. Every party is an OS process.

The publishers and the control-path latency probe are the roles of ``bench/record.py`` (HandState of 16 joints with
position, velocity and effort, sensor-like values).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack
from pathlib import Path

import msgspec
import pytest
from conftest import eventually
from test_recorder import ROOT, RecorderProcess

from schemas.recorder import Empty, RecorderStatus
from zee import bus
from zee.log.info import log_info
from zee.log.recorder import DEFAULT_QUEUE_BYTES

pytestmark = [pytest.mark.process, pytest.mark.timeout(120)]

BENCH = ROOT / "bench" / "record.py"
PAGE = os.sysconf("SC_PAGE_SIZE")
TICK = os.sysconf("SC_CLK_TCK")


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    """A 2 MiB tmpfs, always unmounted after; the test is skipped (with the reason) where mounting is not permitted."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command on this machine")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True,
                          text=True, timeout=20)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a 2 MiB tmpfs here: {done.stderr.strip() or f'mount exited {done.returncode}'}")
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True, timeout=20).returncode != 0:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=20)  # still busy: detach it


def bench_role(role: str, *args: str, stdin: bool = False) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, str(BENCH), "--role", role, *args], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL)


def flood(stack: ExitStack, endpoint: str, rate: int, seconds: float, cc: str = "drop") -> subprocess.Popen[str]:
    proc = bench_role("pub", "--connect", endpoint, "--rate", str(rate), "--seconds", str(seconds), "--keys", "8",
                      "--tag", "flood", "--cc", cc, "--settle", "0.5")
    stack.callback(_kill, proc)
    return proc


def _kill(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.communicate()


def rss_bytes(pid: int) -> int:
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * PAGE


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / TICK  # utime + stime


def control_latency(connect: Sequence[str], seconds: float = 2.0) -> dict[str, float]:
    """One-way latency percentiles (µs) of a 1 kHz HandState stream between two processes, the probe of
    ``bench/record.py``; the subscriber listens on a port of its own and also joins ``connect``."""
    port = bus.free_port()
    sub = bench_role("latency-sub", "--listen", bus.loopback(port), *(a for c in connect for a in ("--connect", c)),
                     stdin=True)
    try:
        assert sub.stdout is not None and sub.stdout.readline().strip() == "ready"
        pub = bench_role("latency-pub", "--connect", bus.loopback(port), "--seconds", str(seconds), "--settle", "1.0")
        pub.communicate(timeout=seconds + 30)
        out, _ = sub.communicate(timeout=30)
    finally:
        _kill(sub)
    lat = sorted(json.loads(out.strip().splitlines()[-1])["lat_ns"])
    assert len(lat) > 0.5 * seconds * 1000, len(lat)
    return {"n": len(lat), "p50_us": lat[len(lat) // 2] / 1e3, "p99_us": lat[int(0.99 * len(lat))] / 1e3}


def stop_within(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> tuple[float, bytes, bytes]:
    """Send ``sig``; seconds until the process is gone, and its output."""
    t0 = time.monotonic()
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    return time.monotonic() - t0, out, err


def test_a_full_disk_stops_recording_cleanly_with_bounded_memory(tiny_disk: Path, port: int) -> None:
    """The recorder into a 2 MiB tmpfs under a flood: it stops recording by itself and says so in status; its
    memory stays within RSS at start + the queue's limit (64 MiB) + 16 MiB and does not grow after; it takes no CPU;
    the control path's latency is that of the same load without a recorder; SIGTERM ends it within 2 s."""
    with ExitStack() as stack:
        rec = RecorderProcess(stack, tiny_disk, port)
        pid = rec.proc.pid
        rss_start = rss_bytes(pid)
        flood(stack, bus.loopback(port), rate=5000, seconds=30)
        peak = rss_start
        t0 = time.monotonic()
        st = None
        while (st is None or st.stopped_reason is None) and time.monotonic() - t0 < 40:
            peak = max(peak, rss_bytes(pid))
            st = status_of(rec.session, timeout=3.0)  # None: no answer in time (a loaded host)
            time.sleep(0.1)
        assert st is not None and st.stopped_reason is not None, "the recorder never noticed the full disk"
        assert not st.recording and "disk full" in st.stopped_reason, st
        assert st.messages > 1000, st  # it recorded until the disk was full
        # Stopped, not spinning: the flood goes on, the recorder's memory and CPU stay put.
        rss_failed, cpu_failed = rss_bytes(pid), cpu_seconds(pid)
        for _ in range(15):
            time.sleep(0.2)
            peak = max(peak, rss_bytes(pid))
        grew = rss_bytes(pid) - rss_failed
        cpu = cpu_seconds(pid) - cpu_failed
        with_recorder = control_latency([bus.loopback(port)])
        after = status_of(rec.session, timeout=5.0)
        assert after is not None and not after.recording and after.queue == 0 and after.queue_bytes == 0, after
        took, out, err = stop_within(rec.proc)
        assert rec.proc.returncode == 0, err.decode()[-2000:]
        final = msgspec.json.decode(out.splitlines()[-1], type=RecorderStatus)
        without_recorder = control_latency([])  # the flood still runs: the same load, no recorder
    bound = rss_start + DEFAULT_QUEUE_BYTES + (16 << 20)  # the queue's limit, plus chunks and allocator slack
    print(f"RSS start {rss_start / 2**20:.1f} MiB, peak {peak / 2**20:.1f} MiB (bound {bound / 2**20:.1f} MiB), "
          f"+{grew / 2**20:.2f} MiB in 3 s after the failure, CPU {cpu:.2f} s in 3 s; SIGTERM -> exit in {took:.2f} s; "
          f"control path p50/p99 {with_recorder['p50_us']:.0f}/{with_recorder['p99_us']:.0f} µs with the recorder, "
          f"{without_recorder['p50_us']:.0f}/{without_recorder['p99_us']:.0f} µs without")
    assert peak <= bound, (peak, bound)
    assert grew < 4 * 2**20, grew
    assert cpu < 0.5, cpu  # a spinning recorder burns ~3 s of CPU in those 3 s
    assert took < 2.0, took
    # What the full disk left queued is counted as dropped: some on a busy host, none when the writer kept up.
    assert final.stopped_reason == st.stopped_reason and final.dropped >= st.dropped
    # The control path does not notice the stopped recorder: it takes no CPU (above) and no samples (it undeclared
    # its subscriptions). The median is compared; the p99 is printed only: on a 2-core host shared with other work a
    # single scheduling stall of 100 ms moves it, recorder or not.
    assert with_recorder["p50_us"] <= 2 * without_recorder["p50_us"] + 300, (with_recorder, without_recorder)
    # The file on the full disk is readable up to its last complete chunk, reported as truncated.
    info = log_info([tiny_disk])
    assert info.truncated and 0 < info.messages <= st.messages


def spawn_recorder(output: Path, port: int, *extra: str) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ZEE_")}
    return subprocess.Popen([sys.executable, "-m", "zee.recorder", "record", "-o", str(output), "--listen",
                             bus.loopback(port), *extra], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)


def status_of(session: object, timeout: float = 1.0) -> RecorderStatus | None:
    try:
        return bus.call(session, bus.KeySpace().recorder("status"), Empty(), RecorderStatus,  # type: ignore[arg-type]
                        timeout=timeout)
    except bus.RpcError:
        return None


@pytest.mark.parametrize("state", ["starting", "paused", "recording", "flooded"])
def test_sigterm_ends_the_recorder_within_2_s_in_every_state(state: str, tmp_path: Path, port: int) -> None:
    """starting: before it answers; paused: waiting for a start query; recording: a light stream; flooded: far
    more offered than it writes, its queue deep (what is still queued when the drain time runs out is dropped,
    counted). SIGTERM ends it within 2 s each time, with a finished log when it was recording."""
    # flooded: zstd at its slowest level makes the writer fall far behind what is offered, so the queue fills up
    extra = {"paused": ["--paused"], "flooded": ["--zstd-level", "19"]}.get(state, [])
    with ExitStack() as stack:
        proc = spawn_recorder(tmp_path / "logs", port, *extra)
        stack.callback(lambda: proc.poll() is None and proc.kill())
        if state == "starting":
            time.sleep(0.3)
        else:
            session = stack.enter_context(bus.open_session(bus.peer_config(connect=[bus.loopback(port)])))
            assert eventually(lambda: status_of(session) is not None, timeout=20)
            if state in ("recording", "flooded"):
                rate, cc = (2000, "drop") if state == "recording" else (100_000, "block")
                flood(stack, bus.loopback(port), rate=rate, seconds=20, cc=cc)
                assert eventually(lambda: ((s := status_of(session)) is not None and s.messages > 1000
                                           and (state == "recording" or s.queue > 20_000)), timeout=20)
        took, out, err = stop_within(proc)
    print(f"{state}: SIGTERM -> exit in {took:.2f} s")
    assert took < 2.0, (state, took, err.decode()[-1500:])
    # Killed by the default action only if the signal came before the handler was installed (still importing).
    assert proc.returncode in (0, -signal.SIGTERM), err.decode()[-2000:]
    if state in ("recording", "flooded"):
        info = log_info([tmp_path / "logs"])
        final = msgspec.json.decode(out.splitlines()[-1], type=RecorderStatus)
        assert info.messages > (1000 if state == "recording" else 0) and (state == "recording" or final.dropped > 0)
        # Finished; or, on a host so busy that finishing did not fit in the time left, left readable up to its last
        # chunk, and the status says so.
        assert not info.truncated or "did not finish" in (final.last_error or ""), (info.files, final)
