"""hal_robotiq benchmark: status + command cycle rate over Modbus RTU (115200 baud, through the emulator's
pseudo terminal) and Modbus TCP, and set-point → register-write latency, against a bare pymodbus loop
measured in the same run.

1. The emulator (``zee robotiq-emulator --rtu ... --tcp ...``) in its own OS process.
2. Baseline, per link: this process runs a bare pymodbus client loop (read the three status registers,
   write the three command registers, repeat) for ``--seconds``; rate = complete cycles / time.
3. zee, per link: :class:`RobotiqHal` under :class:`HalRunner` in this process (real Zenoh session), its link
   thread cycling as fast as the link allows; rate = its Modbus cycles / time over the same length.
   Meanwhile this process publishes a ``JointSetpoint`` on ``zee/<hand>/setpoint`` every 40 ms, alternating
   between two knuckle angles, and notes CLOCK_MONOTONIC just before ``put``; latency = the time the HAL's
   write of the matching rPR was acknowledged by the gripper − that. It includes the Zenoh hop, the wait
   for the HAL's 500 Hz loop, the wait for the link thread's current transaction and the write itself.

Last line: one JSON object (``rtu_cycle_hz``, ``tcp_cycle_hz``, ``latency_p50_us``, ``latency_p99_us``,
``baseline_rtu_cycle_hz``, and ``baseline_tcp_cycle_hz``). RTU latency is reported (the slower link).
Baseline and zee alternate three times per link; each figure is the median of its three windows.
Bounded: about 12 × ``--seconds`` + start-up (about a minute); hard limit 150 s.
Usage: python bench/robotiq.py [--seconds S]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymodbus.client import ModbusSerialClient, ModbusTcpClient  # noqa: E402
from pymodbus.exceptions import ModbusException  # noqa: E402

from schemas.messages import JointSetpoint  # noqa: E402
from services.hal_robotiq.hal import RobotiqConfig, RobotiqHal  # noqa: E402
from services.hal_robotiq.link import Target  # noqa: E402
from services.hal_robotiq.registers import COMMAND_ADDRESS, REGISTERS, SLAVE_ID, STATUS_ADDRESS, Command  # noqa: E402
from services.hal_robotiq.service import RATE_HZ  # noqa: E402
from zee import bus  # noqa: E402
from zee.hal import HalRunner  # noqa: E402
from zee.model.hand import HandModel  # noqa: E402

HARD_LIMIT_S = 150.0
ROUNDS = 3
HAND = "robotiq_bench"
CORPUS = Path(os.environ.get("ZEE_HANDS", ROOT.parent / "shared" / "hands"))


def baseline(target: Target, seconds: float) -> float:
    """A bare pymodbus read/write loop: cycles per second."""
    if target.port:
        client: ModbusSerialClient | ModbusTcpClient = ModbusSerialClient(target.port, baudrate=target.baudrate,
                                                                          timeout=0.035, retries=0)
    else:
        client = ModbusTcpClient(target.host or "127.0.0.1", port=target.tcp_port, timeout=0.035, retries=0)
    assert client.connect(), f"cannot connect to {target}"
    command = Command(activate=True, go=True, position=100, speed=255, force=255).registers()
    cycles, failures, start = 0, 0, time.monotonic()
    try:
        while time.monotonic() - start < seconds:
            try:  # a loaded host makes the odd answer late: count complete cycles, as the HAL does
                client.read_input_registers(STATUS_ADDRESS, count=REGISTERS, device_id=SLAVE_ID)
                client.write_registers(COMMAND_ADDRESS, command, device_id=SLAVE_ID)
                cycles += 1
            except ModbusException:
                failures += 1
    finally:
        client.close()
    return cycles / (time.monotonic() - start)


def zee_run(target: Target, model: HandModel, seconds: float) -> tuple[float, list[float]]:
    """(Modbus cycles per second of the HAL, set-point → acknowledged write latencies in µs)."""
    port = bus.free_port()
    hal = RobotiqHal(HAND, model, RobotiqConfig(target=target, model="2f140"), rate_hz=RATE_HZ)
    latencies: list[float] = []
    with bus.open_session(bus.peer_config([bus.loopback(port)])) as session:
        runner = HalRunner(hal, config=bus.peer_config([bus.loopback(0)], [bus.loopback(port)]), space=bus.KeySpace())
        runner.start()
        try:
            end = time.monotonic() + 15
            while not hal.ready and time.monotonic() < end:
                time.sleep(0.01)
            assert hal.ready, "the HAL did not activate the emulated gripper"
            pub = bus.MsgPublisher(session, bus.KeySpace().hand(HAND).setpoint, express=True)
            time.sleep(0.5)  # let the HAL's subscription reach this session
            angles = (0.2, 0.5)
            counts = [hal.map.count(a) for a in angles]
            sent: list[tuple[float, int]] = []
            start_cycles, start = hal.cycles, time.monotonic()
            seq = 0
            while time.monotonic() - start < seconds:
                seq += 1
                k = seq % 2
                sent.append((time.monotonic(), counts[k]))
                pub.put(JointSetpoint(HAND, seq, time.time_ns(), [hal.joint_name], [angles[k]]))
                time.sleep(0.04)
            rate = (hal.cycles - start_cycles) / (time.monotonic() - start)
            time.sleep(0.2)
            written = list(hal.written)
            for i, (t0, count) in enumerate(sent[1:], 1):
                until = sent[i + 1][0] if i + 1 < len(sent) else float("inf")
                hit = next((t for t, c in written if t0 <= t < until and c.position == count), None)
                if hit is not None:
                    latencies.append((hit - t0) * 1e6)
            pub.close()
        finally:
            runner.stop()
    return rate, latencies


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=3.0, help="length of each measurement window")
    args = parser.parse_args()
    signal.signal(signal.SIGALRM, lambda *_: sys.exit("benchmark exceeded its hard time limit"))
    signal.alarm(int(HARD_LIMIT_S))
    urdf, srdf = CORPUS / "robotiq_2f_140" / "robotiq_2f_140.urdf", CORPUS / "robotiq_2f_140" / "robotiq_2f_140.srdf"
    model = HandModel(urdf, srdf)
    tmp = Path(tempfile.mkdtemp(prefix="zee-bench-robotiq-"))
    tty, tcp_port = tmp / "tty", bus.free_port()
    emulator = subprocess.Popen([sys.executable, "-m", "services.hal_robotiq.emulator", "--rtu", str(tty), "--tcp",
                                 f"127.0.0.1:{tcp_port}", "--model", "2f140", "--activation-s", "0.2"], cwd=ROOT)
    try:
        end = time.monotonic() + 20
        while not tty.exists() and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.5)
        rtu, tcp = Target(port=str(tty)), Target(host="127.0.0.1", tcp_port=tcp_port)
        # Baseline and zee alternate, ROUNDS times per link, and each figure is the median of its rounds:
        # the load of a shared host drifts, and this keeps the drift out of the comparison.
        figures: dict[str, list[float]] = {k: [] for k in ("base_rtu", "rtu", "base_tcp", "tcp")}
        latencies: list[float] = []
        for r in range(ROUNDS):
            for name, target in (("rtu", rtu), ("tcp", tcp)):
                figures[f"base_{name}"].append(baseline(target, args.seconds))
                rate, lat = zee_run(target, model, args.seconds)
                figures[name].append(rate)
                if name == "rtu":
                    latencies += lat
                print(f"round {r + 1} {name}: baseline {figures[f'base_{name}'][-1]:.1f}, zee {rate:.1f} cycles/s",
                      flush=True)
        rtu_hz, tcp_hz = float(np.median(figures["rtu"])), float(np.median(figures["tcp"]))
        base_rtu, base_tcp = float(np.median(figures["base_rtu"])), float(np.median(figures["base_tcp"]))
    finally:
        emulator.send_signal(signal.SIGTERM)
        emulator.wait(10)
    lat = np.array(latencies) if latencies else np.array([np.nan])
    print(json.dumps({
        "rtu_cycle_hz": round(rtu_hz, 1),
        "tcp_cycle_hz": round(tcp_hz, 1),
        "latency_p50_us": round(float(np.percentile(lat, 50)), 1),
        "latency_p99_us": round(float(np.percentile(lat, 99)), 1),
        "baseline_rtu_cycle_hz": round(base_rtu, 1),
        "baseline_tcp_cycle_hz": round(base_tcp, 1),
    }))
    return 0


if __name__ == "__main__":
    threading.excepthook = lambda a: print(f"thread failed: {a.exc_value!r}", file=sys.stderr)
    sys.exit(main())
