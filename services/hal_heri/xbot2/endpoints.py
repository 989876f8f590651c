"""Where the three channels of ``zmq_io`` are (spec §2.2): the server's default tcp ports and ipc
paths, and the connect addresses a client uses."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Final, Literal

from .errors import InvalidFieldError

# Default endpoints of zmq_io (§2.2), shared by the client, the HAL service and the emulator.
DEFAULT_TCP_PORTS: Final = {"state": 5559, "cmd": 5558, "service": 5557}
DEFAULT_IPC_PATHS: Final = {
    "state": "/tmp/xbot2_zmq_pub.ipc",
    "cmd": "/tmp/xbot2_zmq_cmd.ipc",
    "service": "/tmp/xbot2_zmq_rep.ipc",
}


@dataclass(frozen=True)
class Endpoints:
    """Connect addresses of the three channels."""

    state: str
    command: str
    service: str

    @classmethod
    def tcp(
        cls,
        remote_ip: str = "localhost",
        *,
        state_port: int = DEFAULT_TCP_PORTS["state"],
        cmd_port: int = DEFAULT_TCP_PORTS["cmd"],
        service_port: int = DEFAULT_TCP_PORTS["service"],
    ) -> Endpoints:
        return cls(
            f"tcp://{remote_ip}:{state_port}",
            f"tcp://{remote_ip}:{cmd_port}",
            f"tcp://{remote_ip}:{service_port}",
        )

    @classmethod
    def ipc(
        cls,
        state_path: str | os.PathLike[str] = DEFAULT_IPC_PATHS["state"],
        cmd_path: str | os.PathLike[str] = DEFAULT_IPC_PATHS["cmd"],
        service_path: str | os.PathLike[str] = DEFAULT_IPC_PATHS["service"],
    ) -> Endpoints:
        return cls(f"ipc://{os.fspath(state_path)}", f"ipc://{os.fspath(cmd_path)}", f"ipc://{os.fspath(service_path)}")

    @classmethod
    def from_protocol(cls, protocol: Literal["tcp", "ipc"] = "ipc", **kwargs: Any) -> Endpoints:
        """Like pyxbot's constructor: ``protocol`` picks which keyword set applies (default ipc)."""
        if protocol == "tcp":
            return cls.tcp(**kwargs)
        if protocol == "ipc":
            return cls.ipc(**kwargs)
        raise InvalidFieldError(f"protocol must be 'tcp' or 'ipc', got {protocol!r}")
