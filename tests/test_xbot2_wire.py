"""Byte-level tests of the XBot2 ZeroMQ codec against the layouts of xbot2-zmq-protocol.md.

Expected bytes are built with ``struct`` straight from the spec tables, never with the codec
itself, so an encoder and decoder that agree on a wrong layout still fail here.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from services.hal_heri import xbot2 as w

pytestmark = pytest.mark.timeout(60)

N_HERI = 19


def _joint_matrix(n: int) -> np.ndarray:
    # Distinct value per cell, so a swapped row or column shows up.
    return np.arange(n * 12, dtype=np.float64).reshape(n, 12) + 0.25


def _imu_matrix(m: int) -> np.ndarray:
    return -np.arange(m * 10, dtype=np.float64).reshape(m, 10) - 0.5


def _spec_state_bytes(seq: int, stamp: float, joints: np.ndarray, imus: np.ndarray) -> bytes:
    """State message per §4.1, written field by field."""
    out = struct.pack("<i", seq) + struct.pack("<d", stamp)
    out += struct.pack("<i", imus.shape[0]) + struct.pack("<i", joints.shape[0])
    for row in joints:
        out += struct.pack("<12d", *row)
    for row in imus:
        out += struct.pack("<10d", *row)
    return out


def _spec_command_bytes(
    seq: int, stamp_ns: int, session: int, ids: list[int], pvesd: list[list[float]], modes: list[int]
) -> bytes:
    """Command message per §5.1, written field by field."""
    k = len(ids)
    out = struct.pack("<I", seq) + struct.pack("<Q", stamp_ns) + struct.pack("<I", k) + struct.pack("<Q", session)
    out += struct.pack(f"<{k}i", *ids)
    for row in pvesd:
        out += struct.pack("<5d", *row)
    out += struct.pack(f"<{k}i", *modes)
    return out


# ------------------------------------------------------------------------------------ sizes


def test_sizes_match_spec_examples() -> None:
    assert w.STATE_HEADER_SIZE == 20
    assert w.COMMAND_HEADER_SIZE == 24
    assert w.state_message_size(N_HERI, 0) == 1844
    assert w.state_message_size(N_HERI, 2) == 1844 + 160
    assert w.command_message_size(4) == 216
    assert w.command_message_size(0) == 24


def test_column_names_follow_spec() -> None:
    assert w.JOINT_STATE_COLUMNS == (
        "pos_joint", "pos_motor", "vel_joint", "vel_motor", "eff", "temperature_motor",
        "temperature_driver", "pos_ref", "vel_ref", "eff_ref", "stiff", "damp",
    )  # fmt: skip
    assert w.PVESD_COLUMNS == ("pos_ref", "vel_ref", "eff_ref", "stiffness", "damping")
    assert len(w.IMU_STATE_COLUMNS) == 10
    assert w.IMU_STATE_COLUMNS[6:] == ("quat_x", "quat_y", "quat_z", "quat_w")


# ------------------------------------------------------------------------------------ state


def test_state_encoding_offsets() -> None:
    joints = _joint_matrix(N_HERI)
    data = w.encode_state(w.StateMessage(seq=7, stamp=1234.5, joints=joints))
    assert len(data) == 1844
    assert data == _spec_state_bytes(7, 1234.5, joints, np.zeros((0, 10)))
    assert struct.unpack_from("<i", data, 0) == (7,)
    assert struct.unpack_from("<d", data, 4) == (1234.5,)
    assert struct.unpack_from("<i", data, 12) == (0,)  # imus_num
    assert struct.unpack_from("<i", data, 16) == (N_HERI,)  # joints_num
    for i, c in [(0, 0), (0, 11), (5, 7), (18, 0), (18, 11)]:
        assert struct.unpack_from("<d", data, 20 + 8 * (12 * i + c)) == (joints[i, c],)


def test_state_with_imus_offsets_and_decode_of_spec_bytes() -> None:
    joints, imus = _joint_matrix(3), _imu_matrix(2)
    raw = _spec_state_bytes(-5, 99.0, joints, imus)
    assert len(raw) == 20 + 96 * 3 + 80 * 2
    msg = w.decode_state(raw, expected_joints=3, expected_imus=2)
    assert (msg.seq, msg.stamp, msg.joints_num, msg.imus_num) == (-5, 99.0, 3, 2)
    np.testing.assert_array_equal(msg.joints, joints)
    np.testing.assert_array_equal(msg.imus, imus)
    k, c = 1, 9
    assert struct.unpack_from("<d", raw, 20 + 96 * 3 + 8 * (10 * k + c)) == (msg.imus[k, c],)
    np.testing.assert_array_equal(msg.quat_xyzw, imus[:, 6:10])
    np.testing.assert_array_equal(msg.lin_acc, imus[:, 0:3])
    np.testing.assert_array_equal(msg.ang_vel, imus[:, 3:6])
    assert w.encode_state(msg) == raw


def test_state_column_properties_map_to_spec_columns() -> None:
    joints = _joint_matrix(N_HERI)
    msg = w.decode_state(w.encode_state(w.StateMessage(0, 0.0, joints)))
    for col, name in enumerate(w.JOINT_STATE_COLUMNS):
        np.testing.assert_array_equal(getattr(msg, name), joints[:, col])
        np.testing.assert_array_equal(msg.column(name), joints[:, col])
    np.testing.assert_array_equal(msg.pve(), joints[:, [0, 3, 4]])  # motor-side velocity (§4.4)
    np.testing.assert_array_equal(msg.pvesd_refs(), joints[:, 7:12])
    assert not msg.joints.flags.writeable  # decoded views must not be mutated behind our back


def test_state_seq_is_uint32_counter_sent_as_int32() -> None:
    data = w.encode_state(w.StateMessage(2**32 - 1, 0.0, _joint_matrix(1)))
    assert struct.unpack_from("<i", data, 0) == (-1,)
    msg = w.decode_state(data)
    assert msg.seq == -1 and msg.seq_u32 == 2**32 - 1
    with pytest.raises(w.InvalidFieldError):
        w.encode_state(w.StateMessage(2**32, 0.0, _joint_matrix(1)))


def test_state_undefined_temperature_columns_may_be_nan() -> None:
    joints = _joint_matrix(2)
    joints[:, 5:7] = np.nan
    msg = w.decode_state(w.encode_state(w.StateMessage(1, 1.0, joints)))
    assert np.isnan(msg.temperature_motor).all() and np.isnan(msg.temperature_driver).all()


@pytest.mark.parametrize(
    ("mutate", "error"),
    [
        (lambda b: b[:19], w.ShortBufferError),
        (lambda b: b"", w.ShortBufferError),
        (lambda b: b[:-1], w.TruncatedMessageError),
        (lambda b: b[:20], w.TruncatedMessageError),
        (lambda b: b + b"\x00", w.OversizedBufferError),
        (lambda b: b + bytes(96), w.OversizedBufferError),  # one row more than joints_num says
        (lambda b: b[:16] + struct.pack("<i", N_HERI + 1) + b[20:], w.TruncatedMessageError),
        (lambda b: b[:12] + struct.pack("<i", 1) + b[16:], w.TruncatedMessageError),
        (lambda b: b[:16] + struct.pack("<i", N_HERI - 1) + b[20:], w.OversizedBufferError),
        (lambda b: b[:16] + struct.pack("<i", -1) + b[20:], w.CountMismatchError),
        (lambda b: b[:12] + struct.pack("<i", -3) + b[16:], w.CountMismatchError),
    ],
    ids=["19B", "empty", "minus1", "header-only", "plus1", "extra-row", "N+1", "M=1", "N-1", "N<0", "M<0"],
)
def test_state_malformed_lengths_and_counts(mutate: Callable[[bytes], bytes], error: type[Exception]) -> None:
    good = w.encode_state(w.StateMessage(3, 1.0, _joint_matrix(N_HERI)))
    with pytest.raises(error) as info:
        w.decode_state(mutate(good))
    assert isinstance(info.value, w.XBot2ProtocolError)
    assert isinstance(info.value, ValueError)


def test_state_counts_must_match_the_session() -> None:
    good = w.encode_state(w.StateMessage(3, 1.0, _joint_matrix(N_HERI), _imu_matrix(1)))
    w.decode_state(good, expected_joints=N_HERI, expected_imus=1)
    with pytest.raises(w.CountMismatchError):
        w.decode_state(good, expected_joints=N_HERI - 1)
    with pytest.raises(w.CountMismatchError):
        w.decode_state(good, expected_imus=0)


@pytest.mark.parametrize(("row", "col"), [(0, 0), (18, 4), (3, 7), (7, 11)])
def test_state_nan_is_rejected_outside_temperature_columns(row: int, col: int) -> None:
    joints = _joint_matrix(N_HERI)
    joints[row, col] = math.nan
    data = w.encode_state(w.StateMessage(0, 0.0, joints))
    with pytest.raises(w.NonFiniteValueError, match=w.JOINT_STATE_COLUMNS[col]):
        w.decode_state(data)
    assert np.isnan(w.decode_state(data, check_finite=False).joints[row, col])


def test_state_nan_stamp_and_imu_rejected() -> None:
    with pytest.raises(w.NonFiniteValueError):
        w.decode_state(w.encode_state(w.StateMessage(0, math.inf, _joint_matrix(1))))
    imus = _imu_matrix(1)
    imus[0, 9] = math.nan
    with pytest.raises(w.NonFiniteValueError, match="quat_w"):
        w.decode_state(w.encode_state(w.StateMessage(0, 0.0, _joint_matrix(1), imus)))


def test_state_constructor_rejects_bad_shapes() -> None:
    with pytest.raises(w.InvalidFieldError):
        w.StateMessage(0, 0.0, np.zeros((19, 11)))
    with pytest.raises(w.InvalidFieldError):
        w.StateMessage(0, 0.0, np.zeros((19, 12)), np.zeros((1, 9)))


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(0, 40),
    m=st.integers(0, 4),
    seq=st.integers(-(2**31), 2**31 - 1),
    stamp=st.floats(allow_nan=False, allow_infinity=False),
)
def test_state_round_trip_property(n: int, m: int, seq: int, stamp: float) -> None:
    joints, imus = _joint_matrix(n), _imu_matrix(m)
    data = w.encode_state(w.StateMessage(seq, stamp, joints, imus))
    assert len(data) == w.state_message_size(n, m)
    assert data == _spec_state_bytes(seq, stamp, joints, imus)
    back = w.decode_state(data, expected_joints=n, expected_imus=m)
    assert (back.seq, back.stamp) == (seq, stamp)
    np.testing.assert_array_equal(back.joints, joints)
    np.testing.assert_array_equal(back.imus, imus)


# ------------------------------------------------------------------------------------ command

MOTOR_IDS = [15, 16, 17, 18]
MOTOR_PVESD = [[0.1 * (i + 1), 0.01 * i, 0.5, 1.9815, 0.003] for i in range(4)]


def _motor_command(**overrides: object) -> w.CommandMessage:
    fields: dict[str, object] = dict(
        seq=41,
        stamp_ns=123_456_789_012,
        client_session_id=0xDEADBEEFCAFEF00D,
        joint_ids=MOTOR_IDS,
        pvesd=MOTOR_PVESD,
        ctrl_mode=[1, 25, 63, 1],
    )
    fields.update(overrides)
    return w.CommandMessage(**fields)  # type: ignore[arg-type]


def test_command_four_motors_offsets() -> None:
    data = w.encode_command(_motor_command())
    assert len(data) == 216
    assert data == _spec_command_bytes(41, 123_456_789_012, 0xDEADBEEFCAFEF00D, MOTOR_IDS, MOTOR_PVESD, [1, 25, 63, 1])
    assert struct.unpack_from("<I", data, 0) == (41,)
    assert struct.unpack_from("<Q", data, 4) == (123_456_789_012,)
    assert struct.unpack_from("<I", data, 12) == (4,)
    assert struct.unpack_from("<Q", data, 16) == (0xDEADBEEFCAFEF00D,)
    assert struct.unpack_from("<4i", data, 24) == tuple(MOTOR_IDS)
    assert struct.unpack_from("<5d", data, 24 + 16 + 40 * 2) == tuple(MOTOR_PVESD[2])
    assert struct.unpack_from("<4i", data, 24 + 44 * 4) == (1, 25, 63, 1)


def test_command_decode_of_spec_bytes_and_round_trip() -> None:
    raw = _spec_command_bytes(7, 99, 5, [18, 0, 18], [[1, 2, 3, 4, 5], [6, 7, 8, 9, 10], [-1, 0, 0, 0, 0]], [1, 2, 100])
    msg = w.decode_command(raw, num_joints=N_HERI)
    assert (msg.seq, msg.stamp_ns, msg.client_session_id, msg.joints_num) == (7, 99, 5, 3)
    assert msg.joint_ids.tolist() == [18, 0, 18]  # duplicates and any order are legal (§5.5)
    assert msg.ctrl_mode.tolist() == [1, 2, 100]  # values outside 0-63 pass through unchecked
    np.testing.assert_array_equal(msg.pos_ref, [1, 6, -1])
    np.testing.assert_array_equal(msg.damping, [5, 10, 0])
    assert msg.header == w.CommandHeader(7, 99, 3, 5)
    assert w.encode_command(msg) == raw


def test_command_keepalive_is_header_only() -> None:
    msg = w.build_command(3, 4, 5, [], np.zeros((0, 5)), 1)
    data = w.encode_command(msg)
    assert data == struct.pack("<IQIQ", 3, 4, 0, 5)
    assert w.decode_command(data, num_joints=N_HERI).joints_num == 0


@pytest.mark.parametrize(
    ("mutate", "error"),
    [
        (lambda b: b[:23], w.ShortBufferError),
        (lambda b: b[:10], w.ShortBufferError),
        (lambda b: b[:-1], w.TruncatedMessageError),
        (lambda b: b[:24], w.TruncatedMessageError),
        (lambda b: b + b"\x00", w.OversizedBufferError),
        (lambda b: b[:12] + struct.pack("<I", 3) + b[16:], w.OversizedBufferError),
        (lambda b: b[:12] + struct.pack("<I", 2**32 - 1) + b[16:], w.TruncatedMessageError),
        # a V2 message (16-byte header) is rejected by length, as a V3 server does (§5.7)
        (lambda b: struct.pack("<IdI", 0, 0.0, 4) + b[24:], w.TruncatedMessageError),
    ],
    ids=["23B", "10B", "minus1", "header-only", "plus1", "K-1", "K-huge", "v2"],
)
def test_command_malformed_lengths(mutate: Callable[[bytes], bytes], error: type[Exception]) -> None:
    good = w.encode_command(_motor_command())
    with pytest.raises(error) as info:
        w.decode_command(mutate(good), num_joints=N_HERI)
    assert isinstance(info.value, w.LengthMismatchError)
    assert isinstance(info.value, w.XBot2ProtocolError)


@pytest.mark.parametrize("bad_id", [19, -1, 2**31 - 1])
def test_command_bad_joint_id(bad_id: int) -> None:
    data = w.encode_command(_motor_command(joint_ids=[15, bad_id, 17, 18]))
    with pytest.raises(w.InvalidJointIdError, match=str(bad_id)):
        w.decode_command(data, num_joints=N_HERI)
    assert w.decode_command(data).joint_ids[1] == bad_id  # no N given: ids are not checked


def test_command_nan_refused_by_encoder_and_decoder() -> None:
    pvesd = np.array(MOTOR_PVESD)
    pvesd[1, 0] = math.nan
    msg = _motor_command(pvesd=pvesd)
    with pytest.raises(w.NonFiniteValueError, match="pos_ref"):
        w.encode_command(msg)
    data = w.encode_command(msg, allow_nonfinite=True)
    with pytest.raises(w.NonFiniteValueError):
        w.decode_command(data, num_joints=N_HERI)
    assert math.isnan(w.decode_command(data, check_finite=False).pos_ref[1])


@pytest.mark.parametrize(
    "overrides",
    [
        {"seq": -1},
        {"seq": 2**32},
        {"stamp_ns": -1},
        {"client_session_id": 2**64},
        {"seq": 1.5},
        {"joint_ids": [15, 16, 17]},
        {"ctrl_mode": [1, 1]},
        {"pvesd": np.zeros((4, 4))},
        {"joint_ids": [0.5, 1, 2, 3]},
        {"joint_ids": [2**31, 1, 2, 3]},
    ],
)
def test_command_constructor_rejects_bad_fields(overrides: dict[str, object]) -> None:
    with pytest.raises(w.InvalidFieldError):
        _motor_command(**overrides)


def test_control_mode_bits() -> None:
    cm = w.ControlMode
    assert [int(m) for m in (cm.NONE, cm.POSITION, cm.VELOCITY, cm.EFFORT, cm.STIFFNESS, cm.DAMPING)] == [
        0, 1, 2, 4, 8, 16,
    ]  # fmt: skip
    assert int(cm.ACCELERATION) == 32 and int(cm.ALL) == 63
    assert cm.IMPEDANCE == cm.STIFFNESS | cm.DAMPING == 24
    assert cm.POS_IMPEDANCE == cm.POSITION | cm.IMPEDANCE == 25
    assert int(cm(100)) == 100  # unknown bits are kept, like the server


# ------------------------------------------------------------------------------------ services


def test_request_encoding_matches_pyxbot_example() -> None:
    # §6.1 gives this exact text for set_filter_frequency_hz.
    assert w.encode_request("set_filter_frequency_hz", enabled=True, cutoff_hz=5.0) == (
        b"cutoff_hz: 5.0\nenabled: true\ntype: set_filter_frequency_hz\n"
    )
    assert w.encode_request("health") == b"type: health\n"
    with pytest.raises(w.InvalidFieldError):
        w.encode_request("")


def test_request_decoding() -> None:
    req = w.decode_request(b"type: plugin_command\nplugin: foo\ncommand: start\n")
    assert req.type == "plugin_command"
    assert (req.str_field("plugin"), req.str_field("command")) == ("foo", "start")
    assert w.decode_request(b"{type: 5}").type == "5"


@pytest.mark.parametrize("raw", [b"", b"~\n", b"{}", b"foo: 1\n", b"type: [a, b]\n", b"type: {a: 1}\n", b"type:\n"])
def test_request_without_scalar_type(raw: bytes) -> None:
    with pytest.raises(w.MissingRequestTypeError, match="missing 'type' field in request"):
        w.decode_request(raw)


@pytest.mark.parametrize(
    "raw", [b"{[", b"type: health\n  bad: [", b"just a scalar", b"- a\n- b\n", b"\xff\xfe", b"[" * 50_000]
)
def test_request_that_is_not_a_yaml_mapping(raw: bytes) -> None:
    with pytest.raises(w.ServiceYamlError):
        w.decode_request(raw)


def test_request_field_validation_messages() -> None:
    req = w.decode_request(b"type: set_filter_frequency_hz\nenabled: maybe\ncutoff_hz: fast\nnull_field: ~\n")
    with pytest.raises(w.RequestFieldError, match=r"^missing or invalid 'plugin' field$"):
        req.str_field("plugin")
    with pytest.raises(w.RequestFieldError, match="'null_field'"):
        req.float_field("null_field")
    with pytest.raises(w.UnconvertibleFieldError, match="'enabled'"):
        req.bool_field("enabled")
    with pytest.raises(w.UnconvertibleFieldError, match="'cutoff_hz'"):
        req.float_field("cutoff_hz")
    ok = w.decode_request(b"type: x\nenabled: 'off'\ncutoff_hz: '2.5'\nflag: true\n")
    assert ok.bool_field("enabled") is False
    assert ok.float_field("cutoff_hz") == 2.5
    with pytest.raises(w.UnconvertibleFieldError):
        ok.float_field("flag")  # a boolean is not a number


def test_reply_encoding_key_order_and_no_data() -> None:
    text = w.encode_reply(True, "", ["a", "b"]).decode()
    assert [line.split(":")[0] for line in text.splitlines() if not line.startswith("-")] == [
        "success", "message", "data",
    ]  # fmt: skip
    bare = w.decode_reply(w.encode_reply(False, "nope"))
    assert bare == w.ServiceReply(success=False, message="nope", data=None, has_data=False)
    assert "data" not in yaml.safe_load(w.encode_reply(True, ""))


def test_reply_round_trip_of_awkward_text() -> None:
    urdf = '<?xml version="1.0"?>\n<robot name="x">\n  <!-- a: b # c -->\n  \t\n</robot>\n'
    reply = w.decode_reply(w.encode_reply(True, "", urdf))
    assert w.parse_text(w.reply_data(reply, "urdf")) == urdf


def test_reply_failures_raise_typed_errors() -> None:
    with pytest.raises(w.ServiceFailedError) as info:
        w.reply_data(w.decode_reply(w.encode_reply(False, w.MSG_PLUGIN_COMMAND_REFUSED)), "plugin_command")
    assert info.value.message == "plugin_command is not permitted from the ZMQ client"
    assert info.value.request_type == "plugin_command"
    assert not isinstance(info.value, w.UnknownServiceError)
    with pytest.raises(w.UnknownServiceError):
        w.reply_data(w.decode_reply(b"success: false\nmessage: 'unknown request type: status'\n"), "status")
    assert w.reply_data(w.decode_reply(b"success: true\nmessage: ''\n"), "set_filter_frequency_hz") is None


@pytest.mark.parametrize(
    ("raw", "error"),
    [
        (b"{[", w.ServiceYamlError),
        (b"- 1\n", w.ServiceReplyError),
        (b"", w.ServiceReplyError),
        (b"message: hi\n", w.ServiceReplyError),
        (b"success: 'yes'\n", w.ServiceReplyError),
        (b"success: 1\n", w.ServiceReplyError),
    ],
)
def test_malformed_replies(raw: bytes, error: type[Exception]) -> None:
    with pytest.raises(error):
        w.decode_reply(raw)


V3B_HEALTH = {
    "zmq_io_state_ok": True,
    "zmq_io_state": "Running",
    "safety_enabled": False,
    "filter_enabled": True,
    "filter_cutoff_hz": 2,
    "safety_triggered": False,
    "state_last_publish_age_s": 1.5e-5,
}


def test_health_parsing_v3b_and_v3a() -> None:
    health = w.parse_health(V3B_HEALTH)
    assert health.filter_cutoff_hz == 2.0 and health.cmd_timeout_active is None
    assert health.is_healthy(0.1)
    v3a = w.parse_health({**V3B_HEALTH, "cmd_timeout_active": True, "state_last_seq": 9, "future_key": 1})
    assert v3a.cmd_timeout_active is True and v3a.state_last_seq == 9
    assert not w.parse_health({**V3B_HEALTH, "safety_triggered": True}).is_healthy()
    assert not w.parse_health({**V3B_HEALTH, "state_last_publish_age_s": -1.0}).is_healthy()
    assert not w.parse_health({**V3B_HEALTH, "zmq_io_state": "Stopped"}).is_healthy()


@pytest.mark.parametrize(
    "data",
    [
        None,
        [],
        {k: v for k, v in V3B_HEALTH.items() if k != "safety_triggered"},
        {**V3B_HEALTH, "filter_cutoff_hz": True},
        {**V3B_HEALTH, "zmq_io_state_ok": "yes"},
        {**V3B_HEALTH, "cmd_timeout_active": 1},
    ],
)
def test_health_parsing_rejects_bad_data(data: object) -> None:
    with pytest.raises(w.ServiceReplyError):
        w.parse_health(data)


def test_name_lists() -> None:
    assert w.parse_name_list(["a", "b"]) == ("a", "b")
    assert w.parse_name_list([]) == ()
    for bad in ("a", [1], ["a", "a"], [""], {"a": 1}):
        with pytest.raises(w.ServiceReplyError):
            w.parse_name_list(bad)
    assert w.joint_index_map(["x", "y"]) == {"x": 0, "y": 1}


def test_every_error_is_a_protocol_error() -> None:
    for cls in (
        w.ShortBufferError, w.TruncatedMessageError, w.OversizedBufferError, w.CountMismatchError,
        w.InvalidJointIdError, w.NonFiniteValueError, w.InvalidFieldError, w.ServiceYamlError,
        w.MissingRequestTypeError, w.RequestFieldError, w.UnconvertibleFieldError, w.ServiceReplyError,
        w.ServiceFailedError, w.UnknownServiceError, w.ServiceTimeoutError, w.StateTimeoutError,
    ):  # fmt: skip
        assert issubclass(cls, w.XBot2ProtocolError), cls
    assert issubclass(w.ServiceTimeoutError, TimeoutError)
