"""The state message (spec §4): what the server publishes every cycle.

Layout (little-endian, packed, §3): ``seq:i32 @0, stamp:f64 @4, imus_num:i32 @12, joints_num:i32 @16``,
then ``f64[N][12]`` joints, then ``f64[M][10]`` IMUs; size ``20 + 96·N + 80·M``. Bytes in, a validated
:class:`StateMessage` out, and back; every malformed input raises an :mod:`.errors` type.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Final

import numpy as np
import numpy.typing as npt

from .errors import (
    CountMismatchError,
    InvalidFieldError,
    NonFiniteValueError,
    OversizedBufferError,
    ShortBufferError,
    TruncatedMessageError,
)
from .layout import I32_MAX, I32_MIN, U32_MAX, Buffer, as_bytes, float_matrix, readonly

STATE_HEADER: Final = struct.Struct("<idii")  # seq, stamp, imus_num, joints_num
STATE_HEADER_SIZE: Final = STATE_HEADER.size  # 20
JOINT_STATE_COLS: Final = 12
IMU_STATE_COLS: Final = 10
JOINT_ROW_SIZE: Final = 8 * JOINT_STATE_COLS  # 96
IMU_ROW_SIZE: Final = 8 * IMU_STATE_COLS  # 80
# pyxbot calls a state stale when its estimated age (§4.2: from stamp differences) exceeds this (§7.4), s.
STALE_STATE_AGE_S: Final = 0.1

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


def state_message_size(joints_num: int, imus_num: int = 0) -> int:
    """Bytes of a state message with N joints and M IMUs: ``20 + 96·N + 80·M``."""
    return STATE_HEADER_SIZE + JOINT_ROW_SIZE * joints_num + IMU_ROW_SIZE * imus_num


@dataclass(frozen=True, eq=False)  # eq=False: element-wise numpy equality has no single truth value
class StateMessage:
    """One state-stream message. ``joints`` is (N, 12), ``imus`` is (M, 10), both float64."""

    seq: int
    stamp: float
    joints: npt.NDArray[np.float64]
    imus: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, IMU_STATE_COLS)))

    def __post_init__(self) -> None:
        object.__setattr__(self, "joints", float_matrix(self.joints, JOINT_STATE_COLS, "joints"))
        object.__setattr__(self, "imus", float_matrix(self.imus, IMU_STATE_COLS, "imus"))

    @property
    def joints_num(self) -> int:
        return int(self.joints.shape[0])

    @property
    def imus_num(self) -> int:
        return int(self.imus.shape[0])

    @property
    def seq_u32(self) -> int:
        """The server's unsigned counter (the wire carries it reinterpreted as int32, §4.2)."""
        return self.seq & U32_MAX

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
    if not I32_MIN <= msg.seq <= U32_MAX:
        raise InvalidFieldError(f"seq {msg.seq} fits neither int32 nor uint32")
    seq = msg.seq - 2**32 if msg.seq > I32_MAX else msg.seq
    header = STATE_HEADER.pack(seq, float(msg.stamp), msg.imus_num, msg.joints_num)
    return (
        header
        + np.ascontiguousarray(msg.joints, dtype="<f8").tobytes()
        + np.ascontiguousarray(msg.imus, dtype="<f8").tobytes()
    )


def decode_state_header(buf: Buffer) -> tuple[int, float, int, int]:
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
    buf: Buffer,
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
    data = as_bytes(buf)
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
    return StateMessage(seq=seq, stamp=stamp, joints=readonly(joints), imus=readonly(imus))


def joint_index_map(names: Iterable[str]) -> dict[str, int]:
    """Name → state-row / command-id map (V3b: identical lists, §4.3)."""
    return {name: i for i, name in enumerate(names)}
