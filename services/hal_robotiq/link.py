"""One Modbus link to a Robotiq 2F (RTU on a serial device, or TCP) with typed errors. Blocking; one thread.

Every failed transaction raises :class:`LinkError` with a code of :class:`LinkFault`. pymodbus drops
frames it cannot use and then times out, so the raw bytes received during the transaction (seen
through pymodbus's ``trace_packet`` hook) say what went wrong: nothing (timeout), too few bytes, a bad
CRC, another slave's frame, or garbage.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException
from pymodbus.framer import FramerRTU

from zee.errors import ZeeError

from .registers import BAUDRATE, COMMAND_ADDRESS, REGISTERS, SLAVE_ID, STATUS_ADDRESS, Command, Status

__all__ = ["LinkError", "LinkFault", "ModbusLink", "Target"]


class LinkFault(enum.StrEnum):
    """Fault codes of the link (``Fault.code``)."""

    LOST = "robotiq_link_lost"  # the device went away, or nothing valid came back for lost_after_s (fatal)
    TIMEOUT = "robotiq_timeout"  # one request got no answer in time
    CRC = "robotiq_crc_error"  # an answer with a bad CRC
    WRONG_SLAVE = "robotiq_wrong_slave"  # a valid frame from another slave id
    SHORT = "robotiq_short_frame"  # an answer cut short
    GARBAGE = "robotiq_garbage"  # bytes that are no answer to the request
    EXCEPTION = "robotiq_exception"  # the device answered with a Modbus exception code


class LinkError(ZeeError):
    """A failed Modbus transaction; ``code`` is its :class:`LinkFault`, ``detail`` the reason alone."""

    code: LinkFault

    def __init__(self, code: LinkFault, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.detail = message


@dataclass(frozen=True)
class Target:
    """Where the gripper is: a serial device (``port``) or a TCP endpoint (``host``, ``tcp_port``)."""

    port: str | None = None
    host: str | None = None
    tcp_port: int = 502
    baudrate: int = BAUDRATE
    slave_id: int = SLAVE_ID

    def __str__(self) -> str:
        return self.port if self.port else f"tcp {self.host}:{self.tcp_port}"


class ModbusLink:
    """Status reads and command writes over one pymodbus client; :meth:`close` and reconnect at will."""

    def __init__(self, target: Target, timeout_s: float = 0.035) -> None:
        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # every failure becomes a typed LinkError
        self.target = target
        self.timeout_s = timeout_s
        self._rx = bytearray()
        self.client: ModbusSerialClient | ModbusTcpClient | None = None

    def _trace(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            self._rx += data
        return data

    def connect(self) -> None:
        t = self.target
        if t.port is not None:
            client: ModbusSerialClient | ModbusTcpClient = ModbusSerialClient(
                t.port, baudrate=t.baudrate, bytesize=8, parity="N", stopbits=1, timeout=self.timeout_s,
                retries=0, trace_packet=self._trace)
        else:
            client = ModbusTcpClient(t.host or "127.0.0.1", port=t.tcp_port, timeout=self.timeout_s, retries=0,
                                     trace_packet=self._trace)
        if not client.connect():
            client.close()
            raise LinkError(LinkFault.LOST, f"cannot open {t}")
        self.client = client

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None

    @property
    def connected(self) -> bool:
        return self.client is not None and self.client.connected

    def read_status(self) -> Status:
        regs = self._call(4, lambda c: c.read_input_registers(STATUS_ADDRESS, count=REGISTERS,
                                                              device_id=self.target.slave_id))
        return Status.from_registers(regs)

    def write_command(self, command: Command) -> None:
        self._call(16, lambda c: c.write_registers(COMMAND_ADDRESS, command.registers(),
                                                   device_id=self.target.slave_id))

    def _call(self, function: int, request) -> list[int]:  # type: ignore[no-untyped-def]
        client = self.client
        if client is None:
            raise LinkError(LinkFault.LOST, f"not connected to {self.target}")
        self._rx.clear()
        try:
            response = request(client)
        except ConnectionException as exc:
            self.close()
            raise LinkError(LinkFault.LOST, f"{self.target}: {exc}") from None
        except (ModbusException, OSError, ValueError, IndexError, KeyError, TypeError) as exc:
            if isinstance(exc, OSError) or not client.connected:
                self.close()
                raise LinkError(LinkFault.LOST, f"{self.target}: {exc}") from None
            raise self._classify(function) from None
        if response.isError():
            code = getattr(response, "exception_code", None)
            raise LinkError(LinkFault.EXCEPTION, f"function {function} answered exception {code}")
        registers = list(getattr(response, "registers", []))
        if function == 4 and len(registers) != REGISTERS:
            raise LinkError(LinkFault.GARBAGE, f"{len(registers)} registers in the answer, expected {REGISTERS}")
        return registers

    def _classify(self, function: int) -> LinkError:
        raw = bytes(self._rx)
        slave = self.target.slave_id
        if not raw:
            return LinkError(LinkFault.TIMEOUT, f"no answer from {self.target} within {self.timeout_s * 1e3:.0f} ms")
        shown = raw[:16].hex(" ")
        if self.target.port is None:  # Modbus TCP: 7-byte MBAP header, then the PDU
            if len(raw) < 9:
                return LinkError(LinkFault.SHORT, f"{len(raw)} bytes: {shown}")
            if raw[6] != slave:
                return LinkError(LinkFault.WRONG_SLAVE, f"unit id {raw[6]} instead of {slave}")
            return LinkError(LinkFault.GARBAGE, f"unusable answer: {shown}")
        expected = 8 if function == 16 else 5 + 2 * REGISTERS
        crc_ok = len(raw) >= 4 and FramerRTU.check_CRC(raw[:-2], int.from_bytes(raw[-2:], "big"))
        if crc_ok and raw[0] != slave:
            return LinkError(LinkFault.WRONG_SLAVE, f"frame from slave {raw[0]} instead of {slave}")
        if len(raw) < min(expected, 5):
            return LinkError(LinkFault.SHORT, f"{len(raw)} bytes: {shown}")
        if raw[0] == slave and raw[1] & 0x7F == function:
            if len(raw) < expected and not crc_ok:
                return LinkError(LinkFault.SHORT, f"{len(raw)} of {expected} bytes: {shown}")
            return LinkError(LinkFault.CRC, f"bad CRC: {shown}")
        return LinkError(LinkFault.GARBAGE, f"unusable answer: {shown}")
