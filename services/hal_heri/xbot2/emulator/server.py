"""The emulated server's process part: the three sockets of spec §2.1 bound, and the fixed-period
loop that runs one plugin cycle (§2.3) of an :class:`~.core.EmulatorCore` per period. It only moves
bytes and keeps time; everything the server decides is the core's.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import zmq

from .core import EmulatorCore

log = logging.getLogger("xbot2_emulator")


@dataclass(frozen=True)
class BindEndpoints:
    state: str
    cmd: str
    service: str


class EmulatorServer:
    """Owns the three sockets and the fixed-period loop around an :class:`EmulatorCore`."""

    def __init__(self, core: EmulatorCore, endpoints: BindEndpoints, period_s: float) -> None:
        self.core = core
        self.requested = endpoints
        self.period_s = period_s
        self.ctx = zmq.Context()
        self.pub: zmq.Socket[bytes] | None = None
        self.sub: zmq.Socket[bytes] | None = None
        self.rep: zmq.Socket[bytes] | None = None
        self.bound: dict[str, str] = {}
        self._stop = False
        self._pending_safety: bool | None = None
        # AMBIGUOUS (§4.2: epoch/clock of stamp not specified): stamps are wall-clock seconds
        # derived from the monotonic clock with an offset fixed at start, so stamp differences
        # are exactly the time steps the hand model integrated over.
        self._wall_offset = time.time() - time.monotonic()
        self._last_sense = time.monotonic()

    def bind(self) -> dict[str, str]:
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.bind(self.requested.state)
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.setsockopt(zmq.CONFLATE, 1)  # must precede bind to take effect
        self.sub.bind(self.requested.cmd)
        self.bound = {
            "state": self.pub.getsockopt_string(zmq.LAST_ENDPOINT),
            "command": self.sub.getsockopt_string(zmq.LAST_ENDPOINT),
        }
        self._bind_rep(self.requested.service)
        return self.bound

    def _bind_rep(self, endpoint: str) -> None:
        self.rep = self.ctx.socket(zmq.REP)
        self.rep.bind(endpoint)
        self.bound["service"] = self.rep.getsockopt_string(zmq.LAST_ENDPOINT)

    def _drop_request(self) -> None:
        # A REP socket cannot take another request before replying; recreating it abandons the
        # unanswered one, so the client just times out, as against the real server (§6.1).
        assert self.rep is not None
        endpoint = self.bound["service"]
        self.rep.close(linger=0)
        # close() is asynchronous: ZeroMQ's I/O thread releases the tcp port a moment later, so an
        # immediate bind can fail with EADDRINUSE and leave the service channel dead. Retry briefly.
        deadline = time.monotonic() + 0.5
        while True:
            try:
                self._bind_rep(endpoint)
                return
            except zmq.ZMQError:
                assert self.rep is not None
                self.rep.close(linger=0)  # the unbound socket; a leaked one would block ctx.term()
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.001)

    def request_stop(self) -> None:
        self._stop = True

    def request_safety(self, triggered: bool) -> None:
        # Applied at the top of the next cycle, so a signal never lands mid-cycle.
        self._pending_safety = triggered

    def cycle(self, now: float) -> None:
        """One plugin ``run()`` in the order of §2.3."""
        assert self.pub is not None and self.sub is not None and self.rep is not None
        core = self.core
        if self._pending_safety is not None:
            if self._pending_safety:
                core.trigger_safety()
            else:
                core.clear_safety()
            self._pending_safety = None
        try:
            raw: bytes | None = self.sub.recv(zmq.NOBLOCK)
        except zmq.Again:
            raw = None
        core.intake(raw, now)
        sense = time.monotonic()
        # Cap dt so a stalled process (SIGSTOP, debugger) does not teleport the hand.
        core.step(min(sense - self._last_sense, 10 * self.period_s))
        self._last_sense = sense
        self.pub.send(core.state_bytes(self._wall_offset + sense, sense))
        try:
            request: bytes | None = self.rep.recv(zmq.NOBLOCK)
        except zmq.Again:
            request = None
        if request is not None:
            reply = core.handle_request(request, time.monotonic())
            if reply is None:
                self._drop_request()
            else:
                self.rep.send(reply)

    def run(self) -> None:
        next_tick = time.monotonic()
        self._last_sense = next_tick
        while not self._stop:
            try:
                self.cycle(time.monotonic())
            except zmq.ZMQError as exc:
                log.error("socket error in cycle: %s", exc)
            except Exception as exc:  # last resort: one bad cycle must not end the emulator
                log.error("internal error in cycle: %r", exc)
            next_tick += self.period_s
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -self.period_s:
                next_tick = time.monotonic()  # overran by more than a cycle: skip, don't burst

    def close(self) -> None:
        for sock in (self.pub, self.sub, self.rep):
            if sock is not None:
                sock.close(linger=0)
        self.ctx.term()
        for endpoint in self.bound.values():
            if endpoint.startswith("ipc://"):
                Path(endpoint[len("ipc://") :]).unlink(missing_ok=True)
