"""HAL of the HERI II hand through the XBot2 ZeroMQ API (``zmq_io``).

(About 430 lines: one class, the loop-thread half of the HAL, whose ``sense`` and ``move`` share the state
of one link. Its config, faults, joint map, supervisor thread and feedback checks are modules of their own.)

Spec: ``shared/docs/xbot2-zmq-protocol.md`` (sections cited as §n). :class:`HeriHal` implements the two
methods of :class:`zee.hal.Hal`; the base does Zenoh, the loop, clamping and the watchdog.

Threads. ``sense()``/``move()`` run on the HAL loop thread and never block: they read the state SUB
socket without waiting and publish commands on a PUB socket (which drops rather than blocks). Everything
that can block runs on the :class:`~.supervisor.Supervisor` thread, which hands over whole connections.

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

import logging
import math
import time
from pathlib import Path
from typing import ClassVar

import numpy as np
import numpy.typing as npt
import zmq

from schemas.messages import Fault
from zee.hal import DEFAULT_RATE_HZ, DEFAULT_WATCHDOG_S, Hal, Reference, Sensed
from zee.model.hand import HandModel

from .config import HeriConfig
from .faults import HeriFault, XBot2Unavailable, fault_code_of
from .feedback import SentReferences, StallDetector
from .link import Link, joint_limits
from .supervisor import Supervisor
from .xbot2.command import COMMAND_TIMEOUT_S, ControlMode
from .xbot2.errors import XBot2ProtocolError
from .xbot2.layout import I32_MAX, SEQ_MASK
from .xbot2.state import JOINT_COL, StateMessage

__all__ = ["HeriHal"]

log = logging.getLogger("zee.hal_heri")

_POS, _VEL, _EFF, _POS_REF = JOINT_COL["pos_joint"], JOINT_COL["vel_motor"], JOINT_COL["eff"], JOINT_COL["pos_ref"]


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
        super().__init__(hand, joint_limits(model), rate_hz=rate_hz, watchdog_s=watchdog_s)
        self.model = model
        # Every joint's limits: a mimic follower published from the model stops at its own (as the linkage does).
        self._joint_lower = np.array([j.lower for j in model.joints])
        self._joint_upper = np.array([j.upper for j in model.joints])
        self.config = config or HeriConfig()
        self.names = tuple(model.actuated)
        self._vmax = np.array([j.velocity for j in self.joints])
        n = len(self.names)

        self._ctx: zmq.Context[zmq.Socket[bytes]] | None = None
        self._supervisor = Supervisor(
            hand,
            model,
            np.array([j.lower for j in self.joints]),
            np.array([j.upper for j in self.joints]),
            self.config,
        )

        # Loop-thread state.
        self._link: Link | None = None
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
        self._stall = StallDetector(self.names, self.config)
        self._sent = SentReferences(n)
        self._last_send: float | None = None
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
        self._supervisor.start(self._ctx)
        deadline = time.monotonic() + self.config.startup_wait_s
        if not self._supervisor.linked.wait(self.config.startup_wait_s):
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
        finished = self._supervisor.stop()
        if self._link is not None:
            self._link.client.close()
        self._link = None
        if self._ctx is not None:
            if not finished:
                log.warning("%s: supervisor still busy; leaving the ZeroMQ context to process exit", self.hand)
            else:
                self._ctx.term()
            self._ctx = None

    # ------------------------------------------------------------------------------ loop thread

    def _adopt(self, now: float) -> None:
        link = self._supervisor.take_link()
        if link is None:
            return
        old = self._link
        if old is not None:
            old.client.close()
            self.reconnects += 1
        self._link = link
        # Requests raised before this link existed are answered by it.
        self._supervisor.want_reconnect.clear()
        self._commanding = True
        self._link_fresh = False
        self._last_seq = None
        self._last_stamp = -math.inf
        self._last_rx = now
        self._no_new = 0
        self._sent.clear()
        self._last_send = None
        self._stall.reset()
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
            delta = (seq - self._last_seq) & SEQ_MASK
            if delta == 0:
                self.states_duplicate += 1
                return False
            if delta > I32_MAX:  # a negative step as int32
                # seq restarts from 0 when the plugin is recreated (§4.2): a different server
                # instance, whose joint list may differ. Stop commanding until names are re-read.
                self._event(
                    HeriFault.RESTARTED,
                    f"state seq went back from {self._last_seq} to {seq}; re-reading the joint names",
                    now,
                )
                self._commanding = False
                self._supervisor.want_reconnect.set()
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
        self._sent.check(j[ids, _POS_REF])
        self._stall.update(self._sent.last, self._q, self._eff, self._dq)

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
            stalled=self._stall.stalled,
            extra=self._extra,
        )

    def _faults(self, now: float) -> list[Fault]:
        cfg = self.config
        faults: list[Fault] = []
        link = self._link
        silent = now - self._last_rx
        if link is None:
            why = self._supervisor.connect_fault
            faults.append(why or Fault(code=HeriFault.LOST, message=f"connecting to XBot2 at {cfg.endpoints.service}"))
        elif silent > cfg.lost_after_s:
            faults.append(
                Fault(
                    code=HeriFault.LOST,
                    message=f"no valid state from {cfg.endpoints.state} for {silent:.2f} s; reconnecting",
                )
            )
            self._supervisor.want_reconnect.set()
        elif self._no_new > cfg.stale_cycles:
            faults.append(Fault(code=HeriFault.STALE, message=f"no new state for {self._no_new} cycles"))
        else:
            age = link.client.state_age_s()
            if age is not None and age > cfg.stale_age_s:
                faults.append(Fault(code=HeriFault.STALE, message=f"last state is {age * 1e3:.0f} ms old"))
        if link is not None:
            connect_fault = self._supervisor.connect_fault
            # A failing reconnect attempt says why "lost" does not clear (e.g. joint_names refused).
            if connect_fault is not None and connect_fault.code != HeriFault.LOST and silent > cfg.lost_after_s:
                faults.append(connect_fault)
        if self._sent.mismatch >= cfg.not_applied_states:
            faults.append(
                Fault(
                    code=HeriFault.NOT_APPLIED,
                    message=f"pos_ref feedback matched none of this HAL's references "
                    f"for {self._sent.mismatch} states (released, safety, or another commander)",
                )
            )
        health = self._supervisor.health_faults(now)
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
        if self._last_send is not None and now - self._last_send > COMMAND_TIMEOUT_S:
            self._event(
                HeriFault.COMMAND_TIMEOUT,
                f"no command sent for {now - self._last_send:.2f} s (> {COMMAND_TIMEOUT_S:g} s): "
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
        self._sent.add(position)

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

