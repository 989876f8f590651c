"""Fleet benchmark: one commander process driving N hands at R Hz.

The hands live in two "host" processes that speak the HAL side of the wire exactly (HandState out at R Hz
with absolute-deadline pacing, JointSetpoint in, a liveliness token and a ``hal/info`` answer per hand) but
share one loop and one session per process, so that the benchmark measures the commander, not a machine
running N Python HAL loops. Every hand is commanded with a slow goal, so all of them stream live
trajectories. Per hand, the hosts record the arrival period of set-points (jitter = |period − 1/R|), the gaps
in their sequence numbers (dropped) and their latency from the commander's stamp (same clock).

For N in a rising series, the largest N whose p99 set-point period jitter stays below 1 ms with no dropped
set-point is reported. The baseline, measured in the same run at that N: the "floor", a bare Zenoh loop in
the commander's place (ticks, reads the states, sends each hand a fixed set-point, no control) — what this
machine and Zenoh give before any commander work. The commander runs its control loop under SCHED_FIFO
(``--rt-priority``, as a deployment on a busy machine would; 0 turns it off), and so does the floor.

A stack that does not come up (a hand not ready within the wait) ends its ramp with a failed row that says why
(``error``), and the run goes on.

For N in the same series the floor is ramped too, with the same criterion: ``floor_hands`` is the largest N it
holds (``floor_capped`` when it held the whole series), ``hands_vs_floor`` the commander's share of it.

The CPU time of the commander's process (and of the floor's) per hand and tick — per set-point the hosts received —
is measured over each window too (``cpu_us_per_hand_tick``): unlike jitter, it hardly depends on what else the
machine runs.

Last line: one JSON object with hands, rate_hz, p99_jitter_us, dropped, the floor's figures, CPU per hand and tick
(cpu_us_per_hand_tick, floor_cpu_us_per_hand_tick, cpu_vs_floor, at the commander's N), both series and how
loaded the machine was (cpus, loadavg_start, loadavg_end: figures on a busy machine are indicative only).
Usage: python bench/fleet.py [--rate 500] [--seconds 3] [--series 16,32,48,64,80,96] [--rt-priority 10]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._load import MachineLoad  # noqa: E402
from schemas.messages import GraspGoal, HalInfo, HandState, JointSetpoint  # noqa: E402
from zee import bus  # noqa: E402
from zee.client import HandClient  # noqa: E402
from zee.hal import hal_info_key  # noqa: E402
from zee.hands import bundled  # noqa: E402
from zee.realtime import make_realtime  # noqa: E402
from zee.stack import Stack  # noqa: E402

JOINT = "drive_joint"  # the parallel gripper's single actuator
HOSTS = 2
STATS = "bench/fleet/stats"


def host_process(hands: list[str], rate: float) -> None:
    """HAL side of `hands`: publish their states at `rate`, follow and time their set-points."""
    space = bus.KeySpace()
    period_ns = round(1e9 / rate)
    position = {h: 0.0 for h in hands}
    arrivals: dict[str, list[int]] = {h: [] for h in hands}
    latencies: dict[str, list[int]] = {h: [] for h in hands}
    seqs: dict[str, list[int]] = {h: [] for h in hands}
    decoder = msgspec.msgpack.Decoder(JointSetpoint)
    lock = threading.Lock()

    def on_setpoint(sample: zenoh.Sample) -> None:
        now, wall = time.monotonic_ns(), time.time_ns()
        keys.see(str(sample.key_expr))
        setpoint = decoder.decode(sample.payload.to_bytes())
        with lock:
            arrivals[setpoint.hand].append(now)
            latencies[setpoint.hand].append(wall - setpoint.stamp_ns)
            seqs[setpoint.hand].append(setpoint.seq)
            position[setpoint.hand] = setpoint.position[0]

    def stats(query: zenoh.Query) -> None:
        with lock:
            query.reply(query.key_expr, json.dumps({"arrivals": arrivals, "seqs": seqs, "latencies": latencies}))
            for h in hands:
                arrivals[h].clear()
                latencies[h].clear()
                seqs[h].clear()

    encoder = msgspec.msgpack.Encoder()
    with bus.open_session() as session:
        publishers = {h: bus.MsgPublisher(session, space.hand(h).state) for h in hands}

        def info(query: zenoh.Query) -> None:  # as a HAL answers: rate, and the session all these hands share
            hand = str(query.key_expr).split("/")[-3]
            reply = HalInfo(hand, "bench", rate, [JOINT], session=str(session.zid()))
            query.reply(query.key_expr, encoder.encode(reply), encoding=bus.MSGPACK)

        infos = [session.declare_queryable(hal_info_key(space.hand(h)), info) for h in hands]
        tokens = [bus.declare_alive(session, space.hand(h).alive("hal")) for h in hands]
        # One subscriber for all the host's hands (named <host>-<n>): zenoh-python runs each callback
        # subscriber on its own Python thread, and one thread per hand would only fight for the GIL.
        keys = bus.KeyCache(session)
        sub = session.declare_subscriber(f"{space.base}/{group_of(hands[0])}-$*/setpoint", on_setpoint)
        queryable = session.declare_queryable(stats_key(hands), stats)
        stop = bus.StopEvent()
        with bus.stop_on_signals(stop):
            seq, deadline = 0, time.monotonic_ns()
            while not stop.is_set():
                stamp = time.time_ns()
                for k, h in enumerate(hands):  # one batch per tick, flushed by the last state
                    state = HandState(h, seq, stamp, [JOINT], [position[h]], [0.0], [0.0])
                    publishers[h].put(state, flush=k == len(hands) - 1)
                seq += 1
                deadline += period_ns
                delay = deadline - time.monotonic_ns()
                if delay > 0:
                    time.sleep(delay / 1e9)
                elif delay < -period_ns:
                    deadline = time.monotonic_ns()
        for declared in (queryable, sub, *tokens, *infos):
            declared.undeclare()
        for publisher in publishers.values():
            publisher.close()
        keys.close()


def floor_process(hands: list[str], rate: float, rt_priority: int) -> None:
    """The baseline in the commander's place: tick, read the states, send every hand a fixed set-point."""
    space = bus.KeySpace()
    period_ns = round(1e9 / rate)
    make_realtime(rt_priority)
    with bus.open_session() as session:
        states = bus.TypedSubscriber(session, space.all_hands("state"), HandState)
        publishers = [bus.MsgPublisher(session, space.hand(h).setpoint) for h in hands]
        last = [k + 1 == len(hands) or group_of(hands[k + 1]) != group_of(h) for k, h in enumerate(hands)]
        stop = bus.StopEvent()
        with bus.stop_on_signals(stop):
            seq, deadline = 0, -(-time.monotonic_ns() // period_ns) * period_ns
            while not stop.is_set():
                delay = deadline - time.monotonic_ns()
                if delay > 0:
                    time.sleep(delay / 1e9)
                seq += 1
                for k, h in enumerate(hands):
                    publishers[k].put(JointSetpoint(h, seq, time.time_ns(), [JOINT], [0.0]), flush=last[k])
                states.drain_latest(lambda _state, _sample: None)  # as the commander reads them
                deadline += period_ns
        states.close()
        for publisher in publishers:
            publisher.close()


def group_of(hand: str) -> str:
    return hand.rsplit("-", 1)[0]


def stats_key(group: list[str]) -> str:
    return f"bench/fleet/stats/{group_of(group[0])}"


def cpu_seconds(pid: int) -> float:
    """CPU time the process has used so far, all its threads (Zenoh's included), user and system."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def collect(session: zenoh.Session, groups: list[list[str]], rate: float, seconds: float,
            driver: int) -> dict[str, float]:
    """Discard what the hosts measured so far, wait `seconds`, then fetch and summarise their figures.

    ``driver``: the pid of the process in the commander's place, whose CPU time per set-point the hosts received
    is measured over the window: a cost that, unlike jitter, hardly depends on what else the machine runs. (Per
    set-point received, not per tick due: a loop that falls behind skips ticks, or bunches them.)"""
    for group in groups:
        list(session.get(stats_key(group), timeout=5))
    cpu = cpu_seconds(driver)
    time.sleep(seconds)
    cpu = cpu_seconds(driver) - cpu
    periods: list[np.ndarray] = []
    latencies: list[np.ndarray] = []
    dropped = received = 0
    for group in groups:
        reply = next(iter(session.get(stats_key(group), timeout=10)))
        assert reply.ok is not None, f"host {group_of(group[0])} did not answer"
        data = json.loads(reply.ok.payload.to_bytes())
        for h in group:
            arrivals, seqs = np.array(data["arrivals"][h]), np.array(data["seqs"][h])
            received += len(seqs)
            latencies.append(np.array(data["latencies"][h]) / 1e3)
            if len(seqs) > 1:
                periods.append(np.diff(arrivals) / 1e3)
                dropped += int(np.sum(np.diff(seqs) - 1))
    jitter = np.abs(np.concatenate(periods) - 1e6 / rate) if periods else np.array([np.inf])
    latency = np.concatenate(latencies) if latencies else np.array([np.inf])
    n = sum(len(g) for g in groups)
    return {"hands": n, "p99_jitter_us": round(float(np.percentile(jitter, 99)), 1), "dropped": dropped,
            "received_fraction": round(received / (n * rate * seconds), 3),
            "latency_p50_us": round(float(np.percentile(latency, 50)), 1),
            "latency_p99_us": round(float(np.percentile(latency, 99)), 1),
            "cpu_us_per_hand_tick": round(cpu / max(received, 1) * 1e6, 2)}


def measure(n: int, rate: float, seconds: float, rt_priority: int, floor: bool = False) -> dict[str, float]:
    """One run with N hands, driven by the commander (or by the floor loop)."""
    hosts = min(HOSTS, n)
    groups = [[f"fleet{k}-{i:03d}" for i in range(k * n // hosts, (k + 1) * n // hosts)] for k in range(hosts)]
    hands = [h for group in groups for h in group]
    gripper = bundled()["parallel_gripper"]
    log_dir = Path(os.environ.get("TMPDIR", "/tmp")) / f"zee-bench-fleet-{n}{'-floor' if floor else ''}"
    with Stack(bus.free_port(), log_dir=log_dir) as stack:
        for k, group in enumerate(groups):
            stack.add(f"host{k}", "bench.fleet", ["--role", "host", "--rate", str(rate), *group])
        if floor:
            driver = stack.add("floor", "bench.fleet", ["--role", "floor", "--rate", str(rate),
                                               "--rt-priority", str(rt_priority), *hands])
            for h in hands:
                stack.wait_ready(h, 60, services=("hal",))
            time.sleep(1.5)
            assert driver.process is not None
            return collect(stack.session, groups, rate, seconds, driver.process.pid)
        stack.extractor(*(f"{h}={gripper[0]},{gripper[1]}" for h in hands), catalogs=log_dir / "catalogs")
        commander = stack.commander(rt_priority=rt_priority)
        for h in hands:
            stack.wait_ready(h, 120)
        session = stack.session
        assert session is not None
        time.sleep(1.0)
        for h in hands:  # slow goals: every hand streams a live trajectory during the whole window
            with HandClient(session, h) as client:
                client.send(GraspGoal("single_joint_multiple_tips_2", [JOINT], closure=100.0, max_velocity=0.05))
        time.sleep(0.5)
        assert commander.process is not None
        return collect(session, groups, rate, seconds, commander.process.pid)


def passes(row: dict[str, float]) -> bool:
    return row["p99_jitter_us"] < 1000 and row["dropped"] == 0 and row["received_fraction"] > 0.97


def report(what: str, row: dict[str, float], rate: float) -> None:
    print(f"{what}: {row['hands']:4d} hands at {rate:.0f} Hz: p99 jitter {row['p99_jitter_us']:7.1f} µs, dropped "
          f"{row['dropped']}, received {row['received_fraction']:.3f}, latency p50/p99 {row['latency_p50_us']:.0f}/"
          f"{row['latency_p99_us']:.0f} µs, CPU {row['cpu_us_per_hand_tick']:.1f} µs/hand/tick "
          f"{'ok' if passes(row) else 'FAIL'}", file=sys.stderr)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate", type=float, default=500.0, help="HAL rate in Hz (default 500)")
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring window per N (default 3)")
    parser.add_argument("--series", default="16,32,48,64,80,96",
                        help="the N to try, rising; stops at the first failure")
    parser.add_argument("--rt-priority", type=int, default=10,
                        help="the commander's (and the floor's) --rt-priority; 0: normal scheduling (default 10)")
    parser.add_argument("--role", choices=["host", "floor"], help=argparse.SUPPRESS)
    parser.add_argument("hands", nargs="*", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "host":
        host_process(args.hands, args.rate)
        return 0
    if args.role == "floor":
        floor_process(args.hands, args.rate, args.rt_priority)
        return 0
    os.chdir(ROOT)  # the hosts run as `python -m bench.fleet`
    load = MachineLoad()
    series = [int(v) for v in args.series.split(",")]

    def ramp(what: str, floor: bool) -> list[dict[str, Any]]:
        """The series, rising, up to and including the first N that fails the criterion."""
        rows: list[dict[str, Any]] = []
        for n in series:
            try:
                row = measure(n, args.rate, args.seconds, args.rt_priority, floor=floor)
            except TimeoutError as e:  # a stack that never came up: said in the row, and the run goes on
                print(f"{what}: {n:4d} hands: {e} FAIL", file=sys.stderr)
                rows.append({"hands": n, "error": str(e), "ok": False})
                break
            report(what, row, args.rate)
            rows.append({**row, "ok": passes(row)})
            if not passes(row):
                break
        return rows

    results = ramp("commander", floor=False)
    passing = [r for r in results if r["ok"]]
    best = passing[-1] if passing else results[0]
    # The floor ramps over the same series with the same criterion: floor_hands is what this machine and Zenoh
    # allow in this run, the commander's hands are judged against it (hands >= 0.9 x floor_hands).
    floor_rows = ramp("floor    ", floor=True)
    floor_passing = [r for r in floor_rows if r["ok"]]
    at_best = next((r for r in floor_rows if r["hands"] == best["hands"]), None)
    if at_best is None:
        at_best = measure(int(best["hands"]), args.rate, args.seconds, args.rt_priority, floor=True)
        report("floor    ", at_best, args.rate)
    hands = best["hands"] if passing else 0
    floor_hands = floor_passing[-1]["hands"] if floor_passing else 0
    print(load.describe() + " (figures on a busy machine are indicative only)", file=sys.stderr)
    cpu, floor_cpu = best.get("cpu_us_per_hand_tick"), at_best.get("cpu_us_per_hand_tick")
    print(json.dumps({"hands": hands, "rate_hz": args.rate,
                      "p99_jitter_us": best.get("p99_jitter_us"), "dropped": best.get("dropped"),
                      "rt_priority": args.rt_priority, "floor_hands": floor_hands,
                      # the floor at the commander's N, as before:
                      "floor_p99_jitter_us": at_best.get("p99_jitter_us"), "floor_dropped": at_best.get("dropped"),
                      "floor_capped": bool(floor_passing) and floor_hands == series[-1],  # passed the whole series
                      "hands_vs_floor": round(hands / floor_hands, 3) if floor_hands else None,
                      # CPU time of the commander's process (and of the floor's) per hand and tick, at that N:
                      "cpu_us_per_hand_tick": cpu, "floor_cpu_us_per_hand_tick": floor_cpu,
                      "cpu_vs_floor": round(cpu / floor_cpu, 2) if cpu and floor_cpu else None,
                      "series": results, "floor_series": floor_rows, **load.report()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
