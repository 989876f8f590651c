"""``zee robotiq-emulator``: a virtual Robotiq 2F gripper served over Modbus RTU (pseudo-terminal) and Modbus TCP.

    zee robotiq-emulator --rtu /tmp/ttyRobotiq --tcp 127.0.0.1:5020 --model 2f85 --object-width 30

Both servers are pymodbus servers around one :class:`~.gripper.VirtualGripper`, answering slave id 9
only (a request for another id gets no answer, as on an RS-485 bus). RTU: the server owns one pseudo
terminal, the client gets the slave side of a second one (``--rtu PATH`` is a symlink to it, remade at
every start so a client can reopen the same path after a restart), and a :class:`Cable` between the two
masters carries the bytes at the configured baud rate (a pty alone moves them instantly). Registers:
0x07D0–0x07D2 read with function 3 or 4, 0x03E8–0x03EA written with function 16 (or 6, or 23) and read
back with function 3; anything else answers exception 02 (illegal data address).

For tests, :class:`RobotiqEmulator` runs in-process and can corrupt its answers (CRC, slave id,
truncated, garbage), answer with exception codes, or stall (stop answering while staying connected).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import pty
import random
import select
import sys
import termios
import threading
import time
import tty
from collections.abc import Sequence
from pathlib import Path

from pymodbus.constants import ExcCodes
from pymodbus.datastore import ModbusServerContext
from pymodbus.exceptions import NoSuchIdException
from pymodbus.framer import FramerRTU
from pymodbus.server import ModbusSerialServer, ModbusTcpServer

from zee.cliargs import non_negative, positive

from .gripper import VirtualGripper
from .registers import BAUDRATE, COMMAND_ADDRESS, MODELS, REGISTERS, SLAVE_ID, STATUS_ADDRESS

__all__ = ["CORRUPTIONS", "Cable", "RobotiqEmulator", "main"]

log = logging.getLogger("zee.robotiq_emulator")

CORRUPTIONS = ("crc", "slave", "short", "garbage", "exception")


def _raw_pty() -> tuple[int, int, str]:
    master, slave = pty.openpty()
    tty.setraw(slave, termios.TCSANOW)  # no echo, no line editing, before anyone opens the slave by name
    return master, slave, os.ttyname(slave)


class Cable:
    """Two pseudo terminals joined master to master: a serial line with a baud rate, which can be cut.

    ``server_path`` is for the server, ``client_path`` for the client. Bytes are delivered when they
    would have finished arriving at ``baudrate`` (10 bits a byte, 8N1).
    """

    def __init__(self, baudrate: int = BAUDRATE) -> None:
        self.byte_s = 10.0 / baudrate
        self._server = _raw_pty()
        self._client = _raw_pty()
        self.server_path, self.client_path = self._server[2], self._client[2]
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._pump, args=(a[0], b[0]), daemon=True, name=f"cable-{i}")
                         for i, (a, b) in enumerate(((self._server, self._client), (self._client, self._server)))]
        for t in self._threads:
            t.start()

    def _pump(self, source: int, sink: int) -> None:
        busy_until = 0.0
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([source], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(source, 4096)
            except OSError:
                return
            if not data:
                return
            busy_until = max(time.monotonic(), busy_until) + len(data) * self.byte_s
            delay = busy_until - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            with contextlib.suppress(OSError):
                os.write(sink, data)

    def close(self) -> None:
        """Cut the line: both pseudo terminals go away (an open client reads EIO)."""
        self._stop.set()
        for t in self._threads:
            t.join(1.0)
        for fd in (*self._server[:2], *self._client[:2]):
            with contextlib.suppress(OSError):
                os.close(fd)


class _GripperContext(ModbusServerContext):
    """The pymodbus datastore: register access mapped onto the virtual gripper (slave id 9 only)."""

    def __init__(self, emulator: RobotiqEmulator) -> None:  # no super(): the base builds simulator devices
        self.old_simulator = True  # pymodbus then calls async_getValues/async_setValues on this object
        self.simdevices = []
        self.emulator = emulator

    def _check(self, device_id: int) -> None:
        if device_id != self.emulator.slave_id:
            raise NoSuchIdException(f"no device {device_id}")  # with ignore_missing_devices: no answer

    async def async_getValues(self, device_id: int, func_code: int, address: int, count: int = 1):  # type: ignore[no-untyped-def]
        self._check(device_id)
        em = self.emulator
        if em.delay_s:
            await asyncio.sleep(em.delay_s)
        if (code := em.take_exception()) is not None:
            return code
        now = time.monotonic()
        with em.lock:
            if func_code in (3, 4, 23) and address == STATUS_ADDRESS and 1 <= count <= REGISTERS:
                return em.gripper.read(now)[:count]
            if func_code in (3, 6, 16) and COMMAND_ADDRESS <= address < COMMAND_ADDRESS + REGISTERS:
                start = address - COMMAND_ADDRESS
                if start + count <= REGISTERS:
                    return em.gripper.command.registers()[start:start + count]
        return ExcCodes.ILLEGAL_ADDRESS

    async def async_setValues(self, device_id: int, func_code: int, address: int, values):  # type: ignore[no-untyped-def]
        self._check(device_id)
        em = self.emulator
        start = address - COMMAND_ADDRESS
        if func_code not in (6, 16, 23) or not (start >= 0 and start + len(values) <= REGISTERS):
            return ExcCodes.ILLEGAL_ADDRESS
        with em.lock:
            regs = em.gripper.command.registers()
            regs[start:start + len(values)] = [int(v) for v in values]
            em.gripper.write(regs, time.monotonic())
            em.command_log.append((time.monotonic(), tuple(regs)))
            del em.command_log[:-4096]
        return None

    def device_ids(self) -> list[int]:
        return [self.emulator.slave_id]


class RobotiqEmulator:
    """The emulator in a background thread (one asyncio loop for both servers). Use as a context manager.

    Args:
        model: a key of :data:`~.registers.MODELS`.
        rtu: symlink path for the client side of the serial line, or None for no RTU server.
        tcp: (host, port) for the Modbus TCP server, or None; port 0 picks a free one (see ``tcp_port``).
        object_width_mm: a virtual object between the jaws.
        delay_s: extra time before every answer (a slow gripper or a busy gateway).
    """

    def __init__(self, model: str = "2f85", *, rtu: str | Path | None = None, tcp: tuple[str, int] | None = None,
                 object_width_mm: float | None = None, delay_s: float = 0.0, baudrate: int = BAUDRATE,
                 activation_s: float = 0.5, slave_id: int = SLAVE_ID) -> None:
        self.gripper = VirtualGripper(MODELS[model], object_width_mm, activation_s)
        self.rtu_link = Path(rtu) if rtu is not None else None
        self.tcp_address = tcp
        self.delay_s = delay_s
        self.baudrate = baudrate
        self.slave_id = slave_id
        self.lock = threading.Lock()
        self.command_log: list[tuple[float, tuple[int, ...]]] = []  # (monotonic time, registers) of each write
        self.tcp_port: int | None = None
        self.cable: Cable | None = None
        self._corrupt: tuple[str, int] | None = None
        self._stalled = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._servers: list[ModbusSerialServer | ModbusTcpServer] = []
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    # ------------------------------------------------------------------------------ faults for tests

    def corrupt(self, mode: str, count: int = 1) -> None:
        """Spoil the next ``count`` answers: one of :data:`CORRUPTIONS`."""
        if mode not in CORRUPTIONS:
            raise ValueError(f"corruption must be one of {CORRUPTIONS}")
        with self.lock:
            self._corrupt = (mode, count)

    def stall(self, on: bool = True) -> None:
        """Stop (or resume) answering, staying connected."""
        self._stalled = on

    def take_exception(self) -> int | None:
        with self.lock:
            if self._corrupt is None or self._corrupt[0] != "exception":
                return None
            mode, count = self._corrupt
            self._corrupt = (mode, count - 1) if count > 1 else None
        return ExcCodes.DEVICE_BUSY

    def _trace(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            return data
        if self._stalled:
            return b""
        with self.lock:
            if self._corrupt is None or self._corrupt[0] == "exception":
                return data
            mode, count = self._corrupt
            self._corrupt = (mode, count - 1) if count > 1 else None
        return _spoil(mode, data, self.tcp_port is not None and self.cable is None)

    # ------------------------------------------------------------------------------ lifecycle

    def start(self, timeout: float = 10.0) -> RobotiqEmulator:
        self._thread = threading.Thread(target=self._run, daemon=True, name="robotiq-emulator")
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            raise RuntimeError("the Robotiq emulator did not start") from self._error
        return self

    def __enter__(self) -> RobotiqEmulator:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        loop = self._loop = asyncio.new_event_loop()
        try:
            loop.run_until_complete(self._serve())
            loop.run_forever()
        except BaseException as e:
            self._error = e
            self._ready.set()
        finally:
            for server in self._servers:
                with contextlib.suppress(Exception):
                    loop.run_until_complete(server.shutdown())
            loop.close()

    async def _serve(self) -> None:
        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # spoiled frames are the point, not news
        context = _GripperContext(self)
        if self.rtu_link is not None:
            self.cable = Cable(self.baudrate)
            server = ModbusSerialServer(context, port=self.cable.server_path, baudrate=self.baudrate,
                                        ignore_missing_devices=True, trace_packet=self._trace)
            await server.serve_forever(background=True)
            self._servers.append(server)
            tmp = self.rtu_link.with_name(self.rtu_link.name + ".new")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(self.cable.client_path)
            tmp.replace(self.rtu_link)  # atomic: a client never sees the path missing or half made
        if self.tcp_address is not None:
            host, port = self.tcp_address
            if port == 0:
                import socket

                with socket.socket() as s:
                    s.bind((host, 0))
                    port = s.getsockname()[1]
            tcp = ModbusTcpServer(context, address=(host, port), ignore_missing_devices=True,
                                  trace_packet=self._trace)
            await tcp.serve_forever(background=True)
            self._servers.append(tcp)
            self.tcp_port = port
        self._ready.set()

    def stop(self) -> None:
        loop = self._loop
        if loop is not None and loop.is_running():
            loop.call_soon_threadsafe(loop.stop)
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self.cable is not None:
            self.cable.close()
        if self.rtu_link is not None and self.rtu_link.is_symlink():
            with contextlib.suppress(OSError):
                self.rtu_link.unlink()


def _spoil(mode: str, frame: bytes, tcp: bool) -> bytes:
    """A broken copy of an answer frame."""
    if mode == "short":
        return frame[:3]
    if mode == "garbage":
        return random.Random(len(frame)).randbytes(len(frame))
    if tcp:  # MBAP header (7 bytes: tid, protocol, length, unit id), then the PDU; no CRC on TCP
        if mode == "slave":
            return frame[:6] + bytes([(frame[6] + 1) & 0xFF]) + frame[7:]
        return frame[:7] + bytes([frame[7] | 0x80, 0x04])[: len(frame) - 7] + frame[9:]  # "crc": a mangled PDU
    if mode == "crc":
        return frame[:-1] + bytes([frame[-1] ^ 0xFF])
    body = bytes([(frame[0] + 1) & 0xFF]) + frame[1:-2]  # "slave": another device's valid frame
    return body + FramerRTU.compute_CRC(body).to_bytes(2, "big")


# ---------------------------------------------------------------------------------------------- CLI


def _tcp_address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}") from None
    if not 0 <= number <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range in {text!r}")
    return host or "127.0.0.1", number


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zee robotiq-emulator",
                                description="Emulate a Robotiq 2F-85 / 2F-140 on Modbus RTU (a pseudo terminal) "
                                "and Modbus TCP, slave id 9, with the gripper's register map and behaviour.")
    p.add_argument("--rtu", metavar="PATH", help="make PATH a symlink to the serial device clients open")
    p.add_argument("--tcp", metavar="HOST:PORT", type=_tcp_address, help="serve Modbus TCP here (port 0: any)")
    p.add_argument("--model", choices=sorted(MODELS), default="2f85")
    p.add_argument("--object-width", type=positive, metavar="MM", help="a virtual object between the jaws")
    p.add_argument("--delay-ms", type=non_negative, default=0.0, help="extra delay before every answer")
    p.add_argument("--baudrate", type=int, default=BAUDRATE, help="pace of the serial line (bits/s)")
    p.add_argument("--activation-s", type=non_negative, default=0.5, help="how long activation takes")
    p.add_argument("--control", action="store_true", help="read test commands on stdin, one per line: "
                   "'corrupt MODE N', 'stall on|off', 'status' (answers one JSON line on stdout)")
    p.add_argument("--log-level", default="WARNING", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def _control(emulator: RobotiqEmulator, stop: threading.Event) -> None:
    """The --control loop: a test drives a separate emulator process through stdin/stdout."""
    import json

    for line in sys.stdin:
        words = line.split()
        try:
            if words[:1] == ["corrupt"]:
                emulator.corrupt(words[1], int(words[2]) if len(words) > 2 else 1)
            elif words[:1] == ["stall"]:
                emulator.stall(words[1:2] == ["on"])
            elif words[:1] == ["status"]:
                with emulator.lock:
                    now = time.monotonic()
                    emulator.gripper.step(now)
                    status = emulator.gripper.status(now)
                    log = list(emulator.command_log)
                    reply = {"opening_mm": emulator.gripper.opening_mm, "registers": status.registers(),
                             "commands": log}
                print(json.dumps(reply), flush=True)
            else:
                print(json.dumps({"error": f"unknown command {line.strip()!r}"}), flush=True)
        except (ValueError, IndexError) as exc:
            print(json.dumps({"error": str(exc)}), flush=True)
    stop.set()


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s robotiq-emulator %(levelname)s %(message)s")
    if args.rtu is None and args.tcp is None:
        log.error("give --rtu PATH and/or --tcp HOST:PORT")
        return 2
    from zee import bus

    emulator = RobotiqEmulator(args.model, rtu=args.rtu, tcp=args.tcp, object_width_mm=args.object_width,
                               delay_s=args.delay_ms / 1e3, baudrate=args.baudrate, activation_s=args.activation_s)
    try:
        emulator.start()
    except RuntimeError as exc:
        log.error("%s: %s", exc, exc.__cause__)
        return 1
    where = [f"rtu {emulator.rtu_link} -> {emulator.cable.client_path}" if emulator.cable else "",
             f"tcp {args.tcp[0]}:{emulator.tcp_port}" if emulator.tcp_port else ""]
    print(f"robotiq-emulator {args.model}: " + ", ".join(w for w in where if w), flush=True)
    try:
        if args.control:
            stop = bus.StopEvent()
            with bus.stop_on_signals(stop):
                threading.Thread(target=_control, args=(emulator, stop), daemon=True).start()
                stop.wait()
        else:
            bus.run_until_signal()
    finally:
        emulator.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
