"""Recorder benchmark: sustained messages/s recorded with zero loss, and what recording costs the control path.

(About 480 lines: a benchmark that runs as one script, its child roles included.)

Every party is its own OS process on loopback (explicit tcp/127.0.0.1 endpoints, no scouting), as in a
deployment: the recorder (``python -m zee.recorder record``), Python publishers of HandState (16 joints with
position, velocity, effort, 580 B msgpack, noisy values like a real sensor), and a subscriber standing in for a
controller.

1. Throughput, per log format (msgpack, the default; json; json with zstd level 1): a ramp of offered rates,
   each for --seconds, spread over 8 keys, new keys per step. A step passes when the log holds every message
   published (counted per key in the finished file's statistics), the publisher reached the offered rate, and
   the recorder's queue drained within about its flush interval after the step (it kept up rather than
   buffered). ``msgs_per_s`` is the best passing step of the default format. Publishers use
   CongestionControl.BLOCK here, so Zenoh itself never drops and every loss is the recorder's; step ``drop``
   repeats the target rate with DROP publishers (what zee services use) and, for comparison, the same with a
   subscriber that does nothing, to show what Zenoh + the OS lose by themselves.
2. Control-path latency: a 1 kHz HandState stream publisher -> subscriber (stamp_ns vs receive wall clock),
   alone, with a second subscriber that does nothing (the cost of fan-out alone), with the recorder, and the
   first and last again with a background load of other publishers; interleaved repetitions, samples pooled.

Also measured in the same run: ``raw_writer_msgs_per_s``, the ``mcap`` package's plain writer writing the same
payload to a file (no Zenoh, no validation): the recorder is judged against it (``raw_writer_ratio``).
And what the recorder costs against what receiving alone costs: ``recorder_cpu_us_per_msg`` (the recorder
process's CPU per message at the reported rate, every thread) and ``subscriber_floor_cpu_us_per_msg`` (a
subscriber that only counts, at the first rate): on 2 cores shared with the publishers, the floor bounds any
Python recorder's rate.

Last line: one JSON object with msgs_per_s, lost (at msgs_per_s; lost_total over every step tried),
raw_writer_msgs_per_s, the latency figures and how loaded the machine was (``load``: cpus, load averages at the
start and the end; figures on a busy machine are indicative only).
Usage: python bench/record.py [--seconds S] [--rates 50000,100000,...] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from bench._load import MachineLoad  # noqa: E402
from schemas.messages import MSGPACK_ENCODER, HandState, msgpack_decoder  # noqa: E402
from schemas.recorder import Empty, RecorderStatus  # noqa: E402
from zee import bus  # noqa: E402

PY = sys.executable
JOINTS = [f"j{i}" for i in range(16)]
KEYS_PER_STEP = 8
SPACE = bus.KeySpace()
CONTROL_KEY = SPACE.hand("ctl").state  # the control stream whose latency is measured


# =========================================================================== child roles


def _session(listen: str | None, connect: str | None) -> Any:
    return bus.open_session(bus.peer_config([listen] if listen else [bus.loopback(0)], [connect] if connect else []))


def role_publish(args: argparse.Namespace) -> None:
    """Publish HandState on ``--keys`` keys at ``--rate`` msg/s in total for ``--seconds``; report counts."""
    cc = zenoh.CongestionControl.BLOCK if args.cc == "block" else zenoh.CongestionControl.DROP
    rng = random.Random(1)
    with _session(None, args.connect) as s:
        keys = [SPACE.hand(f"{args.tag}h{k}").state for k in range(args.keys)]
        pubs = [s.declare_publisher(k, encoding=bus.MSGPACK, congestion_control=cc) for k in keys]
        # Sensor-like values: every number changes every sample (compression and float formatting see real
        # work), drawn from a pool larger than a chunk so zstd cannot exploit repeats.
        pool = [[rng.uniform(-1, 1) for _ in JOINTS] for _ in range(1024)]
        states = [HandState(hand=f"{args.tag}h{k}", seq=0, stamp_ns=0, names=JOINTS, position=pool[0],
                            velocity=pool[0], effort=pool[0]) for k in range(args.keys)]
        time.sleep(args.settle)
        n = int(args.rate * args.seconds)
        encode = MSGPACK_ENCODER.encode
        t0 = time.perf_counter()
        i = 0
        while i < n:
            # Publish in bursts of whatever is due: per-message sleeps are far coarser than 10 us.
            due = min(n, int((time.perf_counter() - t0) * args.rate) + 1)
            while i < due:
                k = i % args.keys
                st = states[k]
                st.stamp_ns = time.time_ns()
                st.position, st.velocity, st.effort = pool[i & 1023], pool[(i + 341) & 1023], pool[(i + 682) & 1023]
                pubs[k].put(encode(st))
                st.seq += 1
                i += 1
            ahead = t0 + i / args.rate - time.perf_counter()
            if ahead > 0:
                time.sleep(ahead)
        elapsed = time.perf_counter() - t0
        print(json.dumps({"published": n, "per_key": {keys[k]: states[k].seq for k in range(args.keys)},
                          "achieved": n / elapsed}), flush=True)
        time.sleep(0.5)  # let the last batches leave before the session closes
        for p in pubs:
            p.undeclare()


def role_null(args: argparse.Namespace) -> None:
    """A subscriber that only counts (baseline of what Zenoh delivers); prints the count on stdin EOF."""
    count = [0]

    def cb(_sample: zenoh.Sample) -> None:
        count[0] += 1

    with _session(args.listen, args.connect) as s:
        sub = s.declare_subscriber(SPACE.all, cb)
        time.sleep(0.5 if args.connect else 0)  # joined a mesh: let the subscription propagate
        print("ready", flush=True)
        sys.stdin.read()
        sub.undeclare()
        print(json.dumps({"received": count[0], "cpu_s": cpu_seconds(os.getpid())}), flush=True)


def role_latency_sub(args: argparse.Namespace) -> None:
    """Receive ``zee/ctl/state`` and report one-way latency percentiles (us) on stdin EOF."""
    lat: list[int] = []
    dec = msgpack_decoder(HandState)

    def cb(sample: zenoh.Sample) -> None:
        now = time.time_ns()
        lat.append(now - dec.decode(sample.payload.to_bytes()).stamp_ns)

    with _session(args.listen, args.connect) as s:
        sub = s.declare_subscriber(CONTROL_KEY, cb)
        print("ready", flush=True)
        sys.stdin.read()
        sub.undeclare()
    print(json.dumps({"lat_ns": lat}), flush=True)


def role_latency_pub(args: argparse.Namespace) -> None:
    """1 kHz control stream on ``zee/ctl/state`` (a HAL's rate class), paced by sleep like the HAL loop."""
    with _session(None, args.connect) as s:
        pub = bus.MsgPublisher(s, CONTROL_KEY)
        st = HandState(hand="ctl", seq=0, stamp_ns=0, names=JOINTS, position=[0.0] * 16, velocity=[0.0] * 16,
                       effort=[0.0] * 16)
        time.sleep(args.settle)
        n = int(args.seconds * 1000)
        t0 = time.perf_counter()
        for i in range(n):
            st.seq, st.stamp_ns = i, time.time_ns()
            pub.put(st)
            ahead = t0 + (i + 1) / 1000 - time.perf_counter()
            if ahead > 0:
                time.sleep(ahead)
        time.sleep(0.3)
        pub.close()
        print(json.dumps({"published": n}), flush=True)


def _percentiles(lat_ns: Sequence[int]) -> dict[str, float]:
    if not lat_ns:
        return {"n": 0}
    xs = sorted(lat_ns)

    def q(p: float) -> float:
        return round(xs[min(len(xs) - 1, int(p * len(xs)))] / 1e3, 1)

    return {"n": len(xs), "p50_us": q(0.50), "p90_us": q(0.90), "p99_us": q(0.99), "max_us": round(xs[-1] / 1e3, 1)}


def sensor_payloads(n: int = 1024, seed: int = 1) -> list[bytes]:
    """``n`` HandState payloads as the publishers send them (16 joints, noisy position, velocity, effort)."""
    rng = random.Random(seed)
    pool = [[rng.uniform(-1, 1) for _ in JOINTS] for _ in range(n)]
    return [MSGPACK_ENCODER.encode(HandState(hand="rawh0", seq=i, stamp_ns=time.time_ns(), names=JOINTS,
                                             position=pool[i], velocity=pool[(i + 341) % n],
                                             effort=pool[(i + 682) % n])) for i in range(n)]


def raw_writer_rate(tmp: Path, messages: int = 300_000) -> float:
    """Messages/s of the ``mcap`` package's plain writer (zstd chunks, its defaults) writing the benchmark's payload
    to a file, in this process: what the file format allows on this machine, the recorder's yardstick."""
    from mcap.writer import CompressionType, Writer

    from zee.log.schema import json_schema

    payloads = sensor_payloads()
    path = tmp / "raw-writer.mcap"
    with open(path, "wb") as f:
        t0 = time.perf_counter()
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="zee", library="bench")
        sid = w.register_schema("HandState", "jsonschema", json_schema(HandState))
        channels = [w.register_channel(SPACE.hand(f"rawh{k}").state, "msgpack", sid) for k in range(KEYS_PER_STEP)]
        for i in range(messages):
            now = time.time_ns()
            w.add_message(channels[i % KEYS_PER_STEP], log_time=now, data=payloads[i & 1023], publish_time=now,
                          sequence=i)
        w.finish()
        elapsed = time.perf_counter() - t0
    path.unlink()
    return messages / elapsed


# =========================================================================== orchestration


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds a process has used so far (every thread, Zenoh's included)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def child(role: str, *extra: str, stdin: bool = False) -> subprocess.Popen[str]:
    return subprocess.Popen([PY, __file__, "--role", role, *extra], stdout=subprocess.PIPE, text=True,
                            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL, cwd=ROOT)


def wait_ready(p: subprocess.Popen[str]) -> None:
    assert p.stdout is not None
    line = p.stdout.readline()
    if line.strip() != "ready":
        raise RuntimeError(f"child did not start: {line!r}")


def finish(p: subprocess.Popen[str], timeout: float = 30) -> dict[str, Any]:
    out, _ = p.communicate(timeout=timeout)
    lines = out.strip().splitlines()
    if p.returncode != 0 or not lines:
        raise RuntimeError(f"child {p.args} failed with {p.returncode}: {out[-500:]!r}")
    return json.loads(lines[-1])


class RecorderProc:
    """``python -m zee.recorder record`` listening on a port, controlled over its queryables."""

    def __init__(self, out: Path, fmt: str, port: int, control: zenoh.Session, connect: str | None = None,
                 extra: Sequence[str] = ()) -> None:
        self.port, self.control = port, control
        cmd = [PY, "-m", "zee.recorder", "record", "-o", str(out), "--format", fmt, "--listen", bus.loopback(port),
               *extra]
        if connect:
            cmd += ["--connect", connect]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
        deadline = time.monotonic() + 20
        while True:
            try:
                self.status()
                break
            except bus.RpcError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise RuntimeError("recorder did not come up") from None
                time.sleep(0.2)

    def status(self) -> RecorderStatus:
        return bus.call(self.control, SPACE.recorder("status"), Empty(), RecorderStatus, timeout=5.0)

    def wait_drained(self, expected: int, timeout: float = 60.0) -> float:
        """Seconds until the recorder holds ``expected`` messages (inf on timeout)."""
        start = time.monotonic()
        while time.monotonic() - start < timeout:
            st = self.status()
            if st.messages >= expected and st.queue == 0:
                return time.monotonic() - start
            time.sleep(0.02)
        return math.inf

    def stop(self) -> RecorderStatus:
        self.proc.send_signal(signal.SIGINT)
        out, _ = self.proc.communicate(timeout=60)
        return RecorderStatus(**json.loads(out.strip().splitlines()[-1]))

    def kill(self) -> None:
        """Make sure the process is gone (after a failure: a finished one is left alone)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate()


def channel_counts(path: Path) -> dict[str, int]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    return {c.topic: summary.statistics.channel_message_counts.get(c.id, 0) for c in summary.channels.values()}


def throughput(stack: contextlib.ExitStack, variant: str, rates: Sequence[int], seconds: float, tmp: Path,
               control_port: int) -> dict[str, Any]:
    fmt, _, level = variant.partition("-zstd")
    port = bus.free_port()
    out = tmp / f"bench-{variant}.mcap"
    with bus.open_session(bus.peer_config([bus.loopback(control_port)], [bus.loopback(port)])) as control:
        rec = RecorderProc(out, fmt, port, control, extra=["--zstd-level", level] if level else [])
        stack.callback(rec.kill)
        base = rec.status().messages  # liveliness and other early samples
        tag = variant.replace("-", "")
        steps: list[dict[str, Any]] = []
        published: dict[str, int] = {}
        for n, rate in enumerate(rates):
            cpu_before = cpu_seconds(rec.proc.pid)
            pub = child("pub", "--connect", bus.loopback(port), "--rate", str(rate), "--seconds", str(seconds),
                        "--keys", str(KEYS_PER_STEP), "--tag", f"{tag}{n}", "--cc", "block")
            queue_max = 0
            while pub.poll() is None:  # sample the recorder's queue while the step runs (5 Hz: a light load)
                queue_max = max(queue_max, rec.status().queue)
                time.sleep(0.2)
            res = finish(pub, timeout=seconds + 60)
            published.update(res["per_key"])
            expected = base + sum(published.values())
            drain = rec.wait_drained(expected)
            cpu_us = (cpu_seconds(rec.proc.pid) - cpu_before) / max(res["published"], 1) * 1e6
            st = rec.status()
            base = st.messages - sum(published.values())  # liveliness of the publisher came and went
            steps.append({"offered": rate, "achieved": round(res["achieved"]), "published": res["published"],
                          "drain_s": round(drain, 3), "queue_max": queue_max, "cpu_us_per_msg": round(cpu_us, 2)})
            print(f"  {variant} {rate:>7} msg/s offered: achieved {res['achieved']:.0f}, drained in {drain:.2f} s, "
                  f"queue max {queue_max}, {cpu_us:.1f} CPU-us per message", file=sys.stderr, flush=True)
            if drain == math.inf or res["achieved"] < 0.97 * rate:
                break  # the next, higher rate cannot pass either
        final = rec.stop()
    counts = channel_counts(out)
    best = 0
    for n, step in enumerate(steps):
        keys = [k for k in published if k.startswith(f"{SPACE.base}/{tag}{n}h")]
        got = sum(counts.get(k, 0) for k in keys)
        step["recorded"] = got
        step["lost"] = step["published"] - got
        step["ok"] = step["lost"] == 0 and step["achieved"] >= 0.97 * step["offered"] and step["drain_s"] <= 0.6
        if step["ok"]:
            best = max(best, step["offered"])
    size = out.stat().st_size
    total = sum(s["recorded"] for s in steps)
    at_rate = next((s for s in steps if s["offered"] == best), steps[0])
    return {"format": variant, "msgs_per_s": best, "lost": sum(s["lost"] for s in steps),
            "lost_at_rate": at_rate["lost"], "cpu_us_per_msg_at_rate": at_rate["cpu_us_per_msg"],
            "dropped": final.dropped,
            "bytes_per_msg": round(size / max(total, 1), 1), "steps": steps}


def drop_run(stack: contextlib.ExitStack, rate: int, seconds: float, tmp: Path, control_port: int) -> dict[str, Any]:
    """The target rate with DROP publishers (as zee services publish), recorder vs a do-nothing subscriber."""
    port = bus.free_port()
    out = tmp / "bench-drop.mcap"
    with bus.open_session(bus.peer_config([bus.loopback(control_port)], [bus.loopback(port)])) as control:
        rec = RecorderProc(out, "msgpack", port, control)
        stack.callback(rec.kill)
        pub = child("pub", "--connect", bus.loopback(port), "--rate", str(rate), "--seconds", str(seconds),
                    "--keys", str(KEYS_PER_STEP), "--tag", "d", "--cc", "drop")
        res = finish(pub, timeout=seconds + 60)
        time.sleep(1.0)
        rec.stop()
    counts = channel_counts(out)
    recorded = sum(counts.get(k, 0) for k in res["per_key"])
    port = bus.free_port()
    null = child("null", "--listen", bus.loopback(port), stdin=True)
    wait_ready(null)
    pub = child("pub", "--connect", bus.loopback(port), "--rate", str(rate), "--seconds", str(seconds),
                "--keys", str(KEYS_PER_STEP), "--tag", "n", "--cc", "drop")
    res2 = finish(pub, timeout=seconds + 60)
    time.sleep(0.5)
    null_got = finish(null)["received"]
    return {"offered": rate, "recorder_lost": res["published"] - recorded,
            "null_subscriber_lost": res2["published"] - null_got}


def subscriber_floor(rate: int, seconds: float) -> float:
    """CPU-us per message of a subscriber that only counts, its own process, BLOCK publishers at ``rate``: what
    receiving alone costs (Zenoh's threads and one Python callback per sample), the floor under the recorder's."""
    port = bus.free_port()
    null = child("null", "--listen", bus.loopback(port), stdin=True)
    wait_ready(null)
    idle = cpu_seconds(null.pid)
    pub = child("pub", "--connect", bus.loopback(port), "--rate", str(rate), "--seconds", str(seconds),
                "--keys", str(KEYS_PER_STEP), "--tag", "f", "--cc", "block")
    finish(pub, timeout=seconds + 60)
    time.sleep(0.5)
    got = finish(null)
    return (got["cpu_s"] - idle) / max(got["received"], 1) * 1e6


LATENCY_RUNS = (  # (name, second subscriber, background load?)
    ("without_recorder", None, False),
    ("with_null_subscriber", "null", False),  # a second subscriber that does nothing: the cost of fan-out alone
    ("with_recorder", "recorder", False),
    ("without_recorder_loaded", None, True),
    ("with_recorder_loaded", "recorder", True),
)


def latency(seconds: float, tmp: Path, load_rate: int, reps: int) -> dict[str, Any]:
    """One-way latency of a 1 kHz stream, alone, with a do-nothing second subscriber, with the recorder;
    idle and with a background load of other publishers. Conditions are interleaved ``reps`` times and
    the samples pooled, so drifting background load on the host hits every condition alike."""
    pooled: dict[str, list[int]] = {name: [] for name, _, _ in LATENCY_RUNS}
    recorded: dict[str, int] = {}
    for rep in range(reps):
        for name, other, loaded in LATENCY_RUNS:
            port = bus.free_port()  # the subscriber is the seed; everyone else joins it (gossip meshes)
            sub = child("latency-sub", "--listen", bus.loopback(port), stdin=True)
            wait_ready(sub)
            with contextlib.ExitStack() as stack:
                rec = null = None
                if other == "recorder":
                    control = stack.enter_context(bus.open_session(bus.peer_config(connect=[bus.loopback(port)])))
                    rec = RecorderProc(tmp / f"lat-{name}-{rep}.mcap", "msgpack", bus.free_port(), control,
                                       connect=bus.loopback(port))
                    stack.callback(rec.kill)
                elif other == "null":
                    null = child("null", "--listen", bus.loopback(bus.free_port()), "--connect", bus.loopback(port),
                                 stdin=True)
                    wait_ready(null)
                bg = None
                if loaded:
                    bg = child("pub", "--connect", bus.loopback(port), "--rate", str(load_rate), "--seconds",
                               str(seconds + 1.5), "--keys", "4", "--tag", "bg", "--cc", "drop", "--settle", "0.5")
                pub = child("latency-pub", "--connect", bus.loopback(port), "--seconds", str(seconds),
                            "--settle", "1.5")
                finish(pub, timeout=seconds + 30)
                if bg is not None:
                    finish(bg, timeout=seconds + 60)
                pooled[name] += finish(sub)["lat_ns"]
                if rec is not None:
                    recorded[name] = recorded.get(name, 0) + rec.stop().messages
                if null is not None:
                    finish(null)
    results: dict[str, Any] = {}
    for name, samples in pooled.items():
        results[name] = _percentiles(samples)
        if name in recorded:
            results[name]["recorder_messages"] = recorded[name]
        print(f"  latency {name}: {results[name]}", file=sys.stderr, flush=True)
    return results


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--role", default="main", help=argparse.SUPPRESS)
    ap.add_argument("--connect", help=argparse.SUPPRESS)
    ap.add_argument("--listen", help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, default=1000, help=argparse.SUPPRESS)
    ap.add_argument("--keys", type=int, default=KEYS_PER_STEP, help=argparse.SUPPRESS)
    ap.add_argument("--tag", default="b", help=argparse.SUPPRESS)
    ap.add_argument("--cc", default="block", help=argparse.SUPPRESS)
    ap.add_argument("--settle", type=float, default=1.5, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=3.0, help="duration of each throughput step and latency run")
    ap.add_argument("--rates", default="50000,100000,125000,150000",
                    help="offered rates of the throughput ramp, msg/s (comma-separated)")
    ap.add_argument("--target", type=int, default=100_000, help="rate of the DROP comparison run")
    ap.add_argument("--load", type=int, default=20_000, help="background rate for the loaded latency runs")
    ap.add_argument("--latency-reps", type=int, default=2, help="interleaved repetitions of the latency runs")
    ap.add_argument("--quick", action="store_true", help="msgpack only, shorter steps, one latency rep (smoke run)")
    args = ap.parse_args(argv)
    roles = {"pub": role_publish, "null": role_null, "latency-sub": role_latency_sub, "latency-pub": role_latency_pub}
    if args.role in roles:
        roles[args.role](args)
        return 0
    rates = [int(r) for r in args.rates.split(",")]
    seconds = 1.5 if args.quick else args.seconds
    control_port = bus.free_port()
    sample = HandState(hand="b0h0", seq=0, stamp_ns=time.time_ns(), names=JOINTS, position=[0.1234567] * 16,
                       velocity=[0.1234567] * 16, effort=[0.1234567] * 16)
    load = MachineLoad()
    result: dict[str, Any] = {"cpus": os.cpu_count(), "loadavg_start": os.getloadavg()[0],
                              "payload_bytes": len(MSGPACK_ENCODER.encode(sample))}
    with tempfile.TemporaryDirectory(prefix="zee-bench-record-") as d, contextlib.ExitStack() as cleanup:
        tmp = Path(d)
        raw = raw_writer_rate(tmp)
        print(f"mcap package's plain writer, same payload: {raw:.0f} msg/s", file=sys.stderr, flush=True)
        # json-zstd1: JSON with the faster zstd level, to judge JSON at its cheapest setting.
        formats = ["msgpack"] if args.quick else ["msgpack", "json", "json-zstd1"]
        runs = {}
        for fmt in formats:
            print(f"throughput, {fmt} log:", file=sys.stderr, flush=True)
            runs[fmt] = throughput(cleanup, fmt, rates, seconds, tmp, control_port)
        result["throughput"] = runs
        floor = subscriber_floor(rates[0], seconds)
        print(f"a subscriber that only counts, {rates[0]} msg/s: {floor:.1f} CPU-us per message", file=sys.stderr,
              flush=True)
        if not args.quick:
            print("DROP publishers at the target rate:", file=sys.stderr, flush=True)
            result["drop"] = drop_run(cleanup, args.target, seconds, tmp, control_port)
            print(f"  {result['drop']}", file=sys.stderr, flush=True)
        print("control-path latency (1 kHz stream):", file=sys.stderr, flush=True)
        result["latency"] = latency(seconds, tmp, args.load, 1 if args.quick else args.latency_reps)
    lat = result["latency"]
    result["loadavg_end"] = os.getloadavg()[0]  # other work on the host skews every figure; say how much
    # Headline: the default log format (msgpack); the Foxglove-direct json format alongside.
    result["msgs_per_s"] = runs["msgpack"]["msgs_per_s"]
    result["lost"] = runs["msgpack"]["lost_at_rate"]  # at msgs_per_s (the lowest step if none passed)
    result["lost_total"] = runs["msgpack"]["lost"]  # over every step tried, the failing ones included
    result["raw_writer_msgs_per_s"] = round(raw)
    result["raw_writer_ratio"] = round(result["msgs_per_s"] / raw, 3)
    result["recorder_cpu_us_per_msg"] = runs["msgpack"]["cpu_us_per_msg_at_rate"]
    result["subscriber_floor_cpu_us_per_msg"] = round(floor, 2)
    result["load"] = load.report()
    result["json_msgs_per_s"] = runs.get("json", {}).get("msgs_per_s")
    result["json_zstd1_msgs_per_s"] = runs.get("json-zstd1", {}).get("msgs_per_s")
    result["latency_p50_us"] = lat["without_recorder"].get("p50_us")
    result["latency_p99_us"] = lat["without_recorder"].get("p99_us")
    result["latency_with_recorder_p50_us"] = lat["with_recorder"].get("p50_us")
    result["latency_with_recorder_p99_us"] = lat["with_recorder"].get("p99_us")
    print(load.describe() + " (figures on a busy machine are indicative only)", file=sys.stderr)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
