"""HAL of a Robotiq 2F-85 / 2F-140 over Modbus RTU or TCP (:mod:`.link`), on the shared HAL base.

Threads. ``sense()`` and ``move()`` run on the base's loop thread and never block: they read the latest
status and leave the next command. A link thread owns the Modbus client and runs status read + command
write back to back, as fast as the link allows (each answer is awaited before the next request: one
master on the bus). Connecting, activating and reconnecting happen there too.

Activation [registers.M, §4.5 step 1–2]: write the command block cleared (rACT = 0), then rACT = 1, then
read the status until gSTA = 3. It runs at start, after a reconnect that finds the gripper not active, and
after a major fault when asked (``reactivate_after_fault``, or :meth:`RobotiqHal.request_activation`).
Until it completes, no motion request is ever written and every state carries the fatal fault
``robotiq_not_activated`` (the commander refuses goals while a fatal fault holds).

Commands: rPR from the knuckle reference through :class:`.calibration.KnuckleMap`, kept inside the counts
of the joint limits; rSP from the set-point's ``max_velocity`` (jaw speed = joint speed × mean mm/rad; full
speed when none is given, the commander's trajectory then sets the pace); rFR from ``max_effort``, read as
grip force in N over the model's force range. State: the knuckle angle from gPO, the motor current from gCU
as effort (A, ≈ 10 mA per count), and gOBJ = 1 or 2 (stopped by contact) as the knuckle in ``stalled``,
which the commander turns into ``holding_object``. The mimic joints follow the model's couplings.

Faults (``Fault.code``). Fatal: ``robotiq_link_lost`` (no valid answer for ``lost_after_s`` over ``lost_failures``
failed requests in a row, or the device
went away; reconnects every ``reconnect_period_s``), ``robotiq_not_activated``, and the gripper's own major
faults (gFLT 0x0A–0x0F: ``robotiq_under_voltage``, ``robotiq_auto_release_running``, ``robotiq_internal``,
``robotiq_activation_failed``, ``robotiq_overcurrent``, ``robotiq_auto_release_done``) and
``robotiq_over_temperature`` (0x08: it stops until it cools). Not fatal: the priority faults
(``robotiq_action_delayed`` 0x05, ``robotiq_not_activated_request`` 0x07: a request was ignored),
``robotiq_no_communication`` (0x09), and each failed transaction (``robotiq_timeout``, ``robotiq_crc_error``,
``robotiq_wrong_slave``, ``robotiq_short_frame``, ``robotiq_garbage``, ``robotiq_exception``), reported for
``event_hold_s`` after it last happened.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from schemas.messages import Fault
from zee.errors import ZeeError
from zee.hal import DEFAULT_RATE_HZ, DEFAULT_WATCHDOG_S, Hal, JointLimit, Reference, Sensed
from zee.model.hand import HandModel

from .calibration import KnuckleMap
from .link import LinkError, LinkFault, ModbusLink, Target
from .registers import (
    FAULT_TEXT,
    MODELS,
    Command,
    FaultClass,
    GripperFault,
    ObjectStatus,
    Status,
    fault_class,
)

__all__ = ["RobotiqConfig", "RobotiqFault", "RobotiqHal", "RobotiqUnavailable", "gripper_fault_code"]

log = logging.getLogger("zee.hal_robotiq")


class RobotiqFault(enum.StrEnum):
    NOT_ACTIVATED = "robotiq_not_activated"  # activation not (yet) complete: nothing is commanded


def gripper_fault_code(code: int) -> str:
    """``Fault.code`` for a gFLT value."""
    try:
        name = GripperFault(code).name.lower()
    except ValueError:
        return f"robotiq_fault_{code:#04x}"
    return "robotiq_not_activated_request" if code == GripperFault.NOT_ACTIVATED else f"robotiq_{name}"


FATAL_GRIPPER = frozenset(gripper_fault_code(c) for c in GripperFault
                          if fault_class(c) == FaultClass.MAJOR or c == GripperFault.OVER_TEMPERATURE)


class RobotiqUnavailable(ZeeError, RuntimeError):
    """Raised by ``sense()`` while the gripper was never read (the base publishes its fault)."""

    def __init__(self, fault: Fault) -> None:
        super().__init__(f"{fault.code}: {fault.message}")
        self.code = fault.code
        self.fault = fault


@dataclass(frozen=True)
class RobotiqConfig:
    """Times in seconds."""

    target: Target = field(default_factory=lambda: Target(port="/dev/ttyUSB0"))
    model: str = "2f85"  # a key of registers.MODELS
    timeout_s: float = 0.035  # per transaction (one takes 4–8 ms at 115200 baud)
    # Link lost: no valid answer for this long, over at least `lost_failures` failed transactions in a row
    # (a host too busy to run the link thread is not a lost link) ...
    lost_after_s: float = 0.07
    lost_failures: int = 2
    # ... and sense() waits this long at most for a status newer than the last it returned, so that each
    # state is a new reading (a frozen link shows as a slowed stream, not as a stalled hand): 70 + 30 ms
    # keeps the loss inside a 100 ms budget.
    fresh_wait_s: float = 0.03
    reconnect_period_s: float = 0.1
    activation_timeout_s: float = 10.0
    startup_wait_s: float = 0.5  # open() waits this long for activation; states say "not activated" after
    reactivate_after_fault: bool = False
    event_hold_s: float = 0.5

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"unknown Robotiq model {self.model!r}; known: {', '.join(MODELS)}")
        for name in ("timeout_s", "lost_after_s", "reconnect_period_s", "activation_timeout_s", "event_hold_s",
                     "fresh_wait_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if self.lost_failures < 1:
            raise ValueError("lost_failures must be >= 1")


class RobotiqHal(Hal):
    """The 2F gripper: one commanded joint (the URDF knuckle), its mimic joints published as extras."""

    kind: ClassVar[str] = "robotiq"
    fatal_faults: ClassVar[frozenset[str]] = frozenset({LinkFault.LOST, RobotiqFault.NOT_ACTIVATED}) | FATAL_GRIPPER

    def __init__(self, hand: str, model: HandModel, config: RobotiqConfig | None = None, *,
                 rate_hz: float = DEFAULT_RATE_HZ, watchdog_s: float = DEFAULT_WATCHDOG_S) -> None:
        self.config = config or RobotiqConfig()
        self.spec = MODELS[self.config.model]
        self.model = model
        self.map = KnuckleMap.from_model(model, self.spec)
        name = model.actuated[0]
        j = model.joint[name]
        velocity = j.velocity if j.velocity > 0 and math.isfinite(j.velocity) else math.inf
        # max_effort is grip force (N): the limit is the model's strongest grip.
        super().__init__(hand, [JointLimit(name, j.lower, j.upper, velocity, self.spec.force_n[1])],
                         rate_hz=rate_hz, watchdog_s=watchdog_s)
        self.joint_name = name
        bounds = (self.map.count(j.lower), self.map.count(j.upper))
        self.count_band = (min(bounds), max(bounds))  # rPR never leaves the counts of the joint limits
        self._others = [(i, jt.name) for i, jt in enumerate(model.joints) if jt.name != name]

        self._lock = threading.Lock()
        self._fresh = threading.Condition(self._lock)  # notified with each new status
        self._sensed_at = 0.0  # status time of the last sense()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._activate_event = threading.Event()
        # Written by the link thread, read by the loop thread (under the lock).
        self._status: Status | None = None
        self._status_at = 0.0
        self._last_ok = -math.inf
        self._failures = 0  # failed transactions since the last valid answer
        self._phase = "connect"
        self._phase_note = "connecting"
        self._events: dict[str, tuple[Fault, float]] = {}
        self._desired: Command | None = None
        self._desired_q = 0.0  # the knuckle angle _desired was computed from
        self._step_q = 0.0
        self._written_q: dict[int, float] = {}  # rPR -> the angle last written with it
        self._activation_started = 0.0
        # Loop-thread state.
        self._q_prev: tuple[float, float] | None = None
        self._velocity = 0.0
        # Counters (tests, benchmark).
        self.cycles = 0
        self.writes = 0
        self.reconnects = 0
        self.activations = 0
        self.errors: dict[str, int] = {}
        # The last motion commands written, with the monotonic time each write was acknowledged.
        self.written: deque[tuple[float, Command]] = deque(maxlen=4096)

    # ------------------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        self._closing.clear()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"robotiq-{self.hand}")
        self._thread.start()
        deadline = time.monotonic() + self.config.startup_wait_s
        while time.monotonic() < deadline and self._phase != "ready":
            time.sleep(0.01)

    def close(self) -> None:
        self._closing.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def request_activation(self) -> None:
        """Activate again (e.g. after a major fault); takes effect in the link thread."""
        self._activate_event.set()

    @property
    def ready(self) -> bool:
        return self._phase == "ready"

    # ------------------------------------------------------------------------------ link thread

    def _run(self) -> None:
        cfg = self.config
        link = ModbusLink(cfg.target, cfg.timeout_s)
        next_connect = 0.0
        ever_ready = False
        try:
            while not self._closing.is_set():
                now = time.monotonic()
                if not link.connected:
                    if now < next_connect:
                        time.sleep(min(0.005, next_connect - now))
                        continue
                    next_connect = now + cfg.reconnect_period_s
                    try:
                        link.connect()
                    except LinkError as exc:
                        self._set_phase("connect", f"connecting to {cfg.target}: {exc.detail}")
                        continue
                    self.reconnects += 1
                    self._set_phase("check" if ever_ready else "reset", f"reconnected to {cfg.target}")
                try:
                    status = link.read_status()
                    self._on_status(status)
                    command = self._step(status)
                    if command is not None:
                        link.write_command(command)
                        if command.go:
                            self.writes += 1
                            self.written.append((time.monotonic(), command))
                            with self._lock:
                                self._written_q[command.position] = self._step_q
                    ever_ready = ever_ready or self._phase == "ready"
                    self.cycles += 1
                except LinkError as exc:
                    self._on_error(exc)
        finally:
            link.close()

    def _set_phase(self, phase: str, note: str) -> None:
        with self._lock:
            self._phase, self._phase_note = phase, note

    def _on_status(self, status: Status) -> None:
        with self._lock:
            self._status, self._status_at = status, time.monotonic()
            self._last_ok, self._failures = self._status_at, 0
            self._fresh.notify_all()

    def _on_error(self, exc: LinkError) -> None:
        with self._lock:
            self._failures += 1
        self.errors[exc.code] = self.errors.get(exc.code, 0) + 1
        log.debug("%s", exc)
        self._event(Fault(code=exc.code, message=exc.detail))

    def _event(self, fault: Fault) -> None:
        with self._lock:
            self._events[fault.code] = (fault, time.monotonic() + self.config.event_hold_s)

    def _step(self, status: Status) -> Command | None:
        """The activation state machine: what to write after reading ``status`` (None: nothing)."""
        phase = self._phase
        major = fault_class(status.fault) == FaultClass.MAJOR or status.fault == GripperFault.OVER_TEMPERATURE
        if self._activate_event.is_set():
            self._activate_event.clear()
            phase = "reset"
        if phase == "check":  # after a reconnect: an active gripper carries on as it was
            phase = "ready" if status.ready and not major else "reset"
        if phase == "ready" and major:
            phase = "faulted"
        if phase == "faulted":
            if self.config.reactivate_after_fault:
                phase = "reset"
            else:
                self._set_phase("faulted", f"gripper fault {status.fault:#04x}: waiting for a new activation")
                return None
        if phase == "reset":
            self._set_phase("activate", "clearing rACT")
            return Command()
        if phase == "activate":
            self._set_phase("activating", "rACT set, waiting for gSTA = 3")
            self._activation_started = time.monotonic()
            self.activations += 1
            return Command(activate=True)
        if phase == "activating":
            if status.ready:
                self._set_phase("ready", "")
                log.info("Robotiq %s on %s activated", self.spec.name, self.config.target)
            elif time.monotonic() - self._activation_started > self.config.activation_timeout_s:
                self._event(Fault(code=RobotiqFault.NOT_ACTIVATED,
                                  message=f"activation did not complete in {self.config.activation_timeout_s:g} s"))
                self._set_phase("reset", "activation timed out; retrying")
            return None
        with self._lock:
            self._step_q = self._desired_q  # the angle of the command returned, noted once it is written
            return self._desired

    # ------------------------------------------------------------------------------ loop thread

    def sense(self) -> Sensed:
        with self._lock:
            if self._phase == "ready":
                self._fresh.wait_for(lambda: self._status_at > self._sensed_at, self.config.fresh_wait_s)
            self._sensed_at = self._status_at
            now = time.monotonic()
            status, status_at, last_ok, failures = self._status, self._status_at, self._last_ok, self._failures
            requested = self._written_q.get(status.position_echo) if status is not None else None
            phase, note = self._phase, self._phase_note
            events = list(self._events.items())
        faults: list[Fault] = []
        silent = now - last_ok
        # "check": connected again, but no answer yet says whether the gripper is still the one we had.
        linking = phase in ("connect", "check")
        if linking or (silent > self.config.lost_after_s and failures >= self.config.lost_failures):
            why = note if linking else f"no valid answer from {self.config.target} for {silent * 1e3:.0f} ms"
            faults.append(Fault(code=LinkFault.LOST, message=why))
        elif phase != "ready":
            faults.append(Fault(code=RobotiqFault.NOT_ACTIVATED, message=note or phase))
        if status is not None and status.fault != GripperFault.NONE:
            faults.append(Fault(code=gripper_fault_code(status.fault),
                                message=f"gFLT {status.fault:#04x}: {FAULT_TEXT.get(status.fault, 'unknown fault')}"))
        for code, (fault, until) in events:
            if now <= until and all(f.code != code for f in faults):
                faults.append(fault)
        if status is None:
            raise RobotiqUnavailable(faults[0] if faults else Fault(code=LinkFault.LOST, message="no status yet"))
        q = self.map.angle_of(status.position)
        contact = status.going and status.object in (ObjectStatus.CONTACT_CLOSING, ObjectStatus.CONTACT_OPENING)
        if requested is not None and not contact and abs(status.position - status.position_echo) <= 1:
            # Within one count of the request it answers: the requested angle is as good a reading as the
            # 8-bit encoder (a count is ~0.004 rad on a 2F-85), and a slow trajectory then shows its progress
            # smoothly instead of in steps a commander could take for a stall.
            q = requested
        if self._q_prev is not None and status_at > self._q_prev[1]:
            self._velocity = (q - self._q_prev[0]) / (status_at - self._q_prev[1])
            self._q_prev = (q, status_at)
        elif self._q_prev is None:
            self._q_prev = (q, status_at)
        full = self.model.full_positions(np.array([q]))
        extra = {name: (float(full[i]), 0.0, 0.0) for i, name in self._others}
        return Sensed(position=[q], velocity=[self._velocity], effort=[status.current_a], faults=faults,
                      stalled=[self.joint_name] if contact else [], extra=extra)

    def move(self, ref: Reference) -> None:
        low, high = self.count_band
        position = min(max(self.map.count(float(ref.position[0])), low), high)
        speed = 255
        limit = getattr(ref, "max_velocity", None)
        if limit is not None and math.isfinite(float(limit[0])):
            speed = self.spec.speed_register(float(limit[0]) * self.map.mm_per_rad())
        effort = float(ref.max_effort[0])
        force = 255 if not math.isfinite(effort) else self.spec.force_register(effort)
        command = Command(activate=True, go=True, position=position, speed=speed, force=force)
        with self._lock:
            self._desired, self._desired_q = command, float(ref.position[0])

    # ------------------------------------------------------------------------------ introspection

    @property
    def status(self) -> Status | None:
        with self._lock:
            return self._status
