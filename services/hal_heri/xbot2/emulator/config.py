"""What an emulated ``zmq_io`` server is: its joints and texts, its service flavour, its HERI II defaults."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final, Literal

from ..command import COMMAND_TIMEOUT_S
from ..heri_ii import HERI_FILTER_CUTOFF_HZ, HERI_MOTOR_STIFFNESS, HERI_SAFETY_ENABLED
from ..urdf_joints import UrdfJoint

PLUGIN_NAME: Final = "zmq_io"
# AMBIGUOUS/DEVIATION: the real server has no request size limit; the largest real request is
# well under 1 KiB, so anything this big is treated like unparseable YAML.
MAX_REQUEST_BYTES: Final = 64 * 1024

Flavour = Literal["v3b", "v3a"]


@dataclass
class EmulatorConfig:
    joints: list[UrdfJoint]
    urdf_text: str = ""
    srdf_text: str = ""
    imu_names: list[str] = field(default_factory=list)
    flavour: Flavour = "v3b"
    status_alias: bool = False
    safety_enabled: bool = HERI_SAFETY_ENABLED
    filter_enabled: bool = False
    filter_cutoff_hz: float = HERI_FILTER_CUTOFF_HZ
    strict_yaml: bool = False
    nan_temperatures: bool = False
    default_stiffness: float = HERI_MOTOR_STIFFNESS
    default_damping: float = 0.0
    blocks: dict[str, float] = field(default_factory=dict)
    cmd_timeout_s: float = COMMAND_TIMEOUT_S
