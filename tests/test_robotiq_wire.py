"""Robotiq 2F Modbus frames byte by byte, against the examples of the 2F-85 & 2F-140 manual (§4.5 and §4.8).

The HAL's link (pymodbus RTU client) talks to a pseudo terminal whose other end is read and answered by
this test: what the client sends must be the manual's request bytes, and the manual's answer bytes must
decode to the documented status. The emulator's answers are checked the same way.
"""

from __future__ import annotations

import os
import pty
import select
import termios
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.hal_robotiq.emulator import RobotiqEmulator
from services.hal_robotiq.link import LinkError, LinkFault, ModbusLink, Target
from services.hal_robotiq.registers import (
    MODELS,
    ActivationStatus,
    Command,
    FaultClass,
    GripperFault,
    ObjectStatus,
    Status,
    fault_class,
)

H = bytes.fromhex
# [M] §4.8 "Modbus RTU example": (what, request, answer)
ACTIVATE_CLEAR = H("09 10 03 E8 00 03 06 00 00 00 00 00 00 73 30")
ACTIVATE_SET = H("09 10 03 E8 00 03 06 01 00 00 00 00 00 72 E1")
WRITE_ANSWER = H("09 10 03 E8 00 03 01 30")
READ_ONE = H("09 04 07 D0 00 01 30 0F")
ACTIVATING = H("09 04 02 11 00 54 A1")
ACTIVATED = H("09 04 02 31 00 4D 61")
CLOSE_FULL = H("09 10 03 E8 00 03 06 09 00 00 FF FF FF 42 29")
OPEN_FULL = H("09 10 03 E8 00 03 06 09 00 00 00 FF FF 72 19")
READ_THREE = H("09 04 07 D0 00 03 B1 CE")
GRASPED = H("09 04 06 B9 00 00 FF BD 00 5C 9A")
OPENED = H("09 04 06 F9 00 00 00 0D 00 17 AA")
MOVING = H("09 04 06 39 00 00 00 BB 10 71 06")


def test_registers_encode_the_documented_bytes() -> None:
    assert Command().registers() == [0x0000, 0x0000, 0x0000]
    assert Command(activate=True).registers() == [0x0100, 0x0000, 0x0000]
    assert Command(True, True, position=255, speed=255, force=255).registers() == [0x0900, 0x00FF, 0xFFFF]
    assert Command(True, True, position=0, speed=255, force=255).registers() == [0x0900, 0x0000, 0xFFFF]
    # The register words inside the documented frames.
    grasped = Status.from_registers([0xB900, 0x00FF, 0xBD00])
    assert (grasped.activated, grasped.going, grasped.object, grasped.position_echo, grasped.position) == \
        (True, True, ObjectStatus.CONTACT_CLOSING, 255, 0xBD)
    opened = Status.from_registers([0xF900, 0x0000, 0x0D00])
    assert opened.object == ObjectStatus.AT_POSITION and opened.position == 13 and opened.ready
    moving = Status.from_registers([0x3900, 0x0000, 0xBB10])
    assert moving.object == ObjectStatus.MOVING and moving.current == 0x10 and moving.current_a == pytest.approx(0.16)
    assert Status.from_registers([0x1100, 0, 0]).activation == ActivationStatus.ACTIVATING
    assert Status.from_registers([0x3100, 0, 0]).ready
    for status in (grasped, opened, moving):
        assert Status.from_registers(status.registers()) == status


def test_codec_refuses_out_of_range_values() -> None:
    for bad in ({"position": 256}, {"speed": -1}, {"force": 1.5}):
        with pytest.raises(ValueError):
            Command(**bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Status.from_registers([0, 0])
    with pytest.raises(ValueError):
        Command.from_registers([0x10000, 0, 0])


def test_fault_classes() -> None:
    assert fault_class(GripperFault.NONE) is None
    assert fault_class(GripperFault.ACTION_DELAYED) == fault_class(GripperFault.NOT_ACTIVATED) == FaultClass.PRIORITY
    assert fault_class(GripperFault.NO_COMMUNICATION) == FaultClass.MINOR
    assert all(fault_class(c) == FaultClass.MAJOR for c in range(0x0A, 0x10))


def test_spec_maps_counts_and_units() -> None:
    spec = MODELS["2f85"]
    assert spec.opening_mm(spec.open_count) == 85.0 and spec.opening_mm(spec.closed_count) == 0.0
    assert spec.count_of(spec.opening_mm(100)) == pytest.approx(100)
    assert spec.speed_register(20.0) == 0 and spec.speed_register(150.0) == 255 and spec.speed_register(1e6) == 255
    assert spec.force_register(235.0) == 255 and spec.force_register(0.0) == 0


# ------------------------------------------------------------------------------------------ the HAL's frames


class Device:
    """The far end of a pseudo terminal: records each request, answers from a script."""

    def __init__(self) -> None:
        self.master, slave = pty.openpty()
        tty.setraw(slave, termios.TCSANOW)
        self._slave = slave
        self.path = os.ttyname(slave)
        self.requests: list[bytes] = []
        self.answers: list[bytes | None] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.02)
            if not ready:
                continue
            time.sleep(0.002)  # let the whole request arrive
            self.requests.append(os.read(self.master, 256))
            answer = self.answers.pop(0) if self.answers else None
            if answer:
                os.write(self.master, answer)

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(1)
        os.close(self.master)
        os.close(self._slave)


@pytest.fixture
def device() -> Iterator[tuple[Device, ModbusLink]]:
    dev = Device()
    link = ModbusLink(Target(port=dev.path), timeout_s=0.1)
    link.connect()
    yield dev, link
    link.close()
    dev.close()


@pytest.mark.process
def test_link_sends_the_documented_requests_and_decodes_the_answers(device: tuple[Device, ModbusLink]) -> None:
    dev, link = device
    dev.answers = [WRITE_ANSWER, WRITE_ANSWER, GRASPED, WRITE_ANSWER, OPENED, MOVING]
    link.write_command(Command())
    link.write_command(Command(activate=True))
    grasped = link.read_status()
    link.write_command(Command(True, True, position=255, speed=255, force=255))
    opened = link.read_status()
    moving = link.read_status()
    assert dev.requests == [ACTIVATE_CLEAR, ACTIVATE_SET, READ_THREE, CLOSE_FULL, READ_THREE, READ_THREE]
    assert grasped.object == ObjectStatus.CONTACT_CLOSING and grasped.position == 189 and grasped.position_echo == 255
    assert opened.object == ObjectStatus.AT_POSITION and opened.position == 13
    assert moving.current == 16


def _crc(frame: bytes) -> bytes:
    from pymodbus.framer import FramerRTU

    return frame + FramerRTU.compute_CRC(frame).to_bytes(2, "big")


@pytest.mark.parametrize(("answer", "code"), [
    (GRASPED[:-1] + bytes([GRASPED[-1] ^ 0x55]), LinkFault.CRC),
    (_crc(bytes([10]) + GRASPED[1:-2]), LinkFault.WRONG_SLAVE),
    (GRASPED[:3], LinkFault.SHORT),
    (H("5A 17 C3 00 FF 81 22 90 4E 01 7B"), LinkFault.GARBAGE),
    (_crc(H("09 84 02")), LinkFault.EXCEPTION),
    (None, LinkFault.TIMEOUT),
])
@pytest.mark.process
def test_bad_answers_are_typed(device: tuple[Device, ModbusLink], answer: bytes | None, code: LinkFault) -> None:
    dev, link = device
    dev.answers = [answer, GRASPED]
    with pytest.raises(LinkError) as err:
        link.read_status()
    assert err.value.code == code, err.value
    time.sleep(0.15)  # any late bytes of the bad answer are flushed before the next request
    assert link.read_status().object == ObjectStatus.CONTACT_CLOSING  # the link still works


def test_a_vanished_device_is_link_lost(device: tuple[Device, ModbusLink]) -> None:
    dev, link = device
    dev.close()
    with pytest.raises(LinkError) as err:
        for _ in range(3):
            link.read_status()
    assert err.value.code in (LinkFault.LOST, LinkFault.TIMEOUT)


# ------------------------------------------------------------------------------------------ the emulator's frames


def _exchange(fd: int, request: bytes, timeout: float = 1.0) -> bytes:
    os.write(fd, request)
    data = b""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        ready, _, _ = select.select([fd], [], [], 0.02)
        if ready:
            data += os.read(fd, 256)
        elif data:
            break
    return data


@pytest.mark.process
def test_emulator_answers_the_documented_session(tmp_path: Path) -> None:
    link = tmp_path / "tty"
    with RobotiqEmulator("2f85", rtu=link, activation_s=0.3) as emulator:
        fd = os.open(link, os.O_RDWR | os.O_NOCTTY)
        try:
            tty.setraw(fd, termios.TCSANOW)
            assert _exchange(fd, ACTIVATE_CLEAR) == WRITE_ANSWER
            assert _exchange(fd, ACTIVATE_SET) == WRITE_ANSWER
            assert _exchange(fd, READ_ONE) == ACTIVATING
            time.sleep(0.35)
            assert _exchange(fd, READ_ONE) == ACTIVATED
            assert _exchange(fd, CLOSE_FULL) == WRITE_ANSWER
            time.sleep(0.8)  # 85 mm at 150 mm/s
            closed = _exchange(fd, READ_THREE)
            assert closed[:6] == H("09 04 06 F9 00 00") and closed[6] == 0xFF  # at the requested position, echo 255
            assert _exchange(fd, OPEN_FULL) == WRITE_ANSWER
            time.sleep(0.8)
            opened = _exchange(fd, READ_THREE)
            assert opened[:6] == H("09 04 06 F9 00 00") and opened[7] == MODELS["2f85"].open_count
            # Another slave id gets no answer at all; an unknown register an exception 02.
            assert _exchange(fd, _crc(H("0A 04 07 D0 00 03")), timeout=0.2) == b""
            assert _exchange(fd, _crc(H("09 04 01 00 00 03"))) == _crc(H("09 84 02"))
        finally:
            os.close(fd)
        assert emulator.gripper.writes == 4
