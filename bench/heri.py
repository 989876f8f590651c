"""hal_heri benchmark: sustained loop rate, period jitter and set-point-to-emulator latency, with the
same-run baseline of a raw XBot2Client loop that talks to the emulator without zee.

Everything runs on loopback, each part in its own OS process so no two share a GIL:

1. The XBot2 emulator at 1 kHz (``--period-ms 1``, tcp on 127.0.0.1, ephemeral ports).
2. Baseline: this script with ``--raw-loop``: an ``XBot2Client`` loop at 1 kHz scheduled exactly like
   ``HalRunner`` (absolute deadlines, ``time.sleep``); each cycle reads the newest state without waiting
   and sends one 4-motor command. Every 50 ms it changes motor_finger1's reference to a new unique value
   and records the CLOCK_MONOTONIC time just before sending it.
3. zee: ``python -m services.hal_heri.service --rate 1000 --stats`` (the HAL on Zenoh). This process
   publishes a ``JointSetpoint`` with a new unique motor_finger1 value every 50 ms on ``zee/heri/setpoint``
   and records the CLOCK_MONOTONIC time just before ``put``.

Latency method (identical for both): a passive SUB socket in this process (a thread blocked in
``poll``) decodes every state the emulator publishes and notes when each unique value first shows up in
the ``pos_ref`` column — the reference the server has applied (§4.4). Latency = first seen − sent.
CLOCK_MONOTONIC is system-wide on Linux, so times from different processes compare. Both figures contain
the emulator's 1 ms cycle quantisation and the state's trip back to the observer; the difference between
them is what zee adds (the Zenoh hop and the wait for the HAL's next cycle).

Loop figures: loop rate = cycles / time over the measured window; jitter = |period − 1 ms|. The HAL's
come from ``HalRunner.stats()`` (printed by ``--stats``), the baseline's are computed the same way.

Last line of output: one JSON object (``loop_hz``, ``p99_jitter_us``, ``latency_p50_us``, ``latency_p99_us``
and the ``baseline_*`` figures). Bounded: about 25 s, hard limit 60 s.
Usage: python bench/heri.py [--seconds S]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import subprocess
import sys
import threading
import time
from contextlib import suppress
from pathlib import Path
from typing import Any

import numpy as np
import zmq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from schemas.messages import HandState, JointSetpoint  # noqa: E402
from services.hal_heri import xbot2 as w  # noqa: E402
from services.hal_heri.xbot2.client import XBot2Client  # noqa: E402
from services.hal_heri.xbot2.endpoints import Endpoints  # noqa: E402
from services.hal_heri.xbot2.heri_ii import HERI_MOTOR_STIFFNESS  # noqa: E402
from zee import bus  # noqa: E402

RATE_HZ = 1000.0
CHANGE_EVERY_S = 0.05
HARD_LIMIT_S = 60.0
MOTORS = ("motor_finger1", "motor_finger2", "motor_finger3", "motor_thumb")
HAND = "heri"


def unique_value(k: int, base: float) -> float:
    # Small steps from ``base``: inside the limits, distinct within a run, and the hand barely moves.
    return base + 1e-4 * (k % 1000)


def pct(values: list[float] | np.ndarray, q: float) -> float:
    a = np.asarray(values, dtype=float)
    return float(np.percentile(a, q)) if a.size else math.nan


# ----------------------------------------------------------------------------------- baseline worker


def raw_loop(endpoints: Endpoints, seconds: float) -> dict[str, Any]:
    """The baseline: XBot2Client without zee, scheduled like HalRunner."""
    client = XBot2Client(endpoints, service_timeout_s=2.0)
    client.start()
    client.wait_for_state_stream(5.0)
    ids = [client.joint_index(m) for m in MOTORS]
    rows = np.zeros((4, 5))
    rows[:, 3] = HERI_MOTOR_STIFFNESS
    period = round(1e9 / RATE_HZ)
    starts: list[int] = []
    sent: list[tuple[float, int]] = []
    k = 0
    next_change = time.monotonic_ns()
    end = time.monotonic_ns() + int(seconds * 1e9)
    deadline = time.monotonic_ns()
    overruns = 0
    try:
        while True:
            start = time.monotonic_ns()
            if start > end:
                break
            starts.append(start)
            with suppress(w.XBot2ProtocolError):  # a bad message costs the cycle nothing else
                client.latest_state()
            if start >= next_change:
                k += 1
                rows[0, 0] = unique_value(k, 0.2)
                next_change = start + int(CHANGE_EVERY_S * 1e9)
                sent.append((rows[0, 0], time.monotonic_ns()))
            client.send_command(ids, rows, w.ControlMode.POS_IMPEDANCE)
            stop = time.monotonic_ns()
            deadline += period
            if stop - deadline > period:
                overruns += 1
                deadline = stop
            elif deadline > stop:
                time.sleep((deadline - stop) / 1e9)
    finally:
        client.close()
    window = np.array(starts[-5000:], dtype=float)  # HalRunner.window: the last 5000 cycles
    periods = np.diff(window)
    jitter = np.abs(periods - period) / 1e3
    return {
        "rate_hz": (len(window) - 1) / ((window[-1] - window[0]) / 1e9),
        "jitter_p50_us": pct(jitter, 50),
        "jitter_p99_us": pct(jitter, 99),
        "overruns": overruns,
        "sent": sent,
    }


# ----------------------------------------------------------------------------------- observer


class Observer(threading.Thread):
    """Notes when each pos_ref value of motor_finger1 first appears in the emulator's state."""

    def __init__(self, endpoint: str, joint_id: int, joints: int) -> None:
        super().__init__(daemon=True)
        self.ctx = zmq.Context()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(endpoint)  # no CONFLATE: every state is looked at, none is skipped
        self.joint_id = joint_id
        self.joints = joints
        self.first_seen: dict[float, int] = {}
        self.states = 0
        self._halt = threading.Event()

    def run(self) -> None:
        last = math.nan
        while not self._halt.is_set():
            if not self.sub.poll(50):
                continue
            now = time.monotonic_ns()
            state = w.decode_state(self.sub.recv(), expected_joints=self.joints)
            self.states += 1
            value = float(state.pos_ref[self.joint_id])
            if value != last:
                self.first_seen.setdefault(value, now)
                last = value

    def close(self) -> None:
        self._halt.set()
        self.join(2)
        self.sub.close(linger=0)
        self.ctx.term()

    def latencies_us(self, sent: list[tuple[float, int]]) -> list[float]:
        return [(self.first_seen[v] - t) / 1e3 for v, t in sent if v in self.first_seen and self.first_seen[v] >= t]


# ----------------------------------------------------------------------------------- orchestration


def start_emulator() -> tuple[subprocess.Popen[str], Endpoints]:
    args = [
        "-m",
        "services.hal_heri.emulator",
        "--protocol",
        "tcp",
        "--bind-host",
        "127.0.0.1",
        "--tcp-state-port",
        "0",
        "--tcp-cmd-port",
        "0",
        "--tcp-service-port",
        "0",
        "--period-ms",
        "1",
        "--log-level",
        "ERROR",
    ]
    proc = subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    readable, _, _ = select.select([proc.stdout], [], [], 10.0)
    if not readable:
        proc.kill()
        raise SystemExit("emulator did not start")
    ready = json.loads(proc.stdout.readline())
    return proc, Endpoints(ready["state"], ready["command"], ready["service"])


def stop(proc: subprocess.Popen[str], timeout: float = 10.0) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out or ""


def run_zee(endpoints: Endpoints, observer: Observer, seconds: float) -> tuple[dict[str, Any], list[tuple[float, int]]]:
    port = bus.free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("ZEE_") or k == "ZEE_HANDS"}
    env["ZEE_CONNECT"] = bus.loopback(port)
    ports = [e.rsplit(":", 1)[1] for e in (endpoints.state, endpoints.command, endpoints.service)]
    args = [
        "-m",
        "services.hal_heri.service",
        "--hand",
        HAND,
        "--protocol",
        "tcp",
        "--remote-ip",
        "127.0.0.1",
        "--state-port",
        ports[0],
        "--cmd-port",
        ports[1],
        "--service-port",
        ports[2],
        "--rate",
        str(RATE_HZ),
        "--stats",
        "--log-level",
        "WARNING",
    ]
    sent: list[tuple[float, int]] = []
    ready = threading.Event()
    with bus.open_session(bus.peer_config([bus.loopback(port)])) as session:
        keys = bus.KeySpace().hand(HAND)

        def on_state(state: HandState, _sample: object) -> None:
            if len(state.names) == 19 and not state.faults:
                ready.set()

        sub = bus.TypedSubscriber(session, keys.state, HandState, on_state)
        pub = bus.MsgPublisher(session, keys.setpoint, express=True)  # one hand: each set-point flushed
        hal = subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
        try:
            if not ready.wait(15.0):
                raise SystemExit("the HAL never published a clean state")
            # From here on this process only publishes and observes, as during the baseline: decoding
            # 1000 HandStates a second here would delay the observer and bias the comparison.
            sub.close()
            time.sleep(1.0)  # let the loop settle before measuring
            end = time.monotonic() + seconds
            k = 0
            while time.monotonic() < end:
                k += 1
                value = unique_value(k, 0.4)  # never a value the baseline used
                msg = JointSetpoint(
                    hand=HAND, seq=k, stamp_ns=time.time_ns(), names=["motor_finger1"], position=[value]
                )
                sent.append((value, time.monotonic_ns()))
                pub.put(msg)
                time.sleep(CHANGE_EVERY_S)
            time.sleep(0.1)
        finally:
            out = stop(hal)
            if not ready.is_set():
                sub.close()
            pub.close()
    lines = [line for line in out.splitlines() if line.startswith("{")]
    if not lines:
        raise SystemExit("the HAL printed no statistics")
    return json.loads(lines[-1]), sent


def cpu_pressure() -> float:
    """Linux PSI ``some avg10`` of the CPU (% of time something waited for a CPU); NaN if unknown.

    Reported with the figures: on a shared host, others' load shows up as jitter here.
    """
    try:
        first = Path("/proc/pressure/cpu").read_text().splitlines()[0]
        return float(dict(kv.split("=") for kv in first.split()[1:])["avg10"])
    except (OSError, ValueError, KeyError, IndexError):
        return math.nan


def _over_time(_signum: int, _frame: object) -> None:
    raise TimeoutError(f"benchmark over its {HARD_LIMIT_S:g} s limit")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=7.0, help="measured time per variant (max 20)")
    parser.add_argument("--raw-loop", nargs=3, metavar=("STATE", "CMD", "SERVICE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    seconds = min(max(args.seconds, 2.0), 20.0)
    if args.raw_loop:
        print(json.dumps(raw_loop(Endpoints(*args.raw_loop), seconds)))
        return 0

    signal.signal(signal.SIGALRM, _over_time)
    signal.alarm(int(HARD_LIMIT_S))
    pressure_before = cpu_pressure()
    emu, endpoints = start_emulator()
    try:
        probe = XBot2Client(endpoints, service_timeout_s=2.0)
        try:
            names = probe.get_joint_names()
        finally:
            probe.close()
        observer = Observer(endpoints.state, names.index("motor_finger1"), len(names))
        observer.start()
        try:
            worker = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--seconds",
                    str(seconds),
                    "--raw-loop",
                    endpoints.state,
                    endpoints.command,
                    endpoints.service,
                ],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=seconds + 20,
            )
            if worker.returncode != 0:
                raise SystemExit(f"baseline loop failed:\n{worker.stderr}")
            base = json.loads(worker.stdout.strip().splitlines()[-1])
            base_lat = observer.latencies_us([(v, t) for v, t in base["sent"]])
            time.sleep(1.2)  # the emulator releases the baseline's claim (1 s timeout) before zee starts
            hal_stats, sent = run_zee(endpoints, observer, seconds)
            zee_lat = observer.latencies_us(sent)
        finally:
            observer.close()
    finally:
        stop(emu)
    signal.alarm(0)

    result = {
        "loop_hz": round(hal_stats["rate_hz"], 1),
        "p99_jitter_us": round(hal_stats["jitter_p99_us"], 1),
        "p50_jitter_us": round(hal_stats["jitter_p50_us"], 1),
        "work_p99_us": round(hal_stats["work_p99_us"], 1),
        "overruns": hal_stats["overruns"],
        "latency_p50_us": round(pct(zee_lat, 50), 1),
        "latency_p99_us": round(pct(zee_lat, 99), 1),
        "latency_samples": len(zee_lat),
        "latency_lost": len(sent) - len(zee_lat),
        "baseline_loop_hz": round(base["rate_hz"], 1),
        "baseline_p99_jitter_us": round(base["jitter_p99_us"], 1),
        "baseline_p50_jitter_us": round(base["jitter_p50_us"], 1),
        "baseline_overruns": base["overruns"],
        "baseline_latency_p50_us": round(pct(base_lat, 50), 1),
        "baseline_latency_p99_us": round(pct(base_lat, 99), 1),
        "baseline_latency_samples": len(base_lat),
        "emulator_period_ms": 1.0,
        "host_cpu_pressure_avg10": [pressure_before, cpu_pressure()],
        "rate_target_hz": RATE_HZ,
    }
    print(
        f"hal_heri  loop {result['loop_hz']} Hz  jitter p50/p99 {result['p50_jitter_us']}/"
        f"{result['p99_jitter_us']} us  set-point→applied p50/p99 {result['latency_p50_us']}/"
        f"{result['latency_p99_us']} us  ({result['latency_samples']} samples)"
    )
    print(
        f"baseline  loop {result['baseline_loop_hz']} Hz  jitter p50/p99 {result['baseline_p50_jitter_us']}/"
        f"{result['baseline_p99_jitter_us']} us  command→applied p50/p99 {result['baseline_latency_p50_us']}/"
        f"{result['baseline_latency_p99_us']} us  ({result['baseline_latency_samples']} samples)"
    )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
