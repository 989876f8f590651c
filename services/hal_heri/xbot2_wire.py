"""Pure codec for the XBot2 ZeroMQ API (`zmq_io`), V3 wire format with the V3b service set.

Written from ``shared/docs/xbot2-zmq-protocol.md`` (referred to as "the spec", sections as §n).
No sockets here: bytes in, typed values out, and back. Every malformed input raises a subclass of
:class:`XBot2ProtocolError`, so a caller can catch one type and never crash on bad bytes.

Layouts (all little-endian, packed, row-major, §3):

* state   (§4): ``seq:i32 @0, stamp:f64 @4, imus_num:i32 @12, joints_num:i32 @16``,
  then ``f64[N][12]`` joints, then ``f64[M][10]`` IMUs; size ``20 + 96·N + 80·M``.
* command (§5): ``seq:u32 @0, stamp_ns:u64 @4, joints_num:u32 @12, client_session_id:u64 @16``,
  then ``i32[K]`` joint ids, ``f64[K][5]`` pvesd, ``i32[K]`` ctrl_mode; size ``24 + 48·K``.
* services (§6): one frame of UTF-8 YAML each way; replies are ``success``, ``message``, ``data``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import IntFlag, StrEnum
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import yaml

from zee.errors import ZeeError

# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------


class XBot2ProtocolError(ZeeError):
    """Base of every error raised for malformed or failed XBot2 ZeroMQ traffic."""

    code = "xbot2_protocol"


class LengthMismatchError(XBot2ProtocolError, ValueError):
    """A binary message whose byte length does not match what its header says."""

    def __init__(self, message: str, *, actual: int, expected: int) -> None:
        super().__init__(message)
        self.actual = actual
        self.expected = expected


class ShortBufferError(LengthMismatchError):
    """Shorter than the fixed header, so not even the counts can be read."""


class TruncatedMessageError(LengthMismatchError):
    """Header readable, but the body is shorter than the counts in the header require."""


class OversizedBufferError(LengthMismatchError):
    """Longer than the counts in the header allow (trailing bytes)."""


class CountMismatchError(XBot2ProtocolError, ValueError):
    """A count is negative, or differs from the N/M fixed by ``joint_names``/``imu_names``."""


class InvalidJointIdError(XBot2ProtocolError, ValueError):
    """A command joint id outside ``[0, N)`` (§5.5 step 5: the whole message is rejected)."""


class NonFiniteValueError(XBot2ProtocolError, ValueError):
    """NaN or ±inf where a finite number is required."""


class InvalidFieldError(XBot2ProtocolError, ValueError):
    """A value handed to an encoder has the wrong shape, type or range."""


class ServiceError(XBot2ProtocolError):
    """Base of the service-channel (REQ/REP YAML) errors."""


class ServiceYamlError(ServiceError, ValueError):
    """Not UTF-8, not YAML, or a YAML document that is not a mapping."""


class MissingRequestTypeError(ServiceError, ValueError):
    """Request mapping without a scalar ``type`` (server replies ``missing 'type' field in request``)."""


class RequestFieldError(ServiceError, ValueError):
    """A service-specific request field is missing or not a scalar (§6.1 field validation)."""

    def __init__(self, field_name: str) -> None:
        super().__init__(invalid_field_message(field_name))
        self.field_name = field_name


class UnconvertibleFieldError(RequestFieldError):
    """A scalar field whose text cannot be converted (the real server throws and never replies, §6.1)."""


class ServiceReplyError(ServiceError, ValueError):
    """A reply (or its ``data``) that does not have the structure the spec describes."""


class ServiceFailedError(ServiceError):
    """The server replied ``success: false``; ``message`` carries its reason verbatim."""

    def __init__(self, request_type: str, message: str) -> None:
        super().__init__(f"service '{request_type}' failed: {message}")
        self.request_type = request_type
        self.message = message


class UnknownServiceError(ServiceFailedError):
    """``success: false`` with ``unknown request type: <type>`` (e.g. a V3a-only service on V3b)."""


class XBot2TimeoutError(XBot2ProtocolError, TimeoutError):
    """Nothing arrived in time (raised by the socket client, defined here to keep one hierarchy)."""


class ServiceTimeoutError(XBot2TimeoutError):
    """No reply to a service request within the timeout (also what a malformed request gets, §6.1)."""


class StateTimeoutError(XBot2TimeoutError):
    """No state message within the timeout."""


# --------------------------------------------------------------------------------------------
# Binary layout constants
# --------------------------------------------------------------------------------------------

STATE_HEADER: Final = struct.Struct("<idii")  # seq, stamp, imus_num, joints_num
STATE_HEADER_SIZE: Final = STATE_HEADER.size  # 20
JOINT_STATE_COLS: Final = 12
IMU_STATE_COLS: Final = 10
JOINT_ROW_SIZE: Final = 8 * JOINT_STATE_COLS  # 96
IMU_ROW_SIZE: Final = 8 * IMU_STATE_COLS  # 80

COMMAND_HEADER: Final = struct.Struct("<IQIQ")  # seq, stamp_ns, joints_num, client_session_id
COMMAND_HEADER_SIZE: Final = COMMAND_HEADER.size  # 24
PVESD_COLS: Final = 5
COMMAND_ROW_SIZE: Final = 4 + 8 * PVESD_COLS + 4  # 48: id + pvesd + ctrl_mode

# Column names exactly as the spec's pyxbot property names (§4.4).
JOINT_STATE_COLUMNS: Final[tuple[str, ...]] = (
    "pos_joint",
    "pos_motor",
    "vel_joint",
    "vel_motor",
    "eff",
    "temperature_motor",
    "temperature_driver",
    "pos_ref",
    "vel_ref",
    "eff_ref",
    "stiff",
    "damp",
)
JOINT_COL: Final[dict[str, int]] = {name: i for i, name in enumerate(JOINT_STATE_COLUMNS)}
# Columns 5-6 are never written by the real server (§4.4 QUIRK): NaN there is not an error.
UNDEFINED_JOINT_COLUMNS: Final = (JOINT_COL["temperature_motor"], JOINT_COL["temperature_driver"])
_CHECKED_JOINT_COLUMNS: Final = tuple(i for i in range(JOINT_STATE_COLS) if i not in UNDEFINED_JOINT_COLUMNS)

# AMBIGUOUS (§4.5 gives contents, not names): IMU column names chosen here.
IMU_STATE_COLUMNS: Final[tuple[str, ...]] = (
    "lin_acc_x",
    "lin_acc_y",
    "lin_acc_z",
    "ang_vel_x",
    "ang_vel_y",
    "ang_vel_z",
    "quat_x",
    "quat_y",
    "quat_z",
    "quat_w",
)
# pvesd column names as §5.2 writes them.
PVESD_COLUMNS: Final[tuple[str, ...]] = ("pos_ref", "vel_ref", "eff_ref", "stiffness", "damping")

_U32_MAX: Final = 2**32 - 1
_U64_MAX: Final = 2**64 - 1
_I32_MIN: Final = -(2**31)
_I32_MAX: Final = 2**31 - 1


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


def state_message_size(joints_num: int, imus_num: int = 0) -> int:
    """Bytes of a state message with N joints and M IMUs: ``20 + 96·N + 80·M``."""
    return STATE_HEADER_SIZE + JOINT_ROW_SIZE * joints_num + IMU_ROW_SIZE * imus_num


def command_message_size(joints_num: int) -> int:
    """Bytes of a V3 command message with K rows: ``24 + 48·K``."""
    return COMMAND_HEADER_SIZE + COMMAND_ROW_SIZE * joints_num


def _as_bytes(buf: bytes | bytearray | memoryview) -> bytes:
    # Decoded arrays are read-only views; owning immutable bytes keeps them from changing later.
    return buf if isinstance(buf, bytes) else bytes(buf)


def _float_matrix(value: npt.ArrayLike, cols: int, what: str) -> npt.NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidFieldError(f"{what}: not convertible to float64 ({exc})") from None
    if arr.size == 0 and arr.ndim <= 1:
        arr = arr.reshape(0, cols)
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise InvalidFieldError(f"{what}: expected shape (n, {cols}), got {arr.shape}")
    return arr


def _int_vector(value: npt.ArrayLike, what: str, lo: int, hi: int) -> npt.NDArray[np.int64]:
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise InvalidFieldError(f"{what}: not an integer array ({exc})") from None
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.ndim == 2 and arr.shape[1] == 1:  # pyxbot passes ctrl_mode as (K, 1)
        arr = arr[:, 0]
    if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_):
        raise InvalidFieldError(f"{what}: expected a 1-D integer array, got {arr.dtype}{arr.shape}")
    arr = arr.astype(np.int64)
    if arr.min() < lo or arr.max() > hi:
        raise InvalidFieldError(f"{what}: values must lie in [{lo}, {hi}]")
    return arr


def _readonly(arr: npt.NDArray[Any]) -> npt.NDArray[Any]:
    arr.flags.writeable = False
    return arr


# --------------------------------------------------------------------------------------------
# State message (§4)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)  # eq=False: element-wise numpy equality has no single truth value
class StateMessage:
    """One state-stream message. ``joints`` is (N, 12), ``imus`` is (M, 10), both float64."""

    seq: int
    stamp: float
    joints: npt.NDArray[np.float64]
    imus: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, IMU_STATE_COLS)))

    def __post_init__(self) -> None:
        object.__setattr__(self, "joints", _float_matrix(self.joints, JOINT_STATE_COLS, "joints"))
        object.__setattr__(self, "imus", _float_matrix(self.imus, IMU_STATE_COLS, "imus"))

    @property
    def joints_num(self) -> int:
        return int(self.joints.shape[0])

    @property
    def imus_num(self) -> int:
        return int(self.imus.shape[0])

    @property
    def seq_u32(self) -> int:
        """The server's unsigned counter (the wire carries it reinterpreted as int32, §4.2)."""
        return self.seq & _U32_MAX

    def column(self, name: str) -> npt.NDArray[np.float64]:
        """Joint column by its spec name, e.g. ``column("pos_ref")``."""
        return self.joints[:, JOINT_COL[name]]

    @property
    def pos_joint(self) -> npt.NDArray[np.float64]:
        """Link-side position."""
        return self.joints[:, 0]

    @property
    def pos_motor(self) -> npt.NDArray[np.float64]:
        """Motor-side position."""
        return self.joints[:, 1]

    @property
    def vel_joint(self) -> npt.NDArray[np.float64]:
        """Link-side velocity."""
        return self.joints[:, 2]

    @property
    def vel_motor(self) -> npt.NDArray[np.float64]:
        """Motor-side velocity."""
        return self.joints[:, 3]

    @property
    def eff(self) -> npt.NDArray[np.float64]:
        """Measured effort."""
        return self.joints[:, 4]

    @property
    def temperature_motor(self) -> npt.NDArray[np.float64]:
        """Undefined on the real server."""
        return self.joints[:, 5]

    @property
    def temperature_driver(self) -> npt.NDArray[np.float64]:
        """Undefined on the real server."""
        return self.joints[:, 6]

    @property
    def pos_ref(self) -> npt.NDArray[np.float64]:
        """Position reference feedback."""
        return self.joints[:, 7]

    @property
    def vel_ref(self) -> npt.NDArray[np.float64]:
        """Velocity reference feedback."""
        return self.joints[:, 8]

    @property
    def eff_ref(self) -> npt.NDArray[np.float64]:
        """Effort reference feedback."""
        return self.joints[:, 9]

    @property
    def stiff(self) -> npt.NDArray[np.float64]:
        """Stiffness reported by the robot."""
        return self.joints[:, 10]

    @property
    def damp(self) -> npt.NDArray[np.float64]:
        """Damping reported by the robot."""
        return self.joints[:, 11]

    def pve(self) -> npt.NDArray[np.float64]:
        """(N, 3) position, **motor-side** velocity, effort, as pyxbot's ``pve()`` (§4.4)."""
        return self.joints[:, [0, 3, 4]]

    def pvesd_refs(self) -> npt.NDArray[np.float64]:
        """(N, 5) reference/gain feedback, columns 7..11."""
        return self.joints[:, 7:12]

    @property
    def lin_acc(self) -> npt.NDArray[np.float64]:
        """(M, 3) linear acceleration."""
        return self.imus[:, 0:3]

    @property
    def ang_vel(self) -> npt.NDArray[np.float64]:
        """(M, 3) angular velocity."""
        return self.imus[:, 3:6]

    @property
    def quat_xyzw(self) -> npt.NDArray[np.float64]:
        """(M, 4) orientation x, y, z, w."""
        return self.imus[:, 6:10]


def encode_state(msg: StateMessage) -> bytes:
    """Serialise a state message. ``seq`` may be the server's uint32 counter; it is sent as int32."""
    if not _I32_MIN <= msg.seq <= _U32_MAX:
        raise InvalidFieldError(f"seq {msg.seq} fits neither int32 nor uint32")
    seq = msg.seq - 2**32 if msg.seq > _I32_MAX else msg.seq
    header = STATE_HEADER.pack(seq, float(msg.stamp), msg.imus_num, msg.joints_num)
    return (
        header
        + np.ascontiguousarray(msg.joints, dtype="<f8").tobytes()
        + np.ascontiguousarray(msg.imus, dtype="<f8").tobytes()
    )


def decode_state_header(buf: bytes | bytearray | memoryview) -> tuple[int, float, int, int]:
    """``(seq, stamp, imus_num, joints_num)`` of a state message; only the header is checked."""
    if len(buf) < STATE_HEADER_SIZE:
        raise ShortBufferError(
            f"state message of {len(buf)} bytes is shorter than its {STATE_HEADER_SIZE}-byte header",
            actual=len(buf),
            expected=STATE_HEADER_SIZE,
        )
    seq, stamp, imus_num, joints_num = STATE_HEADER.unpack_from(buf, 0)
    return int(seq), float(stamp), int(imus_num), int(joints_num)


def decode_state(
    buf: bytes | bytearray | memoryview,
    *,
    expected_joints: int | None = None,
    expected_imus: int | None = None,
    check_finite: bool = True,
) -> StateMessage:
    """Parse and validate one state message.

    ``expected_joints``/``expected_imus`` are the N/M a client fixed at start (§4.2: messages that
    disagree are rejected). With ``check_finite`` every field except the never-written temperature
    columns must be finite.
    """
    data = _as_bytes(buf)
    seq, stamp, imus_num, joints_num = decode_state_header(data)
    if joints_num < 0 or imus_num < 0:
        raise CountMismatchError(f"negative counts in state header: joints {joints_num}, imus {imus_num}")
    expected_size = state_message_size(joints_num, imus_num)
    if len(data) < expected_size:
        raise TruncatedMessageError(
            f"state message of {len(data)} bytes, header declares {joints_num} joints and "
            f"{imus_num} IMUs = {expected_size} bytes",
            actual=len(data),
            expected=expected_size,
        )
    if len(data) > expected_size:
        raise OversizedBufferError(
            f"state message of {len(data)} bytes, header declares {joints_num} joints and "
            f"{imus_num} IMUs = {expected_size} bytes",
            actual=len(data),
            expected=expected_size,
        )
    if expected_joints is not None and joints_num != expected_joints:
        raise CountMismatchError(f"state has {joints_num} joints, expected {expected_joints}")
    if expected_imus is not None and imus_num != expected_imus:
        raise CountMismatchError(f"state has {imus_num} IMUs, expected {expected_imus}")
    joints = np.frombuffer(data, dtype="<f8", count=joints_num * JOINT_STATE_COLS, offset=STATE_HEADER_SIZE)
    imus = np.frombuffer(
        data,
        dtype="<f8",
        count=imus_num * IMU_STATE_COLS,
        offset=STATE_HEADER_SIZE + JOINT_ROW_SIZE * joints_num,
    )
    joints = joints.reshape(joints_num, JOINT_STATE_COLS)
    imus = imus.reshape(imus_num, IMU_STATE_COLS)
    if check_finite:
        if not math.isfinite(stamp):
            raise NonFiniteValueError(f"state stamp is {stamp}")
        bad = ~np.isfinite(joints[:, _CHECKED_JOINT_COLUMNS])
        if bad.any():
            row, col = np.argwhere(bad)[0]
            name = JOINT_STATE_COLUMNS[_CHECKED_JOINT_COLUMNS[col]]
            raise NonFiniteValueError(f"state joint row {row} column '{name}' is not finite")
        if not np.isfinite(imus).all():
            row, col = np.argwhere(~np.isfinite(imus))[0]
            raise NonFiniteValueError(f"state IMU row {row} column '{IMU_STATE_COLUMNS[col]}' is not finite")
    return StateMessage(seq=seq, stamp=stamp, joints=_readonly(joints), imus=_readonly(imus))


# --------------------------------------------------------------------------------------------
# Command message (§5)
# --------------------------------------------------------------------------------------------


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
            ("seq", self.seq, _U32_MAX),
            ("stamp_ns", self.stamp_ns, _U64_MAX),
            ("client_session_id", self.client_session_id, _U64_MAX),
        ):
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value <= hi:
                raise InvalidFieldError(f"{name} must be an integer in [0, {hi}], got {value!r}")
        ids = _int_vector(self.joint_ids, "joint_ids", _I32_MIN, _I32_MAX).astype(np.int32)
        modes = _int_vector(self.ctrl_mode, "ctrl_mode", _I32_MIN, _I32_MAX).astype(np.int32)
        pvesd = _float_matrix(self.pvesd, PVESD_COLS, "pvesd")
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


def decode_command_header(buf: bytes | bytearray | memoryview) -> CommandHeader:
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
    buf: bytes | bytearray | memoryview,
    *,
    num_joints: int | None = None,
    check_finite: bool = True,
) -> CommandMessage:
    """Parse and validate a V3 command in the order of §5.5: header, exact length, ids in
    ``[0, num_joints)`` (when given), then (extension) finite pvesd when ``check_finite``."""
    data = _as_bytes(buf)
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
        _readonly(arr)
    return msg


# --------------------------------------------------------------------------------------------
# Services (§6)
# --------------------------------------------------------------------------------------------


class ServiceType(StrEnum):
    """Request ``type`` values. V3b is the target; V3a extras and the client-only ``status`` too."""

    URDF = "urdf"
    SRDF = "srdf"
    JOINT_NAMES = "joint_names"
    IMU_NAMES = "imu_names"
    SET_FILTER_FREQUENCY_HZ = "set_filter_frequency_hz"
    HEALTH = "health"
    PLUGIN_COMMAND = "plugin_command"
    SAFETY_RESTORE = "safety_restore"
    # V3a only (§6.3)
    PLUGIN_STATUS = "plugin_status"
    SAFETY_STATUS = "safety_status"
    STATE_STATS = "state_stats"
    CMD_STATS = "cmd_stats"
    # Called by one pyxbot version, answered by no stored server (§6.4)
    STATUS = "status"


# Default endpoints of zmq_io (§2.2), shared by the client, the HAL service and the emulator.
DEFAULT_TCP_PORTS: Final = {"state": 5559, "cmd": 5558, "service": 5557}
DEFAULT_IPC_PATHS: Final = {
    "state": "/tmp/xbot2_zmq_pub.ipc",
    "cmd": "/tmp/xbot2_zmq_cmd.ipc",
    "service": "/tmp/xbot2_zmq_rep.ipc",
}

V3B_SERVICES: Final = frozenset(
    {
        ServiceType.URDF,
        ServiceType.SRDF,
        ServiceType.JOINT_NAMES,
        ServiceType.IMU_NAMES,
        ServiceType.SET_FILTER_FREQUENCY_HZ,
        ServiceType.HEALTH,
        ServiceType.PLUGIN_COMMAND,
        ServiceType.SAFETY_RESTORE,
    }
)
V3A_SERVICES: Final = V3B_SERVICES | {
    ServiceType.PLUGIN_STATUS,
    ServiceType.SAFETY_STATUS,
    ServiceType.STATE_STATS,
    ServiceType.CMD_STATS,
}
PLUGIN_COMMANDS_V3A: Final = ("start", "stop", "abort")

MSG_MISSING_TYPE: Final = "missing 'type' field in request"
MSG_PLUGIN_COMMAND_REFUSED: Final = "plugin_command is not permitted from the ZMQ client"
MSG_SAFETY_RESTORE_REFUSED: Final = "safety_restore is not permitted from the ZMQ client"
MSG_SAFETY_RESTORE_FAILED_V3A: Final = "failed to restore XBot joint safety"
_UNKNOWN_PREFIX: Final = "unknown request type: "


def unknown_type_message(request_type: str) -> str:
    return f"{_UNKNOWN_PREFIX}{request_type}"


def invalid_field_message(field_name: str) -> str:
    return f"missing or invalid '{field_name}' field"


def _yaml_load(raw: bytes | str, what: str) -> Any:
    try:
        text = raw.decode("utf-8") if isinstance(raw, bytes | bytearray | memoryview) else raw
        return yaml.safe_load(text)
    except UnicodeDecodeError as exc:
        raise ServiceYamlError(f"{what} is not UTF-8: {exc}") from None
    except yaml.YAMLError as exc:
        raise ServiceYamlError(f"{what} is not valid YAML: {exc}") from None
    except RecursionError:  # PyYAML recurses per nesting level: "[[[[…" must not escape
        raise ServiceYamlError(f"{what} is nested too deeply") from None


def _is_scalar(value: Any) -> bool:
    # yaml-cpp's IsScalar: a null node is not a scalar, neither are maps or sequences.
    return value is not None and not isinstance(value, Mapping | list | tuple | set)


def _scalar_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


_BOOL_WORDS: Final = {
    **dict.fromkeys(("true", "yes", "on", "y"), True),
    **dict.fromkeys(("false", "no", "off", "n"), False),
}


@dataclass(frozen=True)
class ServiceRequest:
    """A parsed request: its ``type`` and every other key of the mapping."""

    type: str
    fields: Mapping[str, Any] = field(default_factory=dict)

    def str_field(self, name: str) -> str:
        """Mandatory scalar read as a string (yaml-cpp ``as<std::string>`` accepts any scalar)."""
        value = self.fields.get(name)
        if not _is_scalar(value):
            raise RequestFieldError(name)
        return _scalar_text(value)

    def bool_field(self, name: str) -> bool:
        """Mandatory boolean scalar; scalars that are not booleans cannot be converted."""
        value = self.fields.get(name)
        if not _is_scalar(value):
            raise RequestFieldError(name)
        if isinstance(value, bool):
            return value
        # yaml-cpp also converts quoted boolean words; PyYAML leaves those as strings.
        if isinstance(value, str) and value.strip().lower() in _BOOL_WORDS:
            return _BOOL_WORDS[value.strip().lower()]
        raise UnconvertibleFieldError(name)

    def float_field(self, name: str) -> float:
        """Mandatory number scalar (a numeric string converts too, like yaml-cpp ``as<double>``)."""
        value = self.fields.get(name)
        if not _is_scalar(value):
            raise RequestFieldError(name)
        if isinstance(value, bool):
            raise UnconvertibleFieldError(name)
        if isinstance(value, int | float):
            return float(value)
        try:
            return float(str(value))
        except ValueError:
            raise UnconvertibleFieldError(name) from None


def encode_request(request_type: str, **fields: Any) -> bytes:
    """YAML request as pyxbot writes it: block style, keys sorted (§6.1)."""
    if not isinstance(request_type, str) or not request_type:
        raise InvalidFieldError("request type must be a non-empty string")
    if "type" in fields:
        raise InvalidFieldError("'type' is given by request_type, not as a field")
    doc = {"type": str(request_type), **fields}
    try:
        return yaml.safe_dump(doc, sort_keys=True, default_flow_style=False).encode("utf-8")
    except yaml.YAMLError as exc:
        raise InvalidFieldError(f"request fields not representable in YAML: {exc}") from None


def decode_request(raw: bytes | str) -> ServiceRequest:
    """Server side of §6.1. An empty/null document is a request without ``type``; a document that
    is not YAML or is a scalar/sequence raises :class:`ServiceYamlError` (the case the real server
    never answers)."""
    doc = _yaml_load(raw, "request")
    if doc is None:
        raise MissingRequestTypeError(MSG_MISSING_TYPE)
    if not isinstance(doc, Mapping):
        raise ServiceYamlError(f"request document is a {type(doc).__name__}, not a mapping")
    request_type = doc.get("type")
    if not _is_scalar(request_type):
        raise MissingRequestTypeError(MSG_MISSING_TYPE)
    fields = {str(k): v for k, v in doc.items() if k != "type"}
    return ServiceRequest(type=_scalar_text(request_type), fields=fields)


class _NoData:
    """Marker for replies without a ``data`` key (distinct from ``data: null``)."""

    def __repr__(self) -> str:
        return "NO_DATA"


NO_DATA: Final = _NoData()


@dataclass(frozen=True)
class ServiceReply:
    success: bool
    message: str = ""
    data: Any = None
    has_data: bool = False


def encode_reply(success: bool, message: str = "", data: Any = NO_DATA) -> bytes:
    """YAML reply with keys in the server's order ``success``, ``message``, ``data`` (§6.1)."""
    doc: dict[str, Any] = {"success": bool(success), "message": str(message)}
    if data is not NO_DATA:
        doc["data"] = data
    try:
        return yaml.safe_dump(doc, sort_keys=False, default_flow_style=False, allow_unicode=True).encode()
    except yaml.YAMLError as exc:
        raise InvalidFieldError(f"reply data not representable in YAML: {exc}") from None


def decode_reply(raw: bytes | str) -> ServiceReply:
    """Parse a reply mapping. ``success`` must be a boolean; a missing ``message`` is tolerated."""
    doc = _yaml_load(raw, "reply")
    if not isinstance(doc, Mapping):
        raise ServiceReplyError(f"reply is a {type(doc).__name__}, not a mapping")
    success = doc.get("success")
    if not isinstance(success, bool):
        raise ServiceReplyError(f"reply 'success' is {success!r}, not a boolean")
    message = doc.get("message", "")
    message = "" if message is None else _scalar_text(message)
    return ServiceReply(success=success, message=message, data=doc.get("data"), has_data="data" in doc)


def reply_data(reply: ServiceReply, request_type: str) -> Any:
    """The ``data`` of a successful reply (None when absent); ``success: false`` raises."""
    if not reply.success:
        if reply.message.startswith(_UNKNOWN_PREFIX):
            raise UnknownServiceError(request_type, reply.message)
        raise ServiceFailedError(request_type, reply.message)
    return reply.data if reply.has_data else None


def parse_name_list(data: Any, what: str = "names") -> tuple[str, ...]:
    """``joint_names``/``imu_names`` data: a list of unique strings (``[]`` allowed)."""
    if data is None:
        data = []
    if not isinstance(data, list) or not all(isinstance(n, str) and n for n in data):
        raise ServiceReplyError(f"{what}: expected a list of non-empty strings, got {data!r:.200}")
    if len(set(data)) != len(data):
        raise ServiceReplyError(f"{what}: duplicate names in {data!r:.200}")
    return tuple(data)


def parse_text(data: Any, what: str = "text") -> str:
    """``urdf``/``srdf`` data: a string."""
    if not isinstance(data, str):
        raise ServiceReplyError(f"{what}: expected a string, got {type(data).__name__}")
    return data


@dataclass(frozen=True)
class HealthData:
    """``health`` reply data (§6.2 V3b fields; the V3a extras of §6.3 are None when absent)."""

    zmq_io_state_ok: bool
    zmq_io_state: str
    safety_enabled: bool
    filter_enabled: bool
    filter_cutoff_hz: float
    safety_triggered: bool
    state_last_publish_age_s: float
    state_last_seq: int | None = None
    state_publish_count: int | None = None
    cmd_last_seq: int | None = None
    cmd_last_session_id: int | None = None
    cmd_last_recv_age_s: float | None = None
    cmd_timeout_active: bool | None = None

    def is_healthy(self, max_state_age_s: float = 0.1) -> bool:
        """The predicate recommended in §6.2 (a missing reply must be counted as unhealthy too)."""
        return (
            self.zmq_io_state_ok
            and self.zmq_io_state == "Running"
            and not self.safety_triggered
            and 0.0 <= self.state_last_publish_age_s <= max_state_age_s
        )


_HEALTH_REQUIRED: Final[dict[str, type | tuple[type, ...]]] = {
    "zmq_io_state_ok": bool,
    "zmq_io_state": str,
    "safety_enabled": bool,
    "filter_enabled": bool,
    "filter_cutoff_hz": (int, float),
    "safety_triggered": bool,
    "state_last_publish_age_s": (int, float),
}
_HEALTH_OPTIONAL: Final[dict[str, type | tuple[type, ...]]] = {
    "state_last_seq": int,
    "state_publish_count": int,
    "cmd_last_seq": int,
    "cmd_last_session_id": int,
    "cmd_last_recv_age_s": (int, float),
    "cmd_timeout_active": bool,
}


def _typed(data: Mapping[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    value = data[key]
    # bool is an int subclass in Python; a YAML 'true' must not pass as a number.
    if isinstance(value, bool) and kind is not bool:
        raise ServiceReplyError(f"health '{key}' is a boolean, expected {kind}")
    if not isinstance(value, kind):
        raise ServiceReplyError(f"health '{key}' is {value!r}, expected {kind}")
    return float(value) if kind == (int, float) and isinstance(value, int | float) else value


def parse_health(data: Any) -> HealthData:
    """Validate a ``health`` (or ``status``) data mapping; unknown extra keys are ignored."""
    if not isinstance(data, Mapping):
        raise ServiceReplyError(f"health data is {type(data).__name__}, not a mapping")
    missing = [k for k in _HEALTH_REQUIRED if k not in data]
    if missing:
        raise ServiceReplyError(f"health data lacks {missing}")
    values: dict[str, Any] = {k: _typed(data, k, kind) for k, kind in _HEALTH_REQUIRED.items()}
    for key, kind in _HEALTH_OPTIONAL.items():
        if key in data and data[key] is not None:
            values[key] = _typed(data, key, kind)
    return HealthData(**values)


def joint_index_map(names: Iterable[str]) -> dict[str, int]:
    """Name → state-row / command-id map (V3b: identical lists, §4.3)."""
    return {name: i for i, name in enumerate(names)}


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
