"""Synchronous ZeroMQ client for the XBot2 ``zmq_io`` API (spec §2, §7.4, §8).

Sockets as the spec prescribes: state SUB with ``CONFLATE=1`` set before connect (so a read
always yields the newest unread state), command PUB, and a fresh REQ socket per service call with
``LINGER=0`` and send/receive timeouts. Nothing here blocks unless a method says it waits.
"""

from __future__ import annotations

import collections
import math
import os
import time
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any, Final, Self

import numpy as np
import numpy.typing as npt
import zmq

from .command import PVESD_COLS, CommandMessage, ControlMode, encode_command
from .endpoints import Endpoints
from .errors import (
    InvalidFieldError,
    InvalidJointIdError,
    ServiceTimeoutError,
    StateTimeoutError,
    UnknownServiceError,
    XBot2ProtocolError,
)
from .health import HealthData, parse_health
from .layout import SEQ_MASK
from .services import ServiceType, decode_reply, encode_request, parse_name_list, parse_text, reply_data
from .state import StateMessage, decode_state, joint_index_map

DEFAULT_SERVICE_TIMEOUT_S: Final = 5.0  # pyxbot default (§2.1)
DEFAULT_HEALTH_TIMEOUT_S: Final = 1.0  # pyxbot uses 1 s for health
_AGE_WINDOW: Final = 200  # §4.2: sliding minimum over 200 samples


class XBot2Client:
    """Client side of the XBot2 ZeroMQ API. Call :meth:`start` (or use ``with``) before streaming."""

    def __init__(
        self,
        endpoints: Endpoints,
        *,
        service_timeout_s: float = DEFAULT_SERVICE_TIMEOUT_S,
        health_timeout_s: float = DEFAULT_HEALTH_TIMEOUT_S,
        session_id: int | None = None,
        context: zmq.Context[zmq.Socket[bytes]] | None = None,
    ) -> None:
        self.endpoints = endpoints
        self.service_timeout_s = service_timeout_s
        self.health_timeout_s = health_timeout_s
        # Random per client object (§5.2); only separates the server's statistics.
        self.session_id = session_id if session_id is not None else int.from_bytes(os.urandom(8), "little")
        self._own_context = context is None
        self._ctx = context if context is not None else zmq.Context()
        self._sub: zmq.Socket[bytes] | None = None
        self._pub: zmq.Socket[bytes] | None = None
        self._seq = 0
        self._joint_names: tuple[str, ...] = ()
        self._imu_names: tuple[str, ...] = ()
        self._index: dict[str, int] = {}
        self._urdf = ""
        self._last_state: StateMessage | None = None
        self._age_offsets: collections.deque[float] = collections.deque(maxlen=_AGE_WINDOW)
        self.rejected_states = 0

    # ---------------------------------------------------------------- lifecycle (§8)

    def start(self) -> None:
        """joint_names → imu_names → SUB (CONFLATE before connect) → PUB → urdf, as §8."""
        if self._sub is not None:
            return
        self._joint_names = self.get_joint_names()
        self._index = joint_index_map(self._joint_names)
        self._imu_names = self.get_imu_names()
        sub = self._ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.CONFLATE, 1)  # only effective if set before connect
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(self.endpoints.state)
        pub = self._ctx.socket(zmq.PUB)
        pub.connect(self.endpoints.command)
        self._sub, self._pub = sub, pub
        self._urdf = self.get_urdf()

    def close(self) -> None:
        for sock in (self._sub, self._pub):
            if sock is not None:
                sock.close(linger=0)  # never hang at exit on unsent commands
        self._sub = self._pub = None
        if self._own_context:
            self._ctx.term()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ---------------------------------------------------------------- metadata

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joint_names

    @property
    def imu_names(self) -> tuple[str, ...]:
        return self._imu_names

    @property
    def urdf(self) -> str:
        return self._urdf

    def joint_index(self, name: str) -> int:
        """State row / command id of a joint (KeyError for unknown names, as pyxbot)."""
        return self._index[name]

    # ---------------------------------------------------------------- services (§6)

    def call(self, request_type: str, *, timeout_s: float | None = None, **fields: Any) -> Any:
        """One service round trip on a fresh REQ socket; returns ``data`` (None if absent).

        Raises :class:`ServiceTimeoutError` when no reply arrives in time,
        :class:`ServiceFailedError` (or :class:`UnknownServiceError`) on ``success: false`` and
        :class:`ServiceYamlError`/:class:`ServiceReplyError` on a malformed reply.
        """
        request = encode_request(request_type, **fields)
        timeout = self.service_timeout_s if timeout_s is None else timeout_s
        timeout_ms = max(1, int(timeout * 1000))
        sock = self._ctx.socket(zmq.REQ)
        try:
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
            sock.setsockopt(zmq.SNDTIMEO, timeout_ms)
            sock.connect(self.endpoints.service)
            try:
                sock.send(request)
                raw = sock.recv()
            except zmq.Again:
                raise ServiceTimeoutError(
                    f"no reply to '{request_type}' from {self.endpoints.service} within {timeout:g} s"
                ) from None
        finally:
            sock.close(linger=0)  # a late reply to this request then goes nowhere, harmlessly
        return reply_data(decode_reply(raw), request_type)

    def get_joint_names(self) -> tuple[str, ...]:
        return parse_name_list(self.call(ServiceType.JOINT_NAMES), "joint_names")

    def get_imu_names(self) -> tuple[str, ...]:
        return parse_name_list(self.call(ServiceType.IMU_NAMES), "imu_names")

    def get_urdf(self) -> str:
        return parse_text(self.call(ServiceType.URDF), "urdf")

    def get_srdf(self) -> str:
        return parse_text(self.call(ServiceType.SRDF), "srdf")

    def get_health(self, timeout_s: float | None = None) -> HealthData:
        """``health``; on ``unknown request type: health`` retry once with ``status`` (§6.4)."""
        timeout = self.health_timeout_s if timeout_s is None else timeout_s
        try:
            data = self.call(ServiceType.HEALTH, timeout_s=timeout)
        except UnknownServiceError:
            data = self.call(ServiceType.STATUS, timeout_s=timeout)
        return parse_health(data)

    def set_filter_frequency_hz(self, cutoff_hz: float, enabled: bool = True) -> None:
        """Raises :class:`ServiceFailedError` when XBot2 refuses."""
        if not math.isfinite(cutoff_hz):
            raise InvalidFieldError(f"cutoff_hz must be finite, got {cutoff_hz}")
        self.call(ServiceType.SET_FILTER_FREQUENCY_HZ, enabled=bool(enabled), cutoff_hz=float(cutoff_hz))

    def plugin_command(self, plugin: str, command: str) -> None:
        """Always refused by a V3b server; kept because V3a servers may accept it."""
        self.call(ServiceType.PLUGIN_COMMAND, plugin=plugin, command=command)

    def safety_restore(self) -> None:
        """Always refused by a V3b server (the flag is cleared locally, §7.2)."""
        self.call(ServiceType.SAFETY_RESTORE)

    # ---------------------------------------------------------------- state stream (§4)

    def _require_started(self) -> tuple[zmq.Socket[bytes], zmq.Socket[bytes]]:
        if self._sub is None or self._pub is None:
            raise XBot2ProtocolError("client not started: call start() first")
        return self._sub, self._pub

    def _accept(self, raw: bytes) -> StateMessage:
        try:
            state = decode_state(raw, expected_joints=len(self._joint_names), expected_imus=len(self._imu_names))
        except XBot2ProtocolError:
            self.rejected_states += 1
            raise
        self._age_offsets.append(time.monotonic() - state.stamp)
        self._last_state = state
        return state

    def latest_state(self) -> StateMessage | None:
        """Non-blocking: the newest state not read before, or None if none arrived since.

        Raises a :class:`XBot2ProtocolError` subclass if that message is malformed (it is then
        counted in ``rejected_states`` and the next call reads the next one).
        """
        sub, _ = self._require_started()
        try:
            raw = sub.recv(zmq.NOBLOCK)
        except zmq.Again:
            return None
        return self._accept(raw)

    @property
    def last_state(self) -> StateMessage | None:
        """The most recent valid state received by any read, without touching the socket."""
        return self._last_state

    def wait_state(self, timeout_s: float = 1.0) -> StateMessage:
        """Block up to ``timeout_s`` for the next unread state; :class:`StateTimeoutError` if none."""
        sub, _ = self._require_started()
        if sub.poll(max(0, int(timeout_s * 1000)), zmq.POLLIN) == 0:
            raise StateTimeoutError(f"no state from {self.endpoints.state} within {timeout_s:g} s")
        return self._accept(sub.recv())

    def wait_for_state_stream(self, timeout_s: float = 5.0, min_seq_delta: int = 1) -> StateMessage:
        """Wait until ``seq`` has advanced by ``min_seq_delta`` (a live stream, like pyxbot)."""
        deadline = time.monotonic() + timeout_s
        first = self.wait_state(timeout_s)
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise StateTimeoutError(f"state seq did not advance by {min_seq_delta} within {timeout_s:g} s")
            state = self.wait_state(remaining)
            if ((state.seq - first.seq) & SEQ_MASK) >= min_seq_delta:
                return state

    def state_age_s(self) -> float | None:
        """Estimated age of the last state (§4.2): only stamp *differences* are trusted, so the
        offset between the two clocks is the minimum of ``monotonic − stamp`` over the window."""
        if self._last_state is None or not self._age_offsets:
            return None
        return max(0.0, time.monotonic() - (self._last_state.stamp + min(self._age_offsets)))

    # ---------------------------------------------------------------- commands (§5)

    def send_command(
        self,
        joints: Sequence[str | int],
        pvesd: npt.ArrayLike,
        ctrl_mode: int | Sequence[int] | npt.ArrayLike = ControlMode.POSITION,
        *,
        stamp_ns: int | None = None,
    ) -> int:
        """Publish one command for ``joints`` (names or ids); returns the ``seq`` used.

        ``pvesd`` is (K, 5): pos_ref, vel_ref, eff_ref, stiffness, damping. Never blocks (PUB);
        the server does not acknowledge, watch state columns 7-11 for the effect.
        """
        _, pub = self._require_started()
        ids = [self._resolve(j) for j in joints]
        rows = np.asarray(pvesd, dtype=np.float64).reshape(-1, PVESD_COLS) if len(ids) else np.zeros((0, 5))
        if rows.shape[0] != len(ids):
            raise InvalidFieldError(f"{len(ids)} joints but {rows.shape[0]} pvesd rows")
        modes = np.full(len(ids), int(ctrl_mode)) if isinstance(ctrl_mode, int | np.integer) else np.asarray(ctrl_mode)
        msg = CommandMessage(
            seq=self._seq,
            stamp_ns=time.monotonic_ns() if stamp_ns is None else stamp_ns,  # CLOCK_MONOTONIC (§5.2)
            client_session_id=self.session_id,
            joint_ids=np.asarray(ids, dtype=np.int64),
            pvesd=rows,
            ctrl_mode=modes,
        )
        pub.send(encode_command(msg))
        seq = self._seq
        self._seq = (self._seq + 1) & SEQ_MASK
        return seq

    def send_positions(
        self,
        positions: Mapping[str, float],
        ctrl_mode: int = ControlMode.POSITION,
        *,
        stiffness: float = 0.0,
        damping: float = 0.0,
    ) -> int:
        """Position references by joint name (what ROSEE's XBot2 HAL sends, §12.4)."""
        names = list(positions)
        rows = [[float(positions[n]), 0.0, 0.0, stiffness, damping] for n in names]
        return self.send_command(names, rows, ctrl_mode)

    def send_keepalive(self) -> int:
        """A K = 0 command: changes nothing but refreshes the server's 1 s timeout (§5.5)."""
        return self.send_command([], np.zeros((0, PVESD_COLS)))

    def _resolve(self, joint: str | int) -> int:
        if isinstance(joint, str):
            return self._index[joint]
        jid = int(joint)
        if not 0 <= jid < len(self._joint_names):
            raise InvalidJointIdError(f"joint id {jid} outside [0, {len(self._joint_names)})")
        return jid
