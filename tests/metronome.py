"""The baseline for a loop-rate assertion, measured in the same test: a bare loop on absolute deadlines (the
HAL loop's schedule, without its work) in a process of its own (no share of the test's GIL), over the same
window; with `zenoh_port`, it also puts a state-sized sample on a Zenoh session each cycle, as a HAL loop
does (the session's own threads then wake each cycle too, which a busy scheduler makes the loop pay for).
What it reaches is what the machine lets such a loop reach right now, however loaded."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass

_LOOP = """
import contextlib, json, sys, time
rate, seconds, port = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
period = round(1e9 / rate)
starts = []
with contextlib.ExitStack() as stack:
    put = lambda: None
    if port:
        from zee import bus
        session = stack.enter_context(bus.open_session(bus.peer_config(connect=[bus.loopback(port)])))
        publisher, sample = session.declare_publisher("zee/metronome/tick"), bytes(120)
        put = lambda: publisher.put(sample)
    print("started", flush=True)
    deadline = time.monotonic_ns()
    end_at = deadline + round(seconds * 1e9)
    while (now := time.monotonic_ns()) < end_at:
        starts.append(now)
        put()
        deadline += period
        if now - deadline > period:  # the HAL's rule: more than a period late, resynchronise
            deadline = now + period
        time.sleep(max(deadline - time.monotonic_ns(), 0) / 1e9)
jitter = sorted(abs(b - a - period) / 1e3 for a, b in zip(starts, starts[1:]))
print(json.dumps({"rate_hz": (len(starts) - 1) / ((starts[-1] - starts[0]) / 1e9),
                  "jitter_p50_us": jitter[len(jitter) // 2], "jitter_p99_us": jitter[len(jitter) * 99 // 100]}))
"""


@dataclass(frozen=True)
class Pace:
    rate_hz: float
    jitter_p50_us: float
    jitter_p99_us: float


class Metronome:
    """``with Metronome(500, 2.0) as m: <the window>; m.pace()``, both inside the block: leaving it kills a loop
    whose window has not ended (on a loaded machine it may end after the caller's)."""

    def __init__(self, rate_hz: float, seconds: float, zenoh_port: int = 0) -> None:
        self.rate_hz, self.seconds, self.zenoh_port = rate_hz, seconds, zenoh_port
        self._process: subprocess.Popen[str] | None = None

    def __enter__(self) -> Metronome:
        self._process = subprocess.Popen([sys.executable, "-c", _LOOP, str(self.rate_hz), str(self.seconds),
                                          str(self.zenoh_port)],
                                         stdout=subprocess.PIPE, text=True)
        assert self._process.stdout is not None and self._process.stdout.readline() == "started\n"
        return self

    def __exit__(self, *_exc: object) -> None:
        if self._process is not None and self._process.poll() is None:
            self._process.kill()
            self._process.wait()

    def pace(self) -> Pace:
        assert self._process is not None
        out, _ = self._process.communicate(timeout=self.seconds + 60)
        return Pace(**json.loads(out))  # the line after "started"
