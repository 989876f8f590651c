"""The command message (spec §5): what a client sends to set references, and the server's
command timeout (§7.1).

Layout (little-endian, packed, §3): ``seq:u32 @0, stamp_ns:u64 @4, joints_num:u32 @12,
client_session_id:u64 @16``, then ``i32[K]`` joint ids, ``f64[K][5]`` pvesd, ``i32[K]`` ctrl_mode; size
``24 + 48·K``. Bytes in, a validated :class:`CommandMessage` out, and back.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntFlag
from typing import Final

import numpy as np
import numpy.typing as npt

from .errors import (
    InvalidFieldError,
    InvalidJointIdError,
    NonFiniteValueError,
    OversizedBufferError,
    ShortBufferError,
    TruncatedMessageError,
)
from .layout import I32_MAX, I32_MIN, U32_MAX, U64_MAX, Buffer, as_bytes, float_matrix, int_vector, readonly

COMMAND_HEADER: Final = struct.Struct("<IQIQ")  # seq, stamp_ns, joints_num, client_session_id
COMMAND_HEADER_SIZE: Final = COMMAND_HEADER.size  # 24
PVESD_COLS: Final = 5
COMMAND_ROW_SIZE: Final = 4 + 8 * PVESD_COLS + 4  # 48: id + pvesd + ctrl_mode
# pvesd column names as §5.2 writes them.
PVESD_COLUMNS: Final[tuple[str, ...]] = ("pos_ref", "vel_ref", "eff_ref", "stiffness", "damping")
# The server releases its claim on the joints when no valid command arrived for this long (§7.1);
# a client keeps its claim by sending at least this often.
COMMAND_TIMEOUT_S: Final = 1.0


class ControlMode(IntFlag):
    """xbot2_interface ``ControlMode::Type`` bit mask (§5.3); unknown bits are kept, not rejected."""

    NONE = 0
    POSITION = 1
    VELOCITY = 2
    EFFORT = 4
    STIFFNESS = 8
    DAMPING = 16
    ACCELERATION = 32
    IMPEDANCE = 24  # stiffness + damping
    POS_IMPEDANCE = 25  # position + stiffness + damping
    ALL = 63


def command_message_size(joints_num: int) -> int:
    """Bytes of a V3 command message with K rows: ``24 + 48·K``."""
    return COMMAND_HEADER_SIZE + COMMAND_ROW_SIZE * joints_num


@dataclass(frozen=True)
class CommandHeader:
    """The 24-byte V3 command header (readable even when the body is malformed, §5.5 step 3)."""

    seq: int
    stamp_ns: int
    joints_num: int
    client_session_id: int


@dataclass(frozen=True, eq=False)  # eq=False: see StateMessage
class CommandMessage:
    """One command. ``joint_ids`` (K,), ``pvesd`` (K, 5), ``ctrl_mode`` (K,); rows in sending order."""

    seq: int
    stamp_ns: int
    client_session_id: int
    joint_ids: npt.NDArray[np.int32]
    pvesd: npt.NDArray[np.float64]
    ctrl_mode: npt.NDArray[np.int32]

    def __post_init__(self) -> None:
        for name, value, hi in (
            ("seq", self.seq, U32_MAX),
            ("stamp_ns", self.stamp_ns, U64_MAX),
            ("client_session_id", self.client_session_id, U64_MAX),
        ):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value <= hi:
                raise InvalidFieldError(f"{name} must be an integer in [0, {hi}], got {value!r}")
        ids = int_vector(self.joint_ids, "joint_ids", I32_MIN, I32_MAX).astype(np.int32)
        modes = int_vector(self.ctrl_mode, "ctrl_mode", I32_MIN, I32_MAX).astype(np.int32)
        pvesd = float_matrix(self.pvesd, PVESD_COLS, "pvesd")
        if not len(ids) == len(modes) == pvesd.shape[0]:
            raise InvalidFieldError(
                f"row counts disagree: {len(ids)} joint_ids, {pvesd.shape[0]} pvesd rows, "
                f"{len(modes)} ctrl_mode entries"
            )
        object.__setattr__(self, "seq", int(self.seq))
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        object.__setattr__(self, "client_session_id", int(self.client_session_id))
        object.__setattr__(self, "joint_ids", ids)
        object.__setattr__(self, "ctrl_mode", modes)
        object.__setattr__(self, "pvesd", pvesd)

    @property
    def joints_num(self) -> int:
        return int(self.joint_ids.shape[0])

    @property
    def header(self) -> CommandHeader:
        return CommandHeader(self.seq, self.stamp_ns, self.joints_num, self.client_session_id)

    @property
    def pos_ref(self) -> npt.NDArray[np.float64]:
        """Position references."""
        return self.pvesd[:, 0]

    @property
    def vel_ref(self) -> npt.NDArray[np.float64]:
        """Velocity references."""
        return self.pvesd[:, 1]

    @property
    def eff_ref(self) -> npt.NDArray[np.float64]:
        """Effort references."""
        return self.pvesd[:, 2]

    @property
    def stiffness(self) -> npt.NDArray[np.float64]:
        """Stiffness gains."""
        return self.pvesd[:, 3]

    @property
    def damping(self) -> npt.NDArray[np.float64]:
        """Damping gains."""
        return self.pvesd[:, 4]


def encode_command(msg: CommandMessage, *, allow_nonfinite: bool = False) -> bytes:
    """Serialise a V3 command. Non-finite pvesd is refused unless explicitly allowed (a NaN
    reference is never a sensible thing to send to a robot; the server would pass it on, §7.2)."""
    if not allow_nonfinite and not np.isfinite(msg.pvesd).all():
        row, col = np.argwhere(~np.isfinite(msg.pvesd))[0]
        raise NonFiniteValueError(f"command row {row} '{PVESD_COLUMNS[col]}' is not finite")
    header = COMMAND_HEADER.pack(msg.seq, msg.stamp_ns, msg.joints_num, msg.client_session_id)
    return (
        header
        + msg.joint_ids.astype("<i4").tobytes()
        + np.ascontiguousarray(msg.pvesd, dtype="<f8").tobytes()
        + msg.ctrl_mode.astype("<i4").tobytes()
    )


def decode_command_header(buf: Buffer) -> CommandHeader:
    """Header of a command; raises :class:`ShortBufferError` below 24 bytes (§5.5 step 2)."""
    if len(buf) < COMMAND_HEADER_SIZE:
        raise ShortBufferError(
            f"command of {len(buf)} bytes is shorter than its {COMMAND_HEADER_SIZE}-byte header",
            actual=len(buf),
            expected=COMMAND_HEADER_SIZE,
        )
    seq, stamp_ns, joints_num, session = COMMAND_HEADER.unpack_from(buf, 0)
    return CommandHeader(int(seq), int(stamp_ns), int(joints_num), int(session))


def decode_command(
    buf: Buffer,
    *,
    num_joints: int | None = None,
    check_finite: bool = True,
) -> CommandMessage:
    """Parse and validate a V3 command in the order of §5.5: header, exact length, ids in
    ``[0, num_joints)`` (when given), then (extension) finite pvesd when ``check_finite``."""
    data = as_bytes(buf)
    head = decode_command_header(data)
    k = head.joints_num
    expected_size = command_message_size(k)
    if len(data) != expected_size:
        cls = TruncatedMessageError if len(data) < expected_size else OversizedBufferError
        raise cls(
            f"command of {len(data)} bytes, header declares {k} joints = {expected_size} bytes",
            actual=len(data),
            expected=expected_size,
        )
    off = COMMAND_HEADER_SIZE
    ids = np.frombuffer(data, dtype="<i4", count=k, offset=off)
    pvesd = np.frombuffer(data, dtype="<f8", count=k * PVESD_COLS, offset=off + 4 * k).reshape(k, PVESD_COLS)
    modes = np.frombuffer(data, dtype="<i4", count=k, offset=off + 44 * k)
    if num_joints is not None and k and (ids.min() < 0 or ids.max() >= num_joints):
        bad = int(ids[(ids < 0) | (ids >= num_joints)][0])
        raise InvalidJointIdError(f"command joint id {bad} outside [0, {num_joints})")
    if check_finite and not np.isfinite(pvesd).all():
        row, col = np.argwhere(~np.isfinite(pvesd))[0]
        raise NonFiniteValueError(f"command row {row} '{PVESD_COLUMNS[col]}' is not finite")
    msg = CommandMessage(head.seq, head.stamp_ns, head.client_session_id, ids, pvesd, modes)
    for arr in (msg.joint_ids, msg.pvesd, msg.ctrl_mode):
        readonly(arr)
    return msg


def build_command(
    seq: int,
    stamp_ns: int,
    client_session_id: int,
    joint_ids: npt.ArrayLike,
    pvesd: npt.ArrayLike,
    ctrl_mode: int | npt.ArrayLike,
) -> CommandMessage:
    """Convenience constructor: a scalar ``ctrl_mode`` is applied to every row."""
    ids = np.atleast_1d(np.asarray(joint_ids))
    modes = np.full(ids.shape[0], int(ctrl_mode)) if isinstance(ctrl_mode, int | np.integer) else np.asarray(ctrl_mode)
    return CommandMessage(seq, stamp_ns, client_session_id, ids, np.asarray(pvesd, dtype=np.float64), modes)
