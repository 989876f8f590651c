"""HAL of the HERI II hand through the XBot2 ZeroMQ API (``zmq_io``).

Spec: ``shared/docs/xbot2-zmq-protocol.md`` (sections cited as §n). :class:`HeriHal` implements the two
methods of :class:`zee.hal.Hal`; the base does Zenoh, the loop, clamping and the watchdog.

Threads. ``sense()``/``move()`` run on the HAL loop thread and never block: they read the state SUB
socket without waiting and publish commands on a PUB socket (which drops rather than blocks). Everything
that can block — connecting (three service calls, §8), the 1 Hz ``health`` call, reconnecting — runs on a
supervisor thread. A connection is built completely there (joint names read, ids mapped) and then handed to
the loop thread under a lock; from then on only the loop thread touches its sockets (ZeroMQ sockets are
not thread-safe; the lock hand-over is the memory barrier ZeroMQ asks for when a socket changes thread).
``health`` uses its own REQ sockets (one per call, §2.1), so it never shares a socket with the loop.

What the HAL sends (§5). Every cycle, while connected: one command with the four motor
rows, ``pvesd = [pos_ref, vel_ff, 0, stiffness, damping]`` and ``ctrl_mode`` POSITION | STIFFNESS |
DAMPING (25, §5.3). Sending every cycle is also the keep-alive of the server's 1 s command timeout (§7.1).
Commands stop once the stream is lost (no valid state for ``lost_after_s`` while this loop was running),
and while the joint map is re-read after a server restart, so a server that comes back never receives
references computed for the previous one.

Faults (``Sensed.faults``, snake_case codes of :class:`HeriFault`). *Conditions* (lost, stale, safety,
service timeout, ...) are reported in every state while they hold. *Events* (restart, protocol errors,
command timeout, ...) are reported for ``event_hold_s`` after they last happened, so a subscriber that
misses one state still sees them. Before the hand has ever been read, ``sense()`` has no positions to
return, so it raises :class:`XBot2Unavailable` (message starting with the fault code), which the base
publishes as a ``sense_failed`` fault in a state without joints.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Final, Literal

import numpy as np
import numpy.typing as npt
import zmq

from schemas.messages import Fault
from zee.errors import ZeeError
from zee.hal import DEFAULT_RATE_HZ, DEFAULT_WATCHDOG_S, Hal, JointLimit, Reference, Sensed
from zee.model.hand import HandModel

from .urdf_joints import UrdfError, parse_urdf_joints
from .xbot2_client import Endpoints, XBot2Client
from .xbot2_wire import (
    JOINT_COL,
    ControlMode,
    CountMismatchError,
    NonFiniteValueError,
    OversizedBufferError,
    ServiceFailedError,
    ServiceReplyError,
    ServiceTimeoutError,
    ServiceYamlError,
    ShortBufferError,
    StateMessage,
    TruncatedMessageError,
    XBot2ProtocolError,
)

__all__ = ["HERI_MOTOR_STIFFNESS", "HeriConfig", "HeriFault", "HeriHal", "XBot2Unavailable", "fault_code_of"]

log = logging.getLogger("zee.hal_heri")

# HERI II hand_info motors_stiffness (§12.5): what the hand reports as its gain at rest. Commanding the
# same value means switching to mode 25 does not change how stiff the hand is.
HERI_MOTOR_STIFFNESS: Final = 1.9815
SERVER_COMMAND_TIMEOUT_S: Final = 1.0  # §7.1
_SEQ_MOD: Final = 1 << 32
_HALF: Final = 1 << 31
_POS, _VEL, _EFF, _POS_REF = JOINT_COL["pos_joint"], JOINT_COL["vel_motor"], JOINT_COL["eff"], JOINT_COL["pos_ref"]
_REF_HISTORY: Final = 64  # sent references remembered to match against the pos_ref feedback
_REF_MATCH_TOL: Final = 1e-9  # the feedback is the float64 we sent, passed through unchanged


class HeriFault(enum.StrEnum):
    """Fault codes of this HAL (``Fault.code``)."""

    # conditions
    LOST = "xbot2_lost"  # no valid state for lost_after_s, or no server to connect to
    STALE = "xbot2_stale"  # no new state for more than stale_cycles cycles, or the last one is old
    SAFETY_TRIGGERED = "safety_triggered"  # health: XBot2's joint-safety flag is latched (§7.2)
    UNHEALTHY = "xbot2_unhealthy"  # health: zmq_io not Running, or its state publishing stalled
    SERVICE_TIMEOUT = "xbot2_service_timeout"  # a service call got no reply in time
    SERVICE_FAILED = "xbot2_service_failed"  # a service replied success: false
    BAD_REPLY = "xbot2_bad_reply"  # a service reply that is not the YAML the spec describes
    JOINT_MISSING = "xbot2_joint_missing"  # joint_names lacks an actuated joint of the hand model
    NOT_APPLIED = "xbot2_not_applied"  # the pos_ref feedback shows none of this HAL's recent references
    # events
    RESTARTED = "xbot2_restarted"  # state seq went backwards: a new server instance
    OUT_OF_ORDER = "xbot2_out_of_order"  # seq advanced but the stamp went backwards
    COMMAND_TIMEOUT = "xbot2_command_timeout"  # no command sent for > 1 s: the server released the hand
    STATE_SHORT = "xbot2_state_short"
    STATE_TRUNCATED = "xbot2_state_truncated"
    STATE_OVERSIZED = "xbot2_state_oversized"
    JOINT_COUNT_MISMATCH = "xbot2_joint_count_mismatch"
    STATE_NON_FINITE = "xbot2_state_non_finite"
    PROTOCOL_ERROR = "xbot2_protocol_error"  # any other malformed traffic
    REFERENCE_INVALID = "reference_invalid"  # a non-finite reference reached move(); nothing was sent


def fault_code_of(exc: BaseException) -> HeriFault:
    """The fault code for an error of the codec or client (most specific class first)."""
    for kind, code in (
        (ShortBufferError, HeriFault.STATE_SHORT),
        (TruncatedMessageError, HeriFault.STATE_TRUNCATED),
        (OversizedBufferError, HeriFault.STATE_OVERSIZED),
        (CountMismatchError, HeriFault.JOINT_COUNT_MISMATCH),
        (NonFiniteValueError, HeriFault.STATE_NON_FINITE),
        (ServiceTimeoutError, HeriFault.SERVICE_TIMEOUT),
        (ServiceFailedError, HeriFault.SERVICE_FAILED),
        (ServiceYamlError, HeriFault.BAD_REPLY),
        (ServiceReplyError, HeriFault.BAD_REPLY),
    ):
        if isinstance(exc, kind):
            return code
    return HeriFault.PROTOCOL_ERROR


class XBot2Unavailable(ZeeError, RuntimeError):
    """Raised by ``sense()`` only while the hand has never been read (there is nothing to report)."""

    def __init__(self, fault: Fault) -> None:
        super().__init__(f"{fault.code}: {fault.message}")
        self.code = fault.code
        self.fault = fault


@dataclass(frozen=True)
class HeriConfig:
    """How :class:`HeriHal` talks to XBot2. Times in seconds; defaults suit the 5 ms ``nrt_main``."""

    endpoints: Endpoints = field(default_factory=Endpoints.ipc)  # §2.2: ipc is the server default
    stiffness: float = HERI_MOTOR_STIFFNESS  # Nm/rad, sent in every row
    damping: float = 0.0  # Nm·s/rad; 0 is what the emulator (and a resting hand) reports
    ctrl_mode: int = int(ControlMode.POS_IMPEDANCE)  # position + stiffness + damping (§5.3)
    stale_cycles: int = 25  # HAL cycles without a new state before xbot2_stale (50 ms at 500 Hz)
    stale_age_s: float = 0.1  # estimated state age above which it is stale (pyxbot warns at 0.1 s, §7.4)
    lost_after_s: float = 0.5  # no valid state this long → xbot2_lost and reconnect; < the 1 s timeout
    health_period_s: float = 1.0
    service_timeout_s: float = 1.0  # per service call (pyxbot: 5 s; shorter so reconnects are quick)
    reconnect_period_s: float = 0.25  # pause between failed connection attempts
    startup_wait_s: float = 3.0  # open() waits this long for the first state (bounded: never hangs)
    event_hold_s: float = 0.5
    not_applied_states: int = 20  # fresh states in a row whose pos_ref matches nothing we sent
    extra_source: Literal["model", "xbot2"] = "model"  # where mimic-follower positions come from
    # A motor is stalled when the reference is ahead by stall_error, it pushes with at least
    # stall_effort in that direction and moves slower than stall_velocity, for stall_states states.
    stall_error: float = 0.02
    stall_effort: float = 0.2
    stall_velocity: float = 0.05
    stall_states: int = 5

    def __post_init__(self) -> None:
        for name in ("stiffness", "damping"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if not 0 <= self.ctrl_mode <= int(ControlMode.ALL):
            raise ValueError(f"ctrl_mode must be a bit mask in [0, 63], got {self.ctrl_mode}")
        if self.stale_cycles < 1 or self.not_applied_states < 1 or self.stall_states < 1:
            raise ValueError("stale_cycles, not_applied_states and stall_states must be >= 1")
        for name in ("stale_age_s", "lost_after_s", "health_period_s", "service_timeout_s", "reconnect_period_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0")
        if self.extra_source not in ("model", "xbot2"):
            raise ValueError("extra_source must be 'model' or 'xbot2'")


@dataclass
class _Link:
    """One connected server: a started client and the joint map read from it."""

    client: XBot2Client
    motor_ids: npt.NDArray[np.intp]  # XBot2 row/id of each actuated joint, in HAL joint order
    extra_names: tuple[str, ...]  # every other XBot2 joint
    extra_ids: npt.NDArray[np.intp]
    extra_model: npt.NDArray[np.intp]  # per extra joint: index in HandModel.joints when it is a mimic, else -1
    lower: npt.NDArray[np.float64]  # effective limits: model ∩ the server's URDF
    upper: npt.NDArray[np.float64]
    has_mimic: bool = field(init=False)

    def __post_init__(self) -> None:
        self.has_mimic = bool(np.any(self.extra_model >= 0))


def _limits(model: HandModel) -> list[JointLimit]:
    out = []
    for name in model.actuated:
        j = model.joint[name]
        # URDF writes 0 for "no limit" often enough; JointLimit wants > 0, and inf means none.
        velocity = j.velocity if j.velocity > 0 and math.isfinite(j.velocity) else math.inf
        effort = j.effort if j.effort > 0 and math.isfinite(j.effort) else math.inf
        out.append(JointLimit(name, j.lower, j.upper, velocity, effort))
    return out


class HeriHal(Hal):
    """The HERI II hand (one motor per finger) driven through XBot2's ZeroMQ API.

    ``model`` supplies the commanded joints (its actuated joints), their limits and the mimic couplings
    used to publish the follower joints. Run it with ``HalRunner(hal)`` or ``hal.serve()``.
    """

    kind: ClassVar[str] = "heri"  # the name in <hand>/hal/info
    fatal_faults: ClassVar[frozenset[str]] = frozenset({HeriFault.LOST, HeriFault.STALE, HeriFault.SAFETY_TRIGGERED})

    def __init__(
        self,
        hand: str,
        model: HandModel,
        config: HeriConfig | None = None,
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        watchdog_s: float = DEFAULT_WATCHDOG_S,
    ) -> None:
        super().__init__(hand, _limits(model), rate_hz=rate_hz, watchdog_s=watchdog_s)
        self.model = model
        # Every joint's limits: a mimic follower published from the model stops at its own (as the linkage does).
        self._joint_lower = np.array([j.lower for j in model.joints])
        self._joint_upper = np.array([j.upper for j in model.joints])
        self.config = config or HeriConfig()
        self.names = tuple(model.actuated)
        self._model_index = {j.name: i for i, j in enumerate(model.joints)}
        self._model_lower = np.array([j.lower for j in self.joints])
        self._model_upper = np.array([j.upper for j in self.joints])
        self._vmax = np.array([j.velocity for j in self.joints])
        n = len(self.names)

        self._ctx: zmq.Context[zmq.Socket[bytes]] | None = None
        self._lock = threading.Lock()  # guards _pending, _health_faults, _health_at, _connect_fault
        self._pending: _Link | None = None  # built by the supervisor, adopted by the loop thread
        self._want_reconnect = threading.Event()
        self._closing = threading.Event()
        self._linked = threading.Event()  # set once a first link is ready
        self._supervisor: threading.Thread | None = None
        self._health_faults: tuple[Fault, ...] = ()
        self._health_at = -math.inf
        self._connect_fault: Fault | None = None

        # Loop-thread state.
        self._link: _Link | None = None
        self._commanding = False  # False while the joint map must be re-read (restart detected)
        self._link_fresh = False  # a state has arrived on the current link
        self._last_seq: int | None = None
        self._last_stamp = -math.inf
        self._last_rx = 0.0  # monotonic time of the last new state (or of the link's adoption)
        self._no_new = 0  # cycles since the last new state
        self._last_cycle = math.inf  # monotonic time of the previous sense(); inf: none yet
        self._stall_gap = max(10.0 / self.rate_hz, 0.02)  # a gap between cycles longer than this is a stall
        self._events: dict[str, tuple[Fault, float]] = {}
        self._state: StateMessage | None = None
        self._q = np.zeros(n)
        self._dq = np.zeros(n)
        self._eff = np.zeros(n)
        self._extra: dict[str, tuple[float, float, float]] = {}
        self._coupled: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]] | None = None  # (q, full) cache
        self._sensed_once = False
        self._stall_count = np.zeros(n, dtype=int)
        self._stalled: list[str] = []
        self._sent = np.full((_REF_HISTORY, n), np.nan)  # ring buffer of sent motor references
        self._sent_next = 0
        self._mismatch = 0
        self._last_send: float | None = None
        self._last_ref: npt.NDArray[np.float64] | None = None  # last reference actually sent
        self._hold: npt.NDArray[np.float64] | None = None  # hold pose after a (re)connect
        self._hold_key: tuple[object, ...] | None = None
        self._last_key: tuple[object, ...] | None = None

        # Counters (read by tests and benchmarks; written by the loop thread only).
        self.states_received = 0
        self.states_rejected = 0
        self.states_duplicate = 0
        self.states_missed = 0  # seq gaps (CONFLATE drops states the HAL is too slow to read: not a fault)
        self.commands_sent = 0
        self.reconnects = 0

    @classmethod
    def from_files(
        cls, hand: str, urdf: str | Path, srdf: str | Path, config: HeriConfig | None = None, **kwargs: float
    ) -> HeriHal:
        return cls(hand, HandModel(urdf, srdf), config, **kwargs)

    # ------------------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        """Start the supervisor and wait (bounded) for the first connection and state."""
        self._ctx = zmq.Context()
        self._closing.clear()
        self._supervisor = threading.Thread(target=self._supervise, name=f"hal-heri-{self.hand}-sup", daemon=True)
        self._supervisor.start()
        deadline = time.monotonic() + self.config.startup_wait_s
        if not self._linked.wait(self.config.startup_wait_s):
            log.warning("%s: no XBot2 server at %s yet; retrying in the background", self.hand, self.config.endpoints)
            return
        self._adopt(time.monotonic())
        link = self._link
        if link is None:
            return
        try:
            # One blocking read at start-up only (the loop has not started): the first published
            # state then carries real positions instead of "not read yet".
            state = link.client.wait_state(max(0.0, deadline - time.monotonic()))
            self._on_state(state, time.monotonic())
        except XBot2ProtocolError as exc:
            log.warning("%s: no first state from XBot2: %s", self.hand, exc)

    def close(self) -> None:
        self._closing.set()
        sup = self._supervisor
        if sup is not None:
            # Service calls time out after service_timeout_s; start() makes three of them.
            sup.join(4 * self.config.service_timeout_s + 1.0)
        with self._lock:
            pending, self._pending = self._pending, None
        for link in (self._link, pending):
            if link is not None:
                link.client.close()
        self._link = None
        if self._ctx is not None:
            if sup is not None and sup.is_alive():
                log.warning("%s: supervisor still busy; leaving the ZeroMQ context to process exit", self.hand)
            else:
                self._ctx.term()
            self._ctx = None

    # ------------------------------------------------------------------------------ supervisor thread

    def _supervise(self) -> None:
        """Connect, reconnect on request, and poll ``health``; the only place that blocks."""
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
            if self._want_reconnect.is_set():
                self._want_reconnect.clear()
                need_link = True
            if need_link:
                link = self._connect()
                if link is not None:
                    with self._lock:
                        stale, self._pending = self._pending, link
                        self._connect_fault = None
                    if stale is not None:  # never adopted: nobody else has touched its sockets
                        stale.client.close()
                    self._linked.set()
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

    def _connect(self) -> _Link | None:
        cfg = self.config
        assert self._ctx is not None
        client = XBot2Client(cfg.endpoints, service_timeout_s=cfg.service_timeout_s, context=self._ctx)
        try:
            client.start()  # joint_names, imu_names, sockets, urdf (§8)
            link = self._map(client)
        except (XBot2ProtocolError, zmq.ZMQError) as exc:
            client.close()
            code = fault_code_of(exc) if isinstance(exc, XBot2ProtocolError) else HeriFault.PROTOCOL_ERROR
            if isinstance(exc, ServiceTimeoutError):
                code = HeriFault.LOST  # nobody answers joint_names: there is no server
            elif isinstance(exc, _MissingJoints):
                code = HeriFault.JOINT_MISSING
            fault = Fault(code=code, message=f"connecting to XBot2 at {cfg.endpoints.service}: {exc}")
            with self._lock:
                if self._connect_fault != fault:
                    log.warning("%s: %s", self.hand, fault.message)
                self._connect_fault = fault
            return None
        log.info("%s: connected to XBot2 (%d joints) at %s", self.hand, len(client.joint_names), cfg.endpoints.state)
        return link

    def _map(self, client: XBot2Client) -> _Link:
        names = client.joint_names
        index = {n: i for i, n in enumerate(names)}
        missing = [n for n in self.names if n not in index]
        if missing:
            raise _MissingJoints(f"joint_names lacks the actuated joints {missing} (it has {list(names)})")
        motor_ids = np.array([index[n] for n in self.names], dtype=np.intp)
        extra = tuple(n for n in names if n not in set(self.names))
        extra_ids = np.array([index[n] for n in extra], dtype=np.intp)
        extra_model = np.array(
            [
                self._model_index[n]
                if n in self._model_index and self.model.joints[self._model_index[n]].kind == "mimic"
                else -1
                for n in extra
            ],
            dtype=np.intp,
        )
        lower, upper = self._model_lower.copy(), self._model_upper.copy()
        if client.urdf.strip():
            # The server's own URDF may be stricter than the description zee was given: never send a
            # reference the robot itself would consider out of range.
            try:
                served = {j.name: j for j in parse_urdf_joints(client.urdf)}
            except UrdfError as exc:
                log.warning("%s: ignoring the server's URDF: %s", self.hand, exc)
                served = {}
            for k, name in enumerate(self.names):
                j = served.get(name)
                if j is None or not (math.isfinite(j.lower) and math.isfinite(j.upper)):
                    continue
                lo, hi = max(lower[k], j.lower), min(upper[k], j.upper)
                if lo > hi:
                    log.warning("%s: %s limits of the server's URDF do not overlap the model's", self.hand, name)
                    continue
                if (lo, hi) != (lower[k], upper[k]):
                    log.warning("%s: %s clamped to the server's URDF limits [%g, %g]", self.hand, name, lo, hi)
                lower[k], upper[k] = lo, hi
        return _Link(client, motor_ids, extra, extra_ids, extra_model, lower, upper)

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
            elif not 0.0 <= h.state_last_publish_age_s <= max(self.config.stale_age_s, 0.1):
                faults.append(
                    Fault(code=HeriFault.UNHEALTHY, message=f"state last published {h.state_last_publish_age_s} s ago")
                )
        with self._lock:
            self._health_faults = tuple(faults)
            self._health_at = time.monotonic()

    # ------------------------------------------------------------------------------ loop thread

    def _adopt(self, now: float) -> None:
        with self._lock:
            link, self._pending = self._pending, None
        if link is None:
            return
        old = self._link
        if old is not None:
            old.client.close()
            self.reconnects += 1
        self._link = link
        # Requests raised before this link existed are answered by it.
        self._want_reconnect.clear()
        self._commanding = True
        self._link_fresh = False
        self._last_seq = None
        self._last_stamp = -math.inf
        self._last_rx = now
        self._no_new = 0
        self._sent[:] = np.nan
        self._mismatch = 0
        self._last_send = None
        self._stall_count[:] = 0
        # Until a new set-point arrives, hold where the hand is now rather than replaying a
        # reference computed before the connection (the server may have restarted with the hand
        # elsewhere, or released it).
        self._hold = None
        self._hold_key = self._last_key

    def _event(self, code: HeriFault, message: str, now: float) -> None:
        if code not in self._events:
            log.warning("%s: %s: %s", self.hand, code, message)
        self._events[code] = (Fault(code=code, message=message), now + self.config.event_hold_s)

    def _on_state(self, state: StateMessage, now: float) -> bool:
        """Account for one valid state; True if it is new (seq advanced)."""
        seq = state.seq_u32
        if self._last_seq is not None:
            delta = (seq - self._last_seq) % _SEQ_MOD
            if delta == 0:
                self.states_duplicate += 1
                return False
            if delta >= _HALF:
                # seq restarts from 0 when the plugin is recreated (§4.2): a different server
                # instance, whose joint list may differ. Stop commanding until names are re-read.
                self._event(
                    HeriFault.RESTARTED,
                    f"state seq went back from {self._last_seq} to {seq}; re-reading the joint names",
                    now,
                )
                self._commanding = False
                self._want_reconnect.set()
            else:
                self.states_missed += delta - 1
                if state.stamp < self._last_stamp:
                    self._event(
                        HeriFault.OUT_OF_ORDER,
                        f"seq {seq} has stamp {state.stamp:.6f} older than "
                        f"{self._last_stamp:.6f} of seq {self._last_seq}",
                        now,
                    )
        self._last_seq = seq
        self._last_stamp = state.stamp
        self._last_rx = now
        self._link_fresh = True
        self._no_new = 0
        self.states_received += 1
        self._state = state
        self._read(state)
        return True

    def _read(self, state: StateMessage) -> None:
        link = self._link
        assert link is not None
        j = state.joints
        ids = link.motor_ids
        self._q = j[ids, _POS].copy()
        self._dq = j[ids, _VEL].copy()
        self._eff = j[ids, _EFF].copy()
        full = full_v = None
        if self.config.extra_source == "model" and link.has_mimic:
            # HERI's phalanges have no encoders; their values follow the motor through the
            # non-linear couplings the model knows (XBot2's URDF parser ignores nlFunPos).
            # Evaluating them is most of this method's cost, so a resting hand reuses the last result.
            resting = not self._dq.any()
            if resting and self._coupled is not None and np.array_equal(self._coupled[0], self._q):
                full = self._coupled[1]
            else:
                full = np.clip(self.model.full_positions(self._q), self._joint_lower, self._joint_upper)
                self._coupled = (self._q, full)
            full_v = np.zeros(len(full)) if resting else self.model.coupling_jacobian(self._q) @ self._dq
        extra: dict[str, tuple[float, float, float]] = {}
        for k, name in enumerate(link.extra_names):
            row = int(link.extra_ids[k])
            m = int(link.extra_model[k])
            if full is not None and full_v is not None and m >= 0:
                extra[name] = (float(full[m]), float(full_v[m]), float(j[row, _EFF]))
            else:
                extra[name] = (float(j[row, _POS]), float(j[row, _VEL]), float(j[row, _EFF]))
        self._extra = extra
        self._sensed_once = True
        self._check_applied(j[ids, _POS_REF])
        self._check_stall()

    def _check_applied(self, fed_back: npt.NDArray[np.float64]) -> None:
        if self._last_send is None:
            self._mismatch = 0
            return
        hit = np.all(np.abs(self._sent - fed_back) <= _REF_MATCH_TOL, axis=1)
        self._mismatch = 0 if bool(hit.any()) else self._mismatch + 1

    def _check_stall(self) -> None:
        cfg = self.config
        ref = self._last_ref
        if ref is None:
            self._stall_count[:] = 0
            self._stalled = []
            return
        ahead = ref - self._q
        pushing = (
            (np.abs(ahead) > cfg.stall_error)
            & (self._eff * ahead > 0.0)
            & (np.abs(self._eff) >= cfg.stall_effort)
            & (np.abs(self._dq) <= cfg.stall_velocity)
        )
        self._stall_count = np.where(pushing, self._stall_count + 1, 0)
        self._stalled = [self.names[i] for i in np.flatnonzero(self._stall_count >= cfg.stall_states)]

    def sense(self) -> Sensed:
        now = time.monotonic()
        gap = now - self._last_cycle
        self._last_cycle = now
        if gap > self._stall_gap:
            # This loop itself did not run (GC, a loaded host, SIGSTOP): that time says nothing about
            # the server, so it does not count towards stale/lost. Otherwise a host-wide stall longer
            # than lost_after_s would stop the command stream just when the server resumes, and the
            # server would then release the hand for want of a command.
            self._last_rx = min(now, self._last_rx + gap)
        self._adopt(now)
        link = self._link
        if link is not None:
            try:
                state = link.client.latest_state()
            except XBot2ProtocolError as exc:
                self.states_rejected += 1
                self._event(fault_code_of(exc), str(exc), now)
                state = None
            if state is None or not self._on_state(state, now):
                self._no_new += 1
        faults = self._faults(now)
        if not self._sensed_once:
            first = next((f for f in faults if f.code == HeriFault.LOST), None) or (
                faults[0] if faults else Fault(code=HeriFault.LOST, message="no state from XBot2 yet")
            )
            raise XBot2Unavailable(first)
        return Sensed(
            position=self._q.tolist(),
            velocity=self._dq.tolist(),
            effort=self._eff.tolist(),
            faults=faults,
            stalled=self._stalled,
            extra=self._extra,
        )

    def _faults(self, now: float) -> list[Fault]:
        cfg = self.config
        faults: list[Fault] = []
        link = self._link
        silent = now - self._last_rx
        if link is None:
            with self._lock:
                why = self._connect_fault
            faults.append(why or Fault(code=HeriFault.LOST, message=f"connecting to XBot2 at {cfg.endpoints.service}"))
        elif silent > cfg.lost_after_s:
            faults.append(
                Fault(
                    code=HeriFault.LOST,
                    message=f"no valid state from {cfg.endpoints.state} for {silent:.2f} s; reconnecting",
                )
            )
            self._want_reconnect.set()
        elif self._no_new > cfg.stale_cycles:
            faults.append(Fault(code=HeriFault.STALE, message=f"no new state for {self._no_new} cycles"))
        else:
            age = link.client.state_age_s()
            if age is not None and age > cfg.stale_age_s:
                faults.append(Fault(code=HeriFault.STALE, message=f"last state is {age * 1e3:.0f} ms old"))
        if link is not None:
            with self._lock:
                connect_fault = self._connect_fault
            # A failing reconnect attempt says why "lost" does not clear (e.g. joint_names refused).
            if connect_fault is not None and connect_fault.code != HeriFault.LOST and silent > cfg.lost_after_s:
                faults.append(connect_fault)
        if self._mismatch >= cfg.not_applied_states:
            faults.append(
                Fault(
                    code=HeriFault.NOT_APPLIED,
                    message=f"pos_ref feedback matched none of this HAL's references "
                    f"for {self._mismatch} states (released, safety, or another commander)",
                )
            )
        with self._lock:
            health = self._health_faults if now - self._health_at < 3 * cfg.health_period_s + 1.0 else ()
        faults.extend(f for f in health if f not in faults)
        for code, (fault, until) in list(self._events.items()):
            if now > until:
                del self._events[code]
            elif fault not in faults:
                faults.append(fault)
        return faults

    def move(self, ref: Reference) -> None:
        link = self._link
        now = time.monotonic()
        key = (ref.goal_id, ref.seq, ref.holding)
        self._last_key = key
        # Only with feedback from this very link: after a reconnect the hand may be anywhere.
        if link is None or not self._commanding or not self._link_fresh:
            return
        # While merely stale (a slow or starved server) the stream goes on: a server that resumes then
        # finds a command waiting instead of timing out. Once lost, nothing is sent: the server may come
        # back as a new instance, and it must never get references meant for the previous one.
        if now - self._last_rx > self.config.lost_after_s:
            return
        position = np.asarray(ref.position, dtype=float)
        if self._hold_key is not None:
            if key == self._hold_key:
                if self._hold is None:
                    self._hold = self._q.copy()
                position = self._hold
            else:
                self._hold_key = self._hold = None
        velocity = np.asarray(ref.velocity, dtype=float)
        if not (np.isfinite(position).all() and np.isfinite(velocity).all()):
            self._event(HeriFault.REFERENCE_INVALID, "non-finite reference refused", now)
            return
        k = self.config.stiffness
        if k > 0.0 and (self.config.ctrl_mode & ControlMode.STIFFNESS):
            # An effort limit through the impedance: the servo pushes with ≈ K·(ref − q), so keeping
            # the reference within max_effort/K of the measured position caps the effort.
            reach = np.asarray(ref.max_effort, dtype=float) / k
            position = np.clip(position, self._q - reach, self._q + reach)
        # The last guard before the robot. The base clamps too, but XBot2 does not (§7.2) and the
        # server's URDF may be stricter than the model, so this HAL never relies on anyone else.
        position = np.clip(position, link.lower, link.upper)
        velocity = np.clip(velocity, -self._vmax, self._vmax)
        rows = np.empty((len(self.names), 5))
        rows[:, 0] = position
        rows[:, 1] = velocity  # feed-forward; ignored by XBot2 unless the VELOCITY bit is set
        rows[:, 2] = 0.0
        rows[:, 3] = k
        rows[:, 4] = self.config.damping
        if self._last_send is not None and now - self._last_send > SERVER_COMMAND_TIMEOUT_S:
            self._event(
                HeriFault.COMMAND_TIMEOUT,
                f"no command sent for {now - self._last_send:.2f} s (> {SERVER_COMMAND_TIMEOUT_S:g} s): "
                "XBot2 released the hand; commanding again",
                now,
            )
        try:
            link.client.send_command(link.motor_ids.tolist(), rows, self.config.ctrl_mode)
        except (XBot2ProtocolError, zmq.ZMQError) as exc:
            code = fault_code_of(exc) if isinstance(exc, XBot2ProtocolError) else HeriFault.PROTOCOL_ERROR
            self._event(code, f"sending the command failed: {exc}", now)
            return
        self.commands_sent += 1
        self._last_send = now
        self._last_ref = position
        self._sent[self._sent_next] = position
        self._sent_next = (self._sent_next + 1) % _REF_HISTORY

    # ------------------------------------------------------------------------------ introspection

    @property
    def last_state(self) -> StateMessage | None:
        """The last valid XBot2 state message read (loop-thread view)."""
        return self._state

    @property
    def connected(self) -> bool:
        """True while a link exists and its state stream is not lost (loop-thread view)."""
        return self._link is not None and time.monotonic() - self._last_rx <= self.config.lost_after_s

    @property
    def xbot2_joint_names(self) -> tuple[str, ...]:
        link = self._link
        return link.client.joint_names if link is not None else ()


class _MissingJoints(XBot2ProtocolError):
    """joint_names does not contain every actuated joint of the hand model."""
