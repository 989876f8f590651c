"""The HERI HAL's supervisor thread: the only place that blocks.

It connects (three service calls, spec §8, then the joint map), reconnects when the loop thread asks,
and calls ``health`` every ``health_period_s``. A connection is built completely here and then handed to
the loop thread under a lock (:meth:`Supervisor.take_link`); from then on only the loop thread touches its
sockets (ZeroMQ sockets are not thread-safe; the lock hand-over is the memory barrier ZeroMQ asks for
when a socket changes thread). ``health`` uses its own REQ sockets (one per call, §2.1).
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import numpy.typing as npt
import zmq

from schemas.messages import Fault
from zee.model.hand import HandModel

from .config import HeriConfig
from .faults import HeriFault, fault_code_of
from .link import Link, MissingJoints, map_joints
from .xbot2.client import XBot2Client
from .xbot2.errors import ServiceTimeoutError, XBot2ProtocolError
from .xbot2.state import STALE_STATE_AGE_S

log = logging.getLogger("zee.hal_heri")


class Supervisor:
    """Connects, reconnects on request and polls ``health`` on its own thread, for one HAL."""

    def __init__(
        self,
        hand: str,
        model: HandModel,
        lower: npt.NDArray[np.float64],
        upper: npt.NDArray[np.float64],
        config: HeriConfig,
    ) -> None:
        self.hand = hand
        self.model = model
        self.config = config
        self._lower = lower
        self._upper = upper
        self.want_reconnect = threading.Event()  # set by the loop thread, answered by the next link
        self.linked = threading.Event()  # set once a first link is ready
        self._closing = threading.Event()
        self._lock = threading.Lock()  # guards _pending, _health_faults, _health_at, _connect_fault
        self._pending: Link | None = None  # built here, taken by the loop thread
        self._health_faults: tuple[Fault, ...] = ()
        self._health_at = -math.inf
        self._connect_fault: Fault | None = None
        self._ctx: zmq.Context[zmq.Socket[bytes]] | None = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------------------ loop-thread side

    def start(self, ctx: zmq.Context[zmq.Socket[bytes]]) -> None:
        self._ctx = ctx
        self._closing.clear()
        self._thread = threading.Thread(target=self._run, name=f"hal-heri-{self.hand}-sup", daemon=True)
        self._thread.start()

    def stop(self) -> bool:
        """Stop the thread and close a link never taken; False if the thread is still busy."""
        self._closing.set()
        thread = self._thread
        if thread is not None:
            # Service calls time out after service_timeout_s; start() makes three of them.
            thread.join(4 * self.config.service_timeout_s + 1.0)
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is not None:
            pending.client.close()
        return thread is None or not thread.is_alive()

    def take_link(self) -> Link | None:
        """The link built since the last call, if any (the caller now owns its sockets)."""
        with self._lock:
            link, self._pending = self._pending, None
        return link

    @property
    def connect_fault(self) -> Fault | None:
        """Why the last connection attempt failed (None once one succeeded)."""
        with self._lock:
            return self._connect_fault

    def health_faults(self, now: float) -> tuple[Fault, ...]:
        """The faults of the last ``health`` call, while it is recent enough to speak for the server."""
        with self._lock:
            fresh = now - self._health_at < 3 * self.config.health_period_s + 1.0
            return self._health_faults if fresh else ()

    # ------------------------------------------------------------------------------ supervisor thread

    def _run(self) -> None:
        """Connect, reconnect on request, and poll ``health``."""
        cfg = self.config
        assert self._ctx is not None
        # Never started: only its service calls are used, each on a fresh REQ socket (§2.1).
        # The health timeout is the service timeout, not the period: a busy server answering a little
        # late is not a fault, and polls simply do not overlap.
        health = XBot2Client(
            cfg.endpoints,
            service_timeout_s=cfg.service_timeout_s,
            health_timeout_s=cfg.service_timeout_s,
            context=self._ctx,
        )
        need_link = True
        next_health = time.monotonic()
        while not self._closing.is_set():
            if self.want_reconnect.is_set():
                self.want_reconnect.clear()
                need_link = True
            if need_link:
                link = self._connect()
                if link is not None:
                    with self._lock:
                        stale, self._pending = self._pending, link
                        self._connect_fault = None
                    if stale is not None:  # never adopted: nobody else has touched its sockets
                        stale.client.close()
                    self.linked.set()
                    need_link = False
                    next_health = time.monotonic()
                elif self._closing.wait(cfg.reconnect_period_s):
                    break
                continue
            now = time.monotonic()
            if now >= next_health:
                self._poll_health(health)
                next_health = max(next_health + cfg.health_period_s, now)
            self._closing.wait(min(0.05, max(0.0, next_health - time.monotonic())))
        health.close()

    def _connect(self) -> Link | None:
        cfg = self.config
        assert self._ctx is not None
        client = XBot2Client(cfg.endpoints, service_timeout_s=cfg.service_timeout_s, context=self._ctx)
        try:
            client.start()  # joint_names, imu_names, sockets, urdf (§8)
            link = map_joints(client, self.model, self._lower, self._upper, self.hand)
        except (XBot2ProtocolError, zmq.ZMQError) as exc:
            client.close()
            code = fault_code_of(exc) if isinstance(exc, XBot2ProtocolError) else HeriFault.PROTOCOL_ERROR
            if isinstance(exc, ServiceTimeoutError):
                code = HeriFault.LOST  # nobody answers joint_names: there is no server
            elif isinstance(exc, MissingJoints):
                code = HeriFault.JOINT_MISSING
            fault = Fault(code=code, message=f"connecting to XBot2 at {cfg.endpoints.service}: {exc}")
            with self._lock:
                if self._connect_fault != fault:
                    log.warning("%s: %s", self.hand, fault.message)
                self._connect_fault = fault
            return None
        log.info("%s: connected to XBot2 (%d joints) at %s", self.hand, len(client.joint_names), cfg.endpoints.state)
        return link

    def _poll_health(self, client: XBot2Client) -> None:
        faults: list[Fault] = []
        try:
            h = client.get_health()
        except (XBot2ProtocolError, zmq.ZMQError) as exc:
            code = fault_code_of(exc) if isinstance(exc, XBot2ProtocolError) else HeriFault.PROTOCOL_ERROR
            faults.append(Fault(code=code, message=f"health: {exc}"))
        else:
            if h.safety_triggered:
                faults.append(
                    Fault(
                        code=HeriFault.SAFETY_TRIGGERED,
                        message="XBot2 joint safety is latched: commands are ignored until it is cleared locally",
                    )
                )
            if not (h.zmq_io_state_ok and h.zmq_io_state == "Running"):
                faults.append(Fault(code=HeriFault.UNHEALTHY, message=f"zmq_io state is {h.zmq_io_state!r}"))
            elif not 0.0 <= h.state_last_publish_age_s <= max(self.config.stale_age_s, STALE_STATE_AGE_S):
                faults.append(
                    Fault(code=HeriFault.UNHEALTHY, message=f"state last published {h.state_last_publish_age_s} s ago")
                )
        with self._lock:
            self._health_faults = tuple(faults)
            self._health_at = time.monotonic()
