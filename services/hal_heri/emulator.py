"""XBot2 ``zmq_io`` server emulator with simple HERI II motor dynamics.

Run as its own process::

    python -m services.hal_heri.emulator --protocol tcp --bind-host 127.0.0.1 \\
        --tcp-state-port 0 --tcp-cmd-port 0 --tcp-service-port 0 --block motor_finger1=1.2

It binds the three server sockets (state PUB, command SUB with CONFLATE, service REP; spec §2),
prints one JSON line ``{"event": "ready", ...}`` with the connectable endpoints on stdout, and runs
the plugin cycle of §2.3 at a fixed period: at most one command, the timeout check, one state
message, at most one service request. Signals: SIGINT/SIGTERM stop cleanly, SIGUSR1 latches the
joint-safety flag, SIGUSR2 clears it (the "local" restore of §7.2).

The pure part (:class:`EmulatorCore`) has no sockets so it can be driven directly; the process part
(:class:`EmulatorServer`, :func:`main`) only moves bytes and keeps time.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import os
import signal
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from types import FrameType
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt
import zmq

from .urdf_joints import DEFAULT_EFFORT_LIMIT, DEFAULT_VELOCITY_LIMIT, UrdfError, UrdfJoint, xbot2_joint_order
from .xbot2_wire import (
    DEFAULT_IPC_PATHS,
    DEFAULT_TCP_PORTS,
    MSG_MISSING_TYPE,
    MSG_PLUGIN_COMMAND_REFUSED,
    MSG_SAFETY_RESTORE_REFUSED,
    PLUGIN_COMMANDS_V3A,
    CommandHeader,
    CommandMessage,
    ControlMode,
    InvalidJointIdError,
    LengthMismatchError,
    MissingRequestTypeError,
    NonFiniteValueError,
    RequestFieldError,
    ServiceRequest,
    ServiceType,
    ServiceYamlError,
    ShortBufferError,
    StateMessage,
    UnconvertibleFieldError,
    decode_command,
    decode_command_header,
    decode_request,
    encode_reply,
    encode_state,
    unknown_type_message,
)

log = logging.getLogger("xbot2_emulator")

COMMAND_TIMEOUT_S: Final = 1.0  # §7.1
# HERI II hand_info motors_stiffness (§12.5): what a real HERI motor reports as its gain.
HERI_MOTOR_STIFFNESS: Final = 1.9815
PLUGIN_NAME: Final = "zmq_io"
_STANDARD_GRAVITY: Final = 9.80665
_STATS_WINDOW: Final = 100  # §5.5 step 3: inter-packet statistics over 100 samples
_OUTLIER_SIGMAS: Final = 5.0
# AMBIGUOUS/DEVIATION: the real server has no request size limit; the largest real request is
# well under 1 KiB, so anything this big is treated like unparseable YAML.
MAX_REQUEST_BYTES: Final = 64 * 1024
_MAX_SESSIONS: Final = 64  # per-session statistics kept; oldest dropped first

Flavour = Literal["v3b", "v3a"]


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


class _RateLimitedLog:
    """Logs each kind of complaint at most once per interval, so a flood of bad input cannot
    flood stderr or slow the cycle down; suppressed repeats are counted in the next line."""

    def __init__(self, interval_s: float = 1.0) -> None:
        self._interval = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()

    def __call__(self, level: int, key: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) < self._interval:
            self._suppressed[key] += 1
            return
        self._last[key] = now
        repeats = self._suppressed.pop(key, 0)
        suffix = f" (+{repeats} similar suppressed)" if repeats else ""
        log.log(level, msg + suffix, *args)


@dataclass
class _SessionStats:
    last_seq: int
    last_recv_ns: int
    intervals: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=_STATS_WINDOW))
    delays: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=_STATS_WINDOW))
    missed: int = 0


@dataclass
class EmulatorConfig:
    joints: list[UrdfJoint]
    urdf_text: str = ""
    srdf_text: str = ""
    imu_names: list[str] = field(default_factory=list)
    flavour: Flavour = "v3b"
    status_alias: bool = False
    safety_enabled: bool = False  # HERI II config: /jm/enable_safety: false (§12.6)
    filter_enabled: bool = False
    filter_cutoff_hz: float = 2.0  # HERI II config: /jm/tx_filter_cutoff: 2.0
    strict_yaml: bool = False
    nan_temperatures: bool = False
    default_stiffness: float = HERI_MOTOR_STIFFNESS
    default_damping: float = 0.0
    blocks: dict[str, float] = field(default_factory=dict)
    cmd_timeout_s: float = COMMAND_TIMEOUT_S



def _always(reply: bytes) -> Callable[[ServiceRequest, float], bytes]:
    """A service that answers every request with the same bytes."""
    return lambda _request, _now: reply

class EmulatorCore:
    """The plugin and the hand, without sockets. Times are ``time.monotonic()`` seconds."""

    def __init__(self, config: EmulatorConfig) -> None:
        self.config = config
        joints = config.joints
        self.joint_names: list[str] = [j.name for j in joints]
        n = self.n = len(joints)
        index = {name: i for i, name in enumerate(self.joint_names)}
        self.lower = np.array([j.lower for j in joints], dtype=float)
        self.upper = np.array([j.upper for j in joints], dtype=float)
        self.vmax = np.array([j.velocity for j in joints], dtype=float)
        self.effmax = np.array([j.effort for j in joints], dtype=float)
        self.viscous = np.array([j.damping for j in joints], dtype=float)
        self.leader, self.mult, self.offset = self._resolve_mimics(joints, index)
        self.is_mimic = self.leader >= 0
        self.block_pos = np.full(n, np.nan)
        for name, pos in config.blocks.items():
            if name not in index:
                raise ValueError(f"--block: unknown joint {name!r}")
            if self.is_mimic[index[name]]:
                raise ValueError(f"--block: {name!r} is a mimic joint; block its leader instead")
            self.block_pos[index[name]] = pos

        # Physical state; the hand starts at zero clamped into the limits (some exclude 0).
        self.q = np.clip(np.zeros(n), self.lower, self.upper)
        self.dq = np.zeros(n)
        self.eff = np.zeros(n)
        # Internal servo set-point: slews toward the reference at the velocity limit. The motor
        # follows it unless a limit or an object stops it; the gap is what produces effort.
        self.q_sp = self.q.copy()
        self.q_filt = self.q.copy()
        # A block stops motion toward it from the side the joint starts on.
        self.block_sign = np.where(np.isnan(self.block_pos), 0.0, np.where(self.block_pos >= self.q, 1.0, -1.0))
        # Reference feedback (state columns 7-11) and control mode per joint.
        self.pos_ref = self.q.copy()
        self.vel_ref = np.zeros(n)
        self.eff_ref = np.zeros(n)
        self.stiff = np.full(n, config.default_stiffness)
        self.damp = np.full(n, config.default_damping)
        self.mode = np.full(n, int(ControlMode.POSITION), dtype=np.int64)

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
        self.cmd_last_seq = 0  # AMBIGUOUS: spec gives no "never" value; zero like a fresh C++ member
        self.cmd_last_session_id = 0
        self.cmd_last_recv_ns: int | None = None
        self.sessions: dict[int, _SessionStats] = {}
        self.safety_triggered = False
        self.safety_enabled = config.safety_enabled
        self.filter_enabled = config.filter_enabled
        self.filter_cutoff_hz = config.filter_cutoff_hz
        self.release_count = 0
        self.last_release_reason = ""
        self.outcomes: collections.Counter[CommandOutcome] = collections.Counter()
        self._complain = _RateLimitedLog()
        self._static_replies = {
            ServiceType.URDF: encode_reply(True, "", config.urdf_text),
            ServiceType.SRDF: encode_reply(True, "", config.srdf_text),
            ServiceType.JOINT_NAMES: encode_reply(True, "", list(self.joint_names)),
            ServiceType.IMU_NAMES: encode_reply(True, "", list(config.imu_names)),
        }
        self._services = self._service_table()

    # ---------------------------------------------------------------- construction helpers

    @staticmethod
    def _resolve_mimics(
        joints: Sequence[UrdfJoint], index: dict[str, int]
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Flatten mimic chains to (root leader, multiplier, offset); the emulator keeps the
        linear URDF relation (the non-linear HERI coupling lives in the zee hand model)."""
        n = len(joints)
        leader = np.full(n, -1, dtype=np.int64)
        mult = np.ones(n)
        offset = np.zeros(n)
        for i, joint in enumerate(joints):
            m, o, cur, seen = 1.0, 0.0, joint, {joint.name}
            while cur.mimic_joint is not None:
                if cur.mimic_joint not in index:
                    raise ValueError(f"joint {cur.name!r} mimics unknown or fixed joint {cur.mimic_joint!r}")
                # q_cur = a·q_next + b and q_i = m·q_cur + o  =>  q_i = (m·a)·q_next + (m·b + o)
                m, o = m * cur.mimic_multiplier, m * cur.mimic_offset + o
                cur = joints[index[cur.mimic_joint]]
                if cur.name in seen:
                    raise ValueError(f"mimic loop through joint {cur.name!r}")
                seen.add(cur.name)
            if cur is not joint:
                leader[i], mult[i], offset[i] = index[cur.name], m, o
        return leader, mult, offset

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
            self._complain(logging.WARNING, "safety", "joint safety flag set: command ignored")
            return CommandOutcome.IGNORED_SAFETY
        try:
            head = decode_command_header(raw)
        except ShortBufferError as exc:
            self._complain(logging.ERROR, "short", "command dropped: %s", exc)
            return CommandOutcome.SHORT
        try:
            self._diagnostics(head, now)
            try:
                msg = decode_command(raw, num_joints=self.n, check_finite=True)
            except LengthMismatchError as exc:
                self._complain(logging.ERROR, "length", "command dropped: %s", exc)
                return CommandOutcome.BAD_LENGTH
            except InvalidJointIdError as exc:
                self._complain(logging.ERROR, "id", "command dropped: %s", exc)
                return CommandOutcome.BAD_ID
            except NonFiniteValueError as exc:
                # DEVIATION: the real zmq_io would apply a NaN reference; the emulator drops the
                # message exactly like a bad id (early return), as a NaN cannot drive a model.
                self._complain(logging.ERROR, "nonfinite", "command dropped: %s", exc)
                return CommandOutcome.NON_FINITE
            self._apply(msg)
            self.timeout_deadline = now + self.config.cmd_timeout_s
            self.consecutive_steps += 1
            self._move(msg)
            if self.safety_triggered:  # step 8: safety raised by move()
                self.release("joint safety triggered during move")
            return CommandOutcome.APPLIED
        except Exception as exc:  # step 9: log, skip, continue with the timeout check
            self._complain(logging.ERROR, "exception", "command processing failed: %r", exc)
            return CommandOutcome.ERROR

    def _diagnostics(self, head: CommandHeader, now: float) -> None:
        now_ns = int(now * 1e9)
        self.cmd_last_seq = head.seq
        self.cmd_last_session_id = head.client_session_id
        self.cmd_last_recv_ns = now_ns
        stats = self.sessions.get(head.client_session_id)
        if self.consecutive_steps == 0 or stats is None:
            # Not streaming: restart this session's statistics from this seq (§5.5 step 3).
            self.sessions.pop(head.client_session_id, None)
            self.sessions[head.client_session_id] = _SessionStats(head.seq, now_ns)
            if len(self.sessions) > _MAX_SESSIONS:  # garbage headers carry random session ids
                del self.sessions[next(iter(self.sessions))]
            return
        gap = (head.seq - stats.last_seq) & 0xFFFFFFFF
        if gap > 1:
            stats.missed += gap - 1
            self._complain(
                logging.WARNING, "missed", "session %x: %d command(s) missed", head.client_session_id, gap - 1
            )
        interval = (now_ns - stats.last_recv_ns) * 1e-9
        # Transport delay is only meaningful when client and server share CLOCK_MONOTONIC (§5.2).
        delay = (now_ns - head.stamp_ns) * 1e-9
        if len(stats.intervals) >= 10:
            mean = statistics.fmean(stats.intervals)
            # Floor sigma at 1 ms: intake is quantised to the cycle, so a steady stream has
            # near-zero spread and one-cycle jitter would otherwise count as an outlier.
            sigma = max(statistics.pstdev(stats.intervals), 1e-3)
            if abs(interval - mean) > _OUTLIER_SIGMAS * sigma:
                self._complain(
                    logging.WARNING,
                    "interval",
                    "session %x: inter-command time %.4f s is an outlier (mean %.4f s)",
                    head.client_session_id,
                    interval,
                    mean,
                )
        stats.intervals.append(interval)
        stats.delays.append(delay)
        stats.last_seq = head.seq
        stats.last_recv_ns = now_ns

    def _apply(self, msg: CommandMessage) -> None:
        # Rows in message order, so a duplicate id is applied twice and the last one wins (step 6).
        for row, jid in enumerate(msg.joint_ids):
            i = int(jid)
            p, v, e, k, d = (float(x) for x in msg.pvesd[row])
            self.pos_ref[i], self.vel_ref[i], self.eff_ref[i], self.stiff[i], self.damp[i] = p, v, e, k, d
            self.mode[i] = int(msg.ctrl_mode[row])

    def _move(self, msg: CommandMessage) -> None:
        if not self.safety_enabled or msg.joints_num == 0:
            return
        # AMBIGUOUS (§7.2 leaves joint-safety rules to XBot2): with safety enabled, a position
        # reference outside the URDF limits latches the safety flag.
        ids = msg.joint_ids.astype(np.int64)
        positional = (msg.ctrl_mode.astype(np.int64) & ControlMode.POSITION) != 0
        refs = msg.pos_ref
        outside = positional & ((refs < self.lower[ids]) | (refs > self.upper[ids]))
        if outside.any():
            bad = self.joint_names[int(ids[np.argmax(outside)])]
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
        self.pos_ref[:] = self.q
        self.q_sp[:] = self.q
        self.q_filt[:] = self.q
        self.vel_ref[:] = 0.0
        self.eff_ref[:] = 0.0
        self.stiff[:] = self.config.default_stiffness
        self.damp[:] = self.config.default_damping
        self.mode[:] = int(ControlMode.POSITION)
        log.warning("released resources: %s", reason)

    def trigger_safety(self) -> None:
        if not self.safety_triggered:
            log.warning("joint safety flag latched (test hook)")
        self.safety_triggered = True

    def clear_safety(self) -> None:
        if self.safety_triggered:
            log.warning("joint safety flag cleared (local restore)")
        self.safety_triggered = False

    # ---------------------------------------------------------------- hand dynamics

    def step(self, dt: float) -> None:
        """Advance the hand by ``dt`` seconds."""
        if dt <= 0.0:
            return
        own = ~self.is_mimic
        mode = self.mode
        position = (mode & ControlMode.POSITION) != 0
        velocity = ((mode & ControlMode.VELOCITY) != 0) & ~position
        if self.filter_enabled and self.filter_cutoff_hz > 0.0:
            alpha = 1.0 - math.exp(-2.0 * math.pi * self.filter_cutoff_hz * dt)
            self.q_filt += alpha * (self.pos_ref - self.q_filt)
        else:
            self.q_filt[:] = self.pos_ref
        step_max = self.vmax * dt
        if self.safety_triggered:
            # A latched safety flag freezes the hand where it is.
            self.q_sp[:] = self.q
        else:
            target_step = np.where(
                position,
                self.q_filt - self.q_sp,
                np.where(velocity, self.vel_ref * dt, 0.0),
            )
            self.q_sp += np.clip(target_step, -step_max, step_max)
            # Pure velocity control must not wind up a position error beyond the limits.
            self.q_sp = np.where(velocity, np.clip(self.q_sp, self.lower, self.upper), self.q_sp)
            self.q_filt = np.where(position, self.q_filt, self.q_sp)
        q_new = np.clip(self.q_sp, self.lower, self.upper)
        blocked_up = self.block_sign > 0
        blocked_down = self.block_sign < 0
        q_new = np.where(blocked_up, np.minimum(q_new, self.block_pos), q_new)
        q_new = np.where(blocked_down, np.maximum(q_new, self.block_pos), q_new)
        # Mimic followers: linear in their (root) leader, clamped to their own limits.
        followers = np.flatnonzero(self.is_mimic)
        if followers.size:
            lead = self.leader[followers]
            q_new[followers] = np.clip(
                self.mult[followers] * q_new[lead] + self.offset[followers],
                self.lower[followers],
                self.upper[followers],
            )
        dq = (q_new - self.q) / dt
        stiffness = np.where((mode & ControlMode.STIFFNESS) != 0, self.stiff, self.config.default_stiffness)
        feedforward = np.where((mode & ControlMode.EFFORT) != 0, self.eff_ref, 0.0)
        # Effort of a position servo: stiffness times the gap between set-point and actual
        # position (large only when something stops the motor), plus viscous friction.
        eff = stiffness * (self.q_sp - q_new) + self.viscous * dq + feedforward
        eff = np.clip(eff, -self.effmax, self.effmax)
        self.eff = np.where(own, eff, 0.0)
        self.q = q_new
        self.dq = dq

    # ---------------------------------------------------------------- state (§4)

    def state_bytes(self, stamp: float, now: float) -> bytes:
        """Sense and serialise one state message; ``seq`` advances by one per call."""
        joints = np.empty((self.n, 12))
        joints[:, 0] = self.q
        joints[:, 1] = self.q  # rigid transmission in the emulator: motor side = link side
        joints[:, 2] = self.dq
        joints[:, 3] = self.dq
        joints[:, 4] = self.eff
        joints[:, 5:7] = np.nan if self.config.nan_temperatures else 0.0  # never written by zmq_io
        joints[:, 7] = self.pos_ref
        joints[:, 8] = self.vel_ref
        joints[:, 9] = self.eff_ref
        joints[:, 10] = self.stiff
        joints[:, 11] = self.damp
        data = encode_state(StateMessage(seq=self.seq, stamp=stamp, joints=joints, imus=self.imu_rows))
        self.last_state_seq = self.seq
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        self.publish_count += 1
        self.last_publish_ns = int(now * 1e9)
        return data

    # ---------------------------------------------------------------- services (§6)

    def _service_table(self) -> dict[str, Callable[[ServiceRequest, float], bytes]]:
        table: dict[str, Callable[[ServiceRequest, float], bytes]] = {
            str(kind): _always(reply) for kind, reply in self._static_replies.items()
        }
        table[ServiceType.SET_FILTER_FREQUENCY_HZ] = self._srv_set_filter
        table[ServiceType.HEALTH] = self._srv_health
        table[ServiceType.PLUGIN_COMMAND] = self._srv_plugin_command
        table[ServiceType.SAFETY_RESTORE] = self._srv_safety_restore
        if self.config.flavour == "v3a":
            table[ServiceType.PLUGIN_STATUS] = self._srv_plugin_status
            table[ServiceType.SAFETY_STATUS] = self._srv_safety_status
            table[ServiceType.STATE_STATS] = self._srv_state_stats
            table[ServiceType.CMD_STATS] = self._srv_cmd_stats
        if self.config.status_alias:
            table[ServiceType.STATUS] = self._srv_health
        return table

    def handle_request(self, raw: bytes, now: float) -> bytes | None:
        """Answer one request. ``None`` means "send no reply" (strict mode, §6.1 hazard)."""
        if len(raw) > MAX_REQUEST_BYTES:
            # Parsing megabytes of YAML would stall the cycle and with it the state stream.
            return self._unanswerable(f"invalid request: {len(raw)} bytes exceed {MAX_REQUEST_BYTES}")
        try:
            request = decode_request(raw)
        except MissingRequestTypeError:
            return encode_reply(False, MSG_MISSING_TYPE)
        except ServiceYamlError as exc:
            return self._unanswerable(f"invalid request: {exc}")
        handler = self._services.get(request.type)
        if handler is None:
            return encode_reply(False, unknown_type_message(request.type))
        try:
            return handler(request, now)
        except UnconvertibleFieldError as exc:
            return self._unanswerable(str(exc))
        except RequestFieldError as exc:
            return encode_reply(False, str(exc))

    def _unanswerable(self, reason: str) -> bytes | None:
        # The real server throws here and never replies (§6.1). DEVIATION by default: reply
        # success: false so the client learns why; --strict-yaml restores the real behaviour.
        self._complain(logging.ERROR, "yaml", "bad service request: %s", reason[:200])
        return None if self.config.strict_yaml else encode_reply(False, reason)

    def _age_s(self, stamp_ns: int | None, now: float) -> float:
        return -1.0 if stamp_ns is None else max(0.0, now - stamp_ns * 1e-9)

    def _srv_set_filter(self, req: ServiceRequest, _now: float) -> bytes:
        enabled = req.bool_field("enabled")  # checked first, as the server does
        cutoff = req.float_field("cutoff_hz")
        # AMBIGUOUS: enable_filter's own acceptance rule is XBot2-internal; the emulator refuses
        # a non-positive or non-finite cutoff when enabling.
        ok = (not enabled) or (math.isfinite(cutoff) and cutoff > 0.0)
        if ok:
            if enabled and not self.filter_enabled:
                self.q_filt[:] = self.q_sp  # start the filter where the motors are
            self.filter_enabled = enabled
            self.filter_cutoff_hz = cutoff if math.isfinite(cutoff) else self.filter_cutoff_hz
        return encode_reply(ok, "")

    def _health_data(self, now: float) -> dict[str, Any]:
        data: dict[str, Any] = {
            "zmq_io_state_ok": True,
            "zmq_io_state": "Running",
            "safety_enabled": self.safety_enabled,
            "filter_enabled": self.filter_enabled,
            "filter_cutoff_hz": float(self.filter_cutoff_hz),
            "safety_triggered": self.safety_triggered,
            "state_last_publish_age_s": self._age_s(self.last_publish_ns, now),
        }
        if self.config.flavour == "v3a":
            data.update(
                state_last_seq=self.last_state_seq,
                state_publish_count=self.publish_count,
                cmd_last_seq=self.cmd_last_seq,
                cmd_last_session_id=self.cmd_last_session_id,
                cmd_last_recv_age_s=self._age_s(self.cmd_last_recv_ns, now),
                cmd_timeout_active=self.timeout_deadline is not None,
            )
        return data

    def _srv_health(self, _req: ServiceRequest, now: float) -> bytes:
        return encode_reply(True, "", self._health_data(now))

    def _srv_plugin_command(self, req: ServiceRequest, _now: float) -> bytes:
        plugin = req.str_field("plugin")
        command = req.str_field("command")
        if self.config.flavour == "v3b":
            return encode_reply(False, MSG_PLUGIN_COMMAND_REFUSED)
        if command not in PLUGIN_COMMANDS_V3A:
            return encode_reply(False, f"invalid plugin command '{command}'")
        # The emulator hosts only zmq_io and will not stop itself: only "start" of zmq_io succeeds
        # (a no-op, it is running). AMBIGUOUS/DEVIATION: XBot2 would decide.
        if plugin == PLUGIN_NAME and command == "start":
            return encode_reply(True, "")
        return encode_reply(False, f"failed to send '{command}' to plugin '{plugin}'")

    def _srv_safety_restore(self, _req: ServiceRequest, _now: float) -> bytes:
        if self.config.flavour == "v3b":
            return encode_reply(False, MSG_SAFETY_RESTORE_REFUSED)
        # V3a: the restore result is XBot2's; the emulator's flag always restores.
        self.clear_safety()
        return encode_reply(True, "")

    def _srv_plugin_status(self, req: ServiceRequest, _now: float) -> bytes:
        plugin = req.str_field("plugin")
        if plugin != PLUGIN_NAME:
            return encode_reply(False, f"failed to read plugin state for '{plugin}'")
        return encode_reply(True, "", {"state": "Running"})

    def _srv_safety_status(self, _req: ServiceRequest, _now: float) -> bytes:
        return encode_reply(
            True,
            "",
            {
                "safety_enabled": self.safety_enabled,
                "filter_enabled": self.filter_enabled,
                "cutoff_hz": float(self.filter_cutoff_hz),
                "safety_triggered": self.safety_triggered,
            },
        )

    def _srv_state_stats(self, _req: ServiceRequest, now: float) -> bytes:
        return encode_reply(
            True,
            "",
            {
                "last_seq": self.last_state_seq,
                "publish_count": self.publish_count,
                "last_publish_monotonic_ns": self.last_publish_ns or 0,
                "last_publish_age_s": self._age_s(self.last_publish_ns, now),
            },
        )

    def _srv_cmd_stats(self, _req: ServiceRequest, now: float) -> bytes:
        remaining = 0.0 if self.timeout_deadline is None else max(0.0, self.timeout_deadline - now)
        return encode_reply(
            True,
            "",
            {
                "last_seq": self.cmd_last_seq,
                "last_session_id": self.cmd_last_session_id,
                "last_recv_monotonic_ns": self.cmd_last_recv_ns or 0,
                "last_recv_age_s": self._age_s(self.cmd_last_recv_ns, now),
                "consecutive_steps": self.consecutive_steps,
                "timeout_active": self.timeout_deadline is not None,
                "timeout_remaining_s": remaining,
            },
        )


# ============================================================================================
# Process shell
# ============================================================================================


@dataclass(frozen=True)
class BindEndpoints:
    state: str
    cmd: str
    service: str


def bind_endpoints(args: argparse.Namespace) -> BindEndpoints:
    if args.protocol == "tcp":

        def tcp(port: int) -> str:
            return f"tcp://{args.bind_host}:{port if port else '*'}"  # port 0: ephemeral

        return BindEndpoints(tcp(args.tcp_state_port), tcp(args.tcp_cmd_port), tcp(args.tcp_service_port))
    return BindEndpoints(f"ipc://{args.ipc_state_path}", f"ipc://{args.ipc_cmd_path}", f"ipc://{args.ipc_service_path}")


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


def _connectable(endpoint: str) -> str:
    # A wildcard bind reports 0.0.0.0 / [::]; print an address a local client can connect to.
    return endpoint.replace("tcp://0.0.0.0:", "tcp://127.0.0.1:").replace("tcp://[::]:", "tcp://[::1]:")


def _default_urdf() -> Path:
    env = os.environ.get("ZEE_HERI_URDF")
    if env:
        return Path(env)
    # The shared hand corpus sits next to the project root (DESIGN §9; $ZEE_HANDS as the tests
    # use it); it is read from there, never copied into the project.
    corpus = os.environ.get("ZEE_HANDS") or Path(__file__).resolve().parents[3] / "shared" / "hands"
    return Path(corpus) / "heri_II" / "heri_II.urdf"


def _parse_block(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        pos = float(value)
    except ValueError:
        pos = math.nan
    if not sep or not name or not math.isfinite(pos):
        raise argparse.ArgumentTypeError(f"expected JOINT=POSITION, got {text!r}")
    return name, pos


def _positive_ms(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and 0.1 <= value <= 1000.0):
        raise argparse.ArgumentTypeError(f"period must be between 0.1 and 1000 ms, got {text!r}")
    return value


def build_arg_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m services.hal_heri.emulator",
        description="Emulate the XBot2 zmq_io plugin (V3 wire format, V3b services) with HERI II motors.",
    )
    p.add_argument("--protocol", choices=("tcp", "ipc"), default="ipc", help="transport (default ipc, as zmq_io)")
    p.add_argument("--bind-host", default="*", help="tcp bind address (default '*': all interfaces)")
    p.add_argument("--tcp-state-port", type=int, default=DEFAULT_TCP_PORTS["state"], help="0 = ephemeral")
    p.add_argument("--tcp-cmd-port", type=int, default=DEFAULT_TCP_PORTS["cmd"], help="0 = ephemeral")
    p.add_argument("--tcp-service-port", type=int, default=DEFAULT_TCP_PORTS["service"], help="0 = ephemeral")
    p.add_argument("--ipc-state-path", default=DEFAULT_IPC_PATHS["state"])
    p.add_argument("--ipc-cmd-path", default=DEFAULT_IPC_PATHS["cmd"])
    p.add_argument("--ipc-service-path", default=DEFAULT_IPC_PATHS["service"])
    p.add_argument("--period-ms", type=_positive_ms, default=5.0, help="cycle period (5 = nrt_main; 1 also works)")
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--urdf",
        type=Path,
        default=None,
        help="joint list, limits and urdf service text (default: $ZEE_HERI_URDF, else heri_II/heri_II.urdf "
        "in $ZEE_HANDS or ../shared/hands)",
    )
    src.add_argument(
        "--joint-names", default=None, help="comma-separated joint list instead of a URDF (limits ±π, velocity 1)"
    )
    p.add_argument("--srdf", type=Path, default=None, help="srdf service text (default: URDF path with .srdf)")
    p.add_argument("--imu", action="append", default=[], metavar="NAME", help="add an emulated IMU (repeatable)")
    p.add_argument(
        "--block",
        action="append",
        default=[],
        type=_parse_block,
        metavar="JOINT=POS",
        help="an object the joint cannot move past; effort rises against it (repeatable)",
    )
    p.add_argument(
        "--stiffness",
        type=float,
        default=HERI_MOTOR_STIFFNESS,
        help="default motor stiffness reported and used for effort (Nm/rad)",
    )
    p.add_argument("--damping", type=float, default=0.0, help="default damping reported (Nm·s/rad)")
    p.add_argument(
        "--flavour",
        choices=("v3b", "v3a"),
        default="v3b",
        help="service set: v3b (target) or v3a (extra stats services and health fields)",
    )
    p.add_argument("--status-alias", action="store_true", help="also answer the client-only 'status' (§6.4)")
    p.add_argument(
        "--safety-enabled",
        action="store_true",
        help="XBot2 joint safety on: an out-of-limit position reference latches the flag",
    )
    p.add_argument("--filter", action="store_true", help="start with the joint-safety reference filter on")
    p.add_argument("--filter-cutoff-hz", type=float, default=2.0)
    p.add_argument(
        "--strict-yaml",
        action="store_true",
        help="never answer unparseable requests (like the real server) instead of success: false",
    )
    p.add_argument("--nan-temperatures", action="store_true", help="send NaN in the never-written columns 5-6")
    p.add_argument("--log-level", default="WARNING", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def build_config(args: argparse.Namespace) -> EmulatorConfig:
    urdf_text = ""
    srdf_text = ""
    if args.joint_names is not None:
        names = [n.strip() for n in args.joint_names.split(",") if n.strip()]
        if not names or len(set(names)) != len(names):
            raise ValueError("--joint-names needs unique, non-empty names")
        joints = [
            UrdfJoint(
                n,
                "revolute",
                "",
                "",
                -math.pi,
                math.pi,
                DEFAULT_VELOCITY_LIMIT,
                DEFAULT_EFFORT_LIMIT,
                0.0,
                0.0,
                None,
                1.0,
                0.0,
            )
            for n in names
        ]
    else:
        urdf_path: Path = args.urdf or _default_urdf()
        urdf_text = urdf_path.read_text(encoding="utf-8")
        joints = xbot2_joint_order(urdf_text)
        srdf_path: Path = args.srdf or urdf_path.with_suffix(".srdf")
        if args.srdf is not None or srdf_path.exists():
            srdf_text = srdf_path.read_text(encoding="utf-8")
    if len(set(args.imu)) != len(args.imu):
        raise ValueError("--imu names must be unique")
    return EmulatorConfig(
        joints=joints,
        urdf_text=urdf_text,
        srdf_text=srdf_text,
        imu_names=sorted(args.imu),  # §4.5: IMU map order, assumed name-sorted
        flavour=args.flavour,
        status_alias=args.status_alias,
        safety_enabled=args.safety_enabled,
        filter_enabled=args.filter,
        filter_cutoff_hz=args.filter_cutoff_hz,
        strict_yaml=args.strict_yaml,
        nan_temperatures=args.nan_temperatures,
        default_stiffness=args.stiffness,
        default_damping=args.damping,
        blocks=dict(args.block),
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_arg_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr, format="xbot2-emulator %(levelname)s: %(message)s")
    try:
        core = EmulatorCore(build_config(args))
    except (OSError, UrdfError, ValueError) as exc:
        print(f"xbot2-emulator: error: {exc}", file=sys.stderr)
        return 2
    server = EmulatorServer(core, bind_endpoints(args), args.period_ms / 1000.0)

    def on_stop(_signum: int, _frame: FrameType | None) -> None:
        server.request_stop()

    def on_safety(signum: int, _frame: FrameType | None) -> None:
        server.request_safety(signum == signal.SIGUSR1)

    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGUSR1, on_safety)
    signal.signal(signal.SIGUSR2, on_safety)
    try:
        try:
            bound = server.bind()
        except zmq.ZMQError as exc:
            print(f"xbot2-emulator: error: cannot bind: {exc}", file=sys.stderr)
            return 2
        ready = {
            "event": "ready",
            "pid": os.getpid(),
            "state": _connectable(bound["state"]),
            "command": _connectable(bound["command"]),
            "service": _connectable(bound["service"]),
            "joints": core.n,
            "period_s": server.period_s,
        }
        print(json.dumps(ready), flush=True)
        server.run()
    finally:
        server.close()
    log.info("stopped after %d cycles", core.publish_count)
    return 0


if __name__ == "__main__":
    sys.exit(main())
