"""The emulated ``zmq_io`` plugin without sockets: one call per step of the server cycle (spec §2.3),
bytes in and out, times as ``time.monotonic()`` seconds, so tests can drive it directly.

It follows the command path of §5.5 and the timeout and safety rules of §7 (quirks included, on
purpose), moves a :class:`~.motors.Motors` hand, and answers the services of :mod:`.services`.
"""

from __future__ import annotations

import collections
import logging
from enum import Enum
from typing import Final

import numpy as np

from ..command import CommandMessage, decode_command, decode_command_header
from ..errors import InvalidJointIdError, LengthMismatchError, NonFiniteValueError, ShortBufferError
from ..layout import SEQ_MASK
from ..state import StateMessage, encode_state
from .config import EmulatorConfig
from .diagnostics import CommandStats, RateLimitedLog
from .motors import Motors
from .services import EmulatedServices

log = logging.getLogger("xbot2_emulator")

_STANDARD_GRAVITY: Final = 9.80665


class CommandOutcome(Enum):
    """What happened to the command intake of one cycle (tests and logs read this)."""

    NO_MESSAGE = "no_message"
    APPLIED = "applied"
    IGNORED_SAFETY = "ignored_safety"
    SHORT = "short"
    BAD_LENGTH = "bad_length"
    BAD_ID = "bad_id"
    NON_FINITE = "non_finite"
    ERROR = "error"


# Outcomes after which the real server returns early and skips the timeout check (§7.1 QUIRK).
_EARLY_RETURN: Final = frozenset(
    {
        CommandOutcome.IGNORED_SAFETY,
        CommandOutcome.SHORT,
        CommandOutcome.BAD_LENGTH,
        CommandOutcome.BAD_ID,
        CommandOutcome.NON_FINITE,
    }
)


class EmulatorCore:
    """The plugin and the hand, without sockets. Times are ``time.monotonic()`` seconds."""

    def __init__(self, config: EmulatorConfig) -> None:
        self.config = config
        self.motors = Motors(
            config.joints,
            config.blocks,
            default_stiffness=config.default_stiffness,
            default_damping=config.default_damping,
        )
        self.joint_names: list[str] = self.motors.names
        self.n = len(self.joint_names)
        self.imu_rows = np.tile(
            np.array([0.0, 0.0, _STANDARD_GRAVITY, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
            (len(config.imu_names), 1),
        )

        # Plugin bookkeeping (names follow the V3a stats services).
        self.seq = 0  # uint32 counter, wraps
        self.last_state_seq = 0
        self.publish_count = 0
        self.last_publish_ns: int | None = None
        self.timeout_deadline: float | None = None
        self.consecutive_steps = 0
        self.safety_triggered = False
        self.safety_enabled = config.safety_enabled
        self.filter_enabled = config.filter_enabled
        self.filter_cutoff_hz = config.filter_cutoff_hz
        self.release_count = 0
        self.last_release_reason = ""
        self.outcomes: collections.Counter[CommandOutcome] = collections.Counter()
        self.complain = RateLimitedLog()
        self.commands = CommandStats(self.complain)
        self.services = EmulatedServices(self)

    # ---------------------------------------------------------------- command path (§5.5, §7)

    def intake(self, raw: bytes | None, now: float) -> CommandOutcome:
        """Step 1 of the cycle: apply at most one command, then the timeout check unless the
        message made the real server return early (§7.1 QUIRK reproduced on purpose)."""
        outcome = CommandOutcome.NO_MESSAGE if raw is None else self._process_command(raw, now)
        self.outcomes[outcome] += 1
        if outcome not in _EARLY_RETURN:
            self.check_timeout(now)
        return outcome

    def _process_command(self, raw: bytes, now: float) -> CommandOutcome:
        if self.safety_triggered:
            if self.timeout_deadline is not None:
                self.release("joint safety triggered")
            self.complain(logging.WARNING, "safety", "joint safety flag set: command ignored")
            return CommandOutcome.IGNORED_SAFETY
        try:
            head = decode_command_header(raw)
        except ShortBufferError as exc:
            self.complain(logging.ERROR, "short", "command dropped: %s", exc)
            return CommandOutcome.SHORT
        try:
            self.commands.record(head, now, streaming=self.consecutive_steps != 0)
            try:
                msg = decode_command(raw, num_joints=self.n, check_finite=True)
            except LengthMismatchError as exc:
                self.complain(logging.ERROR, "length", "command dropped: %s", exc)
                return CommandOutcome.BAD_LENGTH
            except InvalidJointIdError as exc:
                self.complain(logging.ERROR, "id", "command dropped: %s", exc)
                return CommandOutcome.BAD_ID
            except NonFiniteValueError as exc:
                # DEVIATION: the real zmq_io would apply a NaN reference; the emulator drops the
                # message exactly like a bad id (early return), as a NaN cannot drive a model.
                self.complain(logging.ERROR, "nonfinite", "command dropped: %s", exc)
                return CommandOutcome.NON_FINITE
            self.motors.apply(msg)
            self.timeout_deadline = now + self.config.cmd_timeout_s
            self.consecutive_steps += 1
            self._move(msg)
            if self.safety_triggered:  # step 8: safety raised by move()
                self.release("joint safety triggered during move")
            return CommandOutcome.APPLIED
        except Exception as exc:  # step 9: log, skip, continue with the timeout check
            self.complain(logging.ERROR, "exception", "command processing failed: %r", exc)
            return CommandOutcome.ERROR

    def _move(self, msg: CommandMessage) -> None:
        if not self.safety_enabled:
            return
        # AMBIGUOUS (§7.2 leaves joint-safety rules to XBot2): with safety enabled, a position
        # reference outside the URDF limits latches the safety flag.
        bad = self.motors.out_of_limits(msg)
        if bad is not None:
            log.error("joint safety: position reference for %s outside its limits; safety latched", bad)
            self.safety_triggered = True

    def check_timeout(self, now: float) -> None:
        if self.timeout_deadline is not None and now > self.timeout_deadline:
            self.release("command timeout")

    def release(self, reason: str) -> None:
        """``releaseResources()``: drop the claim, disarm the timer, restart diagnostics.

        AMBIGUOUS: what XBot2 does with released joints is not public (§7.1); the emulator holds
        each joint where it is (references become the measured position, gains the defaults),
        which is visible in state columns 7-11.
        """
        self.timeout_deadline = None
        self.consecutive_steps = 0
        self.release_count += 1
        self.last_release_reason = reason
        self.motors.hold()
        log.warning("released resources: %s", reason)

    def trigger_safety(self) -> None:
        if not self.safety_triggered:
            log.warning("joint safety flag latched (test hook)")
        self.safety_triggered = True

    def clear_safety(self) -> None:
        if self.safety_triggered:
            log.warning("joint safety flag cleared (local restore)")
        self.safety_triggered = False

    # ---------------------------------------------------------------- hand and state (§4)

    def step(self, dt: float) -> None:
        """Advance the hand by ``dt`` seconds; a latched safety flag freezes it where it is."""
        cutoff = self.filter_cutoff_hz if self.filter_enabled else 0.0
        self.motors.step(dt, filter_cutoff_hz=cutoff, frozen=self.safety_triggered)

    def state_bytes(self, stamp: float, now: float) -> bytes:
        """Sense and serialise one state message; ``seq`` advances by one per call."""
        joints = self.motors.joint_rows(nan_temperatures=self.config.nan_temperatures)
        data = encode_state(StateMessage(seq=self.seq, stamp=stamp, joints=joints, imus=self.imu_rows))
        self.last_state_seq = self.seq
        self.seq = (self.seq + 1) & SEQ_MASK
        self.publish_count += 1
        self.last_publish_ns = int(now * 1e9)
        return data

    # ---------------------------------------------------------------- services (§6)

    def handle_request(self, raw: bytes, now: float) -> bytes | None:
        """Answer one request. ``None`` means "send no reply" (strict mode, §6.1 hazard)."""
        return self.services.handle(raw, now)
